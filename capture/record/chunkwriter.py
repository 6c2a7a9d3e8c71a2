"""The recorder's per-camera stream writer: batches of frame records, written straight from the
ring buffer's memory, fsynced by a thread of its own.

It writes exactly the bytes :class:`rig.formats.session.CameraStreamWriter` writes (the same
chunk files, ``index.bin``, ``events.jsonl`` and ``camera.json``; docs/session-format.md), on
the steps the two share (:class:`rig.formats.session.stream.CameraStreamFiles`: the folder, the
chunk files, the order of the fsyncs), but for a batch of records at a time: one ``writev`` of every header and payload of the batch (the
payloads are memoryviews of the ring slots: no copy, no allocation per frame in Python), one
``write`` of their index records. The writer thread never waits for the disk's flush: a sync
thread fsyncs the chunk and the index every ``fsync_interval_s`` (and the chunk a rollover
retired), then drops the synced pages from the page cache. Durability is the same as
``CameraStreamWriter``'s: a killed process loses nothing written; a power loss loses at most the
last ``fsync_interval_s`` plus one fsync. Each sync round fsyncs the chunks' data, then (when a
chunk was created since) the camera's folder, then the index, so an index record on the disk
never points into a chunk whose data or name is not; the camera's folder and the names of its
files are fsynced when they are created. A sync error (EIO, or ENOSPC from delayed allocation)
is raised by the next :meth:`ChunkStreamWriter.write_batch`.
"""

from __future__ import annotations

import contextlib
import os
import threading
import time
from collections.abc import Sequence
from pathlib import Path

from rig.formats.session import (
    CHUNK_HEADER_SIZE,
    FRAME_HEADER_SIZE,
    INDEX_PREFIX,
    INDEX_RECORD_SIZE,
    CameraInfo,
    DiskBudget,
    FrameRecord,
    chunk_name,
)
from rig.formats.session.stream import CameraStreamFiles, Payload, crc32, write_all


class ChunkStreamWriter(CameraStreamFiles):
    """Appends the frame records of one camera (see the module docstring).

    ``fsync_interval_s``: the sync thread's period (``0``: fsync after every batch on the
    writer thread; ``None``: only when a chunk is retired and at close). ``budget``: a shared
    byte budget; the record that would pass it fails with ENOSPC, as on a full disk. One
    writer thread calls :meth:`write_batch` and :meth:`event`; :meth:`close` ends both threads.
    """

    def __init__(self, folder: Path, info: CameraInfo, *, chunk_bytes: int = 1 << 30,
                 fsync_interval_s: float | None = 1.0, budget: DiskBudget | None = None,
                 drop_cache: bool = True) -> None:
        super().__init__(folder, info, chunk_bytes=chunk_bytes,
                         fsync_interval_s=fsync_interval_s, budget=budget, drop_cache=drop_cache)
        self.syncs = 0
        """Completed sync rounds (chunk + index fsync)."""
        self.sync_seconds_max = 0.0
        """Longest sync round, seconds (how long written data waits to be durable)."""
        self._dropped_to = 0  # page cache dropped up to this offset of the current chunk
        self._retired: list[int] = []  # fds of finished chunks waiting for their last fsync
        # self._lock (CameraStreamFiles): the fd life cycle between the writer and sync thread
        self._sync_error: OSError | None = None
        self._closed = False
        self._wake = threading.Event()
        self._stop = threading.Event()
        self._syncer: threading.Thread | None = None
        if fsync_interval_s:
            self._syncer = threading.Thread(target=self._sync_loop, daemon=True,
                                            name=f"sync {info.name}")
            self._syncer.start()

    # ------------------------------------------------------------------------ chunks
    @property
    def chunk_number(self) -> int:
        """Number of the chunk being written (-1 before the first record)."""
        return self._chunk_no

    def _open_chunk(self) -> None:
        """Start the next chunk; the finished one goes to the sync thread (or is synced here
        without one)."""
        number = self._chunk_no + 1
        head = self._chunk_header(number)
        if self.budget is not None:
            self.budget.take(len(head), self.folder / chunk_name(number))
        fd = self._create_chunk_file(number)
        try:
            write_all(fd, [head])
        except OSError:
            os.close(fd)
            raise
        with self._lock:
            old = self._chunk_fd
            self._chunk_fd, self._chunk_no = fd, number
            self._chunk_size, self._dropped_to = len(head), 0
            self._dir_dirty = True  # its name is synced after its data (_sync_dir)
            if old >= 0:
                self._retired.append(old)
        self.bytes_written += len(head)
        if old >= 0:
            if self._syncer is None:
                self._sync_retired()
            else:
                self._wake.set()

    # ------------------------------------------------------------------------ writing
    def write_batch(self, items: Sequence[tuple[FrameRecord, Payload]]) -> int:
        """Append ``(record, payload)`` pairs (payloads encoded with ``record.codec``); fills
        in each record's ``payload_len``, ``payload_crc``, ``chunk`` and ``offset``.

        Returns the number of records written (all of them). On an error, the records before
        the failing one are kept (chunk and index), the torn one is cut, and the ``OSError``
        is raised with ``records_written`` set on it.
        """
        if self._sync_error is not None:
            err, self._sync_error = self._sync_error, None
            err.records_written = 0  # type: ignore[attr-defined]
            raise err
        written = 0
        try:
            while written < len(items):
                written += self._write_run(items, written)
        except OSError as err:
            done = written + getattr(err, "run_records", 0)
            err.records_written = done  # type: ignore[attr-defined]
            raise
        if self.fsync_interval_s == 0:
            self.sync()
        return written

    def _write_run(self, items: Sequence[tuple[FrameRecord, Payload]], start: int) -> int:
        """Write records ``start...`` that fit the current chunk with one writev; returns how
        many were written (>= 1)."""
        parts: list[Payload] = []
        index: list[bytes] = []
        ends: list[int] = []  # chunk size after each record
        failure: OSError | None = None
        for rec, payload in items[start:]:
            n = len(payload) if not isinstance(payload, memoryview) else payload.nbytes
            size = FRAME_HEADER_SIZE + n
            if self._chunk_fd < 0 or (not parts and self._chunk_size + size > self.chunk_bytes
                                      and self._chunk_size > CHUNK_HEADER_SIZE):
                self._open_chunk()
            pos = ends[-1] if ends else self._chunk_size
            if parts and pos + size > self.chunk_bytes:
                break  # the rest goes to the next chunk
            if self.budget is not None:
                try:
                    self.budget.take(size + INDEX_RECORD_SIZE, self.folder / "index.bin")
                except OSError as err:
                    failure = err
                    break
            rec.payload_len = n
            rec.payload_crc = crc32(payload) if n else 0
            rec.chunk, rec.offset = self._chunk_no, pos
            head = rec.pack_header()
            parts += (head, payload) if n else (head,)
            index.append(INDEX_PREFIX.pack(rec.chunk, 0, rec.offset) + head)
            ends.append(pos + size)
        done_records = len(ends)
        if done_records:
            start_size = self._chunk_size
            try:
                write_all(self._chunk_fd, parts)
                keep = ends[-1]
            except OSError as err:
                done = getattr(err, "bytes_done", 0)
                done_records = sum(e - start_size <= done for e in ends)
                keep = ends[done_records - 1] if done_records else start_size
                with contextlib.suppress(OSError):  # cut the torn record (works on a full disk)
                    os.ftruncate(self._chunk_fd, keep)
                failure = err
            try:
                self._advance(keep, index[:done_records])
            except OSError as err:
                failure = err
        if failure is not None:
            failure.run_records = done_records  # type: ignore[attr-defined]
            raise failure
        return done_records

    def _advance(self, chunk_size: int, index: list[bytes]) -> None:
        """The chunk now holds ``chunk_size`` bytes: append the index of its new records."""
        grown = chunk_size - self._chunk_size
        self._chunk_size = chunk_size
        self.bytes_written += grown
        if index:
            write_all(self._index_fd, [b"".join(index)])
            self.records_written += len(index)

    # --------------------------------------------------------------------------- sync
    def _sync_retired(self) -> None:
        with self._lock:
            retired, self._retired = self._retired, []
        for fd in retired:
            try:
                self._fsync_chunk(fd, (0, 0))  # the whole chunk
            finally:
                os.close(fd)
        if retired:
            self._sync_dir()

    def sync(self) -> None:
        """fsync retired chunks, the current chunk and the index; drop synced pages."""
        t0 = time.monotonic()
        self._sync_retired()
        with self._lock:
            if self._closed:
                return
            fd = os.dup(self._chunk_fd) if self._chunk_fd >= 0 else -1
            number, size, dropped = self._chunk_no, self._chunk_size, self._dropped_to
            index_fd = os.dup(self._index_fd)
        try:
            if fd >= 0:
                self._fsync_chunk(fd, (dropped, size - dropped) if size > dropped else None)
                with self._lock:
                    if self._chunk_no == number:
                        self._dropped_to = max(self._dropped_to, size)
            self._fsync_index(index_fd)
        finally:
            if fd >= 0:
                os.close(fd)
            os.close(index_fd)
        self.syncs += 1
        self.sync_seconds_max = max(self.sync_seconds_max, time.monotonic() - t0)

    def _sync_loop(self) -> None:
        while not self._stop.is_set():
            self._wake.wait(self.fsync_interval_s)
            self._wake.clear()
            try:
                self.sync()
            except OSError as err:
                if self._sync_error is None:
                    self._sync_error = err

    def close(self) -> None:
        """Stop the sync thread, fsync everything and close the files (writer thread)."""
        if self._syncer is not None:
            self._stop.set()
            self._wake.set()
            self._syncer.join()
        try:
            self.sync()
        finally:
            with self._lock:
                self._closed = True
                fds = [*self._retired, self._chunk_fd, self._index_fd]
                self._retired, self._chunk_fd, self._index_fd = [], -1, -1
            for fd in fds:
                if fd >= 0:
                    os.close(fd)
            self._events.close()
