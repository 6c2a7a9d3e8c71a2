"""The final template mesh: one closed piece, about N near-uniform triangles, textured.

Remeshing: isotropic remeshing (Botsch & Kobbelt 2004, ``gpytoolbox.remesh_botsch``: split,
collapse, flip, tangential relaxation, projected back onto the input) at the edge length that
gives the target vertex count, which is what the paper's Meshmixer step provides (roughly uniform
triangles for the graph and the skinning). It needs a manifold input (the refined hull is); where
it fails, quadric decimation (``rig.mesh.triangle_mesh.decimate``) with the largest piece kept is the
fallback. The result is checked for closedness either way.

Texture: an xatlas UV atlas; every texel is rasterised in UV space to its 3-D point and blended
from the cameras that see its triangle unoccluded, weighted by the squared cosine of the view
angle (best-facing views dominate, seams stay soft); texels no camera sees take the per-vertex
colour. Shapes: N vertices, T triangles, U texture coordinates, C cameras.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass

import cv2
import numpy as np

from capture.template.hull import UndistortedView, depth_maps
from rig.camera import Camera
from rig.errors import StudioError
from rig.mesh.triangle_mesh import (
    closedness,
    decimate,
    face_areas,
    largest_component,
    mesh_laplacian,
    vertex_normals,
)


@dataclass
class TextureResult:
    """A UV-mapped template (OBJ conventions: ``uv`` v up, origin bottom-left)."""

    uv: np.ndarray
    """``(U, 2)`` float64 texture coordinates."""
    face_uv: np.ndarray
    """``(T, 3)`` int64 texture-coordinate index per face corner."""
    texture: np.ndarray
    """``(H, W, 3)`` uint8 RGB texture, row 0 at the top."""
    vertex_colors: np.ndarray
    """``(N, 3)`` uint8 RGB per vertex."""
    coverage: float
    """Fraction of the used texels that some camera saw."""


def target_edge_length(vertices: np.ndarray, faces: np.ndarray, n_vertices: int) -> float:
    """Edge length of an equilateral closed mesh with ``n_vertices`` vertices and this area
    (T = 2 N triangles of area sqrt(3)/4 L^2)."""
    area = float(face_areas(vertices, faces).sum())
    return float(np.sqrt(4.0 * area / (np.sqrt(3.0) * 2.0 * n_vertices)))


def remesh(vertices: np.ndarray, faces: np.ndarray, n_vertices: int, *,
           iterations: int = 10) -> tuple[np.ndarray, np.ndarray, str]:
    """About ``n_vertices`` near-uniform triangles: ``(vertices, faces, method)``.

    Raises:
        StudioError: the result is not one closed, consistently oriented piece.
    """
    method = "isotropic remeshing (remesh_botsch)"
    try:
        import gpytoolbox

        # remesh_botsch lands about 5 % under the equilateral estimate: aim a little shorter
        length = 0.975 * target_edge_length(vertices, faces, n_vertices)
        v, f = gpytoolbox.remesh_botsch(np.asarray(vertices, dtype=np.float64),
                                        np.asarray(faces, dtype=np.int32), iterations, length,
                                        True)
        v, f = np.asarray(v, dtype=np.float64), np.asarray(f, dtype=np.int64)
    except (ImportError, ValueError) as err:
        warnings.warn(f"isotropic remeshing unavailable ({err}); using quadric decimation",
                      stacklevel=2)
        v, f = decimate(vertices, faces, n_vertices, aggressiveness=3.0)
        method = "quadric decimation (fast-simplification)"
    v, f, _ = largest_component(v, f)
    report = closedness(f)
    if not report.is_closed:
        raise StudioError(f"the template mesh is not closed after {method}: {report}")
    return v, f, method


def fit_to_surface(vertices: np.ndarray, faces: np.ndarray, fine_vertices: np.ndarray,
                   fine_faces: np.ndarray, *, smoothness: float = 0.1,
                   max_offset_m: float = 0.004) -> np.ndarray:
    """Move the remeshed vertices along their normals so the coarse mesh straddles the fine one.

    Remeshing puts every vertex on the fine surface, so on convex parts whole triangles lie
    inside it (by about L^2 / 8R for edges L on a radius R: 1 mm on a hand at 6000 vertices).
    Samples ``x_s = sum_k b_sk v_k`` at each face's centroid and edge midpoints should land on
    the fine surface: with their signed distances ``d_s`` (outside positive, clipped to
    ``+-max_offset_m`` against creases), the normal offsets ``delta (N,)`` solve the linear least
    squares ``min |B delta + d|^2 + smoothness delta^T L delta`` (B the barycentric weights,
    L the graph Laplacian). Returns the moved vertices ``(N, 3)``; faces are unchanged.
    """
    from scipy import sparse
    from scipy.sparse.linalg import splu

    from capture.template.report import signed_distance

    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64)
    bary = np.array([[1 / 3, 1 / 3, 1 / 3], [0.5, 0.5, 0.0], [0.0, 0.5, 0.5], [0.5, 0.0, 0.5]])
    n_s = len(bary)
    rows = np.repeat(np.arange(len(f) * n_s), 3)
    cols = np.repeat(f, n_s, axis=0).ravel()
    B = sparse.csr_matrix((np.tile(bary, (len(f), 1)).ravel(), (rows, cols)),
                          shape=(len(f) * n_s, len(v)))  # (T S, N)
    d = np.clip(signed_distance(B @ v, fine_vertices, fine_faces), -max_offset_m, max_offset_m)
    A = (B.T @ B + smoothness * mesh_laplacian(len(v), f)).tocsc()
    delta = splu(A, permc_spec="MMD_AT_PLUS_A", options={"SymmetricMode": True}).solve(
        -(B.T @ d))
    return v + delta[:, None] * vertex_normals(v, f)


# ----------------------------------------------------------------------------------------------
# colour
def _face_visibility(views: list[UndistortedView], depth: list[np.ndarray],
                     vertices: np.ndarray, faces: np.ndarray, tol_m: float = 0.005
                     ) -> np.ndarray:
    """``(C, T)`` cosine weight of each camera for each face (0 where any corner is hidden)."""
    fn = np.cross(vertices[faces[:, 1]] - vertices[faces[:, 0]],
                  vertices[faces[:, 2]] - vertices[faces[:, 0]])
    fn /= np.maximum(np.linalg.norm(fn, axis=1, keepdims=True), 1e-12)
    centre = vertices[faces].mean(axis=1)
    out = np.zeros((len(views), len(faces)), dtype=np.float32)
    for c, (view, dmap) in enumerate(zip(views, depth, strict=True)):
        uv, z = view.project(vertices)
        inside = view.inside(uv)
        ij = np.rint(np.where(inside[:, None], uv, 0)).astype(np.int64)
        dmin = cv2.erode(dmap, np.ones((3, 3), np.uint8))
        seen = inside & (z <= dmin[ij[:, 1], ij[:, 0]] + tol_m)
        to_cam = view.camera.center_world - centre
        to_cam /= np.linalg.norm(to_cam, axis=1, keepdims=True)
        cos = np.einsum("ij,ij->i", fn, to_cam)
        ok = seen[faces].all(axis=1) & (cos > 0.1)
        out[c] = np.where(ok, cos * cos, 0.0)
    return out


def vertex_colors(vertices: np.ndarray, faces: np.ndarray, cameras: list[Camera],
                  images: list[np.ndarray], *, views: list[UndistortedView] | None = None,
                  depth: list[np.ndarray] | None = None) -> np.ndarray:
    """``(N, 3)`` uint8 colours: the cos^2-weighted mean over the cameras that see each vertex."""
    views = views or [UndistortedView(c) for c in cameras]
    if depth is None:
        depth = depth_maps(views, vertices, faces)
    n = vertex_normals(vertices, faces)
    acc = np.zeros((len(vertices), 3))
    wsum = np.zeros(len(vertices))
    for view, img, dmap in zip(views, images, depth, strict=True):
        canvas = view.warp(img)
        uv, z = view.project(vertices)
        inside = view.inside(uv)
        ij = np.rint(np.where(inside[:, None], uv, 0)).astype(np.int64)
        dmin = cv2.erode(dmap, np.ones((3, 3), np.uint8))
        seen = inside & (z <= dmin[ij[:, 1], ij[:, 0]] + 0.005)
        to_cam = view.camera.center_world - vertices
        to_cam /= np.linalg.norm(to_cam, axis=1, keepdims=True)
        w = np.where(seen, np.clip(np.einsum("ij,ij->i", n, to_cam), 0, 1) ** 2, 0.0)
        col = np.stack([_sample(canvas[..., k], uv) for k in range(3)], axis=1)
        acc += w[:, None] * np.nan_to_num(col)
        wsum += w
    out = np.where(wsum[:, None] > 0, acc / np.maximum(wsum, 1e-12)[:, None], np.nan)
    # unseen vertices: the mean of their seen neighbours, repeatedly
    if np.any(~np.isfinite(out[:, 0])):
        out = _fill_from_neighbours(out, faces)
    return np.clip(np.rint(out), 0, 255).astype(np.uint8)


def _sample(channel: np.ndarray, uv: np.ndarray) -> np.ndarray:
    from capture.template.hull import sample_bilinear

    return sample_bilinear(channel.astype(np.float32), uv, border=np.nan)


def _fill_from_neighbours(values: np.ndarray, faces: np.ndarray, rounds: int = 200
                          ) -> np.ndarray:
    from scipy import sparse

    n = len(values)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    a = sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n))
    a = ((a + a.T) > 0).astype(np.float64).tocsr()
    out = values.copy()
    for _ in range(rounds):
        known = np.isfinite(out[:, 0])
        if known.all():
            break
        s = a @ np.where(known[:, None], out, 0.0)
        c = a @ known.astype(np.float64)
        fill = ~known & (c > 0)
        out[fill] = s[fill] / c[fill, None]
    return np.nan_to_num(out, nan=128.0)


def bake_texture(vertices: np.ndarray, faces: np.ndarray, cameras: list[Camera],
                 images: list[np.ndarray], *, size_px: int = 1024) -> TextureResult:
    """UV-unwrap the mesh (xatlas) and bake a texture from the best-facing unoccluded views."""
    import xatlas

    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces, dtype=np.int64)
    atlas = xatlas.Atlas()
    atlas.add_mesh(np.ascontiguousarray(vertices, dtype=np.float32),
                   np.ascontiguousarray(faces, dtype=np.uint32))
    chart = xatlas.ChartOptions()
    chart.max_iterations = 1
    pack = xatlas.PackOptions()
    pack.resolution = size_px
    pack.padding = 2
    pack.bilinear = True
    atlas.generate(chart, pack)
    _vmap, face_uv, uv = atlas[0]
    uv = np.asarray(uv, dtype=np.float64)
    face_uv = np.asarray(face_uv, dtype=np.int64).reshape(-1, 3)
    views = [UndistortedView(c) for c in cameras]
    depth = depth_maps(views, vertices, faces)
    vcol = vertex_colors(vertices, faces, cameras, images, views=views, depth=depth)
    weights = _face_visibility(views, depth, vertices, faces)  # (C, T)
    # texel -> face, rasterised in UV space (pixel centres at integers, v up)
    W = H = size_px
    px = np.stack([uv[:, 0] * W - 0.5, (1.0 - uv[:, 1]) * H - 0.5], axis=1)
    face_id = np.full((H, W), -1, dtype=np.int32)
    shift = 4
    for t, tri in enumerate(px[face_uv]):
        cv2.fillConvexPoly(face_id, np.rint(tri * (1 << shift)).astype(np.int32), int(t),
                           lineType=cv2.LINE_8, shift=shift)
    ys, xs = np.nonzero(face_id >= 0)
    tid = face_id[ys, xs]
    tri = px[face_uv[tid]]  # (P, 3, 2)
    bary = _barycentric(np.stack([xs, ys], axis=1).astype(np.float64), tri)
    points = np.einsum("pk,pkd->pd", bary, vertices[faces[tid]])
    texel_vcol = np.einsum("pk,pkd->pd", bary, vcol[faces[tid]].astype(np.float64))
    acc = np.zeros((len(points), 3))
    wsum = np.zeros(len(points))
    for c, view in enumerate(views):
        w = weights[c, tid]
        sel = np.nonzero(w > 0)[0]
        if len(sel) == 0:
            continue
        canvas = view.warp(images[c])
        uvc, _ = view.project(points[sel])
        col = np.stack([_sample(canvas[..., k], uvc) for k in range(3)], axis=1)
        ok = np.isfinite(col[:, 0])
        acc[sel[ok]] += w[sel[ok], None] * col[ok]
        wsum[sel[ok]] += w[sel[ok]]
    seen = wsum > 0
    col = np.where(seen[:, None], acc / np.maximum(wsum, 1e-12)[:, None], texel_vcol)
    tex = np.zeros((H, W, 3), dtype=np.float64)
    tex[ys, xs] = col
    # bleed the charts outwards a few texels so bilinear lookups at chart borders stay clean
    filled = face_id >= 0
    for _ in range(4):
        grown = cv2.dilate(tex.astype(np.float32), np.ones((3, 3), np.uint8))
        ring = cv2.dilate(filled.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        new = ring & ~filled
        tex[new] = grown[new]
        filled = ring
    texture = np.clip(np.rint(tex), 0, 255).astype(np.uint8)
    return TextureResult(uv=uv, face_uv=face_uv, texture=texture, vertex_colors=vcol,
                         coverage=float(seen.mean()) if len(seen) else 0.0)


def _barycentric(p: np.ndarray, tri: np.ndarray) -> np.ndarray:
    """Barycentric coordinates ``(P, 3)`` of 2-D points ``p (P, 2)`` in triangles ``(P, 3, 2)``,
    clipped to the triangle (texels on the rasterised border may fall just outside)."""
    a, b, c = tri[:, 0], tri[:, 1], tri[:, 2]
    v0, v1, v2 = b - a, c - a, p - a
    d00 = np.einsum("ij,ij->i", v0, v0)
    d01 = np.einsum("ij,ij->i", v0, v1)
    d11 = np.einsum("ij,ij->i", v1, v1)
    d20 = np.einsum("ij,ij->i", v2, v0)
    d21 = np.einsum("ij,ij->i", v2, v1)
    den = d00 * d11 - d01 * d01
    den = np.where(np.abs(den) < 1e-12, 1e-12, den)
    v = (d11 * d20 - d01 * d21) / den
    w = (d00 * d21 - d01 * d20) / den
    bary = np.clip(np.stack([1.0 - v - w, v, w], axis=1), 0.0, 1.0)
    return bary / bary.sum(axis=1, keepdims=True)
