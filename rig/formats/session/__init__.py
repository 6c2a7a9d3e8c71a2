"""The on-disk session format (docs/session-format.md): frame records, chunks, indices, codecs,
the per-camera stream writer, the :class:`SessionWriter` and the :func:`open_session` reader.

A session folder holds one ``parts/<host>/`` folder per capture host (its manifest, studio
config copy, pulse log and diagnostics) and one ``cameras/<camera>/`` folder per camera
(``camera.json``, chunk files of self-describing frame records, an append-only ``index.bin`` and
``events.jsonl``). Every file is written by exactly one host, so the folders of several hosts
merge by copying them into one tree; frames are matched across cameras by trigger index.

One module per part of the format, all re-exported here (``from rig.formats.session import
open_session``):

- :mod:`~rig.formats.session.layout`: format names, the frame, index and chunk records, status,
  flag and codec codes, ``camera.json`` (:class:`CameraInfo`);
- :mod:`~rig.formats.session.codecs`: payload encoding and decoding, colour conversion
  (demosaicing, packed 4:2:2);
- :mod:`~rig.formats.session.parts`: the host parts (manifest, copies, pulse log), written and
  checked;
- :mod:`~rig.formats.session.stream`: what every writer of a camera's stream shares (the folder,
  the chunk files, the fsync order, :class:`DiskBudget`);
- :mod:`~rig.formats.session.writer`: :class:`CameraStreamWriter`, :class:`SessionWriter`;
- :mod:`~rig.formats.session.reader`: :class:`Session`, :func:`open_session`.
"""

from rig.formats.session.codecs import (
    bayer_merge,
    bayer_split,
    codec_for,
    decode,
    demosaic,
    encode,
    is_bayer,
    is_yuv422,
    to_rgb,
    yuv422_luma,
    yuv422_to_rgb,
)
from rig.formats.session.layout import (
    CAMERA_FORMAT,
    CHUNK_HEADER,
    CHUNK_HEADER_SIZE,
    CHUNK_MAGIC,
    CHUNK_VERSION,
    CODEC_NAMES,
    CODECS,
    DTYPE_CODES,
    DTYPE_FROM_CODE,
    FLAG_DUPLICATE,
    FLAG_HOST_ANCHORED,
    FLAG_ID_IRREGULAR,
    FLAG_NAMES,
    FLAG_UNMATCHED,
    FRAME_CRC,
    FRAME_HEADER,
    FRAME_HEADER_SIZE,
    FRAME_MAGIC,
    HOST_OVERFLOW,
    INDEX_DTYPE,
    INDEX_PREFIX,
    INDEX_RECORD_SIZE,
    PULSE_RECORD,
    SESSION_FORMAT,
    STATUS_CODES,
    STATUS_NAMES,
    CameraInfo,
    FrameRecord,
    check_name,
    chunk_files,
    chunk_name,
    index_rows_valid,
    pack_chunk_header,
    read_index,
    unpack_chunk_header,
)
from rig.formats.session.parts import (
    PulseLogWriter,
    check_part_manifest,
    create_part,
    merged_camera_order,
    part_dir,
    parts_without_manifest,
    read_json,
    read_parts,
    read_pulses,
    sha256_file,
    software_version,
    utc_now,
    write_part_manifest,
)
from rig.formats.session.reader import (
    Session,
    never_started,
    open_session,
)
from rig.formats.session.stream import DiskBudget
from rig.formats.session.writer import (
    CameraStreamWriter,
    SessionWriter,
)

__all__ = [
    "CAMERA_FORMAT", "CHUNK_HEADER", "CHUNK_HEADER_SIZE", "CHUNK_MAGIC", "CHUNK_VERSION", "CODECS",
    "CODEC_NAMES", "CameraInfo", "CameraStreamWriter", "DTYPE_CODES", "DTYPE_FROM_CODE",
    "DiskBudget", "FLAG_DUPLICATE", "FLAG_HOST_ANCHORED", "FLAG_ID_IRREGULAR", "FLAG_NAMES",
    "FLAG_UNMATCHED", "FRAME_CRC", "FRAME_HEADER", "FRAME_HEADER_SIZE", "FRAME_MAGIC",
    "FrameRecord", "HOST_OVERFLOW", "INDEX_DTYPE", "INDEX_PREFIX", "INDEX_RECORD_SIZE",
    "PULSE_RECORD", "PulseLogWriter", "SESSION_FORMAT", "STATUS_CODES", "STATUS_NAMES", "Session",
    "SessionWriter", "bayer_merge", "bayer_split", "check_name", "check_part_manifest",
    "chunk_files", "chunk_name", "codec_for", "create_part", "decode", "demosaic", "encode",
    "index_rows_valid", "is_bayer", "is_yuv422", "merged_camera_order", "never_started", "open_session",
    "pack_chunk_header", "part_dir", "parts_without_manifest", "read_index", "read_json",
    "read_parts", "read_pulses", "sha256_file", "software_version", "unpack_chunk_header",
    "to_rgb", "utc_now", "write_part_manifest", "yuv422_luma", "yuv422_to_rgb"
]
