"""Tracking a training set (``studio-dataset/1``) with the MVBL and writing the result
(``studio-track/1``, docs/tracking.md), resumable.

Result folder::

    RESULT/track.yaml     manifest: format, inputs (dataset, subject, sha256), config, counts,
                          per-frame residual summary, metrics summary when a truth was given
    RESULT/track.npz      frames (F,), theta (F, D), root_rotation (F, 3), root_translation (F, 3),
                          joints (F, J, 3), landmarks (F, M, 3), vertices (F, N, 3) float32,
                          [node_rotations (F, K, 3), node_translations (F, K, 3) with deform],
                          keypoint_rms_px (F,), silhouette_rms_dt_px (F,), seconds (F,),
                          silhouette_iou (F, C) against the stored masks (NaN: no sample)
    RESULT/metrics.json   with a truth: GLE, MPJPE, 3DPCK, AUC, vertex error (paper Sec. 5)

The names of the motion arrays are those of the simulator's ``ground_truth/motion.npz``.
While tracking, ``RESULT/.partial.npz`` (rewritten atomically every ``checkpoint_every``
frames) and ``RESULT/.partial.json`` (the settings) hold the frames done; running the same
command again continues after the last of them. They are removed after ``track.yaml`` is
written, the settings record last; a run killed in between left a complete result, and the
same command run again only removes them.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from deepcap.character.subject import load_character
from deepcap.data.loader import DatasetReader, crop_affine_of, frame_views
from deepcap.evaluate.metrics import mask_iou, pose_metrics, vertex_error_mm
from deepcap.track.mvbl import FrameObservation, FramePose, MultiViewTracker, TrackConfig
from rig.errors import ConfigError, FileFormatError
from rig.fileio import atomic_path, atomic_write_text, remove_temporaries, sha256_file
from rig.formats.arrays import ArraySpec, read_npz
from rig.formats.yamlio import dump_yaml
from rig.geometry.torch_ops import CameraTensors

TRACK_FORMAT = "studio-track/1"


@dataclass
class TrackJob:
    """What to track and where to write it."""

    dataset: Path
    output: Path
    subject: Path | None = None
    """Subject folder; default the dataset's copy (DATASET/subject)."""
    truth: Path | None = None
    """A ``motion.npz`` of true poses (the simulator's ground_truth/motion.npz) for metrics;
    without it there are none (the truth is never looked up)."""
    frames: tuple[int | None, int | None] = (None, None)
    """Trigger-index range [first, stop) to track; None: from the start / to the end."""
    device: str = "cpu"
    dtype: torch.dtype = torch.float32
    checkpoint_every: int = 10
    """Frames between checkpoints of the partial result."""
    overwrite: bool = False


def cameras_from_dataset(reader: DatasetReader, dtype: torch.dtype, device: str
                         ) -> CameraTensors:
    """The dataset's full cameras (rig order) as CameraTensors."""
    c = reader.cameras()

    def f(x):
        return torch.as_tensor(np.asarray(x, np.float64), dtype=dtype, device=device)

    return CameraTensors(f(c["K"]), f(c["dist"]), f(c["R_cam_world"]), f(c["t_cam_world"]),
                         torch.as_tensor(np.asarray(c["image_size"], np.int64), device=device))


def open_training_set(dataset: Path, subject: Path | None) -> tuple[DatasetReader, Path]:
    """The reader of the training set ``dataset`` and its subject folder (``subject``, else the
    set's copy ``DATASET/subject``), for ``studio track`` and ``studio train``; a
    :class:`ConfigError` naming the folder that is missing or is not one, with the fix."""
    if not dataset.is_dir():
        raise ConfigError(f"{dataset}: not a training set: the folder does not exist (expected "
                          f"a folder written by `studio dataset`, docs/dataset-format.md)")
    if not (dataset / "dataset.yaml").is_file():
        raise ConfigError(f"{dataset} is not a training set (no dataset.yaml); for a recording, "
                          f"build one with `studio dataset {dataset} -o DATASET ...` "
                          f"(docs/dataset-format.md)")
    reader = DatasetReader(dataset)
    folder = subject or dataset / "subject"
    if not (folder / "subject.yaml").is_file():
        raise ConfigError(f"subject folder {folder} not found (no subject.yaml); pass --subject "
                          f"SUBJECT")
    return reader, folder


def observation(reader: DatasetReader, row: int, cameras: np.ndarray | None = None
                ) -> FrameObservation:
    """The tracker's evidence of frame row ``row`` of ``reader.frames`` (only the cameras of
    the (C,) bool mask ``cameras`` if given)."""
    v = frame_views(reader, row, cameras=cameras)
    return FrameObservation(int(reader.frames[row]), v["keypoints"], v["confidence"], v["dt"],
                            v["dt_scale"], v["dt_offset"])


@torch.no_grad()
def silhouette_iou(tracker: MultiViewTracker, pose: FramePose, reader: DatasetReader,
                   row: int) -> np.ndarray:
    """IoU (C,) of the tracked mesh's silhouette and the stored mask in every camera's input
    crop of frame row ``row`` (NaN where the camera has no sample): the paper's AMVIoU is
    their mean (Sec. 5; the tracker has no input view)."""
    from deepcap.layers.visibility import coverage_mask
    from deepcap.losses.silhouette import project_to_dt

    C = len(reader.camera_names)
    out = np.full(C, np.nan)
    A = None if pose.A is None else pose.A[None]
    T = None if pose.T is None else pose.T[None]
    V = tracker.model.pose_world(pose.theta[None], pose.alpha[None], pose.t[None], A, T).vertices
    cams = np.flatnonzero(reader.table[row] >= 0)
    if len(cams) == 0:
        return out
    samples = [reader.read(int(reader.table[row, c]), ("mask", "input_crop")) for c in cams]
    size = samples[0]["mask"].shape[0]
    sc, of = crop_affine_of(np.stack([s["input_crop"] for s in samples]))  # (V, 2) each
    scale = torch.zeros(1, C, 2, dtype=V.dtype, device=V.device)
    offset = torch.zeros_like(scale)
    idx = torch.as_tensor(cams, device=V.device)
    scale[0, idx] = torch.as_tensor(sc, dtype=V.dtype, device=V.device)
    offset[0, idx] = torch.as_tensor(of, dtype=V.dtype, device=V.device)
    uv = project_to_dt(V, tracker.cams, scale, offset)[0, idx]  # (V, N, 2)
    cover = coverage_mask(uv, tracker.character.faces, (size, size), method=tracker.cfg.raster,
                          front_only=tracker.front_only).cpu().numpy()
    out[cams] = mask_iou(cover, np.stack([s["mask"] > 127 for s in samples]))
    return out


def _sha256(path: Path) -> str:
    return sha256_file(path) if path.is_file() else ""


def _settings(job: TrackJob, cfg: TrackConfig, subject: Path) -> dict:
    return {"format": TRACK_FORMAT, "dataset": str(job.dataset.resolve()),
            "dataset_sha256": _sha256(job.dataset / "index.npy"),
            "subject": str(subject.resolve()), "subject_sha256": _sha256(subject / "subject.yaml"),
            "frames": list(job.frames), "dtype": str(job.dtype).replace("torch.", ""),
            "config": dataclasses.asdict(cfg)}


def _given(x: torch.Tensor | None) -> torch.Tensor:
    """``x``, which a deformation run sets on every frame (the first frame's says it is one)."""
    if x is None:
        raise ConfigError("a tracked frame has no deformation where the others have one")
    return x


def _pose_arrays(poses: list[FramePose]) -> dict[str, np.ndarray]:
    out = {"frames": np.array([p.frame for p in poses], np.int64),
           "theta": np.stack([p.theta.cpu().double().numpy() for p in poses]),
           "root_rotation": np.stack([p.alpha.cpu().double().numpy() for p in poses]),
           "root_translation": np.stack([p.t.cpu().double().numpy() for p in poses])}
    if poses and poses[0].A is not None:
        out["node_rotations"] = np.stack([_given(p.A).cpu().double().numpy() for p in poses])
        out["node_translations"] = np.stack([_given(p.T).cpu().double().numpy() for p in poses])
    for key in ("keypoint_rms_px", "silhouette_rms_dt_px", "seconds"):
        out[key] = np.array([p.stats.get(key, np.nan) for p in poses], np.float64)
    return out


def _read_checkpoint(path: Path) -> dict[str, np.ndarray]:
    """The arrays of ``.partial.npz`` (:func:`_pose_arrays`), every one with a row per frame."""
    a = read_npz(path, ("frames", "theta", "root_rotation", "root_translation",
                        "keypoint_rms_px", "silhouette_rms_dt_px", "seconds"),
                 ("node_rotations", "node_translations"),
                 expected="the checkpoint of an interrupted `studio track`; delete it to start "
                          "again")
    lengths = {k: len(v) if v.ndim else -1 for k, v in a.items()}
    if len(set(lengths.values())) != 1 or ("node_rotations" in a) != ("node_translations" in a):
        raise FileFormatError(path, f"arrays of different lengths {lengths}; delete it to start "
                                    f"again")
    return a


def _poses_from_arrays(a: dict, dtype: torch.dtype, device: str) -> list[FramePose]:
    def t(x):
        return torch.as_tensor(x, dtype=dtype, device=device)

    poses = []
    for i, f in enumerate(a["frames"]):
        A = t(a["node_rotations"][i]) if "node_rotations" in a else None
        T = t(a["node_translations"][i]) if "node_translations" in a else None
        poses.append(FramePose(int(f), t(a["theta"][i]), t(a["root_rotation"][i]),
                               t(a["root_translation"][i]), A, T,
                               stats={k: float(a[k][i]) for k in
                                      ("keypoint_rms_px", "silhouette_rms_dt_px", "seconds")}))
    return poses


@torch.no_grad()
def _geometry(tracker: MultiViewTracker, poses: list[FramePose], batch: int = 16
              ) -> dict[str, np.ndarray]:
    """World joints (F, J, 3), landmarks (F, M, 3) and vertices (F, N, 3) of the poses."""
    joints, landmarks, vertices = [], [], []
    m = tracker.model
    for s in range(0, len(poses), batch):
        ps = poses[s:s + batch]
        th = torch.stack([p.theta for p in ps])
        al = torch.stack([p.alpha for p in ps])
        t = torch.stack([p.t for p in ps])
        A = torch.stack([_given(p.A) for p in ps]) if ps[0].A is not None else None
        T = torch.stack([_given(p.T) for p in ps]) if ps[0].T is not None else None
        out = m.pose_world(th, al, t, A, T)
        joints.append((out.joint_transforms[..., :3, 3] + t[:, None]).cpu().double().numpy())
        landmarks.append(out.landmarks.cpu().double().numpy())
        vertices.append(out.vertices.cpu().float().numpy())
    return {"joints": np.concatenate(joints), "landmarks": np.concatenate(landmarks),
            "vertices": np.concatenate(vertices)}


def evaluate_against_truth(arrays: dict, truth: Path, joint_names) -> dict:
    """Metrics of tracked ``arrays`` against a ``motion.npz`` on the frames both have."""
    gt = read_npz(truth, {"frames": ArraySpec((None,), kind="iu"),
                          "joints": ArraySpec((None, None, 3), kind="f")},
                  {"vertices": ArraySpec((None, None, 3), kind="f")},
                  expected="a motion.npz with frames (F,) and joints (F, J, 3)")
    gt_vertices = gt.get("vertices")
    if len(gt["joints"]) != len(gt["frames"]) or (gt_vertices is not None
                                                  and len(gt_vertices) != len(gt["frames"])):
        raise FileFormatError(truth, f"{len(gt['frames'])} frames but joints (or vertices) for "
                                     f"{len(gt['joints'])}", field="joints")
    pos = {int(f): i for i, f in enumerate(gt["frames"])}
    rows = [i for i, f in enumerate(arrays["frames"]) if int(f) in pos]
    if not rows:
        raise FileFormatError(truth, "shares no frame with the tracked result")
    gi = [pos[int(arrays["frames"][i])] for i in rows]
    if gt["joints"].shape[1:] != arrays["joints"].shape[1:]:
        raise FileFormatError(truth, f"joints {gt['joints'].shape[1:]} per frame, the subject "
                                     f"has {arrays['joints'].shape[1:]}", field="joints")
    m = pose_metrics(arrays["joints"][rows], gt["joints"][gi], joint_names)
    out = {k: v for k, v in m.items() if not isinstance(v, np.ndarray)}
    out["per_frame"] = {"frames": [int(arrays["frames"][i]) for i in rows],
                        "gle_mm": m["gle_mm"].round(3).tolist(),
                        "mpjpe_mm": m["mpjpe_mm"].round(3).tolist()}
    if gt_vertices is not None and gt_vertices.shape[1:] == arrays["vertices"].shape[1:]:
        ve = vertex_error_mm(arrays["vertices"][rows].astype(np.float64),
                             gt_vertices[gi].astype(np.float64))
        out["vertex_error_mm"] = float(ve.mean())
        out["per_frame"]["vertex_error_mm"] = ve.round(3).tolist()
    out["truth"] = str(truth)
    return out


def _finish_leftovers(out: Path, settings: dict) -> dict:
    """``track.yaml`` is there and so is ``.partial.json``: a run killed after writing its
    result (the last file) and before removing its partial files. With the same settings the
    result is that run's, complete: the leftovers are removed and its manifest returned (what
    an uninterrupted run leaves). Other settings: the result is someone else's, refused."""
    from rig.formats.yamlio import load_yaml

    try:
        same = json.loads((out / ".partial.json").read_text()) == settings
    except (OSError, ValueError):
        same = False
    if not same:
        raise ConfigError(f"{out} already holds a tracking result; pass --force to replace it")
    manifest = load_yaml(out / "track.yaml")
    if not isinstance(manifest, dict) or manifest.get("format") != TRACK_FORMAT:
        raise FileFormatError(out / "track.yaml", f"expected a {TRACK_FORMAT} manifest "
                                                  f"(docs/tracking.md); pass --force to replace it")
    remove_temporaries(out)
    (out / ".partial.npz").unlink(missing_ok=True)
    (out / ".partial.json").unlink(missing_ok=True)  # last: a kill before it comes back here
    return manifest


def run_tracking(job: TrackJob, cfg: TrackConfig | None = None,
                 progress: Callable[[int, int, FramePose | None], None] | None = None) -> dict:
    """Track ``job.dataset`` and write the result folder; returns the manifest.

    ``progress(done, total, pose)`` is called once before the first frame (pose None) and after
    every frame.
    """
    cfg = cfg or TrackConfig()
    out = job.output
    partial, partial_json = out / ".partial.npz", out / ".partial.json"
    finished = (out / "track.yaml").is_file() and not job.overwrite
    if finished and not partial_json.is_file():
        raise ConfigError(f"{out} already holds a tracking result; pass --force to replace it")
    reader, subject = open_training_set(job.dataset, job.subject)
    character = load_character(subject, dtype=job.dtype, device=job.device)
    cams = cameras_from_dataset(reader, job.dtype, job.device)
    tracker = MultiViewTracker(character, cams, cfg)
    rows = _frame_rows(reader, job)
    settings = _settings(job, cfg, subject)
    if finished:
        return _finish_leftovers(out, settings)
    out.mkdir(parents=True, exist_ok=True)
    remove_temporaries(out)  # a killed run's half-written checkpoint
    done = _partial_poses(job, settings)
    atomic_write_text(partial_json, json.dumps(settings, sort_keys=True))
    todo = rows[len(done):]
    if progress:
        progress(len(done), len(rows), None)

    def checkpoint() -> None:
        with atomic_path(partial) as tmp:
            with open(tmp, "wb") as fh:
                np.savez(fh, **_pose_arrays(done))  # type: ignore[arg-type]  # the stub: allow_pickle

    obs = (observation(reader, r) for r in todo)
    for pose in tracker.track(obs, start=done[-2:]):
        done.append(pose)
        if len(done) % job.checkpoint_every == 0:
            checkpoint()
        if progress:
            progress(len(done), len(rows), pose)
    arrays = {**_pose_arrays(done), **_geometry(tracker, done)}
    row_of = {int(f): i for i, f in enumerate(reader.frames)}
    arrays["silhouette_iou"] = np.stack([silhouette_iou(tracker, p, reader, row_of[p.frame])
                                         for p in done])  # (F, C)
    truth = job.truth  # scoring only where asked for: the session's truth is never looked up
    metrics = (evaluate_against_truth(arrays, truth, character.skeleton.joint_names)
               if truth is not None else None)
    with atomic_path(out / "track.npz") as tmp:
        with open(tmp, "wb") as fh:
            np.savez(fh, **arrays)  # type: ignore[arg-type]  # the stub: allow_pickle
    if metrics is not None:
        atomic_write_text(out / "metrics.json", json.dumps(metrics, indent=1) + "\n")
    manifest = _manifest(job, settings, reader, character, arrays, metrics)
    atomic_write_text(out / "track.yaml", dump_yaml(manifest))
    # the settings record goes last: while it is there, a rerun finishes this (_finish_leftovers)
    partial.unlink(missing_ok=True)
    partial_json.unlink(missing_ok=True)
    return manifest


def _frame_rows(reader: DatasetReader, job: TrackJob) -> list[int]:
    """The rows of ``reader.frames`` in ``job.frames`` ([first, stop)); a :class:`ConfigError`
    where there is none."""
    lo, hi = job.frames
    rows = [i for i, f in enumerate(reader.frames)
            if (lo is None or f >= lo) and (hi is None or f < hi)]
    if not rows:
        raise ConfigError(f"{job.dataset}: no frame in the range {lo}:{hi} (the dataset has "
                          f"frames {int(reader.frames[0])}..{int(reader.frames[-1])})")
    return rows


def _partial_poses(job: TrackJob, settings: dict) -> list[FramePose]:
    """The frames a killed run with the same ``settings`` tracked (``.partial.npz``); none
    where there is no such run (other settings, or an unreadable record of them: start
    again, the checkpoint is replaced)."""
    partial, partial_json = job.output / ".partial.npz", job.output / ".partial.json"
    if not (partial.is_file() and partial_json.is_file()):
        return []
    try:
        same = json.loads(partial_json.read_text()) == settings
    except (OSError, ValueError):
        same = False
    return _poses_from_arrays(_read_checkpoint(partial), job.dtype, job.device) if same else []


def _manifest(job: TrackJob, settings: dict, reader: DatasetReader, character,
              arrays: dict[str, np.ndarray], metrics: dict | None) -> dict:
    """``track.yaml``: the inputs, the counts, the residual summary and the metrics."""
    kp, sil = arrays["keypoint_rms_px"], arrays["silhouette_rms_dt_px"]
    frames = arrays["frames"]
    return {
        "format": TRACK_FORMAT, "method": "mvbl",
        "dataset": settings["dataset"], "dataset_sha256": settings["dataset_sha256"],
        "subject": settings["subject"], "subject_sha256": settings["subject_sha256"],
        "cameras": list(reader.camera_names), "joints": list(character.skeleton.joint_names),
        "landmarks": list(character.skeleton.landmark_names),
        "counts": {"frames": len(frames), "vertices": character.n_vertices,
                   "nodes": character.n_nodes},
        "frames": [int(frames[0]), int(frames[-1])],
        "config": settings["config"], "dtype": settings["dtype"], "device": job.device,
        "residuals": {"keypoint_rms_px_median": float(np.nanmedian(kp)),
                      "keypoint_rms_px_max": float(np.nanmax(kp)),
                      "silhouette_rms_dt_px_median": float(np.nanmedian(sil)) if np.isfinite(
                          sil).any() else None,
                      "seconds_per_frame": float(np.nanmean(arrays["seconds"])),
                      "AMVIoU": float(np.nanmean(arrays["silhouette_iou"]))},
        "metrics": None if metrics is None else {
            k: metrics[k] for k in ("GLE_mm", "MPJPE_mm", "MPJPE_root_mm", "3DPCK", "AUC",
                                    "vertex_error_mm") if k in metrics},
        "truth": None if job.truth is None else str(job.truth),
    }
