"""Rendering meshes into calibrated cameras, lens distortion included.

:class:`Renderer` is a :class:`rig.render.pinhole.PinholeRenderer` for cameras of one image
size. Lens distortion is exact up to resampling: each camera first renders an ideal pinhole
image (``supersample`` times finer, wide enough to cover the distorted image), which is then
resampled through the exact inverse lens map. For every output pixel centre ``(u, v)``: pixels
-> distorted normalised -> :func:`rig.geometry.projection.unproject` (Newton, exact to 1e-12)
-> pinhole pixel. Colour is box-filtered over the output pixel's footprint in the pinhole image
and read bilinearly; mask, depth and face ids take the nearest pinhole sample. Maps are cached
per set of intrinsics (they do not depend on the pose).

Ground truth (``RenderResult.mask``): a pixel is foreground iff the ray through its centre hits
the mesh. The GL rasteriser covers exactly the pinhole samples whose centres lie inside a
projected triangle; an output pixel takes the pinhole sample nearest to its ray, which is
*the* ray through its centre when there is no distortion and ``supersample`` is odd (the grids
are aligned so), and within ``0.5 / supersample`` output pixels of it otherwise.

Conventions: OpenCV pixels (the centre of the top-left pixel is (0, 0)), camera z forward,
y down; textures as in :mod:`rig.render.mesh`. Shapes: N vertices, F faces, M landmarks.
"""

from __future__ import annotations

from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np

from rig.camera import Camera
from rig.errors import ConfigError, StudioError, check_shape
from rig.geometry.projection import project, unproject, world_to_camera
from rig.render.mesh import Mesh
from rig.render.pinhole import Draw, PinholeRenderer, Shading


@dataclass
class RenderResult:
    """What one camera sees. H, W: the camera's image size."""

    rgb: np.ndarray
    """(H, W, 3) float32 linear radiance (0 where empty)."""
    mask: np.ndarray
    """(H, W) bool: the ray through the pixel centre hits a mesh."""
    depth: np.ndarray
    """(H, W) float32 camera z of the hit, metres (inf where empty)."""
    face_id: np.ndarray
    """(H, W) int32 index of the face hit, counted over the draws in order (-1 where empty)."""


@dataclass(frozen=True)
class PinholeView:
    """The ideal pinhole image a camera is resampled from, and the exact inverse lens map."""

    K: np.ndarray
    """(3, 3) intrinsics of the pinhole image (``supersample`` x the camera's focal length)."""
    size: tuple[int, int]
    """(width, height) of the pinhole image."""
    map_x: np.ndarray
    """(H, W) float32 pinhole x of each output pixel centre's ray."""
    map_y: np.ndarray
    """(H, W) float32 pinhole y of each output pixel centre's ray."""
    nearest: np.ndarray
    """(H, W) int64 flat index of the nearest pinhole sample."""
    valid: np.ndarray | None
    """(H, W) bool, False where the lens map could not be inverted; None when all are valid."""


@dataclass
class PinholeLayers:
    """Raw buffers of a pinhole render (h, w: the pinhole image size)."""

    view: PinholeView
    rgb: np.ndarray
    """(h, w, 4) float32 linear radiance (alpha unused)."""
    geometry: np.ndarray
    """(h, w, 2) float32 camera z and face id + 1 (0 where empty)."""


class Renderer(PinholeRenderer):
    """Renders meshes into cameras of one image size, through one reusable GL context.

    Create one per process (a GL context does not survive ``fork``) and reuse it for every
    frame and camera; :meth:`release` (or a ``with`` block) frees it. Renderers may coexist in
    one process: each makes its context current for its own calls.

    Args:
        width, height: output image size in pixels; cameras must match it.
        supersample: pinhole samples per output pixel along each axis. 1 (the default, the
            fastest: studio sessions) point-samples colour; 2 or 3 box-filter it over the
            pixel (anti-aliasing, e.g. for calibration targets) at 4 or 9 times the fill cost.
            Odd values keep the nearest sample exactly on the pixel centre for undistorted
            cameras.
        near_m, far_m: clip planes (camera z), metres.
        max_fov_scale: the pinhole image is at most this many times the output size per
            axis; output pixels whose rays fall outside it (extreme distortion) are empty.
    """

    def __init__(self, width: int, height: int, supersample: int = 1, *, near_m: float = 0.05,
                 far_m: float = 100.0, max_fov_scale: float = 3.0, view_cache_size: int = 16):
        if width < 1 or height < 1:
            raise ConfigError(f"image size must be positive, got {width} x {height}")
        if int(supersample) != supersample or supersample < 1:
            raise ConfigError(f"supersample must be a positive integer, got {supersample}")
        self.width, self.height = int(width), int(height)
        self.supersample = int(supersample)
        self.max_fov_scale = float(max_fov_scale)
        self._views: OrderedDict[bytes, PinholeView] = OrderedDict()
        self._view_cache_size = view_cache_size
        super().__init__(near_m=near_m, far_m=far_m)

    def release(self) -> None:
        """Free every GL object and the context; the renderer is unusable afterwards."""
        super().release()
        self._views.clear()

    def __enter__(self) -> Renderer:
        return self

    # --- the lens map ----------------------------------------------------------------------
    def view(self, camera: Camera) -> PinholeView:
        """The pinhole image and exact inverse lens map of ``camera`` (cached per intrinsics)."""
        if camera.image_size != (self.width, self.height):
            raise ConfigError(f"camera {camera.name!r} has image size {camera.image_size}, this "
                              f"renderer renders {(self.width, self.height)}: make one renderer "
                              "per image size")
        key = b"".join([camera.model.encode(), camera.K.tobytes(), camera.dist.tobytes(),
                        b"" if camera.mrcal_intrinsics is None
                        else camera.mrcal_intrinsics.tobytes()])
        view = self._views.get(key)
        if view is None:
            view = self._make_view(camera)
            self._views[key] = view
            while len(self._views) > self._view_cache_size:
                self._views.popitem(last=False)
        else:
            self._views.move_to_end(key)
        return view

    def _make_view(self, camera: Camera) -> PinholeView:
        w, h, s = self.width, self.height, self.supersample
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        uv = np.stack([u, v], axis=-1).reshape(-1, 2)  # (H W, 2) output pixel centres
        xy: np.ndarray = np.empty_like(uv)
        valid: np.ndarray = np.empty(len(uv), dtype=bool)
        cam0 = camera.with_pose(np.eye(3), np.zeros(3))
        chunk = 1 << 14  # Newton runs until the slowest pixel of a batch converges
        for i in range(0, len(uv), chunk):
            part = uv[i:i + chunk]
            xy_i = unproject(part, camera)[:, :2]  # undistorted normalised (exact inverse)
            # keep only rays the lens model maps back onto their pixel (Newton converged)
            with np.errstate(invalid="ignore", over="ignore"):
                back = project(np.concatenate([xy_i, np.ones((len(part), 1))], axis=1), cam0)
                valid[i:i + chunk] = (np.all(np.abs(back - part) < 1e-6, axis=1)
                                      & np.all(np.isfinite(xy_i), axis=1))
            xy[i:i + chunk] = xy_i
        xy, valid = xy.reshape(h, w, 2), valid.reshape(h, w)
        K = camera.K
        p = np.stack([K[0, 0] * xy[..., 0] + K[0, 1] * xy[..., 1] + K[0, 2],
                      K[1, 1] * xy[..., 1] + K[1, 2]], axis=-1)  # ideal pinhole pixels
        half = (self.max_fov_scale - 1.0) / 2.0
        with np.errstate(invalid="ignore"):
            valid &= ((p[..., 0] >= -half * w) & (p[..., 0] <= (1 + half) * w)
                      & (p[..., 1] >= -half * h) & (p[..., 1] <= (1 + half) * h))
        if not valid.any():
            raise StudioError(f"camera {camera.name!r}: no pixel of the lens model could be "
                              "inverted; check its distortion coefficients")
        margin = s + 2  # box filter half-width + bilinear neighbour
        pv = p[valid]
        # integer offsets keep pinhole samples at s * (integer pixel) for undistorted cameras
        ox = margin - int(np.floor(s * pv[:, 0].min()))
        oy = margin - int(np.floor(s * pv[:, 1].min()))
        size = (int(np.ceil(s * pv[:, 0].max())) + ox + margin + 1,
                int(np.ceil(s * pv[:, 1].max())) + oy + margin + 1)
        K_pin = np.array([[s * K[0, 0], s * K[0, 1], s * K[0, 2] + ox],
                          [0.0, s * K[1, 1], s * K[1, 2] + oy], [0.0, 0.0, 1.0]])
        q = np.where(valid[..., None], s * p + np.array([ox, oy]), -1.0e4)
        qi = np.clip(np.rint(q), 0, np.array(size) - 1).astype(np.int64)
        nearest = qi[..., 1] * size[0] + qi[..., 0]
        return PinholeView(K=K_pin, size=size, map_x=q[..., 0].astype(np.float32),
                           map_y=q[..., 1].astype(np.float32), nearest=nearest,
                           valid=None if valid.all() else valid)

    # --- rendering -------------------------------------------------------------------------
    def render_pinhole(self, camera: Camera, draws: Sequence[Draw],
                       shading: Shading | None = None) -> PinholeLayers:
        """Render ``draws`` into ``camera``'s ideal pinhole image (see :meth:`view`)."""
        view = self.view(camera)
        rgb, geometry = self.render_canvas(view.K, view.size, camera.T_cam_world, draws, shading)
        return PinholeLayers(view=view, rgb=rgb, geometry=geometry)

    def resample_color(self, view: PinholeView, rgb: np.ndarray) -> np.ndarray:
        """(h, w, C) pinhole colour -> (H, W, 3) float32 output colour (box filter + bilinear)."""
        s = self.supersample
        if s > 1:
            # the output pixel's footprint: s pinhole samples per axis, trapezoid for even s
            k = np.ones(s + 1 - s % 2, dtype=np.float32)
            if s % 2 == 0:
                k[0] = k[-1] = 0.5
            k /= s
            rgb = cv2.sepFilter2D(rgb, -1, k, k, borderType=cv2.BORDER_REPLICATE)
        out = cv2.remap(rgb, view.map_x, view.map_y, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return np.ascontiguousarray(out[..., :3])

    def resample(self, layers: PinholeLayers) -> RenderResult:
        """Resample pinhole layers through the inverse lens map into the camera's image."""
        view = layers.view
        rgb = self.resample_color(view, layers.rgb)
        # one gather of (z, id + 1) float32 pairs, viewed as 8-byte items
        pairs = np.take(layers.geometry.reshape(-1).view(np.uint64), view.nearest)
        geom = pairs.view(np.float32).reshape(*view.nearest.shape, 2)
        face = geom[..., 1].astype(np.int32) - 1
        depth = geom[..., 0]
        if view.valid is not None:
            face[~view.valid] = -1
        mask = face >= 0
        depth = np.where(mask, depth, np.float32(np.inf))
        return RenderResult(rgb=rgb, mask=mask, depth=depth, face_id=face)

    def render(self, camera: Camera, draws: Sequence[Draw],
               shading: Shading | None = None) -> RenderResult:
        """Render ``draws`` into ``camera`` with its lens distortion."""
        return self.resample(self.render_pinhole(camera, draws, shading))

    def render_mesh(self, camera: Camera, vertices_world: np.ndarray, faces: np.ndarray,
                    uv: np.ndarray | None = None, texture: np.ndarray | None = None,
                    vertex_colors: np.ndarray | None = None) -> RenderResult:
        """Render one unlit mesh (rgb = linear albedo) into ``camera``.

        Args:
            camera: an OpenCV (or mrcal) camera of this renderer's image size.
            vertices_world: (N, 3) metres. faces: (F, 3) indices.
            uv: (N, 2) or (F, 3, 2) texture coordinates (v up), with ``texture``
                (H, W, 3) uint8 sRGB; or ``vertex_colors`` (N, 3) (see :class:`Mesh`).
        Returns:
            :class:`RenderResult` with H, W the camera's image size.
        """
        mesh = Mesh(vertices_world, faces, uv=uv, texture=texture, vertex_colors=vertex_colors)
        return self.render(camera, [Draw(mesh)])


def landmark_visibility(camera: Camera, points_world: np.ndarray, depth: np.ndarray,
                        tolerance_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Project landmarks and test them against a rendered depth buffer.

    A landmark is visible iff it is in front of the camera, projects inside the image (its
    nearest pixel exists) and the depth buffer there is not closer than its own camera z minus
    ``tolerance_m`` (landmarks inside the body, like joint centres, need a tolerance about the
    body's half thickness). Empty pixels (inf) never occlude.

    Args:
        camera: the camera ``depth`` was rendered for.
        points_world: (M, 3) metres.
        depth: (H, W) camera z, metres, inf where empty (:attr:`RenderResult.depth`).
        tolerance_m: how far behind the visible surface a landmark may lie.
    Returns:
        uv (M, 2) pixels (NaN behind the camera), visible (M,) bool.
    """
    points_world = np.asarray(points_world, dtype=np.float64)
    check_shape(points_world, (None, 3), "points_world")
    check_shape(depth, (camera.height, camera.width), "depth")
    uv = project(points_world, camera)
    z = world_to_camera(points_world, camera)[:, 2]
    with np.errstate(invalid="ignore"):
        ij = np.rint(uv).astype(np.float64)
        inside = (z > 0) & np.all(np.isfinite(uv), axis=-1) & (ij[:, 0] >= 0) & (ij[:, 1] >= 0) \
            & (ij[:, 0] < camera.width) & (ij[:, 1] < camera.height)
    visible = np.zeros(len(points_world), dtype=bool)
    iu, iv = ij[inside, 0].astype(int), ij[inside, 1].astype(int)
    visible[inside] = depth[iv, iu] >= z[inside] - tolerance_m
    return uv, visible


__all__ = ["PinholeLayers", "PinholeView", "RenderResult", "Renderer", "landmark_visibility"]
