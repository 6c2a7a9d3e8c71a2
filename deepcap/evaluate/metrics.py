"""The paper's skeletal-pose and surface metrics (DeepCap Sec. 5, Tabs. 1 and 2), in numpy.

Pose metrics on the 14 commonly used joints (VNect's set, :data:`EVAL_JOINTS`), per frame:

- GLE, global localisation error: the distance between the estimated and the true root joint
  (the pelvis, joint 0), mm.
- 3DPCK: the percentage of joints within ``threshold_mm`` (150) of the truth after both poses are
  translated to put their roots at the origin ("root aligned"); AUC: the mean 3DPCK over
  thresholds 0, 5, ..., 150 mm, in %.
- MPJPE: the mean joint error after a Procrustes alignment (rotation, translation and scale) of
  the estimate onto the truth, mm; also reported without the alignment ("raw") and root-aligned.

Surface: the mean per-vertex distance to the true surface with known correspondence (the
simulated template is the tracked mesh), mm, and per-view silhouette IoU helpers (AMVIoU, RVIoU,
SVIoU are their means over all views, the views except the input, the input view).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from rig.errors import ShapeError, check_shape
from rig.geometry.alignment import align_points

EVAL_JOINTS: tuple[str, ...] = (
    "head", "neck", "r_shoulder", "r_elbow", "r_wrist", "l_shoulder", "l_elbow", "l_wrist",
    "r_hip", "r_knee", "r_ankle", "l_hip", "l_knee", "l_ankle")
"""The 14 joints of the pose metrics (studio skeleton names, docs/skeleton.md)."""
PCK_THRESHOLD_MM = 150.0
"""The 3DPCK threshold of the paper."""
AUC_THRESHOLDS_MM = np.arange(0.0, 151.0, 5.0)
"""Thresholds of the area under the 3DPCK curve."""


def joint_indices(joint_names: Sequence[str], names: Sequence[str] = EVAL_JOINTS) -> np.ndarray:
    """Indices of ``names`` in ``joint_names``; ShapeError naming the missing ones."""
    missing = [n for n in names if n not in joint_names]
    if missing:
        raise ShapeError(f"the skeleton has no joints {missing} (needed by the pose metrics)")
    return np.array([list(joint_names).index(n) for n in names])


def procrustes_align(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """``pred`` (..., P, 3) similarity-aligned (rotation, translation, scale; no reflection)
    onto ``gt`` (:func:`rig.geometry.alignment.align_points`)."""
    R, t, s = align_points(pred, gt, scale=True)
    return s[..., None, None] * pred @ np.swapaxes(R, -1, -2) + t[..., None, :]


def pose_metrics(pred_joints: np.ndarray, gt_joints: np.ndarray, joint_names: Sequence[str],
                 root: int = 0) -> dict:
    """GLE, 3DPCK, AUC and MPJPE of joint sequences.

    Args:
        pred_joints, gt_joints: (F, J, 3) world joint positions, metres, same skeleton.
        joint_names: (J,) names (must contain :data:`EVAL_JOINTS`).
        root: index of the root joint.
    Returns:
        per-frame arrays (``gle_mm``, ``mpjpe_mm``, ``pck``) and their means (``GLE_mm``,
        ``MPJPE_mm`` (Procrustes), ``MPJPE_root_mm``, ``MPJPE_raw_mm``, ``3DPCK``, ``AUC``).
    """
    check_shape(pred_joints, (None, None, 3), "pred_joints")
    if pred_joints.shape != gt_joints.shape:
        raise ShapeError(f"pred_joints {pred_joints.shape} and gt_joints {gt_joints.shape} "
                         "differ")
    idx = joint_indices(joint_names)
    p, g = pred_joints * 1e3, gt_joints * 1e3  # mm
    gle = np.linalg.norm(p[:, root] - g[:, root], axis=-1)
    pr = p[:, idx] - p[:, root:root + 1]
    gr = g[:, idx] - g[:, root:root + 1]
    err_root = np.linalg.norm(pr - gr, axis=-1)  # (F, 14)
    aligned = procrustes_align(p[:, idx], g[:, idx])
    err_pa = np.linalg.norm(aligned - g[:, idx], axis=-1)
    err_raw = np.linalg.norm(p[:, idx] - g[:, idx], axis=-1)
    pck = (err_root <= PCK_THRESHOLD_MM).mean(-1) * 100
    auc = np.mean([(err_root <= t).mean(-1) * 100 for t in AUC_THRESHOLDS_MM], axis=0)
    return {"frames": int(len(p)), "joints": list(EVAL_JOINTS),
            "GLE_mm": float(gle.mean()), "MPJPE_mm": float(err_pa.mean()),
            "MPJPE_root_mm": float(err_root.mean()), "MPJPE_raw_mm": float(err_raw.mean()),
            "3DPCK": float(pck.mean()), "AUC": float(auc.mean()),
            "per_joint_raw_mm": {n: float(v) for n, v in zip(EVAL_JOINTS, err_raw.mean(0))},
            "gle_mm": gle, "mpjpe_mm": err_pa.mean(-1), "pck": pck}


def vertex_error_mm(pred_vertices: np.ndarray, gt_vertices: np.ndarray) -> np.ndarray:
    """(F,) mean distance of corresponding vertices (F, N, 3), mm."""
    if pred_vertices.shape != gt_vertices.shape:
        raise ShapeError(f"pred_vertices {pred_vertices.shape} and gt_vertices "
                         f"{gt_vertices.shape} differ")
    return np.linalg.norm(pred_vertices - gt_vertices, axis=-1).mean(-1) * 1e3


def mask_iou(pred: np.ndarray, gt: np.ndarray) -> np.ndarray:
    """IoU of boolean masks (..., H, W) -> (...); 1 where both are empty."""
    inter = np.logical_and(pred, gt).sum((-1, -2))
    union = np.logical_or(pred, gt).sum((-1, -2))
    return np.where(union > 0, inter / np.maximum(union, 1), 1.0)
