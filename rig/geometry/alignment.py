"""Aligning point sets: the rotation, translation and optional scale that best map one onto
the other (Kabsch 1976; Umeyama 1991, with his scale), in numpy.

For points ``src, dst`` (..., P, 3) and weights ``w`` (..., P), :func:`align_points` minimises

    sum_i w_i |s R src_i + t - dst_i|^2    over R in SO(3) (no reflections), t and s > 0

(``s = 1`` without ``scale``): with the weighted centroids ``m_src, m_dst`` and the SVD
``sum_i w_i (dst_i - m_dst)(src_i - m_src)^T = U S V^T``,
``R = U diag(1, 1, det(U V^T)) V^T``, ``s = tr(diag(1, 1, det(U V^T)) S) / sum_i w_i
|src_i - m_src|^2`` and ``t = m_dst - s R m_src``. Without scale, R is the same (Kabsch).

Torch: ``roma.rigid_points_registration(src, dst, weights, compute_scaling=scale)`` solves the
same problem with the same conventions (tests/rig/geometry/test_alignment.py checks that they
agree); use it there.
"""

from __future__ import annotations

import numpy as np

from rig.errors import ShapeError, check_shape


def align_points(src: np.ndarray, dst: np.ndarray, weights: np.ndarray | None = None, *,
                 scale: bool = False) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The similarity (or rigid motion) mapping ``src`` onto ``dst`` (module doc).

    Args:
        src, dst: (..., P, 3) corresponding points, P >= 3 (not all on one line for a unique R).
        weights: optional (..., P) non-negative weights (1 if None).
        scale: also fit the scale s (Umeyama); else s = 1 (Kabsch).
    Returns:
        ``R`` (..., 3, 3) proper rotations, ``t`` (..., 3), ``s`` (...,) with
        ``dst ~ s * src @ R.T + t``.
    """
    src = np.asarray(src, dtype=np.float64)
    dst = np.asarray(dst, dtype=np.float64)
    check_shape(src, (..., None, 3), "src")
    if src.shape != dst.shape:
        raise ShapeError(f"src {src.shape} and dst {dst.shape} must have the same shape")
    w = (np.ones(src.shape[:-1]) if weights is None
         else np.broadcast_to(np.asarray(weights, dtype=np.float64), src.shape[:-1]))
    w = w / np.maximum(w.sum(-1, keepdims=True), 1e-300)  # (..., P), sums to 1
    m_src = np.einsum("...p,...pi->...i", w, src)
    m_dst = np.einsum("...p,...pi->...i", w, dst)
    a, b = src - m_src[..., None, :], dst - m_dst[..., None, :]  # (..., P, 3)
    H = np.einsum("...p,...pi,...pj->...ij", w, b, a)  # (..., 3, 3) sum w b a^T
    U, S, Vt = np.linalg.svd(H)
    d = np.sign(np.linalg.det(U @ Vt))
    d = np.where(d == 0, 1.0, d)
    D = np.stack([np.ones_like(d), np.ones_like(d), d], axis=-1)  # (..., 3)
    R = (U * D[..., None, :]) @ Vt
    if scale:
        var = np.einsum("...p,...pi,...pi->...", w, a, a)
        s = (S * D).sum(-1) / np.maximum(var, 1e-300)
    else:
        s = np.ones(R.shape[:-2])
    t = m_dst - s[..., None] * np.einsum("...ij,...j->...i", R, m_src)
    return R, t, s
