"""V4L2 (UVC webcams, CSI and industrial USB cameras on Linux) through linuxpy, behind
:class:`rig.drivers.base.CameraDriver`.

Install: ``pip install linuxpy`` (the optional ``v4l2`` extra; linuxpy is GPL-3.0, which is why
it is not a core dependency). This module imports without it; linuxpy is imported by
:meth:`V4L2Camera.open`.

How the protocol maps (details in docs/drivers.md):

* ``device_frame_id``: the driver's 32-bit buffer ``sequence`` (0 at STREAMON, wraps to 0).
  A frame the driver lost (no free buffer, USB bandwidth) still uses up its number, so gaps
  show as ``extra["frames_skipped"]`` and in ``stats()``.
* ``device_timestamp_ns``: the buffer timestamp, microsecond resolution. V4L2 drivers stamp with
  the host's ``CLOCK_MONOTONIC`` (flag TIMESTAMP_MONOTONIC; ``extra["timestamp_clock"]``), the
  clock of ``time.monotonic_ns()``, at the start of exposure or the end of the frame
  (``extra["timestamp_source"]``: ``start-of-exposure`` / ``end-of-frame``); with the monotonic
  clock it is also ``extra["host_timestamp_ns"]``, by which the recorder places the frames of
  a free-running camera among the trigger pulses.
* ``status``: V4L2_BUF_FLAG_ERROR -> INCOMPLETE, fewer bytes than the format's image size ->
  SIZE_MISMATCH, else OK.
* Pixel formats: GREY, Y16, RGGB/GRBG/GBRG/BA81, RG16, RGB3, YUYV map to Mono8, Mono16, Bayer*8,
  BayerRG16, RGB8, YUV422_8 (a webcam's raw 4:2:2, kept as it arrives: the keyer rebuilds its
  chroma from the full-resolution luma); MJPG (a webcam's compressed mode) is decoded by
  FFmpeg (PyAV) to YUV422_8 too, its luma and chroma samples as the JPEG holds them
  (:func:`mjpeg_to_yuv422`), and the stream says it came as ``mjpeg``
  (:attr:`V4L2Camera.delivered_codec`: the keyer models its coding error).
* Triggers: V4L2 has none. ``free-run`` sets the frame interval (S_PARM); ``line`` is accepted
  only with ``externally_triggered=True`` (the camera was wired to the trigger box and set to
  external-trigger mode with its vendor tool); ``software`` is refused.
* Disconnects: ENODEV / ENXIO / EIO from the driver -> :class:`DeviceDisconnected`.
"""

from __future__ import annotations

import errno
import os
import select
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rig.drivers.base import (
    PIXEL_FORMATS,
    CameraSettings,
    DeviceDisconnected,
    DeviceError,
    DeviceNotFound,
    Frame,
    FrameStatus,
    frame_shape,
)
from rig.drivers.streaming import StreamingCamera, int_tuple
from rig.errors import ConfigError

INSTALL_HINT = ("linuxpy is not installed: run `pip install linuxpy` (the optional `v4l2` extra; "
                "GPL-3.0)")

#: Suite pixel format -> V4L2 fourcc delivered as is.
FOURCC: dict[str, str] = {"Mono8": "GREY", "Mono16": "Y16 ", "BayerRG8": "RGGB",
                          "BayerGR8": "GRBG", "BayerGB8": "GBRG", "BayerBG8": "BA81",
                          "BayerRG16": "RG16", "RGB8": "RGB3", "YUV422_8": "YUYV"}
DIRECT = {v: k for k, v in FOURCC.items()}
CONVERTED = ("MJPG",)
"""Fourccs decoded on the host (to YUV422_8: :func:`mjpeg_to_yuv422`)."""

DISCONNECT_ERRNOS = (errno.ENODEV, errno.ENXIO, errno.EIO)
BUF_FLAG_ERROR = 0x40
TIMESTAMP_MASK, TIMESTAMP_MONOTONIC, TIMESTAMP_COPY = 0xE000, 0x2000, 0x4000
TSTAMP_SRC_MASK, TSTAMP_SRC_SOE = 0x70000, 0x10000
CID_GAIN, CID_EXPOSURE_AUTO, CID_EXPOSURE_ABSOLUTE = 0x00980913, 0x009A0901, 0x009A0902
EXPOSURE_MANUAL = 1
"""V4L2_EXPOSURE_MANUAL in the EXPOSURE_AUTO menu."""
EXPOSURE_UNIT_US = 100.0
"""V4L2_CID_EXPOSURE_ABSOLUTE counts 100 us units."""


@dataclass(frozen=True)
class V4L2Options:
    """Options of :class:`V4L2Camera` (the ``**options`` of its constructor)."""

    image_size: tuple[int, int] | None = None
    """(width, height) to request; ``None`` keeps the device's."""
    fourcc: str | None = None
    """V4L2 format to request when ``CameraSettings.pixel_format`` is ``None`` (e.g. ``YUYV``
    or ``MJPG`` for webcams, both delivered as ``YUV422_8``); ``None`` keeps the device's."""
    n_buffers: int = 8
    """MMAP buffers: frames the driver can hold before it drops (at 50 fps, 8 = 0.16 s)."""
    externally_triggered: bool = False
    """The camera is wired to the trigger box and in external-trigger mode (set with its
    vendor tool): ``trigger_source='line'`` is then accepted and only streams."""
    gain_units_per_db: float | None = None
    """V4L2 gain is in driver units: the conversion for ``gain_db`` (``None``: refuse gain)."""

    def __post_init__(self) -> None:
        if self.n_buffers < 2:
            raise ConfigError(f"n_buffers must be >= 2, got {self.n_buffers}")
        if self.fourcc is not None and self.fourcc not in (*DIRECT, *CONVERTED):
            raise ConfigError(f"unsupported fourcc {self.fourcc!r}; supported: "
                              f"{', '.join(repr(f) for f in (*DIRECT, *CONVERTED))}")


def mjpeg_to_yuv422(jpeg: bytes, decoder=None) -> np.ndarray | None:
    """(H, W, 2) ``YUV422_8`` of one MJPG frame (a JPEG), or None when it does not decode.

    FFmpeg's decoder (PyAV; ``decoder`` an ``av.CodecContext`` for ``mjpeg`` to reuse) gives
    the JPEG's own planes; swscale packs them as YUYV in BT.601 limited range. A webcam's
    JPEG is 4:2:2, whose chroma samples are then carried over one for one (swscale
    interpolates a 4:2:0 JPEG's chroma rows and filters a 4:4:4 one's pairs). Unlike
    libjpeg's decode (OpenCV), which interpolates the chroma, this keeps the luma the keyer
    rebuilds the chroma from (docs/keying.md)."""
    import av

    dec = decoder if decoder is not None else av.CodecContext.create("mjpeg", "r")
    try:
        frames = dec.decode(av.Packet(jpeg))
    except av.error.FFmpegError:
        return None
    if not frames:
        return None
    frame = frames[0]
    packed = frame.reformat(format="yuyv422", dst_color_range=1)  # 1: MPEG (limited) range
    plane = packed.planes[0]
    h, w = packed.height, packed.width
    rows = np.frombuffer(plane, np.uint8).reshape(h, plane.line_size)[:, :2 * w]
    return np.ascontiguousarray(rows).reshape(h, w, 2)


def _import_linuxpy(device: str):
    try:
        from linuxpy.video import device as v4l2
    except ImportError as err:
        raise DeviceError(device, f"{INSTALL_HINT} ({err})") from err
    return v4l2


def _fourcc_str(code: int) -> str:
    return "".join(chr(code >> (8 * i) & 0xFF) for i in range(4))


class V4L2Camera(StreamingCamera):
    """A V4L2 capture device through linuxpy's MMAP streaming; see the module docstring.

    ``device``: ``/dev/videoN`` or a stable ``/dev/v4l/by-id/...`` path (which names the serial).
    ``options``: the fields of :class:`V4L2Options`. Start, read and the counters are
    :class:`~rig.drivers.streaming.StreamingCamera`'s; this class holds the V4L2 calls.
    """

    frame_id_bits = 32
    frame_id_skips_zero = False
    options_type = V4L2Options
    driver_label = "V4L2"
    option_converters = {"image_size": int_tuple}
    counter_names = ("frames_delivered", "frames_incomplete", "frames_skipped")
    link_lost_advice = "the device is gone; call open()"

    def __init__(self, name: str, device: str, **options: Any) -> None:
        super().__init__(name, device, options)
        self._v4l2: Any = None
        self._dev: Any = None
        self._capture: Any = None
        self._connected = False
        self._fourcc = ""
        self._sizeimage = 0
        self._bytes_per_line = 0
        self._card = ""
        self._bus_info = ""
        self._mjpeg: Any = None  # the MJPEG decoder (PyAV), made on first use

    # ------------------------------------------------------------------------- properties
    @property
    def serial(self) -> str | None:
        """The by-id name when opened through ``/dev/v4l/by-id``, else the bus position."""
        if "/by-id/" in self.device:
            return Path(self.device).name
        return self._bus_info or None

    @property
    def pixel_format(self) -> str:
        return DIRECT.get(self._fourcc, "YUV422_8" if self._fourcc in CONVERTED else self._fourcc)

    @property
    def fourcc(self) -> str:
        """The V4L2 format the device delivers."""
        return self._fourcc

    @property
    def delivered_codec(self) -> str | None:
        """``mjpeg`` when the device sends MJPG (decoded here: the JPEG's coding error is in
        the pixels, ``CameraInfo.delivered_codec``), else None."""
        return "mjpeg" if self._fourcc == "MJPG" else None

    @property
    def is_connected(self) -> bool:
        return self._dev is not None and self._connected

    @property
    def linuxpy_device(self) -> Any:
        """The underlying ``linuxpy.video.device.Device`` (``None`` when closed)."""
        return self._dev

    # ------------------------------------------------------------------------- helpers
    def _call(self, what: str, fn, *args):
        try:
            return fn(*args)
        except OSError as err:
            raise self._error(what, err) from err

    def _error(self, what: str, err: OSError) -> DeviceError:
        """The typed error for a failed system call (ENODEV & co.: the device is gone)."""
        if err.errno in DISCONNECT_ERRNOS:
            self._connected = False
            return DeviceDisconnected(self._name, f"{what}: {os.strerror(err.errno)} (device "
                                      "gone?); re-plug it, then open(), configure() and start()")
        return DeviceError(self._name, f"{what} failed: {err}")

    # ------------------------------------------------------------------------- loop hooks
    def _is_open(self) -> bool:
        return self._dev is not None

    def _link_lost(self) -> bool:
        return not self._connected

    def _active_stream(self) -> Any:
        return self._capture

    # ------------------------------------------------------------------------- life cycle
    def open(self) -> None:
        """Open the node and check it is a streaming capture device."""
        if self._dev is not None and self._connected:
            return
        self.close()
        v4l2 = self._v4l2 = _import_linuxpy(self._name)
        if not os.path.exists(self.device):
            nodes = sorted(str(p) for p in Path("/dev").glob("video*"))
            raise DeviceNotFound(self._name, f"{self.device} does not exist; video nodes: "
                                             f"{', '.join(nodes) or 'none'}")
        dev = v4l2.Device(self.device)
        self._call(f"opening {self.device}", dev.open)
        self._dev, self._connected = dev, True
        caps = self._call("QUERYCAP", lambda: dev.info.device_capabilities)
        need = v4l2.Capability.VIDEO_CAPTURE | v4l2.Capability.STREAMING
        if need & caps != need:
            self.close()
            raise DeviceError(self._name, f"{self.device} is not a streaming capture device "
                                          f"(capabilities {caps!r})")
        self._card, self._bus_info = dev.info.card, dev.info.bus_info
        self._read_format()

    def _read_format(self) -> None:
        fmt = self._call("G_FMT", self._dev.get_format, self._v4l2.BufferType.VIDEO_CAPTURE)
        self._image_size = (int(fmt.width), int(fmt.height))
        self._fourcc = _fourcc_str(int(fmt.pixel_format))
        self._sizeimage, self._bytes_per_line = int(fmt.size), int(fmt.bytes_per_line)

    def formats(self) -> list[str]:
        """The fourccs the device offers (ENUM_FMT)."""
        self._require_open("formats()")
        return [_fourcc_str(int(f.pixel_format)) for f in
                self._call("ENUM_FMT", lambda: self._dev.info.formats)]

    def configure(self, settings: CameraSettings) -> None:
        """Format (S_FMT), frame interval (S_PARM) and exposure / gain controls (S_CTRL)."""
        self._require_open("configure()")
        if self._capture is not None:
            raise DeviceError(self._name, "configure() while streaming; call stop() first")
        v4l2, dev, opts = self._v4l2, self._dev, self.options
        if settings.trigger_source == "software":
            raise ConfigError(f"camera {self._name!r}: V4L2 has no software trigger; use "
                              "'free-run', or 'line' with externally_triggered=True")
        if settings.trigger_source == "line" and not opts.externally_triggered:
            raise ConfigError(f"camera {self._name!r}: V4L2 cannot configure a trigger line; "
                              "set the camera to external trigger with its vendor tool and pass "
                              "externally_triggered=True, or use 'free-run'")
        want = FOURCC.get(settings.pixel_format) if settings.pixel_format else opts.fourcc
        if settings.pixel_format is not None and want is None:
            raise ConfigError(f"camera {self._name!r}: no V4L2 format for "
                              f"{settings.pixel_format!r}")
        if want is not None or opts.image_size is not None:
            offered = self.formats()
            code = want or self._fourcc
            if code not in offered:
                raise ConfigError(f"camera {self._name!r}: format {code!r} not offered; the "
                                  f"device offers {offered}")
            w, h = opts.image_size or self._image_size
            self._call("S_FMT", dev.set_format, v4l2.BufferType.VIDEO_CAPTURE, w, h, code)
            self._read_format()
            if self._fourcc != code or (opts.image_size and self._image_size != opts.image_size):
                raise ConfigError(f"camera {self._name!r}: asked for {code} {w}x{h}, the driver "
                                  f"chose {self._fourcc} {self._image_size[0]}x"
                                  f"{self._image_size[1]}")
        rate = None
        if settings.trigger_source == "free-run":
            self._call("S_PARM", dev.set_fps, v4l2.BufferType.VIDEO_CAPTURE,
                       settings.frame_rate_hz)
            rate = float(self._call("G_PARM", dev.get_fps, v4l2.BufferType.VIDEO_CAPTURE))
        exposure_us = gain_db = None
        controls = self._controls()
        if settings.exposure_us is not None:
            if CID_EXPOSURE_ABSOLUTE not in controls:
                raise ConfigError(f"camera {self._name!r}: the driver has no exposure control")
            if CID_EXPOSURE_AUTO in controls:
                self._set_control(controls, CID_EXPOSURE_AUTO, EXPOSURE_MANUAL)
            self._set_control(controls, CID_EXPOSURE_ABSOLUTE,
                              round(settings.exposure_us / EXPOSURE_UNIT_US))
        if CID_EXPOSURE_ABSOLUTE in controls:
            exposure_us = self._get_control(CID_EXPOSURE_ABSOLUTE) * EXPOSURE_UNIT_US
        if settings.gain_db is not None:
            if opts.gain_units_per_db is None or CID_GAIN not in controls:
                raise ConfigError(f"camera {self._name!r}: V4L2 gain is in driver units; pass "
                                  "gain_units_per_db (and check the driver has a Gain control)")
            self._set_control(controls, CID_GAIN, round(settings.gain_db * opts.gain_units_per_db))
        if CID_GAIN in controls and opts.gain_units_per_db:
            gain_db = self._get_control(CID_GAIN) / opts.gain_units_per_db
        self._settings = CameraSettings(
            exposure_us=exposure_us, gain_db=gain_db,
            pixel_format=self.pixel_format if self.pixel_format in PIXEL_FORMATS else None,
            trigger_source=settings.trigger_source, trigger_line=settings.trigger_line,
            frame_rate_hz=rate)

    def _controls(self) -> dict[int, Any]:
        """Control id -> QUERY_EXT_CTRL record, for the controls the driver has."""
        return {int(c.id): c for c in self._call(
            "QUERY_EXT_CTRL", lambda: list(self._v4l2.iter_read_controls(self._dev)))}

    def _set_control(self, controls: dict[int, Any], cid: int, value: int) -> None:
        c = controls[cid]
        if not c.minimum <= value <= c.maximum:
            raise ConfigError(f"camera {self._name!r}: {c.name.decode()} {value} is outside the "
                              f"driver's range {c.minimum} .. {c.maximum}")
        self._call(f"S_CTRL {c.name.decode()}={value}", self._v4l2.set_control, self._dev, cid,
                   value)

    def _get_control(self, cid: int) -> int:
        return int(self._call("G_CTRL", self._v4l2.get_control, self._dev, cid))

    def _open_stream(self) -> None:
        """REQBUFS + mmap + QBUF of ``n_buffers`` buffers, then STREAMON (linuxpy's MemoryMap)."""
        capture = self._v4l2.VideoCapture(self._dev, size=self.options.n_buffers)
        self._call("starting the stream", capture.open)
        self._capture = capture
        self._read_format()

    def _wait_for_buffer(self, capture, deadline: float):
        """select + DQBUF + copy + QBUF (linuxpy's ``raw_read``)."""
        while True:
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            ready, _, _ = select.select((self._dev,), (), (), left)
            if not ready:
                return None
            try:
                return capture.buffer.raw_read()
            except BlockingIOError:  # woken up without a frame: wait again
                time.sleep(min(0.001, max(0.0, deadline - time.monotonic())))
            except OSError as err:
                raise self._error("DQBUF", err) from err

    def _to_frame(self, frame, host_ns: int) -> Frame:
        buff = frame.buff
        seq = int(buff.sequence)
        step = self._ids.update(seq)
        flags = int(buff.flags)
        status = FrameStatus.INCOMPLETE if flags & BUF_FLAG_ERROR else FrameStatus.OK
        image, status = self._image(frame.data, status)
        clock = {TIMESTAMP_MONOTONIC: "monotonic", TIMESTAMP_COPY: "copy"}.get(
            flags & TIMESTAMP_MASK, "unknown")
        source = ("start-of-exposure" if flags & TSTAMP_SRC_MASK == TSTAMP_SRC_SOE
                  else "end-of-frame")
        ts_ns = int(buff.timestamp.secs) * 1_000_000_000 + int(buff.timestamp.usecs) * 1000
        # the host clock: the recorder matches free-running frames by it
        host_clock = {"host_timestamp_ns": ts_ns} if clock == "monotonic" else {}
        return self._frame(seq, step, image, ts_ns, host_ns, status, timestamp_clock=clock,
                           timestamp_source=source, v4l2_flags=flags,
                           buffer_index=int(buff.index), **host_clock)

    def _image(self, data, status: FrameStatus) -> tuple[np.ndarray, FrameStatus]:
        w, h = self._image_size
        code = self._fourcc
        if code == "MJPG":
            packed = mjpeg_to_yuv422(bytes(data), self._mjpeg_decoder())
            if packed is None or packed.shape[:2] != (h, w):
                return np.zeros((h, w, 2), np.uint8), FrameStatus.SIZE_MISMATCH
            return packed, status
        fmt = DIRECT.get(code)
        if fmt is None:
            raise DeviceError(self._name, f"format {code!r} is not supported; configure one of "
                                          f"{', '.join(repr(c) for c in (*DIRECT, *CONVERTED))}")
        dtype, channels = PIXEL_FORMATS[fmt]
        row_bytes = w * channels * np.dtype(dtype).itemsize
        shape = frame_shape(fmt, (w, h))
        if len(data) < (h - 1) * max(self._bytes_per_line, row_bytes) + row_bytes:
            return np.zeros(shape, dtype), FrameStatus.SIZE_MISMATCH
        return self._rows(data, row_bytes, dtype).reshape(shape), status

    def _mjpeg_decoder(self):
        """This camera's FFmpeg MJPEG decoder (PyAV), made on first use."""
        if self._mjpeg is None:
            import av

            self._mjpeg = av.CodecContext.create("mjpeg", "r")
        return self._mjpeg

    def _rows(self, data, row_bytes: int, dtype) -> np.ndarray:
        """(H, row_bytes / itemsize) pixels without the line padding (bytesperline)."""
        h = self._image_size[1]
        stride = max(self._bytes_per_line, row_bytes)
        if stride == row_bytes:  # no padding: a view of linuxpy's copy of the buffer
            return np.frombuffer(data, np.uint8, count=h * row_bytes).reshape(h, -1).view(dtype)
        buf = np.frombuffer(data, np.uint8, count=(h - 1) * stride + row_bytes)
        rows = np.lib.stride_tricks.as_strided(buf, (h, row_bytes), (stride, 1))
        return np.ascontiguousarray(rows).view(dtype)

    def trigger_software(self) -> None:
        raise DeviceError(self._name, "V4L2 has no software trigger (trigger_source='software' "
                                      "is refused by configure())")

    def stop(self) -> None:
        """STREAMOFF and release the buffers (frames not yet read are dropped)."""
        capture, self._capture = self._capture, None
        if capture is None:
            return
        if self._connected:
            self._call("stopping the stream", capture.close)
        elif capture.buffer is not None:  # STREAMOFF would fail: just unmap the buffers
            for mapped in capture.buffer.buffers or ():
                mapped.close()

    def close(self) -> None:
        try:
            self.stop()
        except DeviceError:
            pass  # the device is gone: nothing to stop
        dev, self._dev, self._capture = self._dev, None, None
        self._connected = False
        if dev is not None:
            try:
                dev.close()
            except OSError:
                pass  # closing a node whose device is gone
