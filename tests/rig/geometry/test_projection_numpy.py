"""rig.geometry.projection and the camera's derived models against OpenCV and ground truth."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from rig.camera import Camera
from rig.drivers.simulated.studio_rig import make_studio_rig
from rig.errors import ShapeError
from rig.geometry import projection as P

#: numpy vs cv2.projectPoints: both evaluate the same float64 formulas; 1000 px coordinates
#: carry ~1e-13 px of round-off, so 1e-9 px leaves four orders of margin and still catches
#: any wrong term (the smallest coefficient below moves pixels by > 1e-3 px).
CV2_PX_TOL = 1e-9
#: Newton unprojection then projection: the solver stops at a 1e-14 normalised residual, i.e.
#: ~1.5e-11 px at f ~ 1400 px (measured 4e-12 px on the studio, 5e-13 px on FULL_DIST).
ROUND_TRIP_PX_TOL = 1e-9
#: cv2.undistortPoints iterated to convergence (COUNT + EPS, 100 steps, 1e-15) agrees with
#: Newton to round-off in normalised coordinates.
CV2_CONVERGED_NORM_TOL = 1e-12
#: cv2.undistortPoints with its default criteria runs 5 fixed-point steps, no convergence test:
#: on the studio's mild lenses that leaves up to 6e-8 (measured; ~1e-4 px) at the corners.
CV2_DEFAULT_NORM_TOL = 1e-6
#: Ray-projected ground-truth points: pure float64 linear algebra over 3.6 m.
POINT_TOL_M = 1e-9

#: A strong lens using all 14 coefficients (tilt included); each one moves corner pixels.
FULL_DIST = np.array([-0.2, 0.05, 1e-3, -5e-4, -0.01, 0.02, -0.01, 0.003,
                      1e-3, -2e-4, 5e-4, 1e-4, 0.02, -0.015])
K_TEST = np.array([[900.0, 0.0, 510.0], [0.0, 905.0, 500.0], [0.0, 0.0, 1.0]])


@pytest.fixture(scope="module")
def studio():
    return make_studio_rig(rng=np.random.default_rng(7))


def _pose(rng):
    rvec = rng.normal(size=3) * 0.2
    tvec = rng.normal(size=3) * 0.1
    return rvec, tvec, cv2.Rodrigues(rvec)[0]


def _points_in_front(rng, n=400):
    return rng.uniform([-1.2, -1.2, 2.0], [1.2, 1.2, 4.0], (n, 3))


def _pixel_grid(width, height, step):
    """A grid over the whole image at ``step`` px, plus every pixel of the border rows/columns
    and the outer edges of the image (-0.5 and size - 0.5), where distortion is largest."""
    us = np.unique(np.concatenate([np.arange(0, width, step), [-0.5, width - 1, width - 0.5]]))
    vs = np.unique(np.concatenate([np.arange(0, height, step), [-0.5, height - 1, height - 0.5]]))
    grid = np.stack(np.meshgrid(us, vs), axis=-1).reshape(-1, 2)
    u_all, v_all = np.arange(width, dtype=float), np.arange(height, dtype=float)
    border = np.concatenate([
        np.stack([u_all, np.zeros(width)], -1),
        np.stack([u_all, np.full(width, height - 1.0)], -1),
        np.stack([np.zeros(height), v_all], -1),
        np.stack([np.full(height, width - 1.0), v_all], -1),
    ])
    return np.concatenate([grid, border])


# --- projection vs OpenCV ------------------------------------------------------------------------
@pytest.mark.parametrize("n_dist", [4, 5, 8, 12, 14])
def test_project_matches_cv2(n_dist):
    rng = np.random.default_rng(n_dist)
    rvec, tvec, R = _pose(rng)
    X = _points_in_front(rng)
    cam = Camera("c", (1024, 1024), K_TEST, FULL_DIST[:n_dist], R, tvec)
    expected = cv2.projectPoints(X, rvec, tvec, K_TEST, FULL_DIST[:n_dist])[0][:, 0]
    np.testing.assert_allclose(P.project(X, cam), expected, rtol=0, atol=CV2_PX_TOL)


def test_project_batch_shape_and_behind_camera():
    cam = Camera("c", (1024, 1024), K_TEST, FULL_DIST[:5])
    X = np.random.default_rng(0).uniform([-1, -1, 1], [1, 1, 3], (2, 3, 4, 3))
    X[0, 0, 0, 2] = -1.0  # behind
    X[0, 0, 1, 2] = 0.0  # in the camera plane
    uv = P.project(X, cam)
    assert uv.shape == (2, 3, 4, 2)
    assert np.isnan(uv[0, 0, :2]).all()
    assert np.isfinite(uv.reshape(-1, 2)[2:]).all()
    np.testing.assert_allclose(uv[1, 2], P.project(X[1, 2], cam))


def test_project_bad_shapes():
    cam = Camera("c", (1024, 1024), K_TEST)
    with pytest.raises(ShapeError, match="X_world"):
        P.project(np.zeros((5, 2)), cam)
    with pytest.raises(ShapeError, match="uv"):
        P.unproject(np.zeros((5, 3)), cam)


def test_skew_enters_projection():
    """K[0, 1] (skew) is part of the model (cv2.projectPoints ignores it): u = fx x + s y + cx."""
    K = K_TEST.copy()
    K[0, 1] = 0.7
    cam = Camera("c", (1024, 1024), K)
    X = np.array([[0.3, -0.2, 2.0]])
    expected = [900.0 * 0.15 + 0.7 * -0.1 + 510.0, 905.0 * -0.1 + 500.0]
    np.testing.assert_allclose(P.project(X, cam)[0], expected, rtol=0, atol=1e-12)
    np.testing.assert_allclose(P.unproject(P.project(X, cam), cam)[0, :2], [0.15, -0.1],
                               rtol=0, atol=1e-14)


# --- unprojection ------------------------------------------------------------------------------
@pytest.mark.parametrize("n_dist", [5, 14])
def test_unproject_matches_cv2_undistort_points(n_dist):
    rng = np.random.default_rng(10 + n_dist)
    cam = Camera("c", (1024, 1024), K_TEST, FULL_DIST[:n_dist])
    uv = rng.uniform(0, 1023, (300, 2))
    ours = P.unproject(uv, cam)
    assert ours.shape == (300, 3)
    np.testing.assert_array_equal(ours[:, 2], 1.0)
    criteria = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-15)
    converged = cv2.undistortPoints(uv[:, None], K_TEST, cam.dist, criteria=criteria)[:, 0]
    np.testing.assert_allclose(ours[:, :2], converged, rtol=0, atol=CV2_CONVERGED_NORM_TOL)


def test_unproject_studio_vs_cv2_default(studio):
    """OpenCV's default (5 fixed-point steps) stays close on the studio's mild lenses."""
    uv = _pixel_grid(1024, 1024, 64)
    for cam in studio:
        default = cv2.undistortPoints(uv[:, None], cam.K, cam.dist)[:, 0]
        np.testing.assert_allclose(P.unproject(uv, cam)[:, :2], default, rtol=0,
                                   atol=CV2_DEFAULT_NORM_TOL)


def test_round_trip_whole_image_studio(studio):
    uv = _pixel_grid(1024, 1024, 16)
    for cam in studio:
        assert cam.image_size == (1024, 1024)
        d_cam = P.unproject(uv, cam)
        back = P.project_camera_points(d_cam, cam.K, cam.dist)
        err = np.abs(back - uv).max()
        assert err < ROUND_TRIP_PX_TOL, f"{cam.name}: {err} px"


def test_round_trip_full_model():
    cam = Camera("c", (1024, 1024), K_TEST, FULL_DIST)
    uv = _pixel_grid(1024, 1024, 32)
    back = P.project_camera_points(P.unproject(uv, cam), cam.K, cam.dist)
    np.testing.assert_allclose(back, uv, rtol=0, atol=ROUND_TRIP_PX_TOL)


def test_undistort_pixels_is_pinhole_projection():
    rng = np.random.default_rng(3)
    _, tvec, R = _pose(rng)
    cam = Camera("c", (1024, 1024), K_TEST, FULL_DIST, R, tvec)
    pinhole = Camera("p", (1024, 1024), K_TEST, np.zeros(5), R, tvec)
    # points an ideal camera sees inside the image (far outside it, the strong lens folds back)
    ideal = rng.uniform(0, 1023, (100, 2))
    X_cam = P.unproject(ideal, pinhole) * rng.uniform(1.0, 4.0, (100, 1))
    X = (X_cam - tvec) @ R  # R^T (X_cam - t)
    np.testing.assert_allclose(P.project(X, pinhole), ideal, rtol=0, atol=1e-10)
    np.testing.assert_allclose(P.undistort_pixels(P.project(X, cam), cam), ideal,
                               rtol=0, atol=ROUND_TRIP_PX_TOL)


# --- rays ------------------------------------------------------------------------------------
def _volume_points(rng, n):
    """Points inside the simulated capture volume (z up, floor at 0)."""
    return rng.uniform([-0.8, -0.8, 0.1], [0.8, 0.8, 1.9], (n, 3))


def test_rays_world_pass_through_points(studio):
    X = _volume_points(np.random.default_rng(4), 60)
    for cam in studio:
        o, d = P.rays_world(P.project(X, cam), cam)
        assert o.shape == d.shape == (60, 3)
        np.testing.assert_allclose(np.linalg.norm(d, axis=-1), 1.0, rtol=0, atol=1e-15)
        np.testing.assert_allclose(o, np.broadcast_to(cam.center_world, o.shape), atol=1e-15)
        # the point lies on the ray, in front of the camera
        depth = np.sum((X - o) * d, axis=-1)
        assert (depth > 0).all()
        np.testing.assert_allclose(o + depth[:, None] * d, X, rtol=0, atol=POINT_TOL_M)


# --- the camera's derived models ------------------------------------------------------------
def test_projection_matrix_zero_distortion(studio):
    cam = studio[3].copy()
    cam.dist = np.zeros(5)
    X = _volume_points(np.random.default_rng(6), 30)
    E = cam.projection_matrix()
    assert E.shape == (4, 4)
    np.testing.assert_array_equal(E[3], [0, 0, 0, 1])
    uv = P.project(X, cam)
    z = P.world_to_camera(X, cam)[:, 2]
    h = np.concatenate([X, np.ones((30, 1))], axis=1) @ E.T  # (P, 4)
    expected = np.concatenate([uv * z[:, None], z[:, None], np.ones((30, 1))], axis=1)
    np.testing.assert_allclose(h, expected, rtol=1e-12, atol=1e-9)
    # E^-1 (u, v, 1, 1) is the world point at depth 1 on the pixel's ray
    q = np.linalg.solve(E, np.concatenate([uv, np.ones((30, 2))], axis=1).T).T
    np.testing.assert_allclose(q[:, 3], 1.0, atol=1e-12)
    np.testing.assert_allclose(P.world_to_camera(q[:, :3], cam)[:, 2], 1.0, atol=1e-12)
    np.testing.assert_allclose(P.project(q[:, :3], cam), uv, rtol=0, atol=1e-9)
    np.testing.assert_allclose(cam.center_world, -cam.R_cam_world.T @ cam.t_cam_world)


@pytest.mark.parametrize("sx, sy", [(0.5, 0.5), (0.75, 0.75), (2.0, 1.5)])
def test_scaled_matches_scaled_pixels(studio, sx, sy):
    cam = studio[0]
    X = _volume_points(np.random.default_rng(8), 30)
    scaled = cam.scaled(sx, sy)
    assert scaled.image_size == (round(1024 * sx), round(1024 * sy))
    uv = P.project(X, cam)
    expected = np.stack([sx * (uv[:, 0] + 0.5) - 0.5, sy * (uv[:, 1] + 0.5) - 0.5], -1)
    np.testing.assert_allclose(P.project(X, scaled), expected, rtol=0, atol=1e-9)


def _blob(width, height, u0, v0, sigma):
    u, v = np.meshgrid(np.arange(width), np.arange(height))
    return np.exp(-((u - u0) ** 2 + (v - v0) ** 2) / (2 * sigma**2)).astype(np.float64)


def _centroid(img):
    v, u = np.mgrid[: img.shape[0], : img.shape[1]]
    return np.array([(u * img).sum(), (v * img).sum()]) / img.sum()


#: A Gaussian blob (sigma 6 px, far from the borders) resized by cv2 keeps its centroid where the
#: convention is right (measured < 1e-13 px: both filters are linear and preserve the first
#: moment); forgetting the half-pixel shift shows as 0.12-0.5 px in these cases.
RESIZE_CENTROID_TOL_PX = 1e-3


@pytest.mark.parametrize("fx, fy, interpolation", [
    (0.5, 0.5, cv2.INTER_AREA), (0.75, 0.75, cv2.INTER_LINEAR), (2.0, 1.5, cv2.INTER_LINEAR)])
def test_scaled_follows_cv2_resize(fx, fy, interpolation):
    """Camera.scaled's pixel mapping is what cv2.resize does to an image."""
    width, height, u0, v0 = 160, 120, 71.3, 52.8
    cam = Camera("c", (width, height), [[100.0, 0, u0], [0, 100.0, v0], [0, 0, 1]])
    img = _blob(width, height, u0, v0, sigma=6.0)
    resized = cv2.resize(img, None, fx=fx, fy=fy, interpolation=interpolation)
    scaled = cam.scaled(fx, fy)
    assert scaled.image_size == (resized.shape[1], resized.shape[0])
    # the blob sits on the optical axis: its image is the scaled camera's principal point
    uv = P.project(np.array([[0.0, 0.0, 1.0]]), scaled)[0]
    np.testing.assert_allclose(_centroid(resized), uv, rtol=0, atol=RESIZE_CENTROID_TOL_PX)


def test_cropped_matches_shifted_pixels(studio):
    cam = studio[5]
    X = _volume_points(np.random.default_rng(9), 30)
    x0, y0, w, h = 100, 37, 512, 600
    crop = cam.cropped(x0, y0, w, h)
    assert crop.image_size == (w, h)
    np.testing.assert_allclose(P.project(X, crop), P.project(X, cam) - [x0, y0], rtol=0, atol=1e-9)
    # and on an image: a blob's centroid moves by exactly the crop offset
    img = _blob(1024, 1024, 300.4, 250.6, sigma=5.0)
    np.testing.assert_allclose(_centroid(img[y0:y0 + h, x0:x0 + w]), [300.4 - x0, 250.6 - y0],
                               atol=1e-6)
