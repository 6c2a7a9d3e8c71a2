"""Triangulation in torch: the weighted DLT and its optional Gauss-Newton refinement of
:mod:`rig.geometry.triangulation` (the equations are in its docstring), batched and
differentiable, float32 or float64, CPU or CUDA.

Gradients: the DLT's through ``torch.linalg.eigh`` (its smallest eigenvalue is simple wherever
the views fix the point; degenerate points get a placeholder matrix, so no NaN reaches the
gradient), the refinement's through its unrolled steps. Missing views (NaN pixels, zero
weights) get zero gradient.
"""

from __future__ import annotations

import torch
from torch import Tensor

from rig.errors import ShapeError
from rig.geometry.torch_ops import CameraTensors, projection_matrices, undistort_pixels
from rig.geometry.triangulation import COST_RTOL, RCOND, STEP_RTOL


def _views(uv: Tensor, cams: CameraTensors, weights: Tensor | None) -> Tensor:
    """(..., C, N) weights of the views: 0 where the pixel is not finite or the weight <= 0."""
    if not isinstance(uv, Tensor) or not uv.is_floating_point() or uv.dim() < 3 \
            or uv.shape[-1] != 2:
        raise ShapeError(f"uv must be a floating-point (..., C, N, 2) tensor, got "
                         f"{tuple(getattr(uv, 'shape', ()))} {getattr(uv, 'dtype', type(uv))}")
    if not isinstance(cams, CameraTensors) or cams.K.dim() != 3:
        raise ShapeError("cams must be CameraTensors of shape (C,) (see cameras_to_tensors)")
    if uv.shape[-3] != cams.shape[0]:
        raise ShapeError(f"uv has shape {tuple(uv.shape)}: its camera axis (-3) has "
                         f"{uv.shape[-3]} entries for {cams.shape[0]} cameras")
    ok = torch.isfinite(uv).all(-1)
    if weights is None:
        return ok.to(uv.dtype)
    w = torch.broadcast_to(weights.to(uv.dtype), ok.shape)
    ok = ok & torch.isfinite(w) & (w > 0)
    return torch.where(ok, w, torch.zeros_like(w))


def _dlt(uv: Tensor, P: Tensor, w: Tensor, min_views: int) -> Tensor:
    """Weighted DLT of undistorted pixels (..., C, N, 2) (finite), P (C, 3, 4), w (..., C, N)."""
    Pn = P[:, None]  # (C, 1, 3, 4)
    a1 = uv[..., 0:1] * Pn[..., 2, :] - Pn[..., 0, :]  # (..., C, N, 4)
    a2 = uv[..., 1:2] * Pn[..., 2, :] - Pn[..., 1, :]
    A = (w[..., None, None] * (a1[..., :, None] * a1[..., None, :]
                               + a2[..., :, None] * a2[..., None, :])).sum(-4)  # (..., N, 4, 4)
    rcond = max(RCOND, 10 * torch.finfo(uv.dtype).eps)
    with torch.no_grad():
        lam = torch.linalg.eigvalsh(A)
        views = (w > 0).sum(-2)
        good = (views >= min_views) & (lam[..., 1] > rcond * lam[..., 3].clamp_min(1e-300))
    # a placeholder with distinct eigenvalues where degenerate keeps eigh's gradient finite
    placeholder = torch.diag(torch.arange(1.0, 5.0, dtype=uv.dtype, device=uv.device))
    _, V = torch.linalg.eigh(torch.where(good[..., None, None], A, placeholder))
    v = V[..., :, 0]  # (..., N, 4)
    v4 = v[..., 3:4]
    good = good & (v4[..., 0].abs() > 1e-12 * v.abs().amax(-1))
    X = v[..., :3] / torch.where(good[..., None], v4, torch.ones_like(v4))
    return torch.where(good[..., None], X, torch.full_like(X, float("nan")))


def _project_h(X: Tensor, P: Tensor) -> tuple[Tensor, Tensor]:
    """Points (..., N, 3) through P (C, 3, 4): pixels (..., C, N, 2) and depths (..., C, N)."""
    Xc = (P[:, None, :, :3] * X[..., None, :, None, :]).sum(-1) + P[:, None, :, 3]  # (..., C, N, 3)
    z = Xc[..., 2]
    zs = torch.where(z > 0, z, torch.ones_like(z))
    return Xc[..., :2] / zs[..., None], z


def _cost(X: Tensor, uv: Tensor, P: Tensor, w: Tensor) -> tuple[Tensor, Tensor]:
    q, z = _project_h(X, P)
    used = w > 0
    front = (~used | (z > 0)).all(-2)
    return (w * ((q - uv) ** 2).sum(-1)).sum(-2), front


def _refine(X: Tensor, uv: Tensor, P: Tensor, w: Tensor, iterations: int) -> Tensor:
    """Gauss-Newton on the weighted reprojection error (numpy: ``refine_points``)."""
    eye = torch.eye(3, dtype=X.dtype, device=X.device)
    live = torch.isfinite(X).all(-1)
    for _ in range(iterations):
        if not bool(live.any()):
            break
        Xs = torch.where(live[..., None], X, torch.zeros_like(X))
        q, z = _project_h(Xs, P)
        use = (w > 0) & (z > 0)
        wz = torch.where(use, w, torch.zeros_like(w))
        zs = torch.where(use, z, torch.ones_like(z))
        J = (P[:, None, :2, :3] - q[..., :, None] * P[:, None, None, 2, :3]) \
            / zs[..., None, None]  # (..., C, N, 2, 3)
        r = torch.where(use[..., None], q - uv, torch.zeros_like(q))
        H = (wz[..., None, None] * (J.transpose(-1, -2) @ J)).sum(-4)  # (..., N, 3, 3)
        g = (wz[..., None] * (J.transpose(-1, -2) @ r[..., None])[..., 0]).sum(-3)  # (..., N, 3)
        with torch.no_grad():
            solvable = live & (use.sum(-2) >= 2) & (torch.linalg.det(H) > 0)
        H = torch.where(solvable[..., None, None], H, eye)
        step = torch.linalg.solve(H, torch.where(solvable[..., None], g, torch.zeros_like(g)))
        X_new = Xs - step
        with torch.no_grad():
            e_old, _ = _cost(Xs, uv, P, w)
            e_new, front = _cost(X_new, uv, P, w)
            better = solvable & front & (e_new <= e_old * (1 + COST_RTOL))
            small = step.abs().amax(-1) <= STEP_RTOL * (1 + Xs.abs().amax(-1))
        X = torch.where(better[..., None], X_new, X)
        live = better & ~small
    return X


def triangulate(uv: Tensor, cams: CameraTensors, weights: Tensor | None = None, *,
                refine_iterations: int = 0, min_views: int = 2) -> Tensor:
    """Triangulate pixels of calibrated cameras: weighted DLT, then optionally Gauss-Newton on
    the reprojection error (:mod:`rig.geometry.triangulation`).

    Args:
        uv: (..., C, N, 2) distorted pixels of N points in the C cameras; NaN marks a missing
            view.
        cams: (C,) cameras (:func:`rig.geometry.torch_ops.cameras_to_tensors`), same dtype and
            device.
        weights: optional (..., C, N) non-negative weights (confidences); 0 is a missing view.
        refine_iterations: Gauss-Newton steps after the DLT (0: the DLT alone).
        min_views: views a point needs (at least 2).
    Returns:
        (..., N, 3) world points, metres; NaN where degenerate (fewer than ``min_views`` views,
        or views that do not fix the point).
    """
    if min_views < 2:
        raise ValueError(f"min_views must be at least 2, got {min_views}")
    w = _views(uv, cams, weights)
    uv0 = torch.where(w[..., None] > 0, uv, torch.zeros_like(uv))
    uv_u = undistort_pixels(uv0, cams)  # (..., C, N, 2) pinhole pixels
    P = projection_matrices(cams)[..., :3, :]  # (C, 3, 4)
    X = _dlt(uv_u, P, w, min_views)
    if refine_iterations > 0:
        X = _refine(X, uv_u, P, w, refine_iterations)
    return X
