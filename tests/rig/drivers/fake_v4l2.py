"""A fake V4L2 capture device at the ioctl boundary, so linuxpy's real MMAP loop runs unmodified.

Only ``fcntl.ioctl`` is replaced (calls on other file descriptors go to the real one). The
"device node" is a real memfd: linuxpy opens it by path (``/proc/self/fd/N``), ``mmap``s the
buffers out of it with the offsets QUERYBUF hands out, and ``select`` works on it (a memfd is
always readable, so a non-blocking DQBUF answers EAGAIN until a frame is due, as a real driver
would if select raced). The fake plays the kernel driver: its structs and request numbers are
written here from the kernel UAPI (``linux/videodev2.h``, LP64), independently of linuxpy's.

The sensor is a clock: frame slot ``k`` is due at ``STREAMON + (k + 1) * period`` and gets
sequence number ``first_sequence + k`` (mod 2**32), whether or not it reaches the host. Slots are
simulated lazily at every ioctl, in time order, so a buffer queued after a slot's time is not
used for it. A slot is lost when it is in ``drop_sequences`` (injected, e.g. USB bandwidth) or
when no buffer is queued (the reader is too slow); either way its sequence number is used up.
``error_sequences`` complete with ``V4L2_BUF_FLAG_ERROR``. :meth:`FakeV4L2Device.unplug` makes
every later ioctl fail with ENODEV (what uvcvideo does after a disconnect).

Frame ``seq`` of a GREY image is ``(x + 2 y + seq) % 256`` (:func:`pattern`), so a test can tell
which frame an image is.
"""

from __future__ import annotations

import ctypes
import errno
import fcntl
import functools
import mmap
import os
import threading
import time
from dataclasses import dataclass, field

import numpy as np

u8, u32, s32, s64, u64 = (ctypes.c_uint8, ctypes.c_uint32, ctypes.c_int32, ctypes.c_int64,
                          ctypes.c_uint64)


# --------------------------------------------------------------- kernel UAPI (videodev2.h)

class v4l2_capability(ctypes.Structure):
    _fields_ = [("driver", ctypes.c_char * 16), ("card", ctypes.c_char * 32),
                ("bus_info", ctypes.c_char * 32), ("version", u32), ("capabilities", u32),
                ("device_caps", u32), ("reserved", u32 * 3)]


class v4l2_fmtdesc(ctypes.Structure):
    _fields_ = [("index", u32), ("type", u32), ("flags", u32),
                ("description", ctypes.c_char * 32), ("pixelformat", u32), ("mbus_code", u32),
                ("reserved", u32 * 3)]


class v4l2_pix_format(ctypes.Structure):
    _fields_ = [("width", u32), ("height", u32), ("pixelformat", u32), ("field", u32),
                ("bytesperline", u32), ("sizeimage", u32), ("colorspace", u32), ("priv", u32),
                ("flags", u32), ("ycbcr_enc", u32), ("quantization", u32), ("xfer_func", u32)]


class _fmt_union(ctypes.Union):
    # v4l2_window holds pointers: the union is 8-byte aligned on LP64
    _fields_ = [("pix", v4l2_pix_format), ("raw_data", u8 * 200), ("_align", u64)]


class v4l2_format(ctypes.Structure):
    _fields_ = [("type", u32), ("fmt", _fmt_union)]


class v4l2_requestbuffers(ctypes.Structure):
    _fields_ = [("count", u32), ("type", u32), ("memory", u32), ("capabilities", u32),
                ("flags", u8), ("reserved", u8 * 3)]


class timeval(ctypes.Structure):
    _fields_ = [("tv_sec", ctypes.c_long), ("tv_usec", ctypes.c_long)]


class v4l2_timecode(ctypes.Structure):
    _fields_ = [("type", u32), ("flags", u32), ("frames", u8), ("seconds", u8),
                ("minutes", u8), ("hours", u8), ("userbits", u8 * 4)]


class _buf_m(ctypes.Union):
    _fields_ = [("offset", u32), ("userptr", ctypes.c_ulong), ("planes", ctypes.c_void_p),
                ("fd", s32)]


class v4l2_buffer(ctypes.Structure):
    _fields_ = [("index", u32), ("type", u32), ("bytesused", u32), ("flags", u32),
                ("field", u32), ("timestamp", timeval), ("timecode", v4l2_timecode),
                ("sequence", u32), ("memory", u32), ("m", _buf_m), ("length", u32),
                ("reserved2", u32), ("request_fd", s32)]


class v4l2_fract(ctypes.Structure):
    _fields_ = [("numerator", u32), ("denominator", u32)]


class v4l2_captureparm(ctypes.Structure):
    _fields_ = [("capability", u32), ("capturemode", u32), ("timeperframe", v4l2_fract),
                ("extendedmode", u32), ("readbuffers", u32), ("reserved", u32 * 4)]


class _parm_union(ctypes.Union):
    _fields_ = [("capture", v4l2_captureparm), ("raw_data", u8 * 200)]


class v4l2_streamparm(ctypes.Structure):
    _fields_ = [("type", u32), ("parm", _parm_union)]


class v4l2_control(ctypes.Structure):
    _fields_ = [("id", u32), ("value", s32)]


class v4l2_query_ext_ctrl(ctypes.Structure):
    _fields_ = [("id", u32), ("type", u32), ("name", ctypes.c_char * 32), ("minimum", s64),
                ("maximum", s64), ("step", u64), ("default_value", s64), ("flags", u32),
                ("elem_size", u32), ("elems", u32), ("nr_of_dims", u32), ("dims", u32 * 4),
                ("reserved", u32 * 32)]


class _menu_union(ctypes.Union):
    _pack_ = 1
    _fields_ = [("name", ctypes.c_char * 32), ("value", s64)]


class v4l2_querymenu(ctypes.Structure):
    _pack_ = 1
    _fields_ = [("id", u32), ("index", u32), ("m", _menu_union), ("reserved", u32)]


def _ioc(direction: int, nr: int, struct) -> int:
    """The kernel's _IOC(dir, 'V', nr, size): dir << 30 | size << 16 | 'V' << 8 | nr."""
    return direction << 30 | ctypes.sizeof(struct) << 16 | ord("V") << 8 | nr


_R, _W, _RW = 2, 1, 3
REQUESTS: dict[int, tuple[str, type]] = {_ioc(d, nr, st): (name, st) for name, d, nr, st in [
    ("QUERYCAP", _R, 0, v4l2_capability), ("ENUM_FMT", _RW, 2, v4l2_fmtdesc),
    ("G_FMT", _RW, 4, v4l2_format), ("S_FMT", _RW, 5, v4l2_format),
    ("REQBUFS", _RW, 8, v4l2_requestbuffers), ("QUERYBUF", _RW, 9, v4l2_buffer),
    ("QBUF", _RW, 15, v4l2_buffer), ("DQBUF", _RW, 17, v4l2_buffer),
    ("STREAMON", _W, 18, ctypes.c_int), ("STREAMOFF", _W, 19, ctypes.c_int),
    ("G_PARM", _RW, 21, v4l2_streamparm), ("S_PARM", _RW, 22, v4l2_streamparm),
    ("G_CTRL", _RW, 27, v4l2_control), ("S_CTRL", _RW, 28, v4l2_control),
    ("QUERYMENU", _RW, 37, v4l2_querymenu), ("TRY_FMT", _RW, 64, v4l2_format),
    ("QUERY_EXT_CTRL", _RW, 103, v4l2_query_ext_ctrl)]}
#: Request numbers as in the x86-64 kernel headers (a check on the struct layouts above).
KERNEL_REQUESTS = {"QUERYCAP": 0x80685600, "ENUM_FMT": 0xC0405602, "G_FMT": 0xC0D05604,
                   "S_FMT": 0xC0D05605, "REQBUFS": 0xC0145608, "QUERYBUF": 0xC0585609,
                   "QBUF": 0xC058560F, "DQBUF": 0xC0585611, "STREAMON": 0x40045612,
                   "STREAMOFF": 0x40045613, "G_PARM": 0xC0CC5615, "S_PARM": 0xC0CC5616,
                   "G_CTRL": 0xC008561B, "S_CTRL": 0xC008561C, "QUERYMENU": 0xC02C5625,
                   "TRY_FMT": 0xC0D05640, "QUERY_EXT_CTRL": 0xC0E85667}

BUF_TYPE_VIDEO_CAPTURE = 1
MEMORY_MMAP = 1
FIELD_NONE = 1
CAP_VIDEO_CAPTURE, CAP_STREAMING, CAP_DEVICE_CAPS = 0x1, 0x04000000, 0x80000000
CAP_TIMEPERFRAME = 0x1000
BUF_FLAG_MAPPED, BUF_FLAG_QUEUED, BUF_FLAG_DONE, BUF_FLAG_ERROR = 0x1, 0x2, 0x4, 0x40
BUF_FLAG_TIMESTAMP_MONOTONIC, BUF_FLAG_TSTAMP_SRC_SOE = 0x2000, 0x10000
CTRL_FLAG_NEXT_CTRL, CTRL_FLAG_NEXT_COMPOUND = 0x80000000, 0x40000000
CTRL_TYPE_INTEGER, CTRL_TYPE_MENU = 1, 3
CID_GAIN, CID_EXPOSURE_AUTO, CID_EXPOSURE_ABSOLUTE = 0x00980913, 0x009A0901, 0x009A0902


def fourcc(code: str) -> int:
    a, b, c, d = (ord(ch) for ch in code)
    return a | b << 8 | c << 16 | d << 24


#: fourcc -> (description, bytes per pixel)
FORMATS: dict[str, tuple[str, int]] = {
    "GREY": ("8-bit Greyscale", 1), "Y16 ": ("16-bit Greyscale", 2),
    "RGGB": ("8-bit Bayer RGRG/GBGB", 1), "RGB3": ("24-bit RGB 8-8-8", 3),
    "YUYV": ("YUYV 4:2:2", 2), "MJPG": ("Motion-JPEG", 3)}
"""(MJPG: 3 bytes a pixel bounds ``sizeimage``; a frame is as long as its JPEG.)"""


@functools.lru_cache(maxsize=16)
def _base(width: int, height: int, code: str) -> np.ndarray:
    """The frame-0 pattern; frame ``seq`` adds ``seq`` with the dtype's wrap-around."""
    y, x = np.mgrid[0:height, 0:width]
    ramp = x + 2 * y
    if code in ("GREY", "RGGB"):
        return (ramp % 256).astype(np.uint8)
    if code == "Y16 ":
        return (ramp * 257 % 65536).astype(np.uint16)
    if code in ("RGB3", "MJPG"):
        return np.stack([ramp % 256, (ramp + 85) % 256, (ramp + 170) % 256], -1).astype(np.uint8)
    return ramp


def pattern(sequence: int, width: int, height: int, code: str) -> np.ndarray:
    """The bytes-per-line-packed image the fake sends as frame ``sequence``, as a numpy array:
    (H, W) uint8 ``(x + 2 y + seq) % 256`` for GREY / RGGB, (H, W) uint16 ``257 (x + 2 y +
    seq) % 65536`` for Y16, (H, W, 3) uint8 for RGB3 (three shifted ramps) and (H, 2 W) uint8
    (Y U Y V bytes) for YUYV; for MJPG the JPEG (OpenCV, quality 95) of RGB3's image, as a
    1-D uint8 array."""
    base = _base(width, height, code)
    if code in ("GREY", "RGGB", "RGB3"):
        return base + np.uint8(sequence % 256)  # uint8 arithmetic wraps mod 256
    if code == "Y16 ":
        return base + np.uint16(sequence * 257 % 65536)
    if code == "YUYV":
        yuyv = np.empty((height, 2 * width), np.uint8)
        yuyv[:, 0::2] = ((base + sequence) % 220 + 16).astype(np.uint8)  # Y in video range
        yuyv[:, 1::4] = 128 + (sequence % 32)                          # U
        yuyv[:, 3::4] = 128 - (sequence % 32)                          # V
        return yuyv
    if code == "MJPG":
        import cv2

        rgb = base + np.uint8(sequence % 256)
        ok, jpeg = cv2.imencode(".jpg", np.ascontiguousarray(rgb[..., ::-1]),
                                [cv2.IMWRITE_JPEG_QUALITY, 95])
        assert ok
        return jpeg.reshape(-1)
    raise ValueError(code)


@dataclass
class FakeControl:
    cid: int
    name: str
    ctrl_type: int
    minimum: int
    maximum: int
    step: int
    default: int
    menu: tuple[str, ...] = ()
    value: int = field(init=False)

    def __post_init__(self) -> None:
        self.value = self.default


def default_controls() -> list[FakeControl]:
    """A UVC-like control set: exposure in 100 us units, raw gain 0..255."""
    return [FakeControl(CID_GAIN, "Gain", CTRL_TYPE_INTEGER, 0, 255, 1, 32),
            FakeControl(CID_EXPOSURE_AUTO, "Auto Exposure", CTRL_TYPE_MENU, 0, 3, 1, 3,
                        ("Auto Mode", "Manual Mode", "Shutter Priority Mode",
                         "Aperture Priority Mode")),
            FakeControl(CID_EXPOSURE_ABSOLUTE, "Exposure Time, Absolute", CTRL_TYPE_INTEGER,
                        1, 10000, 1, 156)]


@dataclass
class _Buf:
    index: int
    offset: int
    length: int
    queued: bool = False
    done: bool = False
    info: v4l2_buffer | None = None


class FakeV4L2Device:
    """One fake capture device; see the module docstring."""

    def __init__(self, name: str = "video0", *, width: int = 64, height: int = 48,
                 code: str = "GREY", fps: float = 100.0, first_sequence: int = 0,
                 drop_sequences: set[int] | frozenset[int] = frozenset(),
                 error_sequences: set[int] | frozenset[int] = frozenset(),
                 max_size: tuple[int, int] = (2048, 2048), card: str = "Fake UVC Camera",
                 bus_info: str = "usb-0000:00:14.0-1") -> None:
        self.memfd = os.memfd_create(f"fake-{name}", os.MFD_CLOEXEC)
        st = os.fstat(self.memfd)
        self.key = (st.st_dev, st.st_ino)
        self.path = f"/proc/self/fd/{self.memfd}"
        self.width, self.height, self.code = width, height, code
        self.period_ns = round(1e9 / fps)
        self.first_sequence = first_sequence
        self.drop_sequences, self.error_sequences = set(drop_sequences), set(error_sequences)
        self.max_size, self.card, self.bus_info = max_size, card, bus_info
        self.controls = {c.cid: c for c in default_controls()}
        self.lock = threading.Lock()
        self.calls: list[str] = []
        """Names of the ioctls received, in order."""
        self.buffers: list[_Buf] = []
        self.done: list[int] = []
        self.streaming = False
        self.unplugged = False
        self.delivered: list[int] = []
        """Sequence numbers written into a buffer (ground truth)."""
        self.lost_no_buffer: list[int] = []
        self.lost_injected: list[int] = []
        self._t0 = 0
        self._next_slot = 0
        self._map: mmap.mmap | None = None

    # ------------------------------------------------------------------- format helpers
    @property
    def bpp(self) -> int:
        return FORMATS[self.code][1]

    @property
    def sizeimage(self) -> int:
        return self.width * self.height * self.bpp

    def _fill_pix(self, pix: v4l2_pix_format) -> None:
        pix.width, pix.height, pix.pixelformat = self.width, self.height, fourcc(self.code)
        pix.field, pix.bytesperline = FIELD_NONE, self.width * self.bpp
        pix.sizeimage, pix.colorspace = self.sizeimage, 8  # V4L2_COLORSPACE_SRGB

    def unplug(self) -> None:
        """The cable is pulled: every later ioctl fails with ENODEV."""
        with self.lock:
            self.unplugged = True

    # -------------------------------------------------------------------- the sensor
    def _advance(self, now_ns: int) -> None:
        """Run every frame slot due by ``now_ns``, in time order."""
        if not self.streaming:
            return
        while self._t0 + (self._next_slot + 1) * self.period_ns <= now_ns:
            k = self._next_slot
            self._next_slot += 1
            seq = (self.first_sequence + k) % 2**32
            if seq in self.drop_sequences:
                self.lost_injected.append(seq)
                continue
            free = [b for b in self.buffers if b.queued]
            if not free:
                self.lost_no_buffer.append(seq)
                continue
            self._capture(free[0], seq, self._t0 + (k + 1) * self.period_ns - self.period_ns // 2)

    def _capture(self, buf: _Buf, seq: int, exposure_start_ns: int) -> None:
        image = pattern(seq, self.width, self.height, self.code)
        data = image.tobytes()
        self._map[buf.offset:buf.offset + len(data)] = data
        info = v4l2_buffer()
        info.index, info.type, info.memory = buf.index, BUF_TYPE_VIDEO_CAPTURE, MEMORY_MMAP
        info.bytesused, info.field, info.sequence = len(data), FIELD_NONE, seq
        info.flags = (BUF_FLAG_MAPPED | BUF_FLAG_DONE | BUF_FLAG_TIMESTAMP_MONOTONIC
                      | BUF_FLAG_TSTAMP_SRC_SOE | (BUF_FLAG_ERROR if seq in self.error_sequences
                                                   else 0))
        us = exposure_start_ns // 1000
        info.timestamp.tv_sec, info.timestamp.tv_usec = divmod(us, 1_000_000)
        info.m.offset, info.length = buf.offset, buf.length
        buf.queued, buf.done, buf.info = False, True, info
        self.done.append(buf.index)
        self.delivered.append(seq)

    # -------------------------------------------------------------------- ioctl entry
    def ioctl(self, name: str, arg) -> None:
        with self.lock:
            self.calls.append(name)
            if self.unplugged:
                raise OSError(errno.ENODEV, os.strerror(errno.ENODEV))
            self._advance(time.monotonic_ns())
            getattr(self, "_" + name.lower())(arg)

    def _querycap(self, cap: v4l2_capability) -> None:
        ctypes.memset(ctypes.addressof(cap), 0, ctypes.sizeof(cap))
        cap.driver, cap.card = b"fakevideo", self.card.encode()
        cap.bus_info = self.bus_info.encode()
        cap.version = 6 << 16 | 1 << 8
        cap.device_caps = CAP_VIDEO_CAPTURE | CAP_STREAMING
        cap.capabilities = cap.device_caps | CAP_DEVICE_CAPS

    def _enum_fmt(self, desc: v4l2_fmtdesc) -> None:
        codes = list(FORMATS)
        if desc.type != BUF_TYPE_VIDEO_CAPTURE or desc.index >= len(codes):
            raise OSError(errno.EINVAL, "no such format")
        code = codes[desc.index]
        desc.flags, desc.description, desc.pixelformat = 0, FORMATS[code][0].encode(), fourcc(code)

    def _g_fmt(self, fmt: v4l2_format) -> None:
        if fmt.type != BUF_TYPE_VIDEO_CAPTURE:
            raise OSError(errno.EINVAL, "buffer type")
        self._fill_pix(fmt.fmt.pix)

    def _negotiate(self, pix: v4l2_pix_format) -> tuple[int, int, str]:
        # like a driver: never fail, adjust to what the hardware can do
        codes = {fourcc(c): c for c in FORMATS}
        code = codes.get(pix.pixelformat, "GREY")
        w = max(2, min(self.max_size[0], pix.width)) & ~1
        h = max(1, min(self.max_size[1], pix.height))
        return w, h, code

    def _s_fmt(self, fmt: v4l2_format) -> None:
        if self.buffers:
            raise OSError(errno.EBUSY, "buffers allocated")
        self.width, self.height, self.code = self._negotiate(fmt.fmt.pix)
        self._fill_pix(fmt.fmt.pix)

    def _try_fmt(self, fmt: v4l2_format) -> None:
        saved = self.width, self.height, self.code
        self.width, self.height, self.code = self._negotiate(fmt.fmt.pix)
        self._fill_pix(fmt.fmt.pix)
        self.width, self.height, self.code = saved

    def _reqbufs(self, req: v4l2_requestbuffers) -> None:
        if req.memory != MEMORY_MMAP or req.type != BUF_TYPE_VIDEO_CAPTURE:
            raise OSError(errno.EINVAL, "only MMAP capture buffers")
        if self.streaming:
            raise OSError(errno.EBUSY, "streaming")
        if self._map is not None:
            self._map.close()
            self._map = None
        self.buffers, self.done = [], []
        count = min(req.count, 32)
        if count:
            length = -(-self.sizeimage // mmap.PAGESIZE) * mmap.PAGESIZE
            os.ftruncate(self.memfd, count * length)
            self._map = mmap.mmap(self.memfd, count * length)
            self.buffers = [_Buf(i, i * length, length) for i in range(count)]
        req.count = count
        req.capabilities = 0x1  # V4L2_BUF_CAP_SUPPORTS_MMAP

    def _buffer(self, info: v4l2_buffer) -> _Buf:
        if info.type != BUF_TYPE_VIDEO_CAPTURE or info.memory != MEMORY_MMAP:
            raise OSError(errno.EINVAL, "buffer type / memory")
        if info.index >= len(self.buffers):
            raise OSError(errno.EINVAL, f"no buffer {info.index}")
        return self.buffers[info.index]

    def _querybuf(self, info: v4l2_buffer) -> None:
        buf = self._buffer(info)
        info.m.offset, info.length = buf.offset, buf.length
        info.flags = BUF_FLAG_MAPPED | (BUF_FLAG_QUEUED if buf.queued else 0)

    def _qbuf(self, info: v4l2_buffer) -> None:
        buf = self._buffer(info)
        if buf.queued or buf.done:
            raise OSError(errno.EINVAL, f"buffer {info.index} already queued")
        buf.queued = True
        info.flags = BUF_FLAG_MAPPED | BUF_FLAG_QUEUED

    def _dqbuf(self, info: v4l2_buffer) -> None:
        if info.type != BUF_TYPE_VIDEO_CAPTURE or info.memory != MEMORY_MMAP:
            raise OSError(errno.EINVAL, "buffer type / memory")
        if not self.streaming:
            raise OSError(errno.EINVAL, "not streaming")
        if not self.done:  # linuxpy opens the node O_NONBLOCK
            raise OSError(errno.EAGAIN, os.strerror(errno.EAGAIN))
        buf = self.buffers[self.done.pop(0)]
        buf.done = False
        ctypes.memmove(ctypes.addressof(info), ctypes.addressof(buf.info), ctypes.sizeof(info))

    def _streamon(self, arg: ctypes.c_int) -> None:
        if arg.value != BUF_TYPE_VIDEO_CAPTURE or not self.buffers:
            raise OSError(errno.EINVAL, "no buffers")
        if not self.streaming:
            self.streaming = True
            self._t0, self._next_slot = time.monotonic_ns(), 0

    def _streamoff(self, arg: ctypes.c_int) -> None:
        self.streaming = False
        self.done = []
        for b in self.buffers:  # STREAMOFF returns every buffer to the application
            b.queued = b.done = False

    def _g_parm(self, parm: v4l2_streamparm) -> None:
        cap = parm.parm.capture
        cap.capability = CAP_TIMEPERFRAME
        cap.timeperframe.numerator, cap.timeperframe.denominator = self.period_ns, 1_000_000_000

    def _s_parm(self, parm: v4l2_streamparm) -> None:
        tpf = parm.parm.capture.timeperframe
        if tpf.numerator and tpf.denominator:
            # like UVC: the nearest supported interval, here whole microseconds >= 1 ms
            period_us = max(1000, round(tpf.numerator * 1e6 / tpf.denominator))
            self.period_ns = period_us * 1000
        self._g_parm(parm)

    def _control(self, cid: int) -> FakeControl:
        ctrl = self.controls.get(cid)
        if ctrl is None:
            raise OSError(errno.EINVAL, f"no control {cid:#x}")
        return ctrl

    def _g_ctrl(self, c: v4l2_control) -> None:
        c.value = self._control(c.id).value

    def _s_ctrl(self, c: v4l2_control) -> None:
        ctrl = self._control(c.id)
        if not ctrl.minimum <= c.value <= ctrl.maximum:
            raise OSError(errno.ERANGE, f"{ctrl.name} out of range")
        if c.id == CID_EXPOSURE_ABSOLUTE and self.controls[CID_EXPOSURE_AUTO].value != 1:
            raise OSError(errno.EACCES, "exposure is automatic")  # UVC: control inactive
        ctrl.value = c.value

    def _query_ext_ctrl(self, q: v4l2_query_ext_ctrl) -> None:
        want = q.id
        ids = sorted(self.controls)
        if want & (CTRL_FLAG_NEXT_CTRL | CTRL_FLAG_NEXT_COMPOUND):
            base = want & ~(CTRL_FLAG_NEXT_CTRL | CTRL_FLAG_NEXT_COMPOUND)
            later = [i for i in ids if i > base]
            if not later:
                raise OSError(errno.EINVAL, "no more controls")
            want = later[0]
        ctrl = self._control(want)
        ctypes.memset(ctypes.addressof(q), 0, ctypes.sizeof(q))
        q.id, q.type, q.name = ctrl.cid, ctrl.ctrl_type, ctrl.name.encode()
        q.minimum, q.maximum, q.step, q.default_value = (ctrl.minimum, ctrl.maximum, ctrl.step,
                                                         ctrl.default)
        q.elem_size, q.elems, q.nr_of_dims = 4, 1, 0

    def _querymenu(self, q: v4l2_querymenu) -> None:
        ctrl = self._control(q.id)
        if ctrl.ctrl_type != CTRL_TYPE_MENU or not 0 <= q.index < len(ctrl.menu):
            raise OSError(errno.EINVAL, "no such menu item")
        q.m.name = ctrl.menu[q.index].encode()

    def close(self) -> None:
        if self._map is not None:
            self._map.close()
        os.close(self.memfd)


class FakeV4L2:
    """The replacement for ``fcntl.ioctl``: routes calls on a fake device's node to it."""

    def __init__(self) -> None:
        self.devices: dict[tuple[int, int], FakeV4L2Device] = {}
        self._real_ioctl = fcntl.ioctl
        for name, code in KERNEL_REQUESTS.items():  # the hand-written layouts match the kernel
            assert REQUESTS[code][0] == name, name

    def add(self, device: FakeV4L2Device) -> FakeV4L2Device:
        self.devices[device.key] = device
        return device

    def install(self, monkeypatch) -> None:
        """Replace ``fcntl.ioctl`` (what ``linuxpy.ioctl`` calls) for the test's duration."""
        monkeypatch.setattr(fcntl, "ioctl", self.ioctl)

    def ioctl(self, fd, request, arg=0, mutate_flag=True):
        fdn = fd if isinstance(fd, int) else fd.fileno()
        st = os.fstat(fdn)
        device = self.devices.get((st.st_dev, st.st_ino))
        if device is None:
            return self._real_ioctl(fd, request, arg, mutate_flag)
        code = int(request) & 0xFFFFFFFF
        if code not in REQUESTS:
            raise OSError(errno.ENOTTY, f"fake V4L2: ioctl {code:#010x} not implemented")
        name, struct = REQUESTS[code]
        view = memoryview(arg).cast("B")
        if view.nbytes != ctypes.sizeof(struct):  # what the kernel would read / write
            raise OSError(errno.EFAULT, f"{name}: argument of {view.nbytes} bytes, the kernel "
                                        f"expects {ctypes.sizeof(struct)}")
        device.ioctl(name, struct.from_buffer(view))
        return 0

    def close(self) -> None:
        for d in self.devices.values():
            d.close()
        self.devices.clear()
