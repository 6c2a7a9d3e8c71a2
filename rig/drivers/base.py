"""What the recorder sees of the hardware: frames, camera settings, the camera and trigger-box
protocols, typed device errors and frame-id wrap correction.

Real drivers (Aravis GigE, V4L2, DepthAI) and the simulated studio implement the same two
protocols, so the recorder never knows which one it drives. Device frame ids are kept raw, as the
device reports them (GigE: 16 bit, 1..65535, 0 skipped; V4L2: 32-bit sequence), and device
timestamps are nanoseconds in each device's own clock. The host never renumbers frames: it
wrap-corrects the raw ids with :class:`FrameIdUnwrapper` and matches frames to trigger pulses.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from types import TracebackType
from typing import Any, Literal, Protocol, Self, runtime_checkable

import numpy as np

from rig.camera import DeviceSettings
from rig.errors import ConfigError, ShapeError, StudioError

# --------------------------------------------------------------------------------------- errors


class DeviceError(StudioError):
    """A device refused a request, misbehaved or cannot be used. The message names the device."""

    def __init__(self, device: str, message: str) -> None:
        self.device = device
        self.detail = message
        super().__init__(f"{device}: {message}")


class DeviceNotFound(DeviceError):
    """No device matched (not plugged in, wrong serial, no permission to see it)."""


class DeviceDisconnected(DeviceError):
    """The device went away (cable, power, link loss). Re-open it, or wait for auto-reconnect.

    After this error the device's frame-id counter may have restarted: reset the stream's
    :class:`FrameIdUnwrapper`.
    """


class DeviceTimeout(DeviceError):
    """A request to the device did not complete in time."""


# --------------------------------------------------------------------------------------- frames


class FrameStatus(enum.StrEnum):
    """How complete a delivered frame is (the GigE Vision / Aravis buffer states that matter)."""

    OK = "ok"
    """Every byte arrived."""
    INCOMPLETE = "incomplete"
    """Packets are missing; the missing part of the image is undefined (zeros in simulation)."""
    TIMEOUT = "timeout"
    """The frame started but did not complete before the stream's frame timeout."""
    SIZE_MISMATCH = "size-mismatch"
    """The payload size differs from the configured image size."""
    ABORTED = "aborted"
    """Acquisition stopped while the frame was in flight."""


#: Pixel formats the suite handles, with their numpy dtype and channel count.
PIXEL_FORMATS: dict[str, tuple[type, int]] = {
    "Mono8": (np.uint8, 1),
    "Mono16": (np.uint16, 1),
    "BayerRG8": (np.uint8, 1),
    "BayerGR8": (np.uint8, 1),
    "BayerGB8": (np.uint8, 1),
    "BayerBG8": (np.uint8, 1),
    "BayerRG16": (np.uint16, 1),
    "RGB8": (np.uint8, 3),
    "YUV422_8": (np.uint8, 2),
}
"""``YUV422_8`` (GenICam PFNC; V4L2's ``YUYV``, Windows' ``YUY2``): packed 4:2:2 as the bytes
arrive, ``Y0 Cb Y1 Cr`` for each pair of pixels, held as (H, W, 2): ``[..., 0]`` the luma of
every pixel, ``[..., 1]`` Cb on even columns and Cr on odd ones (one chroma sample a pair,
sited between its two pixels), BT.601 limited range. Kept as recorded so that the keyer can
rebuild the chroma from the full-resolution luma (docs/session-format.md, "Pixel formats");
:func:`rig.formats.session.codecs.to_rgb` converts it."""


def frame_shape(pixel_format: str, image_size: tuple[int, int]) -> tuple[int, ...]:
    """Array shape of a frame: (H, W) for one channel, else (H, W, channels) for
    ``image_size`` (W, H)."""
    channels = PIXEL_FORMATS[pixel_format][1]
    w, h = image_size
    return (h, w) if channels == 1 else (h, w, channels)


@dataclass
class Frame:
    """One image as a driver delivers it, plus the slots the recorder fills in.

    Drivers fill ``image`` to ``status``; ``unwrapped_frame_id`` and ``trigger_index`` stay
    ``None`` until the recorder assigns them (wrap correction, matching to trigger pulses).
    """

    image: np.ndarray
    """(H, W), (H, W, 3) or (H, W, 2) uint8 / uint16 pixels, as the pixel format says
    (:func:`frame_shape`)."""
    camera: str
    """Name of the camera (the rig's camera name)."""
    device_frame_id: int
    """Raw frame id / sequence number exactly as the device reported it (may wrap)."""
    device_timestamp_ns: int
    """Exposure-start time in the device's own clock, nanoseconds."""
    host_monotonic_ns: int
    """``time.monotonic_ns()`` when the frame reached the host."""
    status: FrameStatus = FrameStatus.OK
    trigger_index: int | None = None
    """Index of the trigger pulse this frame belongs to; assigned by the recorder."""
    unwrapped_frame_id: int | None = None
    """Wrap-corrected frame id; assigned by the recorder with :class:`FrameIdUnwrapper`."""
    extra: dict[str, Any] = field(default_factory=dict)
    """Driver-specific metadata (e.g. Aravis missing-packet counts)."""

    def __post_init__(self) -> None:
        img = self.image
        if not isinstance(img, np.ndarray) or img.dtype not in (np.uint8, np.uint16) or not (
                img.ndim == 2 or (img.ndim == 3 and img.shape[2] in (2, 3))):
            desc = (f"{img.dtype} array of shape {img.shape}" if isinstance(img, np.ndarray)
                    else type(img).__name__)
            raise ShapeError(f"camera {self.camera!r}: frame image must be a (H, W), (H, W, 3) "
                             f"or (H, W, 2) uint8/uint16 array, got {desc}")


TriggerSource = Literal["line", "software", "free-run"]
"""How a camera is triggered (:attr:`CameraSettings.trigger_source`)."""


@dataclass
class CameraSettings:
    """What the recorder sets on a camera before starting it."""

    exposure_us: float | None = None
    """Exposure time in microseconds; ``None`` keeps the device's value."""
    gain_db: float | None = None
    """Analogue gain in dB; ``None`` keeps the device's value."""
    pixel_format: str | None = None
    """GenICam / V4L2 pixel format name (see :data:`PIXEL_FORMATS`); ``None`` keeps the device's."""
    trigger_source: TriggerSource = "line"
    """``line``: hardware trigger input (the trigger box); ``software``: one frame per
    ``trigger_software()`` call; ``free-run``: the camera's own clock at ``frame_rate_hz``."""
    trigger_line: str | None = "Line0"
    """Input line the trigger box drives (``line`` mode)."""
    frame_rate_hz: float | None = None
    """Frame rate in ``free-run`` mode; ignored otherwise."""

    def __post_init__(self) -> None:
        if self.trigger_source not in ("line", "software", "free-run"):
            raise ConfigError(f"trigger_source must be 'line', 'software' or 'free-run', "
                              f"got {self.trigger_source!r}")
        if self.exposure_us is not None and not self.exposure_us > 0:
            raise ConfigError(f"exposure_us must be > 0, got {self.exposure_us}")
        if self.pixel_format is not None and self.pixel_format not in PIXEL_FORMATS:
            raise ConfigError(f"unknown pixel_format {self.pixel_format!r}; known: "
                              f"{', '.join(PIXEL_FORMATS)}")
        if self.trigger_source == "free-run" and not (self.frame_rate_hz or 0) > 0:
            raise ConfigError("free-run needs frame_rate_hz > 0")

    @classmethod
    def from_device_settings(cls, device: DeviceSettings,
                             frame_rate_hz: float | None = None) -> CameraSettings:
        """Settings from a rig camera's :class:`~rig.camera.DeviceSettings` (line-triggered when
        it names a trigger line, free-running at ``frame_rate_hz`` otherwise)."""
        return cls(exposure_us=device.exposure_us, gain_db=device.gain_db,
                   pixel_format=device.pixel_format,
                   trigger_source="line" if device.trigger_line else "free-run",
                   trigger_line=device.trigger_line,
                   frame_rate_hz=None if device.trigger_line else frame_rate_hz)


# ------------------------------------------------------------------------------------ protocols


class OpenCloseContext:
    """``with driver:`` opens it and closes it on exit (exceptions included): the context
    manager of every driver, which only has to define ``open()`` and ``close()``."""

    def __enter__(self) -> Self:
        self.open()  # type: ignore[attr-defined]
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()  # type: ignore[attr-defined]


@runtime_checkable
class CameraDriver(Protocol):
    """A camera as the recorder drives it.

    Life cycle: ``open() -> configure(settings) -> start() -> read()... -> stop() -> close()``;
    ``with driver:`` opens and closes. ``read`` returns frames in device order and ``None`` when
    none arrived within the timeout; it raises :class:`DeviceDisconnected` when the link is lost
    (then ``open()`` / ``configure()`` / ``start()`` again, unless the driver documents
    auto-reconnect). Frame ids wrap as ``frame_id_bits`` / ``frame_id_skips_zero`` say.
    """

    @property
    def name(self) -> str: ...
    @property
    def serial(self) -> str | None: ...
    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) pixels."""
        ...
    @property
    def pixel_format(self) -> str: ...
    @property
    def frame_id_bits(self) -> int:
        """Width of the device frame-id counter: 16 (GigE Vision 1.x block id), 32 (V4L2), 64."""
        ...
    @property
    def frame_id_skips_zero(self) -> bool:
        """True when the counter skips 0 on wrap (GigE: 65535 -> 1)."""
        ...
    @property
    def is_connected(self) -> bool: ...

    def open(self) -> None: ...
    def configure(self, settings: CameraSettings) -> None: ...
    def start(self) -> None: ...
    def read(self, timeout_s: float) -> Frame | None: ...
    def trigger_software(self) -> None: ...
    def stop(self) -> None: ...
    def close(self) -> None: ...
    def __enter__(self) -> Self: ...
    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None: ...


@runtime_checkable
class TriggerBox(Protocol):
    """The sync master: emits numbered pulses at a fixed rate and reports when each one fired.

    Pulse indices restart at 0 on every ``start()``; timestamps are nanoseconds in the box's
    own clock. ``pulse_timestamps(since_index)`` returns ``[(index, timestamp_ns), ...]`` for
    every pulse with ``index >= since_index`` received so far, in index order.
    """

    @property
    def name(self) -> str: ...
    @property
    def serial(self) -> str | None: ...
    @property
    def is_connected(self) -> bool: ...

    def open(self) -> None: ...
    def set_rate(self, hz: float) -> None: ...
    def start(self) -> None: ...
    def stop(self) -> None: ...
    def pulse_count(self) -> int: ...
    def pulse_timestamps(self, since_index: int = 0) -> list[tuple[int, int]]: ...
    def close(self) -> None: ...
    def __enter__(self) -> Self: ...
    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None: ...


# ------------------------------------------------------------------------------ frame-id wraps


def frame_id_period(bits: int, skips_zero: bool) -> int:
    """Number of distinct raw ids before the counter repeats (65535 for GigE 16-bit ids)."""
    return (1 << bits) - (1 if skips_zero else 0)


def wrap_frame_id(counter: int, bits: int, skips_zero: bool) -> int:
    """The raw id a device reports for an unbounded frame counter (inverse of unwrapping).

    ``skips_zero``: ids run 1 .. 2**bits - 1 and counter values 1 .. 2**bits - 1 map to
    themselves; otherwise ``counter mod 2**bits``.
    """
    if skips_zero:
        return (counter - 1) % frame_id_period(bits, True) + 1
    return counter % (1 << bits)


@dataclass(frozen=True)
class UnwrappedId:
    """One step of :class:`FrameIdUnwrapper`."""

    frame_id: int
    """Wrap-corrected id: the first raw id plus the number of counter steps since it."""
    skipped: int
    """Frames the device counted but the host never saw since the previous id (0: no gap)."""
    wrapped: bool
    """The raw counter wrapped between the previous id and this one."""
    repeated: bool = False
    """Same raw id as the previous frame (a duplicate); ``frame_id`` is the previous one."""
    backwards: bool = False
    """The id stepped back (reordering or a counter reset); the state is not advanced."""


class FrameIdUnwrapper:
    """Turn raw, wrapping device frame ids into a monotonic counter and report gaps.

    A step of more than half the counter period is taken as a step backwards (a reordered
    frame or a restarted counter), not as a gap: at 50 fps a 16-bit counter's half period is
    11 minutes, far longer than any real gap without a disconnect. After a
    :class:`DeviceDisconnected` call :meth:`reset`, since the device may restart its counter.
    """

    def __init__(self, bits: int = 16, skips_zero: bool = True, *, device: str = "camera") -> None:
        if bits not in (16, 32, 64):
            raise ConfigError(f"frame_id_bits must be 16, 32 or 64, got {bits}")
        self.bits = bits
        self.skips_zero = skips_zero
        self.device = device
        self.period = frame_id_period(bits, skips_zero)
        self.reset()

    @classmethod
    def for_camera(cls, camera: CameraDriver) -> FrameIdUnwrapper:
        return cls(camera.frame_id_bits, camera.frame_id_skips_zero, device=camera.name)

    def reset(self) -> None:
        """Forget the history: the next id starts a new sequence."""
        self._last_raw: int | None = None
        self._last_unwrapped = 0
        self.total_skipped = 0
        """Sum of ``skipped`` since the last reset."""

    def _position(self, raw: int) -> int:
        lo = 1 if self.skips_zero else 0
        if not lo <= raw < (1 << self.bits):
            raise DeviceError(self.device, f"frame id {raw} is outside the {self.bits}-bit range "
                                           f"{lo}..{(1 << self.bits) - 1}")
        return raw - lo

    def update(self, raw_id: int) -> UnwrappedId:
        """Feed the next raw id in arrival order."""
        raw_id = int(raw_id)
        pos = self._position(raw_id)
        if self._last_raw is None:
            self._last_raw, self._last_unwrapped = raw_id, raw_id
            return UnwrappedId(raw_id, 0, False)
        step = (pos - self._position(self._last_raw)) % self.period
        if step == 0:
            return UnwrappedId(self._last_unwrapped, 0, False, repeated=True)
        if step > self.period // 2:
            return UnwrappedId(self._last_unwrapped + step - self.period, 0, False, backwards=True)
        wrapped = pos < self._position(self._last_raw)
        self._last_raw = raw_id
        self._last_unwrapped += step
        self.total_skipped += step - 1
        return UnwrappedId(self._last_unwrapped, step - 1, wrapped)

    def unwrap(self, raw_ids) -> np.ndarray:
        """(F,) wrap-corrected ids for (F,) raw ids fed in order (continuing the state)."""
        return np.array([self.update(r).frame_id for r in raw_ids], dtype=np.int64)
