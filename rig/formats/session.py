"""The on-disk session format (docs/session-format.md): frame records, chunks, indices, codecs,
the per-camera stream writer, the :class:`SessionWriter` and the :func:`open_session` reader.

A session folder holds one ``parts/<host>/`` folder per capture host (its manifest, studio
config copy, pulse log and diagnostics) and one ``cameras/<camera>/`` folder per camera
(``camera.json``, chunk files of self-describing frame records, an append-only ``index.bin`` and
``events.jsonl``). Every file is written by exactly one host, so the folders of several hosts
merge by copying them into one tree; frames are matched across cameras by trigger index.
"""

from __future__ import annotations

import contextlib
import datetime as _dt
import errno
import hashlib
import json
import math
import os
import re
import shutil
import struct
import threading
import time
import zlib
from collections.abc import Iterator, Sequence
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import TracebackType
from typing import Any, Self

import numpy as np

from rig.drivers.base import PIXEL_FORMATS
from rig.errors import ConfigError, FileFormatError, ShapeError
from rig.fileio import atomic_path, atomic_write_text

SESSION_FORMAT = "studio-session/1"
CAMERA_FORMAT = "studio-session-camera/1"

# ------------------------------------------------------------------------------ binary layout

FRAME_MAGIC = b"SFR1"
#: Frame record header, little-endian; the last u32 is the CRC-32 of the 76 bytes before it.
FRAME_HEADER = struct.Struct("<4sHHqQqqqBBBBIIIQI")
FRAME_CRC = struct.Struct("<I")
FRAME_HEADER_SIZE = FRAME_HEADER.size + FRAME_CRC.size  # 80
CHUNK_MAGIC = b"SCH1"
#: Chunk header: magic, version, header size, chunk number, camera, pixel format, host, CRC-32.
CHUNK_HEADER = struct.Struct("<4sHHI64s16s64s")
CHUNK_HEADER_SIZE = CHUNK_HEADER.size + FRAME_CRC.size  # 160
CHUNK_VERSION = 1
INDEX_PREFIX = struct.Struct("<IIQ")
"""Index record = chunk number (u32), reserved (u32), header offset in the chunk (u64), then a
copy of the frame record's 80-byte header."""
INDEX_RECORD_SIZE = INDEX_PREFIX.size + FRAME_HEADER_SIZE  # 96
PULSE_RECORD = struct.Struct("<QQ")
"""Pulse log record: pulse index (u64), box timestamp ns (u64)."""

INDEX_DTYPE = np.dtype([
    ("chunk", "<u4"), ("reserved", "<u4"), ("offset", "<u8"),
    ("magic", "S4"), ("header_size", "<u2"), ("flags", "<u2"), ("trigger_index", "<i8"),
    ("device_frame_id", "<u8"), ("unwrapped_frame_id", "<i8"), ("device_timestamp_ns", "<i8"),
    ("host_ns", "<i8"), ("status", "u1"), ("codec", "u1"), ("dtype", "u1"), ("channels", "u1"),
    ("width", "<u4"), ("height", "<u4"), ("segment", "<u4"), ("payload_len", "<u8"),
    ("payload_crc", "<u4"), ("header_crc", "<u4")])
assert INDEX_DTYPE.itemsize == INDEX_RECORD_SIZE

#: Frame status codes; names are rig.drivers.base.FrameStatus values plus the recorder's own.
STATUS_CODES = {"ok": 0, "incomplete": 1, "timeout": 2, "size-mismatch": 3, "aborted": 4,
                "host-overflow": 16}
STATUS_NAMES = {v: k for k, v in STATUS_CODES.items()}
HOST_OVERFLOW = STATUS_CODES["host-overflow"]

FLAG_UNMATCHED = 1
"""The frame's device timestamp falls on no trigger pulse: trigger index -1."""
FLAG_DUPLICATE = 2
"""A second frame for a pulse that already has one: trigger index -1."""
FLAG_HOST_ANCHORED = 4
"""The segment's trigger indices were anchored on host times: the device clock restarted, or
the frames of a free-running or software-triggered camera were placed by host time."""
FLAG_ID_IRREGULAR = 8
"""The device frame id repeated or stepped back without a reconnect."""
FLAG_NAMES = {FLAG_UNMATCHED: "unmatched", FLAG_DUPLICATE: "duplicate",
              FLAG_HOST_ANCHORED: "host-anchored", FLAG_ID_IRREGULAR: "id-irregular"}

CODECS = {"none": 0, "zstd": 1, "zstd-bayer4": 2}
CODEC_NAMES = {v: k for k, v in CODECS.items()}
DTYPE_CODES = {np.dtype(np.uint8): 1, np.dtype(np.uint16): 2}
DTYPE_FROM_CODE = {v: k for k, v in DTYPE_CODES.items()}

_NAME_RE = re.compile(r"^[A-Za-z0-9][A-Za-z0-9._-]{0,63}$")


def check_name(name: str, what: str) -> str:
    """Camera and host names become folder names: letters, digits, '.', '_', '-' (<= 64)."""
    if not isinstance(name, str) or not _NAME_RE.match(name):
        raise ConfigError(f"{what} name {name!r} cannot be used as a folder name: use letters, "
                          f"digits, '.', '_' and '-' (at most 64, not starting with '.')")
    return name


def _fixed(text: str, size: int) -> bytes:
    raw = text.encode("utf-8")
    if len(raw) > size:
        raise ConfigError(f"{text!r} is longer than {size} bytes")
    return raw.ljust(size, b"\0")


def _unfixed(raw: bytes) -> str:
    return raw.rstrip(b"\0").decode("utf-8", errors="replace")


# ---------------------------------------------------------------------------------- records


@dataclass
class FrameRecord:
    """One frame record's header: what the index and the chunks store per frame."""

    trigger_index: int
    """Trigger pulse index (the global frame number); -1 when unmatched."""
    device_frame_id: int
    """Raw frame id as the device reported it."""
    unwrapped_frame_id: int
    """Wrap-corrected frame id (restarts with the device counter after a reconnect)."""
    device_timestamp_ns: int
    """Exposure start in the device clock, ns."""
    host_ns: int
    """Host monotonic time when the frame reached the host, ns."""
    status: str = "ok"
    """A :data:`STATUS_CODES` name; ``host-overflow`` records carry no pixels."""
    flags: int = 0
    """Bit set of FLAG_* values."""
    segment: int = 0
    """Connection segment: +1 after every disconnect of the camera."""
    width: int = 0
    height: int = 0
    channels: int = 1
    dtype: str = "uint8"
    codec: str = "none"
    payload_len: int = 0
    payload_crc: int = 0
    chunk: int = -1
    """Chunk number holding the record (-1 before it is written)."""
    offset: int = -1
    """Byte offset of the record header in its chunk."""

    @property
    def has_pixels(self) -> bool:
        return self.status != "host-overflow"

    def pack_header(self) -> bytes:
        try:
            head = FRAME_HEADER.pack(
                FRAME_MAGIC, FRAME_HEADER_SIZE, self.flags, self.trigger_index,
                self.device_frame_id, self.unwrapped_frame_id, self.device_timestamp_ns,
                self.host_ns, STATUS_CODES[self.status], CODECS[self.codec],
                DTYPE_CODES[np.dtype(self.dtype)], self.channels, self.width, self.height,
                self.segment, self.payload_len, self.payload_crc)
        except (KeyError, struct.error) as err:
            raise ConfigError(f"frame record cannot be encoded ({err}): {self}") from err
        return head + FRAME_CRC.pack(zlib.crc32(head))

    @classmethod
    def unpack_header(cls, raw: bytes, chunk: int = -1, offset: int = -1) -> FrameRecord | None:
        """The record whose 80-byte header is ``raw``; ``None`` when magic or CRC do not match
        or a field is out of range (a torn or corrupt record)."""
        if len(raw) < FRAME_HEADER_SIZE or raw[:4] != FRAME_MAGIC:
            return None
        head = raw[:FRAME_HEADER.size]
        if FRAME_CRC.unpack_from(raw, FRAME_HEADER.size)[0] != zlib.crc32(head):
            return None
        (_, size, flags, ti, fid, ufid, dts, hns, st, codec, dt, ch, w, h, seg, plen,
         pcrc) = FRAME_HEADER.unpack(head)
        if (size != FRAME_HEADER_SIZE or st not in STATUS_NAMES or codec not in CODEC_NAMES
                or dt not in DTYPE_FROM_CODE):
            return None
        return cls(ti, fid, ufid, dts, hns, STATUS_NAMES[st], flags, seg, w, h, ch,
                   DTYPE_FROM_CODE[dt].name, CODEC_NAMES[codec], plen, pcrc, chunk, offset)

    @classmethod
    def from_index_row(cls, row: np.void) -> FrameRecord:
        return cls(int(row["trigger_index"]), int(row["device_frame_id"]),
                   int(row["unwrapped_frame_id"]), int(row["device_timestamp_ns"]),
                   int(row["host_ns"]), STATUS_NAMES[int(row["status"])], int(row["flags"]),
                   int(row["segment"]), int(row["width"]), int(row["height"]),
                   int(row["channels"]), DTYPE_FROM_CODE[int(row["dtype"])].name,
                   CODEC_NAMES[int(row["codec"])], int(row["payload_len"]),
                   int(row["payload_crc"]), int(row["chunk"]), int(row["offset"]))

    def pack_index(self) -> bytes:
        return INDEX_PREFIX.pack(self.chunk, 0, self.offset) + self.pack_header()


def index_rows_valid(rows: np.ndarray) -> np.ndarray:
    """(R,) bool: index rows whose header copy has the magic and a matching CRC."""
    raw = rows.view(np.uint8).reshape(len(rows), INDEX_RECORD_SIZE)
    ok = rows["magic"] == FRAME_MAGIC
    for i in np.flatnonzero(ok):
        head = raw[i, INDEX_PREFIX.size:INDEX_PREFIX.size + FRAME_HEADER.size].tobytes()
        ok[i] = zlib.crc32(head) == int(rows["header_crc"][i])
    return ok


def read_index(path: Path) -> np.ndarray:
    """(R,) INDEX_DTYPE rows of ``index.bin``; a torn last record (crash) is ignored."""
    try:
        data = path.read_bytes()
    except OSError as err:
        raise FileFormatError(path, f"cannot read the frame index ({err.strerror})") from err
    n = len(data) // INDEX_RECORD_SIZE
    return np.frombuffer(data[:n * INDEX_RECORD_SIZE], dtype=INDEX_DTYPE).copy()


def chunk_name(number: int) -> str:
    return f"chunk-{number:06d}.sfr"


def pack_chunk_header(number: int, camera: str, pixel_format: str, host: str) -> bytes:
    head = CHUNK_HEADER.pack(CHUNK_MAGIC, CHUNK_VERSION, CHUNK_HEADER_SIZE, number,
                             _fixed(camera, 64), _fixed(pixel_format, 16), _fixed(host, 64))
    return head + FRAME_CRC.pack(zlib.crc32(head))


def unpack_chunk_header(raw: bytes) -> dict[str, Any] | None:
    if len(raw) < CHUNK_HEADER_SIZE or raw[:4] != CHUNK_MAGIC:
        return None
    head = raw[:CHUNK_HEADER.size]
    if FRAME_CRC.unpack_from(raw, CHUNK_HEADER.size)[0] != zlib.crc32(head):
        return None
    _, version, size, number, camera, fmt, host = CHUNK_HEADER.unpack(head)
    return {"version": version, "header_size": size, "chunk": number, "camera": _unfixed(camera),
            "pixel_format": _unfixed(fmt), "host": _unfixed(host)}


# ------------------------------------------------------------------------------------ codecs

_local = threading.local()


def _zstd_compressor(level: int):
    import zstandard  # compressor objects are not thread-safe: one per thread and level

    cache = getattr(_local, "compressors", None)
    if cache is None:
        cache = _local.compressors = {}
    if level not in cache:
        cache[level] = zstandard.ZstdCompressor(level=level)
    return cache[level]


def _zstd_decompressor():
    import zstandard

    d = getattr(_local, "decompressor", None)
    if d is None:
        d = _local.decompressor = zstandard.ZstdDecompressor()
    return d


def is_bayer(pixel_format: str) -> bool:
    return pixel_format.startswith("Bayer")


def codec_for(compress: str, pixel_format: str, image_size: tuple[int, int]) -> str:
    """The codec ``compress`` ('none' | 'zstd') means for a stream: zstd on the 4 Bayer planes
    (split first: the field notes measured it fastest and smallest) when the frame is Bayer
    with even width and height, plain zstd otherwise."""
    if compress == "none":
        return "none"
    if compress != "zstd":
        raise ConfigError(f"compress must be 'none' or 'zstd', got {compress!r}")
    w, h = image_size
    return "zstd-bayer4" if is_bayer(pixel_format) and w % 2 == 0 and h % 2 == 0 else "zstd"


def bayer_split(image: np.ndarray) -> np.ndarray:
    """(4, H/2, W/2) planes (0,0), (0,1), (1,0), (1,1) of an (H, W) mosaic."""
    return np.stack([image[0::2, 0::2], image[0::2, 1::2], image[1::2, 0::2], image[1::2, 1::2]])


def bayer_merge(planes: np.ndarray) -> np.ndarray:
    """Inverse of :func:`bayer_split`: (4, H/2, W/2) -> (H, W)."""
    _, h2, w2 = planes.shape
    out = np.empty((2 * h2, 2 * w2), planes.dtype)
    out[0::2, 0::2], out[0::2, 1::2], out[1::2, 0::2], out[1::2, 1::2] = planes
    return out


def encode(image: np.ndarray, codec: str, level: int = 1) -> bytes | memoryview:
    """Payload bytes of ``image`` ((H, W) or (H, W, 3), C order) under ``codec``."""
    if codec == "none":
        return memoryview(np.ascontiguousarray(image)).cast("B")
    if codec == "zstd":
        return _zstd_compressor(level).compress(np.ascontiguousarray(image).data)
    if codec == "zstd-bayer4":
        return _zstd_compressor(level).compress(bayer_split(image).data)
    raise ConfigError(f"unknown codec {codec!r}")


def decode(payload: bytes, record: FrameRecord) -> np.ndarray:
    """The image of a frame record from its payload (exact inverse of :func:`encode`)."""
    dtype = np.dtype(record.dtype).newbyteorder("<")
    shape = ((record.height, record.width) if record.channels == 1
             else (record.height, record.width, record.channels))
    nbytes = int(np.prod(shape)) * dtype.itemsize
    if record.codec == "none":
        raw = payload
    else:
        raw = _zstd_decompressor().decompress(payload, max_output_size=nbytes)
    if len(raw) != nbytes:
        raise ValueError(f"payload decodes to {len(raw)} bytes, expected {nbytes}")
    arr = np.frombuffer(raw, dtype=dtype)
    if record.codec == "zstd-bayer4":
        return bayer_merge(arr.reshape(4, record.height // 2, record.width // 2)).astype(
            np.dtype(record.dtype), copy=False)
    return arr.reshape(shape).astype(np.dtype(record.dtype), copy=True)


#: GenICam Bayer names -> OpenCV conversion codes. OpenCV names a pattern after the second row
#: (its COLOR_BayerBG2RGB demosaics an R G / G B mosaic, GenICam's BayerRG); checked in tests.
_CV_BAYER = {"BayerRG": "COLOR_BayerBG2RGB", "BayerGR": "COLOR_BayerGB2RGB",
             "BayerGB": "COLOR_BayerGR2RGB", "BayerBG": "COLOR_BayerRG2RGB"}


def demosaic(image: np.ndarray, pixel_format: str) -> np.ndarray:
    """(H, W, 3) RGB from an (H, W) Bayer mosaic (OpenCV bilinear demosaicing)."""
    import cv2

    code = _CV_BAYER.get(pixel_format[:7])
    if code is None or image.ndim != 2:
        raise ShapeError(f"cannot demosaic a {pixel_format} image of shape {image.shape}")
    return cv2.cvtColor(image, getattr(cv2, code))


_demosaic = demosaic  # Session.read's keyword argument shadows the name


# ------------------------------------------------------------------------- camera streams


@dataclass
class CameraInfo:
    """What ``cameras/<camera>/camera.json`` says about one camera's stream."""

    name: str
    image_size: tuple[int, int]
    """(width, height) pixels."""
    pixel_format: str = "Mono8"
    codec: str = "none"
    """Codec of the frame payloads (:data:`CODECS`)."""
    host: str = ""
    """Capture host that wrote the stream."""
    serial: str | None = None
    driver: str | None = None
    frame_id_bits: int | None = None
    frame_id_skips_zero: bool | None = None
    settings: dict[str, Any] = field(default_factory=dict)
    """Camera settings applied for the recording (exposure_us, gain_db, trigger ...)."""

    @property
    def dtype(self) -> np.dtype:
        return np.dtype(PIXEL_FORMATS[self.pixel_format][0])

    @property
    def channels(self) -> int:
        return PIXEL_FORMATS[self.pixel_format][1]

    @property
    def frame_shape(self) -> tuple[int, ...]:
        w, h = self.image_size
        return (h, w) if self.channels == 1 else (h, w, self.channels)

    def to_dict(self) -> dict[str, Any]:
        d = asdict(self)
        d["image_size"] = list(self.image_size)
        return {"format": CAMERA_FORMAT, **d}

    @classmethod
    def from_dict(cls, d: Any, path: Path) -> CameraInfo:
        if not isinstance(d, dict) or d.get("format") != CAMERA_FORMAT:
            raise FileFormatError(path, f"expected format {CAMERA_FORMAT!r}", field="format")
        try:
            info = cls(name=d["name"], image_size=(int(d["image_size"][0]),
                                                   int(d["image_size"][1])),
                       pixel_format=d["pixel_format"], codec=d["codec"], host=d.get("host", ""),
                       serial=d.get("serial"), driver=d.get("driver"),
                       frame_id_bits=d.get("frame_id_bits"),
                       frame_id_skips_zero=d.get("frame_id_skips_zero"),
                       settings=dict(d.get("settings") or {}))
        except (KeyError, TypeError, IndexError, ValueError) as err:
            raise FileFormatError(path, f"malformed camera description ({err!r})") from err
        if info.pixel_format not in PIXEL_FORMATS or info.codec not in CODECS:
            raise FileFormatError(path, f"unknown pixel format {info.pixel_format!r} or codec "
                                        f"{info.codec!r}", camera=info.name)
        return info


class DiskBudget:
    """A byte budget shared by writers: writing past it raises ``OSError(ENOSPC)``, as a full
    disk does. Used to test disk-full handling and to cap a recording's size."""

    def __init__(self, limit_bytes: int) -> None:
        self.limit_bytes = int(limit_bytes)
        self.used_bytes = 0
        self._lock = threading.Lock()

    def take(self, nbytes: int, path: Path) -> None:
        with self._lock:
            if self.used_bytes + nbytes > self.limit_bytes:
                raise OSError(errno.ENOSPC, f"disk budget of {self.limit_bytes} bytes used up",
                              str(path))
            self.used_bytes += nbytes


class CameraStreamWriter:
    """Appends frame records of one camera: chunk files, ``index.bin``, ``events.jsonl``.

    Each record goes to the chunk first (one ``writev`` of header + payload), then its index
    record; both files are plain unbuffered appends, so after a crash of the process every
    record written so far is in the files. ``fsync_interval_s``: chunk and index are
    fsync'ed this often (0: after every record; ``None``: only at chunk end and close).
    Not thread-safe: one writer thread per camera.
    """

    def __init__(self, folder: Path, info: CameraInfo, *, chunk_bytes: int = 1 << 30,
                 fsync_interval_s: float | None = 1.0, budget: DiskBudget | None = None,
                 drop_cache: bool = True) -> None:
        self.folder = Path(folder)
        self.info = info
        self.chunk_bytes = int(chunk_bytes)
        self.fsync_interval_s = fsync_interval_s
        self.budget = budget
        self.drop_cache = drop_cache
        self.bytes_written = 0
        self.records_written = 0
        self._chunk_no = -1
        self._chunk_fd = -1
        self._chunk_size = 0
        self._synced_size = 0
        self._last_sync = time.monotonic()
        self.folder.mkdir(parents=True, exist_ok=False)
        atomic_write_text(self.folder / "camera.json", json.dumps(info.to_dict(), indent=2))
        self._index_fd = os.open(self.folder / "index.bin",
                                 os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        self._events = open(self.folder / "events.jsonl", "a", encoding="utf-8")  # noqa: SIM115

    # -- files
    def _open_chunk(self) -> None:
        self._close_chunk()
        self._chunk_no += 1
        path = self.folder / chunk_name(self._chunk_no)
        self._chunk_fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
        self._chunk_size = self._synced_size = 0
        head = pack_chunk_header(self._chunk_no, self.info.name, self.info.pixel_format,
                                 self.info.host)
        self._append(head)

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
            done = os.writev(self._chunk_fd, parts)
            while done < total:  # a short write: continue where it stopped
                flat = b"".join(bytes(p) for p in parts)[done:]
                done += os.write(self._chunk_fd, flat)
        except OSError:
            # cut the torn record so the chunk ends on a record boundary (works on a full disk)
            with contextlib.suppress(OSError):
                os.ftruncate(self._chunk_fd, start)
            raise
        self._chunk_size += total
        self.bytes_written += total

    def _sync(self) -> None:
        if self._chunk_fd >= 0:
            os.fsync(self._chunk_fd)
            if self.drop_cache and hasattr(os, "posix_fadvise"):
                # written frames are not read back: keep the page cache for the ring buffers
                os.posix_fadvise(self._chunk_fd, 0, self._chunk_size, os.POSIX_FADV_DONTNEED)
            self._synced_size = self._chunk_size
        os.fsync(self._index_fd)
        self._last_sync = time.monotonic()

    # -- records
    def write(self, record: FrameRecord, payload: bytes | memoryview = b"") -> FrameRecord:
        """Append one record (``payload`` already encoded with ``record.codec``); fills in
        ``payload_len``, ``payload_crc``, ``chunk`` and ``offset`` and returns the record."""
        record.payload_len = len(payload)
        record.payload_crc = zlib.crc32(payload) if len(payload) else 0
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

    def event(self, kind: str, **data: Any) -> None:
        """Append one line to ``events.jsonl`` (disconnects, reconnects, errors)."""
        self._events.write(json.dumps({"event": kind, **data}) + "\n")
        self._events.flush()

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


# ------------------------------------------------------------------------ manifest parts


def software_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("studio-suite")
    except PackageNotFoundError:
        return "unknown"


def utc_now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


def sha256_file(path: Path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()


def part_dir(session: Path, host: str) -> Path:
    return Path(session) / "parts" / host


def _copy_atomic(src: Path, dst: Path) -> None:
    """Copy ``src`` to ``dst`` so that a crash leaves either the whole copy or none."""
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)


def create_part(session: Path, host: str, cameras: Sequence[str], *, take: str | None,
                subject: str | None, rig_cameras: Sequence[str] | None,
                studio_config: Path | None = None, calibration: Path | None = None,
                settings: dict[str, Any] | None = None,
                trigger: dict[str, Any] | None = None) -> dict[str, Any]:
    """Create ``parts/<host>/`` with its manifest (status ``recording``) and copies of the
    studio config and calibration. Refuses when the part or one of the camera folders exists."""
    session = Path(session)
    check_name(host, "host")
    for cam in cameras:
        check_name(cam, "camera")
    pdir = part_dir(session, host)
    if pdir.exists():
        raise ConfigError(f"{session}: the session already has a part for host {host!r} "
                          f"({pdir}); record into a new --session folder")
    for cam in cameras:
        if (session / "cameras" / cam).exists():
            raise ConfigError(f"{session}: camera folder {session / 'cameras' / cam} exists; "
                              f"record into a new --session folder")
    if calibration is not None and not Path(calibration).is_file():
        raise FileFormatError(calibration, "calibration file not found")
    if studio_config is not None and not Path(studio_config).is_file():
        raise FileFormatError(studio_config, "studio configuration not found")
    pdir.mkdir(parents=True)
    (session / "cameras").mkdir(exist_ok=True)
    cal = None
    if calibration is not None:
        calibration = Path(calibration)
        _copy_atomic(calibration, pdir / "calibration.yaml")
        cal = {"file": "calibration.yaml", "source": str(calibration.resolve()),
               "sha256": sha256_file(calibration)}
    config_copy = None
    if studio_config is not None:
        _copy_atomic(Path(studio_config), pdir / "studio.yaml")
        config_copy = {"file": "studio.yaml", "source": str(Path(studio_config).resolve())}
    manifest = {
        "format": SESSION_FORMAT, "host": host, "status": "recording",
        "take": take, "subject": subject,
        "start_time_utc": utc_now(), "start_host_ns": time.monotonic_ns(),
        "software": {"name": "studio-suite", "version": software_version()},
        "rig_cameras": list(rig_cameras) if rig_cameras is not None else list(cameras),
        "cameras": list(cameras), "studio_config": config_copy, "calibration": cal,
        "trigger": trigger or {}, "settings": settings or {},
    }
    write_part_manifest(session, host, manifest)
    return manifest


def write_part_manifest(session: Path, host: str, manifest: dict[str, Any]) -> None:
    atomic_write_text(part_dir(session, host) / "manifest.json",
                      json.dumps(manifest, indent=2, default=str))


class PulseLogWriter:
    """Append-only ``parts/<host>/pulses.bin``: the trigger box's (index, timestamp) records."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)

    def append(self, pulses: Sequence[tuple[int, int]]) -> None:
        if pulses:
            os.write(self._fd, b"".join(PULSE_RECORD.pack(int(i), int(t)) for i, t in pulses))

    def sync(self) -> None:
        os.fsync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            with contextlib.suppress(OSError):
                os.fsync(self._fd)
            os.close(self._fd)
            self._fd = -1


def read_pulses(path: Path) -> np.ndarray:
    """(P, 2) int64 (pulse index, box timestamp ns) of a pulse log; a torn tail is ignored."""
    data = Path(path).read_bytes()
    n = len(data) // PULSE_RECORD.size
    return np.frombuffer(data[:n * PULSE_RECORD.size], dtype="<u8").reshape(n, 2).astype(
        np.int64)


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
        self._options = {"chunk_bytes": chunk_bytes, "fsync_interval_s": fsync_interval_s}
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


# --------------------------------------------------------------------------------- reader


def chunk_files(folder: Path) -> list[Path]:
    """The ``chunk-NNNNNN.sfr`` files of a camera folder, by name."""
    return sorted(p for p in Path(folder).glob("chunk-*.sfr") if p.name[6:12].isdigit())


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


def read_json(path: Path) -> Any:
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError as err:
        raise FileFormatError(path, "file not found") from err
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as err:
        raise FileFormatError(path, f"unreadable JSON ({err})") from err


_PART_FIELDS: dict[str, tuple[type, ...]] = {
    "host": (str,), "status": (str,), "take": (str, type(None)), "subject": (str, type(None)),
    "start_time_utc": (str, type(None)), "stop_time_utc": (str, type(None)),
    "recovered_utc": (str, type(None)), "stop_reason": (str, type(None)),
    "start_host_ns": (int, type(None)), "software": (dict, type(None)),
    "studio_config": (dict, type(None)), "calibration": (dict, type(None)),
    "trigger": (dict, type(None)), "settings": (dict, type(None)),
    "pulses": (int, type(None)), "frames_expected": (int, type(None)),
    "frames_written": (int, type(None)),
}
"""Types of the manifest part's fields (docs/session-format.md); unknown fields are kept."""


def check_part_manifest(path: Path, m: Any) -> dict[str, Any]:
    """``m`` (a parsed ``parts/<host>/manifest.json``) if every field the readers use has its
    documented type; otherwise :class:`FileFormatError` naming the file and the field. Camera
    names and the calibration copy's file name must stay inside the session folder."""
    if not isinstance(m, dict) or m.get("format") != SESSION_FORMAT:
        raise FileFormatError(path, f"expected format {SESSION_FORMAT!r}", field="format")
    for key, types in _PART_FIELDS.items():
        v = m.get(key)
        if not isinstance(v, types) or isinstance(v, bool):
            want = " or ".join("null" if t is type(None) else t.__name__ for t in types)
            raise FileFormatError(path, f"expected {want}, got {v!r}", field=key)
        if isinstance(v, int) and v < 0 and key != "start_host_ns":
            raise FileFormatError(path, f"expected a count >= 0, got {v}", field=key)
    if "cameras" not in m:
        raise FileFormatError(path, "missing: the cameras this host records", field="cameras")
    for key in ("cameras", "rig_cameras"):
        names = m.get(key, [])
        if not isinstance(names, list) or not all(isinstance(n, str) and _NAME_RE.match(n)
                                                  for n in names):
            raise FileFormatError(path, "expected a list of camera names (letters, digits, '.', "
                                        f"'_', '-'), got {names!r}", field=key)
    for key in ("calibration", "studio_config"):
        name = (m.get(key) or {}).get("file")
        if name is not None and (not isinstance(name, str) or not _NAME_RE.match(name)):
            raise FileFormatError(path, f"expected a file name inside the part folder, got "
                                        f"{name!r}", field=f"{key}.file")
    rate = (m.get("trigger") or {}).get("rate_hz")
    if rate is not None and (isinstance(rate, bool) or not isinstance(rate, int | float)
                             or not math.isfinite(rate) or rate <= 0):
        raise FileFormatError(path, f"expected a trigger rate in Hz > 0 or null, got {rate!r}",
                              field="trigger.rate_hz")
    return m


def parts_without_manifest(session: Path) -> list[str]:
    """Hosts whose ``parts/<host>/`` folder has no ``manifest.json``: their recorder was stopped
    between creating the folder and writing the manifest, before any camera folder existed,
    so nothing of theirs was recorded."""
    parts = Path(session) / "parts"
    if not parts.is_dir():
        return []
    return sorted(p.name for p in parts.iterdir()
                  if p.is_dir() and not (p / "manifest.json").is_file())


def read_parts(session: Path) -> dict[str, dict[str, Any]]:
    """Manifests of every host part, by host name (sorted). Part folders without a manifest
    (:func:`parts_without_manifest`) hold nothing and are left out."""
    session = Path(session)
    if not session.is_dir():
        raise FileFormatError(session, "session folder not found")
    files = sorted((session / "parts").glob("*/manifest.json"))
    if not files:
        empty = parts_without_manifest(session)
        if empty:
            raise FileFormatError(session, f"nothing was recorded: parts/{empty[0]}/ has no "
                                           f"manifest.json (the recorder was stopped before it "
                                           f"started recording)")
        raise FileFormatError(session, "not a session folder: no parts/<host>/manifest.json")
    parts = {}
    for f in files:
        parts[f.parent.name] = check_part_manifest(f, read_json(f))
    return parts


def merged_camera_order(parts: dict[str, dict[str, Any]], session: Path) -> list[str]:
    """Cameras of all parts in rig order; parts must agree on the rig and not overlap."""
    owner: dict[str, str] = {}
    for host, m in parts.items():
        for cam in m.get("cameras", []):
            if cam in owner:
                raise FileFormatError(session, f"camera {cam!r} is recorded by two hosts "
                                               f"({owner[cam]!r} and {host!r})", camera=cam)
            owner[cam] = host
    rigs = {tuple(m.get("rig_cameras") or m.get("cameras", [])) for m in parts.values()}
    if len(rigs) == 1:
        order = list(next(iter(rigs)))
    else:  # parts written without the full rig list: concatenate, each in its own order
        order = []
        for r in rigs:
            if not set(r) <= set(owner):
                raise FileFormatError(session, f"the parts disagree on the rig's cameras: "
                                               f"{sorted(rigs)}")
        for m in parts.values():
            order += [c for c in m.get("cameras", []) if c not in order]
    missing = [c for c in owner if c not in order]
    if missing:
        raise FileFormatError(session, f"cameras {missing} are recorded but not in the rig")
    return [c for c in order if c in owner]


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
        """The image of ``camera`` at ``trigger_index``: (H, W) or (H, W, 3), as recorded
        (a Bayer mosaic stays (H, W) unless ``demosaic``, which gives (H, W, 3) RGB)."""
        rec = self.record(camera, trigger_index)
        try:
            img = decode(self.read_payload(camera, rec), rec)
        except ValueError as err:
            raise FileFormatError(self._stream(camera).folder / chunk_name(rec.chunk),
                                  f"frame {trigger_index} does not decode: {err}",
                                  camera=camera) from err
        fmt = self._stream(camera).info.pixel_format
        if demosaic and is_bayer(fmt):
            return _demosaic(img, fmt)
        return img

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
