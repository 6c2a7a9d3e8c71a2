"""project_points with fixed cameras (the analytic backward, the lens terms left out when zero)
against the numpy projection (values), a central-difference gradient check (float64), and the
autograd path through every lens term (what the analytic backward replaces)."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.autograd import gradcheck

from rig.geometry import projection as P
from rig.geometry import torch_ops as T

F64 = torch.float64


def _points(rng, rig, B=2, N=40):
    """(B, 1, N, 3) world points in front of the ring's cameras, plus one behind camera 0."""
    X = rng.normal(0.0, 0.5, (B, 1, N, 3)) + [0.0, 0.0, 1.0]
    cam = rig[0]
    behind = cam.center_world - 0.5 * cam.R_cam_world[2]  # half a metre behind camera 0
    X[0, 0, 0] = behind
    return X


def _reference(X, cams):
    """The autograd path with every lens term evaluated."""
    X_cam = T.world_to_camera(X, cams)
    z = X_cam[..., 2:3]
    front = z > 0
    xy = X_cam[..., :2] / torch.where(front, z, torch.ones_like(z))
    xy_d = T._distort(xy, cams.dist.unsqueeze(-2), jacobian=False, terms=T.ALL_LENS_TERMS)[0]
    uv = T.normalized_to_pixels(xy_d, cams.K.unsqueeze(-3))
    return torch.where(front, uv, torch.full_like(uv, float("nan")))


def test_values_equal_numpy_and_the_autograd_path(rig14_dist):
    rng = np.random.default_rng(3)
    cams = T.cameras_to_tensors(rig14_dist, F64)
    Xn = _points(rng, rig14_dist)
    X = torch.tensor(Xn, requires_grad=True)
    uv = T.project_points(X, cams)  # the fixed-camera path
    assert uv.shape == (2, len(rig14_dist), 40, 2)
    ref = _reference(X, cams)
    np.testing.assert_array_equal(uv.detach().numpy(), ref.detach().numpy())  # NaN included
    assert torch.isnan(uv[0, 0, 0]).all() and torch.isfinite(uv[:, 1:]).all()
    for c, cam in enumerate(rig14_dist):
        want = P.project(Xn[1, 0], cam)
        np.testing.assert_allclose(uv[1, c].detach().numpy(), want, atol=1e-9)


def test_gradient_equals_autograd_and_central_differences(rig14_dist):
    rng = np.random.default_rng(4)
    cams = T.cameras_to_tensors(rig14_dist, F64)
    X = torch.tensor(_points(rng, rig14_dist, B=2, N=6), requires_grad=True)
    w = torch.tensor(rng.normal(size=(2, len(rig14_dist), 6, 2)))
    g, = torch.autograd.grad((T.project_points(X, cams).nan_to_num() * w).sum(), X)
    g_ref, = torch.autograd.grad((_reference(X, cams).nan_to_num() * w).sum(), X)
    np.testing.assert_allclose(g.numpy(), g_ref.numpy(), rtol=1e-9, atol=1e-9)
    assert torch.isfinite(g).all()  # the point behind camera 0 too: the other cameras' share

    def f(x):
        return T.project_points(x, cams).nan_to_num()

    assert gradcheck(f, (X,), eps=1e-6, atol=1e-5)


@pytest.mark.parametrize("shape", ["N", "CN", "BN_indexed"])
def test_broadcast_shapes(rig14, shape):
    """(N, 3) into every camera, (B, C, N, 3) per camera, (B, N, 3) with cams[idx]: the
    gradient has the points' shape and equals the autograd path's."""
    rng = np.random.default_rng(5)
    cams = T.cameras_to_tensors(rig14, F64)
    C = len(rig14)
    if shape == "N":
        Xn, cam_batch = rng.normal(0, 0.5, (7, 3)), cams
    elif shape == "CN":
        Xn, cam_batch = rng.normal(0, 0.5, (2, C, 7, 3)), cams
    else:
        idx = torch.tensor([3, 9])
        Xn, cam_batch = rng.normal(0, 0.5, (2, 7, 3)), cams[idx]
    X = torch.tensor(Xn, requires_grad=True)
    uv = T.project_points(X, cam_batch)
    g, = torch.autograd.grad(uv.sum(), X)
    g_ref, = torch.autograd.grad(_reference(X, cam_batch).sum(), X)
    assert g.shape == X.shape
    np.testing.assert_allclose(g.numpy(), g_ref.numpy(), rtol=1e-10, atol=1e-10)


def test_lens_terms(rig14_dist):
    n = len(rig14_dist[0].dist)
    cams = T.cameras_to_tensors(rig14_dist, F64)
    assert cams.lens_terms() == T.LensTerms(rational=n >= 8, prism=n >= 12, tilt=n == 14)
    assert cams.lens_terms() is cams.lens_terms()  # cached
    cams.dist[3, 13] = 1e-3  # an in-place change is seen (the version counter)
    assert cams.lens_terms().tilt
    learn = T.CameraTensors(cams.K, cams.dist.clone().requires_grad_(True), cams.R_cam_world,
                            cams.t_cam_world, cams.image_size)
    assert learn.lens_terms() == T.ALL_LENS_TERMS


def test_a_zero_coefficient_being_learnt_keeps_its_gradient(rig14):
    """Cameras that need a gradient take the autograd path with every term: k4 = 0 still has a
    gradient (skipping its term would drop it)."""
    cams = T.cameras_to_tensors(rig14, F64)
    dist = cams.dist.clone().requires_grad_(True)
    assert (dist[:, 5] == 0).all()
    learn = T.CameraTensors(cams.K, dist, cams.R_cam_world, cams.t_cam_world, cams.image_size)
    X = torch.tensor(np.random.default_rng(6).normal(0, 0.5, (20, 3)), requires_grad=True)
    uv = T.project_points(X, learn)
    g_dist, g_X = torch.autograd.grad(uv.nan_to_num().sum(), (dist, X))
    assert (g_dist[:, 5].abs() > 0).all()
    assert torch.isfinite(g_X).all()
