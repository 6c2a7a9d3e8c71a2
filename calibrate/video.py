"""Board detection in videos: each frame decoded once, streamed, and subsampled where the board
barely moves.

The parent process reads the cameras' videos in step through
:class:`rig.formats.frames.VideoSource` (one decode per frame, in order; no image files on
disk), frame set by frame set: the frames of one index, or of one sync index where a
``timestamps.csv`` says which frames belong together. It decides per frame set whether to
detect (:class:`FrameSampling`) and hands the kept frames, as grey images, to the detection
processes (:func:`calibrate.detect.detect_board`, OpenCV on one thread each).

Subsampling rule: a frame set is detected when, in at least one of its cameras, the frame
differs from that camera's frame in the last detected set: the grey image is shrunk 4 times
(area average), and some 32 x 32 px block of it changed by at least ``min_motion`` grey levels
on average. The decision is taken for the whole set, so cameras keep seeing the board at the
same instants (the extrinsics need those shared views). On caliscope's recording a board edge
pattern shifted by 0.5 px measured 4.3 grey levels and by 1 px 8.5; the default, 4, skips
frames where the board moved by less than about half a pixel, in every camera. Motion
anywhere (a person walking) keeps a frame: the rule errs on the side of detecting.
"""

from __future__ import annotations

from collections import deque
from concurrent.futures import Future
from contextlib import AbstractContextManager
from dataclasses import dataclass
from typing import Any

import cv2
import numpy as np

from calibrate.detect import Detection, DetectionConfig, _worker_pool, search_board
from rig.boards import Board
from rig.errors import FileFormatError


@dataclass
class FrameSampling:
    """Which frames of a video capture are searched for the board."""

    min_motion: float = 4.0
    """Grey levels (mean absolute change over a block, see the module docstring) below which a
    frame set counts as still and is skipped; 0 detects in every frame."""
    shrink: int = 4
    """The motion test compares images shrunk by this factor (area average)."""
    block_px: int = 32
    """Side of the blocks over which the change is averaged, px of the full image."""


def motion_image(gray: np.ndarray, sampling: FrameSampling) -> np.ndarray:
    """(H / shrink, W / shrink) float32 image the motion test compares."""
    h, w = gray.shape[:2]
    s = max(1, int(sampling.shrink))
    return cv2.resize(gray, (max(1, w // s), max(1, h // s)),
                      interpolation=cv2.INTER_AREA).astype(np.float32)


def motion(a: np.ndarray, b: np.ndarray, sampling: FrameSampling) -> float:
    """The largest block-mean absolute difference (grey levels) of two motion images."""
    d = cv2.absdiff(a, b)
    k = max(1, int(sampling.block_px) // max(1, int(sampling.shrink)))
    h, w = d.shape[:2]
    blocks = cv2.resize(d, (max(1, w // k), max(1, h // k)), interpolation=cv2.INTER_AREA)
    return float(blocks.max())


@dataclass
class VideoDetections:
    detections: list[Detection]
    warnings: list[str]
    image_sizes: dict[str, tuple[int, int]]
    frame_sets: int
    """Frame sets in the capture."""
    detected_sets: int
    """Frame sets the board was searched in (the others were still)."""
    decoded: int = 0
    """Frames decoded (every camera's frame of every set, searched or not)."""
    searched: int = 0
    """Frames the board was searched in (the kept sets' frames)."""
    quick_rejects: int = 0
    """Searched frames that the detector's quick no-board test ended
    (:attr:`calibrate.detect.BoardSearch.quick_reject`); frames whose result came from an
    interrupted run's cache are not counted."""


def _detect_job(args: tuple) -> tuple[str, str, Detection | None, str | None, bool]:
    """(camera, frame, detection, warning, quick reject) of one frame."""
    gray, camera, frame, board, cfg = args
    try:
        found = search_board(gray, board, camera, frame, cfg)
        return camera, frame, found.detection, None, found.quick_reject
    except cv2.error as err:
        return camera, frame, None, f"camera {camera!r}, frame {frame}: detection failed " \
                                    f"({err.msg.strip()})", False


def video_ids(source) -> dict[str, str]:
    """What identifies each camera's video for resuming (:func:`calibrate.resume.source_id` of
    the file, and of the ``timestamps.csv`` that numbers its frames, if any)."""
    from calibrate.resume import source_id

    ts = source.timestamps_path
    extra = "" if ts is None else f"|{source_id(ts)}"
    return {c: f"video:{source_id(source.video_path(c))}{extra}" for c in source.cameras}


def detect_video(source, board: Board, config: DetectionConfig | None = None,
                 sampling: FrameSampling | None = None, workers: int = 1,
                 progress: bool = True, cache=None) -> VideoDetections:
    """Detect ``board`` in the frames of a :class:`rig.formats.frames.VideoSource`, streamed
    and subsampled (module docstring). Frame names are the frame (or sync) indices as
    ``000026``. A camera whose video stops decoding part-way gets a warning and no further
    frames; its earlier frames count.

    ``cache``: a :class:`calibrate.resume.DetectionCache`. Every frame is still decoded (the
    motion rule needs it, and decoding is the cheap part), but a kept frame whose result the
    cache holds (same camera, frame and video, :func:`video_ids`) is not detected again, and
    every new result is added to it: an interrupted run resumed gives the same results in the
    same order."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    cfg = config or DetectionConfig()
    samp = sampling or FrameSampling()
    frames = source.frames()
    ids = video_ids(source) if cache is not None else {}
    done = cache.load() if cache is not None else {}
    last: dict[str, np.ndarray] = {}  # camera -> motion image at the last detected set
    dead: dict[str, str] = {}  # camera -> the warning that stopped it
    results: list[tuple] = []
    sizes: dict[str, tuple[int, int]] = {}  # from the decoded frames
    kept = decoded = 0
    with Progress("[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(),
                  TimeRemainingColumn(), disable=not progress, transient=True) as bar, \
            _pool_or_none(workers) as pool:
        task = bar.add_task("detecting board (video)", total=len(frames))
        pending: deque = deque()
        # frames waiting for a worker: enough to keep every worker busy while the next set
        # decodes, few enough to bound memory (2 sets a worker: 112 1080p frames, 230 MB, at
        # 14 cameras and 2 workers)
        limit = 2 * max(1, workers) * max(1, len(source.cameras))
        for f in frames.tolist():
            grays: dict[str, np.ndarray] = {}
            for c in source.cameras:
                if c in dead or not source.has(c, f):
                    continue
                try:
                    grays[c] = source.read_gray(c, f)
                except FileFormatError as err:
                    dead[c] = f"{err}; the rest of the video is skipped"
            bar.advance(task)
            decoded += len(grays)
            if not grays:
                continue
            for c, g in grays.items():
                sizes.setdefault(c, (g.shape[1], g.shape[0]))
            small = {c: motion_image(g, samp) for c, g in grays.items()}
            still = samp.min_motion > 0 and all(
                c in last and motion(small[c], last[c], samp) < samp.min_motion for c in small)
            if still:
                continue
            kept += 1
            last.update(small)
            name = f"{f:06d}"
            for c, g in grays.items():
                key = (c, name, ids.get(c, ""))
                if key in done:  # detected by an interrupted run
                    pending.append((key, (*done[key][:4], False), False))
                else:
                    job = (g, c, name, board, cfg)
                    pending.append((key, _detect_job(job) if pool is None else
                                    pool.submit(_detect_job, job), True))
                while len(pending) > (limit if pool is not None else 0):
                    results.append(_collect(pending.popleft(), cache))
        while pending:
            results.append(_collect(pending.popleft(), cache))
        if cache is not None:
            cache.flush()
    warnings = list(dead.values())
    detections = []
    for _c, _f, det, warn, _early in results:
        if warn:
            warnings.append(warn)
        if det is not None:
            detections.append(det)
    for c in source.cameras:
        sizes.setdefault(c, tuple(source.image_size(c)))
    return VideoDetections(detections, warnings, sizes, len(frames), kept, decoded,
                           len(results), sum(bool(r[4]) for r in results))


def _collect(item: tuple, cache) -> tuple:
    """One frame's ``(camera, frame, detection, warning, quick reject)``, waited for; a new
    one is added to the cache (in the order of the frames, as the results)."""
    key, r, new = item
    if isinstance(r, Future):
        r = r.result()
    if new and cache is not None:
        cache.add(key[2], (*r[:4], None))
    return r


class _pool_or_none:
    """The detection process pool for ``workers > 1``, else ``None`` (detect in process)."""

    def __init__(self, workers: int) -> None:
        self.workers = int(workers)
        self._cm: AbstractContextManager[Any] | None = None

    def __enter__(self):
        if self.workers <= 1:
            return None
        self._cm = _worker_pool(self.workers)
        pool = self._cm.__enter__()
        # start the workers before any video is open: a fork context starts them all at the
        # first submit, and the children then copy no decoder state
        pool.submit(int).result()
        return pool

    def __exit__(self, *exc):
        if self._cm is not None:
            return self._cm.__exit__(*exc)
        return False
