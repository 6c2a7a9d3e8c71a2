"""What every writer of one camera's stream shares: the camera's folder, its chunk files, the
order of its fsyncs, and the byte budget.

Two writers append frame records to a ``cameras/<camera>/`` folder (docs/session-format.md):
:class:`rig.formats.session.CameraStreamWriter` (one record at a time, the reference) and the
recorder's :class:`capture.record.chunkwriter.ChunkStreamWriter` (batches, a sync thread). They
write the same bytes, so their common steps live here, in :class:`CameraStreamFiles`:

* opening the folder: the folder is made and its entry fsynced into its parent, then
  ``camera.json`` is written atomically, ``index.bin`` and ``events.jsonl`` are opened for
  appending and the folder is fsynced again (their names);
* a chunk file: created exclusively (``O_EXCL``) and opened with its header;
* the order of a sync, which is what makes a power cut safe: a chunk's data, then the folder
  when a chunk was created since its last fsync (the new chunk's name), then the index, so an
  index record on the disk never points into a chunk whose data or name is not;
* ``events.jsonl`` lines.

:func:`write_all` is the one ``writev`` loop (short writes continued), :data:`crc32` the one
checksum (ISA-L's, the same values as zlib's) and :class:`DiskBudget` the shared byte cap of
the disk-full tests.
"""

from __future__ import annotations

import errno
import json
import os
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import IO, Any

from rig.fileio import atomic_write_text, fsync_dir, make_dirs
from rig.formats.session.layout import CameraInfo, chunk_name, pack_chunk_header

try:  # ISA-L's CRC-32 (same polynomial and values as zlib's, ~15x faster: PCLMULQDQ folding)
    from isal.isal_zlib import crc32
except ImportError:  # pragma: no cover - isal is a dependency; zlib gives the same values
    from zlib import crc32

__all__ = ["IOV_MAX", "CameraStreamFiles", "DiskBudget", "Payload", "crc32", "write_all"]

IOV_MAX = os.sysconf("SC_IOV_MAX") if hasattr(os, "sysconf") else 1024
Payload = bytes | memoryview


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


def write_all(fd: int, parts: Sequence[Payload]) -> int:
    """``writev`` all of ``parts`` (in IOV_MAX slices, short writes continued); returns the
    bytes written before an error, which is raised with ``bytes_done`` set on it."""
    done = 0
    views = [memoryview(p).cast("B") for p in parts]
    i = 0
    try:
        while i < len(views):
            n = os.writev(fd, views[i:i + IOV_MAX])
            done += n
            while i < len(views) and n >= len(views[i]):  # skip what was written
                n -= len(views[i])
                i += 1
            if n:  # a short write stopped inside part i
                views[i] = views[i][n:]
    except OSError as err:
        err.bytes_done = done  # type: ignore[attr-defined]  # what the caller keeps
        raise
    return done


class CameraStreamFiles:
    """The folder of one camera's stream, opened as the module docstring says, and the steps
    both stream writers take on its files. Subclasses write the records.

    ``chunk_bytes``: a chunk is closed before a record would pass this size (a chunk holds at
    least one record). ``fsync_interval_s``: how often data is made durable (the subclass says
    how). ``budget``: a shared byte budget (see :class:`DiskBudget`). ``drop_cache``: drop the
    synced pages of the chunks from the page cache (written frames are not read back).
    """

    def __init__(self, folder: Path, info: CameraInfo, *, chunk_bytes: int,
                 fsync_interval_s: float | None, budget: DiskBudget | None,
                 drop_cache: bool) -> None:
        self.folder = Path(folder)
        self.info = info
        self.chunk_bytes = int(chunk_bytes)
        self.fsync_interval_s = fsync_interval_s
        self.budget = budget
        self.drop_cache = drop_cache and hasattr(os, "posix_fadvise")
        self.bytes_written = 0
        self.records_written = 0
        self._chunk_no = -1
        self._chunk_fd = -1
        self._chunk_size = 0
        self._lock = threading.Lock()  # the folder flag (and a subclass's fds) across threads
        self._dir_dirty = False  # a chunk was created since the folder's last fsync
        make_dirs(self.folder.parent)
        self.folder.mkdir(exist_ok=False)
        fsync_dir(self.folder.parent)  # the camera's folder survives a power cut
        atomic_write_text(self.folder / "camera.json", json.dumps(info.to_dict(), indent=2))
        self._index_fd = os.open(self.folder / "index.bin",
                                 os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
        self._events: IO[str] = open(self.folder / "events.jsonl", "a",  # noqa: SIM115
                                     encoding="utf-8")
        fsync_dir(self.folder)  # and the names of its index and events files

    # ------------------------------------------------------------------------ chunks
    def _chunk_header(self, number: int) -> bytes:
        """The header that starts chunk ``number`` of this camera."""
        return pack_chunk_header(number, self.info.name, self.info.pixel_format,
                                 self.info.host)

    def _create_chunk_file(self, number: int) -> int:
        """Create chunk ``number`` (it must not exist) and return its descriptor. The caller
        marks the folder dirty (``_dir_dirty``) once the chunk is its current one."""
        return os.open(self.folder / chunk_name(number), os.O_WRONLY | os.O_CREAT | os.O_EXCL,
                       0o644)

    # --------------------------------------------------------------------------- sync
    def _fsync_chunk(self, fd: int, drop: tuple[int, int] | None) -> None:
        """fsync a chunk's data; then, with ``drop_cache``, drop ``drop = (offset, length)``
        of it from the page cache (``posix_fadvise``'s arguments; written frames are not read
        back: the cache is kept for the ring buffers)."""
        os.fsync(fd)
        if self.drop_cache and drop is not None:
            os.posix_fadvise(fd, drop[0], drop[1], os.POSIX_FADV_DONTNEED)

    def _sync_dir(self) -> None:
        """fsync the camera's folder if a chunk was created since it last was: after the
        chunks' data, before the index that points into them (a power cut never leaves index
        records on the disk whose chunk's name is not)."""
        with self._lock:
            dirty, self._dir_dirty = self._dir_dirty, False
        if dirty:
            try:
                fsync_dir(self.folder)
            except OSError:
                with self._lock:
                    self._dir_dirty = True
                raise

    def _fsync_index(self, index_fd: int) -> None:
        """The last step of a sync, after the chunks' data: the folder (when a chunk was
        created since), then the index."""
        self._sync_dir()
        os.fsync(index_fd)

    # ------------------------------------------------------------------------- events
    def event(self, kind: str, **data: Any) -> None:
        """Append one line to ``events.jsonl`` (disconnects, reconnects, errors)."""
        self._events.write(json.dumps({"event": kind, **data}) + "\n")
        self._events.flush()
