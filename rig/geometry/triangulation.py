"""Triangulation: world points from their pixels in two or more calibrated cameras, in numpy.

The torch twin is :mod:`rig.geometry.torch_triangulation` (same steps, same arguments).

**Linear step, the weighted DLT** (Hartley and Zisserman, *Multiple View Geometry*, 2nd ed.,
Sec. 12.2). With ``P_c = K_c [R_cam_world | t_cam_world]`` (rows ``p_c1, p_c2, p_c3``) and the
undistorted pixel ``(u_c, v_c)`` of a point in view c, the homogeneous point ``X~`` (4,) minimises

    sum_c w_c ((u_c p_c3 - p_c1) . X~)^2 + ((v_c p_c3 - p_c2) . X~)^2    subject to |X~| = 1,

the eigenvector of the smallest eigenvalue of the (4, 4) sum of the views' terms
(:func:`dlt_terms`). With two views and unit weights this is ``cv2.triangulatePoints``.
Weights are detector confidences (or inverse pixel variances); a zero weight or a NaN pixel is a
missing view.

**Refinement** (``refine_iterations > 0``): Gauss-Newton on the weighted squared reprojection
error ``E(X) = sum_c w_c |pi(P_c X~) - (u_c, v_c)|^2``, the maximum-likelihood point for Gaussian
pixel noise of variance ``1 / w_c``. A step is kept only where it does not raise E (beyond
round-off, :data:`COST_RTOL`); views that would see the point behind them drop out of that step.
Gauss-Newton converges linearly where residuals remain: with 1 px noise in a studio each step
gains about three digits, so 3-4 steps reach float64 round-off from the DLT's start. It is the
better estimate for pixel noise, not necessarily for calibration error (the DLT's residual of a
view is its pixel error times the point's depth there, the refinement's the pixel error alone):
triangulating exact pixels with estimated calibrations (``calibrate.evaluate.compare_to_truth``
on the 9 rigs of the calibration tests), 5 steps changed the volume RMS error by -6 % to +88 %
against the DLT's (worse on 5). The suite's callers use the DLT alone.

**Distortion**: pixels are first undistorted (:func:`undistort_views`: the pixel the pinhole
camera with the same K would see), so both steps work in pinhole pixels; for the suite's lenses
the pixel error there differs from the distorted image's by the lens's local magnification.

**Degenerate points** are NaN: fewer than ``min_views`` views, or views that do not fix the point
(parallel rays: the second-smallest eigenvalue below :data:`RCOND` of the largest).

Shapes: ``C`` cameras, ``N`` points, ``...`` any batch shape; pixels ``(..., C, N, 2)`` as in
:mod:`rig.geometry.torch_ops`, points ``(..., N, 3)``.
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from rig.camera import Camera
from rig.errors import ShapeError, check_shape
from rig.geometry.projection import normalized_to_pixels, unproject

#: Relative size of the DLT matrix's second-smallest eigenvalue below which the views do not fix
#: the point. Two rays at an angle t give about t^2 / 10 for a studio (metres, world origin in the
#: volume), so 1e-10 rejects rays within ~3e-5 rad of parallel, and what float64 cannot resolve.
RCOND = 1e-10
#: A refinement step is kept unless it raises the cost by more than this fraction: near the
#: optimum the cost is flat to round-off (a 1e-10 m step changes it by ~1e-15 of itself), and a
#: strict decrease would make where the iterations stop depend on round-off.
COST_RTOL = 1e-12
#: The refinement stops at a point whose step is below this fraction of (1 m + |X|).
STEP_RTOL = 1e-12


def projection_matrices(cameras: Sequence[Camera]) -> np.ndarray:
    """(C, 3, 4) ``P_c = K_c [R_cam_world | t_cam_world]`` of the cameras (pinhole pixels)."""
    return np.stack([cam.projection_matrix()[:3] for cam in cameras])


def undistort_views(uv: np.ndarray, cameras: Sequence[Camera]) -> np.ndarray:
    """Distorted pixels (..., C, N, 2) -> the pixels the pinhole cameras ``K_c`` would see.

    Works for every lens model (:func:`rig.geometry.projection.unproject`); NaN stays NaN.
    """
    uv = np.asarray(uv, dtype=np.float64)
    _check_views(uv, len(cameras))
    out = np.empty_like(uv)
    for c, cam in enumerate(cameras):
        out[..., c, :, :] = normalized_to_pixels(unproject(uv[..., c, :, :], cam)[..., :2], cam.K)
    return out


def _check_views(uv: np.ndarray, n_cameras: int) -> None:
    check_shape(uv, (..., None, None, 2), "uv")
    if uv.shape[-3] != n_cameras:
        raise ShapeError(f"uv has shape {uv.shape}: its camera axis (-3) has {uv.shape[-3]} "
                         f"entries for {n_cameras} cameras; pass (..., C, N, 2) pixels")


def view_weights(uv: np.ndarray, weights: np.ndarray | None) -> np.ndarray:
    """(..., C, N) weights of the views: ``weights`` (1 if None) where the pixel is finite and
    the weight positive, else 0."""
    ok = np.all(np.isfinite(uv), axis=-1)
    if weights is None:
        return ok.astype(np.float64)
    w = np.broadcast_to(np.asarray(weights, dtype=np.float64), ok.shape)
    return np.where(ok & np.isfinite(w) & (w > 0), w, 0.0)


def dlt_terms(uv: np.ndarray, P: np.ndarray) -> np.ndarray:
    """Each view's unweighted DLT term ``a_1 a_1^T + a_2 a_2^T`` (..., C, N, 4, 4).

    Args:
        uv: (..., C, N, 2) undistorted pixels (finite: replace missing ones, e.g. by 0, and give
            them zero weight).
        P: (C, 3, 4) projection matrices (:func:`projection_matrices`).
    Returns:
        (..., C, N, 4, 4); ``sum_c w_c term_c`` is the matrix :func:`solve_dlt` takes. Summing
        over all views but one gives that view's leave-one-out point.
    """
    P = P[:, None]  # (C, 1, 3, 4)
    a1 = uv[..., 0:1] * P[..., 2, :] - P[..., 0, :]  # (..., C, N, 4)
    a2 = uv[..., 1:2] * P[..., 2, :] - P[..., 1, :]
    return a1[..., :, None] * a1[..., None, :] + a2[..., :, None] * a2[..., None, :]


def solve_dlt(A: np.ndarray, views: np.ndarray, min_views: int = 2) -> np.ndarray:
    """Points (..., 3) from summed DLT matrices A (..., 4, 4) and their view counts (...);
    NaN where fewer than ``min_views`` views or the views do not fix the point (:data:`RCOND`)."""
    lam, V = np.linalg.eigh(A)  # ascending eigenvalues
    v = V[..., :, 0]  # (..., 4) the smallest one's eigenvector
    scale = np.maximum(lam[..., 3], 1e-300)
    with np.errstate(divide="ignore", invalid="ignore"):
        X = v[..., :3] / v[..., 3:4]
        good = (views >= min_views) & (lam[..., 1] > RCOND * scale) & np.all(np.isfinite(X), -1)
    return np.where(good[..., None], X, np.nan)


def _project_h(X: np.ndarray, P: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Points (..., N, 3) through P (C, 3, 4): pixels (..., C, N, 2) and depths (..., C, N)."""
    Xc = np.einsum("cij,...nj->...cni", P[..., :3], X) + P[:, None, :, 3]  # (..., C, N, 3)
    z = Xc[..., 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        return Xc[..., :2] / z[..., None], z


def _cost(X: np.ndarray, uv: np.ndarray, P: np.ndarray, w: np.ndarray
          ) -> tuple[np.ndarray, np.ndarray]:
    """Weighted squared reprojection error (..., N) and whether every weighted view sees X in
    front (..., N)."""
    q, z = _project_h(X, P)
    used = w > 0
    front = np.all(~used | (z > 0), axis=-2)
    r2 = np.where(used, np.sum((q - uv) ** 2, axis=-1), 0.0)
    return np.sum(w * r2, axis=-2), front


def refine_points(X: np.ndarray, uv: np.ndarray, P: np.ndarray, w: np.ndarray,
                  iterations: int) -> np.ndarray:
    """Gauss-Newton on the weighted reprojection error (module doc) from X (..., N, 3).

    Args:
        uv: (..., C, N, 2) undistorted pixels (finite where ``w > 0``); w: (..., C, N) weights.
    Returns:
        (..., N, 3); NaN start points stay NaN, a point no step improves stays where it was.
    """
    X = X.copy()
    uv = np.where(w[..., None] > 0, uv, 0.0)
    live = np.all(np.isfinite(X), axis=-1)
    for _ in range(iterations):
        if not live.any():
            break
        Xs = np.where(live[..., None], X, 0.0)
        q, z = _project_h(Xs, P)  # (..., C, N, 2), (..., C, N)
        use = (w > 0) & (z > 0)
        wz = np.where(use, w, 0.0)
        zs = np.where(use, z, 1.0)
        # d q / d X = (P[:2, :3] - q P[2, :3]) / z  (..., C, N, 2, 3)
        J = (P[:, None, :2, :3] - q[..., :, None] * P[:, None, None, 2, :3]) / zs[..., None, None]
        r = np.where(use[..., None], q - uv, 0.0)
        H = np.einsum("...cn,...cnki,...cnkj->...nij", wz, J, J)
        g = np.einsum("...cn,...cnki,...cnk->...ni", wz, J, r)
        solvable = live & (np.sum(use, axis=-2) >= 2) & (np.linalg.det(H) > 0)
        H = np.where(solvable[..., None, None], H, np.eye(3))
        step = np.linalg.solve(H, np.where(solvable[..., None], g, 0.0)[..., None])[..., 0]
        X_new = Xs - step
        e_old, _ = _cost(Xs, uv, P, w)
        e_new, front = _cost(X_new, uv, P, w)
        better = solvable & front & (e_new <= e_old * (1 + COST_RTOL))
        X = np.where(better[..., None], X_new, X)
        small = np.max(np.abs(step), axis=-1) <= STEP_RTOL * (1.0 + np.max(np.abs(Xs), axis=-1))
        live = better & ~small
    return X


def triangulate_undistorted(uv: np.ndarray, P: np.ndarray, weights: np.ndarray | None = None, *,
                            refine_iterations: int = 0, min_views: int = 2) -> np.ndarray:
    """Triangulate undistorted pixels of pinhole cameras ``P`` (module doc).

    Args:
        uv: (..., C, N, 2) undistorted pixels; NaN marks a missing view.
        P: (C, 3, 4) projection matrices ``K [R_cam_world | t_cam_world]``.
        weights: optional (..., C, N) non-negative weights (confidences); 0 is a missing view.
        refine_iterations: Gauss-Newton steps on the reprojection error after the DLT (0: the
            DLT alone).
        min_views: views a point needs (at least 2).
    Returns:
        (..., N, 3) world points; NaN where degenerate (module doc).
    """
    uv = np.asarray(uv, dtype=np.float64)
    P = np.asarray(P, dtype=np.float64)
    check_shape(P, (None, 3, 4), "P")
    _check_views(uv, P.shape[0])
    if min_views < 2:
        raise ValueError(f"min_views must be at least 2, got {min_views}")
    w = view_weights(uv, weights)
    uv0 = np.where(w[..., None] > 0, uv, 0.0)
    A = np.sum(w[..., None, None] * dlt_terms(uv0, P), axis=-4)  # (..., N, 4, 4)
    X = solve_dlt(A, np.sum(w > 0, axis=-2), min_views)
    if refine_iterations > 0:
        X = refine_points(X, uv0, P, w, refine_iterations)
    return X


def triangulate(uv: np.ndarray, cameras: Sequence[Camera], weights: np.ndarray | None = None, *,
                refine_iterations: int = 0, min_views: int = 2) -> np.ndarray:
    """Triangulate pixels of calibrated cameras (any lens model): weighted DLT, then optionally
    Gauss-Newton on the reprojection error (module doc).

    Args:
        uv: (..., C, N, 2) pixels of N points in the C cameras; NaN marks a missing view.
        cameras: the C cameras (a list or a :class:`rig.rig.Rig`).
        weights: optional (..., C, N) non-negative weights (confidences); 0 is a missing view.
        refine_iterations: Gauss-Newton steps after the DLT (0: the DLT alone).
        min_views: views a point needs (at least 2).
    Returns:
        (..., N, 3) world points, metres; NaN where degenerate (module doc).
    """
    cameras = list(cameras)
    return triangulate_undistorted(undistort_views(uv, cameras), projection_matrices(cameras),
                                   weights, refine_iterations=refine_iterations,
                                   min_views=min_views)
