"""Luxonis OAK cameras through depthai 3.x, behind :class:`rig.drivers.base.CameraDriver`.

depthai is a core dependency of the suite; this module still imports without it (depthai is
imported by :meth:`DepthAICamera.open`).

One driver instance is one camera socket (``CAM_A`` ...) of one OAK device, opened by its
device id (MxId), IP address or USB name. ``replay_video`` (or ``device="replay:<file>"``)
builds a host-only pipeline instead (``dai.Pipeline(False)`` + a ``ReplayVideo`` node): no
device, the same queue and bookkeeping code; the tests use it, and it replays recordings.

How the protocol maps (details and the FSYNC wiring in docs/drivers.md):

* ``device_frame_id``: ``ImgFrame.getSequenceNum()``, the camera's frame counter (64-bit
  field, from 0). Frames the host queue dropped (it holds ``queue_size`` frames and drops the
  oldest) or the device skipped show as gaps: ``extra["frames_skipped"]``, ``stats()``.
* ``device_timestamp_ns``: ``getTimestampDevice(CameraExposureOffset.START)``, the device's
  monotonic clock at exposure start; ``extra["host_timestamp_ns"]``: ``getTimestamp(START)``,
  the same instant in the host's steady clock (``time.monotonic_ns()`` on Linux) through
  depthai's timesync (< 200 us USB, < 500 us PoE). Both have microsecond resolution.
* ``status``: always OK (depthai delivers whole frames or none).
* Triggers: ``line`` = FSYNC slave: the trigger box drives the device's FSYNC input
  (``ExternalFrameSyncRole.SLAVE``, sensor ``FrameSyncMode.INPUT``, or snapshot mode with
  ``snapshot_trigger``); ``free-run`` at ``frame_rate_hz``, optionally the FSYNC master of
  other OAKs (``fsync_role="master"``). No software trigger.
* Disconnects: a closed device or queue -> :class:`DeviceDisconnected` (depthai's own
  reconnection is off by default, so the recorder sees every outage). A replay that reached
  its end returns ``None`` (``replay_finished`` turns true).
"""

from __future__ import annotations

import datetime
import math
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from rig.drivers.base import (
    CameraSettings,
    DeviceDisconnected,
    DeviceError,
    DeviceNotFound,
    Frame,
)
from rig.drivers.streaming import StreamingCamera, int_tuple
from rig.errors import ConfigError

INSTALL_HINT = "depthai is not installed: run `pip install \"depthai>=3.0\"`"
REPLAY_PREFIX = "replay:"

#: Suite pixel format -> depthai ImgFrame.Type name.
FRAME_TYPES = {"Mono8": "GRAY8", "RGB8": "RGB888i"}
ISO_UNITY = 100
"""Sensitivity (ISO) taken as 0 dB of gain: gain_db = 20 log10(ISO / 100)."""


@dataclass(frozen=True)
class DepthAIOptions:
    """Options of :class:`DepthAICamera` (the ``**options`` of its constructor)."""

    socket: str = "CAM_A"
    """Camera board socket (``dai.CameraBoardSocket`` name)."""
    image_size: tuple[int, int] | None = None
    """(width, height) of the requested output; ``None``: 1280 x 800 (1280 x 720 for replays
    keeps the file's size)."""
    queue_size: int = 8
    """Host queue length; when full the oldest frame is dropped (a visible sequence gap)."""
    fsync_role: Literal["master", "slave"] | None = None
    """In ``free-run``: ``master`` drives the FSYNC line of other OAKs, ``slave`` follows one.
    ``line`` mode is always ``slave`` (the trigger box is the master)."""
    snapshot_trigger: bool = False
    """``line`` mode: one frame per FSYNC rising edge (``CameraControl.setExternalTrigger``;
    global-shutter sensors) instead of continuous streaming locked to FSYNC."""
    line_rate_hz: float = 30.0
    """``line`` mode, continuous: the sensor rate, set to the trigger box rate."""
    max_reconnection_attempts: int = 0
    """depthai's automatic reconnection (0: off; the recorder re-opens and resets ids)."""
    replay_video: str | None = None
    """A video file to replay on the host instead of a device (``dai.Pipeline(False)``)."""
    replay_loop: bool = False
    """Replay: start over at the end (sequence numbers keep counting)."""

    def __post_init__(self) -> None:
        if self.queue_size < 1:
            raise ConfigError(f"queue_size must be >= 1, got {self.queue_size}")
        if self.fsync_role not in (None, "master", "slave"):
            raise ConfigError(f"fsync_role must be 'master', 'slave' or None, got "
                              f"{self.fsync_role!r}")
        if not self.line_rate_hz > 0:
            raise ConfigError(f"line_rate_hz must be > 0, got {self.line_rate_hz}")


def _import_depthai(device: str):
    try:
        import depthai
    except ImportError as err:
        raise DeviceError(device, f"{INSTALL_HINT} ({err})") from err
    return depthai


def _ns(delta: datetime.timedelta) -> int:
    return (delta // datetime.timedelta(microseconds=1)) * 1000


def sync_plan(settings: CameraSettings, options: DepthAIOptions) -> tuple[str | None, str, bool]:
    """(``ExternalFrameSyncRole`` name or None, ``CameraControl.FrameSyncMode`` name, snapshot)
    for the settings: who drives FSYNC and how the sensor uses it."""
    if settings.trigger_source == "line":
        return "SLAVE", "INPUT", options.snapshot_trigger
    if options.fsync_role == "master":
        return "MASTER", "OUTPUT", False
    if options.fsync_role == "slave":
        return "SLAVE", "INPUT", False
    return None, "OFF", False


def apply_initial_control(control, settings: CameraSettings, options: DepthAIOptions,
                          dai) -> None:
    """Write exposure, sensitivity and frame sync into a ``dai.CameraControl`` (the Camera
    node's ``initialControl``)."""
    if settings.exposure_us is not None or settings.gain_db is not None:
        exposure = round(settings.exposure_us) if settings.exposure_us is not None else 10000
        iso = round(ISO_UNITY * 10 ** ((settings.gain_db or 0.0) / 20.0))
        control.setManualExposure(exposure, iso)
    _, mode, snapshot = sync_plan(settings, options)
    control.setFrameSyncMode(getattr(dai.CameraControl.FrameSyncMode, mode))
    if snapshot:
        control.setExternalTrigger(1, 0)  # one frame per rising edge, none discarded


class DepthAICamera(StreamingCamera):
    """One OAK camera socket (or a host-side replay); see the module docstring.

    ``device``: device id (MxId), IP address, USB name, or ``replay:<video file>``.
    ``options``: the fields of :class:`DepthAIOptions`. Start, read and the counters are
    :class:`~rig.drivers.streaming.StreamingCamera`'s; this class holds the depthai calls.
    """

    frame_id_bits = 64
    frame_id_skips_zero = False
    options_type = DepthAIOptions
    driver_label = "DepthAI"
    option_converters = {"image_size": int_tuple}

    def __init__(self, name: str, device: str, **options: Any) -> None:
        if device.startswith(REPLAY_PREFIX) and options.get("replay_video") is None:
            options["replay_video"] = device[len(REPLAY_PREFIX):]
        super().__init__(name, device, options)
        self._dai: Any = None
        self._device: Any = None
        self._pipeline: Any = None
        self._queue: Any = None
        self._opened = False
        self._finished = False
        self._configured = False
        self._image_size = self.options.image_size or (0, 0)
        self._serial: str | None = None

    # ------------------------------------------------------------------------- properties
    @property
    def serial(self) -> str | None:
        """The device id (MxId) once open."""
        return self._serial

    @property
    def pixel_format(self) -> str:
        return self._settings.pixel_format or "RGB8"

    @property
    def is_replay(self) -> bool:
        return self.options.replay_video is not None

    @property
    def replay_finished(self) -> bool:
        """A replay reached the end of its file (``read`` returns ``None`` from then on)."""
        return self._finished

    @property
    def is_connected(self) -> bool:
        if not self._opened:
            return False
        return self.is_replay or (self._device is not None and not self._device.isClosed())

    @property
    def dai_device(self) -> Any:
        """The ``dai.Device`` (``None`` for replays and when closed)."""
        return self._device

    # ------------------------------------------------------------------------- life cycle
    def open(self) -> None:
        """Connect to the device (replays: check the file)."""
        if self._opened and self.is_connected:
            return
        self.close()
        dai = self._dai = _import_depthai(self._name)
        if self.is_replay:
            path = Path(self.options.replay_video)
            if not path.is_file():
                raise DeviceNotFound(self._name, f"replay video {path} does not exist")
            self._serial = f"replay:{path.name}"
            self._opened = True
            return
        found, info = dai.Device.getDeviceByIdOrName(self.device)  # no connection, ~1.5 s
        try:
            if not found:
                raise RuntimeError("not found (device id, IP address or USB name)")
            device = dai.Device(info)
        except RuntimeError as err:
            seen = ", ".join(f"{d.getDeviceId()} ({d.name}, {d.state.name})"
                             for d in dai.Device.getAllAvailableDevices()) or "none"
            raise DeviceNotFound(self._name, f"cannot open OAK {self.device!r}: {err}; "
                                             f"devices seen: {seen}") from err
        device.setMaxReconnectionAttempts(self.options.max_reconnection_attempts)
        self._device, self._serial, self._opened = device, device.getDeviceId(), True

    def configure(self, settings: CameraSettings) -> None:
        """Check and keep the settings; depthai applies them when ``start`` builds the
        pipeline (exposure and gain as the Camera node's initial control)."""
        self._require_open("configure()")
        if self._pipeline is not None:
            raise DeviceError(self._name, "configure() while running; call stop() first")
        if settings.trigger_source == "software":
            raise ConfigError(f"camera {self._name!r}: DepthAI video streams have no software "
                              "trigger; use 'free-run', or 'line' (FSYNC from the trigger box)")
        fmt = settings.pixel_format or "RGB8"
        if fmt not in FRAME_TYPES:
            raise ConfigError(f"camera {self._name!r}: DepthAI outputs {list(FRAME_TYPES)}, "
                              f"not {fmt!r}")
        if settings.exposure_us is not None and not 1 <= settings.exposure_us <= 33000:
            raise ConfigError(f"camera {self._name!r}: exposure_us must be 1 .. 33000 "
                              f"(depthai's manual exposure range), got {settings.exposure_us}")
        if settings.gain_db is not None and not 0 <= settings.gain_db <= 20 * math.log10(16):
            raise ConfigError(f"camera {self._name!r}: gain_db must be 0 .. 24.1 dB (ISO 100 .."
                              f" 1600), got {settings.gain_db}")
        rate = (settings.frame_rate_hz if settings.trigger_source == "free-run"
                else self.options.line_rate_hz)
        self._settings = CameraSettings(
            exposure_us=settings.exposure_us, gain_db=settings.gain_db, pixel_format=fmt,
            trigger_source=settings.trigger_source, trigger_line=settings.trigger_line,
            frame_rate_hz=rate)
        self._configured = True

    # ------------------------------------------------------------------------- loop hooks
    def _is_open(self) -> bool:
        return self._opened

    def _active_stream(self) -> Any:
        return self._queue

    def _is_streaming(self) -> bool:
        return self._pipeline is not None

    def _open_stream(self) -> None:
        """Build the pipeline (Camera node, or ReplayVideo on the host) and start it."""
        if not self._configured:
            self.configure(self._settings)
        dai, s, opts = self._dai, self._settings, self.options
        assert s.pixel_format is not None and s.frame_rate_hz is not None  # configure() set them
        frame_type = getattr(dai.ImgFrame.Type, FRAME_TYPES[s.pixel_format])
        try:
            if self.is_replay:
                pipeline = dai.Pipeline(False)
                src = pipeline.create(dai.node.ReplayVideo)
                src.setReplayVideoFile(Path(opts.replay_video))
                src.setOutFrameType(frame_type)
                src.setLoop(opts.replay_loop)
                src.setFps(float(s.frame_rate_hz))
                if opts.image_size is not None:
                    src.setSize(*opts.image_size)
                out = src.out
            else:
                pipeline = dai.Pipeline(self._device)
                socket = getattr(dai.CameraBoardSocket, opts.socket)
                cam = pipeline.create(dai.node.Camera).build(socket,
                                                             sensorFps=float(s.frame_rate_hz))
                size = opts.image_size or (1280, 800)
                out = cam.requestOutput(size, type=frame_type, fps=float(s.frame_rate_hz))
                apply_initial_control(cam.initialControl, s, opts, dai)
                self._set_sync_role()
            queue = out.createOutputQueue(maxSize=opts.queue_size, blocking=False)
            pipeline.start()
        except RuntimeError as err:
            raise DeviceError(self._name, f"starting the pipeline failed: {err}") from err
        self._pipeline, self._queue, self._finished = pipeline, queue, False

    def _set_sync_role(self) -> None:
        role, _, _ = sync_plan(self._settings, self.options)
        if role is None:
            return
        ok, message = self._device.setExternalFrameSyncRole(
            getattr(self._dai.ExternalFrameSyncRole, role))
        if not ok:
            raise DeviceError(self._name, f"cannot make the device FSYNC {role.lower()}: "
                                          f"{message} (does this model have an FSYNC line?)")

    def _wait_for_buffer(self, queue, deadline: float):
        """The next message of the host queue."""
        if self._finished:
            return None
        try:
            msg = queue.get(datetime.timedelta(seconds=max(0.0, deadline - time.monotonic())))
        except (RuntimeError, self._dai.MessageQueue.QueueException) as err:
            if self.is_replay:  # no link to lose: the replay ended and closed its queue
                self._finished = True
                return None
            raise DeviceDisconnected(self._name, f"the frame queue failed ({err}); check the "
                                                 "cable / PoE link, then open(), configure() "
                                                 "and start()") from err
        if msg is None:
            if self._device is not None and self._device.isClosed():
                raise DeviceDisconnected(self._name, "the device closed (link lost); call "
                                                     "open(), configure() and start()")
        return msg

    def _to_frame(self, msg, host_ns: int) -> Frame:
        dai = self._dai
        seq = int(msg.getSequenceNum())
        step = self._ids.update(seq)
        image = np.asarray(msg.getFrame())
        if image.ndim == 3 and image.shape[2] == 1:
            image = image[:, :, 0]
        self._image_size = (int(msg.getWidth()), int(msg.getHeight()))
        start = dai.CameraExposureOffset.START
        extra: dict[str, Any] = {
            "host_timestamp_ns": _ns(msg.getTimestamp(start)),
            "exposure_us": _ns(msg.getExposureTime()) / 1000.0,
            "sensitivity_iso": int(msg.getSensitivity()),
            "instance_num": int(msg.getInstanceNum())}
        return self._frame(seq, step, np.ascontiguousarray(image),
                           _ns(msg.getTimestampDevice(start)), host_ns, **extra)

    def trigger_software(self) -> None:
        raise DeviceError(self._name, "DepthAI video streams have no software trigger")

    def stop(self) -> None:
        """Stop the pipeline (unread frames are dropped)."""
        pipeline, self._pipeline, self._queue = self._pipeline, None, None
        if pipeline is not None:
            try:
                pipeline.stop()
                pipeline.wait()
            except RuntimeError:
                pass  # the device is gone: nothing left to stop

    def close(self) -> None:
        self.stop()
        device, self._device = self._device, None
        self._opened = False
        if device is not None:
            try:
                device.close()
            except RuntimeError:
                pass  # already lost
