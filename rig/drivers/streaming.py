"""The acquisition loop the streaming camera drivers share; each driver supplies the device calls.

Aravis (GigE / USB3 Vision), V4L2 and DepthAI deliver frames the same way, and
:class:`StreamingCamera` holds that once:

* **Options**: ``Driver(name, device, **options)``; the keys are the fields of the driver's
  options dataclass (:attr:`StreamingCamera.options_type`), an unknown key is a
  :class:`~rig.errors.ConfigError` listing the valid ones.
* **start()**: a no-op while streaming; otherwise the device gets its buffers
  (:meth:`~StreamingCamera._open_stream`: a GigE stream pool, V4L2 MMAP buffers, a depthai
  host queue), the frame-id unwrapper and the counters restart, and the device starts
  sending (:meth:`~StreamingCamera._begin_streaming`).
* **read(timeout_s)**: one deadline for the whole call. The driver waits for the next raw
  buffer until it (:meth:`~StreamingCamera._wait_for_buffer`; ``None``: nothing came);
  ``host_monotonic_ns`` is stamped the moment a buffer arrives; the buffer becomes a
  :class:`~rig.drivers.base.Frame` (:meth:`~StreamingCamera._to_frame`) and is handed back
  to the device whatever happens (:meth:`~StreamingCamera._requeue`). A buffer that holds no
  deliverable frame (Aravis: never filled, or its leader packet lost) is counted by the
  driver and does not end the wait before the deadline.
* **Frame ids**: the driver unwraps each raw id with ``self._ids`` (a
  :class:`~rig.drivers.base.FrameIdUnwrapper` of the driver's ``frame_id_bits``); the
  frame's ``extra["frames_skipped"]`` is the gap since the previous delivered frame, and an id
  that stepped back or repeated is flagged (``frame_id_backwards`` / ``frame_id_repeated``).
* **Counters** (``stats()``, since the last ``start()``): ``frames_delivered``,
  ``frames_skipped`` (the sum of the frames' gaps), ``frames_incomplete`` where the driver
  keeps it (any status but OK), plus the driver's own.
* **Link loss**: :class:`~rig.drivers.base.DeviceDisconnected`. Where frames already on the
  host survive the loss (:attr:`StreamingCamera.frames_survive_link_loss`, Aravis), ``read``
  keeps returning them, past the deadline too, until the driver's wait raises. No driver
  reconnects by itself; the recorder re-opens the camera (its acquisition thread).

The simulated camera (``rig.drivers.simulated.hardware``) does not use this class: it plays a
whole device (trigger fan-out, fault plans, outages) under one condition variable.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping
from dataclasses import fields
from typing import Any, ClassVar

import numpy as np

from rig.drivers.base import (
    CameraSettings,
    DeviceDisconnected,
    DeviceError,
    Frame,
    FrameIdUnwrapper,
    FrameStatus,
    OpenCloseContext,
    UnwrappedId,
)
from rig.errors import ConfigError


def int_tuple(values) -> tuple[int, ...]:
    """An option given as a list (YAML) as a tuple of ints, e.g. ``image_size``."""
    return tuple(int(v) for v in values)


def parse_options(options_type: type, label: str, camera: str, options: dict[str, Any],
                  converters: Mapping[str, Callable[[Any], Any]] | None = None) -> Any:
    """``options_type(**options)``, after refusing unknown keys (a ``ConfigError`` naming the
    camera and listing the valid keys) and converting the non-``None`` values that have a
    converter (lists from YAML to tuples)."""
    valid = {f.name for f in fields(options_type)}
    unknown = sorted(set(options) - valid)
    if unknown:
        raise ConfigError(f"camera {camera!r}: unknown {label} options {unknown}; valid: "
                          f"{sorted(valid)}")
    for key, convert in (converters or {}).items():
        if options.get(key) is not None:
            options[key] = convert(options[key])
    return options_type(**options)


class StreamingCamera(OpenCloseContext):
    """The shared part of a streaming camera driver (see the module docstring).

    A subclass sets the class attributes, calls ``super().__init__(name, device, options)``
    and implements the hooks; it keeps ``open``, ``configure``, ``stop``, ``close`` and
    ``trigger_software``, which are device calls through and through.
    """

    options_type: ClassVar[type]
    """The options dataclass (``AravisOptions``, ...): the valid ``**options``."""
    driver_label: ClassVar[str]
    """The driver's name in messages (``Aravis``, ``V4L2``, ``DepthAI``)."""
    option_converters: ClassVar[Mapping[str, Callable[[Any], Any]]] = {}
    """Per option: how a value read from YAML becomes the dataclass's type."""
    counter_names: ClassVar[tuple[str, ...]] = ("frames_delivered", "frames_skipped")
    """The keys of ``stats()`` the driver counts (``frames_incomplete`` when it has it)."""
    frames_survive_link_loss: ClassVar[bool] = False
    """Frames already on the host stay readable after the link is lost (Aravis's stream
    outlives the control channel): ``read`` returns them before it raises."""
    link_lost_advice: ClassVar[str] = "the link to the device was lost; call open()"
    """What ``_require_open`` tells the caller after a link loss."""

    frame_id_bits: int
    frame_id_skips_zero: bool

    def __init__(self, name: str, device: str, options: dict[str, Any]) -> None:
        self.options = parse_options(self.options_type, self.driver_label, name, options,
                                     self.option_converters)
        self._name = name
        self.device = device
        self._image_size: tuple[int, int] = (0, 0)
        self._settings = CameraSettings(trigger_source="free-run", trigger_line=None,
                                        frame_rate_hz=30.0)
        self._ids = FrameIdUnwrapper(self.frame_id_bits, self.frame_id_skips_zero, device=name)
        self._counts = dict.fromkeys(self.counter_names, 0)

    # ------------------------------------------------------------------------- properties
    @property
    def name(self) -> str:
        return self._name

    @property
    def image_size(self) -> tuple[int, int]:
        """(width, height) pixels of the frames the device delivers."""
        return self._image_size

    @property
    def settings(self) -> CameraSettings:
        """The settings in force after ``configure`` (read back from the device where it can:
        rounded values)."""
        return self._settings

    def __repr__(self) -> str:
        return f"{type(self).__name__}({self._name!r}, {self.device!r})"

    # ------------------------------------------------------------------------- hooks
    def _is_open(self) -> bool:
        """``open()`` succeeded and ``close()`` has not been called since."""
        raise NotImplementedError

    def _link_lost(self) -> bool:
        """The device is known to be gone (an open camera whose link was lost)."""
        return False

    def _active_stream(self) -> Any:
        """The device's stream object ``read`` takes buffers from (``None``: not started)."""
        raise NotImplementedError

    def _is_streaming(self) -> bool:
        """``start()`` has nothing to do."""
        return self._active_stream() is not None

    def _open_stream(self) -> None:
        """Give the device its buffers (the stream is readable afterwards)."""
        raise NotImplementedError

    def _begin_streaming(self) -> None:
        """Tell the device to start sending, after the counters were reset (Aravis:
        AcquisitionStart); a device that started in ``_open_stream`` has nothing to do."""

    def _wait_for_buffer(self, stream: Any, deadline: float) -> Any:
        """The next raw buffer of ``stream``, waiting until ``deadline`` (``time.monotonic()``)
        at most; ``None`` when none came. Raises ``DeviceDisconnected`` on a link loss (after
        the buffers already on the host, where they survive it)."""
        raise NotImplementedError

    def _to_frame(self, raw: Any, host_ns: int) -> Frame | None:
        """The frame in ``raw`` (build it with :meth:`_frame`); ``None`` for a buffer without a
        deliverable frame, which the driver must count in one of its counters."""
        raise NotImplementedError

    def _requeue(self, stream: Any, raw: Any) -> None:
        """Hand ``raw`` back to the device (called even when ``_to_frame`` raised)."""

    # ------------------------------------------------------------------------- the loop
    def _require_open(self, what: str, *, lost_ok: bool = False) -> None:
        """Raise unless the camera is open and (unless ``lost_ok``) its link is up."""
        if not self._is_open():
            raise DeviceError(self._name, f"{what} needs an open camera; call open() first")
        if self._link_lost() and not lost_ok:
            raise DeviceDisconnected(self._name, f"{what}: {self.link_lost_advice}")

    def _reset_counters(self) -> None:
        self._counts = dict.fromkeys(self._counts, 0)

    def start(self) -> None:
        """Buffers to the device, frame ids and counters from scratch, then streaming."""
        self._require_open("start()")
        if self._is_streaming():
            return
        self._open_stream()
        self._ids.reset()
        self._reset_counters()
        self._begin_streaming()

    def _readable_stream(self) -> Any:
        self._require_open("read()", lost_ok=self.frames_survive_link_loss)
        stream = self._active_stream()
        if stream is None:
            raise DeviceError(self._name, "read() before start()")
        return stream

    def read(self, timeout_s: float) -> Frame | None:
        """The next frame in device order, ``None`` if none arrives within ``timeout_s``."""
        stream = self._readable_stream()
        deadline = time.monotonic() + timeout_s
        while True:
            raw = self._wait_for_buffer(stream, deadline)
            if raw is None:
                return None
            host_ns = time.monotonic_ns()
            try:
                frame = self._to_frame(raw, host_ns)
            finally:
                self._requeue(stream, raw)
            if frame is not None:
                self._count(frame)
                return frame
            # a buffer without a frame: wait on, unless the deadline passed (after a link
            # loss the wait drains the host's buffers and then raises)
            if time.monotonic() >= deadline and not self._link_lost():
                return None

    def _frame(self, raw_id: int, step: UnwrappedId, image: np.ndarray, device_timestamp_ns: int,
               host_ns: int, status: FrameStatus = FrameStatus.OK, **extra: Any) -> Frame:
        """A delivered frame: ``extra`` after ``frames_skipped``, then the id flags."""
        extra = {"frames_skipped": step.skipped, **extra}
        if step.backwards or step.repeated:
            extra["frame_id_backwards" if step.backwards else "frame_id_repeated"] = True
        return Frame(image=image, camera=self._name, device_frame_id=raw_id,
                     device_timestamp_ns=device_timestamp_ns, host_monotonic_ns=host_ns,
                     status=status, extra=extra)

    def _count(self, frame: Frame) -> None:
        counts = self._counts
        counts["frames_delivered"] += 1
        counts["frames_skipped"] += frame.extra["frames_skipped"]
        if frame.status is not FrameStatus.OK and "frames_incomplete" in counts:
            counts["frames_incomplete"] += 1

    def stats(self) -> dict[str, int]:
        """The counters (:attr:`counter_names`) since the last ``start()``."""
        return dict(self._counts)
