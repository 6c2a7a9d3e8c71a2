"""The trigger box's side of a recording: its pulse records into the pulse table (which the
trigger-index matchers read) and ``pulses.bin``, and its clock against the host's.

:class:`PulseLogger` polls ``pulse_timestamps`` every few milliseconds, re-measures the
box-to-host clock offset for free-running cameras, copies software-triggered cameras' own
trigger calls into their tables, and syncs the pulse log about once a second. A box that stops
answering or a pulse log that cannot be written is fatal for the recording (``on_fatal``).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Callable

from capture.record.freerun import OffsetTracker
from capture.record.matching import PulseTable
from capture.record.softtrigger import HostTrigger
from capture.record.writer import DISK_FULL_ERRNOS
from rig.drivers.base import DeviceError, TriggerBox
from rig.formats.session import PulseLogWriter


class PulseLogger(threading.Thread):
    """Polls the trigger box's pulse records into the pulse table and ``pulses.bin``."""

    def __init__(self, box: TriggerBox, table: PulseTable, log: PulseLogWriter, *,
                 on_fatal: Callable[[str, Exception], None], poll_s: float = 0.004,
                 offset: OffsetTracker | None = None,
                 call_tables: dict[str, PulseTable] | None = None) -> None:
        super().__init__(name="pulse logger", daemon=True)
        self.box = box
        self.offset = offset
        """Re-measures the box-to-host clock offset (for free-running cameras)."""
        self.call_tables = call_tables or {}
        """Software-triggered cameras: their own trigger calls (HostTrigger.trigger_calls)."""
        self._calls_seen = dict.fromkeys(self.call_tables, 0)
        self.table = table
        self.log = log
        self.on_fatal = on_fatal
        self.poll_s = poll_s
        self.next_index = 0
        self.error: Exception | None = None
        self._halt = threading.Event()
        self._lock = threading.Lock()
        self._last_sync = time.monotonic()

    def run(self) -> None:
        while not self._halt.is_set() and self.error is None:
            self.poll()
            self._halt.wait(self.poll_s)

    def poll(self) -> None:
        with self._lock:
            if self.error is not None:
                return
            try:
                new = self.box.pulse_timestamps(self.next_index)
            except DeviceError as err:
                self.error = err
                self.on_fatal("trigger-box-lost", err)
                return
            if self.offset is not None:
                self.offset.update()
            for cam, table in self.call_tables.items():
                assert isinstance(self.box, HostTrigger)  # call tables: the software trigger
                calls = self.box.trigger_calls(cam, self._calls_seen[cam])
                if calls:
                    table.extend(calls)
                    self._calls_seen[cam] += len(calls)
            if not new:
                return
            self.table.extend(new)
            self.next_index = new[-1][0] + 1
            try:
                self.log.append(new)
                if time.monotonic() - self._last_sync >= 1.0:
                    self.log.sync()
                    self._last_sync = time.monotonic()
            except OSError as err:
                self.error = err
                self.on_fatal("disk-full" if err.errno in DISK_FULL_ERRNOS else "write-error",
                              err)

    def stop(self) -> None:
        self._halt.set()
        self.join(timeout=5.0)


def box_host_offset_ns(box: TriggerBox) -> float | None:
    """Box clock minus host monotonic clock (ns), from the fastest of 5 ``clock_ns()`` round
    trips; ``None`` when the box has no clock request."""
    clock = getattr(box, "clock_ns", None)
    if not callable(clock):
        return None
    best: tuple[int, float] | None = None
    try:
        for _ in range(5):
            h0 = time.monotonic_ns()
            b = clock()
            h1 = time.monotonic_ns()
            if best is None or h1 - h0 < best[0]:
                best = (h1 - h0, b - (h0 + h1) / 2)
    except DeviceError:
        return None
    return None if best is None else best[1]
