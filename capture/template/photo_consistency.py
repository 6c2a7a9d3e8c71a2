"""Photo-consistency along the normals: where the cameras' images agree on the surface.

For every vertex, candidate points ``p + d n`` for ``d`` in a range of offsets along the normal
carry a small patch in the tangent plane, bent with the surface's mean curvature
(:func:`mean_curvature`); the patch is projected into the best-facing camera that sees the
vertex (reference) and up to ``n_neighbors`` others, and scored by the mean zero-normalised
cross-correlation (NCC) of the grey values (:func:`photo_offsets`). A vertex accepts the best
``d`` only where that score is high and clearly better than staying put; the gate's thresholds
are :class:`~capture.template.surface_refinement.RefineConfig`'s. :class:`ImageStack` holds the
cameras' grey canvases and tells which camera sees which vertex.

Shapes: N vertices, C cameras, K candidate offsets, P patch samples, S camera slots.
"""

from __future__ import annotations

from typing import TYPE_CHECKING

import cv2
import numpy as np
from scipy import sparse

from capture.template.hull import UndistortedView, depth_maps, sample_bilinear32
from rig.camera import Camera
from rig.mesh.triangle_mesh import mesh_laplacian

if TYPE_CHECKING:  # the config's home imports this module
    from capture.template.surface_refinement import RefineConfig


class ImageStack:
    """Grey-level canvases of the cameras (distortion removed, see ``UndistortedView``)."""

    def __init__(self, cameras: list[Camera], images: list[np.ndarray]) -> None:
        self.cameras = cameras
        self.views = [UndistortedView(c) for c in cameras]
        self.grey = []
        for view, img in zip(self.views, images, strict=True):
            g = cv2.cvtColor(img, cv2.COLOR_RGB2GRAY).astype(np.float32) / 255.0
            self.grey.append(view.warp(g))
        self.centers = np.stack([c.center_world for c in cameras])  # (C, 3)

    def depth_maps(self, vertices: np.ndarray, faces: np.ndarray) -> list[np.ndarray]:
        """Rendered camera depth ``(H', W')`` of the mesh on each canvas (inf where empty)."""
        return depth_maps(self.views, vertices, faces)

    def visibility(self, vertices: np.ndarray, normals: np.ndarray, faces: np.ndarray,
                   max_angle_deg: float, tol_m: float = 0.006) -> np.ndarray:
        """``(C, N)`` cosine of the view angle where camera c sees vertex i unoccluded, else 0."""
        depth = self.depth_maps(vertices, faces)
        cos_max = np.cos(np.radians(max_angle_deg))
        out = np.zeros((len(self.views), len(vertices)), dtype=np.float32)
        for c, (view, dmap) in enumerate(zip(self.views, depth, strict=True)):
            uv, z = view.project(vertices)
            inside = view.inside(uv)
            ij = np.rint(uv[inside]).astype(np.int64)
            # the nearest 3x3 minimum is robust to the rasteriser's half-pixel coverage rule
            dmin = cv2.erode(dmap, np.ones((3, 3), np.uint8))
            ok = np.zeros(len(vertices), dtype=bool)
            ok[inside] = z[inside] <= dmin[ij[:, 1], ij[:, 0]] + tol_m
            to_cam = self.centers[c] - vertices
            to_cam /= np.linalg.norm(to_cam, axis=1, keepdims=True)
            cos = np.einsum("ij,ij->i", normals, to_cam)
            out[c] = np.where(ok & (cos > cos_max), cos, 0.0)
        return out


def _tangent_basis(n: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit tangents ``(N, 3)`` orthogonal to unit normals ``n (N, 3)``."""
    helper = np.where(np.abs(n[:, 2:3]) < 0.9, np.array([[0.0, 0.0, 1.0]]),
                      np.array([[1.0, 0.0, 0.0]]))
    t1 = np.cross(n, helper)
    t1 /= np.maximum(np.linalg.norm(t1, axis=1, keepdims=True), 1e-12)
    return t1, np.cross(n, t1)


def _ncc(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """NCC over the last axis; NaN where either patch is flat."""
    a = a - a.mean(axis=-1, keepdims=True)
    b = b - b.mean(axis=-1, keepdims=True)
    den = np.sqrt((a * a).sum(axis=-1) * (b * b).sum(axis=-1))
    with np.errstate(invalid="ignore", divide="ignore"):
        return np.where(den > 1e-6, (a * b).sum(axis=-1) / den, np.nan)


def _project_patches(view: UndistortedView, centres: np.ndarray, offsets: np.ndarray
                     ) -> np.ndarray:
    """Canvas pixels ``(m, K, P, 2)`` of the patch samples ``centres[:, k] + offsets[:, p]``
    (``centres (m, K, 3)``, ``offsets (m, P, 3)``, world): the centres and offsets are taken to
    the camera frame once each, the samples are their sums (float32: far below a pixel)."""
    R, t, K = view.R, view.t, view.K
    c = (centres @ R.T + t).astype(np.float32)  # (m, K, 3)
    o = (offsets @ R.T).astype(np.float32)  # (m, P, 3)
    X = c[:, :, None, :] + o[:, None, :, :]  # (m, K, P, 3)
    z = X[..., 2]
    front = z > 1e-6
    zi = np.divide(1.0, z, out=np.zeros_like(z), where=front)
    uv = np.empty(X.shape[:-1] + (2,), dtype=np.float32)
    uv[..., 0] = np.where(front, K[0, 0] * X[..., 0] * zi + K[0, 2], -1e6)
    uv[..., 1] = np.where(front, K[1, 1] * X[..., 1] * zi + K[1, 2], -1e6)
    return uv


def _choose_cameras(vis: np.ndarray, n_neighbors: int) -> np.ndarray:
    """``(N, 1 + n_neighbors)`` camera per slot (reference first, best facing), -1 if none."""
    order = np.argsort(-vis, axis=0)  # (C, N) cameras by decreasing cosine
    take = order[:1 + n_neighbors].T.copy()  # (N, S)
    good = np.take_along_axis(vis.T, take, axis=1) > 0
    take[~good] = -1
    return take


def photo_offsets(stack: ImageStack, vertices: np.ndarray, normals: np.ndarray,
                  vis: np.ndarray, offsets: np.ndarray, config: RefineConfig,
                  chunk: int = 3000, *, curvature: np.ndarray | None = None,
                  active: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
    """Best offset along the normal ``(N,)`` metres and its weight ``(N,)`` (0 = rejected).

    Args:
        offsets: ``(K,)`` candidate offsets, sorted; 0 must be among them.
        curvature: ``(N,)`` mean curvature (1/m, positive where convex,
            :func:`mean_curvature`); the patches follow it (planar without).
        active: ``(N,)`` bool, the vertices to search (the others get weight 0).
    """
    cfg = config
    n = len(vertices)
    # a vertex seen by fewer cameras than the gate asks for cannot pass it: skip it
    searchable = np.sum(vis > 0, axis=0) >= 1 + cfg.min_ncc_views
    if active is not None:
        searchable &= np.asarray(active, dtype=bool)
    if not searchable.all():
        idx = np.nonzero(searchable)[0]
        d_s, w_s = photo_offsets(stack, vertices[idx], normals[idx], vis[:, idx], offsets, cfg,
                                 chunk, curvature=None if curvature is None else curvature[idx])
        d, w = np.zeros(n), np.zeros(n)
        d[idx], w[idx] = d_s, w_s
        return d, w
    cams = _choose_cameras(vis, cfg.n_neighbors)  # (N, S)
    t1, t2 = _tangent_basis(normals)
    half = cfg.patch_size // 2
    grid = np.arange(-half, half + 1, dtype=np.float64)
    gi, gj = (g.reshape(-1) for g in np.meshgrid(grid, grid, indexing="ij"))  # (P,)
    k0 = int(np.argmin(np.abs(offsets)))
    best = np.zeros(n)
    weight = np.zeros(n)
    for s in range(0, n, chunk):
        sl = slice(s, min(s + chunk, n))
        m = sl.stop - sl.start
        ref = cams[sl, 0]
        # the patch spacing: patch_spacing_px pixels of the reference camera at the vertex
        depth = np.full(m, np.nan)
        for c in np.unique(ref[ref >= 0]):
            sel = ref == c
            _, z = stack.views[c].project(vertices[sl][sel])
            depth[sel] = z / stack.views[c].K[0, 0]
        spacing = cfg.patch_spacing_px * np.nan_to_num(depth, nan=0.002)  # (m,)
        centre = vertices[sl][:, None, :] + offsets[None, :, None] * normals[sl][:, None, :]
        off = spacing[:, None, None] * (gi[None, :, None] * t1[sl][:, None, :]
                                        + gj[None, :, None] * t2[sl][:, None, :])  # (m, P, 3)
        if curvature is not None:
            # bend the patch with the surface: a planar patch on a convex surface stands out
            # of it at its corners and biases the optimum inwards by its mean height
            sag = -0.5 * curvature[sl][:, None] * spacing[:, None] ** 2 * (gi * gi + gj * gj)
            off = off + sag[:, :, None] * normals[sl][:, None, :]
        # samples per slot: (S, m, K, P)
        samples = np.full((cams.shape[1], m, len(offsets), len(gi)), np.nan, dtype=np.float32)
        for slot in range(cams.shape[1]):
            cs = cams[sl, slot]
            for c in np.unique(cs[cs >= 0]):
                sel = np.nonzero(cs == c)[0]
                uv = _project_patches(stack.views[c], centre[sel], off[sel])
                val = sample_bilinear32(stack.grey[c], uv.reshape(-1, 2), border=np.nan)
                samples[slot, sel] = val.reshape(len(sel), len(offsets), len(gi))
        scores = np.stack([_ncc(samples[0], samples[slot])
                           for slot in range(1, cams.shape[1])])  # (S-1, m, K)
        with np.errstate(invalid="ignore"):
            counted = np.sum(np.isfinite(scores), axis=0)
            score = np.where(counted > 0, np.nansum(scores, axis=0) / np.maximum(counted, 1),
                             np.nan)  # (m, K)
        filled = np.nan_to_num(score, nan=-1.0)
        kb = np.argmax(filled, axis=1)
        sb = filled[np.arange(m), kb]
        s0 = filled[:, k0]
        # parabolic refinement of the peak between its neighbours
        km, kp = np.clip(kb - 1, 0, len(offsets) - 1), np.clip(kb + 1, 0, len(offsets) - 1)
        ym, yp = filled[np.arange(m), km], filled[np.arange(m), kp]
        den = ym - 2.0 * sb + yp
        with np.errstate(invalid="ignore", divide="ignore"):
            shift = np.where((den < 0) & (km != kb) & (kp != kb), 0.5 * (ym - yp) / den, 0.0)
        step = offsets[1] - offsets[0] if len(offsets) > 1 else 0.0
        d = offsets[kb] + np.clip(shift, -0.5, 0.5) * step
        # gate: a confident, clearly better, interior optimum seen by two or more cameras
        ok = ((sb >= cfg.min_ncc) & (sb - s0 >= cfg.min_gain)
              & (counted[np.arange(m), kb] >= cfg.min_ncc_views)
              & (kb > 0) & (kb < len(offsets) - 1))
        keep0 = (s0 >= cfg.min_ncc) & (counted[:, k0] >= cfg.min_ncc_views) & ~ok  # confirmed
        best[sl] = np.where(ok, d, 0.0)
        weight[sl] = np.where(ok, np.clip(sb, 0, 1), np.where(keep0, 0.5 * s0, 0.0))
    return best, weight


def mean_curvature(vertices: np.ndarray, faces: np.ndarray, normals: np.ndarray, *,
                   rounds: int = 3, max_curvature: float = 50.0) -> np.ndarray:
    """``(N,)`` mean curvature H (1/m, positive where convex), smoothed over a few rings.

    For a vertex with neighbours at edge vectors e_j on a surface of mean curvature H, the
    umbrella vector's normal part is ``mean_j e_j . n = -H mean_j |e_j|^2 / 2`` (the normal
    curvature averages to H over evenly spread directions). The estimate is averaged over
    ``rounds`` rings (marching-cubes facets and edges alias at one ring) and clipped to
    ``+-max_curvature`` (radius 2 cm: fingers are thinner than the patches anyway).
    """
    L = mesh_laplacian(len(vertices), faces)
    deg = L.diagonal()
    adj = (sparse.diags(deg) - L).tocsr()
    umbrella = (adj @ vertices) / deg[:, None] - vertices  # (N, 3)
    e2 = (adj @ np.einsum("ij,ij->i", vertices, vertices) - 2 * np.einsum(
        "ij,ij->i", adj @ vertices, vertices)) / deg + np.einsum("ij,ij->i", vertices, vertices)
    H = -2.0 * np.einsum("ij,ij->i", umbrella, normals) / np.maximum(e2, 1e-12)
    H = np.clip(H, -max_curvature, max_curvature)
    avg = sparse.diags(1.0 / (deg + 1.0)) @ (adj + sparse.identity(len(vertices)))
    for _ in range(rounds):
        H = avg @ H
    return H
