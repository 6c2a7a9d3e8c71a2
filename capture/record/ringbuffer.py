"""A preallocated RAM ring of frames between one camera's acquisition thread and its writer.

Single producer (the acquisition thread), single consumer (the writer thread). Slots are taken
in FIFO order, so the producer copies a frame into its slot without holding the lock; they may
be given back in any order (a frame beyond ``--frames`` is dropped before older frames are
written), and a slot is reused only once every older slot is back. A driver that writes into
the caller's memory fills a slot in place: the producer reserves the next slot
(:meth:`FrameRing.reserve`), hands it to the driver's ``read_into`` and queues the frame with
``in_slot``: no copy. When every slot is in use the frame's pixels cannot be kept: the ring
still queues the frame's metadata as an *overflow* entry (recorded as a ``host-overflow``
record, so the loss is a visible, counted gap) and counts it. Events (disconnects, reconnects,
errors) travel through the same queue, in order with the frames.
"""

from __future__ import annotations

import collections
import threading
from dataclasses import dataclass, field
from typing import Any

import numpy as np

from rig.drivers.base import Frame


@dataclass
class RingEntry:
    """One item of the ring's queue: a frame (with or without pixels) or an event."""

    kind: str
    """``frame`` or ``event``."""
    segment: int = 0
    """Connection segment of the camera when the entry was queued."""
    slot: int | None = None
    """Ring slot holding the pixels; ``None`` for events, overflow entries and odd shapes."""
    image: np.ndarray | None = None
    """Pixels that do not fit the slot shape (an owned copy), else ``None``."""
    device_frame_id: int = 0
    device_timestamp_ns: int = 0
    host_ns: int = 0
    host_timestamp_ns: int | None = None
    """The device timestamp in the host monotonic clock, where the driver gives one
    (``Frame.extra["host_timestamp_ns"]``); free-running cameras are matched with it."""
    status: str = "ok"
    overflow: bool = False
    """The ring was full: the pixels were not kept."""
    event: str | None = None
    data: dict[str, Any] = field(default_factory=dict)


class FrameRing:
    """``n_slots`` frames of ``frame_shape`` and ``dtype``, allocated and touched up front."""

    def __init__(self, n_slots: int, frame_shape: tuple[int, ...], dtype: np.dtype | type,
                 *, name: str = "camera") -> None:
        if n_slots < 1:
            raise ValueError(f"{name}: a ring needs at least one slot")
        self.name = name
        self.slots = np.empty((n_slots, *frame_shape), dtype)
        self.slots.fill(0)  # touch every page now, not on the first frames (np.zeros is lazy)
        self.n_slots = n_slots
        self.frame_shape = tuple(frame_shape)
        self._cond = threading.Condition()
        self._queue: collections.deque[RingEntry] = collections.deque()
        self._next = 0
        self._oldest = 0  # oldest slot in use
        self._returned = [False] * n_slots  # given back while an older slot is still in use
        self._reserved: int | None = None  # slot taken by reserve(), not queued yet
        self._addresses = [self.slots[k].__array_interface__["data"][0] for k in range(n_slots)]
        self._in_use = 0
        self.high_water = 0
        """Most slots in use at once."""
        self.overflows = 0
        """Frames whose pixels were lost because every slot was in use."""
        self.frames_in = 0
        self._closed = False

    # ----------------------------------------------------------------------- producer
    def reserve(self) -> int | None:
        """The next free slot, for a driver to fill in place (``None`` when the ring is full).
        It stays reserved until a frame is queued; asking again gives the same slot."""
        with self._cond:
            if self._reserved is None and self._in_use < self.n_slots:
                self._reserved = self._take_slot()
            return self._reserved

    def holds(self, image: np.ndarray, slot: int) -> bool:
        """``image`` is ring slot ``slot`` itself (a driver filled it in place)."""
        return (image.__array_interface__["data"][0] == self._addresses[slot]
                and image.shape == self.frame_shape and image.dtype == self.slots.dtype)

    def _take_slot(self) -> int:
        slot = self._next
        self._next = (self._next + 1) % self.n_slots
        self._in_use += 1
        self.high_water = max(self.high_water, self._in_use)
        return slot

    def put_frame(self, frame: Frame, segment: int, *, in_slot: int | None = None) -> bool:
        """Queue a frame; returns ``False`` when the ring was full (metadata queued only).
        ``in_slot``: the reserved slot the driver wrote ``frame.image`` into (no copy)."""
        host_ts = frame.extra.get("host_timestamp_ns") if frame.extra else None
        entry = RingEntry("frame", segment, device_frame_id=int(frame.device_frame_id),
                          device_timestamp_ns=int(frame.device_timestamp_ns),
                          host_ns=int(frame.host_monotonic_ns),
                          host_timestamp_ns=None if host_ts is None else int(host_ts),
                          status=str(frame.status))
        fits = frame.image.shape == self.frame_shape and frame.image.dtype == self.slots.dtype
        copy = True
        with self._cond:
            if in_slot is not None and in_slot == self._reserved:
                entry.slot, self._reserved, copy = in_slot, None, False
            elif fits and self._reserved is not None:  # the driver did not fill it: copy
                entry.slot, self._reserved = self._reserved, None
            elif fits and self._in_use < self.n_slots:
                entry.slot = self._take_slot()
            elif fits:
                entry.overflow = True
                self.overflows += 1
        if entry.slot is not None and copy:
            np.copyto(self.slots[entry.slot], frame.image)  # the slot is ours: no lock
        elif not fits:
            entry.image = np.array(frame.image, copy=True)
        with self._cond:
            self.frames_in += 1
            self._queue.append(entry)
            self._cond.notify()
        return not entry.overflow

    def put_event(self, event: str, segment: int, **data: Any) -> None:
        with self._cond:
            self._queue.append(RingEntry("event", segment, event=event, data=data))
            self._cond.notify()

    def close(self) -> None:
        """No more entries: the consumer's :meth:`get` returns ``None`` once it is empty."""
        with self._cond:
            self._closed = True
            self._cond.notify_all()

    # ----------------------------------------------------------------------- consumer
    def get(self, timeout_s: float) -> RingEntry | None:
        """The next entry, or ``None`` after ``timeout_s`` (or when closed and empty)."""
        with self._cond:
            if not self._queue and not self._closed:
                self._cond.wait(timeout_s)
            return self._queue.popleft() if self._queue else None

    def get_batch(self, timeout_s: float, max_entries: int) -> list[RingEntry]:
        """Up to ``max_entries`` queued entries in order (waits up to ``timeout_s`` for the
        first; empty after the timeout or when closed and empty). One lock round trip for
        a batch: the writer pays its per-call costs once per batch, not per frame."""
        with self._cond:
            if not self._queue and not self._closed:
                self._cond.wait(timeout_s)
            n = min(len(self._queue), max_entries)
            return [self._queue.popleft() for _ in range(n)]

    @property
    def queued(self) -> int:
        """Entries waiting for the consumer."""
        return len(self._queue)

    @property
    def drained(self) -> bool:
        """Closed and every entry taken."""
        with self._cond:
            return self._closed and not self._queue

    def pixels(self, entry: RingEntry) -> np.ndarray | None:
        """The entry's image (a view of its slot: valid until :meth:`release`)."""
        if entry.slot is not None:
            return self.slots[entry.slot]
        return entry.image

    def release(self, entry: RingEntry) -> None:
        """Give the entry's slot back."""
        self.release_many([entry])

    def release_many(self, entries: list[RingEntry]) -> None:
        """Give the slots of ``entries`` back, under one lock."""
        slots = [e.slot for e in entries if e.slot is not None]
        for e in entries:
            e.slot = None
        if not slots:
            return
        with self._cond:
            for k in slots:
                self._returned[k] = True
            while self._in_use and self._returned[self._oldest]:
                self._returned[self._oldest] = False
                self._oldest = (self._oldest + 1) % self.n_slots
                self._in_use -= 1

    # ----------------------------------------------------------------------- status
    @property
    def in_use(self) -> int:
        return self._in_use

    @property
    def fill(self) -> float:
        """Fraction of slots in use now."""
        return self._in_use / self.n_slots

    def stats(self) -> dict[str, Any]:
        return {"slots": self.n_slots, "slot_bytes": int(self.slots[0].nbytes),
                "high_water": self.high_water,
                "high_water_fraction": round(self.high_water / self.n_slots, 4),
                "overflows": self.overflows}
