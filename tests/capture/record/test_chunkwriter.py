"""The recorder's batch writer against the format's reference writer: the same bytes, torn
records cut on a full disk, short writes completed, fsync errors reported, writes straight
from the ring buffer's memory."""

from __future__ import annotations

import errno
import zlib

import numpy as np
import pytest

from capture.record import chunkwriter
from capture.record.chunkwriter import ChunkStreamWriter
from rig.formats.session import (
    CHUNK_HEADER_SIZE,
    FRAME_HEADER_SIZE,
    INDEX_RECORD_SIZE,
    CameraInfo,
    CameraStreamWriter,
    DiskBudget,
    FrameRecord,
    create_part,
    encode,
    open_session,
    read_index,
)
from rig.formats.session.stream import crc32

SHAPE = (48, 64)


def records(n: int, rng: np.random.Generator) -> list[tuple[FrameRecord, np.ndarray | None]]:
    """n frame records with random images; every 5th is a host-overflow record (no pixels)."""
    out = []
    for k in range(n):
        overflow = k % 5 == 3
        rec = FrameRecord(trigger_index=k, device_frame_id=100 + k, unwrapped_frame_id=100 + k,
                          device_timestamp_ns=10**9 + 5_000_000 * k, host_ns=7 * 10**9 + k,
                          status="host-overflow" if overflow else "ok", width=SHAPE[1],
                          height=SHAPE[0])
        img = None if overflow else rng.integers(0, 256, SHAPE, dtype=np.uint8)
        out.append((rec, img))
    return out


def payload(img):
    return b"" if img is None else encode(img, "none")


def write_reference(folder, items, chunk_bytes):
    w = CameraStreamWriter(folder, CameraInfo("cam00", (SHAPE[1], SHAPE[0]), host="h"),
                           chunk_bytes=chunk_bytes, fsync_interval_s=None)
    for rec, img in items:
        w.write(FrameRecord(**vars(rec)), payload(img))
    w.close()


def files(folder):
    return {p.name: p.read_bytes() for p in sorted(folder.iterdir())}


@pytest.mark.parametrize("batch", [1, 3, 40])
def test_same_bytes_as_the_reference_writer(tmp_path, batch):
    items = records(40, np.random.default_rng(0))
    chunk_bytes = CHUNK_HEADER_SIZE + 7 * (FRAME_HEADER_SIZE + SHAPE[0] * SHAPE[1])  # 7 a chunk
    write_reference(tmp_path / "ref", items, chunk_bytes)
    w = ChunkStreamWriter(tmp_path / "new", CameraInfo("cam00", (SHAPE[1], SHAPE[0]), host="h"),
                          chunk_bytes=chunk_bytes, fsync_interval_s=0.01)
    for i in range(0, len(items), batch):
        got = [(FrameRecord(**vars(r)), payload(img)) for r, img in items[i:i + batch]]
        assert w.write_batch(got) == len(got)
    w.close()
    ref, new = files(tmp_path / "ref"), files(tmp_path / "new")
    assert len([n for n in ref if n.startswith("chunk-")]) == 6  # 34 records with pixels
    assert ref == new
    assert w.syncs >= 1 and w.records_written == 40


def test_crc_matches_zlib():
    data = np.random.default_rng(1).integers(0, 256, 3 << 20, dtype=np.uint8)
    for view in (memoryview(data), memoryview(data)[1:77_777], b""):
        assert crc32(view) == zlib.crc32(view)


def test_payloads_are_written_from_the_ring_memory_without_copies(tmp_path, monkeypatch):
    slots = np.random.default_rng(2).integers(0, 256, (3, *SHAPE), dtype=np.uint8)
    seen = []
    real = chunkwriter.os.writev

    def writev(fd, parts):
        seen.extend(parts)
        return real(fd, parts)

    monkeypatch.setattr(chunkwriter.os, "writev", writev)
    w = ChunkStreamWriter(tmp_path / "c", CameraInfo("cam00", (SHAPE[1], SHAPE[0])),
                          fsync_interval_s=None)
    w.write_batch([(FrameRecord(k, k, k, k, k, width=SHAPE[1], height=SHAPE[0]),
                    encode(slots[k], "none")) for k in range(3)])
    w.close()
    frames = [p for p in seen if len(p) == slots[0].nbytes]
    assert len(frames) == 3  # one writev for the chunk header, one for the batch of three
    for k, view in enumerate(frames):
        assert np.shares_memory(np.frombuffer(view, np.uint8), slots[k])


def flat(parts) -> bytes:
    return b"".join(bytes(memoryview(p).cast("B")) for p in parts)


def test_short_writes_are_completed(tmp_path, monkeypatch):
    items = records(12, np.random.default_rng(3))
    write_reference(tmp_path / "ref", items, 1 << 30)
    real_write = chunkwriter.os.write
    monkeypatch.setattr(chunkwriter.os, "writev",
                        lambda fd, parts: real_write(fd, flat(parts)[:1000]))  # <= 1000 bytes
    w = ChunkStreamWriter(tmp_path / "new", CameraInfo("cam00", (SHAPE[1], SHAPE[0]), host="h"),
                          fsync_interval_s=None)
    w.write_batch([(FrameRecord(**vars(r)), payload(img)) for r, img in items])
    w.close()
    assert files(tmp_path / "ref") == files(tmp_path / "new")


def test_a_disk_full_in_mid_batch_is_cut_back_to_the_last_whole_record(tmp_path, monkeypatch):
    items = [r for r in records(8, np.random.default_rng(5)) if r[1] is not None]
    frame = FRAME_HEADER_SIZE + SHAPE[0] * SHAPE[1]
    w = ChunkStreamWriter(tmp_path / "c", CameraInfo("cam00", (SHAPE[1], SHAPE[0])),
                          fsync_interval_s=None)
    room = [CHUNK_HEADER_SIZE + int(2.5 * frame)]  # the chunk's disk holds 2.5 records
    real_write = chunkwriter.os.write

    def disk(fd, parts):  # a partial write, then ENOSPC, as the kernel does on a full disk
        if fd == w._index_fd:
            return real_write(fd, flat(parts))
        if room[0] <= 0:
            raise OSError(errno.ENOSPC, "No space left on device")
        n = real_write(fd, flat(parts)[:room[0]])
        room[0] -= n
        return n

    monkeypatch.setattr(chunkwriter.os, "writev", disk)
    with pytest.raises(OSError) as err:
        w.write_batch([(FrameRecord(**vars(r)), payload(img)) for r, img in items])
    w.close()
    assert err.value.errno == errno.ENOSPC and err.value.records_written == 2
    chunk = tmp_path / "c" / "chunk-000000.sfr"
    assert chunk.stat().st_size == CHUNK_HEADER_SIZE + 2 * frame  # the torn third is cut
    rows = read_index(tmp_path / "c" / "index.bin")
    assert rows["trigger_index"].tolist() == [items[0][0].trigger_index,
                                              items[1][0].trigger_index]


def test_a_byte_budget_stops_at_the_record_that_would_pass_it(tmp_path):
    items = records(10, np.random.default_rng(4))
    frame = FRAME_HEADER_SIZE + SHAPE[0] * SHAPE[1]
    create_part(tmp_path / "s", "h", ["cam00"], take=None, subject=None, rig_cameras=None)
    budget = DiskBudget(CHUNK_HEADER_SIZE + 4 * (frame + INDEX_RECORD_SIZE) + frame // 2)
    w = ChunkStreamWriter(tmp_path / "s" / "cameras" / "cam00",
                          CameraInfo("cam00", (SHAPE[1], SHAPE[0]), host="h"), budget=budget)
    with pytest.raises(OSError) as err:
        w.write_batch([(FrameRecord(**vars(r)), payload(img)) for r, img in items])
    w.close()
    # frames 0, 1, 2, the overflow record 3 (a header only) and frame 4 fit; frame 5 does not
    assert err.value.errno == errno.ENOSPC and err.value.records_written == 5
    with open_session(tmp_path / "s") as s:
        assert s.trigger_indices("cam00").tolist() == [0, 1, 2, 4]
        for k in (0, 4):
            np.testing.assert_array_equal(s.read("cam00", k), items[k][1])


def test_fsync_errors_reach_the_writer(tmp_path, monkeypatch):
    w = ChunkStreamWriter(tmp_path / "c", CameraInfo("cam00", (SHAPE[1], SHAPE[0])),
                          fsync_interval_s=0.01)
    item = records(1, np.random.default_rng(6))[0]
    w.write_batch([(FrameRecord(**vars(item[0])), payload(item[1]))])

    def broken(fd):
        raise OSError(errno.EIO, "Input/output error")

    monkeypatch.setattr(chunkwriter.os, "fsync", broken)
    w._wake.set()
    import time

    deadline = time.monotonic() + 5
    while w._sync_error is None and time.monotonic() < deadline:
        time.sleep(0.01)
    with pytest.raises(OSError) as err:
        w.write_batch([(FrameRecord(**vars(item[0])), payload(item[1]))])
    assert err.value.errno == errno.EIO and err.value.records_written == 0
    monkeypatch.undo()
    w.close()
