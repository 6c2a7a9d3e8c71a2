"""The sparse keypoint loss (paper Eq. 6) and its hierarchical re-weighting schedule.

``L_kp(P) = sum_c sum_m lambda_m sigma_c,m || pi_c(P_m) - p_c,m ||^2`` over world landmarks P
(B, M, 3), projected with each camera's full lens model. ``sigma`` is the detector confidence,
set to 0 below 0.4 (and for non-finite detections); landmarks behind a camera contribute 0 there.
Losses are returned per sample, (B,), in squared pixels; the caller sums or averages the batch.
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torch import Tensor

from deepcap.layers.alignment import MIN_CONFIDENCE, effective_confidence
from deepcap.layers.checks import check_tensor
from rig.geometry.torch_ops import CameraTensors, project_points

TORSO_LANDMARKS: tuple[str, ...] = ("Neck", "RShoulder", "LShoulder", "MidHip", "RHip", "LHip")
"""Torso markers (OpenPose names, docs/conventions.md): weight 3 early in a stage."""
ELBOW_KNEE_LANDMARKS: tuple[str, ...] = ("RElbow", "LElbow", "RKnee", "LKnee")
"""Elbow and knee markers: weight 2 early in a stage; every other marker 1."""
EARLY_FRACTION = 1.0 / 3.0
"""The first third of a stage's iterations uses the hierarchical weights (paper Sec. 3.2)."""
LATE_WEIGHT = 3.0
"""After the first third every marker has weight 3."""


def hierarchical_weights(landmark_names: Sequence[str], iteration: int, stage_iterations: int,
                         *, dtype: torch.dtype = torch.float32,
                         device: torch.device | str | None = None) -> Tensor:
    """The re-weighting factors ``lambda_m`` (M,) of Eq. 6 at one iteration of a training stage.

    Args:
        landmark_names: the M landmark names (OpenPose names, e.g. ``Character.skeleton
            .landmark_names``).
        iteration: 0-based iteration within the stage.
        stage_iterations: iterations of the stage (the paper's stages have 120k).
    Returns:
        (M,): iterations ``< stage_iterations / 3``: 3 for torso markers, 2 for elbows and
        knees, 1 for the others; afterwards 3 for all.
    """
    if stage_iterations <= 0 or iteration < 0:
        raise ValueError(f"need stage_iterations > 0 and iteration >= 0, got "
                         f"{stage_iterations}, {iteration}")
    if iteration >= EARLY_FRACTION * stage_iterations:
        w = [LATE_WEIGHT] * len(landmark_names)
    else:
        w = [3.0 if n in TORSO_LANDMARKS else 2.0 if n in ELBOW_KNEE_LANDMARKS else 1.0
             for n in landmark_names]
    return torch.tensor(w, dtype=dtype, device=device)


def reprojection_residuals(points: Tensor, cams: CameraTensors, keypoints: Tensor) -> Tensor:
    """``pi_c(P_m) - p_c,m``: (B, M, 3) world points, (C,) cameras, (B, C, M, 2) -> (B, C, M, 2);
    NaN where the point is behind the camera or the detection is not finite."""
    check_tensor(points, (None, None, 3), "points", like=cams.K)
    B, M = points.shape[:2]
    check_tensor(keypoints, (B, len(cams), M, 2), "keypoints", like=cams.K)
    uv = project_points(points.unsqueeze(1), cams)  # (B, C, M, 2)
    return uv - keypoints


def keypoint_loss(points: Tensor, cams: CameraTensors, keypoints: Tensor, confidence: Tensor,
                  landmark_weights: Tensor | None = None,
                  min_confidence: float = MIN_CONFIDENCE) -> Tensor:
    """Eq. 6 per sample.

    Args:
        points: (B, M, 3) world landmarks P (Eq. 1).
        cams: (C,) cameras.
        keypoints: (B, C, M, 2) detections p, pixels.
        confidence: (B, C, M) detector confidences sigma.
        landmark_weights: (M,) lambda (:func:`hierarchical_weights`); None for ones.
        min_confidence: confidences below it count as 0.
    Returns:
        (B,) squared pixels.
    """
    r = reprojection_residuals(points, cams, keypoints)
    check_tensor(confidence, tuple(r.shape[:-1]), "confidence", like=points)
    sigma = effective_confidence(confidence, keypoints, min_confidence)
    if landmark_weights is not None:
        check_tensor(landmark_weights, (points.shape[1],), "landmark_weights", like=points)
        sigma = sigma * landmark_weights
    valid = torch.isfinite(r).all(-1) & (sigma > 0)
    r = torch.where(valid.unsqueeze(-1), r, torch.zeros_like(r))  # keeps NaN out of gradients
    return (sigma * (r * r).sum(-1)).sum(dim=(1, 2))


