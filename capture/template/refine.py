"""Refine the silhouette-consistent hull towards the true surface.

The visual hull is an outer bound: the true surface lies on or inside it, and is far inside
where no silhouette touches it (across the top and bottom of horizontal arms, in concavities,
under a skirt). The steps, each used only where it is reliable (field notes Sec. 4: ungated
photo-consistency made things worse):

1. **Limb prior** (:func:`limb_prior`): limbs keep uncarved corners in their hull
   cross-sections (arms and hands seen side-on by a horizontal ring, the legs between each other
   and under a skirt). Per slab along each :class:`LimbAxis` the circle or ellipse tangent to the
   section polygon's silhouette sides replaces the corners.
2. **Hem closing** (:func:`close_hems`): the underside of a skirt is seen by no camera; the
   hull's wedge of uncarved space there is lifted to the hem's height, measured from the
   silhouettes (:func:`rim_height`).
3. **Photo-consistency along normals** (:func:`photo_offsets`). For every other vertex,
   candidate points ``p + d n`` for ``d`` in ``[-search_in, +search_out]`` carry a small patch
   in the tangent plane, bent with the surface's mean curvature (:func:`mean_curvature`); the
   patch is projected into the best-facing camera that sees the vertex (reference) and up to
   ``n_neighbors`` others, and scored by the mean zero-normalised cross-correlation (NCC) of the
   grey values. A vertex accepts the best ``d`` only where that score is high (``min_ncc``) and
   clearly better than staying put (``min_gain``). Thin parts (hands, toes: curvature above
   ``max_photo_curvature``) keep the hull's position.
4. **Sparse COLMAP points** (:func:`sparse_offsets`): a triangulated point within
   ``sparse_radius_m`` of a vertex's normal line gives that vertex a measured offset.
5. A smooth offset field (:func:`smooth_offsets`) is fitted to the accepted measurements
   (weighted data term plus a graph Laplacian, two robust re-weightings); vertices without
   measurements follow their neighbours, the priors' vertices hold still. Vertices move inward
   only (at most ``search_out`` outward), so the result stays silhouette-consistent.

Shapes: N vertices, T triangles, C cameras, K candidate offsets, P patch samples.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import cv2
import numpy as np
from scipy import sparse
from scipy.sparse.linalg import splu
from scipy.spatial import cKDTree

from capture.template.hull import UndistortedView, depth_maps, sample_bilinear32
from rig.camera import Camera
from rig.mesh.ops import vertex_normals


@dataclass
class RefineConfig:
    """How :func:`refine_surface` moves the hull."""

    search_in_m: float = 0.03
    """Deepest inward offset tried along the normal."""
    search_out_m: float = 0.002
    """Largest outward offset (the hull is an outer bound up to mask noise)."""
    step_m: float = 0.0015
    """Spacing of the candidate offsets (the best one is refined by a parabola)."""
    patch_size: int = 5
    """Patch samples per side (odd)."""
    patch_spacing_px: float = 1.0
    """Patch sample spacing, in reference-camera pixels at the vertex."""
    n_neighbors: int = 3
    """Cameras compared with the reference camera."""
    max_view_angle_deg: float = 72.0
    """Cameras seeing the surface more obliquely than this are not used."""
    min_ncc: float = 0.8
    """Accept a vertex's best offset only when its mean NCC reaches this."""
    min_gain: float = 0.02
    """... beats the NCC of the current position by this much ..."""
    min_ncc_views: int = 3
    """... and that many other cameras took part (one or two pairs give false peaks on
    stripes and at grazing views)."""
    iterations: int = 2
    """Search rounds; later rounds search ``+-second_search_m`` around the moved surface."""
    second_search_m: float = 0.006
    """Search half-range of the later rounds."""
    smoothness: float = 0.5
    """Laplacian weight of the offset field (larger is smoother)."""
    sparse_radius_m: float = 0.006
    """A sparse point counts for a vertex within this distance of its normal line."""
    sparse_weight: float = 2.0
    """Data weight of a sparse-point offset (photo offsets weigh their NCC gain, <= 1)."""
    bend_patches: bool = True
    """Bend the patches with the surface's mean curvature (:func:`mean_curvature`); planar
    patches found the simulated subject's true surface 0.1-0.7 mm too deep (more on thinner
    parts and with larger patches); bent ones about half as deep."""
    max_photo_curvature: float | None = 25.0
    """Vertices whose mean curvature exceeds this (1/m; 25 = a 4 cm radius: hands, feet) keep
    the hull's position; ``None`` refines everywhere."""
    min_observing_cameras: int = 2
    """A vertex seen by fewer cameras (within the view angle) counts as unobserved."""


@dataclass
class RefineStats:
    """What :func:`refine_surface` did."""

    n_vertices: int
    n_limb: int
    """Vertices moved by the limb prior."""
    n_hem: int
    """Vertices lifted to a hem plane."""
    n_photo_accepted: int
    """Vertices whose photo-consistency offset passed the gate (last round)."""
    n_sparse: int
    """Vertices with a sparse-point measurement."""
    n_unobserved: int
    """Vertices seen by fewer than ``min_observing_cameras`` cameras."""
    mean_offset_mm: float
    """Mean inward displacement over all vertices."""
    elapsed_s: float


# ----------------------------------------------------------------------------------------------
# cameras, images, visibility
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


# ----------------------------------------------------------------------------------------------
# 1. photo-consistency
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


# ----------------------------------------------------------------------------------------------
# 2. sparse points
def sparse_offsets(points: np.ndarray, vertices: np.ndarray, normals: np.ndarray,
                   config: RefineConfig) -> tuple[np.ndarray, np.ndarray]:
    """Offsets ``(N,)`` along the normals measured by sparse points, and their counts ``(N,)``."""
    cfg = config
    out = np.zeros(len(vertices))
    count = np.zeros(len(vertices))
    if len(points) == 0:
        return out, count
    tree = cKDTree(vertices)
    reach = cfg.search_in_m + cfg.sparse_radius_m
    for pi, nb in enumerate(tree.query_ball_point(points, reach)):
        if not nb:
            continue
        nb = np.asarray(nb)
        rel = points[pi] - vertices[nb]
        d = np.einsum("ij,ij->i", rel, normals[nb])
        tang = np.linalg.norm(rel - d[:, None] * normals[nb], axis=1)
        ok = (tang < cfg.sparse_radius_m) & (d <= cfg.search_out_m) & (d >= -cfg.search_in_m)
        out[nb[ok]] += d[ok]
        count[nb[ok]] += 1
    with np.errstate(invalid="ignore"):
        out = np.where(count > 0, out / np.maximum(count, 1), 0.0)
    return out, count


# ----------------------------------------------------------------------------------------------
# 3. smooth offset field
def mesh_laplacian(n_vertices: int, faces: np.ndarray) -> sparse.csr_matrix:
    """Uniform graph Laplacian ``(N, N)``: degree minus adjacency."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    a = sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_vertices,) * 2)
    a = ((a + a.T) > 0).astype(np.float64).tocsr()
    return (sparse.diags(np.asarray(a.sum(axis=1)).ravel()) - a).tocsr()


def smooth_offsets(offsets: np.ndarray, weights: np.ndarray, laplacian: sparse.csr_matrix,
                   smoothness: float, *, rounds: int = 2, outlier_m: float = 0.004
                   ) -> np.ndarray:
    """The smooth field ``(N,)`` minimising ``sum w (x - d)^2 + smoothness x^T L x``.

    Vertices without data get a tiny weight towards 0 (no move). Measurements farther than
    ``outlier_m`` from the fitted field lose their weight in the next round.
    """
    w = np.asarray(weights, dtype=np.float64).copy()
    floor = 1e-3
    x = np.zeros_like(offsets)
    for _ in range(rounds + 1):
        ww = np.maximum(w, floor)
        A = sparse.diags(ww) + smoothness * laplacian
        # symmetric positive definite: SuperLU's symmetric mode is about twice as fast
        lu = splu(A.tocsc(), permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True})
        x = lu.solve(ww * np.where(w > 0, offsets, 0.0))
        w = np.where(np.abs(x - offsets) > outlier_m, 0.0, w)
    return x


# ----------------------------------------------------------------------------------------------
def rim_height(field, rim: np.ndarray, centre: np.ndarray, *, inset_m: float = 0.006,
               above_m: float = 0.015, below_m: float = 0.04, step_m: float = 0.0005
               ) -> float | None:
    """Height of a hem from the silhouettes: where the hull's wall ends below its rim.

    The rim vertices ``rim (R, 3)`` sit on the hull's outer wall at the hem, whose height
    marching cubes rounds to the voxel grid (up to a voxel too high). Along a vertical line
    ``inset_m`` inside the wall (towards ``centre (2,)``), the hull field ``field``
    (:class:`~capture.template.hull.SilhouetteField`) changes sign where the camera facing the
    wall sees past the hem; the crossing, linearly interpolated, is that azimuth's hem height.
    Where a leg stands behind the hem in that camera the crossing lies lower (nothing carves
    below the hem there), so the median over the rim is used. ``None`` if too few crossings.
    """
    h = rim[:, :2] - centre
    h /= np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-9)
    dz = np.arange(above_m, -below_m - 1e-9, -step_m)  # (S,) top down
    pts = np.repeat(rim[:, None, :], len(dz), axis=1)  # (R, S, 3)
    pts[..., :2] -= inset_m * h[:, None, :]
    pts[..., 2] += dz[None, :]
    F = field(pts.reshape(-1, 3)).reshape(len(rim), len(dz))
    inside = F > 0
    first_out = np.argmax(~inside, axis=1)  # (R,) first sample below the wall's end
    ok = inside[:, 0] & (first_out > 0)
    if ok.sum() < max(5, len(rim) // 4):
        return None
    r = np.nonzero(ok)[0]
    j = first_out[r]
    f0, f1 = F[r, j - 1], F[r, j]
    z0, z1 = pts[r, j - 1, 2], pts[r, j, 2]
    return float(np.median(z0 + (z1 - z0) * f0 / (f0 - f1)))


def close_hems(vertices: np.ndarray, faces: np.ndarray, unobserved: np.ndarray,
               normals: np.ndarray, *, min_extent_m: float = 0.15,
               max_normal_z: float = -0.6, field=None) -> tuple[np.ndarray, int]:
    """Close the unseen underside of a skirt or dress by the horizontal plane of its hem.

    A ring of cameras above the hem never sees under it, so the hull there is a wedge of
    uncarved space reaching down to where the legs become visible. Each connected unobserved
    region that faces the floor (mean normal z below ``max_normal_z``) and is wide
    (``min_extent_m`` across in x and y, unlike the underside of an arm) is lifted to the height
    of its outer rim (the observed vertices bordering it on the outside): with the hull's
    ``field``, the silhouettes' hem height there (:func:`rim_height`), else the rim vertices'
    median height (marching cubes rounds it up to a voxel high: 5 mm on the simulated skirt).
    Returns ``(vertices (N, 3), number of vertices lifted)``.
    """
    from scipy.sparse import csgraph

    v = np.asarray(vertices, dtype=np.float64).copy()
    un = np.asarray(unobserved, dtype=bool)
    L = mesh_laplacian(len(v), faces)
    adj = (sparse.diags(L.diagonal()) - L).tocsr()
    sub = adj[un][:, un]
    n_comp, labels = csgraph.connected_components(sub, directed=False)
    idx = np.nonzero(un)[0]
    lifted = 0
    for k in range(n_comp):
        comp = idx[labels == k]
        if len(comp) < 20 or normals[comp, 2].mean() > max_normal_z:
            continue
        ext = v[comp, :2].max(axis=0) - v[comp, :2].min(axis=0)
        if ext.min() < min_extent_m:
            continue
        ring = np.unique(adj[comp].indices)
        ring = ring[~un[ring]]
        if len(ring) == 0:
            continue
        centre = v[comp, :2].mean(axis=0)
        rad = np.linalg.norm(v[ring, :2] - centre, axis=1)
        outer = ring[rad >= np.percentile(rad, 60)]
        z_cap = rim_height(field, v[outer], centre) if field is not None else None
        if z_cap is None:
            z_cap = float(np.median(v[outer, 2]))
        low = comp[v[comp, 2] < z_cap]
        v[low, 2] = z_cap
        lifted += len(low)
    return v, lifted


# ----------------------------------------------------------------------------------------------
# limbs seen side-on by a horizontal ring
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


def refine_surface(vertices: np.ndarray, faces: np.ndarray, stack: ImageStack,
                   sparse_points: np.ndarray | None = None,
                   limb_axes: list[LimbAxis | tuple[np.ndarray, np.ndarray]] | None = None,
                   config: RefineConfig | None = None, *, field=None
                   ) -> tuple[np.ndarray, RefineStats]:
    """Move the hull's vertices towards the true surface (see the module doc).

    Order: limbs (:func:`limb_prior`, needs ``limb_axes``), skirt hems (:func:`close_hems`),
    then photo-consistency and sparse points (:func:`photo_offsets`, :func:`sparse_offsets`,
    :func:`smooth_offsets`) with the vertices set by the two priors, and those of thin parts,
    held in place.

    Args:
        vertices: ``(N, 3)`` hull vertices (a closed mesh with ``faces (T, 3)``).
        stack: the cameras' grey images.
        sparse_points: ``(P, 3)`` triangulated points (optional).
        limb_axes: the limbs for the limb prior (``capture.template.character.limb_axes``);
            a bare ``(start (3,), end (3,))`` pair is a round limb.
        field: the hull's :class:`~capture.template.hull.SilhouetteField`; with it the hem
            heights come from the silhouettes (:func:`rim_height`), else from the hull's rim.
    Returns:
        ``(vertices (N, 3), stats)``; faces are unchanged.
    """
    cfg = config or RefineConfig()
    t0 = time.perf_counter()
    hull = np.asarray(vertices, dtype=np.float64)
    v = hull.copy()
    n_limb = 0
    if limb_axes:
        v, n_limb = limb_prior(v, hull, limb_axes)
    n = vertex_normals(v, faces)
    vis = stack.visibility(v, n, faces, cfg.max_view_angle_deg)
    unobserved = np.sum(vis > 0, axis=0) < cfg.min_observing_cameras
    v, n_hem = close_hems(v, faces, unobserved, n, field=field)
    locked = np.linalg.norm(v - hull, axis=1) > 1e-4
    if cfg.max_photo_curvature is not None:
        # thin parts (fingers, hands, toes): the patches are as wide as the part itself and
        # their optimum lies millimetres inside; the hull is the better estimate there
        n = vertex_normals(v, faces)
        locked |= mean_curvature(v, faces, n) > cfg.max_photo_curvature
    L = mesh_laplacian(len(v), faces)
    total = np.zeros(len(v))
    n_acc = n_sp = 0
    for it in range(cfg.iterations):
        n = vertex_normals(v, faces)
        vis = stack.visibility(v, n, faces, cfg.max_view_angle_deg)
        if it == 0:
            lo, hi = -cfg.search_in_m, cfg.search_out_m
        else:
            lo, hi = -cfg.second_search_m, min(cfg.second_search_m,
                                               cfg.search_out_m - total.min())
        k = np.arange(np.floor(lo / cfg.step_m), np.ceil(hi / cfg.step_m) + 1) * cfg.step_m
        curv = mean_curvature(v, faces, n) if cfg.bend_patches else None
        d, w = photo_offsets(stack, v, n, vis, k, cfg, curvature=curv, active=~locked)
        if sparse_points is not None and len(sparse_points):
            ds, cnt = sparse_offsets(np.asarray(sparse_points), v, n, cfg)
            has = cnt > 0
            n_sp = int(has.sum())
            d = np.where(has, ds, d)
            w = np.where(has, cfg.sparse_weight, w)
        # the priors' vertices stay where the priors put them
        d = np.where(locked, 0.0, d)
        w = np.where(locked, 1.0, w)
        n_acc = int(np.sum((w > 0) & (d != 0)))
        x = smooth_offsets(d, w, L, cfg.smoothness)
        # stay silhouette-consistent: never further out than search_out from the hull
        x = np.minimum(x, cfg.search_out_m - total)
        v += x[:, None] * n
        total += x
    moved = np.linalg.norm(v - hull, axis=1)
    return v, RefineStats(len(v), n_limb, n_hem, n_acc, n_sp, int(unobserved.sum()),
                          float(moved.mean() * 1000.0), time.perf_counter() - t0)
