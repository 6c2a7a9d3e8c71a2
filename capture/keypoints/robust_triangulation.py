"""The triangulation the multi-view keypoint filters share (step 2 of
:mod:`capture.keypoints.filtering`): each view's DLT term, the iteratively reweighted (Cauchy)
weighted DLT of :mod:`rig.geometry.triangulation`, and each view's landmark triangulated from the
other views (leave one out). Dimensions: F frames, C cameras, M landmarks."""

from __future__ import annotations

import numpy as np

from rig.camera import Camera
from rig.geometry.projection import project
from rig.geometry.triangulation import dlt_terms, projection_matrices, solve_dlt, undistort_views


def image_scale(cam: Camera) -> float:
    return float(max(cam.image_size))


def view_terms(uv: np.ndarray, ok: np.ndarray, cams: list[Camera]) -> np.ndarray:
    """Each view's unweighted DLT term (F, C, M, 4, 4) (:func:`rig.geometry.triangulation.
    dlt_terms`; zeros where not ok): weighted and summed over the cameras it triangulates, the
    sum less one view's term triangulates without that view."""
    uv_u = undistort_views(np.where(ok[..., None], uv, 0.0), cams)
    return np.where(ok[..., None, None], dlt_terms(uv_u, projection_matrices(cams)), 0.0)


def solve_terms(terms: np.ndarray, w: np.ndarray, views: np.ndarray) -> np.ndarray:
    """Points (F, M, 3) of the weighted sum over the cameras of the terms (F, C, M, 4, 4)."""
    return solve_dlt(np.einsum("fcm,fcmij->fmij", w, terms), views)


def project_all(X: np.ndarray, cams: list[Camera]) -> np.ndarray:
    """(F, M, 3) or (F, C, M, 3) (a point per camera) -> (F, C, M, 2) pixels."""
    out = np.full(X.shape[:1] + (len(cams),) + X.shape[-2:-1] + (2,), np.nan)
    for c, cam in enumerate(cams):
        Xc = X if X.ndim == 3 else X[:, c]
        ok = np.all(np.isfinite(Xc), axis=-1)
        if ok.any():
            out[:, c][ok] = project(Xc[ok], cam)
    return out


def _robust_weights(w0: np.ndarray, r: np.ndarray, scale: np.ndarray) -> np.ndarray:
    wr = 1.0 / (1.0 + (r / scale[None, :, None]) ** 2)
    return np.where(np.isfinite(r), w0 * wr, w0)


def triangulate_robust(terms, w0, uv, cams, scale, iterations):
    """IRLS triangulation. Returns X (F, M, 3), final weights (F, C, M) and the leave-one-out
    points X_loo (F, C, M, 3) (each view's landmark triangulated from the other views)."""
    w = w0.copy()
    views = (w0 > 0).sum(axis=1)
    for it in range(iterations + 1):
        X = solve_terms(terms, w, views)
        if it == iterations:
            break
        r = np.linalg.norm(project_all(X, cams) - uv, axis=-1)
        # graduated scale: start wide so that a swapped minority does not capture the start
        w = _robust_weights(w0, r, scale * max(1.0, 4.0 / 2 ** it))
    A = w[..., None, None] * terms  # (F, C, M, 4, 4)
    loo_views = views[:, None] - (w0 > 0)
    X_loo = solve_dlt(A.sum(axis=1)[:, None] - A, loo_views)
    return X, w, X_loo


def loo_residuals(uv, offset, X_loo, cams) -> np.ndarray:
    """(F, C, M, 2) detections less their camera's offset minus the other views' points."""
    return uv - offset[None, :, None] - project_all(X_loo, cams)
