"""Boundary (and visible) vertices per camera from a rasterised coverage mask, without gradient.

The paper renders a depth map with a custom CUDA rasteriser and takes the vertices on a
foreground/background discontinuity as boundary vertices ``B_c`` of Eq. 11. No differentiable
rasteriser is needed (docs/implementation-notes.md Sec. 2): rasterise a coverage mask, and a vertex is on
the boundary if an uncovered pixel lies in the 3x3 window around the pixel it projects into
(``round(u), round(v)``: pixel centres at integers). Pixels outside the image count as
uncovered; a vertex whose own pixel is outside the image (or that is behind the camera) is not a
boundary vertex, since the distance image cannot be sampled there.

Three rasterisers (a pixel is covered when its centre lies in a projected triangle, edges
included):

* ``'torch'``: every (triangle, pixel of its bounding box) pair is enumerated, tested with edge
  functions (inclusive, so shared edges leave no gaps) and scattered into the mask; the same code
  gives a perspective-correct z-buffer (``scatter_reduce`` amin). CPU or CUDA, exact. The
  reference.
* ``'outline'``: coverage only, from the outline of the drawn triangles. The number of drawn
  triangles containing a point is the winding number of the boundary of their union taken as a
  chain: give every triangle its orientation sign (front +1, back -1, so each counts +1 inside)
  and sum the signed half-edges per mesh edge; the edges shared by two triangles of the same
  orientation cancel exactly (integers), and what is left is the outline (for a closed mesh the
  contour generator: about 900 edges a view of the simulator's 12k-triangle subject). Each
  outline edge adds its weight at the first pixel centre right of where it crosses each pixel
  row (rows half-open in y), and a cumulative sum along the rows gives the count; covered where
  it is non-zero.
  Pixel centres on the outline itself (the inclusive edges of ``'torch'``) are covered too: an
  edge whose weight leaves the region is added one pixel later when it crosses exactly at a
  pixel centre, and outline vertices and horizontal outline edges on pixel centres are set
  directly. In exact arithmetic it is the ``'torch'`` mask; in floating point the two can
  differ only at pixel centres within rounding (~1e-5 px in float32) of an outline edge. CPU or
  CUDA. It is what the silhouette loss uses: the 56 crops of a DefNet step (4 samples x 14
  cameras, 12k triangles, 350 x 350) take about a quarter of the time of ``'torch'`` with
  ``front_only`` (one thread: 46-50 against 176-226 ms CPU time on the shared machine).
* ``'cv2'``: ``cv2.fillConvexPoly`` per triangle (8 bits of sub-pixel precision; a triangle with
  a corner beyond 2^20 pixels is skipped), CPU only. Never
  ``cv2.fillPoly`` over all triangles at once: it fills even-odd, leaving holes where front and
  back overlap. OpenCV also fills the pixels its edges touch, so this mask contains the torch
  one and exceeds it by at most one pixel along edges.

The torch rasteriser is the default of :func:`coverage_mask`: exact, the same on every device,
and on one CPU thread faster than the cv2 loop (12k triangles into 350 x 350 crops: 15.5 vs
28 ms CPU time per image; 9 ms with ``front_only``); unlike the Python loop it also uses more
threads.

:func:`boundary_vertices` reads the 9 pixels of each vertex's window directly (one gather per
offset), not a 3 x 3 max-pool of the whole mask, which cost nearly as much as the torch raster
(11 vs 112 ms CPU time for the 56 crops above).
"""

from __future__ import annotations

from typing import Literal

import cv2
import numpy as np
import torch
from torch import Tensor

from deepcap.layers.checks import check_tensor
from rig.errors import ShapeError

RasterMethod = Literal["torch", "outline", "cv2"]
MAX_CANDIDATES = 1 << 22
"""Most (triangle, pixel) pairs tested at once by the torch rasteriser (bounds memory to a few
hundred MB)."""
IMAGE_CHUNK_PIXELS = {"cpu": 1 << 22, "cuda": 1 << 27}
"""Images rasterised together hold at most this many pixels (on the CPU 34 crops of 350 x 350):
bounds the per-triangle arrays' memory; per image it is slightly faster than all at once
(14.2 vs 15.7 ms for 280 crops of 12k triangles, one thread)."""
OUTLINE_CHUNK_PIXELS = {"cpu": 1 << 21, "cuda": 1 << 27}
"""The same for the outline rasteriser: on the CPU 17 crops of 350 x 350, whose count images
stay in cache (2 threads, a DefNet step's 56 crops: 23 ms in chunks of 14 to 28, 43 ms in one
piece)."""
CV2_SHIFT = 8
"""Sub-pixel bits of the cv2 rasteriser's fixed-point vertices."""


def _check_image_size(image_size) -> tuple[int, int]:
    try:
        W, H = (int(x) for x in image_size)
    except (TypeError, ValueError):
        raise ShapeError(f"image_size must be (width, height), got {image_size!r}") from None
    if W <= 0 or H <= 0:
        raise ShapeError(f"image_size must be positive, got {image_size!r}")
    return W, H


def _triangles(uv: Tensor, faces: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """Corners (I, T, 2) x 3 of the projected triangles of I images."""
    return uv[:, faces[:, 0]], uv[:, faces[:, 1]], uv[:, faces[:, 2]]


def _cross2(a: Tensor, b: Tensor) -> Tensor:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _images_per_chunk(uv: Tensor, W: int, H: int, limits: dict = IMAGE_CHUNK_PIXELS) -> int:
    return max(1, limits.get(uv.device.type, 1 << 27) // (W * H))


@torch.no_grad()
def _rasterize_torch(uv: Tensor, faces: Tensor, W: int, H: int,
                     depth: Tensor | None, front_only: bool = False) -> Tensor:
    """:func:`_rasterize_images` over chunks of images (see ``IMAGE_CHUNK_PIXELS``)."""
    per = _images_per_chunk(uv, W, H)
    if uv.shape[0] <= per:
        return _rasterize_images(uv, faces, W, H, depth, front_only)
    return torch.cat([_rasterize_images(uv[i:i + per], faces, W, H,
                                        None if depth is None else depth[i:i + per], front_only)
                      for i in range(0, uv.shape[0], per)])


def _rasterize_images(uv: Tensor, faces: Tensor, W: int, H: int,
                      depth: Tensor | None, front_only: bool = False) -> Tensor:
    """Coverage (I, H, W) bool, or the z-buffer (I, H, W) (inf where empty) with ``depth``.

    Triangles are bucketed by the size of their pixel bounding box, rounded up to powers of two
    per axis; a bucket tests an (n, sh, sw) grid of pixel centres per triangle by broadcasting.
    """
    I, T = uv.shape[0], faces.shape[0]
    p0, p1, p2 = (x.reshape(I * T, 2) for x in _triangles(uv, faces))  # flat (image, triangle)
    area = _cross2(p1 - p0, p2 - p0)  # twice the signed area
    lo = torch.minimum(torch.minimum(p0, p1), p2)
    hi = torch.maximum(torch.maximum(p0, p1), p2)
    x0 = torch.ceil(lo[:, 0]).clamp(0, W - 1)
    y0 = torch.ceil(lo[:, 1]).clamp(0, H - 1)
    bw = torch.floor(hi[:, 0]).clamp(-1, W - 1) - x0 + 1
    bh = torch.floor(hi[:, 1]).clamp(-1, H - 1) - y0 + 1
    ok = torch.isfinite(area) & (area != 0) & (bw > 0) & (bh > 0)
    if front_only:
        ok = ok & (area < 0)  # counter-clockwise from outside = clockwise in y-down pixels
    if depth is not None:
        z = depth[:, faces].reshape(I * T, 3)
        ok = ok & (z > 0).all(-1)
    out = (torch.full((I * H * W,), float("inf"), dtype=uv.dtype, device=uv.device)
           if depth is not None else torch.zeros(I * H * W, dtype=torch.bool, device=uv.device))
    # bucket key: the bounding box rounded up to powers of two, per axis
    kw = torch.ceil(torch.log2(bw.clamp_min(1))).long()
    kh = torch.ceil(torch.log2(bh.clamp_min(1))).long()
    key, perm = (kw * 64 + kh)[ok].sort(stable=True)
    order = torch.nonzero(ok)[:, 0][perm]  # triangle ids grouped by bucket
    keys, counts = torch.unique_consecutive(key, return_counts=True)
    first = 0
    for k, n in zip(keys.tolist(), counts.tolist(), strict=True):
        ids = order[first:first + n]
        first += n
        sw, sh = 1 << (k // 64), 1 << (k % 64)
        step = max(1, MAX_CANDIDATES // (sw * sh))
        for start in range(0, n, step):
            _raster_bucket(ids[start:start + step], sw, sh, p0, p1, p2, area, x0, y0, bw, bh,
                           None if depth is None else z, W, H, T, out)
    return out.reshape(I, H, W)


def _raster_bucket(ids: Tensor, sw: int, sh: int, p0: Tensor, p1: Tensor, p2: Tensor,
                   area: Tensor, x0: Tensor, y0: Tensor, bw: Tensor, bh: Tensor,
                   z: Tensor | None, W: int, H: int, T: int, out: Tensor) -> None:
    """Test the sh x sw pixel grid of each triangle ``ids``; write covered pixels to ``out``.

    Each edge function is affine in the pixel: ``e = e(x0, y0) + a jx + b jy``, so the
    (n, sh, sw) grid costs one addition per edge; columns or rows beyond the triangle's box get
    -inf, so one ``min(e0, e1, e2) >= 0`` tests the triangle and its box together.
    """
    dev, dt = p0.device, p0.dtype
    jx = torch.arange(sw, dtype=dt, device=dev)  # (sw,)
    jy = torch.arange(sh, dtype=dt, device=dev)  # (sh,)
    s = torch.sign(area[ids]).unsqueeze(-1)  # (n, 1)
    cx, cy = x0[ids].unsqueeze(-1), y0[ids].unsqueeze(-1)  # (n, 1) the box's first pixel
    col_out = torch.where(jx < bw[ids].unsqueeze(-1), 0.0, -torch.inf).to(dt)  # (n, sw)
    row_out = torch.where(jy < bh[ids].unsqueeze(-1), 0.0, -torch.inf).to(dt)  # (n, sh)
    corners = (p0[ids], p1[ids], p2[ids])
    edges = []
    for u, v in ((0, 1), (1, 2), (2, 0)):  # s * cross(v - u, p - u): weights of c, a, b
        pu, d = corners[u], s * (corners[v] - corners[u])  # (n, 2)
        e_o = d[:, :1] * (cy - pu[:, 1:]) - d[:, 1:] * (cx - pu[:, :1])  # (n, 1)
        cols = e_o - d[:, 1:] * jx + col_out  # (n, sw): de/dx = -d_y
        rows = d[:, :1] * jy + row_out  # (n, sh): de/dy = d_x
        edges.append(rows.unsqueeze(-1) + cols.unsqueeze(-2))  # (n, sh, sw)
    e0, e1, e2 = edges
    inside = torch.minimum(torch.minimum(e0, e1), e2) >= 0
    base = (ids // T) * (H * W) + y0[ids].long() * W + x0[ids].long()  # (n,)
    offs = (torch.arange(sh, device=dev) * W).unsqueeze(-1) + torch.arange(sw, device=dev)
    pix = (base[:, None, None] + offs)[inside]
    if z is None:
        out[pix] = True
        return
    zf = z[ids].unsqueeze(1).unsqueeze(1).expand(-1, sh, sw, 3)[inside]  # (m, 3)
    wa, wb, wc = e1[inside], e2[inside], e0[inside]
    inv = (wa / zf[:, 0] + wb / zf[:, 1] + wc / zf[:, 2]) / (wa + wb + wc)
    out.scatter_reduce_(0, pix, 1.0 / inv, reduce="amin", include_self=True)


def outline_edges(faces: Tensor) -> tuple[Tensor, Tensor, Tensor]:
    """The mesh's edges and how its triangles' half-edges run along them.

    Args:
        faces: (T, 3) long.
    Returns:
        ``edges`` (E, 2) long, each edge once as (lower, higher vertex index); ``edge_of``
        (T, 3) long, the edge of half-edge k of triangle t (corner k to corner k + 1);
        ``sign`` (T, 3) int, +1 where that half-edge runs from the edge's lower vertex to its
        higher one, -1 the other way.
    """
    a, b = faces, faces.roll(-1, dims=1)  # half-edges f0 -> f1, f1 -> f2, f2 -> f0
    lo, hi = torch.minimum(a, b), torch.maximum(a, b)
    n = int(faces.max()) + 1 if faces.numel() else 1
    key, edge_of = torch.unique((lo * n + hi).reshape(-1), return_inverse=True)
    edges = torch.stack([key // n, key % n], dim=-1)
    return edges, edge_of.reshape(faces.shape), torch.where(a < b, 1, -1).to(torch.int32)


@torch.no_grad()
def _rasterize_outline(uv: Tensor, faces: Tensor, W: int, H: int, front_only: bool = False
                       ) -> Tensor:
    """:func:`_outline_images` over chunks of images (see ``IMAGE_CHUNK_PIXELS``)."""
    if uv.shape[0] == 0 or faces.shape[0] == 0:
        return torch.zeros(uv.shape[0], H, W, dtype=torch.bool, device=uv.device)
    mesh = outline_edges(faces)
    per = _images_per_chunk(uv, W, H, OUTLINE_CHUNK_PIXELS)
    if uv.shape[0] <= per:
        return _outline_images(uv, faces, mesh, W, H, front_only)
    return torch.cat([_outline_images(uv[i:i + per], faces, mesh, W, H, front_only)
                      for i in range(0, uv.shape[0], per)])


def _outline_images(uv: Tensor, faces: Tensor, mesh: tuple[Tensor, Tensor, Tensor], W: int,
                    H: int, front_only: bool) -> Tensor:
    """Coverage (I, H, W) bool from the outline of the drawn triangles (the module doc)."""
    I, T = uv.shape[0], faces.shape[0]
    edges, edge_of, sign = mesh
    dev = uv.device
    # counts stay below 4 T (a pixel centre on many outline edges at once), and only count != 0
    # is read, so 16-bit wrap-around is harmless below 2^16
    ct = torch.int16 if 4 * T < 1 << 16 else torch.int32
    # corners per coordinate, contiguous (3 times faster than strided corner pairs); the same
    # arithmetic as _rasterize_images' area, so front, back and degenerate are decided alike
    x, y = uv[..., 0].contiguous(), uv[..., 1].contiguous()  # (I, N)
    f = [faces[:, k].contiguous() for k in range(3)]
    x0, x1, x2 = (x.index_select(1, fk) for fk in f)  # (I, T)
    y0, y1, y2 = (y.index_select(1, fk) for fk in f)
    area = (x1 - x0) * (y2 - y0) - (y1 - y0) * (x2 - x0)  # (I, T)
    ok = torch.isfinite(area)  # the triangles 'torch' draws: finite, not degenerate
    sigma = (ok & (area < 0)).to(ct)  # front: counter-clockwise from outside
    if not front_only:
        sigma = sigma - (ok & (area > 0)).to(ct)  # back faces count +1 inside as well
    w = torch.zeros(I, edges.shape[0], dtype=ct, device=dev)  # signed half-edges per edge
    w.index_add_(1, edge_of.reshape(-1), (sigma.unsqueeze(-1) * sign.to(ct)).view(I, 3 * T))
    img, e = torch.nonzero(w, as_tuple=True)  # the outline: (image, edge) pairs
    P = uv[img, edges[e, 0]].double()  # (L, 2) from the lower vertex ...
    Q = uv[img, edges[e, 1]].double()  # ... to the higher one
    v = torch.where(Q[:, 1] > P[:, 1], w[img, e], -w[img, e])  # +: entering left to right
    # (outline edge, pixel row) pairs: rows j with min(y) <= j < max(y), inside the image
    r0 = torch.ceil(torch.minimum(P[:, 1], Q[:, 1])).clamp(0, H)
    r1 = torch.ceil(torch.maximum(P[:, 1], Q[:, 1])).clamp(0, H)
    n_rows = (r1 - r0).long()
    of = torch.repeat_interleave(n_rows)  # (R,) outline entry of each pair
    j = r0.long()[of] + torch.arange(len(of), device=dev) - (torch.cumsum(n_rows, 0)
                                                              - n_rows)[of]
    Pr, Qr, vr = P[of], Q[of], v[of]
    x = Pr[:, 0] + (j - Pr[:, 1]) * (Qr[:, 0] - Pr[:, 0]) / (Qr[:, 1] - Pr[:, 1])
    # entering: from the first centre at or right of x; leaving: from the first one past it
    col = torch.where(vr > 0, torch.ceil(x), torch.floor(x) + 1).clamp(0, W).long()
    diff = torch.zeros(I * H * (W + 1), dtype=ct, device=dev)  # column W: right of the image
    diff.index_put_(((img[of] * H + j) * (W + 1) + col,), vr.to(ct), accumulate=True)
    count = torch.cumsum(diff.view(I, H, W + 1)[..., :W], dim=-1, dtype=ct)
    cover = count != 0
    _cover_outline_points(cover, img, P, Q)
    return cover


def _cover_outline_points(cover: Tensor, img: Tensor, P: Tensor, Q: Tensor) -> None:
    """Set the pixel centres that outline vertices and horizontal outline edges lie on exactly
    (the rows the half-open rule leaves out: a bottom vertex, a bottom edge). Nothing is set
    unless a coordinate is an integer, so with float vertices this rarely does anything."""
    I, H, W = cover.shape
    ends = torch.cat([P, Q])  # (2 L, 2)
    at = torch.nonzero((ends == torch.round(ends)).all(-1) & (ends[:, 0] >= 0)
                       & (ends[:, 0] <= W - 1) & (ends[:, 1] >= 0) & (ends[:, 1] <= H - 1))[:, 0]
    if len(at):
        e = ends[at].long()
        cover[torch.cat([img, img])[at], e[:, 1], e[:, 0]] = True
    flat = torch.nonzero((P[:, 1] == Q[:, 1]) & (P[:, 1] == torch.round(P[:, 1]))
                         & (P[:, 1] >= 0) & (P[:, 1] <= H - 1))[:, 0]
    if len(flat):
        c0 = torch.ceil(torch.minimum(P[flat, 0], Q[flat, 0])).clamp(0, W)
        c1 = torch.floor(torch.maximum(P[flat, 0], Q[flat, 0])).clamp(-1, W - 1)
        n = (c1 - c0 + 1).clamp_min(0).long()
        of = torch.repeat_interleave(n)
        c = c0.long()[of] + torch.arange(len(of), device=cover.device) - (torch.cumsum(n, 0)
                                                                          - n)[of]
        cover[img[flat][of], P[flat, 1].long()[of], c] = True


def _rasterize_cv2(uv: Tensor, faces: Tensor, W: int, H: int, front_only: bool = False
                   ) -> Tensor:
    pts = uv.detach().cpu().double().numpy()  # (I, N, 2)
    f = faces.cpu().numpy()
    out = np.zeros((pts.shape[0], H, W), dtype=np.uint8)
    scale = float(1 << CV2_SHIFT)
    limit = float(1 << 20)  # keeps the int32 fixed point (8 fractional bits) far from overflow
    for i in range(pts.shape[0]):
        tri = pts[i][f]  # (T, 3, 2)
        ok = np.isfinite(tri).all(axis=(1, 2)) & (np.abs(tri) < limit).all(axis=(1, 2))
        if front_only:
            e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
            ok &= e1[:, 0] * e2[:, 1] - e1[:, 1] * e2[:, 0] < 0
        fixed = np.round(tri[ok] * scale).astype(np.int32)
        mask = out[i]
        for poly in fixed:
            cv2.fillConvexPoly(mask, poly, 1, cv2.LINE_8, CV2_SHIFT)
    return torch.from_numpy(out.astype(bool)).to(uv.device)


def coverage_mask(uv: Tensor, faces: Tensor, image_size, method: RasterMethod = "torch",
                  front_only: bool = False) -> Tensor:
    """Rasterise the projected mesh into a bool mask, without gradient.

    Args:
        uv: (..., N, 2) projected vertices, pixels of an image of ``image_size`` (NaN behind the
            camera: their triangles are skipped).
        faces: (T, 3) long triangles.
        image_size: (width, height).
        method: ``'torch'`` (any device; exact), ``'outline'`` (any device; the same mask up to
            pixel centres within rounding of the outline, a few times faster) or ``'cv2'`` (a
            CPU loop over triangles).
        front_only: rasterise only the triangles facing the camera (counter-clockwise from
            outside, so clockwise in y-down pixels): half the work, the same mask for a closed
            mesh in front of the camera (every ray into it enters through a front face); an
            open mesh (a hole, a loose garment edge) can lose pixels seen through its back.
    Returns:
        (..., H, W) bool, True where a pixel centre lies in a triangle.
    """
    check_tensor(uv, (..., None, 2), "uv")
    check_tensor(faces, (None, 3), "faces", floating=False)
    W, H = _check_image_size(image_size)
    batch = uv.shape[:-2]
    flat = uv.detach().reshape(-1, *uv.shape[-2:])
    faces = faces.to(uv.device)
    if method == "torch":
        out = _rasterize_torch(flat, faces, W, H, None, front_only)
    elif method == "outline":
        out = _rasterize_outline(flat, faces, W, H, front_only)
    elif method == "cv2":
        out = _rasterize_cv2(flat, faces, W, H, front_only)
    else:
        raise ValueError(f"method must be 'torch', 'outline' or 'cv2', got {method!r}")
    return out.reshape(*batch, H, W)


def depth_buffer(uv: Tensor, depth: Tensor, faces: Tensor, image_size) -> Tensor:
    """Perspective-correct z-buffer of the projected mesh, without gradient (torch rasteriser).

    Args:
        uv: (..., N, 2) projected vertices, pixels.
        depth: (..., N) camera-frame depth z of every vertex (triangles with a corner at
            ``z <= 0`` are skipped).
        faces: (T, 3) long.
        image_size: (width, height).
    Returns:
        (..., H, W) nearest depth per pixel, ``inf`` where no triangle covers the pixel centre.
    """
    check_tensor(uv, (..., None, 2), "uv")
    check_tensor(depth, tuple(uv.shape[:-1]), "depth", like=uv)
    check_tensor(faces, (None, 3), "faces", floating=False)
    W, H = _check_image_size(image_size)
    flat = uv.detach().reshape(-1, *uv.shape[-2:])
    z = depth.detach().reshape(flat.shape[:-1])
    return _rasterize_torch(flat, faces.to(uv.device), W, H, z).reshape(*uv.shape[:-2], H, W)


def _pixel_of(uv: Tensor, W: int, H: int) -> tuple[Tensor, Tensor, Tensor]:
    """Rounded pixel (column, row) of every vertex and whether it lies in the image."""
    finite = torch.isfinite(uv).all(-1)
    r = torch.round(torch.where(finite.unsqueeze(-1), uv, torch.full_like(uv, -1.0)))
    inside = finite & (r[..., 0] >= 0) & (r[..., 0] <= W - 1) & (r[..., 1] >= 0) \
        & (r[..., 1] <= H - 1)
    col = r[..., 0].clamp(0, W - 1).long()
    row = r[..., 1].clamp(0, H - 1).long()
    return col, row, inside


def _sample(image: Tensor, col: Tensor, row: Tensor) -> Tensor:
    """image (I, H, W) at integer pixels (I, N) -> (I, N)."""
    W = image.shape[-1]
    return torch.gather(image.reshape(image.shape[0], -1), 1, row * W + col)


@torch.no_grad()
def boundary_vertices(uv: Tensor, coverage: Tensor) -> Tensor:
    """Vertices with an uncovered pixel in the 3x3 window around their pixel.

    Args:
        uv: (..., N, 2) projected vertices, pixels of the coverage image.
        coverage: (..., H, W) bool mask (:func:`coverage_mask`), same batch shape.
    Returns:
        (..., N) bool.
    """
    check_tensor(uv, (..., None, 2), "uv")
    check_tensor(coverage, (..., None, None), "coverage", floating=False)
    if coverage.shape[:-2] != uv.shape[:-2]:
        raise ShapeError(f"coverage {tuple(coverage.shape)} and uv {tuple(uv.shape)} must share "
                         "their batch shape")
    H, W = coverage.shape[-2:]
    batch = uv.shape[:-2]
    cov = coverage.reshape(-1, H, W).to(uv.device)
    uncovered = torch.ones(cov.shape[0], H + 2, W + 2, dtype=torch.bool, device=uv.device)
    uncovered[:, 1:-1, 1:-1] = ~cov  # a border of uncovered pixels outside the image
    uncovered = uncovered.view(cov.shape[0], -1)
    col, row, inside = _pixel_of(uv.detach().reshape(-1, *uv.shape[-2:]), W, H)
    centre = (row + 1) * (W + 2) + col + 1  # (I, N) in the padded image
    near = torch.zeros_like(inside)
    for dr in (-1, 0, 1):
        for dc in (-1, 0, 1):
            near |= torch.gather(uncovered, 1, centre + (dr * (W + 2) + dc))
    return (near & inside).reshape(*batch, uv.shape[-2])


@torch.no_grad()
def visible_vertices(uv: Tensor, depth: Tensor, zbuffer: Tensor,
                     tolerance_m: float = 0.02) -> Tensor:
    """Vertices not hidden by the mesh: depth within ``tolerance_m`` of the z-buffer at their
    pixel (the rasterised surface there lies up to half a pixel away, so a vertex on a slanted
    surface differs from it slightly).

    Args:
        uv: (..., N, 2) projected vertices; depth: (..., N) their camera depth;
        zbuffer: (..., H, W) from :func:`depth_buffer`.
    Returns:
        (..., N) bool; False outside the image and behind the camera.
    """
    check_tensor(uv, (..., None, 2), "uv")
    check_tensor(zbuffer, (..., None, None), "zbuffer", like=uv)
    H, W = zbuffer.shape[-2:]
    col, row, inside = _pixel_of(uv.detach().reshape(-1, *uv.shape[-2:]), W, H)
    z = _sample(zbuffer.reshape(-1, H, W), col, row)
    d = depth.detach().reshape(z.shape)
    return ((d <= z + tolerance_m) & (d > 0) & inside).reshape(*uv.shape[:-1])
