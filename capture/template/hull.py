"""A distance-based visual hull from keyed silhouettes, carved coarse to fine, closed.

Each camera's mask becomes a signed distance image (pixels; positive inside the silhouette, the
silhouette edge half-way between a foreground and a background pixel centre). A world point X
takes from camera c the value ``d_c(X) = sdf_c(project_c(X)) * z_c(X) / f_c`` (pixels scaled
to metres at X's depth) and the hull field is ``F(X) = min_c d_c(X)``: positive inside every
silhouette, zero on the hull, and roughly the metric distance to the hull nearby. Cameras that
do not see X (outside the image or behind) do not constrain it. Because F is continuous, the
zero level set found by marching cubes sits between voxel corners with sub-voxel accuracy (field
notes Sec. 4: 1.7 mm mean at 7.8 mm voxels on a synthetic body, where binary carving lost the
hands).

Coarse to fine: F is evaluated on a coarse grid over the capture volume, the box around its
positive part becomes the working volume, and each finer level (voxel halved) re-evaluates F only
where the trilinear interpolation of the level above is within ``3 h`` of zero (F is about
1-Lipschitz, so farther voxels cannot change sign); the rest keeps the interpolated values.

Shapes: C cameras, N vertices, T triangles.
"""

from __future__ import annotations

import time
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from rig.camera import Camera
from rig.errors import ConfigError, StudioError
from rig.geometry.distance_crops import signed_distance

_FAR = 1.0e3
"""Field value (metres) where no camera constrains a point."""


@dataclass
class HullConfig:
    """How :func:`visual_hull` carves."""

    voxel_m: float = 0.01
    """Finest voxel edge (the marching-cubes mesh has edges of about half of it; the field is
    continuous, so the surface sits between the voxel corners with sub-voxel accuracy)."""
    coarse_voxel_m: float = 0.04
    """Voxel edge of the first level (halved down to ``voxel_m``)."""
    volume_min_m: tuple[float, float, float] = (-1.6, -1.6, -0.05)
    """Lower corner of the capture volume searched for the subject."""
    volume_max_m: tuple[float, float, float] = (1.6, 1.6, 2.4)
    """Upper corner of the capture volume."""
    margin_m: float = 0.04
    """Margin around the coarse hull's bounding box."""
    min_views: int = 3
    """A hull point must lie inside this many camera images, else it is not constrained enough."""
    floor_z_m: float | None = 0.0
    """Clip the hull below this height (the studio floor); ``None`` keeps everything."""


@dataclass
class HullResult:
    """The carved hull mesh and what the carving saw."""

    vertices: np.ndarray
    """``(N, 3)`` float64 world positions, metres."""
    faces: np.ndarray
    """``(T, 3)`` int64 triangles, counter-clockwise seen from outside."""
    voxel_m: float
    """Voxel edge of the final level."""
    views: np.ndarray
    """``(N,)`` number of cameras whose image contains each vertex."""
    elapsed_s: float
    field: SilhouetteField | None = None
    """The hull field that was carved (for later queries, e.g. hem heights)."""


class UndistortedView:
    """A camera resampled to an ideal pinhole with the same focal lengths (distortion removed).

    ``K`` is the camera's K with the principal point moved by ``pad_px`` so that the canvas
    ``(W + 2 pad, H + 2 pad)`` holds the whole distorted image; projecting into it is one matrix
    product and a division. :meth:`warp` resamples an image of the camera onto the canvas
    (bilinear); :attr:`valid` marks canvas pixels that come from inside the real image.
    """

    def __init__(self, camera: Camera, pad_px: int | None = None) -> None:
        self.camera = camera
        w, h = camera.image_size
        pad = int(round(0.08 * max(w, h))) if pad_px is None else int(pad_px)
        self.pad_px = pad
        self.size = (w + 2 * pad, h + 2 * pad)
        K = np.array(camera.K, dtype=np.float64).copy() if camera.is_opencv else _mrcal_k(camera)
        K[0, 2] += pad
        K[1, 2] += pad
        self.K = K
        self.map_x, self.map_y = self._maps()
        ones = np.ones((h, w), np.float32)
        self.valid = cv2.remap(ones, self.map_x, self.map_y, cv2.INTER_NEAREST,
                               borderMode=cv2.BORDER_CONSTANT, borderValue=0.0) > 0.5
        self.R = np.asarray(camera.R_cam_world, dtype=np.float64)
        self.t = np.asarray(camera.t_cam_world, dtype=np.float64)

    def _maps(self) -> tuple[np.ndarray, np.ndarray]:
        cam = self.camera
        if cam.is_opencv:
            return cv2.initUndistortRectifyMap(cam.K, cam.dist14, None, self.K, self.size,
                                               cv2.CV_32FC1)
        # other lens models: project the canvas rays through the camera (slow, exact)
        import mrcal

        wc, hc = self.size
        u, v = np.meshgrid(np.arange(wc, dtype=np.float64), np.arange(hc, dtype=np.float64))
        rays = np.stack([(u - self.K[0, 2]) / self.K[0, 0], (v - self.K[1, 2]) / self.K[1, 1],
                         np.ones_like(u)], axis=-1).reshape(-1, 3)
        src = mrcal.project(rays, cam.model[len("mrcal:"):], cam.mrcal_intrinsics)
        src = src.reshape(hc, wc, 2).astype(np.float32)
        return src[..., 0].copy(), src[..., 1].copy()

    def warp(self, image: np.ndarray, interpolation: int = cv2.INTER_LINEAR,
             border_value: float = 0.0) -> np.ndarray:
        """``image`` of the camera ``(H, W[, ch])`` resampled onto the pinhole canvas."""
        return cv2.remap(np.asarray(image), self.map_x, self.map_y, interpolation,
                         borderMode=cv2.BORDER_CONSTANT, borderValue=border_value)

    def project(self, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """``(uv (P, 2), z (P,))``: canvas pixels and camera depth of world ``points (P, 3)``.

        Points behind the camera get ``uv = -1e6`` (outside every canvas).
        """
        P = np.asarray(points)
        R, t = self.R, self.t
        x, y, zc = (P[:, 0], P[:, 1], P[:, 2])
        X = R[0, 0] * x + R[0, 1] * y + R[0, 2] * zc + t[0]
        Y = R[1, 0] * x + R[1, 1] * y + R[1, 2] * zc + t[1]
        z = R[2, 0] * x + R[2, 1] * y + R[2, 2] * zc + t[2]
        front = z > 1e-9
        zi = 1.0 / np.where(front, z, 1.0)
        uv = np.empty((len(P), 2))
        uv[:, 0] = np.where(front, self.K[0, 0] * X * zi + self.K[0, 2], -1e6)
        uv[:, 1] = np.where(front, self.K[1, 1] * Y * zi + self.K[1, 2], -1e6)
        return uv, z

    def inside(self, uv: np.ndarray) -> np.ndarray:
        """``(P,)`` bool: canvas pixel inside the real image (finite, on a valid pixel)."""
        w, h = self.size
        ok = np.all(np.isfinite(uv), axis=1)
        ij = np.zeros((len(uv), 2), dtype=np.int64)
        ij[ok] = np.rint(uv[ok]).astype(np.int64)
        ok &= (ij[:, 0] >= 0) & (ij[:, 0] < w) & (ij[:, 1] >= 0) & (ij[:, 1] < h)
        ok[ok] = self.valid[ij[ok, 1], ij[ok, 0]]
        return ok


def _mrcal_k(camera: Camera) -> np.ndarray:
    assert camera.mrcal_intrinsics is not None  # called for mrcal lenses only
    fx, fy, cx, cy = (float(v) for v in camera.mrcal_intrinsics[:4])
    return np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]])


def depth_maps(views: Sequence[UndistortedView], vertices: np.ndarray, faces: np.ndarray
               ) -> list[np.ndarray]:
    """Camera z ``(H', W')`` float32 of the mesh ``vertices (N, 3)``, ``faces (T, 3)`` at each
    pixel centre of every view's canvas, ``inf`` where empty.

    One GL context for all views, the mesh uploaded once
    (:meth:`rig.render.pinhole.PinholeRenderer.camera_depth`).
    """
    from rig.render import Mesh, PinholeRenderer

    mesh = [Mesh(vertices, faces)]
    with PinholeRenderer() as renderer:
        return [renderer.camera_depth(view.K, view.camera.T_cam_world, view.size, mesh,
                                      cache_keys=["mesh"]) for view in views]


class SilhouetteField:
    """Per-camera signed distance images and the hull field ``F`` (see the module doc)."""

    def __init__(self, cameras: list[Camera], masks: list[np.ndarray], *,
                 min_views: int = 2) -> None:
        if len(cameras) != len(masks):
            raise ConfigError(f"{len(cameras)} cameras but {len(masks)} masks")
        self.cameras = cameras
        self.min_views = min_views
        self.views = [UndistortedView(c) for c in cameras]
        # the distance image is smooth, so resampling it onto the pinhole canvas costs nothing;
        # canvas pixels outside the real image do not constrain the hull (+FAR)
        self.sdf = []
        for view, mask in zip(self.views, masks, strict=True):
            # positive inside; the frame's edge does not close the silhouette
            sdf = view.warp(np.clip(-signed_distance(mask, border="unknown"), -_FAR, _FAR))
            sdf[~view.valid] = _FAR
            self.sdf.append(sdf)
        self.focal = [0.5 * (v.K[0, 0] + v.K[1, 1]) for v in self.views]

    def __call__(self, points: np.ndarray) -> np.ndarray:
        """``F (P,)`` for world points ``(P, 3)``; points inside fewer than ``min_views``
        camera images are outside (``-FAR``): nothing could carve them."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        field = np.full(len(points), _FAR)
        seen = np.zeros(len(points), dtype=np.int32)
        for view, sdf, f in zip(self.views, self.sdf, self.focal, strict=True):
            uv, z = view.project(points)
            raw = sample_bilinear(sdf, uv, border=_FAR)
            ok = (z > 0) & (raw < 0.5 * _FAR)
            seen += ok
            np.minimum(field, np.where(ok, raw * (z / f), _FAR), out=field)
        return np.where(seen >= self.min_views, field, -_FAR)

    def view_counts(self, points: np.ndarray) -> np.ndarray:
        """``(P,)`` number of cameras whose image contains each point."""
        points = np.asarray(points, dtype=np.float64).reshape(-1, 3)
        return np.sum([v.inside(v.project(points)[0]) for v in self.views], axis=0)


def sample_bilinear(image: np.ndarray, uv: np.ndarray, border: float | None = None
                    ) -> np.ndarray:
    """Bilinear samples ``(P,)`` of a single-channel image at pixels ``uv (P, 2)``.

    Outside the image: ``border`` when given, else the nearest edge value.
    """
    return sample_bilinear32(image, uv, border).astype(np.float64)


def sample_bilinear32(image: np.ndarray, uv: np.ndarray, border: float | None = None
                      ) -> np.ndarray:
    """:func:`sample_bilinear` in float32 (``cv2.remap`` with a two-channel map): ``(P,)``."""
    n = len(uv)
    if n == 0:
        return np.zeros(0, dtype=np.float32)
    cols = 1024
    rows = -(-n // cols)
    m = np.zeros((rows * cols, 2), dtype=np.float32)
    m[:n] = uv
    mode = cv2.BORDER_REPLICATE if border is None else cv2.BORDER_CONSTANT
    out = cv2.remap(np.asarray(image, dtype=np.float32), m.reshape(rows, cols, 2), None,
                    cv2.INTER_LINEAR, borderMode=mode,
                    borderValue=0.0 if border is None else float(border))
    return out.reshape(-1)[:n]


def _grid(lo: np.ndarray, h: float, shape: tuple[int, ...]) -> np.ndarray:
    axes = [lo[i] + h * np.arange(shape[i]) for i in range(3)]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1).reshape(-1, 3)


def _evaluate(field: SilhouetteField, points: np.ndarray, chunk: int = 500_000) -> np.ndarray:
    out = np.empty(len(points), dtype=np.float32)
    for s in range(0, len(points), chunk):
        out[s:s + chunk] = field(points[s:s + chunk])
    return out


def _upsample2(values: np.ndarray) -> np.ndarray:
    """Trilinear upsampling by exactly 2 on aligned grids: ``(X, Y, Z) -> (2X-1, 2Y-1, 2Z-1)``."""
    out = values
    for axis in range(3):
        n = out.shape[axis]
        shape = list(out.shape)
        shape[axis] = 2 * n - 1
        up = np.empty(shape, dtype=np.float32)
        even = [slice(None)] * 3
        odd = [slice(None)] * 3
        even[axis] = slice(0, None, 2)
        odd[axis] = slice(1, None, 2)
        lo = [slice(None)] * 3
        hi = [slice(None)] * 3
        lo[axis] = slice(0, n - 1)
        hi[axis] = slice(1, n)
        up[tuple(even)] = out
        up[tuple(odd)] = 0.5 * (out[tuple(lo)] + out[tuple(hi)])
        out = up
    return out


_SHELL = 2.5
"""Re-evaluate voxels whose interpolated field is within this many coarse voxels of zero: a
voxel within one fine voxel of the surface has |interpolated F| <= (1/2 + sqrt(3)) h."""


def carve_field(field: SilhouetteField, config: HullConfig
                ) -> tuple[np.ndarray, np.ndarray, float]:
    """The hull field on the finest grid: ``(values (X, Y, Z) float32, origin (3,), h)``."""
    cfg = config
    if not 0 < cfg.voxel_m <= cfg.coarse_voxel_m:
        raise ConfigError(f"need 0 < voxel_m <= coarse_voxel_m, got {cfg.voxel_m}, "
                          f"{cfg.coarse_voxel_m}")
    levels = max(0, int(round(np.log2(cfg.coarse_voxel_m / cfg.voxel_m))))
    h = cfg.voxel_m * 2 ** levels
    lo, hi = np.array(cfg.volume_min_m, float), np.array(cfg.volume_max_m, float)
    shape = tuple(int(np.ceil((hi[i] - lo[i]) / h)) + 1 for i in range(3))
    values = _evaluate(field, _grid(lo, h, shape)).reshape(shape)
    inside = np.argwhere(values > 0)
    if len(inside) == 0:
        raise StudioError("the silhouettes have no common volume: every point of the capture "
                          "volume falls outside some camera's mask (check that the masks belong "
                          "to these cameras and the calibration's world frame)")
    # the working box: the coarse hull's bounding box plus a margin
    origin = lo + (inside.min(axis=0) - 1) * h - cfg.margin_m
    top = lo + (inside.max(axis=0) + 1) * h + cfg.margin_m
    shape = tuple(int(np.ceil((top[i] - origin[i]) / h)) + 1 for i in range(3))
    values = _evaluate(field, _grid(origin, h, shape)).reshape(shape)
    for _ in range(levels):
        values = _upsample2(values)
        near = np.abs(values) < _SHELL * h
        h /= 2.0
        idx = np.nonzero(near)
        pts = origin + h * np.stack(idx, axis=1)
        values[idx] = _evaluate(field, pts)
    return values, origin, h


def _largest_piece(vertices: np.ndarray, faces: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The connected piece with the most faces, unreferenced vertices dropped (order kept)."""
    from scipy import sparse
    from scipy.sparse import csgraph

    n = len(vertices)
    rows = np.concatenate([faces[:, 0], faces[:, 1]])
    cols = np.concatenate([faces[:, 1], faces[:, 2]])
    a = sparse.coo_matrix((np.ones(len(rows), dtype=np.int8), (rows, cols)), shape=(n, n))
    _, labels = csgraph.connected_components(a, directed=False)
    face_label = labels[faces[:, 0]]
    keep = faces[face_label == np.argmax(np.bincount(face_label))]
    used = np.unique(keep)
    remap = np.full(n, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    return vertices[used], remap[keep]


def visual_hull(cameras: list[Camera], masks: list[np.ndarray],
                config: HullConfig | None = None) -> HullResult:
    """Carve the visual hull of the masks and mesh it (largest closed piece).

    Args:
        cameras: C calibrated cameras.
        masks: C foreground masks ``(H, W)`` bool, one per camera.
        config: carving parameters.
    Returns:
        the closed, outward-oriented hull mesh.
    Raises:
        StudioError: the silhouettes do not intersect, or the hull is open.
    """
    from skimage.measure import marching_cubes

    cfg = config or HullConfig()
    t0 = time.perf_counter()
    field = SilhouetteField(cameras, masks, min_views=min(cfg.min_views, len(cameras)))
    values, origin, h = carve_field(field, cfg)
    if cfg.floor_z_m is not None:
        z = origin[2] + h * np.arange(values.shape[2])
        values[:, :, z < cfg.floor_z_m] = -h
    # pad with "outside" so that the surface is closed at the box faces
    padded = np.pad(values, 1, constant_values=-h)
    verts, faces, _, _ = marching_cubes(padded, 0.0, spacing=(h, h, h),
                                        allow_degenerate=False)
    verts = verts.astype(np.float64) + origin - h
    verts, faces = _largest_piece(verts, faces.astype(np.int64))
    # skimage orients normals towards decreasing values (outside): check by the signed volume
    if _signed_volume(verts, faces) < 0:
        faces = faces[:, ::-1].copy()
    return HullResult(verts, faces, h, field.view_counts(verts), time.perf_counter() - t0,
                      field)


def _signed_volume(vertices: np.ndarray, faces: np.ndarray) -> float:
    a, b, c = (vertices[faces[:, i]] for i in range(3))
    return float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum() / 6.0)


# ----------------------------------------------------------------------------------------------
# input checks
@dataclass(frozen=True)
class SilhouetteCheck:
    """How well the hull re-projects onto one camera's mask."""

    camera: str
    iou: float
    """Intersection over union of the mask and the hull's projection."""
    border_px: int
    """Mask pixels on the image border (the subject is cut off there)."""


def check_silhouettes(cameras: list[Camera], masks: list[np.ndarray], vertices: np.ndarray,
                      faces: np.ndarray) -> list[SilhouetteCheck]:
    """Project the hull into every camera and compare with its mask.

    The hull is the intersection of all silhouette cones, so its projection can only shrink a
    mask: a camera whose mask is much larger than the projection (low IoU) disagrees with the
    other cameras (a wrong mask, another frame, or a miscalibrated camera).
    """
    views = [UndistortedView(cam) for cam in cameras]
    out = []
    for view, depth, mask in zip(views, depth_maps(views, vertices, faces), masks, strict=True):
        # compared on the distortion-free canvas (the mask resampled onto it, nearest):
        # the pixels there are within a few per cent of the camera's own in area
        proj = np.isfinite(depth) & view.valid
        m = np.asarray(mask, dtype=bool)
        mc = view.warp(m.astype(np.uint8), cv2.INTER_NEAREST) > 0
        inter = np.logical_and(proj, mc).sum()
        union = np.logical_or(proj, mc).sum()
        border = int(m[0].sum() + m[-1].sum() + m[:, 0].sum() + m[:, -1].sum())
        out.append(SilhouetteCheck(view.camera.name, float(inter / max(union, 1)), border))
    return out


def check_coverage(result: HullResult, cameras: list[Camera], *, min_views: int) -> None:
    """Raise :class:`StudioError` when part of the hull lies inside fewer than ``min_views``
    camera images, naming the height range and the cameras that do see it."""
    few = result.views < min_views
    if not np.any(few):
        return
    frac = float(few.mean())
    pts = result.vertices[few]
    z_lo, z_hi = np.percentile(pts[:, 2], [5, 95])
    field_views = [UndistortedView(c) for c in cameras]
    centre = pts.mean(axis=0, keepdims=True)
    seeing = [c.name for c, v in zip(cameras, field_views, strict=True)
              if v.inside(v.project(centre)[0])[0]]
    raise StudioError(
        f"{100 * frac:.1f} % of the subject's surface (heights {z_lo:.2f}-{z_hi:.2f} m) is inside "
        f"fewer than {min_views} camera images (seen by: {', '.join(seeing) or 'none'}): that "
        "body part is cut off in the other cameras; frame the subject fully in every camera")
