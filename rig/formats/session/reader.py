"""Reading a session: :func:`open_session` opens a folder of one or several host parts as a
:class:`Session` (cameras in rig order, frames by trigger index, thread-safe pixel reads with
CRC checks); cameras that never started are listed, not fatal (:func:`never_started`)."""

from __future__ import annotations

import os
import threading
import zlib
from collections.abc import Iterator
from dataclasses import dataclass
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import numpy as np

from rig.errors import ConfigError, FileFormatError
from rig.formats.session.codecs import decode, to_rgb
from rig.formats.session.layout import (
    FRAME_HEADER_SIZE,
    HOST_OVERFLOW,
    INDEX_DTYPE,
    SESSION_FORMAT,
    CameraInfo,
    FrameRecord,
    chunk_files,
    chunk_name,
    index_rows_valid,
    read_index,
)
from rig.formats.session.parts import (
    merged_camera_order,
    part_dir,
    read_json,
    read_parts,
    read_pulses,
)


def never_started(folder: Path) -> str | None:
    """Why the camera of ``folder`` (``cameras/<camera>/``) never started, or ``None`` when it
    has a stream. A camera never started when the recorder stopped (or was killed) before it
    wrote the camera's ``camera.json``: the folder is missing, or holds no description and no
    chunk file (the description is written before the index and every chunk). A folder with
    chunks but no description is not this case: ``verify --repair`` rebuilds it."""
    folder = Path(folder)
    if not folder.is_dir():
        return "no camera folder"
    if (folder / "camera.json").is_file() or chunk_files(folder):
        return None
    return "no camera.json"


@dataclass
class _Stream:
    info: CameraInfo
    folder: Path
    rows: np.ndarray
    matched: np.ndarray
    """Row numbers of frames with pixels and a trigger index, sorted by trigger index."""
    trigger_indices: np.ndarray




class Session:
    """A session folder opened for reading (see :func:`open_session`). Thread-safe reads."""

    def __init__(self, path: str | Path) -> None:
        self.path = Path(path)
        self.parts = read_parts(self.path)
        takes = {(m.get("take"), m.get("subject")) for m in self.parts.values()}
        if len(takes) > 1:
            raise FileFormatError(self.path, f"the host parts disagree on take/subject: "
                                             f"{sorted(takes, key=str)}")
        self.cameras: list[str] = []
        """Camera names in rig order: every camera of the parts that has a stream."""
        self.not_started: dict[str, str] = {}
        """Cameras the parts list that never started, with the reason (:func:`never_started`):
        they have no frames and are not in :attr:`cameras`."""
        self._streams: dict[str, _Stream] = {}
        self._fds: dict[tuple[str, int], int] = {}
        self._lock = threading.Lock()
        for cam in merged_camera_order(self.parts, self.path):
            reason = never_started(self.path / "cameras" / cam)
            if reason is not None:
                self.not_started[cam] = reason
                continue
            self._streams[cam] = self._load_stream(cam)
            self.cameras.append(cam)

    def _load_stream(self, cam: str) -> _Stream:
        folder = self.path / "cameras" / cam
        if not (folder / "camera.json").is_file():
            n = len(chunk_files(folder))
            raise FileFormatError(folder / "camera.json", f"file not found, but the folder holds "
                                  f"{n} chunk file(s); run `studio session verify --repair` to "
                                  f"rebuild it from them", camera=cam)
        info = CameraInfo.from_dict(read_json(folder / "camera.json"), folder / "camera.json")
        if not (folder / "index.bin").exists() and not chunk_files(folder):
            rows = np.zeros(0, INDEX_DTYPE)  # stopped before the stream opened its index
        else:
            rows = read_index(folder / "index.bin")
        bad = ~index_rows_valid(rows)
        if bad.any():
            raise FileFormatError(folder / "index.bin", f"{int(bad.sum())} index records are "
                                  f"corrupt (first at record {int(np.flatnonzero(bad)[0])}); "
                                  f"run `studio session verify --repair`", camera=cam)
        ok = (rows["trigger_index"] >= 0) & (rows["status"] != HOST_OVERFLOW)
        matched = np.flatnonzero(ok)
        order = np.argsort(rows["trigger_index"][matched], kind="stable")
        matched = matched[order]
        tis = rows["trigger_index"][matched]
        if tis.size and (np.diff(tis) == 0).any():
            dup = int(tis[np.flatnonzero(np.diff(tis) == 0)[0]])
            raise FileFormatError(folder / "index.bin", f"two frames with trigger index {dup}",
                                  camera=cam)
        return _Stream(info, folder, rows, matched, tis.astype(np.int64))

    # -- metadata
    @property
    def manifest(self) -> dict[str, Any]:
        """Session-level fields (take, subject, start time, rig cameras) plus every part's
        manifest under ``parts``."""
        first = next(iter(self.parts.values()))
        starts = sorted(m.get("start_time_utc") or "" for m in self.parts.values())
        return {"format": SESSION_FORMAT, "take": first.get("take"),
                "subject": first.get("subject"), "start_time_utc": starts[0] if starts else None,
                "cameras": list(self.cameras), "hosts": list(self.parts),
                "parts": self.parts}

    @property
    def calibration_path(self) -> Path | None:
        """The calibration copy of the first part that has one (``None`` when none has)."""
        for host, m in self.parts.items():
            cal = m.get("calibration")
            if cal and cal.get("file"):
                p = part_dir(self.path, host) / cal["file"]
                if p.is_file():
                    return p
        return None

    def camera_info(self, camera: str) -> CameraInfo:
        return self._stream(camera).info

    def _stream(self, camera: str) -> _Stream:
        try:
            return self._streams[camera]
        except KeyError:
            if camera in self.not_started:
                raise ConfigError(f"{self.path}: camera {camera!r} never started "
                                  f"({self.not_started[camera]}): it has no frames") from None
            raise ConfigError(f"{self.path}: no camera {camera!r} (cameras: "
                              f"{', '.join(self.cameras)})") from None

    def index(self, camera: str) -> np.ndarray:
        """(R,) INDEX_DTYPE rows of every record of ``camera`` in recording order, including
        host-overflow records (no pixels) and unmatched frames (trigger index -1)."""
        return self._stream(camera).rows

    def trigger_indices(self, camera: str) -> np.ndarray:
        """(F,) sorted trigger indices for which ``camera`` has an image."""
        return self._stream(camera).trigger_indices.copy()

    def frames(self) -> np.ndarray:
        """(F,) sorted union of every camera's trigger indices."""
        if not self.cameras:
            return np.zeros(0, np.int64)
        return np.unique(np.concatenate([s.trigger_indices for s in self._streams.values()]))

    def has(self, camera: str, trigger_index: int) -> bool:
        tis = self._stream(camera).trigger_indices
        k = np.searchsorted(tis, trigger_index)
        return bool(k < tis.size and tis[k] == trigger_index)

    def record(self, camera: str, trigger_index: int) -> FrameRecord:
        s = self._stream(camera)
        k = int(np.searchsorted(s.trigger_indices, trigger_index))
        if k >= s.trigger_indices.size or s.trigger_indices[k] != trigger_index:
            raise KeyError(f"camera {camera!r} has no frame for trigger index {trigger_index}")
        return FrameRecord.from_index_row(s.rows[s.matched[k]])

    def pulses(self) -> np.ndarray | None:
        """(P, 2) (pulse index, box timestamp ns) of the part that logged the trigger box."""
        for host in self.parts:
            p = part_dir(self.path, host) / "pulses.bin"
            if p.is_file():
                return read_pulses(p)
        return None

    def diagnostics(self) -> dict[str, dict[str, Any]]:
        """Each part's ``diagnostics.json``, by host (parts without one are left out)."""
        out = {}
        for host in self.parts:
            p = part_dir(self.path, host) / "diagnostics.json"
            if p.is_file():
                out[host] = read_json(p)
        return out

    # -- pixels
    def _fd(self, camera: str, chunk: int) -> int:
        key = (camera, chunk)
        with self._lock:
            fd = self._fds.get(key)
            if fd is None:
                path = self._stream(camera).folder / chunk_name(chunk)
                try:
                    fd = os.open(path, os.O_RDONLY)
                except OSError as err:
                    raise FileFormatError(path, f"cannot open chunk ({err.strerror})",
                                          camera=camera) from err
                self._fds[key] = fd
            return fd

    def read_payload(self, camera: str, record: FrameRecord) -> bytes:
        fd = self._fd(camera, record.chunk)
        path = self._stream(camera).folder / chunk_name(record.chunk)
        raw = os.pread(fd, FRAME_HEADER_SIZE + record.payload_len, record.offset)
        head = FrameRecord.unpack_header(raw[:FRAME_HEADER_SIZE])
        if (head is None or head.trigger_index != record.trigger_index
                or len(raw) != FRAME_HEADER_SIZE + record.payload_len):
            raise FileFormatError(path, f"the frame record of trigger index "
                                        f"{record.trigger_index} at offset {record.offset} is "
                                        f"missing or torn; run `studio session verify`",
                                  camera=camera)
        payload = raw[FRAME_HEADER_SIZE:]
        if zlib.crc32(payload) != record.payload_crc:
            raise FileFormatError(path, f"checksum mismatch in the frame of trigger index "
                                        f"{record.trigger_index} (offset {record.offset})",
                                  camera=camera)
        return payload

    def read(self, camera: str, trigger_index: int, *, demosaic: bool = False) -> np.ndarray:
        """The image of ``camera`` at ``trigger_index`` as recorded: (H, W), (H, W, 3), or
        (H, W, 2) for ``YUV422_8`` (:data:`rig.drivers.base.PIXEL_FORMATS`). With
        ``demosaic`` a Bayer mosaic is demosaiced and packed 4:2:2 converted, to (H, W, 3) RGB
        (:func:`rig.formats.session.codecs.to_rgb`)."""
        rec = self.record(camera, trigger_index)
        try:
            img = decode(self.read_payload(camera, rec), rec)
        except ValueError as err:
            raise FileFormatError(self._stream(camera).folder / chunk_name(rec.chunk),
                                  f"frame {trigger_index} does not decode: {err}",
                                  camera=camera) from err
        fmt = self._stream(camera).info.pixel_format
        return to_rgb(img, fmt) if demosaic else img

    def iter_frames(self, camera: str) -> Iterator[tuple[int, np.ndarray]]:
        for ti in self._stream(camera).trigger_indices:
            yield int(ti), self.read(camera, int(ti))

    def close(self) -> None:
        with self._lock:
            for fd in self._fds.values():
                os.close(fd)
            self._fds.clear()

    def __enter__(self) -> Self:
        return self

    def __exit__(self, exc_type: type[BaseException] | None, exc: BaseException | None,
                 tb: TracebackType | None) -> None:
        self.close()

    def __repr__(self) -> str:
        return f"Session({str(self.path)!r}, cameras={self.cameras})"


def open_session(path: str | Path) -> Session:
    """Open a session folder (one or several host parts) for reading."""
    return Session(path)
