"""``studio session verify``: rebuild every camera's index from its chunks and report exactly
what exists (frames, trigger-index ranges, gaps) and every inconsistency.

Chunks are self-describing: each frame record has a header with a magic, the payload length
and CRC-32s of header and payload. A scan walks the records; a header that does not check out
is either a torn tail (the file ends inside a record: a crash while writing) or corruption, in
which case the scan resynchronises on the next valid header. ``repair=True`` cuts torn tails,
rewrites ``index.bin`` from the scan (leaving out records whose payload fails its checksum),
marks parts left in state ``recording`` as ``recovered`` and writes their missing diagnostics.

A camera that never started (the recorder was stopped before it wrote the camera's
``camera.json``: no description, no chunk) has no frames; in a part that did not complete it
is a note, not a problem, so a session killed at any moment verifies once repaired. A
description lost while chunks exist is rebuilt by ``repair`` from the chunk header and the
frame records (:func:`rebuild_camera_info`).
"""

from __future__ import annotations

import json
import os
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rig.drivers.base import PIXEL_FORMATS
from rig.errors import FileFormatError
from rig.fileio import atomic_write_bytes
from rig.formats.session import (
    CHUNK_HEADER_SIZE,
    FRAME_HEADER_SIZE,
    FRAME_MAGIC,
    INDEX_RECORD_SIZE,
    PULSE_RECORD,
    CameraInfo,
    FrameRecord,
    chunk_files,
    chunk_name,
    merged_camera_order,
    never_started,
    part_dir,
    parts_without_manifest,
    read_json,
    read_parts,
    read_pulses,
    unpack_chunk_header,
    utc_now,
    write_part_manifest,
)

_RESYNC_BLOCK = 1 << 20


@dataclass
class ChunkScan:
    """What one chunk file holds."""

    path: Path
    records: list[FrameRecord] = field(default_factory=list)
    corrupt_payloads: list[FrameRecord] = field(default_factory=list)
    """Records whose header is valid but whose payload fails its CRC."""
    valid_end: int = 0
    """Offset just past the last whole record."""
    size: int = 0
    torn_bytes: int = 0
    """Bytes after the last whole record that form no record (a torn tail)."""
    problems: list[str] = field(default_factory=list)
    header: dict[str, Any] | None = None
    """The chunk header (:func:`rig.formats.session.unpack_chunk_header`); ``None`` if torn."""


def _read_at(fh, offset: int, n: int) -> bytes:
    fh.seek(offset)
    return fh.read(n)


def _resync(fh, start: int, size: int, chunk: int) -> int | None:
    """Offset of the next valid frame header at or after ``start`` whose record fits."""
    pos = start
    while pos < size:
        block = _read_at(fh, pos, _RESYNC_BLOCK + FRAME_HEADER_SIZE)
        k = block.find(FRAME_MAGIC)
        while k >= 0:
            rec = FrameRecord.unpack_header(_read_at(fh, pos + k, FRAME_HEADER_SIZE))
            if rec is not None and pos + k + FRAME_HEADER_SIZE + rec.payload_len <= size:
                return pos + k
            k = block.find(FRAME_MAGIC, k + 1)
        pos += _RESYNC_BLOCK
    return None


def scan_chunk(path: Path, number: int, camera: str, *, check_payloads: bool = True) -> ChunkScan:
    """Walk the records of one chunk file (see the module docstring)."""
    scan = ChunkScan(path)
    scan.size = size = path.stat().st_size
    with open(path, "rb") as fh:
        head = unpack_chunk_header(fh.read(CHUNK_HEADER_SIZE))
        if head is None:
            scan.problems.append(f"{path}: no valid chunk header")
            scan.torn_bytes = size
            return scan
        scan.header = head
        if head["camera"] != camera or head["chunk"] != number:
            scan.problems.append(f"{path}: header says camera {head['camera']!r} chunk "
                                 f"{head['chunk']}, expected {camera!r} chunk {number}")
        off = scan.valid_end = CHUNK_HEADER_SIZE
        while off < size:
            rec = FrameRecord.unpack_header(_read_at(fh, off, FRAME_HEADER_SIZE), number, off)
            end = off + FRAME_HEADER_SIZE + (rec.payload_len if rec else 0)
            if rec is None or end > size:
                nxt = _resync(fh, off + 1, size, number)
                if nxt is None:
                    scan.torn_bytes = size - off
                    break
                scan.problems.append(f"{path}: {nxt - off} corrupt bytes at offset {off} "
                                     f"skipped (resynchronised at {nxt})")
                off = nxt
                continue
            if check_payloads and rec.payload_len and zlib.crc32(
                    _read_at(fh, off + FRAME_HEADER_SIZE, rec.payload_len)) != rec.payload_crc:
                scan.corrupt_payloads.append(rec)
                scan.problems.append(f"{path}: payload checksum mismatch in the record of "
                                     f"trigger index {rec.trigger_index} at offset {off}")
                off = scan.valid_end = end
                continue
            scan.records.append(rec)
            off = scan.valid_end = end
    return scan


@dataclass
class CameraCheck:
    """What verify found for one camera."""

    camera: str
    host: str
    frames: int = 0
    """Records with pixels and a trigger index."""
    records: int = 0
    """Every valid record in the chunks (also host-overflow and unmatched ones)."""
    trigger_ranges: list[list[int]] = field(default_factory=list)
    """Inclusive runs of trigger indices that have an image."""
    missing_ranges: list[list[int]] = field(default_factory=list)
    """Inclusive runs of trigger indices in 0..expected-1 without an image."""
    missing: int = 0
    status_counts: dict[str, int] = field(default_factory=dict)
    unmatched: int = 0
    host_overflow: int = 0
    chunks: int = 0
    torn_bytes: int = 0
    index_records: int = 0
    not_started: str | None = None
    """Why the camera never started (no frames); ``None`` when it has a stream."""
    problems: list[str] = field(default_factory=list)

    def to_dict(self) -> dict[str, Any]:
        return dict(self.__dict__)


@dataclass
class VerifyReport:
    session: Path
    expected: int
    """Trigger indices 0..expected-1 are expected per camera (from the pulse log or manifest)."""
    parts: dict[str, str]
    """Host -> part status."""
    cameras: list[CameraCheck]
    problems: list[str]
    """Every problem, each naming its file or camera."""
    notes: list[str] = field(default_factory=list)
    repaired: list[str] = field(default_factory=list)

    @property
    def ok(self) -> bool:
        return not self.problems

    def text(self) -> str:
        from capture.record.diagnostics import ranges_text

        lines = [f"session {self.session}: " + ", ".join(f"{h} ({s})"
                                                         for h, s in self.parts.items()),
                 f"expected trigger indices per camera: 0..{self.expected - 1}"
                 if self.expected else "expected trigger indices: unknown (no pulse log)",
                 f"{'camera':<10} {'host':<12} {'frames':>7} {'records':>7} {'missing':>7} "
                 f"{'chunks':>6}  trigger indices"]
        for c in self.cameras:
            what = (f"never started ({c.not_started})" if c.not_started
                    else ranges_text(c.trigger_ranges, 6))
            lines.append(f"{c.camera:<10} {c.host:<12} {c.frames:>7} {c.records:>7} "
                         f"{c.missing:>7} {c.chunks:>6}  {what}")
        gaps = [c for c in self.cameras if c.missing_ranges and not c.not_started]
        if gaps:
            lines += ["gaps (trigger indices without an image):"]
            lines += [f"  {c.camera}: {ranges_text(c.missing_ranges)}" for c in gaps]
        lines += [f"note: {n}" for n in self.notes]
        lines += [f"repaired: {r}" for r in self.repaired]
        if self.problems:
            lines += [f"{len(self.problems)} problem(s):"] + [f"  - {p}" for p in self.problems]
        else:
            lines.append("consistent: every index matches its chunks")
        return "\n".join(lines) + "\n"


def _runs(indices: np.ndarray) -> list[list[int]]:
    from capture.record.diagnostics import ranges

    return ranges(indices)


def _expected(session: Path, parts: dict[str, dict], present_max: int) -> int:
    for host, m in parts.items():
        p = part_dir(session, host) / "pulses.bin"
        pulses = read_pulses(p) if p.is_file() else None
        if pulses is not None and len(pulses):
            n = int(pulses[-1, 0]) + 1
            fe = m.get("frames_expected")
            return min(n, int(fe)) if fe is not None else n
    fe = [m.get("frames_expected") for m in parts.values() if m.get("frames_expected")]
    return int(max(fe)) if fe else present_max + 1


def _check_camera(session: Path, cam: str, host: str, check_payloads: bool,
                  ) -> tuple[CameraCheck, list[FrameRecord], list[ChunkScan]]:
    folder = session / "cameras" / cam
    check = CameraCheck(cam, host)
    check.not_started = never_started(folder)
    if check.not_started is not None:
        return check, [], []
    if not (folder / "camera.json").is_file():
        check.problems.append(f"{folder}: camera.json is missing, the chunks are not "
                              f"(verify --repair rebuilds it from them)")
    else:
        try:
            CameraInfo.from_dict(read_json(folder / "camera.json"), folder / "camera.json")
        except FileFormatError as err:
            check.problems.append(str(err))
    numbers = [int(p.name[6:12]) for p in chunk_files(folder)]
    if numbers != list(range(len(numbers))):
        check.problems.append(f"{folder}: chunk numbers {numbers} are not 0..{len(numbers) - 1}")
    scans, records = [], []
    for i, n in enumerate(numbers):
        scan = scan_chunk(folder / chunk_name(n), n, cam, check_payloads=check_payloads)
        scans.append(scan)
        records += scan.records
        check.problems += scan.problems
        if scan.torn_bytes:
            check.torn_bytes += scan.torn_bytes
            where = "tail" if i == len(numbers) - 1 else "end of a chunk that is not the last"
            check.problems.append(f"{scan.path}: torn {where}: {scan.torn_bytes} bytes after "
                                  f"offset {scan.valid_end} form no whole record")
    check.chunks = len(numbers)
    check.records = len(records)
    _compare_index(folder / "index.bin", records, check)
    return check, records, scans


def _compare_index(path: Path, records: list[FrameRecord], check: CameraCheck) -> None:
    if not path.is_file():
        check.problems.append(f"{path}: the index is missing")
        return
    data = path.read_bytes()
    n = len(data) // INDEX_RECORD_SIZE
    check.index_records = n
    if len(data) % INDEX_RECORD_SIZE:
        check.problems.append(f"{path}: ends in a torn record ({len(data) % INDEX_RECORD_SIZE} "
                              f"bytes)")
    want = [r.pack_index() for r in records]
    for i in range(min(n, len(want))):
        if data[i * INDEX_RECORD_SIZE:(i + 1) * INDEX_RECORD_SIZE] != want[i]:
            check.problems.append(f"{path}: record {i} differs from the chunk record it should "
                                  f"copy (and so may the ones after it)")
            return
    if n < len(want):
        check.problems.append(f"{path}: lags the chunks by {len(want) - n} record(s) (the "
                              f"recorder stopped before indexing them)")
    elif n > len(want):
        check.problems.append(f"{path}: lists {n - len(want)} record(s) the chunks do not hold")


def verify_session(session: str | Path, *, repair: bool = False,
                   check_payloads: bool = True) -> VerifyReport:
    """Scan every chunk of every camera and compare with the indices (see module docstring)."""
    session = Path(session)
    parts = read_parts(session)
    order = merged_camera_order(parts, session)
    owner = {c: h for h, m in parts.items() for c in m.get("cameras", [])}
    results = [(_check_camera(session, cam, owner[cam], check_payloads)) for cam in order]
    extra = sorted(p.name for p in (session / "cameras").glob("*")
                   if p.is_dir() and p.name not in owner)
    present_max = max((r.trigger_index for _, recs, _ in results for r in recs), default=-1)
    expected = _expected(session, parts, present_max)
    problems, notes = [], []
    for cam in extra:
        problems.append(f"{session / 'cameras' / cam}: camera folder that no part's manifest "
                        f"lists")
    for host in parts_without_manifest(session):
        notes.append(f"part {host!r} has no manifest: its recorder was stopped before it "
                     f"started recording (nothing of it was recorded)")
    for host, m in parts.items():
        status = m.get("status")
        if status == "recording":
            problems.append(f"part {host!r} is still marked 'recording': the recorder was "
                            f"killed or crashed (verify --repair marks it 'recovered')")
        elif status not in ("complete", "recovered"):
            notes.append(f"part {host!r} stopped early: {status}"
                         + (f" ({m['stop_reason']})" if m.get("stop_reason") else ""))
        pulse_file = part_dir(session, host) / "pulses.bin"
        if pulse_file.is_file() and pulse_file.stat().st_size % PULSE_RECORD.size:
            problems.append(f"{pulse_file}: ends in a torn pulse record")
    cameras = []
    for check, records, _ in results:
        if check.not_started is not None:
            check.missing = expected
            check.missing_ranges = _runs(np.arange(expected, dtype=np.int64))
            status = parts[check.host].get("status")
            if status == "complete":
                check.problems.append(f"{session / 'cameras' / check.camera}: {check.not_started}"
                                      f" in a complete recording: the camera's files are "
                                      f"missing (copied without them?)")
            else:
                notes.append(f"camera {check.camera!r} never started ({check.not_started}): "
                             f"the recorder of part {check.host!r} ({status}) stopped before it "
                             f"opened the camera's stream; no frames")
        pix = [r.trigger_index for r in records
               if r.trigger_index >= 0 and r.status != "host-overflow"]
        tis = np.unique(np.array(pix, dtype=np.int64))
        check.frames = int(tis.size)
        check.trigger_ranges = _runs(tis)
        miss = np.setdiff1d(np.arange(expected, dtype=np.int64), tis)
        check.missing, check.missing_ranges = int(miss.size), _runs(miss)
        for r in records:
            check.status_counts[r.status] = check.status_counts.get(r.status, 0) + 1
        check.unmatched = sum(r.trigger_index < 0 for r in records)
        check.host_overflow = sum(r.status == "host-overflow" for r in records)
        if len(pix) != tis.size:
            check.problems.append(f"camera {check.camera!r}: several records share a trigger "
                                  f"index")
        problems += check.problems
        cameras.append(check)
    report = VerifyReport(session, expected, {h: m.get("status", "?") for h, m in parts.items()},
                          cameras, problems, notes)
    if repair and problems:
        repaired = _repair(session, parts, results)
        again = verify_session(session, repair=False, check_payloads=check_payloads)
        again.repaired = repaired
        return again
    return report


def _repair(session: Path, parts: dict[str, dict], results) -> list[str]:
    done = []
    for check, records, scans in results:
        if not check.problems:
            continue
        for scan in scans:
            if scan.torn_bytes and scan.valid_end >= CHUNK_HEADER_SIZE:
                os.truncate(scan.path, scan.valid_end)
                done.append(f"{scan.path}: cut {scan.torn_bytes} torn bytes")
            elif scan.header is None and scan is scans[-1]:
                # died while creating the chunk: empty, or a torn header (no record can follow)
                scan.path.unlink()
                done.append(f"{scan.path}: removed (no whole chunk header)")
        folder = session / "cameras" / check.camera
        if not (folder / "camera.json").is_file():
            info = rebuild_camera_info(check.camera, scans)
            if info is None:
                continue
            atomic_write_bytes(folder / "camera.json",
                               json.dumps(info.to_dict(), indent=2).encode())
            done.append(f"{folder / 'camera.json'}: rebuilt from the chunks ({info.pixel_format}"
                        f" {info.image_size[0]}x{info.image_size[1]}; serial, driver and "
                        f"settings unknown)")
        if (folder / "camera.json").is_file():
            atomic_write_bytes(folder / "index.bin", b"".join(r.pack_index() for r in records))
            done.append(f"{folder / 'index.bin'}: rebuilt from the chunks ({len(records)} "
                        f"records)")
    for host, m in parts.items():
        pulse_file = part_dir(session, host) / "pulses.bin"
        if pulse_file.is_file() and pulse_file.stat().st_size % PULSE_RECORD.size:
            size = pulse_file.stat().st_size
            os.truncate(pulse_file, size - size % PULSE_RECORD.size)
            done.append(f"{pulse_file}: cut a torn pulse record")
        if m.get("status") == "recording":
            # the recorder's disk reserve (capture.record.recorder.RESERVE_NAME): room for this
            (part_dir(session, host) / ".reserve").unlink(missing_ok=True)
            m.update(status="recovered", recovered_utc=utc_now())
            write_part_manifest(session, host, m)
            done.append(f"part {host!r}: marked 'recovered'")
            done += _recovered_diagnostics(session, host, m)
    return done


def rebuild_camera_info(camera: str, scans: list[ChunkScan]) -> CameraInfo | None:
    """A camera description from what the chunks say: pixel format and host from the first
    chunk header, image size and codec from its first frame record (``None`` when no chunk
    has both, or they disagree with each other)."""
    for scan in scans:
        recs = [r for r in scan.records + scan.corrupt_payloads if r.width and r.height]
        if scan.header is None or not recs:
            continue
        fmt, rec = scan.header["pixel_format"], recs[0]
        if fmt not in PIXEL_FORMATS or PIXEL_FORMATS[fmt] != (np.dtype(rec.dtype).type,
                                                              rec.channels):
            return None
        return CameraInfo(camera, (rec.width, rec.height), fmt, rec.codec,
                          host=scan.header["host"])
    return None


def _recovered_diagnostics(session: Path, host: str, manifest: dict) -> list[str]:
    """A diagnostics report from the files alone, for a part whose recorder died."""
    from capture.record import diagnostics

    pdir = part_dir(session, host)
    if (pdir / "diagnostics.json").is_file():
        return []
    rate = (manifest.get("trigger") or {}).get("rate_hz")
    if not rate:
        return []
    pulses_file = pdir / "pulses.bin"
    n = 0
    if pulses_file.is_file():
        pulses = read_pulses(pulses_file)
        n = int(pulses[-1, 0]) + 1 if len(pulses) else 0
    report = diagnostics.build_report(
        session, host=host, cameras=list(manifest.get("cameras", [])), n_expected=n,
        rate_hz=float(rate), box_offset_ns=None, runtime=None, state="recovered",
        reason="rebuilt by `studio session verify --repair` after the recorder stopped "
               "without closing the session", started_utc=manifest.get("start_time_utc"),
        stopped_utc=None, duration_s=None, box=None)
    diagnostics.write_report(pdir, report, diagnostics.report_text(report))
    return [f"part {host!r}: diagnostics rebuilt from the files"]

