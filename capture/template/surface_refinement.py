"""Refine the silhouette-consistent hull towards the true surface.

The visual hull is an outer bound: the true surface lies on or inside it, and is far inside
where no silhouette touches it (across the top and bottom of horizontal arms, in concavities,
under a skirt). The steps, each used only where it is reliable (docs/implementation-notes.md
Sec. 3: ungated photo-consistency made things worse):

1. **Limb prior** (:mod:`capture.template.limb_prior`): limbs keep uncarved corners in their
   hull cross-sections (arms and hands seen side-on by a horizontal ring, the legs between each
   other and under a skirt). Per slab along each :class:`LimbAxis` the circle or ellipse tangent
   to the section polygon's silhouette sides replaces the corners.
2. **Hem closing** (:mod:`capture.template.hem_closing`): the underside of a skirt is seen by no
   camera; the hull's wedge of uncarved space there is lifted to the hem's height, measured from
   the silhouettes.
3. **Photo-consistency along normals** (:mod:`capture.template.photo_consistency`). For every
   other vertex, candidate points ``p + d n`` for ``d`` in ``[-search_in, +search_out]`` carry a
   small patch in the tangent plane, bent with the surface's mean curvature; the patch is
   projected into the best-facing camera that sees the vertex (reference) and up to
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

import numpy as np
from scipy import sparse
from scipy.sparse.linalg import splu
from scipy.spatial import cKDTree

from capture.template.hem_closing import close_hems
from capture.template.limb_prior import LimbAxis, limb_prior
from capture.template.photo_consistency import ImageStack, mean_curvature, photo_offsets
from rig.mesh.triangle_mesh import mesh_laplacian, vertex_normals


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
    limb_prior: bool = True
    """Step 1, the limb prior. The three switches are on in every build; they are there to
    measure what each step contributes (``bench/bench_template.py --steps``)."""
    hem_closing: bool = True
    """Step 2, the hem closing."""
    photo_consistency: bool = True
    """Step 3, the photo-consistency offsets; off, only sparse points (step 4) move the surface."""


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
    if limb_axes and cfg.limb_prior:
        v, n_limb = limb_prior(v, hull, limb_axes)
    n = vertex_normals(v, faces)
    vis = stack.visibility(v, n, faces, cfg.max_view_angle_deg)
    unobserved = np.sum(vis > 0, axis=0) < cfg.min_observing_cameras
    n_hem = 0
    if cfg.hem_closing:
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
    has_sparse = sparse_points is not None and len(sparse_points) > 0
    for it in range(cfg.iterations if cfg.photo_consistency or has_sparse else 0):
        n = vertex_normals(v, faces)
        vis = stack.visibility(v, n, faces, cfg.max_view_angle_deg)
        if it == 0:
            lo, hi = -cfg.search_in_m, cfg.search_out_m
        else:
            lo, hi = -cfg.second_search_m, min(cfg.second_search_m,
                                               cfg.search_out_m - total.min())
        k = np.arange(np.floor(lo / cfg.step_m), np.ceil(hi / cfg.step_m) + 1) * cfg.step_m
        curv = mean_curvature(v, faces, n) if cfg.bend_patches else None
        if cfg.photo_consistency:
            d, w = photo_offsets(stack, v, n, vis, k, cfg, curvature=curv, active=~locked)
        else:
            d, w = np.zeros(len(v)), np.zeros(len(v))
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
