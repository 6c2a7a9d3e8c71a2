"""The non-rigid silhouette loss (paper Eq. 11) with LiveCap's directional weighting.

``L_sil(V) = sum_c sum_{i in B_c} rho_c,i D_c(pi_c(V_i))^2``: the distance-transform image of
camera c sampled bilinearly at the projected boundary vertices.

Distance images (paper Sec. 4) are crops of the full image, resized to e.g. 350 x 350; a
per-sample, per-camera affine map ``u_dt = scale * u_image + offset`` (each of x, y) takes image
pixels into DT pixels (:func:`crop_affine` builds it from a crop box). Sampling follows the
pixel convention (docs/conventions.md): the centre of DT pixel (i, j) is at (i, j), so the
normalised grid is ``2 u / (W - 1) - 1`` with ``grid_sample(align_corners=True)``; outside the
image the border value is used.

Directional weighting rho (LiveCap, Habermann et al. 2019, "guides the gradient in D"). The rule
used here: let ``n`` be the vertex normal projected into the DT image (the outward normal of the
mesh's 2D contour at the vertex) and ``g`` the gradient of D there (central differences). Then

    rho = 1                if n . g >= 0 (or g = 0),   rho = ``opposing_weight`` (0) otherwise.

Why: D grows away from the image silhouette, so ``g`` is the image contour's outward direction.
A model contour point matched to the nearest silhouette point is a plausible correspondence only
when both contours face the same way. When the mesh overshoots the silhouette (the usual case,
``n . g > 0``) the vertex is pulled back onto it. When ``n . g < 0`` the nearest silhouette lies
*beyond* the vertex's own outward normal: it belongs to a contour facing the other way (the far
side of a neighbouring limb, or the far side of the same limb when the model limb sits beside the
image limb); following D there drags the surface across the background onto the wrong side -
the wrong mesh-to-image assignments the paper warns about - while the vertices on the correctly
facing side already pull the part the right way. The rule is the usual normal-compatibility test
of contour matching. It also holds for signed distance images (negative inside the silhouette,
whose gradient is again the outward direction), which additionally pull a too-thin model
outwards. The opposite sign ("rho = 1 when the normal points the way the distance
decreases") would, with the paper's D (zero on the foreground), switch off exactly the
overshooting vertices, the only ones with a non-zero D. rho is computed without
gradient (a weight, like the boundary set).
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np
import torch
import torch.nn.functional as F
from torch import Tensor

from deepcap.layers.checks import check_tensor
from deepcap.layers.tensor_geometry import mat_vec, vertex_normals
from deepcap.layers.visibility import RasterMethod, boundary_vertices, coverage_mask
from rig.errors import ConfigError, ShapeError
from rig.geometry.torch_ops import CameraTensors, project_points, world_to_camera

OPPOSING_WEIGHT = 0.0
"""rho of boundary vertices whose normal opposes the DT gradient (see the module doc)."""


def crop_affine(x0: Tensor, y0: Tensor, crop_width: Tensor, crop_height: Tensor,
                dt_size: tuple[int, int] = (350, 350)) -> tuple[Tensor, Tensor]:
    """The image -> DT pixel map of a crop box resized to ``dt_size`` (width, height).

    A crop starting at pixel ``(x0, y0)`` (the top-left pixel's centre) of ``crop_width`` x
    ``crop_height`` pixels, resized like ``cv2.resize``: ``u_dt = s (u - x0 + 0.5) - 0.5`` with
    ``s = dt_width / crop_width`` (docs/conventions.md).

    Args: tensors of any common shape ``S`` (e.g. (B, C)).
    Returns:
        ``scale`` (*S, 2) and ``offset`` (*S, 2).
    """
    sx = dt_size[0] / crop_width
    sy = dt_size[1] / crop_height
    scale = torch.stack([sx, sy], dim=-1)
    offset = torch.stack([sx * (0.5 - x0) - 0.5, sy * (0.5 - y0) - 0.5], dim=-1)
    return scale, offset


def project_to_dt(vertices: Tensor, cams: CameraTensors, scale: Tensor, offset: Tensor
                  ) -> Tensor:
    """World vertices (B, N, 3) into every camera, or points (B, C, M, 3) chosen per camera,
    -> DT pixels (B, C, N or M, 2) with scale, offset (B, C, 2)."""
    if vertices.dim() == 4:
        check_tensor(vertices, (None, len(cams), None, 3), "vertices", like=cams.K)
    else:
        check_tensor(vertices, (None, None, 3), "vertices", like=cams.K)
        vertices = vertices.unsqueeze(1)
    B = vertices.shape[0]
    check_tensor(scale, (B, len(cams), 2), "scale", like=cams.K)
    check_tensor(offset, (B, len(cams), 2), "offset", like=cams.K)
    uv = project_points(vertices, cams)  # (B, C, N, 2)
    return uv * scale.unsqueeze(-2) + offset.unsqueeze(-2)


def sample_dt(dt: Tensor, uv: Tensor) -> Tensor:
    """Bilinear samples of DT images (B, C, H, W) at DT pixels (B, C, N, 2): (B, C, N).

    Differentiable in ``uv`` (and ``dt``); non-finite ``uv`` give 0 with zero gradient.
    """
    check_tensor(dt, (None, None, None, None), "dt")
    B, C, H, W = dt.shape
    check_tensor(uv, (B, C, None, 2), "uv", like=dt)
    finite = torch.isfinite(uv).all(-1, keepdim=True)
    uv = torch.where(finite, uv, torch.zeros_like(uv))
    size = torch.tensor([W - 1, H - 1], dtype=uv.dtype, device=uv.device).clamp_min(1)
    grid = (2.0 * uv / size - 1.0).reshape(B * C, 1, -1, 2)
    out = F.grid_sample(dt.reshape(B * C, 1, H, W), grid, mode="bilinear",
                        padding_mode="border", align_corners=True)  # (B * C, 1, 1, N)
    out = out.reshape(B, C, -1)
    return torch.where(finite[..., 0], out, torch.zeros_like(out))


@torch.no_grad()
def dt_gradient(dt: Tensor, uv: Tensor) -> Tensor:
    """Central-difference gradient of D at DT pixels (B, C, N, 2): (B, C, N, 2), per pixel
    (the four neighbours one pixel away, sampled bilinearly in one pass)."""
    steps = torch.tensor([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]], dtype=uv.dtype,
                         device=uv.device)
    N = uv.shape[-2]
    probe = (uv.unsqueeze(-3) + steps[:, None, :]).flatten(-3, -2)  # (B, C, 4 N, 2)
    d = sample_dt(dt, probe).unflatten(-1, (4, N))  # (B, C, 4, N)
    return 0.5 * torch.stack([d[..., 0, :] - d[..., 1, :], d[..., 2, :] - d[..., 3, :]], dim=-1)


@torch.no_grad()
def projected_normals(vertices: Tensor, normals: Tensor, cams: CameraTensors,
                      scale: Tensor) -> Tensor:
    """Image-plane directions (B, C, N, 2) (DT pixels, not normalised) of the vertex normals.

    The derivative of the pinhole projection ``(fx x/z + s y/z, fy y/z)`` along the normal
    (lens distortion barely turns a direction and is left out), times the DT scale.
    ``vertices`` and ``normals`` are (B, N, 3), or (B, C, N, 3) for points chosen per camera.
    """
    if vertices.dim() == 3:
        vertices, normals = vertices.unsqueeze(1), normals.unsqueeze(1)
    X = world_to_camera(vertices, cams)  # (B, C, N, 3)
    n = mat_vec(cams.R_cam_world.unsqueeze(-3), normals)  # (B, C, N, 3)
    z = X[..., 2].clamp_min(1e-9)
    dx = (n[..., 0] * z - X[..., 0] * n[..., 2]) / (z * z)  # d(x/z)
    dy = (n[..., 1] * z - X[..., 1] * n[..., 2]) / (z * z)
    K = cams.K.unsqueeze(-3)  # (C, 1, 3, 3)
    du = K[..., 0, 0] * dx + K[..., 0, 1] * dy
    dv = K[..., 1, 1] * dy
    return torch.stack([du, dv], dim=-1) * scale.unsqueeze(-2)


@torch.no_grad()
def directional_weights(dt: Tensor, uv: Tensor, normals_2d: Tensor,
                        opposing_weight: float = OPPOSING_WEIGHT) -> Tensor:
    """rho (B, C, N): 1 where the projected normal agrees with the DT gradient (or the gradient
    is 0), ``opposing_weight`` where it opposes it (see the module doc)."""
    g = dt_gradient(dt, uv)
    agree = (normals_2d * g).sum(-1) >= 0
    one = torch.ones_like(g[..., 0])
    return torch.where(agree, one, one * opposing_weight)


@torch.no_grad()
def boundary_weights(dt: Tensor, uv: Tensor, vertices: Tensor, normals: Tensor,
                     cams: CameraTensors, scale: Tensor, boundary: Tensor,
                     opposing_weight: float = OPPOSING_WEIGHT) -> Tensor:
    """rho (B, C, N) computed at the boundary vertices only, 1 elsewhere (where Eq. 11 does not
    read it): there it is ``directional_weights(dt, uv, projected_normals(vertices, normals,
    cams, scale))`` value for value (each vertex's arithmetic is the same), at the cost of the
    boundary set (about a fifth of the vertices of a view) instead of every vertex.

    Args:
        dt: (B, C, H, W); uv: (B, C, N, 2) DT pixels; vertices, normals: (B, N, 3) world;
        scale: (B, C, 2); boundary: (B, C, N) bool.
    """
    B, C, N = boundary.shape
    sel = BoundarySet.of(boundary)
    if sel.M == 0:
        return torch.ones(B, C, N, dtype=uv.dtype, device=uv.device)
    r = _compact_weights(dt, sel.pick(uv), sel.pick(vertices.unsqueeze(1)),
                         sel.pick(normals.unsqueeze(1)), cams, scale, opposing_weight)
    return sel.spread(r, 1.0)


@torch.no_grad()
def _compact_weights(dt: Tensor, uv: Tensor, vertices: Tensor, normals: Tensor,
                     cams: CameraTensors, scale: Tensor, opposing_weight: float) -> Tensor:
    """rho (B, C, M) of points picked per view: uv (B, C, M, 2), vertices, normals
    (B, C, M, 3)."""
    n2d = projected_normals(vertices, normals, cams, scale)
    return directional_weights(dt, uv, n2d, opposing_weight)


class BoundarySet:
    """Each view's boundary vertices, compacted: ``idx`` (B, C, M) their vertex indices in
    order (padded with vertex 0 up to the largest count M), ``valid`` (B, C, M) which slots
    hold one, ``rank`` (B, C, N) each boundary vertex's slot (M for the others)."""

    def __init__(self, idx: Tensor, valid: Tensor, rank: Tensor) -> None:
        self.idx, self.valid, self.rank = idx, valid, rank
        self.M = idx.shape[-1]

    @staticmethod
    @torch.no_grad()
    def of(boundary: Tensor) -> BoundarySet:
        """From a (B, C, N) bool boundary mask: each boundary vertex goes to its rank among its
        view's boundary vertices (a cumulative sum, not a sort), the others to a spare slot."""
        B, C, N = boundary.shape
        M = int(boundary.sum(-1).max()) if boundary.numel() else 0
        rank = torch.where(boundary, boundary.cumsum(-1) - 1, M)  # (B, C, N)
        slots = torch.zeros(B, C, M + 1, dtype=torch.long, device=boundary.device)
        slots.scatter_(-1, rank, torch.arange(N, device=boundary.device).expand(B, C, N))
        valid = torch.arange(M, device=boundary.device) < boundary.sum(-1, keepdim=True)
        return BoundarySet(slots[..., :M], valid, rank)

    def pick(self, x: Tensor) -> Tensor:
        """(B, C or 1, N, k) per vertex -> (B, C, M, k) per slot (differentiable)."""
        B, C, M = self.idx.shape
        x = x.expand(B, C, x.shape[-2], x.shape[-1])
        return torch.gather(x, -2, self.idx.unsqueeze(-1).expand(B, C, M, x.shape[-1]))

    def spread(self, values: Tensor, fill: float) -> Tensor:
        """(B, C, M) per slot -> (B, C, N) per vertex, ``fill`` off the boundary."""
        B, C, M = values.shape
        N = self.rank.shape[-1]
        out = torch.full((B, C, N + 1), fill, dtype=values.dtype, device=values.device)
        out.scatter_(-1, torch.where(self.valid, self.idx, N), values)  # padding: a spare column
        return out[..., :N]

    def slot_of(self, flat: Tensor) -> Tensor:
        """Flat indices into (B * C * N) of boundary vertices -> flat indices into (B * C * M)."""
        N = self.rank.shape[-1]
        view = torch.div(flat, N, rounding_mode="floor")
        return view * self.M + self.rank.reshape(-1)[flat]


def silhouette_loss(dt: Tensor, uv: Tensor, boundary: Tensor, rho: Tensor | None = None
                    ) -> Tensor:
    """Eq. 11 per sample from precomputed pieces.

    Args:
        dt: (B, C, H, W) distance-transform images D (DT pixels).
        uv: (B, C, N, 2) projected vertices in DT pixels (:func:`project_to_dt`).
        boundary: (B, C, N) bool boundary set B_c.
        rho: (B, C, N) directional weights, None for ones.
    Returns:
        (B,) squared DT pixels.
    """
    check_tensor(boundary, tuple(uv.shape[:-1]), "boundary", floating=False)
    D = sample_dt(dt, uv)  # (B, C, N)
    w = boundary.to(D.dtype) if rho is None else boundary.to(D.dtype) * rho
    return (w * D * D).sum(dim=(1, 2))


CONTOUR_MAX_DT = 0.55
"""DT pixels whose value is at most this (and not 0) are the mask's contour: the pixels beside
the outline have |D| = 1/2 (rig.geometry.distance_crops), plus float16 storage rounding."""

DATA_TO_MODEL_RADIUS_PX = 30.0
"""How far (DT pixels of a 350-pixel crop, the paper's size; scaled with the crop) a mask
contour pixel reaches for the nearest boundary vertex in the data-to-model term."""


@torch.no_grad()
def contour_pixels(dt: Tensor) -> Tensor:
    """(B, C, H, W) bool: the mask contour of boundary, signed or outside DT images."""
    a = dt.abs()
    return (a > 0) & (a <= CONTOUR_MAX_DT)


def data_to_model_loss(dt: Tensor, uv: Tensor, boundary: Tensor,
                       radius_px: float | None = None) -> Tensor:
    """The silhouette term's data-to-model half, per sample: every contour pixel of the mask
    pulls the nearest boundary vertex of the same view within ``radius_px`` onto itself.

    ``L_d2m = sum_c sum_{p in contour_c} ||pi_c(V_j(p)) - p||^2``, ``j(p)`` the boundary vertex of
    camera c nearest to contour pixel ``p`` (chosen without gradient; pairs farther than the
    radius do not count). Eq. 11 alone only moves boundary vertices onto the silhouette: a mesh
    whose outline keeps few vertices, or misses a limb of the mask altogether, costs it nothing
    more, so a network can lower Eq. 11 by shrinking its boundary set while the silhouettes
    overlap less (docs/training.md "Measured"). This term charges the mask's outline that no
    model outline covers. It is not in the paper's text; the lab's later implementation adds it
    (public description, docs/implementation-notes.md).

    Args:
        dt: (B, C, H, W) DT images; uv: (B, C, N, 2) projected vertices, DT pixels;
        boundary: (B, C, N) bool boundary set (views without a sample: all False).
        radius_px: reach in DT pixels; None: ``DATA_TO_MODEL_RADIUS_PX`` scaled from 350
            pixels to the DT's width.
    Returns:
        (B,) squared DT pixels.
    """
    B, C, H, W = dt.shape
    check_tensor(boundary, (B, C, uv.shape[-2]), "boundary", floating=False)
    out = _data_to_model(dt, uv.detach(), boundary, lambda vert: uv.reshape(-1, 2)[vert],
                         radius_px)
    return out if out is not None else uv.new_zeros(B) + 0.0 * uv.sum()  # keeps the graph


def _data_to_model(dt: Tensor, uv_search: Tensor, boundary: Tensor,
                   picked: Callable[[Tensor], Tensor], radius_px: float | None = None
                   ) -> Tensor | None:
    """:func:`data_to_model_loss` (B,), or None where no contour pixel has a vertex in reach:
    the search on ``uv_search`` (B, C, N, 2, no gradient), the differentiable pixels of the
    matched vertices from ``picked(flat indices into B * C * N)`` (P, 2)."""
    B, C, H, W = dt.shape
    N = uv_search.shape[-2]
    r = DATA_TO_MODEL_RADIUS_PX * W / 350.0 if radius_px is None else float(radius_px)
    vert, pix = _nearest_boundary_vertex(contour_pixels(dt), uv_search, boundary, r)
    if len(vert) == 0:
        return None
    p = picked(vert)
    sq = ((p - pix.to(p.dtype)) ** 2).sum(-1)
    return p.new_zeros(B).index_add(0, torch.div(vert, C * N, rounding_mode="floor"), sq)


@torch.no_grad()
def _nearest_boundary_vertex(contour: Tensor, uv: Tensor, boundary: Tensor, radius: float,
                             method: str | None = None) -> tuple[Tensor, Tensor]:
    """For every contour pixel (B, C, H, W) the nearest boundary vertex of its view within
    ``radius``: flat indices into ``uv.reshape(-1, 2)`` (P,) and the pixels' (x, y) (P, 2).

    ``method``: ``'kdtree'`` (scipy, one tree over every view, the views set apart along x by
    more than their extent plus the radius), ``'cdist'`` (a distance matrix per view), or None:
    the k-d tree on the CPU, the distance matrices elsewhere. Both give the exact nearest
    neighbour (ties aside)."""
    B, C, N = boundary.shape
    H, W = contour.shape[-2:]
    cp = contour.nonzero()  # (P, 4) b, c, y, x, in view order
    bv = boundary.nonzero()  # (Q, 3) b, c, i, in view order
    view_p = cp[:, 0] * C + cp[:, 1]
    view_q = bv[:, 0] * C + bv[:, 1]
    pix = cp[:, [3, 2]].to(uv.dtype)
    flat_q = view_q * N + bv[:, 2]  # rows of uv.reshape(-1, 2)
    pts = uv.reshape(-1, 2)[flat_q]
    if len(pix) == 0 or len(pts) == 0:
        return flat_q[:0], pix[:0]
    if method is None:
        method = "kdtree" if uv.device.type == "cpu" else "cdist"
    if method == "kdtree":
        from scipy.spatial import cKDTree

        # points farther than the radius from [0, W) x [0, H) stay so when clipped to a margin
        lo, span = -(radius + 1.0), max(W, H) + 2.0 * (radius + 1.0)
        gap = 2.0 * span + radius + 1.0  # views this far apart in x never match across
        q = np.nan_to_num(pts.double().cpu().numpy(), nan=lo, posinf=lo, neginf=lo)
        q = np.clip(q, lo, lo + span)
        q[:, 0] += view_q.cpu().numpy() * gap
        x = pix.cpu().numpy().astype(np.float64)  # a copy: pix is returned
        x[:, 0] += view_p.cpu().numpy() * gap
        # the sliding-midpoint tree builds in half the time of the balanced one and answers
        # these queries faster; the query uses torch's CPU threads, idle meanwhile
        tree = cKDTree(q, balanced_tree=False, compact_nodes=False)
        d, j = tree.query(x, distance_upper_bound=radius, workers=max(1, torch.get_num_threads()))
        hit = np.flatnonzero(np.isfinite(d))
        return (flat_q[torch.from_numpy(j[hit]).to(flat_q.device)],
                pix[torch.from_numpy(hit).to(pix.device)])
    if method != "cdist":
        raise ConfigError(f"method must be kdtree, cdist or None, got {method!r}")
    n_p = torch.bincount(view_p, minlength=B * C).tolist()
    n_q = torch.bincount(view_q, minlength=B * C).tolist()
    verts, pixs = [], []
    p0 = q0 = 0
    for v in range(B * C):
        p1, q1 = p0 + n_p[v], q0 + n_q[v]
        if p1 > p0 and q1 > q0:
            d, j = torch.cdist(pix[p0:p1], pts[q0:q1]).min(-1)
            keep = (d <= radius).nonzero()[:, 0]
            verts.append(flat_q[q0 + j[keep]])
            pixs.append(pix[p0 + keep])
        p0, q0 = p1, q1
    if not verts:
        return flat_q[:0], pix[:0]
    return torch.cat(verts), torch.cat(pixs)


def boundary_silhouette(vertices: Tensor, faces: Tensor, cams: CameraTensors, dt: Tensor,
                        scale: Tensor, offset: Tensor, *, views: Tensor | None = None,
                        directional: bool = True, opposing_weight: float = OPPOSING_WEIGHT,
                        raster: RasterMethod = "outline", front_only: bool = False,
                        data_to_model: bool = False, mark: Callable[[str], None] | None = None
                        ) -> tuple[Tensor, Tensor]:
    """The silhouette term with its gradient through the boundary vertices only.

    The same loss as :func:`silhouette_loss` (with rho) plus, with ``data_to_model``,
    :func:`data_to_model_loss`, on the same boundary set: every vertex is projected without
    gradient for the raster, the boundary set and the nearest-vertex search, and only each
    view's boundary vertices (about a fifth) through the differentiable projection and the
    DT sampling, the only ones the loss reads. Arguments as :func:`silhouette_term`;
    ``views`` (B, C) bool, the frame has a sample of camera c (None: all); ``mark`` is called
    with ``raster_boundary`` and ``rho`` after those parts (the training benchmark).
    Returns the loss (B,) and the boundary mask (B, C, N).
    """
    B, C = vertices.shape[0], len(cams)
    if dt.dim() != 4 or dt.shape[:2] != (B, C):
        raise ShapeError(f"dt must have shape (B, C, H, W) = ({B}, {C}, H, W), got "
                         f"{tuple(dt.shape)}")
    H, W = dt.shape[-2:]
    with torch.no_grad():
        V = vertices.detach()
        uv_all = project_to_dt(V, cams, scale, offset)  # (B, C, N, 2)
        boundary = boundary_vertices(uv_all, coverage_mask(uv_all, faces, (W, H), method=raster,
                                                           front_only=front_only))
        if views is not None:
            boundary = boundary & views[..., None]
        sel = BoundarySet.of(boundary)
    if mark:
        mark("raster_boundary")
    if sel.M == 0:
        return vertices.new_zeros(B) + 0.0 * vertices.sum(), boundary
    uv = project_to_dt(sel.pick(vertices.unsqueeze(1)), cams, scale, offset)  # (B, C, M, 2)
    if directional:
        with torch.no_grad():
            n = vertex_normals(V, faces).unsqueeze(1)
            rho = _compact_weights(dt, uv.detach(), sel.pick(V.unsqueeze(1)), sel.pick(n), cams,
                                   scale, opposing_weight)
            w = torch.where(sel.valid, rho, torch.zeros_like(rho))
    else:
        w = sel.valid.to(uv.dtype)
    if mark:
        mark("rho")
    D = sample_dt(dt, uv)  # (B, C, M)
    loss = (w * D * D).sum(dim=(1, 2))
    if data_to_model:
        d2m = _data_to_model(dt, uv_all, boundary,
                             lambda vert: uv.reshape(-1, 2)[sel.slot_of(vert)])
        if d2m is not None:
            loss = loss + d2m
    return loss, boundary


def silhouette_term(vertices: Tensor, faces: Tensor, cams: CameraTensors, dt: Tensor,
                    scale: Tensor, offset: Tensor, *, directional: bool = True,
                    opposing_weight: float = OPPOSING_WEIGHT, raster: RasterMethod = "outline",
                    front_only: bool = False, data_to_model: bool = False
                    ) -> tuple[Tensor, Tensor]:
    """Eq. 11 from the mesh: project, rasterise, find boundary vertices, weight, sample.

    Args:
        vertices: (B, N, 3) world vertices V; faces: (T, 3) long.
        cams: (C,) cameras; dt: (B, C, H, W) DT images; scale, offset: (B, C, 2) image -> DT.
        directional: apply rho (else rho = 1).
        raster: coverage rasteriser, ``'outline'`` (the default: the ``'torch'`` mask up to
            pixel centres within float rounding of the outline, a third of its cost), ``'torch'``
            or ``'cv2'`` (:func:`deepcap.layers.visibility.coverage_mask`).
        front_only: rasterise front faces only (half the cost; exact for a closed template).
        data_to_model: add :func:`data_to_model_loss` on the same boundary set (the DefNet
            objective's default, ``defnet.data_to_model``).
    Returns:
        the loss (B,) and the boundary mask (B, C, N).
    """
    return boundary_silhouette(vertices, faces, cams, dt, scale, offset, directional=directional,
                               opposing_weight=opposing_weight, raster=raster,
                               front_only=front_only, data_to_model=data_to_model)
