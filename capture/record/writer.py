"""One writer thread per camera: ring buffer -> frame-id unwrapping -> trigger-index matching ->
(optional) compression in a shared worker pool -> chunk files and index.

The writer takes every entry queued in the ring at once (up to ``max_batch``) and writes the
frames it resolved as one batch (:meth:`ChunkStreamWriter.write_batch`: one ``writev`` straight
from the ring slots, one index write), so the per-call costs (system calls, lock and GIL round
trips) are paid per batch, not per frame; the fsync runs on the stream's own sync thread.
Compression never runs on the acquisition thread; results are written in device order (a
deque of futures), and a ring slot is given back only after its frame is written. A write that
fails with a full disk (ENOSPC, EFBIG from a file-size limit, EDQUOT) or another I/O error stops
the writer's output cleanly: what was written stays valid (a torn record is cut), later frames
are counted as not written, and the recorder is told so that it stops the recording.
"""

from __future__ import annotations

import array
import collections
import errno
import threading
import time
from collections.abc import Callable
from concurrent.futures import Executor, Future
from typing import TYPE_CHECKING, Any

import numpy as np

from capture.record.matching import Assignment, CameraMatcher
from capture.record.ringbuffer import FrameRing, RingEntry
from rig.drivers.base import FrameIdUnwrapper
from rig.formats.session import FLAG_DUPLICATE, FLAG_ID_IRREGULAR, FrameRecord, encode

if TYPE_CHECKING:
    from capture.record.chunkwriter import ChunkStreamWriter
    from capture.record.freerun import HostTimeMatcher

DISK_FULL_ERRNOS = (errno.ENOSPC, errno.EFBIG, errno.EDQUOT)


class CameraWriter(threading.Thread):
    """Drains one camera's :class:`FrameRing` into its :class:`ChunkStreamWriter`.

    ``max_trigger_index``: frames matched to later pulses (the box overshoots ``--frames``)
    are not written, only counted (``beyond_range``). ``on_fatal(camera, error)`` is called
    once when writing fails.
    """

    def __init__(self, ring: FrameRing, stream: ChunkStreamWriter,
                 matcher: CameraMatcher | HostTimeMatcher,
                 unwrapper: FrameIdUnwrapper, *, pool: Executor | None = None,
                 zstd_level: int = 1, max_trigger_index: int | None = None,
                 on_fatal: Callable[[str, OSError], None] | None = None,
                 max_in_flight: int = 64, max_batch: int = 16) -> None:
        super().__init__(name=f"writer {stream.info.name}", daemon=True)
        self.camera = stream.info.name
        self.ring = ring
        self.stream = stream
        self.matcher = matcher
        self.unwrapper = unwrapper
        self.pool = pool if stream.info.codec != "none" else None
        self.zstd_level = zstd_level
        self.max_trigger_index = max_trigger_index
        self.on_fatal = on_fatal
        self.max_in_flight = max_in_flight
        self.max_batch = max(1, max_batch)
        self._out: list[tuple[RingEntry, FrameRecord, bytes | memoryview, int]] = []
        """Records ready to be written: (entry, record, payload, raw bytes)."""
        self.batches = 0
        """Batches written (frames per batch = records_written / batches)."""
        self._in_flight: collections.deque[tuple[RingEntry, FrameRecord, Future]] = (
            collections.deque())
        self._segment = 0
        self.error: OSError | None = None
        self.exception: BaseException | None = None
        # counters (read by the status display from another thread)
        self.frames_written = 0
        """Records with pixels written."""
        self.matched = 0
        self.unmatched = 0
        self.duplicates = 0
        self.overflow_records = 0
        self.beyond_range = 0
        self.not_written = 0
        self.raw_bytes = 0
        self.last_trigger_index = -1
        self.events: list[dict[str, Any]] = []
        self._residuals = array.array("d")  # |trigger-clock time - pulse time| per match, ns

    # ---------------------------------------------------------------------------- thread
    def run(self) -> None:
        try:
            while True:
                entries = self.ring.get_batch(0.02, self.max_batch)
                if not entries:
                    if self.ring.drained:
                        break
                    self._emit(self.matcher.poll())
                for entry in entries:
                    if entry.kind == "event":
                        self._write_out()  # events stay in order with the frames around them
                        self._event(entry)
                    else:
                        self._frame(entry)
                self._flush(block=False)
                self._write_out()
            self._emit(self.matcher.poll(final=True))
            self._flush(block=True)
            self._write_out()
        except BaseException as err:  # noqa: BLE001 - reported by the recorder
            self.exception = err
            self._release_all()
        finally:
            self.matcher.close()
            try:
                self.stream.close()
            except OSError as err:
                self._fail(err)

    def _event(self, entry: RingEntry) -> None:
        record = {"event": entry.event, "segment": entry.segment, **entry.data}
        self.events.append(record)
        if self.error is None:
            try:
                self.stream.event(entry.event or "event", segment=entry.segment, **entry.data)
            except OSError as err:
                self._fail(err)

    def _frame(self, entry: RingEntry) -> None:
        if entry.segment != self._segment:  # reconnected: the device counter may restart
            self._segment = entry.segment
            self.unwrapper.reset()
        step = self.unwrapper.update(entry.device_frame_id)
        entry.data["unwrapped"] = step.frame_id
        entry.data["id_irregular"] = step.repeated or step.backwards
        self._emit(self.matcher.push(entry, entry.device_timestamp_ns, entry.host_ns,
                                     entry.segment, host_timestamp_ns=entry.host_timestamp_ns))

    # --------------------------------------------------------------------------- output
    def _emit(self, resolved: list[tuple[RingEntry, Assignment]]) -> None:
        for entry, asg in resolved:
            self._output(entry, asg)

    def _output(self, entry: RingEntry, asg: Assignment) -> None:
        ti = asg.trigger_index
        if ti >= 0 and self.max_trigger_index is not None and ti > self.max_trigger_index:
            self.beyond_range += 1
            self.ring.release(entry)
            return
        flags = asg.flags | (FLAG_ID_IRREGULAR if entry.data.get("id_irregular") else 0)
        pixels = self.ring.pixels(entry)
        if ti >= 0:
            self.matched += 1
            self.last_trigger_index = ti
            if asg.residual_ns is not None:
                self._residuals.append(abs(asg.residual_ns))
        elif asg.flags & FLAG_DUPLICATE:
            self.duplicates += 1
        else:
            self.unmatched += 1
        status = "host-overflow" if entry.overflow else entry.status
        info = self.stream.info
        h, w = (pixels.shape[:2] if pixels is not None
                else (info.image_size[1], info.image_size[0]))
        channels = pixels.shape[2] if pixels is not None and pixels.ndim == 3 else info.channels
        rec = FrameRecord(
            trigger_index=ti, device_frame_id=entry.device_frame_id,
            unwrapped_frame_id=int(entry.data.get("unwrapped", entry.device_frame_id)),
            device_timestamp_ns=entry.device_timestamp_ns, host_ns=entry.host_ns,
            status=status, flags=flags, segment=entry.segment, width=w, height=h,
            channels=channels, dtype=(pixels.dtype.name if pixels is not None
                                      else info.dtype.name),
            codec="none" if pixels is None else info.codec)
        if self.error is not None:
            self.not_written += 1
            self.ring.release(entry)
            return
        if pixels is None:
            self.overflow_records += int(entry.overflow)
            self._out.append((entry, rec, b"", 0))
        elif self.pool is not None and pixels.shape == info.frame_shape:
            fut = self.pool.submit(encode, pixels, info.codec, self.zstd_level)
            self._in_flight.append((entry, rec, fut))
            if len(self._in_flight) >= self.max_in_flight:
                self._flush(block=True, keep=self.max_in_flight // 2)
        else:
            rec.codec = "none"  # the payload is a view of the ring slot: no copy
            self._out.append((entry, rec, encode(pixels, "none"), pixels.nbytes))

    def _flush(self, block: bool, keep: int = 0) -> None:
        """Move finished compressions (in device order) to the output batch."""
        while len(self._in_flight) > keep:
            entry, rec, fut = self._in_flight[0]
            if not block and not fut.done():
                break
            self._in_flight.popleft()
            pixels = self.ring.pixels(entry)
            assert pixels is not None  # an entry in flight holds its image
            self._out.append((entry, rec, fut.result(), pixels.nbytes))
        if len(self._out) >= self.max_batch:
            self._write_out()

    def _write_out(self) -> None:
        """Write the output batch, then give its ring slots back."""
        if not self._out:
            return
        batch, self._out = self._out, []
        written = 0
        if self.error is None:
            try:
                written = self.stream.write_batch([(rec, payload) for _, rec, payload, _ in
                                                   batch])
            except OSError as err:
                written = getattr(err, "records_written", 0)
                self._fail(err)
            self.batches += 1
        for _, rec, _, raw in batch[:written]:
            if rec.has_pixels:
                self.frames_written += 1
                self.raw_bytes += raw
        self.not_written += len(batch) - written
        self.ring.release_many([e for e, _, _, _ in batch])

    def _fail(self, err: OSError) -> None:
        if self.error is None:
            self.error = err
            self.events.append({"event": "write-error", "host_ns": time.monotonic_ns(),
                                "errno": err.errno, "message": str(err),
                                "disk_full": err.errno in DISK_FULL_ERRNOS})
            if self.on_fatal is not None:
                self.on_fatal(self.camera, err)

    def _release_all(self) -> None:
        self.ring.release_many([e for e, _, _, _ in self._out])
        self._out = []
        while self._in_flight:
            entry, _, _ = self._in_flight.popleft()
            self.ring.release(entry)

    # --------------------------------------------------------------------------- status
    @property
    def bytes_written(self) -> int:
        return self.stream.bytes_written

    @property
    def missing(self) -> int:
        """Pulses up to the last matched one without an image of this camera."""
        return max(0, self.last_trigger_index + 1 - self.matched + self.overflow_records)

    def stats(self) -> dict[str, Any]:
        return {"frames_written": self.frames_written, "matched": self.matched,
                "unmatched": self.unmatched, "duplicates": self.duplicates,
                "host_overflow_records": self.overflow_records,
                "beyond_range": self.beyond_range, "not_written": self.not_written,
                "bytes_written": self.bytes_written, "raw_bytes": self.raw_bytes,
                "batches": self.batches, "syncs": self.stream.syncs,
                "sync_seconds_max": round(self.stream.sync_seconds_max, 4),
                "compression_ratio": (round(self.raw_bytes / self.bytes_written, 4)
                                      if self.bytes_written and self.raw_bytes else None),
                "write_error": None if self.error is None else str(self.error),
                "match_residual_ms": self.residual_summary()}

    def residual_summary(self) -> dict[str, float] | None:
        """|predicted trigger-clock time - pulse time| of the matched frames, ms: the clock
        map's jitter for triggered cameras, the exposure's distance from its pulse for
        free-running ones."""
        if not self._residuals:
            return None
        ms = np.frombuffer(self._residuals, dtype=np.float64) / 1e6
        return {"p50": round(float(np.percentile(ms, 50)), 4),
                "p95": round(float(np.percentile(ms, 95)), 4),
                "max": round(float(ms.max()), 4)}
