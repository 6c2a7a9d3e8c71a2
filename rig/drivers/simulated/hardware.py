"""Simulated studio hardware: cameras triggered by the simulated trigger box, with planned faults.

:class:`SimulatedCamera` implements :class:`rig.drivers.base.CameraDriver`. It listens to one
output of a :class:`~rig.drivers.simulated.usb_triggerbox.SimTriggerBoxDevice` (line trigger), to
``trigger_software()`` or to its own clock (free-run); each camera has its own device clock
(offset + drift) and raw frame-id counter (GigE 16-bit skipping 0, or 32-bit). Images come from a
``render(trigger_index)`` callback; the default test pattern encodes the trigger index so tests
can check which pulse a frame belongs to (:mod:`rig.drivers.simulated.index_pattern`).

Faults follow a seeded :class:`~rig.drivers.simulated.faults.FaultPlan`; every decision is a
pure function of the plan and the trigger index, so the same plan gives the same faults however
the threads are scheduled. Every trigger the camera saw while acquiring (or while disconnected) is logged in
``SimulatedCamera.log`` as ground truth.

Disconnects: at the planned trigger the link drops for ``disconnect_duration_s``. Frames not yet
on the host are lost; frames already delivered are still returned by ``read``, which then
raises :class:`~rig.drivers.base.DeviceDisconnected` (``is_connected`` is false while the link
is down). With ``auto_reconnect=False`` (default) the camera stays disconnected until the host
calls ``open()`` (refused while the link is down; unread frames of the old connection are
discarded), ``configure()`` and ``start()``. With ``auto_reconnect=True`` it resumes
acquisition by itself at the first trigger after the link is back; ``read`` raises exactly
once per outage, between the last frame before and the first frame after it (and times out
while the link is down), so the recorder always learns of the gap. Either way the frame-id
counter restarts at ``frame_id_start`` (unless ``FaultPlan.reset_frame_ids_on_reconnect`` is
false): reset the FrameIdUnwrapper on the error.

Rendering runs in the thread that calls ``read``: keep ``render`` fast (a lookup of pre-rendered
images, or the test pattern).
"""

from __future__ import annotations

import collections
import functools
import threading
import time
import weakref
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from types import TracebackType
from typing import Self

import numpy as np

from rig.drivers.base import (
    PIXEL_FORMATS,
    CameraSettings,
    DeviceDisconnected,
    DeviceError,
    Frame,
    FrameStatus,
    OpenCloseContext,
    frame_shape,
    wrap_frame_id,
)
from rig.drivers.simulated.faults import Fate, FaultPlan, SimFrameRecord, TriggerFaults
from rig.drivers.simulated.index_pattern import (
    decode_test_pattern,
    pattern_background,
    render_test_pattern,
    write_test_code,
)
from rig.drivers.simulated.usb_triggerbox import (
    SimTriggerBoxConfig,
    SimTriggerBoxDevice,
    SimUsbBackend,
    TriggerPulse,
)
from rig.drivers.triggerbox_usb import UsbTriggerBox
from rig.errors import ConfigError, ShapeError
from rig.rig import Rig


@dataclass(frozen=True)
class SimCameraConfig:
    """One simulated camera's fixed properties."""

    name: str
    serial: str | None = None
    image_size: tuple[int, int] = (64, 64)
    """(width, height) pixels."""
    pixel_format: str = "Mono8"
    exposure_us: float = 2000.0
    frame_id_bits: int = 16
    """16: GigE Vision block id; 32: V4L2 sequence."""
    frame_id_skips_zero: bool = True
    """GigE ids run 1..65535 and skip 0; V4L2 sequences include 0."""
    frame_id_start: int = 1
    """First raw id after open (the Aravis fake camera starts at 65401)."""
    clock_offset_ns: int = 0
    """Device clock at construction (power-up)."""
    transfer_latency_s: float = 0.002
    """Readout + transfer time from the end of exposure to the host."""
    buffer_frames: int = 32
    """Frames captured but not yet read that the camera and driver can hold; more are lost."""
    image_pool: int = 0
    """0: every test-pattern frame is a new array (safe to keep). N >= 2: frames are views of N
    preallocated buffers handed out in turn, as a real driver's buffer pool is; only the code
    band is rewritten per frame, so a frame costs no allocation and no full-image copy. An
    image then stays valid for the next N - 1 ``read`` calls only: copy it to keep it (the
    recorder copies each frame into its ring at once). Ignored with a ``render`` callback."""


@dataclass
class _Pending:
    record: SimFrameRecord
    faults: TriggerFaults
    ready_ns: int
    epoch: int
    """Link epoch of the capture: +1 at every link loss."""

    @property
    def delivery_ns(self) -> int:
        """Host time the frame reaches host memory (set before the frame is queued)."""
        assert self.record.delivery_host_ns is not None
        return self.record.delivery_host_ns


class SimulatedCamera(OpenCloseContext):
    """A simulated camera driver; see the module docstring for triggers, faults and reconnects."""

    def __init__(self, config: SimCameraConfig, *, trigger_box: SimTriggerBoxDevice | None = None,
                 box_output: int = 0, render: Callable[[int], np.ndarray] | None = None,
                 fault_plan: FaultPlan | None = None, auto_reconnect: bool = False,
                 camera_index: int = 0) -> None:
        if config.pixel_format not in PIXEL_FORMATS:
            raise ConfigError(f"camera {config.name!r}: unknown pixel format "
                              f"{config.pixel_format!r}")
        self.config = config
        self.render = render
        """``render(trigger_index) -> image``; ``None`` draws :func:`render_test_pattern`."""
        self.fault_plan = fault_plan or FaultPlan()
        self.auto_reconnect = auto_reconnect
        self.camera_index = camera_index
        self.log: list[SimFrameRecord] = []
        """Ground truth, one record per trigger seen while acquiring or disconnected."""
        self._cond = threading.Condition()
        self._boot_host_ns = time.monotonic_ns()
        self._settings = CameraSettings(exposure_us=config.exposure_us,
                                        pixel_format=config.pixel_format)
        self._opened = self._connected = self._acquiring = self._want_acquiring = False
        self._started_since_open = False
        self._down_until_ns: int | None = None
        self._epoch = self._reported_epoch = 0  # link losses so far / reported by read()
        self._disconnect_fired = False  # the planned disconnect happens once
        self._link_lost = False         # lost since the last (re)connect
        self._down_at_ns = 0
        self._outage_ns: tuple[int, int] | None = None  # (link lost, acquisition resumed)
        self._outage_open = False       # link lost, acquisition not resumed yet
        self._acquire_since_ns = 0
        self._next_counter = config.frame_id_start
        self._pending: collections.deque[_Pending] = collections.deque()
        self._last_delivery_ns = 0
        self._sw_index = 0
        self._free_run: list[int] = []  # [t0 host ns, next k]
        if config.image_pool == 1 or config.image_pool < 0:
            raise ConfigError(f"camera {config.name!r}: image_pool must be 0 or >= 2, got "
                              f"{config.image_pool}")
        self._pool: list[np.ndarray] = []  # preallocated test-pattern buffers (image_pool)
        self._pool_dirty: list[bool] = []  # True: rows were zeroed (incomplete frame)
        self._pool_next = 0
        # read_into buffers holding this camera's pattern, per base array (by id, checked with
        # a weak reference: a new array at a recycled id is a new entry): {address: background}
        self._filled: dict[int, tuple[weakref.ref, dict[int, int]]] = {}
        self._unsubscribe = (trigger_box.subscribe(self._on_pulse, box_output)
                             if trigger_box is not None else None)
        self._check_frame_ids()

    def _check_frame_ids(self) -> None:
        c = self.config
        lo = 1 if c.frame_id_skips_zero else 0
        if c.frame_id_bits not in (16, 32, 64) or not lo <= c.frame_id_start < 2**c.frame_id_bits:
            raise ConfigError(f"camera {c.name!r}: frame_id_start {c.frame_id_start} does not fit "
                              f"a {c.frame_id_bits}-bit counter starting at {lo}")

    # ----------------------------------------------------------------------- properties
    @property
    def name(self) -> str:
        return self.config.name

    @property
    def serial(self) -> str | None:
        return self.config.serial

    @property
    def image_size(self) -> tuple[int, int]:
        return self.config.image_size

    @property
    def pixel_format(self) -> str:
        return self._settings.pixel_format or self.config.pixel_format

    @property
    def frame_id_bits(self) -> int:
        return self.config.frame_id_bits

    @property
    def frame_id_skips_zero(self) -> bool:
        return self.config.frame_id_skips_zero

    @property
    def settings(self) -> CameraSettings:
        return self._settings

    @property
    def is_connected(self) -> bool:
        with self._cond:
            self._recover(time.monotonic_ns())
            return self._connected

    def device_clock_ns(self, host_ns: int) -> int:
        """This camera's clock at host monotonic time ``host_ns``."""
        rate = 1.0 + self.fault_plan.clock_drift_ppm * 1e-6
        return self.config.clock_offset_ns + round((host_ns - self._boot_host_ns) * rate)


    def __repr__(self) -> str:
        return f"SimulatedCamera({self.name!r})"

    # ------------------------------------------------------------------------ life cycle
    def _require_connected(self, what: str) -> None:
        if not self._opened:
            raise DeviceError(self.name, f"{what} needs an open camera; call open() first")
        self._recover(time.monotonic_ns())
        if not self._connected:
            raise DeviceDisconnected(self.name, f"{what} failed: link lost; " + self._advice())

    def _advice(self) -> str:
        if self._down_until_ns is not None:
            left = max(0.0, (self._down_until_ns - time.monotonic_ns()) / 1e9)
            return f"the camera is unreachable for another {left:.2f} s"
        return "call open(), configure() and start() to reconnect"

    def open(self) -> None:
        """Connect. Fails with DeviceDisconnected while the link is down."""
        with self._cond:
            now = time.monotonic_ns()
            self._recover(now)
            if self._down_until_ns is not None:
                raise DeviceDisconnected(self.name, "not reachable (link down); "
                                                    + self._advice())
            if self._opened and self._connected:
                return
            if self._link_lost:
                self._after_link_loss()
            self._opened = self._connected = True
            self._acquiring = self._want_acquiring = self._started_since_open = False
            self._reported_epoch = self._epoch

    def configure(self, settings: CameraSettings) -> None:
        """Apply settings (``None`` fields keep the current value); not while acquiring."""
        with self._cond:
            self._require_connected("configure()")
            if self._acquiring:
                raise DeviceError(self.name, "configure() while acquiring; call stop() first")
            cur = self._settings
            self._settings = CameraSettings(
                exposure_us=settings.exposure_us if settings.exposure_us is not None
                else cur.exposure_us,
                gain_db=settings.gain_db if settings.gain_db is not None else cur.gain_db,
                pixel_format=settings.pixel_format or cur.pixel_format,
                trigger_source=settings.trigger_source, trigger_line=settings.trigger_line,
                frame_rate_hz=settings.frame_rate_hz)

    def start(self) -> None:
        with self._cond:
            self._require_connected("start()")
            if self._acquiring:
                return
            self._begin_acquisition(time.monotonic_ns())
            self._started_since_open = True

    def _begin_acquisition(self, now: int) -> None:
        self._acquiring = self._want_acquiring = True
        self._acquire_since_ns = now
        if self._outage_open:
            self._outage_ns, self._outage_open = (self._down_at_ns, now), False
        self._free_run = [now, 0] if self._settings.trigger_source == "free-run" else []

    def stop(self) -> None:
        """Stop acquiring; frames already captured can still be read."""
        with self._cond:
            self._acquiring = self._want_acquiring = False
            self._free_run = []
            self._cond.notify_all()

    def close(self) -> None:
        with self._cond:
            self._opened = self._connected = self._acquiring = self._want_acquiring = False
            self._pending.clear()
            self._free_run = []
            self._cond.notify_all()

    def detach(self) -> None:
        """Unplug from the trigger box (teardown)."""
        if self._unsubscribe is not None:
            self._unsubscribe()
            self._unsubscribe = None

    # ---------------------------------------------------------------------- triggers
    def _on_pulse(self, pulse: TriggerPulse) -> None:
        with self._cond:
            if self._settings.trigger_source == "line":
                self._trigger(pulse.index, pulse.host_monotonic_ns)

    def trigger_software(self) -> None:
        """One frame now (``trigger_source='software'``)."""
        with self._cond:
            self._require_connected("trigger_software()")
            if not self._acquiring or self._settings.trigger_source != "software":
                raise DeviceError(self.name, "trigger_software() needs trigger_source='software' "
                                             "and a started camera")
            self._trigger(self._sw_index, time.monotonic_ns())
            self._sw_index += 1

    def _free_run_edge_ns(self, k: int) -> int:
        """Host time of free-run frame ``k``: the camera's oscillator sets the period."""
        rate_hz = self._settings.frame_rate_hz
        assert rate_hz is not None  # CameraSettings: free-run needs frame_rate_hz
        rate = rate_hz * (1.0 + self.fault_plan.clock_drift_ppm * 1e-6)
        return self._free_run[0] + round(k * 1e9 / rate)

    def _run_free(self, now: int) -> None:
        """Fire the free-run frames due by ``now`` (lazily, from ``read``)."""
        while self._free_run and self._acquiring:
            k = self._free_run[1]
            edge = self._free_run_edge_ns(k)
            if edge > now:
                return
            self._free_run[1] = k + 1
            self._trigger(k, edge)  # may restart the sequence (reconnect) or stop it

    def _next_free_run_ns(self) -> int | None:
        if not (self._free_run and self._acquiring):
            return None
        return self._free_run_edge_ns(self._free_run[1])

    def _trigger(self, index: int, host_ns: int) -> None:
        """One trigger edge at host time ``host_ns``; called with the lock held."""
        self._recover(host_ns)
        # a pulse thread running late may deliver a trigger after the reconnect that happened
        # before it: judge by the trigger's time, not by the time it is processed
        in_outage = self._outage_ns is not None and (
            self._outage_ns[0] <= host_ns < self._outage_ns[1])
        if in_outage or self._down_until_ns is not None or (self._outage_open and self._opened):
            self.log.append(SimFrameRecord(index, host_ns, Fate.DISCONNECTED))
            return
        if not (self._connected and self._acquiring) or host_ns < self._acquire_since_ns:
            return
        faults = self.fault_plan.decisions(index)
        if faults.disconnect and not self._disconnect_fired:
            self._link_down(host_ns)
            self.log.append(SimFrameRecord(index, host_ns, Fate.DISCONNECTED))
            return
        if faults.missed:
            self.log.append(SimFrameRecord(index, host_ns, Fate.MISSED))
            return
        cfg = self.config
        frame_id = wrap_frame_id(self._next_counter, cfg.frame_id_bits, cfg.frame_id_skips_zero)
        self._next_counter += 1
        record = SimFrameRecord(index, host_ns, Fate.DELIVERED, frame_id,
                                self.device_clock_ns(host_ns))
        self.log.append(record)
        if faults.dropped:
            record.fate = Fate.DROPPED
            return
        if len(self._pending) >= cfg.buffer_frames:
            record.fate = Fate.OVERFLOW
            return
        exposure_ns = round((self._settings.exposure_us or 0.0) * 1e3)
        delivery = host_ns + exposure_ns + round((cfg.transfer_latency_s + faults.late_s) * 1e9)
        record.delivery_host_ns = self._last_delivery_ns = max(delivery, self._last_delivery_ns)
        record.status = FrameStatus.INCOMPLETE if faults.incomplete else FrameStatus.OK
        self._pending.append(_Pending(record, faults, time.monotonic_ns(), self._epoch))
        self._cond.notify_all()

    # ------------------------------------------------------------------ disconnects
    def _link_down(self, host_ns: int) -> None:
        self._down_until_ns = host_ns + round(self.fault_plan.disconnect_duration_s * 1e9)
        self._down_at_ns = host_ns
        self._connected = self._acquiring = False
        self._disconnect_fired = self._link_lost = self._outage_open = True
        self._epoch += 1
        kept: collections.deque[_Pending] = collections.deque()
        for p in self._pending:
            if p.delivery_ns <= host_ns:
                kept.append(p)  # already in host memory
            else:
                p.record.fate, p.record.delivery_host_ns = Fate.LOST_IN_DISCONNECT, None
        self._pending = kept
        self._last_delivery_ns = host_ns  # lost late frames hold nothing up
        self._cond.notify_all()

    def _after_link_loss(self, keep_delivered: bool = False) -> None:
        self._link_lost = False
        if not keep_delivered:  # a new connection does not see the old one's buffers
            for p in self._pending:
                p.record.fate, p.record.delivery_host_ns = Fate.LOST_IN_DISCONNECT, None
            self._pending.clear()
        if self.fault_plan.reset_frame_ids_on_reconnect:
            self._next_counter = self.config.frame_id_start

    def _recover(self, now: int) -> None:
        """The link comes back at ``_down_until_ns``; auto-reconnect resumes acquisition."""
        if self._down_until_ns is None or now < self._down_until_ns:
            return
        back = self._down_until_ns
        self._down_until_ns = None
        if self.auto_reconnect and self._opened:
            self._after_link_loss(keep_delivered=True)
            self._connected = True
            if self._want_acquiring:
                self._begin_acquisition(back)

    # -------------------------------------------------------------------------- read
    def read(self, timeout_s: float) -> Frame | None:
        """The next frame in device order, ``None`` if none arrives within ``timeout_s``."""
        return self._deliver(timeout_s, None)

    def read_into(self, out: np.ndarray, timeout_s: float) -> Frame | None:
        """:meth:`read`, with the pixels written into ``out`` ((H, W) or (H, W, 3) of the
        pixel format's dtype), which becomes the frame's image, as a driver whose DMA fills
        the caller's buffers does (Aravis with preallocated buffers). Into a buffer it filled
        before, the test pattern is rewritten only where it differs (the code band): real
        hardware spends no CPU on pixels, and neither should the simulator of a recording.
        So ``out`` must be written by nothing else between calls (a ring slot of the
        recorder is). A buffer of another shape or dtype is ignored (the frame gets its own
        image)."""
        return self._deliver(timeout_s, out)

    def _deliver(self, timeout_s: float, out: np.ndarray | None) -> Frame | None:
        deadline = time.monotonic_ns() + round(timeout_s * 1e9)
        with self._cond:
            if not self._opened:
                raise DeviceError(self.name, "read() needs an open camera; call open() first")
            while True:
                now = time.monotonic_ns()
                self._recover(now)
                self._run_free(now)
                head = self._pending[0] if self._pending else None
                delivered = head is not None and head.delivery_ns <= now
                if head is not None and delivered and head.epoch == self._reported_epoch:
                    item = self._pending.popleft()  # frames from before a link loss come first
                    break
                reconnecting = self.auto_reconnect and self._down_until_ns is not None
                if self._reported_epoch < self._epoch or not (self._connected or reconnecting):
                    self._reported_epoch = self._epoch
                    raise DeviceDisconnected(self.name, "link lost; " + self._advice())
                if delivered:
                    item = self._pending.popleft()
                    break
                if not self._started_since_open:
                    raise DeviceError(self.name, "read() before start()")
                if not (self._acquiring or self._pending or reconnecting):
                    return None
                if now >= deadline:
                    return None
                wake = [deadline, self._next_free_run_ns(), self._down_until_ns,
                        self._pending[0].record.delivery_host_ns if self._pending else None]
                self._cond.wait((min(t for t in wake if t is not None) - now) / 1e9)
        return self._make_frame(item, out)

    def _pattern_into(self, out: np.ndarray, trigger_index: int) -> None:
        """Write the test pattern of ``trigger_index`` into ``out``: in full the first time
        (or after an incomplete frame zeroed rows of it), else only the code band."""
        background = pattern_background(self.image_size, self.pixel_format, self.camera_index)
        filled = self._filled_of(out)
        addr = out.__array_interface__["data"][0]
        if filled.get(addr) != id(background):
            np.copyto(out, background)
            filled[addr] = id(background)
        write_test_code(out, trigger_index)

    def _filled_of(self, out: np.ndarray) -> dict[int, int]:
        base = out.base if isinstance(out.base, np.ndarray) else out
        entry = self._filled.get(id(base))
        if entry is None or entry[0]() is not base:
            entry = self._filled[id(base)] = (weakref.ref(base), {})
        return entry[1]

    def _mark_dirty(self, out: np.ndarray) -> None:
        self._filled_of(out).pop(out.__array_interface__["data"][0], None)

    def _pooled_pattern(self, trigger_index: int) -> tuple[np.ndarray, int]:
        """(a pool buffer holding the test pattern of ``trigger_index``, its pool slot)."""
        background = pattern_background(self.image_size, self.pixel_format, self.camera_index)
        if not self._pool or self._pool[0].shape != background.shape or (
                self._pool[0].dtype != background.dtype):  # first frame or a new format
            self._pool = [background.copy() for _ in range(self.config.image_pool)]
            self._pool_dirty = [False] * self.config.image_pool
            self._pool_next = 0
        k = self._pool_next
        self._pool_next = (k + 1) % len(self._pool)
        if self._pool_dirty[k]:
            np.copyto(self._pool[k], background)
            self._pool_dirty[k] = False
        write_test_code(self._pool[k], trigger_index)
        return self._pool[k], k

    def _make_frame(self, item: _Pending, out: np.ndarray | None = None) -> Frame:
        rec = item.record
        slot = None
        dtype = PIXEL_FORMATS[self.pixel_format][0]
        want = frame_shape(self.pixel_format, self.image_size)
        if out is not None and (out.shape != want or out.dtype != dtype):
            out = None  # not a buffer for this format: the frame gets its own image
        if out is not None and self.render is None:
            self._pattern_into(out, rec.trigger_index)
            image = out
        elif self.render is not None:
            image = self.render(rec.trigger_index)
        elif self.config.image_pool:
            image, slot = self._pooled_pattern(rec.trigger_index)
        else:
            image = render_test_pattern(rec.trigger_index, self.image_size, self.pixel_format,
                                        self.camera_index)
        if not isinstance(image, np.ndarray) or image.shape != want or image.dtype != dtype:
            got = (f"{image.dtype} {image.shape}" if isinstance(image, np.ndarray)
                   else type(image).__name__)
            raise ShapeError(f"camera {self.name!r}: render() must return a {np.dtype(dtype)} "
                             f"array of shape {want} for {self.pixel_format}, got {got}")
        if out is not None and image is not out:  # a render callback's image
            np.copyto(out, image)
            image = out
        if item.faults.incomplete:
            if image is out:
                self._mark_dirty(out)  # rewritten in full next time
            elif slot is None:
                image = image.copy()
            else:
                self._pool_dirty[slot] = True  # restored from the background on reuse
            h = want[0]
            top = h // 4 + int(item.faults.incomplete_row_fraction * (h - h // 4))
            image[top:min(h, top + max(1, h // 8))] = 0  # the packets of these rows never came
        # host_timestamp_ns: exposure start in the host clock, as DepthAI's timesync gives it
        assert (rec.device_frame_id is not None and rec.device_timestamp_ns is not None
                and rec.status is not None)  # a delivered frame's record is complete
        return Frame(image=image, camera=self.name, device_frame_id=rec.device_frame_id,
                     device_timestamp_ns=rec.device_timestamp_ns,
                     host_monotonic_ns=max(item.delivery_ns, item.ready_ns),
                     status=rec.status, extra={"host_timestamp_ns": rec.trigger_host_ns})


# ------------------------------------------------------------------------- whole studio


@dataclass
class SimulatedStudioHardware:
    """The simulated studio's devices: a trigger box on a simulated USB bus and the cameras."""

    rig: Rig
    box_device: SimTriggerBoxDevice
    usb_backend: SimUsbBackend
    trigger_box: UsbTriggerBox
    """The real pyusb driver, talking to ``box_device`` through ``usb_backend`` (not opened)."""
    cameras: list[SimulatedCamera]
    """One per rig camera, in rig order (not opened)."""

    def camera(self, name: str) -> SimulatedCamera:
        for cam in self.cameras:
            if cam.name == name:
                return cam
        raise KeyError(f"no simulated camera {name!r} (cameras: "
                       f"{', '.join(c.name for c in self.cameras)})")

    def close(self) -> None:
        for cam in self.cameras:
            cam.close()
            cam.detach()
        self.trigger_box.close()
        self.box_device.shutdown()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()


def make_simulated_studio_hardware(
        rig: Rig, fault_plans: Mapping[str, FaultPlan] | Sequence[FaultPlan | None] | None = None,
        *, rng: np.random.Generator, image_size: tuple[int, int] | None = None,
        pixel_format: str | None = None, frame_id_bits: int = 16, frame_id_start: int | None = None,
        box_config: SimTriggerBoxConfig | None = None, auto_reconnect: bool = False,
        buffer_frames: int = 32, image_pool: int = 0,
        render: Callable[[str, int], np.ndarray] | None = None) -> SimulatedStudioHardware:
    """Build the box, its pyusb driver and one :class:`SimulatedCamera` per rig camera.

    ``fault_plans``: by camera name, or a list in rig order. ``image_size`` / ``pixel_format``
    override the rig's (small images keep tests fast). ``frame_id_bits``: 16 (GigE, ids skip 0)
    or 32 (V4L2); ``frame_id_start`` defaults to 65401 / 2**32 - 100, so that ids wrap within
    seconds, as the Aravis fake camera's do. ``render(camera_name, trigger_index)`` replaces the
    test pattern. ``buffer_frames``, ``image_pool``: see :class:`SimCameraConfig`. ``rng`` draws the camera
    clock offsets and seeds the box jitter. Camera ``i`` of ``C`` is wired to box output
    ``i * n_outputs // C`` (contiguous camera groups).
    """
    names = rig.names
    if fault_plans is None:
        plans: list[FaultPlan | None] = [None] * len(names)
    elif isinstance(fault_plans, Mapping):
        unknown = sorted(set(fault_plans) - set(names))
        if unknown:
            raise ConfigError(f"fault plans for unknown cameras {unknown}; rig cameras: "
                              f"{', '.join(names)}")
        plans = [fault_plans.get(n) for n in names]
    else:
        plans = list(fault_plans)
        if len(plans) != len(names):
            raise ConfigError(f"{len(plans)} fault plans for {len(names)} cameras")
    if frame_id_bits not in (16, 32):
        raise ConfigError(f"frame_id_bits must be 16 (GigE) or 32 (V4L2), got {frame_id_bits}")
    skips_zero = frame_id_bits == 16
    start = frame_id_start if frame_id_start is not None else (
        65401 if frame_id_bits == 16 else 2**32 - 100)
    box_cfg = box_config or SimTriggerBoxConfig()
    box = SimTriggerBoxDevice(box_cfg, rng=np.random.default_rng(int(rng.integers(2**63))))
    backend = SimUsbBackend([box])
    offsets = rng.integers(0, 10**12, size=len(names))  # cameras powered up at different times
    cameras = []
    for i, (cam, plan) in enumerate(zip(rig.cameras, plans, strict=True)):
        cfg = SimCameraConfig(
            name=cam.name, serial=cam.serial or f"SIM-{cam.name}",
            image_size=image_size or cam.image_size,
            pixel_format=pixel_format or cam.device.pixel_format or "Mono8",
            exposure_us=cam.device.exposure_us or 2000.0, frame_id_bits=frame_id_bits,
            frame_id_skips_zero=skips_zero, frame_id_start=start,
            clock_offset_ns=int(offsets[i]), buffer_frames=buffer_frames, image_pool=image_pool)
        cameras.append(SimulatedCamera(
            cfg, trigger_box=box, box_output=i * box_cfg.n_outputs // len(names),
            render=None if render is None else functools.partial(render, cam.name),
            fault_plan=plan, auto_reconnect=auto_reconnect, camera_index=i))
    return SimulatedStudioHardware(rig, box, backend, UsbTriggerBox(box_cfg.serial, backend),
                                   cameras)


# the fault plan and the test pattern are part of the simulated camera's surface (the recorder's
# simulated driver, its tests and benchmarks import them from here)
__all__ = ["Fate", "FaultPlan", "SimCameraConfig", "SimFrameRecord", "SimulatedCamera",
           "SimulatedStudioHardware", "TriggerFaults", "decode_test_pattern",
           "make_simulated_studio_hardware", "render_test_pattern", "write_test_code"]
