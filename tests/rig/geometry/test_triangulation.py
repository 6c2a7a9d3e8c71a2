"""rig.geometry.triangulation (numpy) and rig.geometry.torch_triangulation against independent
implementations: OpenCV's cv2.triangulatePoints (two views), scipy's least-squares minimiser of
the reprojection error (N views), exact recovery on noise-free synthetic cameras; the torch one
against the numpy one, float64 gradcheck and device."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from scipy.optimize import least_squares
from torch.autograd import gradcheck

from rig.drivers.simulated.studio_rig import make_studio_rig
from rig.errors import ShapeError
from rig.geometry import torch_triangulation as TT
from rig.geometry import triangulation as TR
from rig.geometry.projection import project
from rig.geometry.torch_ops import cameras_to_tensors

F64 = torch.float64

#: Noise-free pixels: the DLT's null vector is exact up to float64 round-off in a (4, 4)
#: eigen-decomposition (measured 4e-15 m over 3.6 m, 6e-16 m refined).
EXACT_TOL_M = 1e-9
#: Two noisy views: the same DLT matrix as OpenCV's; the SVD of A (OpenCV) and the eigenvectors
#: of A^T A (here) agree to round-off times A's condition (measured 1e-14 m).
CV2_DLT_TOL_M = 1e-10
#: Refinement vs scipy's Levenberg-Marquardt (xtol 1e-15): the same minimum of a smooth cost,
#: up to where each stops (measured 9e-11 m; the DLT alone is 7e-4 m away with 1 px noise).
SCIPY_OPTIMUM_TOL_M = 1e-9
#: The same sums in another order (float64 torch vs numpy, leave-one-out by subtraction vs
#: the other views' own sum; measured 1e-15 m).
TORCH_F64_TOL_M = 1e-10
#: float32: eps = 6e-8 in a (4, 4) eigenvector and 1400 px pixels (measured 7e-7 m).
TORCH_F32_TOL_M = 1e-5
NOISE_PX = 1.0


@pytest.fixture(scope="module")
def studio():
    return make_studio_rig(rng=np.random.default_rng(3))


@pytest.fixture(scope="module")
def pinhole(studio):
    """The studio without lens distortion: pinhole pixels are real pixels there."""
    cams = [cam.copy() for cam in studio]
    for cam in cams:
        cam.dist = np.zeros(5)
    return cams


def _points(rng, shape):
    return rng.uniform([-0.8, -0.8, 0.1], [0.8, 0.8, 1.9], shape + (3,))


def _pixels(X, cams):
    """(..., N, 3) -> (..., C, N, 2) pixels through cv2.projectPoints (not the suite's code)."""
    out = []
    for cam in cams:
        uv, _ = cv2.projectPoints(X.reshape(-1, 3), cv2.Rodrigues(cam.R_cam_world)[0],
                                  cam.t_cam_world, cam.K, cam.dist)
        out.append(uv.reshape(X.shape[:-1] + (2,)))
    return np.stack(out, axis=-3)


def _undistort_cv2(uv, cam):
    """cv2.undistortPoints run to convergence, back to pixels of the pinhole K."""
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-15)
    out = cv2.undistortPoints(uv.reshape(-1, 1, 2), cam.K, cam.dist, P=cam.K, criteria=crit)
    return out.reshape(uv.shape)


def _scipy_optimum(uv_pinhole, cams, w, X0):
    """argmin sum_c w_c |pi_c(X) - uv_c|^2 for one point: uv (C, 2), pinhole cameras."""
    use = w > 0

    def residual(X):
        r = []
        for c in np.flatnonzero(use):
            cam = cams[c]
            q, _ = cv2.projectPoints(X[None], cv2.Rodrigues(cam.R_cam_world)[0], cam.t_cam_world,
                                     cam.K, np.zeros(5))
            r.append(np.sqrt(w[c]) * (q.reshape(2) - uv_pinhole[c]))
        return np.concatenate(r)

    return least_squares(residual, X0, method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15).x


# --- numpy ------------------------------------------------------------------------------------
def test_noise_free_points_are_recovered_exactly(studio):
    rng = np.random.default_rng(0)
    X = _points(rng, (50,))
    uv = _pixels(X, studio)  # (C, N, 2) through the distorting lenses
    for refine in (0, 3):
        got = TR.triangulate(uv, studio, refine_iterations=refine)
        assert got.shape == (50, 3)
        np.testing.assert_allclose(got, X, rtol=0, atol=EXACT_TOL_M)


def test_two_views_equal_opencv_triangulate_points(studio):
    rng = np.random.default_rng(1)
    X = _points(rng, (200,))
    pair = [studio[0], studio[5]]
    uv = _pixels(X, pair) + rng.normal(0.0, NOISE_PX, (2, 200, 2))
    got = TR.triangulate(uv, pair)
    P = [cam.K @ np.hstack([cam.R_cam_world, cam.t_cam_world[:, None]]) for cam in pair]
    h = cv2.triangulatePoints(P[0], P[1], _undistort_cv2(uv[0], pair[0]).T,
                              _undistort_cv2(uv[1], pair[1]).T)  # (4, N)
    expected = (h[:3] / h[3]).T
    np.testing.assert_allclose(got, expected, rtol=0, atol=CV2_DLT_TOL_M)
    assert np.abs(got - X).max() > 1e-4  # the noise moved the points: the test has teeth


def test_refinement_reaches_the_scipy_reprojection_optimum(pinhole):
    rng = np.random.default_rng(2)
    X = _points(rng, (12,))
    uv = _pixels(X, pinhole) + rng.normal(0.0, NOISE_PX, (len(pinhole), 12, 2))
    w = rng.uniform(0.2, 1.0, uv.shape[:2])
    w[3:, 0] = 0.0  # point 0 seen by three cameras only
    uv[:, 1][rng.random(len(pinhole)) < 0.5] = np.nan  # point 1: about half the views missing
    dlt = TR.triangulate(uv, pinhole, w)
    got = TR.triangulate(uv, pinhole, w, refine_iterations=10)
    for n in range(12):
        wn = np.where(np.isfinite(uv[:, n, 0]), w[:, n], 0.0)
        expected = _scipy_optimum(uv[:, n], pinhole, wn, X[n])
        np.testing.assert_allclose(got[n], expected, rtol=0, atol=SCIPY_OPTIMUM_TOL_M)
    # the DLT alone is not the optimum: the refinement matters
    assert np.abs(dlt - got).max() > 10 * SCIPY_OPTIMUM_TOL_M


def test_refinement_with_distortion_is_the_pinhole_optimum_of_undistorted_pixels(studio):
    rng = np.random.default_rng(3)
    X = _points(rng, (6,))
    uv = _pixels(X, studio) + rng.normal(0.0, NOISE_PX, (len(studio), 6, 2))
    got = TR.triangulate(uv, studio, refine_iterations=10)
    pinhole = [cam.copy() for cam in studio]
    for cam in pinhole:
        cam.dist = np.zeros(5)
    undistorted = np.stack([_undistort_cv2(uv[c], cam) for c, cam in enumerate(studio)])
    for n in range(6):
        expected = _scipy_optimum(undistorted[:, n], pinhole, np.ones(len(studio)), X[n])
        np.testing.assert_allclose(got[n], expected, rtol=0, atol=SCIPY_OPTIMUM_TOL_M)


def test_missing_views_weights_and_degenerate_points(studio):
    rng = np.random.default_rng(4)
    X = _points(rng, (40,))
    uv = _pixels(X, studio)
    uv[2:, 0] = np.nan  # point 0: two views
    uv[1:, 1] = np.nan  # point 1: one view
    w = rng.uniform(0.5, 2.0, uv.shape[:2])
    w[:, 2] = 0.0  # point 2: no weight anywhere
    w[3:, 3] = 0.0
    w[0, 3] = np.nan  # a NaN weight is a missing view: point 3 has two (cameras 1 and 2)
    got = TR.triangulate(uv, studio, w)
    assert np.isnan(got[[1, 2]]).all()
    keep = np.r_[0, 3:40]
    np.testing.assert_allclose(got[keep], X[keep], rtol=0, atol=EXACT_TOL_M)
    # min_views: point 0 (two views) and point 3 (two) drop out at three
    got3 = TR.triangulate(uv, studio, w, min_views=3)
    assert np.isnan(got3[[0, 1, 2, 3]]).all() and np.isfinite(got3[4:]).all()


def test_views_from_one_centre_do_not_fix_a_point(studio):
    """Two cameras at the same centre see the point anywhere on its ray: NaN, not a guess."""
    cam = studio[0]
    turned = cam.with_pose(cv2.Rodrigues(np.array([0.0, 0.05, 0.0]))[0] @ cam.R_cam_world,
                           np.zeros(3))
    turned.t_cam_world = -turned.R_cam_world @ cam.center_world
    X = _points(np.random.default_rng(5), (5,))
    uv = np.stack([project(X, cam), project(X, turned)])
    assert np.isnan(TR.triangulate(uv, [cam, turned])).all()


def test_any_batch_shape(studio):
    rng = np.random.default_rng(6)
    X = _points(rng, (2, 3, 7))
    uv = _pixels(X, studio) + rng.normal(0.0, NOISE_PX, (2, 3, len(studio), 7, 2))
    w = rng.uniform(0.1, 1.0, uv.shape[:-1])
    uv[0, 1, 4, 2] = np.nan
    got = TR.triangulate(uv, studio, w, refine_iterations=10)
    assert got.shape == (2, 3, 7, 3)
    for i in range(2):
        for j in range(3):
            one = TR.triangulate(uv[i, j], studio, w[i, j], refine_iterations=10)
            np.testing.assert_allclose(got[i, j], one, rtol=0, atol=EXACT_TOL_M)


def test_bad_input(studio):
    with pytest.raises(ShapeError, match="camera axis"):
        TR.triangulate(np.zeros((3, 5, 2)), list(studio)[:2])
    with pytest.raises(ShapeError):
        TR.triangulate(np.zeros((2, 5, 3)), list(studio)[:2])
    with pytest.raises(ValueError, match="min_views"):
        TR.triangulate(np.zeros((2, 5, 2)), list(studio)[:2], min_views=1)


def test_leave_one_out_from_the_terms(studio):
    """Summing every view's term but one gives the point triangulated without that view (what
    the keypoint filter's consistency check uses)."""
    rng = np.random.default_rng(7)
    X = _points(rng, (9,))
    uv = TR.undistort_views(_pixels(X, studio) + rng.normal(0, NOISE_PX, (len(studio), 9, 2)),
                            studio)
    P = TR.projection_matrices(studio)
    terms = TR.dlt_terms(uv, P)  # (C, N, 4, 4)
    views = np.full(9, len(studio) - 1)
    for c in range(len(studio)):
        loo = TR.solve_dlt(terms.sum(0) - terms[c], views)
        others = np.delete(np.arange(len(studio)), c)
        expected = TR.triangulate_undistorted(uv[others], P[others])
        np.testing.assert_allclose(loo, expected, rtol=0, atol=TORCH_F64_TOL_M)


# --- torch ------------------------------------------------------------------------------------
@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


def _noisy_case(studio, seed, shape=(11,)):
    rng = np.random.default_rng(seed)
    X = _points(rng, shape)
    C = len(studio)
    uv = _pixels(X, studio) + rng.normal(0.0, NOISE_PX, shape[:-1] + (C,) + shape[-1:] + (2,))
    w = rng.uniform(0.2, 1.0, uv.shape[:-1])
    uv[..., 0, 0, :] = np.nan
    w[..., 2:, 1] = 0.0  # point 1: two views
    w[..., :, 2] = 0.0  # point 2: none
    return X, uv, w


@pytest.mark.parametrize("refine", [0, 5])
def test_torch_matches_numpy(studio, refine):
    _, uv, w = _noisy_case(studio, 8, (2, 11))
    expected = TR.triangulate(uv, studio, w, refine_iterations=refine)
    cams = cameras_to_tensors(studio, dtype=F64)
    got = TT.triangulate(torch.from_numpy(uv), cams, torch.from_numpy(w),
                         refine_iterations=refine).numpy()
    assert got.shape == (2, 11, 3)
    assert (np.isnan(got) == np.isnan(expected)).all() and np.isnan(got[:, 2]).all()
    np.testing.assert_allclose(got, expected, rtol=0, atol=TORCH_F64_TOL_M)
    got32 = TT.triangulate(torch.from_numpy(uv).float(), cams.to(dtype=torch.float32),
                           torch.from_numpy(w).float(), refine_iterations=refine).numpy()
    np.testing.assert_allclose(got32, expected, rtol=0, atol=TORCH_F32_TOL_M)


def test_torch_noise_free_and_without_weights(studio):
    X = _points(np.random.default_rng(9), (30,))
    got = TT.triangulate(torch.from_numpy(_pixels(X, studio)), cameras_to_tensors(studio, F64))
    np.testing.assert_allclose(got.numpy(), X, rtol=0, atol=EXACT_TOL_M)


def test_torch_bad_input(studio):
    cams = cameras_to_tensors(list(studio)[:2], F64)
    with pytest.raises(ShapeError, match="camera axis"):
        TT.triangulate(torch.zeros(3, 5, 2, dtype=F64), cams)
    with pytest.raises(ShapeError):
        TT.triangulate(torch.zeros(2, 5, 2, dtype=torch.long), cams)
    with pytest.raises(ValueError, match="min_views"):
        TT.triangulate(torch.zeros(2, 5, 2, dtype=F64), cams, min_views=1)


@pytest.mark.parametrize("refine", [0, 3])
def test_torch_gradcheck(studio, refine):
    cams4 = list(studio)[:4]
    rng = np.random.default_rng(10)
    X = _points(rng, (4,))
    uv = _pixels(X, cams4) + rng.normal(0.0, NOISE_PX, (4, 4, 2))
    uv[0, 0] = np.nan  # a missing view
    uv[1:, 2] = np.nan  # point 2: one view, NaN
    # positive weights: at w = 0 a view drops out, a kink finite differences cannot follow
    w = rng.uniform(0.2, 1.0, (4, 4))
    cams = cameras_to_tensors(cams4, F64)
    uv_t = torch.from_numpy(uv).requires_grad_(True)
    w_t = torch.from_numpy(w).requires_grad_(True)

    def fn(uv_, w_):
        X = TT.triangulate(uv_, cams, w_, refine_iterations=refine)
        return torch.nan_to_num(X, nan=0.0)

    assert gradcheck(fn, (uv_t, w_t), eps=1e-6, atol=1e-6)
    # the missing view and the NaN point get zero gradient, never NaN
    fn(uv_t, w_t).sum().backward()
    assert torch.isfinite(uv_t.grad).all() and torch.isfinite(w_t.grad).all()
    assert (uv_t.grad[0, 0] == 0).all() and (uv_t.grad[:, 2] == 0).all()
    assert (w_t.grad[0, 0] == 0) and (w_t.grad[:, 2] == 0).all()


def test_torch_device(studio, device):
    X = _points(np.random.default_rng(12), (5,))
    uv = torch.from_numpy(_pixels(X, studio)).to(device)
    got = TT.triangulate(uv, cameras_to_tensors(studio, F64, device), refine_iterations=2)
    assert got.device.type == device.type
    np.testing.assert_allclose(got.cpu().numpy(), X, rtol=0, atol=EXACT_TOL_M)
