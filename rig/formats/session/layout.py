"""What a session's files hold, byte by byte (docs/session-format.md): the format names, the frame
record header (:class:`FrameRecord`), the index record (:data:`INDEX_DTYPE`), the chunk header,
the status, flag, codec and dtype codes, and the camera description ``camera.json``
(:class:`CameraInfo`)."""

from __future__ import annotations

import re
import struct
import zlib
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rig.drivers.base import PIXEL_FORMATS, frame_shape
from rig.errors import ConfigError, FileFormatError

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
DTYPE_CODES: dict[np.dtype, int] = {np.dtype(np.uint8): 1, np.dtype(np.uint16): 2}
DTYPE_FROM_CODE: dict[int, np.dtype] = {v: k for k, v in DTYPE_CODES.items()}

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


def chunk_files(folder: Path) -> list[Path]:
    """The ``chunk-NNNNNN.sfr`` files of a camera folder, by name."""
    return sorted(p for p in Path(folder).glob("chunk-*.sfr") if p.name[6:12].isdigit())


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
    delivered_codec: str | None = None
    """The compression the camera delivered its frames in before the driver decoded them
    (FFmpeg's decoder name: ``mjpeg`` for a V4L2 webcam's MJPG mode); None: uncompressed. Its
    coding error is in the stored pixels (the keyer adds it to its noise model)."""

    @property
    def dtype(self) -> np.dtype:
        return np.dtype(PIXEL_FORMATS[self.pixel_format][0])

    @property
    def channels(self) -> int:
        return PIXEL_FORMATS[self.pixel_format][1]

    @property
    def frame_shape(self) -> tuple[int, ...]:
        return frame_shape(self.pixel_format, self.image_size)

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
                       settings=dict(d.get("settings") or {}),
                       delivered_codec=d.get("delivered_codec"))
        except (KeyError, TypeError, IndexError, ValueError) as err:
            raise FileFormatError(path, f"malformed camera description ({err!r})") from err
        if info.pixel_format not in PIXEL_FORMATS or info.codec not in CODECS:
            raise FileFormatError(path, f"unknown pixel format {info.pixel_format!r} or codec "
                                        f"{info.codec!r}", camera=info.name)
        return info
