"""Physically exact renders of calibration boards, and board poses for a simulated capture.

Each output pixel averages ``s x s`` sub-samples (a box filter over the pixel's area). Every
sub-sample is unprojected through the camera's full lens model to a ray, the ray meets the board
plane, and the board's albedo is evaluated analytically at that point from the square parity and
the cv2.aruco marker bits (cell by cell, no texture image: corner positions are exact). Then
illumination, a studio background, vignetting, Gaussian blur, sensor noise and 8-bit
quantisation. The truth is the projection of ``Board.corner_points()`` through
``rig.geometry.projection.project``.

Grey levels are linear in irradiance (a raw mono sensor). Frames: docs/conventions.md and
rig/boards.py (board frame: printed face at z = 0, z into the board).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass
from typing import Literal

import cv2
import numpy as np

from rig.boards import Board
from rig.camera import Camera
from rig.errors import ConfigError, check_shape
from rig.geometry.projection import (
    distort_normalized,
    pixels_to_normalized,
    project,
    unproject,
)

SubsamplePattern = Literal["rotated", "grid"]


@dataclass(frozen=True)
class BoardRenderConfig:
    """How a board image is formed. Grey levels are 8-bit digital numbers."""

    supersample: int = 2
    """Sub-samples per pixel along each axis: a box filter of ``s x s`` equally weighted
    samples."""
    subsample_pattern: SubsamplePattern = "rotated"
    """Where the samples sit in the pixel: ``rotated`` grid (default) or regular ``grid``
    (see :func:`subsample_offsets`)."""
    blur_sigma_px: float = 0.6
    """Gaussian blur (lens and sensor) standard deviation in pixels; 0 turns it off."""
    noise_sigma_grey: float = 2.0
    """Gaussian read noise, grey levels; 0 turns it off."""
    poisson_noise: bool = False
    """Add photon shot noise (Poisson in electrons, see ``full_well_electrons``)."""
    full_well_electrons: float = 8000.0
    """Electrons at grey level 255, which sets the shot-noise scale."""
    white_grey: float = 210.0
    """Grey level of the white print under nominal light."""
    black_grey: float = 22.0
    """Grey level of the black print under nominal light."""
    back_albedo: float = 0.45
    """Reflectance of the unprinted back of a one-sided board, between black (0) and white (1)."""
    wall_grey: float = 105.0
    """Grey level of the studio wall (a green screen seen by a mono sensor)."""
    wall_gradient: float = 0.25
    """Relative brightening of the wall towards the ceiling (per unit of the ray's up component)."""
    floor_grey: float = 70.0
    """Grey level of the floor near the centre of the studio."""
    floor_radius_m: float = 5.0
    """Floor radius; rays that meet the floor further out see the wall."""
    vignetting: float = 0.15
    """Relative fall-off of brightness at the image corners (cos^4-like, quadratic in radius)."""
    max_obliquity_deg: float = 80.0
    """A corner counts as visible only if the face is seen at most this far from its normal."""


@dataclass(frozen=True)
class BoardLighting:
    """Light on the board face: ``gain * (1 + g . (x - centre))``, x in the face's frame."""

    gain: float = 1.0
    """Overall brightness relative to nominal."""
    gradient_per_m: tuple[float, float] = (0.0, 0.0)
    """Relative change of brightness per metre along the face's x and y axes."""

    @classmethod
    def random(cls, rng: np.random.Generator, strength: float = 1.0) -> BoardLighting:
        """A plausible studio light: gain 0.85-1.1, gradient up to 0.25 * strength per metre."""
        angle = rng.uniform(0.0, 2.0 * np.pi)
        g = strength * rng.uniform(0.0, 0.25)
        gain = float(rng.uniform(0.85, 1.1))
        return cls(gain, (float(g * np.cos(angle)), float(g * np.sin(angle))))


@dataclass
class BoardRender:
    """One rendered image and its exact truth."""

    image: np.ndarray
    """(H, W) uint8 grey image."""
    corners_px: np.ndarray
    """(P, 2) true pixel of every board corner (``Board.corner_points`` order); NaN behind."""
    visible: np.ndarray
    """(P,) bool: in the image, in front of the camera, on a face that faces the camera, seen
    at most ``max_obliquity_deg`` from the face normal."""
    face: int | None
    """The face the camera sees: 0 front, 1 back print, -1 the plain back of a one-sided board,
    None when the board is out of view or seen edge-on."""


# ----------------------------------------------------------------------------------------------
# rays
def subsample_offsets(supersample: int, pattern: SubsamplePattern = "rotated") -> np.ndarray:
    """(s, s, 2) offsets (du, dv) of the sub-samples from the pixel centre, indexed [j, i].

    ``grid``: the regular grid ``((i + 0.5) / s - 0.5, (j + 0.5) / s - 0.5)``. ``rotated``: that
    grid turned by atan(1 / s) and scaled by sqrt(1 + 1 / s^2), ``M = [[1, -1/s], [1/s, 1]]``
    (for s = 2 the classic rotated-grid pattern (+-1/8, +-3/8)): still s^2 equally weighted
    samples inside the pixel, but no two share a row or a column, so an edge close to a pixel
    axis gets s^2 grey steps instead of s (a regular 2x2 grid shifts such corners by up to
    0.1 px).
    """
    if supersample < 1:
        raise ConfigError(f"supersample must be >= 1, got {supersample}")
    if pattern not in ("rotated", "grid"):
        raise ConfigError(f"subsample pattern must be 'rotated' or 'grid', got {pattern!r}")
    off = (np.arange(supersample) + 0.5) / supersample - 0.5
    du, dv = np.meshgrid(off, off)  # [j, i]
    if pattern == "rotated":
        du, dv = du - dv / supersample, du / supersample + dv
    return np.stack([du, dv], axis=-1)


class CameraRays:
    """Exact rays of one camera's sub-samples, computed tile by tile on demand and kept.

    ``block(x0, x1, y0, y1)`` gives the undistorted normalised coordinates ``(X/Z, Y/Z)`` of
    every sub-sample of those pixels, as ``projection.unproject`` would: for OpenCV lenses,
    Newton steps on ``distort_normalized`` from an interpolated start until the residual is
    below 1e-14 (``undistort_normalized``'s criterion); a sample that does not get there is
    unprojected directly. Reuse one object for every frame of a camera. Layout: the sub-sample
    ``[j, i]`` of pixel (u, v) is element ``(v s + j, u s + i)``.
    """

    tile_px = 64
    knot_step_px = 8.0

    def __init__(self, camera: Camera, supersample: int = 2,
                 pattern: SubsamplePattern = "rotated") -> None:
        self.offsets = subsample_offsets(supersample, pattern)  # (s, s, 2)
        self.camera = camera.copy()
        self.supersample, self.pattern = supersample, pattern
        w, h = camera.image_size
        self._newton = camera.is_opencv and bool(np.any(camera.dist))
        step = self.knot_step_px
        self._ku = np.arange(-1.0 - step, w + 2 * step, step)
        self._kv = np.arange(-1.0 - step, h + 2 * step, step)
        xy_k = unproject(np.stack(np.meshgrid(self._ku, self._kv), axis=-1), camera)[..., :2]
        fields_ = [xy_k]
        if self._newton:  # inverse Jacobian of the distortion at the knots, central differences
            eps, J = 1e-6, np.empty(xy_k.shape + (2,))
            for j in range(2):
                d = np.zeros(2)
                d[j] = eps
                J[..., :, j] = (distort_normalized(xy_k + d, camera.dist)
                                - distort_normalized(xy_k - d, camera.dist)) / (2 * eps)
            fields_.append(np.linalg.inv(J).reshape(xy_k.shape[:2] + (4,)))
        self._knots = np.concatenate(fields_, axis=-1)  # (nkv, nku, 2 or 6)
        self._tiles: dict[tuple[int, int], np.ndarray] = {}
        self._xy_pixel: np.ndarray | None = None
        self.backgrounds: dict = {}
        """Studio backgrounds already rendered for this camera, keyed by pose and config."""

    def matches(self, camera: Camera, supersample: int, pattern: SubsamplePattern) -> bool:
        """Whether these rays belong to ``camera``'s lens and this sub-sampling."""
        c = self.camera
        return (supersample == self.supersample and pattern == self.pattern
                and c.image_size == camera.image_size
                and c.model == camera.model and np.array_equal(c.K, camera.K)
                and np.array_equal(c.dist, camera.dist)
                and (c.mrcal_intrinsics is None if camera.mrcal_intrinsics is None
                     else c.mrcal_intrinsics is not None
                     and np.array_equal(c.mrcal_intrinsics, camera.mrcal_intrinsics)))

    def sample_pixels(self, x0: int, x1: int, y0: int, y1: int) -> np.ndarray:
        """((y1 - y0) s, (x1 - x0) s, 2) pixel coordinates of the sub-samples of the pixels
        [x0, x1) x [y0, y1)."""
        s, off = self.supersample, self.offsets
        u = np.arange(x0, x1, dtype=float)[None, None, :, None] + off[None, :, None, :, 0]
        v = np.arange(y0, y1, dtype=float)[:, None, None, None] + off[None, :, None, :, 1]
        u, v = np.broadcast_arrays(u, v)  # (rows, s, cols, s)
        return np.stack([u, v], axis=-1).reshape((y1 - y0) * s, (x1 - x0) * s, 2)

    def _interpolate(self, us: np.ndarray, vs: np.ndarray, channels: int) -> np.ndarray:
        """Bilinear interpolation of the first ``channels`` knot fields on the grid of pixel
        columns ``us`` (U,) and rows ``vs`` (V,): (V, U, channels), separably."""
        step, k = self.knot_step_px, self._knots[..., :channels]
        gu, gv = (us - self._ku[0]) / step, (vs - self._kv[0]) / step
        iu = np.clip(np.floor(gu).astype(np.int64), 0, self._ku.size - 2)
        iv = np.clip(np.floor(gv).astype(np.int64), 0, self._kv.size - 2)
        fu, fv = (gu - iu)[None, :, None], (gv - iv)[:, None, None]
        r0, r1 = int(iv.min()), int(iv.max()) + 2  # only the knot rows in use
        k = k[r0:r1]
        along_u = k[:, iu] * (1 - fu) + k[:, iu + 1] * fu  # (rows, U, c)
        return along_u[iv - r0] * (1 - fv) + along_u[iv - r0 + 1] * fv

    def _interpolate_samples(self, x0: int, x1: int, y0: int, y1: int) -> np.ndarray:
        """The knot fields at every sub-sample of a pixel box, in the layout of
        :meth:`sample_pixels`: one separable interpolation per sub-sample offset."""
        s, c = self.supersample, self._knots.shape[-1]
        out = np.empty((y1 - y0, s, x1 - x0, s, c))
        us, vs = np.arange(x0, x1, dtype=float), np.arange(y0, y1, dtype=float)
        for j in range(s):
            for i in range(s):
                du, dv = self.offsets[j, i]
                out[:, j, :, i] = self._interpolate(us + du, vs + dv, c)
        return out.reshape((y1 - y0) * s, (x1 - x0) * s, c)

    @property
    def xy_pixel(self) -> np.ndarray:
        """(H, W, 2) approximate (interpolated) rays of the pixel centres, for backgrounds."""
        if self._xy_pixel is None:
            w, h = self.camera.image_size
            self._xy_pixel = self._interpolate(np.arange(w, dtype=float),
                                               np.arange(h, dtype=float), 2)
        return self._xy_pixel

    def _tile(self, ty: int, tx: int) -> np.ndarray:
        key = (ty, tx)
        if key not in self._tiles:
            w, h = self.camera.image_size
            t = self.tile_px
            box = (tx * t, min((tx + 1) * t, w), ty * t, min((ty + 1) * t, h))
            uv = self.sample_pixels(*box)
            if self._newton:
                self._tiles[key] = self._newton_tile(uv, self._interpolate_samples(*box))
            else:
                self._tiles[key] = unproject(uv, self.camera)[..., :2]
        return self._tiles[key]

    def _newton_tile(self, uv: np.ndarray, start: np.ndarray) -> np.ndarray:
        dist = self.camera.dist
        xy, Jinv = start[..., :2], start[..., 2:].reshape(start.shape[:2] + (2, 2))
        target = pixels_to_normalized(uv, self.camera.K)
        for iteration in range(9):
            r = distort_normalized(xy, dist) - target  # residual of the current xy
            if np.max(np.abs(r)) < 1e-14 or iteration == 8:
                break
            xy = xy - np.einsum("...ij,...j->...i", Jinv, r)
        bad = np.max(np.abs(r), axis=-1) >= 1e-14
        if np.any(bad):
            xy[bad] = unproject(uv[bad], self.camera)[..., :2]
        return xy

    def block(self, x0: int, x1: int, y0: int, y1: int) -> np.ndarray:
        """((y1 - y0) s, (x1 - x0) s, 2) exact rays of the sub-samples of the pixels
        [x0, x1) x [y0, y1) (layout of :meth:`sample_pixels`)."""
        s, t = self.supersample, self.tile_px
        out = np.empty(((y1 - y0) * s, (x1 - x0) * s, 2))
        for ty in range(y0 // t, (y1 - 1) // t + 1):
            for tx in range(x0 // t, (x1 - 1) // t + 1):
                tile = self._tile(ty, tx)
                ya, yb = max(y0, ty * t), min(y1, (ty + 1) * t)
                xa, xb = max(x0, tx * t), min(x1, (tx + 1) * t)
                out[(ya - y0) * s: (yb - y0) * s, (xa - x0) * s: (xb - x0) * s] = \
                    tile[(ya - ty * t) * s: (yb - ty * t) * s, (xa - tx * t) * s: (xb - tx * t) * s]
        return out


def camera_rays(camera: Camera, supersample: int = 2,
                pattern: SubsamplePattern = "rotated") -> CameraRays:
    """The :class:`CameraRays` of ``camera`` (tiles are computed when first rendered)."""
    return CameraRays(camera, supersample, pattern)


# ----------------------------------------------------------------------------------------------
# the board's albedo, analytically
@functools.lru_cache(maxsize=16)
def _marker_bits(board: Board, face: int) -> np.ndarray:
    """(n_markers, n, n) float32 cell colours (1 white) of a face's markers, border included."""
    d = board.cv2_dictionary()
    n = d.markerSize + 2  # one black border cell each side, as the detectors expect
    return np.stack([cv2.aruco.generateImageMarker(d, int(i), n, borderBits=1) / 255.0
                     for i in board.marker_ids(face)]).astype(np.float32)


@functools.lru_cache(maxsize=16)
def _charuco_marker_index(board: Board) -> np.ndarray:
    """(rows, cols) index of the marker in each white square (row-major), -1 on black."""
    black = board.charuco_black_squares()
    index = np.full(black.shape, -1, dtype=np.int64)
    index[~black] = np.arange(np.count_nonzero(~black))
    return index


def face_albedo(board: Board, x: np.ndarray, y: np.ndarray, face: int = 0) -> np.ndarray:
    """Reflectance (0 black, 1 white) of a printed face at face-frame points, metres.

    Args:
        x, y: (N,) coordinates in the face's own frame (rig/boards.py).
    Returns:
        (N,) float32; points off the pattern (the margin, or beyond) are white (black when
        ``board.inverted``); the caller masks points off the plate.
    """
    a = np.ones(x.shape, dtype=np.float32)
    if board.kind == "aprilgrid":
        p, t = board.tag_pitch_m, board.tag_size_m
        i, j = np.floor(x / p).astype(np.int64), np.floor(y / p).astype(np.int64)
        u, v = x - i * p, y - j * p
        on = (i >= 0) & (i < board.cols) & (j >= 0) & (j < board.rows) & (u < t) & (v < t)
        bits = _marker_bits(board, face)
        n = bits.shape[1]
        cu = np.minimum((u[on] * (n / t)).astype(np.int64), n - 1)
        cv = np.minimum((v[on] * (n / t)).astype(np.int64), n - 1)
        a[on] = bits[j[on] * board.cols + i[on], cv, cu]
    else:
        s = board.square_size_m
        assert s is not None  # a charuco board or chessboard has squares
        i, j = np.floor(x / s).astype(np.int64), np.floor(y / s).astype(np.int64)
        on = (i >= 0) & (i < board.cols) & (j >= 0) & (j < board.rows)
        ii, jj = i[on], j[on]
        a_on = np.ones(ii.shape, dtype=np.float32)
        a_on[board.charuco_black_squares()[jj, ii]] = 0.0
        if board.kind == "charuco":
            m = board.marker_size_m
            assert m is not None  # a charuco board has markers
            off = 0.5 * (s - m)
            u, v = x[on] - ii * s - off, y[on] - jj * s - off
            mid = _charuco_marker_index(board)[jj, ii]
            inside = (mid >= 0) & (u >= 0) & (u < m) & (v >= 0) & (v < m)
            bits = _marker_bits(board, face)
            n = bits.shape[1]
            cu = np.minimum((u[inside] * (n / m)).astype(np.int64), n - 1)
            cv = np.minimum((v[inside] * (n / m)).astype(np.int64), n - 1)
            a_on[inside] = bits[mid[inside], cv, cu]
        a[on] = a_on
    if board.inverted:
        a = 1.0 - a
    return a


# ----------------------------------------------------------------------------------------------
# geometry of one view
def board_in_camera(camera: Camera, R_world_board: np.ndarray,
                    t_world_board: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``R_cam_board`` (3, 3), ``t_cam_board`` (3,) of a board pose seen by ``camera``."""
    R_wb = np.asarray(R_world_board, dtype=np.float64)
    t_wb = np.asarray(t_world_board, dtype=np.float64)
    check_shape(R_wb, (3, 3), "R_world_board")
    check_shape(t_wb, (3,), "t_world_board")
    return camera.R_cam_world @ R_wb, camera.R_cam_world @ t_wb + camera.t_cam_world


def corner_visibility(camera: Camera, board: Board, R_world_board: np.ndarray,
                      t_world_board: np.ndarray, *, max_obliquity_deg: float = 80.0
                      ) -> tuple[np.ndarray, np.ndarray]:
    """True corner pixels and visibility of a board pose in one camera.

    Returns:
        corners_px (P, 2) (NaN behind the camera) and visible (P,) bool: inside the image
        ([0, W-1] x [0, H-1]), in front, on a face turned towards the camera, at most
        ``max_obliquity_deg`` from the face normal, and not folded back by the lens model
        (the pixel unprojects onto the corner's ray).
    """
    R_cb, t_cb = board_in_camera(camera, R_world_board, t_world_board)
    X_b = board.corner_points()  # (P, 3)
    X_world = X_b @ np.asarray(R_world_board, dtype=np.float64).T + np.asarray(t_world_board)
    uv = project(X_world, camera)  # (P, 2)
    X_cam = X_b @ R_cb.T + t_cb
    uv[X_cam[:, 2] <= 0] = np.nan  # whatever the lens model returns there
    c_b = -R_cb.T @ t_cb  # camera centre in the board frame
    faces = board.corner_faces()
    normal_z = np.where(faces == 0, -1.0, 1.0)  # outward normals (0, 0, -1) front, (0, 0, 1) back
    to_cam = c_b - X_b
    cos_view = normal_z * to_cam[:, 2] / np.linalg.norm(to_cam, axis=-1)
    w, h = camera.image_size
    with np.errstate(invalid="ignore"):
        ok = ((X_cam[:, 2] > 0) & (cos_view >= np.cos(np.radians(max_obliquity_deg)))
              & (uv[:, 0] >= 0) & (uv[:, 0] <= w - 1) & (uv[:, 1] >= 0) & (uv[:, 1] <= h - 1))
    if np.any(ok):
        back = unproject(uv[ok], camera)[:, :2]
        ok[np.flatnonzero(ok)] = np.all(np.abs(back - X_cam[ok, :2] / X_cam[ok, 2:3]) < 1e-6,
                                        axis=-1)
    return uv, ok


def _seen_plane(board: Board, c_b: np.ndarray) -> tuple[float, int] | None:
    """(plane z, face) the camera at board-frame point ``c_b`` looks at, None when edge-on."""
    if c_b[2] < 0.0:
        return 0.0, 0
    if c_b[2] > board.thickness_m:
        return board.thickness_m, 1 if board.double_sided else -1
    return None


def _plate_outline(board: Board, z: float, n: int = 64) -> np.ndarray:
    x0, x1, y0, y1 = board.plate_bounds_m
    t = np.linspace(0.0, 1.0, n, endpoint=False)
    xs = np.concatenate([x0 + (x1 - x0) * t, np.full(n, x1), x1 - (x1 - x0) * t, np.full(n, x0)])
    ys = np.concatenate([np.full(n, y0), y0 + (y1 - y0) * t, np.full(n, y1), y1 - (y1 - y0) * t])
    return np.stack([xs, ys, np.full(xs.shape, z)], axis=-1)


def _board_bbox(camera: Camera, rays: CameraRays, board: Board, Hinv: np.ndarray,
                R_cb: np.ndarray, t_cb: np.ndarray, z: float) -> tuple[int, int, int, int] | None:
    """Pixel box (x0, x1, y0, y1), end exclusive, holding every pixel the plate may cover."""
    w, h = camera.image_size
    stride = 4  # pixels between coarse tests
    coarse = rays.xy_pixel[::stride, ::stride]
    hit = _plate_hits(board, Hinv, coarse)[0]
    rows, cols = np.nonzero(hit)
    us, vs = list(cols * stride), list(rows * stride)
    # the outline catches slivers thinner than the coarse grid
    X_cam = _plate_outline(board, z) @ R_cb.T + t_cb
    front = X_cam[:, 2] > 0
    if np.any(front):
        uv = project((X_cam[front] - camera.t_cam_world) @ camera.R_cam_world, camera)
        inside = np.all(np.isfinite(uv), axis=-1) & (uv[:, 0] > -2) & (uv[:, 0] < w + 1) \
            & (uv[:, 1] > -2) & (uv[:, 1] < h + 1)
        if np.any(inside):
            back = unproject(uv[inside], camera)[:, :2]
            Xi = X_cam[front][inside]
            true = np.all(np.abs(back - Xi[:, :2] / Xi[:, 2:3]) < 1e-6, axis=-1)
            us += list(uv[inside][true, 0])
            vs += list(uv[inside][true, 1])
    if not us:
        return None
    pad = stride + 2
    x0, x1 = max(int(np.floor(min(us))) - pad, 0), min(int(np.ceil(max(us))) + pad + 1, w)
    y0, y1 = max(int(np.floor(min(vs))) - pad, 0), min(int(np.ceil(max(vs))) + pad + 1, h)
    return (x0, x1, y0, y1) if x1 > x0 and y1 > y0 else None


def _plate_hits(board: Board, Hinv: np.ndarray, xy: np.ndarray
                ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Rays (..., 2) meeting the plate: hit mask (...) and plane coordinates x, y (...)."""
    X = Hinv[0, 0] * xy[..., 0] + Hinv[0, 1] * xy[..., 1] + Hinv[0, 2]
    Y = Hinv[1, 0] * xy[..., 0] + Hinv[1, 1] * xy[..., 1] + Hinv[1, 2]
    W = Hinv[2, 0] * xy[..., 0] + Hinv[2, 1] * xy[..., 1] + Hinv[2, 2]
    with np.errstate(divide="ignore", invalid="ignore"):
        x, y = X / W, Y / W
    x0, x1, y0, y1 = board.plate_bounds_m
    hit = (W > 0) & (x >= x0) & (x <= x1) & (y >= y0) & (y <= y1)
    return hit, x, y


def _background(camera: Camera, rays: CameraRays, cfg: BoardRenderConfig) -> np.ndarray:
    """(H, W) float32 grey of the studio: floor near the centre, a wall with a gradient."""
    key = (camera.R_cam_world.tobytes(), camera.t_cam_world.tobytes(), cfg.wall_grey,
           cfg.wall_gradient, cfg.floor_grey, cfg.floor_radius_m)
    if key not in rays.backgrounds:
        rays.backgrounds.clear()  # one pose per camera in practice; keep memory bounded
        rays.backgrounds[key] = _studio_background(camera, rays, cfg)
        rays.backgrounds[key].setflags(write=False)
    return rays.backgrounds[key]


def _studio_background(camera: Camera, rays: CameraRays, cfg: BoardRenderConfig) -> np.ndarray:
    xy1 = np.concatenate([rays.xy_pixel, np.ones(rays.xy_pixel.shape[:2] + (1,))], axis=-1)
    d = xy1 @ camera.R_cam_world  # (H, W, 3) world directions (R^T d)
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    o = camera.center_world
    wall = cfg.wall_grey * (1.0 + cfg.wall_gradient * d[..., 2]) \
        * (1.0 + 0.08 * np.cos(np.arctan2(d[..., 1], d[..., 0])))
    with np.errstate(divide="ignore", invalid="ignore"):
        t = np.where(d[..., 2] < 0, -o[2] / d[..., 2], np.inf)
    fx, fy = o[0] + t * d[..., 0], o[1] + t * d[..., 1]
    r = np.hypot(fx, fy)
    on_floor = np.isfinite(t) & (r < cfg.floor_radius_m)
    floor = cfg.floor_grey * (1.0 - 0.25 * (r / cfg.floor_radius_m) ** 2)
    return np.where(on_floor, floor, wall).astype(np.float32)


# ----------------------------------------------------------------------------------------------
# rendering
def render_board(camera: Camera, board: Board, R_world_board: np.ndarray,
                 t_world_board: np.ndarray, *, rng: np.random.Generator,
                 config: BoardRenderConfig | None = None, lighting: BoardLighting | None = None,
                 rays: CameraRays | None = None) -> BoardRender:
    """Render ``board`` at pose ``X_world = R_world_board @ X_board + t_world_board``.

    ``rays`` (from :func:`camera_rays`) saves the per-camera unprojection when rendering many
    frames of one camera. ``rng`` draws the sensor noise only.
    """
    cfg = config or BoardRenderConfig()
    light = lighting or BoardLighting()
    s = cfg.supersample
    if rays is None:
        rays = camera_rays(camera, s, cfg.subsample_pattern)
    elif not rays.matches(camera, s, cfg.subsample_pattern):
        raise ConfigError(f"camera {camera.name!r}: the precomputed rays belong to another lens "
                          f"or sub-sampling ({rays.supersample} {rays.pattern}, want {s} "
                          f"{cfg.subsample_pattern})")
    w, h = camera.image_size
    corners_px, visible = corner_visibility(camera, board, R_world_board, t_world_board,
                                            max_obliquity_deg=cfg.max_obliquity_deg)
    image = _background(camera, rays, cfg).copy()
    R_cb, t_cb = board_in_camera(camera, R_world_board, t_world_board)
    seen = _seen_plane(board, -R_cb.T @ t_cb)
    face = None
    if seen is not None:
        z, face_seen = seen
        H = np.column_stack([R_cb[:, 0], R_cb[:, 1], t_cb + z * R_cb[:, 2]])
        Hinv = np.linalg.inv(H)
        box = _board_bbox(camera, rays, board, Hinv, R_cb, t_cb, z)
        if box is not None:
            x0, x1, y0, y1 = box
            xy = rays.block(x0, x1, y0, y1)
            hit, bx, by = _plate_hits(board, Hinv, xy)
            if np.any(hit):
                face = face_seen
                image[y0:y1, x0:x1] = _composite(board, cfg, light, face_seen, hit, bx, by,
                                                 image[y0:y1, x0:x1], s)
    image *= _vignetting(w, h, cfg.vignetting)
    if cfg.blur_sigma_px > 0:
        image = cv2.GaussianBlur(image, (0, 0), cfg.blur_sigma_px, borderType=cv2.BORDER_REFLECT)
    if cfg.poisson_noise:
        e_per_grey = cfg.full_well_electrons / 255.0
        image = (rng.poisson(np.maximum(image, 0.0) * e_per_grey) / e_per_grey).astype(np.float32)
    if cfg.noise_sigma_grey > 0:
        image = image + rng.normal(0.0, cfg.noise_sigma_grey, image.shape).astype(np.float32)
    out = np.clip(np.rint(image), 0, 255).astype(np.uint8)
    return BoardRender(out, corners_px, visible, face)


def _composite(board: Board, cfg: BoardRenderConfig, light: BoardLighting, face: int,
               hit: np.ndarray, bx: np.ndarray, by: np.ndarray, background: np.ndarray,
               s: int) -> np.ndarray:
    """Box-filter the sub-samples of one pixel box: board where hit, background elsewhere."""
    x, y = bx[hit], by[hit]
    if face == 1:  # the back print's own frame (rig/boards.py)
        x = board.pattern_size_m[0] - x
    if face == -1:
        albedo = np.full(x.shape, cfg.back_albedo, dtype=np.float32)
    else:
        albedo = face_albedo(board, x, y, face)
    cx, cy = board.pattern_size_m[0] / 2.0, board.pattern_size_m[1] / 2.0
    gx, gy = light.gradient_per_m
    gain = light.gain * (1.0 + gx * (x - cx) + gy * (y - cy))
    hs, ws = hit.shape
    radiance = np.zeros(hit.shape, dtype=np.float64)
    radiance[hit] = (cfg.black_grey + (cfg.white_grey - cfg.black_grey) * albedo) * gain
    board_sum = radiance.reshape(hs // s, s, ws // s, s).sum(axis=(1, 3))
    n_hit = hit.reshape(hs // s, s, ws // s, s).sum(axis=(1, 3))
    return ((board_sum + (s * s - n_hit) * background) / (s * s)).astype(np.float32)


@functools.lru_cache(maxsize=4)
def _vignetting(w: int, h: int, amount: float) -> np.ndarray:
    v, u = np.mgrid[0:h, 0:w]
    r2 = ((u - (w - 1) / 2.0) ** 2 + (v - (h - 1) / 2.0) ** 2) / ((w / 2.0) ** 2 + (h / 2.0) ** 2)
    out = (1.0 - amount * r2).astype(np.float32)
    out.setflags(write=False)  # shared by the cache
    return out


# ----------------------------------------------------------------------------------------------
# board poses of a capture
@dataclass
class BoardPose:
    """One board pose of a capture: ``X_world = R_world_board @ X_board + t_world_board``."""

    R_world_board: np.ndarray
    """(3, 3) rotation board -> world."""
    t_world_board: np.ndarray
    """(3,) translation board -> world, metres."""
    floor: bool = False
    """The board lies flat on the floor, face up, its centre at the world origin."""
    cameras: tuple[str, ...] = ()
    """Cameras that see every corner of one face (see :func:`cameras_seeing`)."""


def cameras_seeing(rig, board: Board, R_world_board: np.ndarray, t_world_board: np.ndarray, *,
                   max_obliquity_deg: float = 65.0, face: int | None = None) -> list[str]:
    """Names of the cameras of ``rig`` that see every corner of one face of the board (of
    ``face`` if given), at most ``max_obliquity_deg`` from its normal (a full view, as
    cv2.calibrateMultiview needs)."""
    faces = board.corner_faces()
    wanted = range(board.n_faces) if face is None else [face]
    out = []
    for cam in rig:
        vis = corner_visibility(cam, board, R_world_board, t_world_board,
                                max_obliquity_deg=max_obliquity_deg)[1]
        if any(np.all(vis[faces == f]) for f in wanted):
            out.append(cam.name)
    return out


def floor_board_pose(board: Board) -> tuple[np.ndarray, np.ndarray]:
    """``R_world_board``, ``t_world_board`` of the board lying face up on the floor, centred at
    the world origin: board x = world x, board y = world -y, board z = world -z (into the floor)."""
    R = np.diag([1.0, -1.0, -1.0])
    return R, -R @ board.center_board


def facing_rotation(normal_out: np.ndarray, roll_rad: float = 0.0, back: bool = False
                    ) -> np.ndarray:
    """(3, 3) ``R_world_board`` whose front face (or back face, ``back``) looks along the unit
    vector ``normal_out``; with ``roll_rad = 0`` the board's x axis is horizontal (its rows
    level), as a camera looking along ``-normal_out`` with z up would see them."""
    roll = roll_rad
    z = normal_out if back else -normal_out  # board z points into the board, away from the viewer
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    c, s = np.cos(roll), np.sin(roll)
    return np.column_stack([c * x + s * y, -s * x + c * y, z])


def board_pose_sequence(rig, board: Board, n_poses: int, rng: np.random.Generator, *,
                        floor_pose: bool = False, min_cameras: int = 4, max_cameras: int = 6,
                        max_obliquity_deg: float = 65.0,
                        height_range_m: tuple[float, float] = (0.75, 1.45),
                        max_offset_m: float = 0.8, max_tries: int = 200) -> list[BoardPose]:
    """Board poses of a calibration capture, walking once around the ring.

    Pose k faces the cameras around azimuth ``2 pi k / n`` (jittered) from a point of the volume
    shifted towards them, tilted up to 30 deg upwards (towards the high ring) or 9 deg downwards,
    turned up to 20 deg sideways and rolled up to 35 deg, so that neighbouring cameras share views
    and every camera sees a run of poses. Candidates are drawn until ``min_cameras`` to
    ``max_cameras`` cameras see a full face (:func:`cameras_seeing`); after ``max_tries`` the
    candidate closest to that range is kept. Double-sided boards turn their back print to the
    group in half of the poses; the range then counts the face turned to the group (the other
    face adds the cameras behind, which is what double-sided boards are for).
    With ``floor_pose`` the first pose is :func:`floor_board_pose`.
    Poses keep the whole plate between 5 cm and 2.3 m above the floor.
    """
    if n_poses < 1:
        raise ConfigError(f"n_poses must be >= 1, got {n_poses}")
    centres = rig.centers_world()
    centre = np.array([centres[:, 0].mean(), centres[:, 1].mean(), 0.0])
    scale = float(np.mean(np.hypot(centres[:, 0] - centre[0], centres[:, 1] - centre[1]))) / 3.6
    lo, hi = min(min_cameras, len(rig)), min(max_cameras, len(rig))
    poses: list[BoardPose] = []
    if floor_pose:
        R, t = floor_board_pose(board)
        poses.append(BoardPose(R, t, True, tuple(cameras_seeing(
            rig, board, R, t, max_obliquity_deg=max(max_obliquity_deg, 70.0)))))
    n_free = n_poses - len(poses)
    phase = rng.uniform(0.0, 2.0 * np.pi)
    x0, x1, y0, y1 = board.plate_bounds_m
    plate = np.array([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]])
    for k in range(n_free):
        azimuth = phase + 2.0 * np.pi * (k + rng.uniform(-0.35, 0.35)) / max(n_free, 1)
        best, best_miss = None, np.inf
        for _ in range(max_tries):
            shift_dir = azimuth + rng.normal(0.0, 0.4)
            shift = rng.uniform(0.0, max_offset_m) * scale
            c = centre + [shift * np.cos(shift_dir), shift * np.sin(shift_dir),
                          rng.uniform(*height_range_m)]
            a = azimuth + rng.uniform(-0.35, 0.35)
            e = rng.uniform(np.radians(-9.0), np.radians(30.0))
            normal = np.array([np.cos(e) * np.cos(a), np.cos(e) * np.sin(a), np.sin(e)])
            back = board.double_sided and rng.uniform() < 0.5
            R = facing_rotation(normal, rng.uniform(np.radians(-35.0), np.radians(35.0)), back)
            face_centre = board.center_board if not back else board.center_board + \
                [0.0, 0.0, board.thickness_m]
            t = c - R @ face_centre
            heights = (plate @ R.T + t)[:, 2]
            if heights.min() < 0.05 or heights.max() > 2.3:
                continue
            seen = cameras_seeing(rig, board, R, t, max_obliquity_deg=max_obliquity_deg)
            aimed = cameras_seeing(rig, board, R, t, max_obliquity_deg=max_obliquity_deg,
                                   face=int(back)) if board.double_sided else seen
            miss = max(lo - len(aimed), len(aimed) - hi, 0)
            if miss < best_miss:
                best, best_miss = BoardPose(R, t, False, tuple(seen)), miss
            if miss == 0:
                break
        if best is None:
            raise ConfigError("could not place the board inside the capture volume; is it larger "
                              "than 2.25 m?")
        poses.append(best)
    return poses
