"""Projection and unprojection through the OpenCV lens model, in numpy (float64).

Semantics match ``cv2.projectPoints`` / ``cv2.undistortPoints`` (full 14-coefficient model,
including the thin-prism and tilted-sensor terms); unprojection is solved by Newton iterations
to 1e-12, more exactly than OpenCV's fixed-point loop. Shapes: ``(..., 3)`` points,
``(..., 2)`` pixels; any leading batch shape.
"""

from __future__ import annotations

import numpy as np

from rig.camera import Camera
from rig.errors import check_shape


def _pad14(dist: np.ndarray) -> np.ndarray:
    d = np.zeros(14)
    dist = np.asarray(dist, dtype=np.float64).reshape(-1)
    d[: dist.size] = dist
    return d


def tilt_matrix(tau_x: float, tau_y: float) -> np.ndarray:
    """(3, 3) OpenCV's tilted-sensor projection ``computeTiltProjectionMatrix``."""
    cx, sx = np.cos(tau_x), np.sin(tau_x)
    cy, sy = np.cos(tau_y), np.sin(tau_y)
    rot_x = np.array([[1, 0, 0], [0, cx, sx], [0, -sx, cx]])
    rot_y = np.array([[cy, 0, -sy], [0, 1, 0], [sy, 0, cy]])
    rot_xy = rot_y @ rot_x
    proj_z = np.array([[rot_xy[2, 2], 0, -rot_xy[0, 2]], [0, rot_xy[2, 2], -rot_xy[1, 2]], [0, 0, 1]])
    return proj_z @ rot_xy


def distort_normalized(xy: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """Apply OpenCV distortion to normalised image coordinates.

    Args:
        xy: (..., 2) undistorted normalised coordinates ``(X/Z, Y/Z)``.
        dist: (D,) OpenCV coefficients k1 k2 p1 p2 [k3 [k4 k5 k6 [s1 s2 s3 s4 [tx ty]]]].
    Returns:
        (..., 2) distorted normalised coordinates (after the tilt, before K).
    """
    xy = np.asarray(xy, dtype=np.float64)
    check_shape(xy, (..., 2), "xy")
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4, tx, ty = _pad14(dist)
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    r4 = r2 * r2
    r6 = r4 * r2
    radial = (1 + k1 * r2 + k2 * r4 + k3 * r6) / (1 + k4 * r2 + k5 * r4 + k6 * r6)
    xd = x * radial + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + s1 * r2 + s2 * r4
    yd = y * radial + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + s3 * r2 + s4 * r4
    if tx != 0.0 or ty != 0.0:
        T = tilt_matrix(tx, ty)
        w = T[2, 0] * xd + T[2, 1] * yd + T[2, 2]
        xd, yd = (T[0, 0] * xd + T[0, 1] * yd + T[0, 2]) / w, (T[1, 0] * xd + T[1, 1] * yd + T[1, 2]) / w
    return np.stack([xd, yd], axis=-1)


def _distort_jacobian(xy: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """(..., 2, 2) analytic d distort_normalized / d xy (full 14-coefficient model)."""
    k1, k2, p1, p2, k3, k4, k5, k6, s1, s2, s3, s4, tx, ty = _pad14(dist)
    x, y = xy[..., 0], xy[..., 1]
    r2 = x * x + y * y
    r4 = r2 * r2
    num = 1 + k1 * r2 + k2 * r4 + k3 * r4 * r2
    den = 1 + k4 * r2 + k5 * r4 + k6 * r4 * r2
    R = num / den
    dR = ((k1 + 2 * k2 * r2 + 3 * k3 * r4) * den - num * (k4 + 2 * k5 * r2 + 3 * k6 * r4)) / (den * den)
    a = R + 2 * x * x * dR + 2 * p1 * y + 6 * p2 * x + 2 * s1 * x + 4 * s2 * r2 * x
    b = 2 * x * y * dR + 2 * p1 * x + 2 * p2 * y + 2 * s1 * y + 4 * s2 * r2 * y
    c = 2 * x * y * dR + 2 * p1 * x + 2 * p2 * y + 2 * s3 * x + 4 * s4 * r2 * x
    d = R + 2 * y * y * dR + 6 * p1 * y + 2 * p2 * x + 2 * s3 * y + 4 * s4 * r2 * y
    if tx != 0.0 or ty != 0.0:
        xd = x * R + 2 * p1 * x * y + p2 * (r2 + 2 * x * x) + s1 * r2 + s2 * r4
        yd = y * R + p1 * (r2 + 2 * y * y) + 2 * p2 * x * y + s3 * r2 + s4 * r4
        T = tilt_matrix(tx, ty)
        X = T[0, 0] * xd + T[0, 1] * yd + T[0, 2]
        Y = T[1, 0] * xd + T[1, 1] * yd + T[1, 2]
        W = T[2, 0] * xd + T[2, 1] * yd + T[2, 2]
        t00 = (T[0, 0] - X / W * T[2, 0]) / W
        t01 = (T[0, 1] - X / W * T[2, 1]) / W
        t10 = (T[1, 0] - Y / W * T[2, 0]) / W
        t11 = (T[1, 1] - Y / W * T[2, 1]) / W
        a, b, c, d = t00 * a + t01 * c, t00 * b + t01 * d, t10 * a + t11 * c, t10 * b + t11 * d
    return np.stack([np.stack([a, b], axis=-1), np.stack([c, d], axis=-1)], axis=-2)


def undistort_normalized(xy_d: np.ndarray, dist: np.ndarray, iterations: int = 20) -> np.ndarray:
    """Invert :func:`distort_normalized` by Newton's method (analytic Jacobian): (..., 2) -> (..., 2)."""
    xy_d = np.asarray(xy_d, dtype=np.float64)
    check_shape(xy_d, (..., 2), "xy_d")
    if not np.any(_pad14(dist)):
        return xy_d.copy()
    xy = xy_d.copy()
    for _ in range(iterations):
        r = distort_normalized(xy, dist) - xy_d
        if np.nanmax(np.abs(r), initial=0.0) < 1e-15:
            break
        J = _distort_jacobian(xy, dist)
        det = J[..., 0, 0] * J[..., 1, 1] - J[..., 0, 1] * J[..., 1, 0]
        with np.errstate(divide="ignore", invalid="ignore"):
            dx = (J[..., 1, 1] * r[..., 0] - J[..., 0, 1] * r[..., 1]) / det
            dy = (J[..., 0, 0] * r[..., 1] - J[..., 1, 0] * r[..., 0]) / det
        xy = xy - np.stack([dx, dy], axis=-1)
    return xy


def pixels_to_normalized(uv: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(..., 2) pixels -> (..., 2) distorted normalised coordinates (inverse of K)."""
    uv = np.asarray(uv, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    y = (uv[..., 1] - K[1, 2]) / K[1, 1]
    x = (uv[..., 0] - K[0, 2] - K[0, 1] * y) / K[0, 0]
    return np.stack([x, y], axis=-1)


def normalized_to_pixels(xy: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(..., 2) normalised -> (..., 2) pixels: ``K @ (x, y, 1)``."""
    xy = np.asarray(xy, dtype=np.float64)
    u = K[0, 0] * xy[..., 0] + K[0, 1] * xy[..., 1] + K[0, 2]
    v = K[1, 1] * xy[..., 1] + K[1, 2]
    return np.stack([u, v], axis=-1)


def world_to_camera(X_world: np.ndarray, camera: Camera) -> np.ndarray:
    """(..., 3) world points -> (..., 3) camera coordinates."""
    X_world = np.asarray(X_world, dtype=np.float64)
    check_shape(X_world, (..., 3), "X_world")
    return X_world @ camera.R_cam_world.T + camera.t_cam_world


def project_camera_points(X_cam: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """(..., 3) camera-frame points -> (..., 2) pixels. Points behind the camera give NaN."""
    X_cam = np.asarray(X_cam, dtype=np.float64)
    check_shape(X_cam, (..., 3), "X_cam")
    z = X_cam[..., 2:3]
    with np.errstate(divide="ignore", invalid="ignore"):
        xy = np.where(z > 0, X_cam[..., :2] / z, np.nan)
    return normalized_to_pixels(distort_normalized(xy, dist), K)


def project(X_world: np.ndarray, camera: Camera) -> np.ndarray:
    """Project world points into ``camera``: (..., 3) -> (..., 2) pixels (NaN behind it)."""
    if not camera.is_opencv:
        import mrcal  # optional, only for mrcal lens models

        return mrcal.project(world_to_camera(X_world, camera), camera.model[len("mrcal:"):],
                             camera.mrcal_intrinsics)
    return project_camera_points(world_to_camera(X_world, camera), camera.K, camera.dist)


def unproject(uv: np.ndarray, camera: Camera) -> np.ndarray:
    """Pixels (..., 2) -> camera-frame ray directions (..., 3) scaled to z = 1."""
    uv = np.asarray(uv, dtype=np.float64)
    check_shape(uv, (..., 2), "uv")
    if not camera.is_opencv:
        import mrcal

        v = mrcal.unproject(uv, camera.model[len("mrcal:"):], camera.mrcal_intrinsics)
        return v / v[..., 2:3]
    xy = undistort_normalized(pixels_to_normalized(uv, camera.K), camera.dist)
    return np.concatenate([xy, np.ones(xy.shape[:-1] + (1,))], axis=-1)


def rays_world(uv: np.ndarray, camera: Camera) -> tuple[np.ndarray, np.ndarray]:
    """World rays through pixels: origins (..., 3) (the camera centre) and unit directions (..., 3)."""
    d_cam = unproject(uv, camera)
    d = d_cam @ camera.R_cam_world  # R^T d for row vectors
    d /= np.linalg.norm(d, axis=-1, keepdims=True)
    o = np.broadcast_to(camera.center_world, d.shape).copy()
    return o, d


def undistort_pixels(uv: np.ndarray, camera: Camera) -> np.ndarray:
    """Distorted pixels (..., 2) -> the pixels an ideal pinhole camera with the same K would see."""
    camera.require_opencv("undistort_pixels")
    xy = undistort_normalized(pixels_to_normalized(uv, camera.K), camera.dist)
    return normalized_to_pixels(xy, camera.K)
