"""Writing a session: :class:`CameraStreamWriter` appends one camera's frame records (chunks,
``index.bin``, ``events.jsonl``; crash-safe appends) on the steps it shares with the recorder's
writer (:mod:`rig.formats.session.stream`: the folder, the chunk files, the fsync order, the
:class:`DiskBudget`), and :class:`SessionWriter` writes a whole session from images (the
simulated studio, converters, tests) in the recorder's format."""

from __future__ import annotations

import contextlib
import os
import time
from collections.abc import Sequence
from dataclasses import asdict
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import numpy as np

from rig.errors import ConfigError, ShapeError
from rig.formats.session.codecs import codec_for, encode
from rig.formats.session.layout import (
    CHUNK_HEADER_SIZE,
    FRAME_HEADER_SIZE,
    INDEX_RECORD_SIZE,
    STATUS_CODES,
    CameraInfo,
    FrameRecord,
    chunk_name,
)
from rig.formats.session.parts import create_part, utc_now, write_part_manifest
from rig.formats.session.stream import CameraStreamFiles, DiskBudget, crc32, write_all


class CameraStreamWriter(CameraStreamFiles):
    """Appends frame records of one camera: chunk files, ``index.bin``, ``events.jsonl``.

    Each record goes to the chunk first (one ``writev`` of header + payload), then its index
    record; both files are plain unbuffered appends, so after a crash of the process every
    record written so far is in the files. ``fsync_interval_s``: chunk and index are
    fsync'ed this often (0: after every record; ``None``: only at chunk end and close).
    The folder, the chunk files and the order of the fsyncs are :class:`CameraStreamFiles`'s.
    Not thread-safe: one writer thread per camera.
    """

    def __init__(self, folder: Path, info: CameraInfo, *, chunk_bytes: int = 1 << 30,
                 fsync_interval_s: float | None = 1.0, budget: DiskBudget | None = None,
                 drop_cache: bool = True) -> None:
        self._synced_size = 0
        self._last_sync = time.monotonic()
        super().__init__(folder, info, chunk_bytes=chunk_bytes,
                         fsync_interval_s=fsync_interval_s, budget=budget, drop_cache=drop_cache)

    # -- files
    def _open_chunk(self) -> None:
        self._close_chunk()
        self._chunk_no += 1
        self._chunk_fd = self._create_chunk_file(self._chunk_no)
        self._dir_dirty = True  # its name is synced after its data (_sync)
        self._chunk_size = self._synced_size = 0
        self._append(self._chunk_header(self._chunk_no))

    def _close_chunk(self) -> None:
        if self._chunk_fd >= 0:
            with contextlib.suppress(OSError):
                self._sync()
            os.close(self._chunk_fd)
            self._chunk_fd = -1

    def _append(self, *parts: bytes | memoryview) -> None:
        total = sum(len(p) for p in parts)
        path = self.folder / chunk_name(self._chunk_no)
        if self.budget is not None:
            self.budget.take(total, path)
        start = self._chunk_size
        try:
            write_all(self._chunk_fd, parts)
        except OSError:
            # cut the torn record so the chunk ends on a record boundary (works on a full disk)
            with contextlib.suppress(OSError):
                os.ftruncate(self._chunk_fd, start)
            raise
        self._chunk_size += total
        self.bytes_written += total

    def _sync(self) -> None:
        if self._chunk_fd >= 0:
            self._fsync_chunk(self._chunk_fd, (0, self._chunk_size))
            self._synced_size = self._chunk_size
        self._fsync_index(self._index_fd)
        self._last_sync = time.monotonic()

    # -- records
    def write(self, record: FrameRecord, payload: bytes | memoryview = b"") -> FrameRecord:
        """Append one record (``payload`` already encoded with ``record.codec``); fills in
        ``payload_len``, ``payload_crc``, ``chunk`` and ``offset`` and returns the record."""
        record.payload_len = len(payload)
        record.payload_crc = crc32(payload) if len(payload) else 0
        size = FRAME_HEADER_SIZE + len(payload)
        if self._chunk_fd < 0 or (self._chunk_size + size > self.chunk_bytes
                                  and self._chunk_size > CHUNK_HEADER_SIZE):
            self._open_chunk()
        record.chunk, record.offset = self._chunk_no, self._chunk_size
        self._append(record.pack_header(), payload)
        if self.budget is not None:
            self.budget.take(INDEX_RECORD_SIZE, self.folder / "index.bin")
        os.write(self._index_fd, record.pack_index())
        self.records_written += 1
        if self.fsync_interval_s is not None and (
                time.monotonic() - self._last_sync >= self.fsync_interval_s):
            self._sync()
        return record

    def close(self) -> None:
        try:
            self._close_chunk()
            with contextlib.suppress(OSError):
                os.fsync(self._index_fd)
        finally:
            if self._index_fd >= 0:
                os.close(self._index_fd)
                self._index_fd = -1
            self._events.close()


# ----------------------------------------------------------------------------- SessionWriter


class SessionWriter:
    """Write a session directly from images (the simulated studio, converters, tests).

    ``cameras``: names (stream layout taken from each camera's first image; Mono8 / Mono16 /
    RGB8) or :class:`CameraInfo` (e.g. a Bayer pixel format). ``compress``: 'none' or 'zstd'.
    Writes the same format as the recorder, as host ``host``; several writers with disjoint
    cameras and different hosts may write one session folder.
    """

    def __init__(self, path: str | Path, cameras: Sequence[str | CameraInfo], *,
                 host: str = "sim", compress: str = "none", zstd_level: int = 1,
                 rig_cameras: Sequence[str] | None = None, take: str | None = None,
                 subject: str | None = None, frame_rate_hz: float | None = None,
                 studio_config: Path | None = None, calibration: Path | None = None,
                 settings: dict[str, Any] | None = None, chunk_bytes: int = 1 << 30,
                 fsync_interval_s: float | None = None) -> None:
        self.path = Path(path)
        self.host = host
        self.compress = compress
        codec_for(compress, "Mono8", (2, 2))  # validates compress
        self.zstd_level = zstd_level
        self.frame_rate_hz = frame_rate_hz
        self._specs: dict[str, CameraInfo | None] = {}
        for c in cameras:
            name = c.name if isinstance(c, CameraInfo) else c
            if name in self._specs:
                raise ConfigError(f"camera {name!r} listed twice")
            self._specs[name] = c if isinstance(c, CameraInfo) else None
        self._writers: dict[str, CameraStreamWriter] = {}
        self._last: dict[str, int] = {}
        self._options: dict[str, Any] = {"chunk_bytes": chunk_bytes,
                                         "fsync_interval_s": fsync_interval_s}
        trigger = {"rate_hz": frame_rate_hz, "source": "session-writer"}
        self.manifest = create_part(
            self.path, host, list(self._specs), take=take, subject=subject,
            rig_cameras=rig_cameras, studio_config=studio_config, calibration=calibration,
            settings={"compress": compress, "zstd_level": zstd_level, **(settings or {})},
            trigger=trigger)
        self.frames_written = 0
        self._closed = False

    def _writer(self, camera: str, image: np.ndarray) -> CameraStreamWriter:
        w = self._writers.get(camera)
        if w is not None:
            return w
        if camera not in self._specs:
            raise ConfigError(f"camera {camera!r} is not one of this writer's cameras "
                              f"({', '.join(self._specs)})")
        info = self._specs[camera]
        if info is None:
            fmt = {(np.dtype(np.uint8), 2): "Mono8", (np.dtype(np.uint16), 2): "Mono16",
                   (np.dtype(np.uint8), 3): "RGB8"}.get((image.dtype, image.ndim))
            if fmt is None:
                raise ShapeError(f"camera {camera!r}: image must be (H, W) uint8/uint16 or "
                                 f"(H, W, 3) uint8, got {image.dtype} {image.shape}")
            info = CameraInfo(camera, (image.shape[1], image.shape[0]), fmt)
        info = CameraInfo(**{**asdict(info), "host": self.host,
                             "codec": codec_for(self.compress, info.pixel_format,
                                                info.image_size)})
        w = CameraStreamWriter(self.path / "cameras" / camera, info, **self._options)
        self._writers[camera] = w
        return w

    def write(self, camera: str, trigger_index: int, image: np.ndarray,
              device_frame_id: int | None = None, device_timestamp_ns: int | None = None,
              host_ns: int | None = None, status: str = "ok") -> FrameRecord:
        """Write one frame. Defaults: frame id = trigger index, device timestamp = trigger
        index x period (0 without ``frame_rate_hz``), host time = now. Trigger indices of a
        camera must increase."""
        if self._closed:
            raise ConfigError("SessionWriter is closed")
        w = self._writer(camera, image)
        if image.shape != w.info.frame_shape or image.dtype != w.info.dtype:
            raise ShapeError(f"camera {camera!r}: image must be {w.info.dtype} of shape "
                             f"{w.info.frame_shape}, got {image.dtype} {image.shape}")
        ti = int(trigger_index)
        if ti < 0 or ti <= self._last.get(camera, -1):
            raise ConfigError(f"camera {camera!r}: trigger index {ti} does not follow "
                              f"{self._last.get(camera, -1)} (indices must increase)")
        self._last[camera] = ti
        status = str(status)
        if status not in STATUS_CODES or status == "host-overflow":
            raise ConfigError(f"unknown frame status {status!r}")
        period = 1e9 / self.frame_rate_hz if self.frame_rate_hz else 0.0
        fid = ti if device_frame_id is None else int(device_frame_id)
        rec = FrameRecord(
            trigger_index=ti, device_frame_id=fid, unwrapped_frame_id=fid,
            device_timestamp_ns=(round(ti * period) if device_timestamp_ns is None
                                 else int(device_timestamp_ns)),
            host_ns=time.monotonic_ns() if host_ns is None else int(host_ns), status=status,
            width=w.info.image_size[0], height=w.info.image_size[1],
            channels=w.info.channels, dtype=w.info.dtype.name, codec=w.info.codec)
        w.write(rec, encode(image, w.info.codec, self.zstd_level))
        self.frames_written += 1
        return rec

    def close(self, status: str = "complete") -> None:
        if self._closed:
            return
        self._closed = True
        for w in self._writers.values():
            w.close()
        self.manifest.update(status=status, stop_time_utc=utc_now(),
                             frames_written=self.frames_written)
        write_part_manifest(self.path, self.host, self.manifest)

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close("complete" if exc is None else "failed")
