"""Trigger indices by host time: for free-running cameras the pulse nearest each frame's
exposure, for software-triggered ones the trigger call that preceded it.

A camera that nothing triggers (a V4L2 camera not wired to the trigger box, an OAK without
FSYNC in a rig without a box) runs on its own oscillator at about the trigger rate. Its frames
have no fixed phase to the pulses, and the phase walks (100 ppm of oscillator error is one whole
frame every 10,000 frames), so the device-clock map of :mod:`capture.record.matching` would
silently slip by a frame. Instead each frame is placed in the trigger's clock by time:

1. exposure time in the host clock, ``t_h``: the driver's host-clock timestamp
   (``Frame.extra["host_timestamp_ns"]``: V4L2's monotonic buffer timestamp, DepthAI's
   timesync'ed one); without one, ``d + min(arrival - d)`` over the camera's last 128 frames
   (the device clock shifted by the smallest readout-and-transfer delay seen, so biased late by
   that delay);
2. in the trigger clock: ``b = t_h + offset``, ``offset`` = trigger clock minus host clock
   (0 for the host software trigger; measured every second with the box's clock request for a
   trigger box);
3. the frame gets the pulse ``k`` nearest ``b`` when ``|b - t_k| <= tolerance`` periods
   (default 0.5: always the nearest); a second frame on the same pulse is a *duplicate*
   (index -1), a pulse with none is a gap. Every record carries ``FLAG_HOST_ANCHORED``.

The residual ``b - t_k`` (how far the exposure was from its pulse, up to half a period) is
what "not hardware-synchronized" means; the recorder reports it per camera.

Software-triggered cameras (``rule="preceding"``) are placed the same way against their own
trigger calls (:meth:`capture.record.softtrigger.HostTrigger.trigger_calls`: pulse index, host
time the call went out): an exposure follows the call that caused it and comes before the
camera's next call, so the frame gets the latest call at or before its exposure time, if within
``tolerance`` periods. This holds however late and irregular a loaded host makes the calls;
a frame waits until the camera's next call (or the end) is known.
"""

from __future__ import annotations

import collections
import time
from collections.abc import Callable
from typing import Any, Literal

import numpy as np

from capture.record.matching import Assignment, PulseTable
from rig.formats.session import FLAG_DUPLICATE, FLAG_HOST_ANCHORED, FLAG_UNMATCHED


class HostTimeMatcher:
    """Assigns trigger indices to one free-running camera's frames (see the module docstring).

    Same interface as :class:`capture.record.matching.CameraMatcher`. ``offset_ns()``: the
    trigger clock minus the host clock now, ns.
    """

    def __init__(self, camera: str, pulses: PulseTable, offset_ns: Callable[[], float], *,
                 tolerance: float = 0.5, latency_window: int = 128,
                 rule: Literal["nearest", "preceding"] = "nearest") -> None:
        if not 0 < tolerance <= 0.5:
            raise ValueError(f"tolerance must be in (0, 0.5] periods, got {tolerance}")
        if rule not in ("nearest", "preceding"):
            raise ValueError(f"rule must be 'nearest' or 'preceding', got {rule!r}")
        self.rule = rule
        self.camera = camera
        self.pulses = pulses
        self.offset_ns = offset_ns
        self.tolerance = tolerance
        self._queue: collections.deque[tuple[Any, float]] = collections.deque()
        self._delay: collections.deque[int] = collections.deque(maxlen=latency_window)
        self._k_last = -1
        self.host_timestamps = 0
        """Frames placed by the driver's host-clock timestamp (the rest: arrival estimate)."""
        self.anchors: list[dict[str, Any]] = [{"segment": None, "method": f"host-time-{rule}",
                                               "tolerance_periods": tolerance}]
        self.device_rate_ppm = 0.0
        """Not estimated for free-running cameras (kept for the report's shape)."""

    @property
    def last_trigger_index(self) -> int:
        return self._k_last

    def push(self, item: Any, device_timestamp_ns: int, host_ns: int, segment: int, *,
             host_timestamp_ns: int | None = None) -> list[tuple[Any, Assignment]]:
        if host_timestamp_ns is not None:
            t_host = float(host_timestamp_ns)
            self.host_timestamps += 1
        else:
            self._delay.append(int(host_ns) - int(device_timestamp_ns))
            t_host = float(device_timestamp_ns) + min(self._delay)
        self._queue.append((item, t_host + self.offset_ns()))
        return self.poll()

    def poll(self, final: bool = False) -> list[tuple[Any, Assignment]]:
        out = []
        period = self.pulses.period_ns
        ahead = period / 2 if self.rule == "nearest" else 1.0
        while self._queue:
            item, b = self._queue[0]
            if not final and not self.pulses.covers(b + ahead):
                break  # a pulse (call) that decides b may still come: wait for it
            self._queue.popleft()
            out.append((item, self._assign(b)))
        return out

    def _preceding(self, b: float) -> tuple[int, float] | None:
        """(index of the latest record at or before ``b``, ``b`` - its time)."""
        idx, ts = self.pulses.arrays()
        j = int(np.searchsorted(ts, b, side="right")) - 1
        return None if j < 0 else (int(idx[j]), b - float(ts[j]))

    def _assign(self, b: float) -> Assignment:
        flags = FLAG_HOST_ANCHORED
        loc = self.pulses.locate(b) if self.rule == "nearest" else self._preceding(b)
        if loc is None:
            return Assignment(-1, flags | FLAG_UNMATCHED)
        k, residual = loc
        if (abs(residual) > self.tolerance * self.pulses.period_ns or k < 0
                or k > self.pulses.last_index):
            return Assignment(-1, flags | FLAG_UNMATCHED, residual)
        if k <= self._k_last:
            return Assignment(-1, flags | FLAG_DUPLICATE, residual)
        self._k_last = k
        return Assignment(k, flags, residual)

    def close(self) -> None:
        """Nothing to withdraw (free-running cameras take no part in the consensus)."""


class OffsetTracker:
    """The trigger clock minus the host clock, re-measured every ``interval_s`` (``measure``
    returns it in ns, or ``None`` when the box cannot tell); thread-safe reads."""

    def __init__(self, measure: Callable[[], float | None], interval_s: float = 1.0) -> None:
        self.measure = measure
        self.interval_s = interval_s
        self.value: float | None = measure()
        self._last = time.monotonic()
        self.samples = 1 if self.value is not None else 0

    def __call__(self) -> float:
        return 0.0 if self.value is None else self.value

    def update(self) -> None:
        """Re-measure when the interval has passed (called by the pulse logger)."""
        if time.monotonic() - self._last < self.interval_s:
            return
        self._last = time.monotonic()
        v = self.measure()
        if v is not None:
            self.value = v
            self.samples += 1
