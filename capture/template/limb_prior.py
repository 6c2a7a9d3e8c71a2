"""The limb prior: round cross-sections for limbs that a horizontal camera ring sees side-on.

Limbs keep uncarved corners in their hull cross-sections (arms and hands seen side-on, the legs
between each other and under a skirt). Per slab along each :class:`LimbAxis` the circle or
ellipse tangent to the section polygon's silhouette sides replaces the corners
(:func:`limb_prior`); the tangent fits are :func:`fit_circle_to_tangents` and
:func:`fit_ellipse_to_tangents`.

Shapes: N vertices, K polygon sides.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


def fit_ellipse_to_tangents(normals: np.ndarray, offsets: np.ndarray,
                            weights: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The ellipse tangent to the lines ``{x : n_k . x = h_k}`` (2-D), least squares.

    A line ``l = (n, -h)`` touches a conic iff ``l^T C* l = 0`` for its dual conic ``C*``
    (linear in C*'s six entries). Returns ``(centre (2,), A (2, 2))`` with the ellipse
    ``(x - c)^T A^-1 (x - c) = 1``, or ``None`` when the fit is not an ellipse.
    """
    a, b, h = normals[:, 0], normals[:, 1], -offsets
    M = np.stack([a * a, 2 * a * b, b * b, 2 * a * h, 2 * b * h, h * h], axis=1)
    M = M * np.sqrt(weights)[:, None]
    if len(M) < 6:
        return None
    _, _, vt = np.linalg.svd(M)
    p = vt[-1]
    D = np.array([[p[0], p[1], p[3]], [p[1], p[2], p[4]], [p[3], p[4], p[5]]])
    if abs(D[2, 2]) < 1e-12:
        return None
    D = D / -D[2, 2]  # dual of (x-c)^T A^-1 (x-c) = 1 is [[A - c c^T, -c], [-c^T, -1]]
    c = -D[:2, 2]
    A = D[:2, :2] + np.outer(c, c)
    ev = np.linalg.eigvalsh(A)
    if not np.all(ev > 0):
        return None
    return c, A


def fit_circle_to_tangents(normals: np.ndarray, offsets: np.ndarray,
                           weights: np.ndarray) -> tuple[np.ndarray, np.ndarray] | None:
    """The circle tangent to the lines ``{x : n_k . x = h_k}`` (outward unit normals), least
    squares: ``n_k . c + r = h_k`` is linear in the centre c and radius r. Returns ``(c (2,),
    A = r^2 I)`` in the form of :func:`fit_ellipse_to_tangents`, or ``None``."""
    if len(normals) < 3:
        return None
    M = np.column_stack([normals, np.ones(len(normals))]) * np.sqrt(weights)[:, None]
    sol, *_ = np.linalg.lstsq(M, offsets * np.sqrt(weights), rcond=None)
    if sol[2] <= 0:
        return None
    return sol[:2], np.eye(2) * sol[2] ** 2


def _fit_inscribed_ellipse(nrm: np.ndarray, off: np.ndarray, length: np.ndarray,
                           use: np.ndarray, *, touch_m: float = 0.0015, rounds: int = 4,
                           circle: bool = True) -> tuple[np.ndarray, np.ndarray] | None:
    """Robust :func:`fit_ellipse_to_tangents`: sides farther out than the ellipse (silhouettes of
    another body part) are dropped; no side may cut it by more than ``2 touch_m`` (marching-cubes
    jaggies) and at least 5 must touch it."""
    use = use.copy()
    fit = None
    for _ in range(rounds):
        if use.sum() < 6:
            return None
        fit = fit_circle_to_tangents(nrm[use], off[use], length[use]) if circle else \
            fit_ellipse_to_tangents(nrm[use], off[use], length[use])
        if fit is None:
            return None
        c, A = fit
        sup = nrm @ c + np.sqrt(np.einsum("ij,jk,ik->i", nrm, A, nrm))
        gap = off - sup  # >= 0: the side does not cut the ellipse
        new_use = use & (gap < touch_m)
        if np.array_equal(new_use, use):
            break
        use = new_use
    if fit is None:
        return None
    c, A = fit
    sup = nrm @ c + np.sqrt(np.einsum("ij,jk,ik->i", nrm, A, nrm))
    gap = off - sup
    if np.any(gap < -2.0 * touch_m) or np.sum(np.abs(gap[use]) < touch_m) < 5:
        return None
    return fit


@dataclass
class LimbAxis:
    """A limb seen side-on by the camera ring, for :func:`limb_prior`."""

    start: np.ndarray
    """``(3,)`` world point where the limb starts (e.g. the shoulder keypoint)."""
    end: np.ndarray
    """``(3,)`` where it ends (the wrist keypoint; for a hand, beyond the finger tips)."""
    shape: str = "circle"
    """Cross-section model: ``'circle'`` (arms) or ``'ellipse'`` (hands, flat)."""
    t_range: tuple[float, float] = (0.02, 0.97)
    """Part of start-end (fractions) that is rounded."""


def _segment_distance(points: np.ndarray, limb: LimbAxis) -> np.ndarray:
    """Distance ``(N,)`` of ``points (N, 3)`` to the part ``t_range`` of a limb's axis."""
    a, b = np.asarray(limb.start, float), np.asarray(limb.end, float)
    ab = b - a
    t = np.clip((points - a) @ ab / max(float(ab @ ab), 1e-12), *limb.t_range)
    return np.linalg.norm(points - (a + t[:, None] * ab), axis=1)


def limb_prior(vertices: np.ndarray, hull_vertices: np.ndarray,
               axes: list[LimbAxis | tuple[np.ndarray, np.ndarray]], *,
               radius_m: float = 0.09, reach_m: float = 0.13, max_spread: float = 2.4,
               slab_m: float = 0.012, fade_m: float = 0.015, min_edge_m: float = 0.003,
               max_aspect: float = 2.5) -> tuple[np.ndarray, int]:
    """Round the cross-sections of limbs that a horizontal camera ring sees only side-on.

    Every limb axis (e.g. shoulder to wrist; a bare ``(start, end)`` pair is a circular
    :class:`LimbAxis`) is cut into slabs ``slab_m`` thick. The hull's cross-section in a slab
    (its vertices within ``reach_m`` of the axis) is a convex polygon whose long sides are
    silhouette tangents of the true limb; the circle or ellipse tangent to them
    (:func:`fit_circle_to_tangents`, :func:`fit_ellipse_to_tangents`) replaces the polygon's
    uncarved corners (at most ``radius_m`` across, aspect at most ``max_aspect``). Vertices move
    only inward, towards the curve, along the ray from its centre, and only those within
    ``max_spread`` times its radius (not the torso beside a shoulder); the move fades in over
    ``fade_m`` from both ends of the axis' ``t_range``.

    Returns ``(vertices (N, 3), number of vertices moved)``.
    """
    from scipy.spatial import ConvexHull, QhullError

    v = np.asarray(vertices, dtype=np.float64).copy()
    moved = 0
    limbs = [limb if isinstance(limb, LimbAxis) else LimbAxis(*limb) for limb in axes]
    # every vertex belongs to the limb whose axis is nearest (between the legs, both are near)
    owner = np.argmin(np.stack([_segment_distance(hull_vertices, limb) for limb in limbs]),
                      axis=0) if limbs else np.zeros(0, dtype=np.int64)
    for index, limb in enumerate(limbs):
        a, b = np.asarray(limb.start, float), np.asarray(limb.end, float)
        t_range = limb.t_range
        axis = b - a
        length = float(np.linalg.norm(axis))
        if length < 0.05:
            continue
        u = axis / length
        e1 = np.cross(u, [0.0, 0.0, 1.0] if abs(u[2]) < 0.9 else [1.0, 0.0, 0.0])
        e1 /= np.linalg.norm(e1)
        e2 = np.cross(u, e1)
        rel = hull_vertices - a
        t = rel @ u / length
        q = np.stack([rel @ e1, rel @ e2], axis=1)  # (N, 2)
        near = ((t > t_range[0]) & (t < t_range[1]) & (np.linalg.norm(q, axis=1) < reach_m)
                & (owner == index))
        n_slabs = max(1, int(length * (t_range[1] - t_range[0]) / slab_m))
        edges_t = np.linspace(t_range[0], t_range[1], n_slabs + 1)
        for k in range(n_slabs):
            sel = np.nonzero(near & (t >= edges_t[k]) & (t < edges_t[k + 1]))[0]
            if len(sel) < 12:
                continue
            pts = q[sel]
            try:
                ch = ConvexHull(pts)
            except QhullError:
                continue
            poly = pts[ch.vertices]
            seg = np.roll(poly, -1, axis=0) - poly
            seg_len = np.linalg.norm(seg, axis=1)
            long = seg_len >= min_edge_m
            if long.sum() < 6:
                continue
            nrm = np.stack([seg[:, 1], -seg[:, 0]], axis=1) / seg_len[:, None]
            nrm = np.where((np.einsum("ij,ij->i", nrm, poly - pts.mean(0)) < 0)[:, None],
                           -nrm, nrm)  # outward
            off = np.einsum("ij,ij->i", nrm, poly)
            fit = _fit_inscribed_ellipse(nrm, off, seg_len, long,
                                         circle=limb.shape == "circle")
            if fit is None:
                continue
            c, A = fit
            ev = np.linalg.eigvalsh(A)
            if np.sqrt(ev[1] / ev[0]) > max_aspect or np.sqrt(ev[1]) > radius_m:
                continue
            Ainv = np.linalg.inv(A)
            tc = 0.5 * (edges_t[k] + edges_t[k + 1])
            fade = np.clip(min(tc - t_range[0], t_range[1] - tc) * length / fade_m, 0.0, 1.0)
            fade = fade * fade * (3 - 2 * fade)
            # radius of the ellipse along each vertex's ray from the centre
            cur = v[sel] - a
            qc = np.stack([cur @ e1, cur @ e2], axis=1) - c
            r_now = np.linalg.norm(qc, axis=1)
            with np.errstate(invalid="ignore", divide="ignore"):
                dirs = qc / r_now[:, None]
                r_ell = 1.0 / np.sqrt(np.einsum("ij,jk,ik->i", dirs, Ainv, dirs))
            r_new = np.where(np.isfinite(r_ell) & (r_ell < r_now) & (r_now < max_spread * r_ell),
                             r_now + fade * (r_ell - r_now), r_now)
            q_new = c + dirs * r_new[:, None]
            axial = cur @ u
            new = a + axial[:, None] * u + q_new[:, :1] * e1 + q_new[:, 1:] * e2
            ok = np.all(np.isfinite(new), axis=1)
            moved += int(np.sum(ok & (r_new < r_now - 1e-4)))
            v[sel[ok]] = new[ok]
    return v, moved
