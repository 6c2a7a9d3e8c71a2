"""Trigger-index assignment: which trigger pulse each camera frame belongs to.

The trigger box reports every pulse as (index, timestamp in the box clock); each camera stamps
its frames in its own clock (offset and rate unknown) and numbers them with its own counter
(restarted on reconnect). The rule, in full in docs/recording.md:

1. **Clock map.** Per camera, box time = ``b_ref + (d - d_ref) * (1 + rho)`` for a device
   timestamp ``d``, where ``(d_ref, b_ref)`` is the last matched frame and the box timestamp of
   its pulse, and ``rho`` the device-vs-box rate error fitted (least squares) over the last
   matched frames. A frame is assigned the pulse nearest its predicted box time when the
   residual is within ``tolerance`` periods (default a quarter); else it is kept as
   *unmatched* (trigger index -1). A pulse already used by the camera makes the frame a
   *duplicate* (kept, index -1). Late frames do not matter (the exposure timestamp does), nor
   do drops (the clock bridges any gap), nor lost pulse records (missing pulses are
   interpolated at the box period).
2. **Anchor of the first segment (consensus).** Cameras are armed before the box starts, so
   each camera's first frames are from the first pulses it saw. For its first ``anchor_frames``
   frames the camera computes relative pulse offsets ``r_i`` from device-timestamp
   differences and ``L0 = min_i(arrival_i - box_ts(r_i))``, its host-minus-box latency if its
   first frame were pulse 0. A camera whose first frames were lost has an ``L0`` larger by a
   whole number ``m`` of periods. The reference is the lower median of all cameras' ``L0``; the
   camera's first frame is pulse ``max(0, round((L0 - ref) / period))``.
3. **Reconnects.** A new segment starts after a disconnect; frame ids restart, but device
   clocks normally keep running: if the first frame of the new segment lands on a pulse after
   the last one matched, within tolerance, the map simply continues (exact). Otherwise (the
   device clock restarted) the segment is re-anchored on host time: with ``L`` the camera's
   minimum host-minus-box latency over its recent matched frames, its first frame is pulse
   ``min_i(nearest(arrival_i - L) - r_i)`` (the least-delayed frame decides), and the
   segment's frames carry FLAG_HOST_ANCHORED.

Limits: the consensus needs the median camera to have caught the first pulse and cameras'
latencies to differ by less than half a period; host re-anchoring needs the minimum latency to
be stable to half a period.
"""

from __future__ import annotations

import collections
import threading
import time
from collections.abc import Sequence
from dataclasses import dataclass
from typing import Any

import numpy as np

from rig.formats.session import FLAG_DUPLICATE, FLAG_HOST_ANCHORED, FLAG_UNMATCHED

# ----------------------------------------------------------------------------- pulse table


class PulseTable:
    """The trigger box's pulses as they arrive: (index, box timestamp ns), thread-safe.

    ``period_ns`` is the nominal pulse period in box ns. Values already appended never change,
    so readers use array views without copying.
    """

    def __init__(self, rate_hz: float) -> None:
        self.period_ns = 1e9 / float(rate_hz)
        self._idx = np.empty(4096, np.int64)
        self._ts = np.empty(4096, np.int64)
        self._n = 0
        self._cond = threading.Condition()
        self.final = False
        self.total: int | None = None
        """Pulses the box says it fired (set by :meth:`finish`)."""

    def extend(self, pulses: Sequence[tuple[int, int]]) -> None:
        if not pulses:
            return
        with self._cond:
            n = self._n + len(pulses)
            if n > self._idx.size:
                size = max(n, 2 * self._idx.size)
                self._idx = np.concatenate([self._idx[:self._n], np.empty(size - self._n,
                                                                          np.int64)])
                self._ts = np.concatenate([self._ts[:self._n], np.empty(size - self._n,
                                                                        np.int64)])
            arr = np.asarray(pulses, dtype=np.int64).reshape(-1, 2)
            if self._n and arr[0, 0] <= self._idx[self._n - 1]:
                raise ValueError("pulse indices must increase")
            self._idx[self._n:n], self._ts[self._n:n] = arr[:, 0], arr[:, 1]
            self._n = n
            self._cond.notify_all()

    def finish(self, total: int | None = None) -> None:
        """No more pulses; ``total``: the box's pulse count (pulses whose records were lost at
        the tail still exist and are interpolated)."""
        with self._cond:
            self.final = True
            self.total = total
            self._cond.notify_all()

    def __len__(self) -> int:
        return self._n

    def arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """(P,) pulse indices and (P,) box timestamps received so far (views)."""
        n = self._n
        return self._idx[:n], self._ts[:n]

    @property
    def last_index(self) -> int:
        """Highest pulse index known to exist (-1 before the first)."""
        n = self._n
        last = int(self._idx[n - 1]) if n else -1
        if self.total is not None:
            last = max(last, self.total - 1)
        return last

    def last_timestamp(self) -> int | None:
        n = self._n
        return int(self._ts[n - 1]) if n else None

    def covers(self, t_box: float) -> bool:
        """Every pulse up to box time ``t_box`` is known (or no more will come)."""
        last = self.last_timestamp()
        return self.final or (last is not None and last >= t_box)

    def wait(self, timeout_s: float) -> None:
        with self._cond:
            self._cond.wait(timeout_s)

    def time_of(self, k: int) -> float | None:
        """Box timestamp of pulse ``k``: the record's, or interpolated from the nearest record
        at the nominal period when its record was lost. ``None`` with no records."""
        idx, ts = self.arrays()
        if not idx.size:
            return None
        j = k - int(idx[0])  # no record lost before k: its position is known, no search
        if 0 <= j < idx.size and idx[j] == k:
            return float(ts[j])
        j = int(np.searchsorted(idx, k))
        if j < idx.size and idx[j] == k:
            return float(ts[j])
        c = min((c for c in (j - 1, j) if 0 <= c < idx.size), key=lambda c: abs(int(idx[c]) - k))
        return float(ts[c]) + (k - int(idx[c])) * self.period_ns

    def locate(self, t_box: float) -> tuple[int, float] | None:
        """(index of the pulse nearest box time ``t_box``, residual ``t_box - its time``)."""
        idx, ts = self.arrays()
        if not idx.size:
            return None
        j = int(np.searchsorted(ts, t_box))
        cands = [c for c in (j - 1, j) if 0 <= c < idx.size]
        c = min(cands, key=lambda c: abs(t_box - ts[c]))
        k = int(idx[c]) + round((t_box - float(ts[c])) / self.period_ns)
        t_k = self.time_of(k)
        assert t_k is not None  # there are records
        return k, t_box - t_k


# ------------------------------------------------------------------------------- consensus


class AnchorCoordinator:
    """Collects every camera's first-segment latency ``L0`` and decides the reference: the
    lower median, once all cameras reported (or withdrew), or ``timeout_s`` after the first
    report."""

    def __init__(self, cameras: Sequence[str], timeout_s: float = 1.0) -> None:
        self._waiting = set(cameras)
        self._values: dict[str, float] = {}
        self._first: float | None = None
        self.timeout_s = timeout_s
        self.reference_ns: float | None = None
        self._cond = threading.Condition()

    def submit(self, camera: str, latency0_ns: float) -> None:
        with self._cond:
            self._values[camera] = latency0_ns
            self._waiting.discard(camera)
            if self._first is None:
                self._first = time.monotonic()
            self._cond.notify_all()

    def withdraw(self, camera: str) -> None:
        """``camera`` will not report (it failed, or the recording ends)."""
        with self._cond:
            self._waiting.discard(camera)
            self._cond.notify_all()

    def _decide(self) -> None:
        vals = sorted(self._values.values())
        self.reference_ns = vals[(len(vals) - 1) // 2]

    def reference(self, stopping: threading.Event | None = None) -> float:
        """The decided reference (blocks until it is decided)."""
        with self._cond:
            while self.reference_ns is None:
                late = (self._first is not None
                        and time.monotonic() - self._first >= self.timeout_s)
                if not self._waiting or late or (stopping is not None and stopping.is_set()):
                    self._decide()
                    break
                self._cond.wait(0.02)
            assert self.reference_ns is not None  # _decide() set it
            return self.reference_ns

    @property
    def values(self) -> dict[str, float]:
        return dict(self._values)


# ------------------------------------------------------------------------------ per camera


@dataclass
class Assignment:
    trigger_index: int
    """The pulse index, -1 when unmatched or duplicate."""
    flags: int = 0
    residual_ns: float | None = None


@dataclass
class _Pending:
    item: Any
    d: int
    arrival: int
    segment: int
    queued: float


class CameraMatcher:
    """Assigns trigger indices to one camera's frames, in order (see the module docstring).

    ``push`` queues a frame and returns the frames resolved so far as ``(item, Assignment)``
    in device order; a frame waits while its pulse record has not arrived yet or while its
    segment's anchor frames are being collected. ``poll(final=True)`` resolves everything
    once the pulse table is final.
    """

    def __init__(self, camera: str, pulses: PulseTable, coordinator: AnchorCoordinator, *,
                 tolerance: float = 0.25, anchor_frames: int = 8, anchor_wait_s: float = 0.3,
                 fit_window: int = 256, stopping: threading.Event | None = None) -> None:
        self.camera = camera
        self.pulses = pulses
        self.coordinator = coordinator
        self.tolerance = tolerance
        self.anchor_frames = max(1, anchor_frames)
        self.anchor_wait_s = anchor_wait_s
        self.stopping = stopping
        self._queue: collections.deque[_Pending] = collections.deque()
        self._map: tuple[int, float] | None = None  # (d_ref, b_ref)
        self._rho = 0.0
        self._pairs: collections.deque[tuple[int, float]] = collections.deque(maxlen=fit_window)
        self._since_fit = 0
        self._latency: collections.deque[float] = collections.deque(maxlen=128)
        self._segment: int | None = None
        self._segment_flags = 0
        self._k_last = -1
        self._submitted = False
        self.anchors: list[dict[str, Any]] = []
        """One entry per segment: how its first frame was anchored."""

    @property
    def rho(self) -> float:
        """Fitted box-clock ns per device-clock ns, minus 1."""
        return self._rho

    @property
    def device_rate_ppm(self) -> float:
        """Device clock rate relative to the box clock, ppm (+100: the device runs fast)."""
        return (1.0 / (1.0 + self._rho) - 1.0) * 1e6

    @property
    def last_trigger_index(self) -> int:
        return self._k_last

    def push(self, item: Any, device_timestamp_ns: int, host_ns: int, segment: int, *,
             host_timestamp_ns: int | None = None) -> list[tuple[Any, Assignment]]:
        """Queue a frame (``host_timestamp_ns`` is not needed: the device clock is used)."""
        self._queue.append(_Pending(item, int(device_timestamp_ns), int(host_ns), segment,
                                    time.monotonic()))
        return self.poll()

    def poll(self, final: bool = False) -> list[tuple[Any, Assignment]]:
        """Resolve what can be resolved; ``final``: the pulse table is complete and no more
        frames will come, so nothing waits."""
        out: list[tuple[Any, Assignment]] = []
        while self._queue:
            head = self._queue[0]
            if head.segment != self._segment and not self._start_segment(head, final):
                break
            asg = self._assign(head, final)
            if asg is None:
                break
            self._queue.popleft()
            out.append((head.item, asg))
        return out

    def close(self) -> None:
        if not self._submitted:
            self.coordinator.withdraw(self.camera)
            self._submitted = True

    # -------------------------------------------------------------------------- anchoring
    def _segment_frames(self, head: _Pending, final: bool) -> list[_Pending] | None:
        """The queued frames of ``head``'s segment used to anchor it, or ``None`` to wait."""
        frames: list[_Pending] = []
        for p in self._queue:
            if p.segment != head.segment or len(frames) == self.anchor_frames:
                break
            frames.append(p)
        complete = (len(frames) == self.anchor_frames or len(frames) < len(self._queue)
                    or final or time.monotonic() - head.queued >= self.anchor_wait_s
                    or (self.stopping is not None and self.stopping.is_set()))
        return frames if complete else None

    def _offsets(self, frames: list[_Pending]) -> list[tuple[_Pending, int]]:
        """Frames with their pulse offsets from the first one (device clock), skipping frames
        that fall between pulses or on the same pulse as the previous one."""
        p0 = frames[0]
        out = [(p0, 0)]
        period = self.pulses.period_ns
        for p in frames[1:]:
            x = (p.d - p0.d) * (1.0 + self._rho) / period
            r = round(x)
            if abs(x - r) <= self.tolerance and r > out[-1][1]:
                out.append((p, r))
        return out

    def _start_segment(self, head: _Pending, final: bool) -> bool:
        """Set the clock map for ``head``'s segment; ``False`` to wait for frames or pulses."""
        period = self.pulses.period_ns
        if self._map is not None:  # a later segment: does the device clock continue?
            d_ref, b_ref = self._map
            b = b_ref + (head.d - d_ref) * (1.0 + self._rho)
            if not self.pulses.covers(b - self.tolerance * period):
                return False
            loc = self.pulses.locate(b)
            if (loc is not None and abs(loc[1]) <= self.tolerance * period and head.d > d_ref
                    and self._k_last < loc[0] <= self.pulses.last_index):
                self._segment, self._segment_flags = head.segment, 0
                self.anchors.append({"segment": head.segment, "method": "continuity",
                                     "first_trigger_index": loc[0]})
                return True
        frames = self._segment_frames(head, final)
        if frames is None:
            return False
        offs = self._offsets(frames)
        if self._map is None:
            k0 = self._consensus_anchor(offs, final)
            method = "consensus"
        else:
            k0 = self._host_anchor(offs, final)
            method = "host-time"
        if k0 is None:
            return False
        b0 = self.pulses.time_of(k0)
        if b0 is None:
            return False
        self._map = (head.d, b0)
        self._pairs.clear()
        self._segment = head.segment
        self._segment_flags = FLAG_HOST_ANCHORED if method == "host-time" else 0
        self.anchors.append({"segment": head.segment, "method": method,
                             "first_trigger_index": k0, "frames_used": len(offs)})
        return True

    def _consensus_anchor(self, offs: list[tuple[_Pending, int]], final: bool) -> int | None:
        r_max = offs[-1][1]
        if not final and self.pulses.last_index < r_max:
            return None  # wait for the pulse records the hypothesis needs
        times = [self.pulses.time_of(r) for _, r in offs]
        if any(t is None for t in times):
            return 0
        latency0 = min(p.arrival - t for (p, _), t in zip(offs, times) if t is not None)
        if not self._submitted:
            self.coordinator.submit(self.camera, latency0)
            self._submitted = True
        ref = self.coordinator.reference(self.stopping)
        return max(0, round((latency0 - ref) / self.pulses.period_ns))

    def _host_anchor(self, offs: list[tuple[_Pending, int]], final: bool) -> int | None:
        lat = min(self._latency) if self._latency else self.coordinator.reference_ns
        if lat is None:
            lat = 0.0
        latest = max(p.arrival for p, _ in offs) - lat
        if not self.pulses.covers(latest + self.tolerance * self.pulses.period_ns) and not final:
            return None
        cands = []
        for p, r in offs:
            loc = self.pulses.locate(p.arrival - lat)
            if loc is not None:
                cands.append(loc[0] - r)
        if not cands:
            return None
        return max(min(cands), self._k_last + 1)

    # -------------------------------------------------------------------------- matching
    def _assign(self, p: _Pending, final: bool) -> Assignment | None:
        assert self._map is not None  # anchored before any frame is assigned
        d_ref, b_ref = self._map
        period = self.pulses.period_ns
        b = b_ref + (p.d - d_ref) * (1.0 + self._rho)
        # the pulse nearest b is known once a record at or after b - tolerance has arrived
        if not final and not self.pulses.covers(b - self.tolerance * period):
            return None
        flags = self._segment_flags
        loc = self.pulses.locate(b)
        if loc is None:
            return Assignment(-1, flags | FLAG_UNMATCHED)
        k, residual = loc
        if abs(residual) > self.tolerance * period or k < 0 or k > self.pulses.last_index:
            return Assignment(-1, flags | FLAG_UNMATCHED, residual)
        if k <= self._k_last:
            return Assignment(-1, flags | FLAG_DUPLICATE, residual)
        b_k = self.pulses.time_of(k)
        assert b_k is not None  # located among the records
        self._k_last = k
        self._map = (p.d, b_k)
        self._pairs.append((p.d, b_k))
        self._latency.append(p.arrival - b_k)
        self._since_fit += 1
        if self._since_fit >= 32:
            self._fit_rate()
        return Assignment(k, flags, residual)

    def _fit_rate(self) -> None:
        self._since_fit = 0
        if len(self._pairs) < 8:
            return
        d = np.array([q[0] for q in self._pairs], dtype=np.float64)
        b = np.array([q[1] for q in self._pairs], dtype=np.float64)
        if d[-1] - d[0] < 0.2e9:  # too short a baseline for ppm-level rates
            return
        slope = np.polyfit(d - d[0], b - b[0], 1)[0]
        if abs(slope - 1.0) < 0.01:  # crystals are within 1e-4; anything else is an outlier
            self._rho = float(slope - 1.0)
