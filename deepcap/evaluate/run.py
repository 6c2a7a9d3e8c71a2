"""``studio eval``: the paper's metrics of results against a truth (Sec. 5), in the paper's
table layout (docs/evaluation.md).

Results: ``studio infer`` folders (``studio-result/1``) and ``studio track`` folders
(``studio-track/1``, the multi-view baseline). Truth: a ``motion.npz`` (frames, joints and
optionally vertices: pose metrics), or a folder holding one with ``masks/<camera>/<frame>.png``
and ``calibration.yaml`` beside it (the simulator's ``ground_truth/``): then the silhouette
metrics too.

- Pose (Tab. 1): GLE (root position error, mm), 3DPCK at 150 mm after root alignment, AUC over
  0..150 mm, MPJPE after Procrustes, on the 14 standard joints, every ``pose_every``-th common
  frame (paper: every 10th), after rescaling the predicted bones to the true lengths as the
  paper does (``deepcap/evaluate/bones.py``; ``rescale=False`` scores the raw joints).
- Surface (Tab. 2): AMVIoU (all views), RVIoU (all but the input view), SVIoU (the input view),
  every ``iou_every``-th common frame (paper: every 100th), with the true translation applied
  (the mesh moved so that its root sits on the true root), in %, against the truth's masks.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch

from deepcap.evaluate.bones import rescale_bones
from deepcap.evaluate.metrics import pose_metrics
from rig.errors import ConfigError, FileFormatError
from rig.formats.arrays import read_npz
from rig.formats.yamlio import load_yaml


@dataclass
class Prediction:
    label: str
    frames: np.ndarray
    joints: np.ndarray
    """(F, J, 3) world joints."""
    vertices: np.ndarray
    """(F, N, 3) world vertices."""
    faces: np.ndarray
    joint_names: list[str]
    camera: str | None
    """The input camera (None for a multi-view result)."""
    kind: str
    calibrated: bool = True
    """False for a result inferred with a guessed camera (``--fov``)."""


def read_prediction(folder: Path, label: str | None = None) -> Prediction:
    """A ``studio infer`` or ``studio track`` result folder."""
    if (folder / "result.yaml").is_file():
        m = load_yaml(folder / "result.yaml")
        a = read_npz(folder / "result.npz", ("frames", "joints", "vertices", "faces"))
        return Prediction(label or folder.name, a["frames"], a["joints"], a["vertices"],
                          a["faces"], list(m["joints"]), m["camera"]["name"], m["networks"],
                          bool(m["camera"].get("calibrated", True)))
    if (folder / "track.yaml").is_file():
        m = load_yaml(folder / "track.yaml")
        a = read_npz(folder / "track.npz", ("frames", "joints", "vertices"))
        from deepcap.character.subject import load_character

        faces = load_character(Path(m["subject"])).faces.numpy()
        return Prediction(label or folder.name, a["frames"], a["joints"], a["vertices"], faces,
                          list(m["joints"]), None, "mvbl")
    raise ConfigError(f"{folder}: not a result (expected result.yaml from `studio infer` or "
                      f"track.yaml from `studio track`)")


@dataclass
class Truth:
    frames: np.ndarray
    joints: np.ndarray
    vertices: np.ndarray | None
    masks: Path | None
    calibration: Path | None


def read_truth(path: Path) -> Truth:
    """``motion.npz``, or a folder with it (and masks/, calibration.yaml)."""
    motion = path / "motion.npz" if path.is_dir() else path
    if not motion.is_file():
        raise ConfigError(f"--truth {path}: expected a motion.npz or a folder holding one (the "
                          f"simulator's SESSION/ground_truth)")
    a = read_npz(motion, ("frames", "joints"), ("vertices",), expected="true poses")
    base = motion.parent
    masks = base / "masks" if (base / "masks").is_dir() else None
    cal = base / "calibration.yaml" if (base / "calibration.yaml").is_file() else None
    return Truth(a["frames"], a["joints"], a.get("vertices"), masks, cal)


def _common(pred: Prediction, truth: Truth, every: int) -> tuple[list[int], list[int]]:
    pos = {int(f): i for i, f in enumerate(truth.frames)}
    rows = [i for i, f in enumerate(pred.frames) if int(f) in pos]
    rows = rows[::max(1, every)]
    return rows, [pos[int(pred.frames[i])] for i in rows]


def silhouette_metrics(pred: Prediction, truth: Truth, rows: list[int], trows: list[int],
                       device: str = "cpu") -> dict:
    """AMVIoU, RVIoU, SVIoU (%) at the given frames, true translation applied."""
    from deepcap.layers.visibility import coverage_mask
    from rig.formats.frames import ImageFolderSource
    from rig.formats.studio import read_calibration
    from rig.geometry.torch_ops import cameras_to_tensors, project_points

    assert truth.masks is not None and truth.calibration is not None  # evaluate() checks
    rig = read_calibration(truth.calibration)
    masks = ImageFolderSource(truth.masks)
    names = [c for c in rig.names if c in masks.cameras]
    if not names:
        raise FileFormatError(truth.masks, "no mask folder of a calibrated camera")
    cams = cameras_to_tensors([rig[c] for c in names], dtype=torch.float64, device=device)
    faces = torch.as_tensor(pred.faces, device=device)
    ious = np.full((len(rows), len(names)), np.nan)
    for k, (i, j) in enumerate(zip(rows, trows)):
        V = pred.vertices[i].astype(np.float64) - pred.joints[i, 0] + truth.joints[j, 0]
        uv = project_points(torch.as_tensor(V, device=device)[None], cams)  # (C, N, 2)
        f = int(truth.frames[j])
        for c, name in enumerate(names):
            if not masks.has(name, f):
                continue
            gt = masks.read_rgb(name, f)[..., 0] > 127
            h, w = gt.shape
            cover = coverage_mask(uv[c], faces, (w, h)).cpu().numpy()
            union = np.logical_or(cover, gt).sum()
            ious[k, c] = np.logical_and(cover, gt).sum() / union if union else 1.0
    out = {"AMVIoU": float(np.nanmean(ious) * 100), "frames_iou": len(rows)}
    if pred.camera in names:
        ci = names.index(pred.camera)
        out["SVIoU"] = float(np.nanmean(ious[:, ci]) * 100)
        others = np.delete(ious, ci, axis=1)
        out["RVIoU"] = float(np.nanmean(others) * 100) if others.size else float("nan")
    return out


def evaluate(pred: Prediction, truth: Truth, pose_every: int = 10, iou_every: int = 100,
             device: str = "cpu", rescale: bool = True) -> dict:
    """The metrics of one prediction (module docstring)."""
    rows, trows = _common(pred, truth, pose_every)
    if not rows:
        raise ConfigError(f"{pred.label}: shares no frame with the truth")
    if truth.joints.shape[1:] != pred.joints.shape[1:]:
        raise ConfigError(f"{pred.label}: {pred.joints.shape[1]} joints per frame, the truth "
                          f"has {truth.joints.shape[1]}")
    joints = pred.joints[rows]
    if rescale:  # the paper's protocol (Sec. 5); GLE is unchanged
        joints = rescale_bones(joints, truth.joints[trows], pred.joint_names)
    m = pose_metrics(joints, truth.joints[trows], pred.joint_names)
    out = {"label": pred.label, "kind": pred.kind, "frames_pose": len(rows),
           "bones_rescaled": bool(rescale),
           **{k: m[k] for k in ("GLE_mm", "3DPCK", "AUC", "MPJPE_mm")}}
    if truth.vertices is not None and truth.vertices.shape[1:] == pred.vertices.shape[1:]:
        from deepcap.evaluate.metrics import vertex_error_mm

        out["vertex_error_mm"] = float(vertex_error_mm(pred.vertices[rows].astype(np.float64),
                                                       truth.vertices[trows]).mean())
    if truth.masks is not None and truth.calibration is not None:
        r2, t2 = _common(pred, truth, iou_every)
        out.update(silhouette_metrics(pred, truth, r2, t2, device))
    return out


def tables_markdown(rows: list[dict]) -> str:
    """The paper's Tab. 1 (pose) and Tab. 2 (IoU) layout for the evaluated results."""

    def f(v, digits=1) -> str:
        return "-" if v is None or (isinstance(v, float) and not np.isfinite(v)) else \
            f"{v:.{digits}f}"

    lines = ["| Method | GLE (mm) | 3DPCK (%) | AUC (%) | MPJPE (mm) |", "|---|---|---|---|---|"]
    for r in rows:
        lines.append(f"| {r['label']} | {f(r.get('GLE_mm'))} | {f(r.get('3DPCK'))} | "
                     f"{f(r.get('AUC'))} | {f(r.get('MPJPE_mm'))} |")
    if any("AMVIoU" in r for r in rows):
        lines += ["", "| Method | AMVIoU (%) | RVIoU (%) | SVIoU (%) |", "|---|---|---|---|"]
        for r in rows:
            if "AMVIoU" in r:
                lines.append(f"| {r['label']} | {f(r.get('AMVIoU'))} | {f(r.get('RVIoU'))} | "
                             f"{f(r.get('SVIoU'))} |")
    return "\n".join(lines) + "\n"
