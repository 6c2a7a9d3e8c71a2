"""The global alignment layer (paper Sec. 3.2, Eqs. 2-5): the closed-form root translation t.

Given the globally rotated landmarks ``Q_m = R_c'^T P_c',m`` and, in every camera c, the ray
from the camera centre ``o_c`` through the detection ``p_c,m`` (unit direction ``d_c,m``, Eq. 3),
``t`` minimises (Eq. 2)::

    sum_c,m  sigma_c,m || (Q_m + t - o_c) x d_c,m ||^2 ,   ||a x d||^2 = a^T (I - d d^T) a

whose normal equations give (Eqs. 4-5, with the confidences the paper's Eq. 2 carries)::

    W = sum_c,m sigma_c,m (I - D_c,m),     D_c,m = d_c,m d_c,m^T
    t = W^-1 sum_c,m sigma_c,m (I - D_c,m)(o_c - Q_m)

Confidences below 0.4 count as missing (weight 0), and so do non-finite detections. When ``W``
is near singular (every valid ray parallel, or fewer than two rays) ``1e-5`` is added to its
diagonal (docs/implementation-notes.md Sec. 2); the null direction then gets no translation. ``t`` is
differentiable with respect to the landmarks, the detections and the confidences.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from deepcap.layers.checks import check_batch, check_tensor
from deepcap.layers.tensor_geometry import mat_vec
from rig.errors import ShapeError
from rig.geometry.torch_ops import CameraTensors, rays_world

MIN_CONFIDENCE = 0.4
"""Detections with a lower confidence are ignored (paper Eq. 2)."""
SINGULAR_DIAGONAL = 1e-5
"""Added to the diagonal of W when it is near singular (docs/implementation-notes.md Sec. 2)."""
SINGULAR_RCOND = 1e-6
"""W counts as near singular when its smallest eigenvalue is below this fraction of its largest
(or it is zero): beyond a condition number of 1e6 a float32 solve loses all digits."""


def effective_confidence(confidence: Tensor, keypoints: Tensor | None = None,
                         min_confidence: float = MIN_CONFIDENCE) -> Tensor:
    """``sigma`` where ``sigma >= min_confidence`` (and the keypoint is finite), else 0.

    Args:
        confidence: (..., M) detector confidences.
        keypoints: (..., M, 2) pixels or None; non-finite ones get weight 0.
    """
    ok = confidence >= min_confidence
    if keypoints is not None:
        ok = ok & torch.isfinite(keypoints).all(-1)
    return torch.where(ok, confidence, torch.zeros_like(confidence))


def detection_rays(keypoints: Tensor, cams: CameraTensors) -> tuple[Tensor, Tensor]:
    """World rays through the detections (Eq. 3; lens distortion removed first).

    Args:
        keypoints: (B, C, M, 2) pixels; non-finite entries give the optical axis (and must carry
            weight 0).
        cams: (C,) cameras.
    Returns:
        origins (B, C, M, 3) (the camera centres ``o_c``) and unit directions (B, C, M, 3).
    """
    check_tensor(keypoints, (None, len(cams), None, 2), "keypoints", like=cams.K)
    finite = torch.isfinite(keypoints).all(-1, keepdim=True)
    centre = cams.K[:, :2, 2].unsqueeze(-2)  # (C, 1, 2) principal points
    uv = torch.where(finite, keypoints, centre.expand_as(keypoints))
    return rays_world(uv, cams)


@dataclass(frozen=True)
class AlignmentResult:
    """Result of :func:`solve_translation`."""

    t: Tensor
    """(B, 3) global translation, metres."""
    near_singular: Tensor
    """(B,) bool: W was near singular and regularised (too few or parallel rays)."""
    n_rays: Tensor
    """(B,) long number of rays with non-zero weight."""


def solve_translation(points: Tensor, origins: Tensor, directions: Tensor, weights: Tensor,
                      *, diagonal: float = SINGULAR_DIAGONAL,
                      rcond: float = SINGULAR_RCOND) -> AlignmentResult:
    """Closed-form ``t`` of Eq. 4 for weighted point-to-ray distances.

    Args:
        points: (B, M, 3) rotated landmarks ``Q_m = R_c'^T P_c',m``.
        origins: (B, C, M, 3) ray origins (or anything broadcasting to it, e.g. (C, 1, 3)).
        directions: (B, C, M, 3) unit ray directions.
        weights: (B, C, M) non-negative weights (see :func:`effective_confidence`).
        diagonal: added to W's diagonal when near singular.
        rcond: relative eigenvalue threshold of "near singular".
    Returns:
        :class:`AlignmentResult`.
    """
    check_tensor(points, (None, None, 3), "points")
    B, M = points.shape[:2]
    check_tensor(directions, (None, None, M, 3), "directions", like=points)
    check_batch("directions", directions, B)
    C = directions.shape[1]
    check_tensor(weights, (B, C, M), "weights", like=points)
    check_tensor(origins, (..., 3), "origins", like=points)
    d = directions
    w = weights.unsqueeze(-1).unsqueeze(-1)  # (B, C, M, 1, 1)
    eye = torch.eye(3, dtype=points.dtype, device=points.device)
    IminusD = eye - d.unsqueeze(-1) * d.unsqueeze(-2)  # (B, C, M, 3, 3)
    wP = w * IminusD
    W = wP.sum(dim=(1, 2))  # (B, 3, 3)
    rhs = mat_vec(wP, origins - points.unsqueeze(1)).sum(dim=(1, 2))  # (B, 3)
    with torch.no_grad():
        ev = torch.linalg.eigvalsh(W.detach())  # ascending, (B, 3)
        near = (ev[:, -1] <= 0) | (ev[:, 0] <= rcond * ev[:, -1])
    W = W + torch.where(near, diagonal, 0.0).to(W.dtype)[:, None, None] * eye
    t = torch.linalg.solve(W, rhs.unsqueeze(-1)).squeeze(-1)
    return AlignmentResult(t, near, (weights > 0).sum(dim=(1, 2)))


class GlobalAlignmentLayer:
    """Eqs. 1-5 for a fixed camera rig: camera-root-relative landmarks -> world translation.

    Args:
        cams: (C,) cameras of the studio.
        min_confidence: detections below it are ignored.
    """

    def __init__(self, cams: CameraTensors, min_confidence: float = MIN_CONFIDENCE) -> None:
        if cams.K.dim() != 3:
            raise ShapeError(f"cams must have camera batch shape (C,), got {tuple(cams.shape)}")
        self.cams = cams
        self.min_confidence = min_confidence

    def __call__(self, landmarks_cam: Tensor, cam_index: Tensor, keypoints: Tensor,
                 confidence: Tensor) -> tuple[Tensor, AlignmentResult]:
        """Rotate the landmarks to the world and solve for t.

        Args:
            landmarks_cam: (B, M, 3) camera-root-relative landmarks ``P_c'``.
            cam_index: (B,) long input camera c' of each sample.
            keypoints: (B, C, M, 2) multi-view detections, pixels.
            confidence: (B, C, M) detector confidences.
        Returns:
            the rotated landmarks ``Q = R_c'^T P_c'`` (B, M, 3) and the :class:`AlignmentResult`
            (world landmarks are ``Q + t``).
        """
        check_tensor(landmarks_cam, (None, None, 3), "landmarks_cam", like=self.cams.K)
        B, M = landmarks_cam.shape[:2]
        check_tensor(cam_index, (B,), "cam_index", floating=False)
        check_tensor(keypoints, (B, len(self.cams), M, 2), "keypoints", like=self.cams.K)
        check_tensor(confidence, (B, len(self.cams), M), "confidence", like=self.cams.K)
        R = self.cams.R_cam_world[cam_index.to(self.cams.device)]  # (B, 3, 3)
        Q = mat_vec(R.transpose(-1, -2).unsqueeze(1), landmarks_cam)  # (B, M, 3)
        origins, directions = detection_rays(keypoints, self.cams)
        weights = effective_confidence(confidence, keypoints, self.min_confidence)
        return Q, solve_translation(Q, origins, directions, weights)
