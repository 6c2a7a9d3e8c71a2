"""The synchronized recorder: cameras armed first, the trigger box started last, one
acquisition thread (:mod:`capture.record.acquisition`) and one writer thread
(:mod:`capture.record.writer`) per camera, a shared compression pool, and a pulse logger
(:mod:`capture.record.pulse_logger`) that feeds the trigger box's pulse records to the
trigger-index matchers.

A take is three steps of :class:`Recorder`: ``_start_take`` (the part, every camera's stream,
ring, writer and acquisition thread, the box last), ``_wait_for_end`` (until the frames, the
time, a stop request, Ctrl-C, a fatal error or a dead thread) and ``_finish`` (the box
stopped, frames in flight drained, threads joined, the diagnostics report and the manifest's
final state).

Each camera is synchronized one of three ways, by its ``CameraSettings.trigger_source``:
``line`` (wired to the trigger box: hardware-synchronized), ``software`` (only with the host
software trigger, :class:`~capture.record.softtrigger.HostTrigger`, in a rig without a box) or
``free-run`` (nothing triggers it: frames get the pulse nearest their host-clock exposure time,
:mod:`capture.record.freerun`). Only ``line`` is hardware-synchronized; the manifest and the
diagnostics say which camera was recorded how.

Nothing is dropped silently: a frame the RAM ring cannot hold becomes a ``host-overflow``
record, a frame that matches no pulse an *unmatched* record, a disconnect an event and a
visible gap; all of it is counted in the diagnostics report (docs/recording.md).
"""

from __future__ import annotations

import contextlib
import math
import os
import re
import signal
import socket
import threading
import time
from collections.abc import Callable, Mapping, Sequence
from concurrent.futures import ThreadPoolExecutor
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

from capture.record import diagnostics
from capture.record.acquisition import AcquisitionThread
from capture.record.chunkwriter import ChunkStreamWriter
from capture.record.freerun import HostTimeMatcher, OffsetTracker
from capture.record.matching import AnchorCoordinator, CameraMatcher, PulseTable
from capture.record.pulse_logger import PulseLogger, box_host_offset_ns
from capture.record.ringbuffer import FrameRing
from capture.record.softtrigger import HostTrigger
from capture.record.status import CameraStatus, RecorderStatus
from capture.record.writer import DISK_FULL_ERRNOS, CameraWriter
from rig.drivers.base import (
    PIXEL_FORMATS,
    CameraDriver,
    CameraSettings,
    DeviceError,
    FrameIdUnwrapper,
    TriggerBox,
    TriggerSource,
)
from rig.errors import ConfigError
from rig.formats.session import (
    CameraInfo,
    DiskBudget,
    PulseLogWriter,
    check_name,
    codec_for,
    create_part,
    is_yuv422,
    part_dir,
    utc_now,
    write_part_manifest,
)

RESERVE_NAME = ".reserve"
RESERVE_BYTES = 256 * 1024
"""Disk space held (``parts/<host>/.reserve``) from the start of a take and given back when it
ends: on a disk the take filled, the diagnostics report (tens of KB for 14 cameras) and the
manifest's final state (written atomically: two copies for a moment) still fit."""


def _reserve(path: Path, size: int) -> None:
    """Hold ``size`` bytes of disk in ``path`` (best effort: a disk too full for it already
    fails the take at its first frames)."""
    try:
        fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_TRUNC, 0o644)
    except OSError:
        return
    try:
        try:
            os.posix_fallocate(fd, 0, size)  # blocks, not a sparse file
        except (OSError, AttributeError):
            os.write(fd, bytes(size))
    except OSError:
        with contextlib.suppress(OSError):
            os.unlink(path)
    finally:
        os.close(fd)


@dataclass
class RecordConfig:
    """How the recorder buffers, compresses and writes."""

    compress: Literal["none", "zstd"] = "none"
    """Lossless compression of the frame payloads; ``zstd`` splits Bayer planes first."""
    zstd_level: int = 1
    """zstd level (1: 300-400 frames/s per core at 1024 px, docs/implementation-notes.md Sec. 3)."""
    compression_workers: int = 0
    """Threads of the shared compression pool; 0: one per CPU core."""
    ring_seconds: float = 4.0
    """Depth of each camera's RAM ring buffer, in seconds at the trigger rate."""
    ring_max_bytes: int = 2 * 1024**3
    """Cap of each camera's ring, bytes (limits ``ring_seconds`` for big frames)."""
    chunk_bytes: int = 1 << 30
    """Chunk files are closed and a new one started past this size, bytes."""
    fsync_interval_s: float | None = 1.0
    """Chunks and indices are fsync'ed this often (bounds the loss on power failure)."""
    read_timeout_s: float = 0.05
    """Timeout of each driver ``read`` call (how fast acquisition threads see a stop)."""
    reconnect_interval_s: float = 0.05
    """Pause between reconnect attempts of a disconnected camera."""
    drain_s: float = 0.5
    """After the box stops, how long frames still in flight are waited for."""
    match_tolerance: float = 0.25
    """A frame matches a pulse when its predicted box time is within this many periods."""
    software_tolerance: float = 0.45
    """Software-triggered cameras: a frame gets the trigger call that preceded its exposure
    when it came at most this many periods after it (freerun.py)."""
    free_run_tolerance: float = 0.5
    """Free-running cameras: a frame gets the pulse nearest its exposure time when within this
    many periods of it (0.5: always the nearest; freerun.py)."""
    anchor_frames: int = 8
    """Frames per segment used to anchor the trigger indices (matching.py)."""
    anchor_timeout_s: float = 1.0
    """How long the consensus anchor waits for cameras that deliver no frame."""
    disk_budget_bytes: int | None = None
    """Stop as on a full disk once the session holds this many bytes (``None``: no cap)."""
    host: str | None = None
    """Name of this capture host in the session (``None``: the machine's host name)."""
    status_interval_s: float = 0.25
    """How often the status callback is called."""

    def __post_init__(self) -> None:
        if self.compress not in ("none", "zstd"):
            raise ConfigError(f"compress must be 'none' or 'zstd', got {self.compress!r}")
        if not 0 < self.match_tolerance < 0.5:
            raise ConfigError(f"match_tolerance must be in (0, 0.5) periods, got "
                              f"{self.match_tolerance}")
        if not 0 < self.software_tolerance < 0.5:
            raise ConfigError(f"software_tolerance must be in (0, 0.5) periods, got "
                              f"{self.software_tolerance}")
        if not 0 < self.free_run_tolerance <= 0.5:
            raise ConfigError(f"free_run_tolerance must be in (0, 0.5] periods, got "
                              f"{self.free_run_tolerance}")
        if self.ring_seconds <= 0:
            raise ConfigError(f"ring_seconds must be positive, got {self.ring_seconds}")


def default_host() -> str:
    name = re.sub(r"[^A-Za-z0-9._-]", "-", socket.gethostname()).lstrip(".-") or "host"
    return name[:64]


@dataclass
class RecordResult:
    """What a recording produced."""

    session: Path
    host: str
    state: str
    """``complete``, ``interrupted``, ``disk-full``, ``write-error``, ``trigger-box-lost``."""
    reason: str | None
    report: dict[str, Any]
    """The diagnostics report (also in parts/<host>/diagnostics.json)."""
    text: str
    """The human-readable report (parts/<host>/diagnostics.txt)."""
    problems: list[str] = field(default_factory=list)
    """What went wrong while finishing (e.g. diagnostics not writable on a full disk)."""


@dataclass
class _Take:
    """What a take's start-up hands to its wait and its shutdown."""

    manifest: dict[str, Any]
    """The part's manifest (status ``recording``), updated when the take ends."""
    sync: dict[str, Any]
    """:meth:`Recorder.synchronization`."""
    table: PulseTable
    """The box's pulses as the pulse logger received them."""
    pool: ThreadPoolExecutor | None
    """The shared compression pool (``None``: no compression)."""
    pulse_log: PulseLogWriter
    """``pulses.bin``."""
    box_offset_ns: float | None
    """Box clock minus host clock at the start (``None``: the box has no clock request)."""
    t_start: float
    """``time.monotonic()`` just before the box started."""
    started_utc: str


# ------------------------------------------------------------------------------ recorder


class Recorder:
    """Record ``cameras`` (rig order) triggered by ``trigger_box`` into ``session``.

    ``trigger_box``: a hardware box, or a :class:`HostTrigger` (software trigger, no box).
    ``settings``: per camera name (default: the line trigger from a box, the software
    trigger from a HostTrigger, with the device's exposure and format; ``free-run`` cameras
    are matched by time). ``rig_cameras``: every camera of the rig in order (other hosts
    record the rest). ``drivers``: driver name per camera, for the manifest.
    """

    def __init__(self, session: str | Path, cameras: Sequence[CameraDriver],
                 trigger_box: TriggerBox, *, rate_hz: float,
                 settings: Mapping[str, CameraSettings] | None = None,
                 config: RecordConfig | None = None, rig_cameras: Sequence[str] | None = None,
                 take: str | None = None, subject: str | None = None,
                 studio_config: Path | None = None, calibration: Path | None = None,
                 drivers: Mapping[str, str] | None = None) -> None:
        self.session = Path(session)
        self.cameras = list(cameras)
        names = [c.name for c in self.cameras]
        if not names:
            raise ConfigError("no cameras to record")
        for n in names:
            check_name(n, "camera")
            if names.count(n) > 1:
                raise ConfigError(f"camera {n!r} is listed twice")
        unknown = sorted(set(settings or {}) - set(names))
        if unknown:
            raise ConfigError(f"settings for unknown cameras {unknown}")
        if not rate_hz > 0:
            raise ConfigError(f"the trigger rate must be positive, got {rate_hz}")
        self.box = trigger_box
        self.rate_hz = float(rate_hz)
        self.host_trigger = trigger_box if isinstance(trigger_box, HostTrigger) else None
        """The box when it is the host software trigger (its trigger calls, stats)."""
        self.software_trigger = self.host_trigger is not None
        default: TriggerSource = "software" if self.software_trigger else "line"
        self.settings = {n: (settings or {}).get(n) or CameraSettings(trigger_source=default)
                         for n in names}
        self.sync_modes = {n: s.trigger_source for n, s in self.settings.items()}
        """Per camera: ``line``, ``software`` or ``free-run``."""
        for n, mode in self.sync_modes.items():
            if mode == "software" and not self.software_trigger:
                raise ConfigError(f"camera {n!r} is set to the software trigger, which needs "
                                  f"the host software trigger (trigger_box.driver: none); with "
                                  f"a trigger box, wire the camera to it (line) or let it "
                                  f"free-run")
            if mode == "line" and self.software_trigger:
                raise ConfigError(f"camera {n!r} is set to the line trigger but the rig has no "
                                  f"trigger box (trigger_box.driver: none); use the software "
                                  f"trigger or free-run")
        self.config = config or RecordConfig()
        self.host = check_name(self.config.host or default_host(), "host")
        self.rig_cameras = list(rig_cameras) if rig_cameras is not None else names
        self.take, self.subject = take, subject
        self.studio_config, self.calibration = studio_config, calibration
        self.drivers = dict(drivers or {})
        self._fatal: tuple[str, str] | None = None
        self._fatal_lock = threading.Lock()
        self._stopping = threading.Event()
        self._interrupted = threading.Event()
        self._last_status: tuple[float, dict[str, int], int] | None = None

    # --------------------------------------------------------------------------- setup
    def _check_session(self) -> None:
        pdir = part_dir(self.session, self.host)
        clash = [str(p) for p in [pdir, *(self.session / "cameras" / c.name
                                          for c in self.cameras)] if p.exists()]
        if clash:
            raise ConfigError(f"session folder {self.session} exists and already holds "
                              f"{', '.join(clash)}; choose a new --session folder")

    def _open_cameras(self) -> None:
        opened = []
        try:
            for cam in self.cameras:
                cam.open()
                opened.append(cam)
                cam.configure(self.settings[cam.name])
                if cam.pixel_format not in PIXEL_FORMATS:
                    raise ConfigError(f"camera {cam.name!r}: pixel format {cam.pixel_format!r} "
                                      f"is not one the recorder handles "
                                      f"({', '.join(PIXEL_FORMATS)})")
                if is_yuv422(cam.pixel_format) and cam.image_size[0] % 2:
                    raise ConfigError(f"camera {cam.name!r}: YUV422_8 needs an even image "
                                      f"width (one chroma pair every two pixels), got "
                                      f"{cam.image_size[0]}")
        except BaseException:
            for cam in opened:
                with contextlib.suppress(DeviceError):
                    cam.close()
            raise

    def _camera_info(self, cam: CameraDriver) -> CameraInfo:
        s = self.settings[cam.name]
        width, height = cam.image_size
        return CameraInfo(
            name=cam.name, image_size=(width, height), pixel_format=cam.pixel_format,
            codec=codec_for(self.config.compress, cam.pixel_format, cam.image_size),
            host=self.host, serial=cam.serial,
            driver=self.drivers.get(cam.name, type(cam).__name__),
            frame_id_bits=cam.frame_id_bits, frame_id_skips_zero=cam.frame_id_skips_zero,
            settings={k: v for k, v in asdict(s).items() if v is not None},
            # a driver that decodes compressed frames says how they came (V4L2's MJPG)
            delivered_codec=getattr(cam, "delivered_codec", None))

    def _ring_slots(self, info: CameraInfo) -> int:
        frame_bytes = math.prod(info.frame_shape) * info.dtype.itemsize
        want = math.ceil(self.config.ring_seconds * self.rate_hz)
        return max(2, min(max(want, 4), self.config.ring_max_bytes // frame_bytes))

    def _set_fatal(self, state: str, message: str) -> None:
        with self._fatal_lock:
            if self._fatal is None:
                self._fatal = (state, message)

    def _on_write_error(self, camera: str, err: OSError) -> None:
        if err.errno in DISK_FULL_ERRNOS:
            self._set_fatal("disk-full", f"disk full while writing camera {camera!r} ({err})")
        else:
            self._set_fatal("write-error", f"writing camera {camera!r} failed ({err})")

    # ----------------------------------------------------------------------------- run
    def run(self, *, frames: int | None = None, seconds: float | None = None,
            stop: threading.Event | None = None,
            on_status: Callable[[RecorderStatus], None] | None = None) -> RecordResult:
        """Record until ``frames`` pulses, ``seconds``, ``stop`` is set, Ctrl-C, or a fatal
        error (disk full, trigger box lost); then stop cleanly and write diagnostics."""
        if frames is not None and frames < 1:
            raise ConfigError(f"--frames must be at least 1, got {frames}")
        if seconds is not None and not seconds > 0:
            raise ConfigError(f"--seconds must be positive, got {seconds}")
        self._check_session()
        old_xfsz = old_int = None
        if threading.current_thread() is threading.main_thread():
            if hasattr(signal, "SIGXFSZ"):
                # a file-size limit must give EFBIG (handled as a full disk), not kill us
                old_xfsz = signal.signal(signal.SIGXFSZ, signal.SIG_IGN)
            # Ctrl-C asks for a clean stop; a second one during the stop does not cut it short
            old_int = signal.signal(signal.SIGINT, lambda *_: self._interrupted.set())
        try:
            self._open_cameras()
        except BaseException:
            self._restore_signals(old_xfsz, old_int)
            raise
        try:
            if self._interrupted.is_set():
                raise KeyboardInterrupt
            self.box.open()
            self.box.set_rate(self.rate_hz)
            offset = self._offset_tracker()
            if self.host_trigger is not None:
                self.host_trigger.attach([c for c in self.cameras
                                 if self.sync_modes[c.name] == "software"])
            return self._record(frames, seconds, stop, on_status, offset)
        finally:
            for cam in self.cameras:
                with contextlib.suppress(DeviceError):
                    cam.close()
            with contextlib.suppress(DeviceError):
                self.box.close()
            self._restore_signals(old_xfsz, old_int)

    def _offset_tracker(self) -> OffsetTracker | None:
        """Box clock minus host clock for free-running cameras (``None``: there are none)."""
        free = [n for n, m in self.sync_modes.items() if m == "free-run"]
        if not free:
            return None
        if self.software_trigger:
            return OffsetTracker(lambda: 0.0)  # the pulses are stamped with the host clock
        tracker = OffsetTracker(lambda: box_host_offset_ns(self.box))
        if tracker.value is None:
            raise ConfigError(f"free-running cameras {free} are matched to the pulses by "
                              f"time, which needs the trigger box's clock request; "
                              f"{self.box.name} has none: wire the cameras to the box")
        return tracker

    def synchronization(self) -> dict[str, Any]:
        """How the recording is synchronized (manifest and diagnostics)."""
        unsynced = sorted(n for n, m in self.sync_modes.items() if m != "line")
        if self.host_trigger is not None:
            summary = self.host_trigger.synchronization
        elif unsynced:
            summary = (f"trigger box; cameras {', '.join(unsynced)} free-run: not "
                       f"hardware-synchronized")
        else:
            summary = "hardware (trigger box)"
        return {"summary": summary, "hardware_synchronized": not unsynced,
                "cameras": dict(self.sync_modes),
                "free_run_tolerance_periods": (self.config.free_run_tolerance
                                               if "free-run" in self.sync_modes.values()
                                               else None)}

    @staticmethod
    def _restore_signals(old_xfsz, old_int) -> None:
        if old_xfsz is not None:
            signal.signal(signal.SIGXFSZ, old_xfsz)
        if old_int is not None:
            signal.signal(signal.SIGINT, old_int)

    def _record(self, frames, seconds, stop, on_status, offset) -> RecordResult:
        take = self._start_take(frames, seconds, offset)
        state, reason = self._wait_for_end(take, frames, seconds, stop, on_status)
        return self._finish(take, frames, state, reason, offset)

    # ------------------------------------------------------------------------ start-up
    def _create_part(self, frames, seconds) -> tuple[dict, list[CameraInfo], dict[str, Any]]:
        """This host's part of the session (manifest ``recording``): (manifest, the cameras'
        descriptions, :meth:`synchronization`)."""
        cfg = self.config
        infos = [self._camera_info(c) for c in self.cameras]
        sync = self.synchronization()
        manifest = create_part(
            self.session, self.host, [c.name for c in self.cameras], take=self.take,
            subject=self.subject, rig_cameras=self.rig_cameras,
            studio_config=self.studio_config, calibration=self.calibration,
            settings={"recorder": asdict(cfg), "frames": frames, "seconds": seconds,
                      "cameras": {i.name: i.settings for i in infos}},
            trigger={"rate_hz": self.rate_hz, "box": self.box.name, "serial": self.box.serial,
                     "pulse_file": "pulses.bin", "synchronization": sync["summary"],
                     "hardware_synchronized": sync["hardware_synchronized"],
                     "camera_sync": sync["cameras"]})
        return manifest, infos, sync

    def _matcher(self, camera: str, table: PulseTable, coordinator: AnchorCoordinator,
                 offset: OffsetTracker | None) -> CameraMatcher | HostTimeMatcher:
        """How the camera's frames get their trigger indices, by its sync mode."""
        cfg = self.config
        mode = self.sync_modes[camera]
        if mode == "free-run":
            assert offset is not None  # _offset_tracker: there are free-running cameras
            return HostTimeMatcher(camera, table, offset, tolerance=cfg.free_run_tolerance)
        if mode == "software":  # against its own trigger calls (host clock)
            return HostTimeMatcher(camera, self._call_tables[camera], lambda: 0.0,
                                   tolerance=cfg.software_tolerance, rule="preceding")
        return CameraMatcher(camera, table, coordinator, tolerance=cfg.match_tolerance,
                             anchor_frames=cfg.anchor_frames, stopping=self._stopping)

    def _start_take(self, frames, seconds, offset) -> _Take:
        """Create the part, then per camera its stream, ring, writer and acquisition thread,
        and the pulse logger; arm the cameras, start the threads, and the box (the sync
        master) last. A failure on the way leaves the part marked ``failed``."""
        cfg = self.config
        manifest, infos, sync = self._create_part(frames, seconds)
        _reserve(self._reserve_path(), RESERVE_BYTES)
        budget = DiskBudget(cfg.disk_budget_bytes) if cfg.disk_budget_bytes else None
        table = PulseTable(self.rate_hz)
        # a software-triggered camera is matched against its own trigger calls (softtrigger.py)
        self._call_tables = {c.name: PulseTable(self.rate_hz) for c in self.cameras
                             if self.sync_modes[c.name] == "software"}
        coordinator = AnchorCoordinator([c.name for c in self.cameras
                                         if self.sync_modes[c.name] == "line"],
                                        cfg.anchor_timeout_s)
        pool = (ThreadPoolExecutor(cfg.compression_workers or os.cpu_count() or 2,
                                   thread_name_prefix="compress")
                if cfg.compress != "none" else None)
        self.rings: dict[str, FrameRing] = {}
        self.acquirers: dict[str, AcquisitionThread] = {}
        self.writers: dict[str, CameraWriter] = {}
        self.pulse_logger: PulseLogger | None = None
        streams: list[ChunkStreamWriter] = []
        try:
            # every camera's folder and camera.json (atomic) right after the manifest, before
            # the rings are allocated and touched (seconds for 14 cameras): a recorder killed
            # during start-up leaves described, empty streams, not cameras without a folder
            for info in infos:
                streams.append(ChunkStreamWriter(self.session / "cameras" / info.name, info,
                                                 chunk_bytes=cfg.chunk_bytes,
                                                 fsync_interval_s=cfg.fsync_interval_s,
                                                 budget=budget))
            for cam, info, stream in zip(self.cameras, infos, streams):
                ring = FrameRing(self._ring_slots(info), info.frame_shape, info.dtype,
                                 name=cam.name)
                matcher = self._matcher(cam.name, table, coordinator, offset)
                self.rings[cam.name] = ring
                self.writers[cam.name] = CameraWriter(
                    ring, stream, matcher, FrameIdUnwrapper.for_camera(cam), pool=pool,
                    zstd_level=cfg.zstd_level,
                    max_trigger_index=None if frames is None else frames - 1,
                    on_fatal=self._on_write_error)
                self.acquirers[cam.name] = AcquisitionThread(
                    cam, ring, self.settings[cam.name], read_timeout_s=cfg.read_timeout_s,
                    reconnect_interval_s=cfg.reconnect_interval_s)
            pulse_log = PulseLogWriter(part_dir(self.session, self.host) / "pulses.bin")
            self.pulse_logger = PulseLogger(
                self.box, table, pulse_log, offset=None if self.software_trigger else offset,
                call_tables=self._call_tables,
                on_fatal=lambda s, e: self._set_fatal(s, f"{self.box.name}: {e}"))
            for cam in self.cameras:
                cam.start()  # armed before the first pulse
            for t in [*self.writers.values(), *self.acquirers.values(), self.pulse_logger]:
                t.start()
            self._table = table
            box_offset = box_host_offset_ns(self.box)
            t_start = self._t_start = time.monotonic()
            started_utc = utc_now()
            self.box.start()  # the sync master starts last
        except BaseException as err:
            self._abort_setup(manifest, streams, pool, err)
            raise
        return _Take(manifest=manifest, sync=sync, table=table, pool=pool, pulse_log=pulse_log,
                     box_offset_ns=box_offset, t_start=t_start, started_utc=started_utc)

    # ------------------------------------------------------------------------ the take
    def _wait_for_end(self, take: _Take, frames, seconds, stop,
                      on_status) -> tuple[str, str | None]:
        """Wait (calling ``on_status`` every ``status_interval_s``) until ``frames`` pulses,
        ``seconds``, ``stop``, Ctrl-C, a fatal error or a dead thread; the recording's state
        and stop reason."""
        try:
            next_status = 0.0
            while True:
                if self._fatal is not None:
                    return self._fatal
                if frames is not None and take.table.last_index >= frames - 1:
                    return "complete", None
                if seconds is not None and time.monotonic() - take.t_start >= seconds:
                    return "complete", None
                if stop is not None and stop.is_set():
                    return "interrupted", "stopped on request"
                if self._interrupted.is_set():
                    return "interrupted", "Ctrl-C"
                dead = [n for n, a in self.acquirers.items() if a.exception is not None]
                dead += [n for n, w in self.writers.items() if w.exception is not None]
                if dead:
                    return "failed", f"internal error in cameras {sorted(set(dead))}"
                if on_status is not None and time.monotonic() >= next_status:
                    on_status(self.status())
                    next_status = time.monotonic() + self.config.status_interval_s
                time.sleep(0.005)
        except KeyboardInterrupt:
            return "interrupted", "Ctrl-C"

    # ------------------------------------------------------------------------ shutdown
    def _finish(self, take: _Take, frames, state: str, reason: str | None,
                offset: OffsetTracker | None) -> RecordResult:
        """Stop everything (:meth:`_shutdown`), write the diagnostics report and close the
        manifest with the final state; what could not be written is in ``problems``."""
        problems = self._shutdown(frames, take.table, take.pool, take.pulse_log)
        if state == "complete" and self._fatal is not None:
            state, reason = self._fatal
        # room for the report and the manifest's final state, even on a full disk
        self._reserve_path().unlink(missing_ok=True)
        stopped_utc = utc_now()
        table = take.table
        n_expected = table.last_index + 1 if frames is None else min(frames,
                                                                      table.last_index + 1)
        report = diagnostics.build_report(
            self.session, host=self.host, cameras=[c.name for c in self.cameras],
            n_expected=n_expected, rate_hz=self.rate_hz, box_offset_ns=take.box_offset_ns,
            runtime=self._runtime_counts(), state=state, reason=reason,
            started_utc=take.started_utc, stopped_utc=stopped_utc,
            duration_s=round(time.monotonic() - take.t_start, 3),
            box={"name": self.box.name, "serial": self.box.serial,
                 "pulses": table.total if table.total is not None else len(table),
                 "records_received": len(table),
                 "records_lost": getattr(self.box, "lost_records", None)},
            sync={**take.sync, "software_trigger": self.host_trigger.stats()
                  if self.host_trigger is not None else None,
                  "box_offset_measurements": None if offset is None else offset.samples})
        text = diagnostics.report_text(report)
        try:
            diagnostics.write_report(part_dir(self.session, self.host), report, text)
        except OSError as err:
            problems.append(f"could not write the diagnostics report: {err}")
        manifest = take.manifest
        manifest.update(status=state, stop_reason=reason, stop_time_utc=stopped_utc,
                        pulses=report["trigger"]["pulses"], frames_expected=n_expected)
        try:
            write_part_manifest(self.session, self.host, manifest)
        except OSError as err:
            problems.append(f"could not update the manifest: {err}")
        return RecordResult(self.session, self.host, state, reason, report, text, problems)

    def _runtime_counts(self) -> dict[str, dict[str, Any]]:
        """Per camera, what its ring, writer, acquisition thread and matcher counted (the
        diagnostics report's ``runtime``)."""
        return {name: {"ring": self.rings[name].stats(),
                       "writer": self.writers[name].stats(),
                       "acquisition": {"frames": a.frames, "disconnects": a.disconnects,
                                       "reconnects": a.reconnects, "errors": a.errors,
                                       "failed": a.failed},
                       "events": self.writers[name].events,
                       "anchors": self.writers[name].matcher.anchors,
                       "clock_rate_ppm": round(self.writers[name].matcher.device_rate_ppm, 3)}
                for name, a in self.acquirers.items()}

    def _abort_setup(self, manifest: dict, streams: list[ChunkStreamWriter], pool,
                     err: BaseException) -> None:
        """Undo a start that failed half-way; the part is left marked ``failed``."""
        self._stopping.set()
        for a in self.acquirers.values():
            a.stop_acquiring.set()
            if a.is_alive():
                a.join(5.0)
            else:
                a.ring.close()
        for w in self.writers.values():
            if w.is_alive():
                w.join(5.0)
        for stream in streams:
            with contextlib.suppress(OSError):
                stream.close()
        if self.pulse_logger is not None and self.pulse_logger.is_alive():
            self.pulse_logger.stop()
        if pool is not None:
            pool.shutdown(wait=False)
        manifest.update(status="failed", stop_reason=f"{type(err).__name__}: {err}",
                        stop_time_utc=utc_now())
        self._reserve_path().unlink(missing_ok=True)
        with contextlib.suppress(OSError):
            write_part_manifest(self.session, self.host, manifest)

    def _reserve_path(self) -> Path:
        return part_dir(self.session, self.host) / RESERVE_NAME

    def _shutdown(self, frames, table: PulseTable, pool, pulse_log: PulseLogWriter) -> list[str]:
        problems = []
        self._stopping.set()
        total = None
        try:
            self.box.stop()
            total = self.box.pulse_count()
        except DeviceError as err:
            problems.append(f"stopping the trigger box failed: {err}")
        assert self.pulse_logger is not None  # the take started
        self.pulse_logger.stop()
        self.pulse_logger.poll()
        table.finish(total)
        for calls in self._call_tables.values():
            calls.finish(total)
        target = table.last_index if frames is None else min(frames - 1, table.last_index)
        deadline = time.monotonic() + self.config.drain_s
        while time.monotonic() < deadline and self._fatal is None:
            if all(w.last_trigger_index >= target or not a.connected or a.failed
                   for w, a in zip(self.writers.values(), self.acquirers.values())):
                break
            time.sleep(0.01)
        for a in self.acquirers.values():
            a.stop_acquiring.set()
        for a in self.acquirers.values():
            a.join()
        for w in self.writers.values():
            w.join()
        if pool is not None:
            pool.shutdown(wait=True)
        try:
            pulse_log.close()
        except OSError as err:
            problems.append(f"closing the pulse log failed: {err}")
        threads: list[tuple[str, AcquisitionThread | CameraWriter]] = [
            *self.acquirers.items(), *self.writers.items()]
        for name, t in threads:
            if t.exception is not None:
                problems.append(f"camera {name!r}: {type(t.exception).__name__}: "
                                f"{t.exception}")
        return problems

    # --------------------------------------------------------------------------- status
    def status(self) -> RecorderStatus:
        now = time.monotonic()
        frames = {n: a.frames for n, a in self.acquirers.items()}
        written = sum(w.bytes_written for w in self.writers.values())
        prev = self._last_status
        self._last_status = (now, frames, written)
        dt = (now - prev[0]) if prev else 0.0
        cams = []
        for name, a in self.acquirers.items():
            w, ring = self.writers[name], self.rings[name]
            fps = (frames[name] - prev[1][name]) / dt if prev and dt > 0 else 0.0
            cams.append(CameraStatus(name=name, acquired=a.frames, written=w.frames_written,
                                     fps=fps, missing=w.missing, ring_fill=ring.fill,
                                     ring_high_water=ring.high_water / ring.n_slots,
                                     overflows=ring.overflows, connected=a.connected,
                                     disconnects=a.disconnects))
        rate = (written - prev[2]) / dt / 1e6 if prev and dt > 0 else 0.0
        return RecorderStatus(elapsed_s=now - self._t_start, pulses=len(self._table),
                              rate_hz=self.rate_hz, cameras=cams, disk_mb_s=rate,
                              bytes_written=written)
