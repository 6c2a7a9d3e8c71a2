"""GigE Vision and USB3 Vision cameras through Aravis 0.8 (PyGObject), behind
:class:`rig.drivers.base.CameraDriver`.

Install (Debian/Ubuntu): ``STUDIO_ARAVIS=1 bash scripts/install_system_deps.sh`` (the apt packages
``aravis-tools gir1.2-aravis-0.8 libaravis-0.8-0 libgirepository1.0-dev libcairo2-dev``), then
``pip install "PyGObject<3.51"`` (the ``aravis`` extra). This module imports without them; Aravis
is imported by :meth:`AravisCamera.open`.

How the protocol maps (details in docs/drivers.md):

* ``device_frame_id``: the GVSP block id (16 bit, 1..65535, 0 skipped; 64 bit when the camera
  runs GigE Vision 2 extended ids or is a USB3 Vision camera, whose ids start at 0).
* ``device_timestamp_ns``: the buffer timestamp (the camera clock, converted to ns by Aravis).
  ``host_monotonic_ns``: ``time.monotonic_ns()`` when the buffer was popped; Aravis's own
  host time of the first packet (``CLOCK_REALTIME``) is in ``extra["host_realtime_ns"]``.
* ``status``: ``success`` -> OK, ``missing-packets`` / ``wrong-packet-id`` -> INCOMPLETE (the
  missing parts hold stale data of an earlier frame: Aravis does not clear buffers),
  ``timeout`` -> TIMEOUT, ``size-mismatch`` -> SIZE_MISMATCH, ``aborted`` -> ABORTED.
* A GigE frame whose leader packet was lost has no frame id and no timestamp (Aravis only sets
  them from the leader, and would otherwise leave the values of the buffer's previous frame).
  The driver clears both before it re-queues a buffer, so such frames are recognised, counted
  (``stats()["frames_unidentified"]``) and not delivered: they show as a frame-id gap.
* ``extra["frames_skipped"]``: frames the device counted since the previous delivered frame
  but the host never got (id gaps, wrap-corrected); ``stats()`` sums them.
* Disconnects: Aravis's ``control-lost`` signal (GVCP heartbeat lost, about 6 s after the
  camera went silent) makes ``read`` return the frames already on the host, then raise
  :class:`DeviceDisconnected`; ``is_connected`` turns false. Re-open to reconnect.
"""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass
from typing import Any

import numpy as np

from rig.drivers.base import (
    PIXEL_FORMATS,
    CameraSettings,
    DeviceDisconnected,
    DeviceError,
    DeviceNotFound,
    Frame,
    FrameIdUnwrapper,
    FrameStatus,
    frame_shape,
)
from rig.drivers.streaming import StreamingCamera, int_tuple
from rig.errors import ConfigError

INSTALL_HINT = ("Aravis is not installed: run `STUDIO_ARAVIS=1 bash scripts/install_system_deps.sh`"
                " (apt: aravis-tools gir1.2-aravis-0.8 libaravis-0.8-0 libgirepository1.0-dev "
                "libcairo2-dev), then `pip install \"PyGObject<3.51\"` (extra `aravis`)")

#: Aravis buffer status (``value_nick``) -> frame status. ``cleared`` / ``filling`` / ``unknown``
#: buffers were never filled and are not delivered.
STATUS_MAP: dict[str, FrameStatus] = {
    "success": FrameStatus.OK,
    "missing-packets": FrameStatus.INCOMPLETE,
    "wrong-packet-id": FrameStatus.INCOMPLETE,
    "timeout": FrameStatus.TIMEOUT,
    "size-mismatch": FrameStatus.SIZE_MISMATCH,
    "aborted": FrameStatus.ABORTED,
}

#: Stream counters ``stats()`` reads when the stream type has them (``get_statistics`` differs
#: between stream types, so the names are looked up one by one).
STREAM_INFOS = ("n_completed_buffers", "n_failures", "n_underruns", "n_timeouts", "n_aborted",
                "n_missing_frames", "n_size_mismatch_errors", "n_received_packets",
                "n_missing_packets", "n_error_packets", "n_ignored_packets", "n_resend_requests",
                "n_resent_packets", "n_duplicated_packets", "n_transferred_bytes")

_discovery_lock = threading.Lock()
_discovery_state: dict[str, Any] = {"time": float("-inf"), "interfaces": None}
"""Monotonic time of the last ``Aravis.update_device_list()`` and the interfaces enabled then."""


@dataclass(frozen=True)
class AravisOptions:
    """Options of :class:`AravisCamera` (the ``**options`` of its constructor)."""

    n_buffers: int = 16
    """Buffers in the stream pool: frames the host can hold before the stream under-runs
    (50 fps: 16 buffers = 0.32 s of reader stall)."""
    interfaces: tuple[str, ...] | None = None
    """Aravis interfaces to enable, e.g. ``("Fake",)`` for the in-process fake camera
    ``Fake_1``; ``None`` keeps Aravis's defaults (GigEVision, USB3Vision). Process-wide."""
    region: tuple[int, int, int, int] | None = None
    """Sensor region ``(x, y, width, height)`` in pixels; ``None`` keeps the device's."""
    packet_size_bytes: int | None = None
    """GigE packet size (9000 with jumbo frames); ``None`` keeps the camera's."""
    packet_resend: bool = True
    """Ask a GigE camera to resend lost packets."""
    packet_timeout_ms: float = 20.0
    """GigE: how long a missing packet is waited for before a resend request."""
    frame_retention_ms: float = 100.0
    """GigE: how long an incomplete frame is kept waiting for its packets."""
    socket_buffer_bytes: int | None = None
    """GigE receive socket buffer; ``None``: Aravis's automatic size."""
    trigger_activation: str = "RisingEdge"
    """Edge of the trigger line that starts an exposure (where the camera has the feature)."""
    discovery_max_age_s: float = 10.0
    """Reuse a device list younger than this (a GigE discovery takes about 1 s)."""

    def __post_init__(self) -> None:
        if self.n_buffers < 2:
            raise ConfigError(f"n_buffers must be >= 2, got {self.n_buffers}")
        if self.region is not None and (len(self.region) != 4 or min(self.region[2:]) <= 0):
            raise ConfigError(f"region must be (x, y, width, height) with width, height > 0, "
                              f"got {self.region}")


def _import_aravis(device: str):
    try:
        import gi
        gi.require_version("Aravis", "0.8")
        from gi.repository import Aravis, GLib
    except (ImportError, ValueError) as err:
        raise DeviceError(device, f"{INSTALL_HINT} ({err})") from err
    return Aravis, GLib


def list_devices(interfaces: tuple[str, ...] | None = None, *,
                 max_age_s: float = 0.0) -> list[dict[str, str]]:
    """The devices Aravis sees: ``[{"id", "serial", "address", "physical_id", "protocol",
    "model", "vendor"}, ...]``. Refreshes the device list when it is older than ``max_age_s``."""
    aravis, _ = _import_aravis("aravis")
    with _discovery_lock:
        changed = False
        if interfaces is not None and set(interfaces) != _discovery_state["interfaces"]:
            known = [aravis.get_interface_id(i) for i in range(aravis.get_n_interfaces())]
            unknown = sorted(set(interfaces) - set(known))
            if unknown:
                raise ConfigError(f"unknown Aravis interfaces {unknown}; known: {known}")
            for iface in known:
                if iface in interfaces:
                    aravis.enable_interface(iface)
                else:
                    aravis.disable_interface(iface)
            _discovery_state["interfaces"] = set(interfaces)
            changed = True
        if changed or time.monotonic() - _discovery_state["time"] > max_age_s:
            aravis.update_device_list()
            _discovery_state["time"] = time.monotonic()
        return [{"id": aravis.get_device_id(i) or "",
                 "serial": aravis.get_device_serial_nbr(i) or "",
                 "address": aravis.get_device_address(i) or "",
                 "physical_id": aravis.get_device_physical_id(i) or "",
                 "protocol": aravis.get_device_protocol(i) or "",
                 "model": aravis.get_device_model(i) or "",
                 "vendor": aravis.get_device_vendor(i) or ""}
                for i in range(aravis.get_n_devices())]


def _find(devices: list[dict[str, str]], device: str) -> dict[str, str] | None:
    for key in ("id", "serial", "address", "physical_id"):
        for d in devices:
            if d[key] and d[key] == device:
                return d
    return None


class AravisCamera(StreamingCamera):
    """A GigE Vision / USB3 Vision camera through Aravis; see the module docstring.

    ``device``: the Aravis device id (``Basler-21234567``, ``Aravis-Fake-GV01``), the serial
    number, the IP address or the MAC. ``options``: the fields of :class:`AravisOptions`.
    Start, read and the counters are :class:`~rig.drivers.streaming.StreamingCamera`'s; this
    class holds the Aravis calls.
    """

    options_type = AravisOptions
    driver_label = "Aravis"
    option_converters = {"interfaces": tuple, "region": int_tuple}
    counter_names = ("frames_delivered", "frames_incomplete", "frames_unidentified",
                     "frames_skipped", "frames_undelivered")
    frames_survive_link_loss = True
    link_lost_advice = "control of the camera was lost; call open(), configure() and start()"

    def __init__(self, name: str, device: str, **options: Any) -> None:
        # until open() asks the camera: 16-bit GigE ids, 0 skipped and marking "no leader"
        self._bits, self._skips_zero, self._zero_marks_unknown = 16, True, True
        super().__init__(name, device, options)
        self._aravis: Any = None
        self._glib: Any = None
        self._cam: Any = None
        self._stream: Any = None
        self._info: dict[str, str] = {}
        self._lost = threading.Event()
        self._acquiring = False
        self._settings = CameraSettings(trigger_source="free-run", trigger_line=None,
                                        frame_rate_hz=1.0)
        self._pixel_format = ""
        self._unidentified_since = 0

    # ------------------------------------------------------------------------- properties
    @property
    def serial(self) -> str | None:
        return self._info.get("serial") or None

    @property
    def pixel_format(self) -> str:
        return self._pixel_format

    @property  # the device tells the width (read-only; the base declares the attribute)
    def frame_id_bits(self) -> int:  # type: ignore[override]
        return self._bits

    @property
    def frame_id_skips_zero(self) -> bool:  # type: ignore[override]
        return self._skips_zero

    @property
    def is_connected(self) -> bool:
        return self._cam is not None and not self._lost.is_set()

    @property
    def aravis_camera(self) -> Any:
        """The underlying ``Aravis.Camera`` (``None`` when closed), for vendor features."""
        return self._cam

    # ------------------------------------------------------------------------- helpers
    def _call(self, what: str, fn, *args):
        """Run an Aravis call; GLib errors become DeviceError (DeviceDisconnected once the
        control channel is lost)."""
        try:
            return fn(*args)
        except self._glib.Error as err:
            cls = DeviceDisconnected if self._lost.is_set() else DeviceError
            raise cls(self._name, f"{what} failed: {err.message}") from err

    def _on_control_lost(self, *_args) -> None:  # Aravis heartbeat thread
        self._lost.set()

    # ------------------------------------------------------------------------- life cycle
    def open(self) -> None:
        """Find the device (one shared discovery), connect and take control of it."""
        if self._cam is not None and not self._lost.is_set():
            return
        self.close()
        self._aravis, self._glib = _import_aravis(self._name)
        opts = self.options
        devices = list_devices(opts.interfaces, max_age_s=opts.discovery_max_age_s)
        info = _find(devices, self.device)
        if info is None:  # plugged in since the last discovery?
            devices = list_devices(None, max_age_s=0.0)
            info = _find(devices, self.device)
        if info is None:
            seen = ", ".join(f"{d['id']} (serial {d['serial']}, {d['address']})"
                             for d in devices) or "none"
            raise DeviceNotFound(self._name, f"no Aravis device matches {self.device!r} (id, "
                                             f"serial, address or MAC); devices seen: {seen}")
        try:
            with _discovery_lock:
                cam = self._aravis.Camera.new(info["id"])
        except self._glib.Error as err:
            raise DeviceError(self._name, f"cannot open {info['id']}: {err.message} (is another "
                                          "program controlling the camera?)") from err
        self._lost.clear()
        self._cam, self._info = cam, info
        self._reset_counters()
        cam.get_device().connect("control-lost", self._on_control_lost)
        self._frame_id_mode()
        if opts.region is not None:
            x, y, w, h = opts.region
            self._call("setting the region", cam.set_region, x, y, w, h)
        if opts.packet_size_bytes is not None and cam.is_gv_device():
            self._call("setting the packet size", cam.gv_set_packet_size, opts.packet_size_bytes)
        self._read_format()

    def _frame_id_mode(self) -> None:
        cam = self._cam
        if cam.is_uv_device():  # USB3 Vision block ids: 64 bit, from 0
            self._bits, self._skips_zero, self._zero_marks_unknown = 64, False, False
        elif (cam.is_feature_available("GevGVSPExtendedIDMode")
              and cam.get_string("GevGVSPExtendedIDMode") == "On"):
            self._bits, self._skips_zero, self._zero_marks_unknown = 64, True, True
        else:
            self._bits, self._skips_zero, self._zero_marks_unknown = 16, True, True
        self._ids = FrameIdUnwrapper(self._bits, self._skips_zero, device=self._name)

    def _read_format(self) -> None:
        region = self._call("reading the region", self._cam.get_region)
        self._image_size = (int(region.width), int(region.height))
        self._pixel_format = self._call("reading the pixel format",
                                        self._cam.get_pixel_format_as_string)

    def configure(self, settings: CameraSettings) -> None:
        """Exposure, gain, pixel format and trigger (``None`` fields keep the device's value).

        ``line``: TriggerSelector=FrameStart, TriggerMode=On, TriggerSource=<line>,
        TriggerActivation=<option>; ``software``: the same with TriggerSource=Software;
        ``free-run``: every trigger off and AcquisitionFrameRate=<frame_rate_hz>.
        """
        self._require_open("configure()")
        if self._acquiring:
            raise DeviceError(self._name, "configure() while acquiring; call stop() first")
        cam = self._cam
        if settings.pixel_format is not None:
            avail = list(cam.dup_available_pixel_formats_as_strings() or [])
            if settings.pixel_format not in avail:
                raise ConfigError(f"camera {self._name!r}: pixel format {settings.pixel_format!r}"
                                  f" not offered by the device; it offers {avail}")
            self._call("setting the pixel format", cam.set_pixel_format_from_string,
                       settings.pixel_format)
        if settings.exposure_us is not None:
            if cam.is_exposure_auto_available():
                self._call("turning auto exposure off", cam.set_exposure_time_auto,
                           self._aravis.Auto.OFF)
            self._check_bounds("exposure_us", settings.exposure_us,
                               cam.get_exposure_time_bounds())
            self._call("setting the exposure", cam.set_exposure_time, float(settings.exposure_us))
        if settings.gain_db is not None:
            if cam.is_gain_auto_available():
                self._call("turning auto gain off", cam.set_gain_auto, self._aravis.Auto.OFF)
            self._check_bounds("gain_db", settings.gain_db, cam.get_gain_bounds())
            self._call("setting the gain", cam.set_gain, float(settings.gain_db))
        self._configure_trigger(settings)
        self._read_format()
        self._settings = CameraSettings(
            exposure_us=self._call("reading the exposure", cam.get_exposure_time),
            gain_db=self._call("reading the gain", cam.get_gain) if cam.is_gain_available()
            else None,
            pixel_format=self._pixel_format if self._pixel_format in PIXEL_FORMATS else None,
            trigger_source=settings.trigger_source, trigger_line=settings.trigger_line,
            frame_rate_hz=(self._call("reading the frame rate", cam.get_frame_rate)
                           if settings.trigger_source == "free-run" else None))

    def _check_bounds(self, field: str, value: float, bounds) -> None:
        lo, hi = float(bounds[0]), float(bounds[1])
        if not lo <= value <= hi:
            raise ConfigError(f"camera {self._name!r}: {field} {value:g} is outside the device's "
                              f"range {lo:g} .. {hi:g}")

    def _set_enum(self, feature: str, value: str) -> None:
        avail = list(self._cam.dup_available_enumerations_as_strings(feature) or [])
        if value not in avail:
            raise ConfigError(f"camera {self._name!r}: {feature} {value!r} is not offered by the "
                              f"device; it offers {avail}")
        self._call(f"setting {feature}={value}", self._cam.set_string, feature, value)

    def _configure_trigger(self, settings: CameraSettings) -> None:
        cam = self._cam
        self._call("clearing the triggers", cam.clear_triggers)
        if settings.trigger_source == "free-run":
            bounds = cam.get_frame_rate_bounds()
            assert settings.frame_rate_hz is not None  # CameraSettings: free-run needs a rate
            self._check_bounds("frame_rate_hz", settings.frame_rate_hz, bounds)
            self._call("setting the frame rate", cam.set_frame_rate, float(settings.frame_rate_hz))
            return
        source = "Software" if settings.trigger_source == "software" else settings.trigger_line
        if not source:
            raise ConfigError(f"camera {self._name!r}: trigger_source 'line' needs trigger_line "
                              "(e.g. 'Line0')")
        self._set_enum("TriggerSelector", "FrameStart")
        self._set_enum("TriggerMode", "On")
        self._set_enum("TriggerSource", source)
        if source != "Software" and cam.is_feature_available("TriggerActivation"):
            self._set_enum("TriggerActivation", self.options.trigger_activation)

    # ------------------------------------------------------------------------- loop hooks
    def _is_open(self) -> bool:
        return self._cam is not None

    def _link_lost(self) -> bool:
        return self._lost.is_set()

    def _active_stream(self) -> Any:
        return self._stream

    def _is_streaming(self) -> bool:
        return self._acquiring

    def _open_stream(self) -> None:
        """A fresh stream with ``n_buffers`` queued buffers (AcquisitionStart follows)."""
        aravis, cam, opts = self._aravis, self._cam, self.options
        self._read_format()
        if self._pixel_format not in PIXEL_FORMATS:
            raise DeviceError(self._name, f"pixel format {self._pixel_format!r} is not handled;"
                                          f" configure one of {', '.join(PIXEL_FORMATS)}")
        self._stream = None  # the previous stream's unread frames are dropped
        self._call("setting continuous acquisition", cam.set_acquisition_mode,
                   aravis.AcquisitionMode.CONTINUOUS)
        stream = self._call("creating the stream", cam.create_stream, None, None)
        if stream is None:
            raise DeviceError(self._name, "Aravis could not create a stream (check the network "
                                          "interface and firewall for GigE cameras)")
        if isinstance(stream, aravis.GvStream):
            resend = (aravis.GvStreamPacketResend.ALWAYS if opts.packet_resend
                      else aravis.GvStreamPacketResend.NEVER)
            stream.set_property("packet-resend", resend)
            stream.set_property("packet-timeout", round(opts.packet_timeout_ms * 1000))
            stream.set_property("frame-retention", round(opts.frame_retention_ms * 1000))
            if opts.socket_buffer_bytes is not None:
                stream.set_property("socket-buffer", aravis.GvStreamSocketBuffer.FIXED)
                stream.set_property("socket-buffer-size", opts.socket_buffer_bytes)
        payload = self._call("reading the payload size", cam.get_payload)
        for _ in range(opts.n_buffers):
            buf = aravis.Buffer.new_allocate(payload)
            self._clear_ids(buf)
            stream.push_buffer(buf)
        self._stream = stream
        self._unidentified_since = 0

    def _begin_streaming(self) -> None:
        self._call("starting the acquisition", self._cam.start_acquisition)
        self._acquiring = True

    def _clear_ids(self, buf) -> None:
        if self._zero_marks_unknown:  # 0 is no valid GigE id: marks "the leader never came"
            buf.set_frame_id(0)
            buf.set_timestamp(0)

    def _wait_for_buffer(self, stream, deadline: float):
        while True:
            if self._lost.is_set():
                buf = stream.try_pop_buffer()  # frames already on the host come first
                if buf is None:
                    raise DeviceDisconnected(self._name, "control of the camera was lost "
                                             "(no GVCP heartbeat reply); check cable and power,"
                                             " then call open(), configure() and start()")
            else:
                left_us = max(0, round((deadline - time.monotonic()) * 1e6))
                # wake up at least every 0.2 s to notice a lost control channel
                buf = stream.timeout_pop_buffer(min(left_us, 200_000))
            if buf is not None or time.monotonic() >= deadline:
                return buf

    def _requeue(self, stream, buf) -> None:
        self._clear_ids(buf)
        stream.push_buffer(buf)

    def _to_frame(self, buf, host_ns: int) -> Frame | None:
        nick = buf.get_status().value_nick
        status = STATUS_MAP.get(nick)
        if status is None:  # cleared / filling / unknown: never filled
            self._counts["frames_undelivered"] += 1
            return None
        frame_id = int(buf.get_frame_id())
        if frame_id == 0 and self._zero_marks_unknown:
            self._counts["frames_unidentified"] += 1
            self._unidentified_since += 1
            return None
        step = self._ids.update(frame_id)
        image, status = self._image(buf, status)
        extra: dict[str, Any] = {"host_realtime_ns": int(buf.get_system_timestamp()),
                                 "aravis_status": nick}
        if self._unidentified_since:
            extra["frames_unidentified"] = self._unidentified_since
            self._unidentified_since = 0
        return self._frame(frame_id, step, image, int(buf.get_timestamp()), host_ns, status,
                           **extra)

    def _image(self, buf, status: FrameStatus) -> tuple[np.ndarray, FrameStatus]:
        """(H, W), (H, W, 3) or (H, W, 2) pixels of ``buf`` (:func:`~rig.drivers.base
        .frame_shape`); zeros with SIZE_MISMATCH if they do not fit."""
        fmt = self._pixel_format
        dtype, channels = PIXEL_FORMATS.get(fmt, (np.uint8, 1))
        w, h = self._image_size
        shape = frame_shape(fmt, (w, h)) if fmt in PIXEL_FORMATS else (h, w)
        nbytes = w * h * channels * np.dtype(dtype).itemsize
        # get_image_data() is empty for damaged frames; the raw buffer holds what arrived
        data = buf.get_image_data() if status is FrameStatus.OK else buf.get_data()
        if fmt not in PIXEL_FORMATS or data is None or len(data) < nbytes:
            if status is FrameStatus.OK:
                status = FrameStatus.SIZE_MISMATCH
            return np.zeros(shape, dtype), status
        if status is FrameStatus.OK and (buf.get_image_width(), buf.get_image_height()) != (w, h):
            return np.zeros(shape, dtype), FrameStatus.SIZE_MISMATCH
        return np.frombuffer(data, dtype, count=nbytes // np.dtype(dtype).itemsize
                             ).reshape(shape), status

    def trigger_software(self) -> None:
        """One TriggerSoftware command (``trigger_source='software'``, started camera)."""
        self._require_open("trigger_software()")
        if not self._acquiring or self._settings.trigger_source != "software":
            raise DeviceError(self._name, "trigger_software() needs trigger_source='software' "
                                          "and a started camera")
        self._call("the software trigger", self._cam.software_trigger)

    def stop(self) -> None:
        """AcquisitionStop; frames already on the host can still be read until ``start``."""
        if self._cam is None or not self._acquiring:
            self._acquiring = False
            return
        self._acquiring = False
        if not self._lost.is_set():
            self._call("stopping the acquisition", self._cam.stop_acquisition)

    def close(self) -> None:
        """Stop, drop the stream and release the camera (GigE: leave control)."""
        if self._cam is not None:
            try:
                self.stop()
            except DeviceError:
                pass  # the link is gone: nothing to stop
        held = [self._stream, self._cam]
        self._cam = self._stream = None
        self._acquiring = False
        if held[1] is not None and self._lost.is_set():
            # releasing a GigE stream and camera writes to the camera with retries (seconds
            # when it is gone): let the last references drop in a background thread
            threading.Thread(target=held.clear, name=f"{self._name}-release",
                             daemon=True).start()
        else:
            held.clear()  # stream first: it stops its thread before the device goes

    # ------------------------------------------------------------------------- statistics
    def stats(self) -> dict[str, int]:
        """Driver counters (``frames_delivered``, ``frames_incomplete`` (any status but OK),
        ``frames_unidentified`` (leader lost, not delivered), ``frames_skipped`` (frame-id
        gaps), ``frames_undelivered``) since the last ``start``, plus the counters of that
        start's Aravis stream (:data:`STREAM_INFOS`, those the stream type has)."""
        out = super().stats()
        stream = self._stream
        if stream is not None:
            names = {stream.get_info_name(i) for i in range(stream.get_n_infos())}
            for key in STREAM_INFOS:
                if key in names:
                    out[key] = int(stream.get_info_uint64_by_name(key))
        return out
