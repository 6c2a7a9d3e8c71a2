"""A software trigger on the host clock, for rigs without a trigger box (``trigger_box.driver:
none``). It is **not hardware-synchronized**: the sessions it records say so.

:class:`HostTrigger` implements the :class:`rig.drivers.base.TriggerBox` protocol, so the
recorder numbers frames by its pulses exactly as by a box's: pulse ``i`` is due at ``t0 + i /
rate`` on ``time.monotonic_ns()`` (its "box clock" is the host clock, ``clock_ns()``: the
box-to-host offset is 0). At each pulse, one thread per attached camera calls the camera's
``trigger_software()`` (a slow or lost camera delays no other); the pulse record is the host
time the pulse was released, not its schedule. What this costs against a trigger box:

* the exposure of a camera starts after the thread woke (scheduler, GIL: typically 0.05-1 ms
  on an idle host, more on a loaded one) plus the camera's command latency (GigE Vision: a
  GVCP round trip, 0.1-1 ms; Aravis's fake camera waits for its next frame slot, up to 100 ms);
  cameras differ by that much. ``stats()`` reports the measured spread per pulse (pulse
  release to the return of the last camera's ``trigger_software()``);
* a pulse a camera's thread could not send before the next one was due is skipped for that
  camera (a gap, counted as ``skipped``); a call that fails (camera gone) is counted as an
  ``error`` (a gap too).

``trigger_log[camera]`` lists the pulses whose ``trigger_software()`` returned normally: the
n-th software frame of that camera belongs to pulse ``trigger_log[camera][n]`` (ground truth
for tests with simulated cameras). :meth:`HostTrigger.trigger_calls` gives the same pulses with
the host time each call went out: the recorder matches a software-triggered camera's frames
against its own calls (its exposures follow them by the camera's latency only), not against
the pulse releases (which a loaded host may bunch: a camera thread that woke late triggers the
latest pulse and skips the one before).
"""

from __future__ import annotations

import threading
import time
from collections.abc import Sequence
from typing import Any

import numpy as np

from rig.drivers.base import CameraDriver, DeviceError, OpenCloseContext
from rig.errors import ConfigError

SYNCHRONIZATION = "software trigger: not hardware-synchronized"
LEAD_S = 0.02
"""Time from ``start()`` to pulse 0 (the trigger threads are waiting by then)."""


class HostTrigger(OpenCloseContext):
    """Software trigger pulses at ``set_rate`` Hz for the ``cameras`` attached (see module)."""

    synchronization = SYNCHRONIZATION
    """What the recorder writes into the manifest and the diagnostics."""

    def __init__(self, cameras: Sequence[CameraDriver] = (), *, name: str = "host software "
                 "trigger") -> None:
        self._name = name
        self._cameras: list[CameraDriver] = list(cameras)
        self._rate_hz: float | None = None
        self._cond = threading.Condition()
        self._pulses: list[tuple[int, int]] = []
        self._running = False
        self._threads: list[threading.Thread] = []
        self._opened = False
        self.trigger_log: dict[str, list[int]] = {}
        """Per camera: the pulses whose ``trigger_software()`` returned normally."""
        self._errors: dict[str, int] = {}
        self._skipped: dict[str, int] = {}
        self._handled: dict[str, int] = {}  # last pulse each camera's thread took
        self._calls: dict[str, list[tuple[int, int]]] = {}  # (pulse, host ns of the call)
        self._last_error: dict[str, str] = {}
        self._spread_ns: dict[int, int] = {}  # pulse -> latest trigger return - release
        self._late_ns: list[int] = []  # release - schedule, per pulse

    # ------------------------------------------------------------------------ protocol
    @property
    def name(self) -> str:
        return self._name

    @property
    def serial(self) -> str | None:
        return None

    @property
    def is_connected(self) -> bool:
        return True

    @property
    def cameras(self) -> list[CameraDriver]:
        return list(self._cameras)

    def attach(self, cameras: Sequence[CameraDriver]) -> None:
        """Trigger ``cameras`` (set to ``trigger_source='software'``) at every pulse."""
        if self._running:
            raise ConfigError(f"{self._name}: attach cameras before start()")
        self._cameras = list(cameras)

    def open(self) -> None:
        self._opened = True

    def close(self) -> None:
        self.stop()
        self._opened = False

    def clock_ns(self) -> int:
        """The pulse clock: the host's monotonic clock."""
        return time.monotonic_ns()

    def set_rate(self, hz: float) -> None:
        if self._running:
            raise DeviceError(self._name, "set_rate() while running; stop() first")
        if not hz > 0:
            raise ConfigError(f"{self._name}: the rate must be positive, got {hz}")
        self._rate_hz = float(hz)

    def start(self) -> None:
        """Pulse 0 in ``LEAD_S``, then one pulse every period until :meth:`stop`."""
        if self._rate_hz is None:
            raise DeviceError(self._name, "start() before set_rate()")
        if self._running:
            raise DeviceError(self._name, "already running")
        with self._cond:
            self._pulses = []
            self._spread_ns, self._late_ns = {}, []
            self.trigger_log = {c.name: [] for c in self._cameras}
            self._errors = dict.fromkeys(self.trigger_log, 0)
            self._skipped = dict.fromkeys(self.trigger_log, 0)
            self._handled = dict.fromkeys(self.trigger_log, -1)
            self._calls = {name: [] for name in self.trigger_log}
            self._last_error = {}
            self._running = True
        t0 = time.monotonic_ns() + round(LEAD_S * 1e9)
        self._threads = [threading.Thread(target=self._pulse_loop, args=(t0,), daemon=True,
                                          name="host trigger pulses")]
        self._threads += [threading.Thread(target=self._camera_loop, args=(cam,), daemon=True,
                                           name=f"trigger {cam.name}")
                          for cam in self._cameras]
        for t in self._threads:
            t.start()

    def stop(self) -> None:
        with self._cond:
            if not self._running:
                return
            self._running = False
            self._cond.notify_all()
        for t in self._threads:
            if t is not threading.current_thread():
                t.join()
        self._threads = []

    def pulse_count(self) -> int:
        with self._cond:
            return len(self._pulses)

    def pulse_timestamps(self, since_index: int = 0) -> list[tuple[int, int]]:
        with self._cond:
            return self._pulses[max(0, since_index):]

    def trigger_calls(self, camera: str, start: int = 0) -> list[tuple[int, int]]:
        """``(pulse index, host ns when the call went out)`` of ``camera``'s successful
        software triggers, from the ``start``-th one on (the caller counts what it has)."""
        return self._calls.get(camera, [])[start:]


    def __repr__(self) -> str:
        return f"HostTrigger({[c.name for c in self._cameras]})"

    # ------------------------------------------------------------------------- threads
    def _pulse_loop(self, t0: int) -> None:
        assert self._rate_hz is not None  # start() refuses to run without a rate
        period = 1e9 / self._rate_hz
        i = 0
        while True:
            due = t0 + round(i * period)
            with self._cond:
                while self._running and (wait := due - time.monotonic_ns()) > 0:
                    self._cond.wait(wait / 1e9)
                if not self._running:
                    return
                now = time.monotonic_ns()
                self._pulses.append((i, now))
                self._late_ns.append(now - due)
                self._cond.notify_all()
            i += 1

    def _camera_loop(self, cam: CameraDriver) -> None:
        done = -1  # last pulse handled
        log = self.trigger_log[cam.name]
        while True:
            with self._cond:
                while self._running and len(self._pulses) - 1 <= done:
                    self._cond.wait(0.1)
                if not self._running:
                    return
                k, released = self._pulses[-1]
            self._skipped[cam.name] += k - done - 1  # pulses due while the last call ran
            done = self._handled[cam.name] = k
            sent = time.monotonic_ns()
            try:
                cam.trigger_software()
            except DeviceError as err:
                self._errors[cam.name] += 1
                self._last_error[cam.name] = str(err)
                continue
            log.append(k)
            self._calls[cam.name].append((k, sent))
            spread = time.monotonic_ns() - released
            with self._cond:
                self._spread_ns[k] = max(self._spread_ns.get(k, 0), spread)

    # --------------------------------------------------------------------------- report
    def stats(self) -> dict[str, Any]:
        """What the diagnostics report says about the software trigger."""
        with self._cond:
            spread = np.array(list(self._spread_ns.values()), dtype=np.float64) / 1e6
            late = np.array(self._late_ns, dtype=np.float64) / 1e6

        def summary(ms: np.ndarray) -> dict[str, float] | None:
            if not ms.size:
                return None
            return {"p50": round(float(np.percentile(ms, 50)), 3),
                    "p95": round(float(np.percentile(ms, 95)), 3),
                    "max": round(float(ms.max()), 3)}

        return {"synchronization": SYNCHRONIZATION, "rate_hz": self._rate_hz,
                "pulses": len(self._pulses),
                "trigger_spread_ms": summary(spread),
                "pulse_release_late_ms": summary(late),
                "cameras": {name: {"triggered": len(self.trigger_log.get(name, [])),
                                   "skipped": self._skipped.get(name, 0),
                                   "errors": self._errors.get(name, 0),
                                   "last_pulse": self._handled.get(name, -1),
                                   "last_error": self._last_error.get(name)}
                            for name in self.trigger_log}}
