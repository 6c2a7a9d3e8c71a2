"""Build a DeepCap training set (format ``studio-dataset/1``, docs/dataset-format.md).

Per camera and frame (a *sample*): the 256 x 256 input crop around the person (a square box
around the mask and the confident keypoints, background removed with the mask), its mask crop,
the 350 x 350 distance-transform crop of the mask with its crop parameters
(:func:`rig.geometry.distance_crops.distance_transform_crop`), the 21 keypoints and confidences in
full-image pixels, and the intrinsics of both crops' cameras (``Camera.cropped(...).scaled(...)``;
rotation, translation and distortion stay the camera's, in ``cameras.npz``).

Samples are grouped by frame into shards of ``frames_per_shard`` frames; each shard is a folder
of ``.npy`` arrays, one per field, memory-mappable, written to a temporary folder and renamed
when complete. A rerun with the same inputs skips completed shards (an interrupted build
resumes); ``dataset.yaml`` and ``index.npy`` are written last. A sample without an image, a
mask (missing or empty) or keypoints is skipped and listed in the manifest, never zero-filled.
"""

from __future__ import annotations

import hashlib
import json
import shutil
import time
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from rig.camera import Camera
from rig.errors import ConfigError, FileFormatError
from rig.fileio import atomic_dir, atomic_path, atomic_write_text, remove_temporaries, sha256_file
from rig.formats.arrays import ArraySpec, read_npy
from rig.formats.images import read_mask
from rig.formats.keypoints import CONFIDENCE_THRESHOLD, LANDMARK_NAMES, N_LANDMARKS, Keypoints
from rig.formats.yamlio import dump_yaml, load_yaml
from rig.geometry.crops import crop_camera, crop_padded, input_box
from rig.geometry.distance_crops import distance_transform_crop
from rig.names import name_problem
from rig.rig import Rig
from rig.workers import manager, process_pool

DATASET_FORMAT = "studio-dataset/1"
SHARD_FORMAT = "studio-dataset-shard/1"


@dataclass
class DatasetConfig:
    """What goes into a sample and how the dataset is laid out."""

    input_size_px: int = 256
    """Width = height of the input crop (paper: 256)."""
    input_margin_frac: float = 0.1
    """Margin of the input box on every side, as a fraction of the person box's longer side."""
    dt_size_px: int = 350
    """Width = height of the distance-transform crop (paper: 350)."""
    dt_margin_frac: float = 0.15
    """Margin of the DT crop (the paper's "conservative margin"), fraction of the mask box."""
    dt_mode: Literal["boundary", "signed", "outside"] = "boundary"
    """DT flavour of rig.geometry.distance_crops: boundary (|signed|), signed or outside."""
    confidence_threshold: float = CONFIDENCE_THRESHOLD
    """Keypoints below this confidence count as missing (paper Eq. 2)."""
    min_keypoints: int = 1
    """A sample needs at least this many confident keypoints in its camera."""
    frames_per_shard: int = 64
    """Frames (times cameras) per shard folder: the unit of parallel work and of resuming."""


@dataclass(frozen=True)
class FieldSpec:
    shape: tuple[int, ...]
    dtype: str
    description: str


def field_specs(cfg: DatasetConfig) -> dict[str, FieldSpec]:
    """The per-sample arrays of a shard (each stored as ``<name>.npy`` with a leading S axis)."""
    S, D, M = cfg.input_size_px, cfg.dt_size_px, N_LANDMARKS
    return {
        "image": FieldSpec((S, S, 3), "uint8", "RGB input crop, background 0"),
        "mask": FieldSpec((S, S), "uint8", "foreground mask of the input crop, 0 or 255"),
        "input_crop": FieldSpec((5,), "float64", "input crop [x0, y0, scale_x, scale_y, size]: "
                                "u_crop = (u - x0 + 0.5) * scale - 0.5"),
        "input_K": FieldSpec((3, 3), "float64", "intrinsics of the input crop's camera"),
        "dt": FieldSpec((D, D), "float16", "distance-transform crop of the mask, crop pixels"),
        "dt_crop": FieldSpec((5,), "float64", "DT crop [x0, y0, scale_x, scale_y, size] "
                             "(rig.geometry.distance_crops.CropParams.to_array)"),
        "dt_K": FieldSpec((3, 3), "float64", "intrinsics of the DT crop's camera"),
        "keypoints": FieldSpec((M, 2), "float32", "21 landmarks, full-image pixels, NaN missing"),
        "confidence": FieldSpec((M,), "float32", "keypoint confidences, 0 where missing"),
        "frame": FieldSpec((), "int64", "trigger index"),
        "camera": FieldSpec((), "int64", "camera index in the manifest's camera list"),
    }


# ------------------------------------------------------------------------------ one sample


@dataclass
class Sample:
    """One camera at one frame, ready to store (arrays named like :func:`field_specs`)."""

    arrays: dict[str, np.ndarray]


def make_sample(image: np.ndarray, mask: np.ndarray, uv: np.ndarray, confidence: np.ndarray,
                cam: Camera, cfg: DatasetConfig) -> Sample | str:
    """The sample of one camera and frame, or the reason it is skipped.

    Args:
        image: (H, W, 3) uint8 RGB; mask: (H, W) bool; uv (M, 2), confidence (M,): keypoints in
            full-image pixels; cam: the camera of ``image``.
    """
    if not mask.any():
        return "empty mask"
    ok = (confidence >= cfg.confidence_threshold) & np.all(np.isfinite(uv), axis=-1)
    if ok.sum() < cfg.min_keypoints:
        return "too few keypoints"
    S = cfg.input_size_px
    x0, y0, side = input_box(mask, uv[ok], cfg.input_margin_frac)
    interp = cv2.INTER_AREA if side > S else cv2.INTER_LINEAR
    img = cv2.resize(crop_padded(image, x0, y0, side), (S, S), interpolation=interp)
    m = cv2.resize(crop_padded(mask.astype(np.float32), x0, y0, side), (S, S),
                   interpolation=interp) >= 0.5
    img[~m] = 0
    in_cam = crop_camera(cam, x0, y0, side, S)
    dt, crop = distance_transform_crop(mask, margin_frac=cfg.dt_margin_frac,
                                       size=cfg.dt_size_px, mode=cfg.dt_mode)
    window = crop.window_px[0]
    dt_cam = crop_camera(cam, crop.x0, crop.y0, window, cfg.dt_size_px)
    kp = np.where(ok[:, None], uv, np.nan).astype(np.float32)
    return Sample({
        "image": img, "mask": m.astype(np.uint8) * 255,
        "input_crop": np.array([x0, y0, S / side, S / side, S], np.float64),
        "input_K": in_cam.K, "dt": np.minimum(dt, 65000).astype(np.float16),
        "dt_crop": crop.to_array(), "dt_K": dt_cam.K, "keypoints": kp,
        "confidence": np.where(ok, confidence, 0.0).astype(np.float32)})


# ------------------------------------------------------------------------------ shards


@dataclass
class ShardJob:
    index: int
    frames: list[int]
    source: str
    cameras: list[str]
    rig_cameras: list[Camera]
    masks: str
    keypoints_uv: np.ndarray
    """(F_shard, C, M, 2) keypoints of these frames in ``cameras`` order (NaN: none)."""
    keypoints_confidence: np.ndarray
    keypoints_present: np.ndarray
    """(F_shard,) the keypoints file has the frame."""
    config: DatasetConfig
    out_dir: str


def shard_name(index: int) -> str:
    return f"shard_{index:05d}"


def mask_files(masks: Path, camera: str) -> dict[int, Path]:
    d = masks / camera
    if not d.is_dir():
        return {}
    return {int(p.stem): p for p in d.iterdir()
            if p.suffix.lower() in (".png", ".tif", ".tiff") and p.stem.isdigit()}


def build_shard(job: ShardJob, tick: Callable[[int], None] | None = None) -> dict:
    """Build one shard folder (atomically); returns its summary (also its ``shard.json``)."""
    from rig.formats.frames import open_frames

    cfg = job.config
    specs = field_specs(cfg)
    src = open_frames(job.source, job.cameras)
    masks = Path(job.masks)
    mfiles = [mask_files(masks, c) for c in job.cameras]
    n_max = len(job.frames) * len(job.cameras)
    arrays = {k: np.zeros((n_max,) + s.shape, s.dtype) for k, s in specs.items()}
    skipped: list[list] = []
    n = 0
    try:
        for i, f in enumerate(job.frames):
            for c, name in enumerate(job.cameras):
                reason = None
                if not src.has(name, f):
                    reason = "no image"
                elif f not in mfiles[c]:
                    reason = "no mask"
                elif not job.keypoints_present[i]:
                    reason = "no keypoints"
                if reason is None:
                    cam = job.rig_cameras[c]
                    image = src.read_rgb(name, f)
                    if (image.shape[1], image.shape[0]) != tuple(cam.image_size):
                        raise FileFormatError(Path(job.source) / name,
                                              f"frame {f} is {image.shape[1]}x{image.shape[0]}, "
                                              f"the calibration says {cam.width}x{cam.height}",
                                              camera=name)
                    mask = read_mask(mfiles[c][f], camera=name, size=cam.image_size)
                    res = make_sample(image, mask, job.keypoints_uv[i, c],
                                      job.keypoints_confidence[i, c], cam, cfg)
                    if isinstance(res, str):
                        reason = res
                    else:
                        for k, v in res.arrays.items():
                            arrays[k][n] = v
                        arrays["frame"][n], arrays["camera"][n] = f, c
                        n += 1
                if reason is not None:
                    skipped.append([int(f), name, reason])
            if tick is not None:
                tick(len(job.cameras))
    finally:
        src.close()
    name = shard_name(job.index)
    summary = {"format": SHARD_FORMAT, "name": name, "samples": n,
               "frames": [int(job.frames[0]), int(job.frames[-1])] if job.frames else [],
               "skipped": skipped}
    final = Path(job.out_dir) / "shards" / name
    with atomic_dir(final, overwrite=True) as tmp:
        for k, a in arrays.items():
            np.save(tmp / f"{k}.npy", a[:n])
        (tmp / "shard.json").write_text(json.dumps(summary), encoding="utf-8")
    return summary


def _shard_worker(args) -> dict:
    job, queue = args
    return build_shard(job, (lambda k: queue.put(k)) if queue is not None else None)


# ------------------------------------------------------------------------------ the whole build


@dataclass
class BuildResult:
    out_dir: Path
    samples: int
    skipped: int
    shards: int
    shards_reused: int
    elapsed_s: float
    manifest: dict = field(default_factory=dict)


def check_subject(folder: Path) -> dict:
    """Light check of a subject folder (docs/subject-format.md): its header and files."""
    ypath = folder / "subject.yaml"
    if not ypath.is_file():
        raise FileFormatError(folder, "not a subject folder: no subject.yaml (`studio "
                                      "template` builds one from T-pose photos)")
    d = load_yaml(ypath)
    if not isinstance(d, dict) or d.get("format") != "studio-subject/1":
        raise FileFormatError(ypath, "expected format 'studio-subject/1'", field="format")
    files: dict[str, Any] = d["files"] if isinstance(d.get("files"), dict) else {}
    for key, name in files.items():
        if (problem := name_problem(name)) is not None:  # not a file outside the folder
            raise FileFormatError(ypath, f"expected a file name inside the folder, got "
                                         f"{name!r} ({problem})", field=f"files.{key}")
        if not (folder / name).is_file():
            raise FileFormatError(ypath, f"file {name!r} is missing", field=f"files.{key}")
    return d


def _camera_arrays(cams: list[Camera]) -> dict[str, np.ndarray]:
    return {"names": np.array([c.name for c in cams], dtype=str),
            "image_size": np.array([c.image_size for c in cams], np.int64),
            "K": np.stack([c.K for c in cams]), "dist": np.stack([c.dist14 for c in cams]),
            "R_cam_world": np.stack([c.R_cam_world for c in cams]),
            "t_cam_world": np.stack([c.t_cam_world for c in cams])}


def _plan(out_dir: Path, fingerprint: dict, overwrite: bool) -> None:
    plan = out_dir / "build.json"
    if out_dir.exists() and any(out_dir.iterdir()):
        if not plan.is_file():
            # never delete a folder that is not a dataset build, even with overwrite
            raise ConfigError(f"{out_dir} exists and is not a dataset build; choose another "
                              f"output folder")
        else:
            try:
                old = json.loads(plan.read_text(encoding="utf-8"))
            except json.JSONDecodeError:
                old = None
            if old != fingerprint:
                if not overwrite:
                    raise ConfigError(f"{out_dir} was built from other inputs or settings; pass "
                                      f"--overwrite to rebuild it")
                shutil.rmtree(out_dir)
    (out_dir / "shards").mkdir(parents=True, exist_ok=True)
    if not plan.is_file():
        atomic_write_text(plan, json.dumps(fingerprint, indent=1))
    # what a killed build left half-written: shard folders, the index, the subject's copy
    remove_temporaries(out_dir, recursive=True)


def _completed(out_dir: Path, name: str) -> dict | None:
    p = out_dir / "shards" / name / "shard.json"
    if not p.is_file():
        return None
    try:
        d = json.loads(p.read_text(encoding="utf-8"))
    except json.JSONDecodeError:
        return None
    return d if d.get("format") == SHARD_FORMAT else None


def build_dataset(source: str | Path, rig: Rig, keypoints: Keypoints, masks: str | Path,
                  subject: str | Path, out_dir: str | Path, config: DatasetConfig | None = None,
                  *, workers: int = 1, overwrite: bool = False, progress: bool = True,
                  provenance: dict | None = None) -> BuildResult:
    """Build (or resume building) the dataset of ``source`` into ``out_dir``.

    Args:
        source: a recorder session or an image folder CAPTURE/<camera>/<frame>.png.
        rig: the calibration; its cameras (those the source has, in rig order) are used.
        keypoints: the (filtered) keypoints; cameras matched by name.
        masks: MASKS/<camera>/<frame:06d>.png, 0 / 255 (``studio key``).
        subject: the subject folder (copied into the dataset).
        workers: shard-building processes.
        overwrite: replace an existing dataset built from other inputs.
        provenance: extra entries for the manifest's ``source`` section (file names, hashes).
    """
    from rig.formats.frames import open_frames

    cfg = config or DatasetConfig()
    t0 = time.perf_counter()
    source, masks, subject, out_dir = Path(source), Path(masks), Path(subject), Path(out_dir)
    if not masks.is_dir():
        raise FileFormatError(masks, "masks folder not found (expected MASKS/<camera>/"
                                     "<frame:06d>.png from `studio key`)")
    header = check_subject(subject)
    src = open_frames(source)
    try:
        cameras = [c for c in rig.names if c in src.cameras]
        if not cameras:
            raise ConfigError(f"no camera of the calibration ({', '.join(rig.names)}) is in "
                              f"{source} (cameras: {', '.join(src.cameras)})")
        frames = [int(f) for f in src.frames()]
    finally:
        src.close()
    for c in cameras:
        rig[c].require_opencv("the dataset's crop cameras")
    missing_masks = [c for c in cameras if not (masks / c).is_dir()]
    if len(missing_masks) == len(cameras):
        raise FileFormatError(masks, f"no mask folder for any camera (expected "
                                     f"{masks}/<camera>/, cameras: {', '.join(cameras)})")
    kp_cams = [c for c in cameras if c in keypoints.cameras]
    if not kp_cams:
        raise ConfigError(f"the keypoints have none of the cameras {', '.join(cameras)}")
    C = len(cameras)
    kuv = np.full((len(frames), C, N_LANDMARKS, 2), np.nan)
    kconf = np.zeros((len(frames), C, N_LANDMARKS))
    present = np.zeros(len(frames), bool)
    rows = [keypoints.frame_index(f) for f in frames]
    for i, r in enumerate(rows):
        if r is None:
            continue
        present[i] = True
        for j, name in enumerate(cameras):
            if name in keypoints.cameras:
                k = keypoints.cameras.index(name)
                kuv[i, j], kconf[i, j] = keypoints.uv[r, k], keypoints.confidence[r, k]
    kp_hash = hashlib.sha256(np.ascontiguousarray(kuv).tobytes()
                             + np.ascontiguousarray(kconf).tobytes()).hexdigest()
    fingerprint = {"format": DATASET_FORMAT, "config": asdict(cfg), "source": str(source.resolve()),
                   "masks": str(masks.resolve()), "cameras": cameras, "frames": frames,
                   "keypoints_sha256": kp_hash,
                   "calibration": [[c.name, c.K.tolist(), c.dist.tolist(),
                                    c.R_cam_world.tolist(), c.t_cam_world.tolist()]
                                   for c in (rig[n] for n in cameras)]}
    _plan(out_dir, fingerprint, overwrite)
    fps = cfg.frames_per_shard
    jobs = [ShardJob(k, frames[a:a + fps], str(source), cameras, [rig[n] for n in cameras],
                     str(masks), kuv[a:a + fps], kconf[a:a + fps], present[a:a + fps], cfg,
                     str(out_dir))
            for k, a in enumerate(range(0, len(frames), fps))]
    summaries: dict[int, dict] = {}
    for job in jobs:
        done = _completed(out_dir, shard_name(job.index))
        if done is not None:
            summaries[job.index] = done
    todo = [j for j in jobs if j.index not in summaries]
    reused = len(summaries)
    _run_jobs(todo, summaries, workers, progress, C)
    manifest = _finish(out_dir, rig, cameras, jobs, summaries, cfg, header, subject,
                       {"path": str(Path(source).resolve()), **(provenance or {})}, frames)
    return BuildResult(out_dir, manifest["counts"]["samples"], manifest["counts"]["skipped"],
                       len(jobs), reused, time.perf_counter() - t0, manifest)


def _run_jobs(todo: list[ShardJob], summaries: dict[int, dict], workers: int, progress: bool,
              n_cameras: int) -> None:
    import multiprocessing as mp
    import queue as queue_mod

    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    total = sum(len(j.frames) for j in todo) * n_cameras
    with Progress("[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), TimeRemainingColumn(), disable=not progress,
                  transient=True) as bar:
        task = bar.add_task(f"dataset: {len(todo)} shards", total=total)
        if workers <= 1 or len(todo) <= 1:
            for job in todo:
                summaries[job.index] = build_shard(job, lambda k: bar.advance(task, k))
            return
        ctx = mp.get_context("spawn")
        # the workers write the shards: they die with this process (rig.workers), so none
        # renames a shard into the folder after a kill, while a rerun writes it
        with manager(ctx) as mgr, process_pool(min(workers, len(todo)), ctx) as pool:
            ticks = mgr.Queue()
            pending = {pool.submit(_shard_worker, (job, ticks)): job.index for job in todo}
            while pending:
                try:
                    bar.advance(task, ticks.get(timeout=0.2))
                except queue_mod.Empty:
                    pass
                for fut in [f for f in pending if f.done()]:
                    summaries[pending.pop(fut)] = fut.result()  # re-raises a worker's error


def _finish(out_dir: Path, rig: Rig, cameras: list[str], jobs: list[ShardJob],
            summaries: dict[int, dict], cfg: DatasetConfig, header: dict, subject: Path,
            source: dict, frames: list[int]) -> dict:
    from rig.formats.studio import write_calibration

    index_parts, shards, skipped = [], [], []
    for job in jobs:
        s = summaries[job.index]
        name = shard_name(job.index)
        if s["samples"]:
            d = out_dir / "shards" / name
            f = read_npy(d / "frame.npy", ArraySpec((None,), kind="iu"), name="frame")
            c = read_npy(d / "camera.npy", ArraySpec(f.shape, kind="iu"), name="camera")
            index_parts.append(np.stack([f, c, np.full_like(f, job.index),
                                         np.arange(len(f), dtype=np.int64)], axis=1))
        shards.append({"name": name, "frames": s["frames"], "samples": s["samples"]})
        skipped.extend(s["skipped"])
    index = (np.concatenate(index_parts) if index_parts else np.zeros((0, 4), np.int64))
    with atomic_path(out_dir / "index.npy") as tmp:
        np.save(tmp, index.astype(np.int64))
    cams = [rig[n] for n in cameras]
    with atomic_path(out_dir / "cameras.npz") as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **_camera_arrays(cams))  # type: ignore[arg-type]  # the stub: allow_pickle
    write_calibration(rig.subset(cameras), out_dir / "calibration.yaml")
    if not (out_dir / "subject").is_dir():
        with atomic_dir(out_dir / "subject") as tmp:
            shutil.copytree(subject, tmp, dirs_exist_ok=True)
    specs = field_specs(cfg)
    manifest = {
        "format": DATASET_FORMAT,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "source": source,
        "subject": {"folder": "subject", "name": header.get("name"),
                    "sha256": sha256_file(subject / "subject.yaml")},
        "calibration": "calibration.yaml",
        "cameras": cameras,
        "landmarks": list(LANDMARK_NAMES),
        "counts": {"frames": len(frames), "cameras": len(cameras), "samples": int(len(index)),
                   "skipped": len(skipped), "shards": len(jobs)},
        "config": asdict(cfg),
        "fields": {k: {"shape": list(s.shape), "dtype": s.dtype, "description": s.description}
                   for k, s in specs.items()},
        "index": {"file": "index.npy", "columns": ["frame", "camera", "shard", "row"]},
        "shards": shards,
        "skipped": [[int(f), c, r] for f, c, r in skipped],
    }
    atomic_write_text(out_dir / "dataset.yaml", dump_yaml(manifest))
    return manifest

