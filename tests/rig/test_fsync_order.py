"""Power loss (issue 17): a file reported written survives a power cut. The kernel writes dirty
pages and directory entries back in any order, so the writers must fsync a file's data before
its name appears (the rename) and the folder after it; a new folder's entry in its parent;
for the recorder, a chunk's data, then its folder (a new chunk's name), then the index that
points into it.

The calls are recorded (``os.fsync``, ``os.replace``, ``os.rename``, ``os.mkdir``, the path of
an fsynced descriptor read from ``/proc/self/fd``) and the order checked; no power is cut."""

from __future__ import annotations

import os
import sys
from pathlib import Path

import numpy as np
import pytest

from rig import fileio

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="fsynced paths are read from /proc/self/fd")


@pytest.fixture
def calls(monkeypatch) -> list[tuple[str, str]]:
    """``(call, path)`` of every fsync (the descriptor's path), replace, rename (the
    destination; the source as ``replace-from``), mkdir and ``os.open`` that creates
    (``create``), in order."""
    seen: list[tuple[str, str]] = []
    real_fsync, real_replace, real_rename, real_mkdir = os.fsync, os.replace, os.rename, os.mkdir
    real_open = os.open

    def fsync(fd):
        fd = fd if isinstance(fd, int) else fd.fileno()
        seen.append(("fsync", os.readlink(f"/proc/self/fd/{fd}")))
        return real_fsync(fd)

    def replace(src, dst, *a, **k):
        seen.append(("replace-from", os.path.abspath(src)))
        seen.append(("replace", os.path.abspath(dst)))
        return real_replace(src, dst, *a, **k)

    def rename(src, dst, *a, **k):
        seen.append(("replace-from", os.path.abspath(src)))
        seen.append(("replace", os.path.abspath(dst)))
        return real_rename(src, dst, *a, **k)

    def mkdir(path, *a, **k):
        real_mkdir(path, *a, **k)  # only the folders made (Path.mkdir(parents=True) retries)
        seen.append(("mkdir", os.path.abspath(path)))

    def open_(path, flags, *a, **k):
        if flags & os.O_CREAT:
            seen.append(("create", os.path.abspath(path)))
        return real_open(path, flags, *a, **k)

    monkeypatch.setattr(os, "open", open_)
    monkeypatch.setattr(os, "fsync", fsync)
    monkeypatch.setattr(os, "replace", replace)
    monkeypatch.setattr(os, "rename", rename)
    monkeypatch.setattr(os, "mkdir", mkdir)
    return seen


def at(calls: list[tuple[str, str]], call: str, path: Path | str, *, last: bool = False) -> int:
    """The position of ``(call, path)`` (the first, or the ``last``)."""
    hits = [i for i, c in enumerate(calls) if c == (call, str(path))]
    assert hits, f"no {call} of {path} in {calls}"
    return hits[-1] if last else hits[0]


def test_an_atomic_write_syncs_data_then_name_then_new_folders(tmp_path, calls):
    target = tmp_path / "new" / "deeper" / "file.txt"
    fileio.atomic_write_text(target, "hello")
    assert target.read_text() == "hello"
    tmp = next(p for c, p in calls if c == "replace-from")
    data, rename = at(calls, "fsync", tmp), at(calls, "replace", target)
    assert data < rename  # the data before the name points at it
    assert at(calls, "fsync", target.parent) > rename  # the name itself, before returning
    # each new folder's entry is synced into its parent before the file's name is made
    assert at(calls, "mkdir", tmp_path / "new") < at(calls, "fsync", tmp_path) < rename
    assert at(calls, "mkdir", target.parent) < at(calls, "fsync", tmp_path / "new") < rename


def test_an_atomic_folder_syncs_every_file_inside_before_its_rename(tmp_path, calls):
    final = tmp_path / "shard"
    with fileio.atomic_dir(final) as tmp:
        (tmp / "a.npy").write_bytes(b"a" * 100)
        (tmp / "sub").mkdir()
        (tmp / "sub" / "b.json").write_text("{}")
    rename = at(calls, "replace", final)
    tmp = Path(next(p for c, p in calls if c == "replace-from"))
    for inside in (tmp / "a.npy", tmp / "sub" / "b.json", tmp / "sub", tmp):
        assert at(calls, "fsync", inside) < rename, inside
    assert at(calls, "fsync", tmp / "sub" / "b.json") < at(calls, "fsync", tmp / "sub")
    assert at(calls, "fsync", tmp_path, last=True) > rename
    assert sorted(p.name for p in final.rglob("*")) == ["a.npy", "b.json", "sub"]


def _frames(n: int):
    from rig.formats.session import FrameRecord, encode

    rng = np.random.default_rng(17)
    return [(FrameRecord(k, k, k, 10**9 + k, k, width=64, height=48),
             encode(rng.integers(0, 256, (48, 64), dtype=np.uint8), "none")) for k in range(n)]


def _check_stream(calls, folder: Path, n_chunks: int) -> None:
    from rig.formats.session import chunk_name

    # the camera's folder in its parent, its files' names in it
    assert at(calls, "mkdir", folder) < at(calls, "fsync", folder.parent)
    assert at(calls, "replace", folder / "camera.json") < at(calls, "fsync", folder)
    index = folder / "index.bin"
    for k in range(n_chunks):
        chunk = folder / chunk_name(k)
        made = at(calls, "create", chunk)
        # every index fsync after the chunk was made (its records may point into it) comes
        # after a fsync of the chunk's data and of the folder that holds its name
        later = [i for i, c in enumerate(calls) if c == ("fsync", str(index)) and i > made]
        assert later, f"{chunk.name}: no index fsync after it was made"
        for i in later:
            assert ("fsync", str(folder)) in calls[made:i], (chunk.name, calls[made:i])
            assert ("fsync", str(chunk)) in calls[made:i], (chunk.name, calls[made:i])
    # the index's last fsync comes after every chunk's last data fsync
    assert at(calls, "fsync", index, last=True) > max(
        at(calls, "fsync", folder / chunk_name(k), last=True) for k in range(n_chunks))


@pytest.mark.parametrize("interval", [None, 0.0])
def test_the_recorders_stream_syncs_chunk_then_folder_then_index(tmp_path, calls, interval):
    from capture.record.chunkwriter import ChunkStreamWriter
    from rig.formats.session import CHUNK_HEADER_SIZE, FRAME_HEADER_SIZE, CameraInfo

    folder = tmp_path / "cameras" / "cam00"
    frame = FRAME_HEADER_SIZE + 48 * 64
    w = ChunkStreamWriter(folder, CameraInfo("cam00", (64, 48), host="h"),
                          chunk_bytes=CHUNK_HEADER_SIZE + 3 * frame, fsync_interval_s=interval)
    items = _frames(8)
    for i in range(0, 8, 2):
        assert w.write_batch(items[i:i + 2]) == 2
    w.close()
    assert w.chunk_number == 2  # 3 + 3 + 2 records
    _check_stream(calls, folder, 3)


def test_the_reference_stream_writer_syncs_chunk_then_folder_then_index(tmp_path, calls):
    from rig.formats.session import (
        CHUNK_HEADER_SIZE,
        FRAME_HEADER_SIZE,
        CameraInfo,
        CameraStreamWriter,
    )

    folder = tmp_path / "cameras" / "cam00"
    frame = FRAME_HEADER_SIZE + 48 * 64
    w = CameraStreamWriter(folder, CameraInfo("cam00", (64, 48), host="h"),
                           chunk_bytes=CHUNK_HEADER_SIZE + 3 * frame, fsync_interval_s=0)
    for rec, data in _frames(8):
        w.write(rec, data)
    w.close()
    _check_stream(calls, folder, 3)
