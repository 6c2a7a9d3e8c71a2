"""Resuming an interrupted ``studio calibrate``: its board detections, saved as they come.

Detection is the long part of a calibration (every image of every camera); the solve after it
takes seconds. While ``studio calibrate ... -o OUT/calibration.yaml`` runs, the hidden folder
``OUT/.calibration.yaml.partial/`` holds

- ``run.json``: the command's settings (capture, board, options, outputs);
- ``detections-<n>.npz``: the results of consecutive images, ``CHUNK`` at a time, each chunk
  written atomically once and never changed.

Run again with the same settings, the command takes every image's result from the chunks and
detects the rest, so its detections (and therefore its calibration) equal those of an
uninterrupted run bit for bit. An image is taken from a chunk only if its source (path, size
and modification time, or the session frame) is unchanged. The same holds for the frames of
videos (:func:`calibrate.video.video_ids`: the video file and its ``timestamps.csv``; the
videos are decoded again, the kept frames not detected again) and for the per-camera takes of
``--intrinsic-capture`` (images or videos), all in one folder: the keys name the file, so the
takes' and the capture's results never mix. Other settings start over; a run
that ends, with its outputs written or with an error, removes the folder. No pickle: the chunks
are plain arrays (read through :func:`rig.formats.arrays.read_npz`).
"""

from __future__ import annotations

import json
import os
import shutil
from pathlib import Path

import numpy as np

from rig.errors import FileFormatError
from rig.fileio import atomic_path, atomic_write_text
from rig.formats.arrays import read_npz

RUN_FORMAT = "studio-calibrate-run/1"
CHUNK = 32
"""Images per chunk file: at most this many detections are redone after a kill."""

Result = tuple
"""``(camera, frame, Detection | None, warning | None, (w, h) | None)`` of one image, as
:func:`calibrate.detect.detect_capture` collects them."""


def state_folder(output: Path) -> Path:
    """The hidden folder of an interrupted run writing ``output``."""
    return output.with_name(f".{output.name}.partial")


def source_id(source) -> str:
    """What identifies an image's content for resuming: a path with its size and modification
    time, or a session frame's description."""
    if isinstance(source, str | Path):
        try:
            st = os.stat(source)
        except OSError:
            return f"{source}|missing"
        return f"{source}|{st.st_size}|{st.st_mtime_ns}"
    return str(source)


def same_run(folder: Path, settings: dict) -> bool:
    """Does ``folder`` hold an interrupted run with these settings?"""
    try:
        record = json.loads((folder / "run.json").read_text(encoding="utf-8"))
    except (OSError, ValueError):
        return False
    return record == {"format": RUN_FORMAT, **settings}


def begin(folder: Path, settings: dict) -> bool:
    """Prepare ``folder`` for a run with ``settings``; True when it held an interrupted run with
    the same settings (its chunks are kept), False when it starts empty."""
    record = {"format": RUN_FORMAT, **settings}
    same = same_run(folder, settings)
    if not same:
        shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True, exist_ok=True)
    for tmp in folder.glob(".*.tmp*"):  # a chunk a kill left half-written
        tmp.unlink(missing_ok=True)
    atomic_write_text(folder / "run.json", json.dumps(record, indent=1, sort_keys=True))
    return same


def finish(folder: Path) -> None:
    """The run ended: nothing to resume. Renamed first, so that a kill while it is deleted
    leaves no folder that looks like an interrupted run (:func:`remove_finished` clears it)."""
    done = _finished(folder)
    shutil.rmtree(done, ignore_errors=True)
    if folder.is_dir():
        os.replace(folder, done)
    shutil.rmtree(done, ignore_errors=True)


def remove_finished(folder: Path) -> None:
    """What a kill during :func:`finish` left."""
    shutil.rmtree(_finished(folder), ignore_errors=True)


def _finished(folder: Path) -> Path:
    return folder.with_name(folder.name + ".done.tmp")


class DetectionCache:
    """The chunk files of one run's folder (see the module docstring)."""

    def __init__(self, folder: Path) -> None:
        self.folder = Path(folder)
        self._pending: list[tuple[str, Result]] = []
        self._next = 1 + max((int(p.stem.rsplit("-", 1)[1]) for p in self._chunks()), default=-1)

    def _chunks(self) -> list[Path]:
        return sorted(p for p in self.folder.glob("detections-*.npz")
                      if p.stem.rsplit("-", 1)[1].isdigit())

    def load(self) -> dict[tuple[str, str, str], Result]:
        """``{(camera, frame, source id): result}`` of every readable chunk (an unreadable one
        is ignored: its images are detected again)."""
        from calibrate.detect import Detection

        out: dict[tuple[str, str, str], Result] = {}
        for path in self._chunks():
            try:
                z = _read_chunk(path)
            except FileFormatError:
                continue
            for i in range(len(z["camera"])):
                cam, frame = str(z["camera"][i]), str(z["frame"][i])
                det = None
                if z["has_det"][i]:
                    w, h = (int(v) for v in z["det_size"][i])
                    det = Detection(camera=cam, frame=frame, ids=z[f"ids_{i}"], uv=z[f"uv_{i}"],
                                    sigma_px=z[f"sigma_{i}"], image_size=(w, h),
                                    rejected=int(z["rejected"][i]),
                                    unrefined=int(z["unrefined"][i]))
                warning = str(z["warning"][i]) if z["has_warning"][i] else None
                size = tuple(int(v) for v in z["size"][i]) if z["has_size"][i] else None
                out[(cam, frame, str(z["source"][i]))] = (cam, frame, det, warning, size)
        return out

    def add(self, source: str, result: Result) -> None:
        """Keep one image's result; a full chunk is written."""
        self._pending.append((source, result))
        if len(self._pending) >= CHUNK:
            self.flush()

    def flush(self) -> None:
        """Write the results kept so far as one chunk."""
        if not self._pending:
            return
        rows, self._pending = self._pending, []
        arrays: dict[str, np.ndarray] = {
            "source": np.array([s for s, _ in rows], dtype=str),
            "camera": np.array([r[0] for _, r in rows], dtype=str),
            "frame": np.array([r[1] for _, r in rows], dtype=str),
            "has_det": np.array([r[2] is not None for _, r in rows]),
            "det_size": np.array([r[2].image_size if r[2] is not None else (0, 0)
                                  for _, r in rows], np.int64).reshape(-1, 2),
            "rejected": np.array([r[2].rejected if r[2] is not None else 0 for _, r in rows],
                                 np.int64),
            "unrefined": np.array([r[2].unrefined if r[2] is not None else 0 for _, r in rows],
                                  np.int64),
            "has_warning": np.array([r[3] is not None for _, r in rows]),
            "warning": np.array([r[3] or "" for _, r in rows], dtype=str),
            "has_size": np.array([r[4] is not None for _, r in rows]),
            "size": np.array([r[4] or (0, 0) for _, r in rows], np.int64).reshape(-1, 2)}
        for i, (_, r) in enumerate(rows):
            if r[2] is not None:  # each array as it is (dtype kept: the solve sees the same)
                arrays[f"ids_{i}"], arrays[f"uv_{i}"] = r[2].ids, r[2].uv
                arrays[f"sigma_{i}"] = r[2].sigma_px
        path = self.folder / f"detections-{self._next:05d}.npz"
        self._next += 1
        with atomic_path(path) as tmp, open(tmp, "wb") as fh:
            np.savez(fh, **arrays)  # type: ignore[arg-type]  # the stub: allow_pickle


def _read_chunk(path: Path) -> dict[str, np.ndarray]:
    z = read_npz(path, expected="the detections of an interrupted `studio calibrate`")
    if "camera" not in z or z["camera"].ndim != 1:
        raise FileFormatError(path, "missing or not one-dimensional", field="camera")
    n = len(z["camera"])
    for key in ("source", "frame", "has_det", "det_size", "rejected", "unrefined",
                "has_warning", "warning", "has_size", "size"):
        if key not in z or z[key].shape[:1] != (n,):
            raise FileFormatError(path, f"missing or not {n} rows", field=key)
    for i in np.flatnonzero(z["has_det"]):
        if not {f"ids_{i}", f"uv_{i}", f"sigma_{i}"} <= set(z):
            raise FileFormatError(path, f"detection {i} incomplete")
    return z

