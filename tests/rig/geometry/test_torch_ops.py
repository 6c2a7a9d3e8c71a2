"""rig.geometry.torch_ops against the numpy modules (the reference), per function: smoke, bad
input, shape, accuracy, float64 gradcheck, device."""

from __future__ import annotations

import numpy as np
import pytest
import torch
from torch.autograd import gradcheck

from rig.camera import Camera
from rig.drivers.simulated.studio_rig import make_studio_rig
from rig.errors import ShapeError, StudioError
from rig.geometry import projection as P
from rig.geometry import rotations as rot
from rig.geometry import torch_ops as T

F64 = torch.float64

# Tolerances. float64 torch and numpy evaluate the same formulas in a different order: the
# differences are round-off (measured: 2e-13 px, 8e-15 normalised, 4e-16 rad), so 1e-10 is
# three orders of margin that still catches any wrong term.
F64_PX_TOL = 1e-10
F64_TOL = 1e-10
# float32: eps = 6e-8. A pixel is f |X_cam| / z * eps ~ 1400 * 4.5 / 2.5 * 6e-8 = 1.5e-4 px off
# (measured 1.4e-4 on the studio); normalised coordinates and unit directions ~ a few eps
# (measured 7e-8 and 1.4e-7); camera centres 3.6 m * eps (measured 3e-7 m).
F32_PX_TOL = 1e-3
F32_TOL = 1e-6
F32_CENTER_TOL_M = 2e-6
# Eq. 3 literally inverts E (entries ~ f = 1400): its float32 directions carry cond(E) * eps
# (measured 1.2e-5 rad, i.e. 0.017 px at f = 1400); rays_world avoids the inverse.
F32_PAPER_RAY_TOL = 1e-4


def _pixel_rays_paper(uv: torch.Tensor, cams: T.CameraTensors) -> torch.Tensor:
    """The paper's Eq. 3, literally, as an independent reference for :func:`rig.geometry.
    torch_ops.rays_world`: ``d = normalize((E^-1 p~)_xyz - o)``, ``p~ = (u, v, 1, 1)``, after
    undistorting the pixels (Eq. 3 is pinhole). uv (..., C, N, 2) -> (..., C, N, 3)."""
    p = T.undistort_pixels(uv, cams)  # (..., C, N, 2)
    p_h = torch.cat([p, torch.ones_like(p)], dim=-1)  # (u, v, 1, 1)
    E_inv = torch.linalg.inv(T.projection_matrices(cams)).unsqueeze(-3)  # (*S, 1, 4, 4)
    q = (E_inv * p_h.unsqueeze(-2)).sum(-1)  # (..., C, N, 4)
    d = q[..., :3] - T.camera_centers(cams).unsqueeze(-2)
    return d / torch.linalg.vector_norm(d, dim=-1, keepdim=True)


#: A strong lens using all 14 coefficients (tilt included) and skew in K.
FULL_DIST = np.array([-0.2, 0.05, 1e-3, -5e-4, -0.01, 0.02, -0.01, 0.003,
                      1e-3, -2e-4, 5e-4, 1e-4, 0.02, -0.015])


@pytest.fixture(scope="module", autouse=True)
def _one_thread():
    """These tensors are small: intra-op threads only add overhead, and on a loaded machine
    (pytest-xdist, other jobs) oversubscribed OpenMP workers made one test 10x slower."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


@pytest.fixture(scope="module")
def studio():
    return make_studio_rig(rng=np.random.default_rng(11))


@pytest.fixture(scope="module")
def cameras(studio):
    """The 14 studio cameras plus one with the full 14-coefficient model and skew."""
    full = studio[0].copy()
    full.name, full.dist = "full", FULL_DIST.copy()
    full.K[0, 1] = 0.4
    return list(studio) + [full]


@pytest.fixture(scope="module")
def cams64(cameras):
    return T.cameras_to_tensors(cameras, dtype=F64)


def _volume_points(rng, shape):
    """World points inside the simulated capture volume (in view of every studio camera)."""
    return rng.uniform([-0.8, -0.8, 0.1], [0.8, 0.8, 1.9], shape + (3,))


def _in_image_pixels(rng, shape):
    return rng.uniform(0.0, 1023.0, shape + (2,))


def _np_per_camera(fn, cameras, arr):
    """Apply a numpy function camera by camera: arr (..., C, N, k) -> stacked on axis -3."""
    return np.stack([fn(arr[..., c, :, :], cam) for c, cam in enumerate(cameras)], axis=-3)


def _small_cams(rng, C=2, dtype=F64, requires_grad=False):
    """A few cameras with random, non-trivial parameters for gradcheck."""
    K = torch.tensor([[[900.0, 0.3, 500.0], [0.0, 880.0, 520.0], [0.0, 0.0, 1.0]]] * C, dtype=dtype)
    dist = torch.as_tensor(FULL_DIST * rng.uniform(0.5, 1.5, (C, 14)), dtype=dtype)
    R = torch.as_tensor(rot.rodrigues_to_matrix(rng.normal(size=(C, 3)) * 0.2), dtype=dtype)
    t = torch.as_tensor(rng.normal(size=(C, 3)) * 0.1 + [0, 0, 3.0], dtype=dtype)
    fields = [K, dist, R, t]
    if requires_grad:
        fields = [f.clone().requires_grad_(True) for f in fields]
    return fields, torch.tensor([[1024, 1024]] * C)


# --- CameraTensors -------------------------------------------------------------------------------
class TestCameraTensors:
    def test_smoke(self, cameras, cams64):
        assert cams64.shape == (15,) and len(cams64) == 15
        assert cams64.K.shape == (15, 3, 3) and cams64.dist.shape == (15, 14)
        assert cams64.R_cam_world.shape == (15, 3, 3) and cams64.t_cam_world.shape == (15, 3)
        assert cams64.image_size.dtype == torch.long
        assert cams64.image_size.tolist() == [list(c.image_size) for c in cameras]
        np.testing.assert_array_equal(cams64.K.numpy(), np.stack([c.K for c in cameras]))
        np.testing.assert_array_equal(cams64.dist[-1].numpy(), FULL_DIST)
        assert T.cameras_to_tensors(cameras).dtype == torch.float32  # the default

    def test_dist_padding(self):
        cam = Camera("c", (640, 480), np.eye(3), [0.1, -0.2, 0.001, 0.002])
        ct = T.cameras_to_tensors([cam], dtype=F64)
        np.testing.assert_array_equal(ct.dist[0].numpy(), np.r_[0.1, -0.2, 0.001, 0.002, [0] * 10])

    def test_bad_input(self, studio):
        mrcal_cam = studio[0].copy()
        mrcal_cam.model = "mrcal:LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=16_Ny=12_fov_x_deg=50"
        with pytest.raises(StudioError, match="OpenCV lens model"):
            T.cameras_to_tensors([studio[1], mrcal_cam])
        bad = studio[0].copy()
        bad.dist = np.zeros(6)
        with pytest.raises(ShapeError, match="6 coefficients"):
            T.cameras_to_tensors([bad])
        with pytest.raises(ShapeError, match="at least one"):
            T.cameras_to_tensors([])
        ok = T.cameras_to_tensors(studio[:2])
        with pytest.raises(ShapeError, match="dist"):
            T.CameraTensors(ok.K, ok.dist[:, :5], ok.R_cam_world, ok.t_cam_world, ok.image_size)
        with pytest.raises(ShapeError, match="t_cam_world"):
            T.CameraTensors(ok.K, ok.dist, ok.R_cam_world, ok.t_cam_world[:1], ok.image_size)
        with pytest.raises(ShapeError, match="image_size"):
            T.CameraTensors(ok.K, ok.dist, ok.R_cam_world, ok.t_cam_world, ok.image_size.float())
        with pytest.raises(ShapeError, match="R_cam_world"):
            T.CameraTensors(ok.K, ok.dist, ok.R_cam_world.double(), ok.t_cam_world, ok.image_size)

    def test_index(self, cams64):
        idx = torch.tensor([3, 7, 3, 14])
        sub = cams64[idx]
        assert sub.shape == (4,)
        torch.testing.assert_close(sub.K, cams64.K[idx], rtol=0, atol=0)
        assert sub.image_size.shape == (4, 2)
        assert cams64[torch.tensor([[0, 1], [2, 3]])].shape == (2, 2)
        assert cams64[5].shape == ()
        assert cams64[2:5].shape == (3,)

    def test_to(self, cams64):
        c32 = cams64.to(dtype=torch.float32)
        assert c32.dtype == torch.float32 and c32.image_size.dtype == torch.long
        torch.testing.assert_close(c32.K.double(), cams64.K, rtol=1e-7, atol=0)

    def test_device(self, cameras, device):
        ct = T.cameras_to_tensors(cameras, dtype=F64, device=device)
        assert ct.device.type == device.type and ct.image_size.device.type == device.type
        moved = T.cameras_to_tensors(cameras, dtype=F64).to(device)
        torch.testing.assert_close(moved.R_cam_world, ct.R_cam_world)
        assert ct[torch.tensor([1, 2])].device.type == device.type


# --- distortion ----------------------------------------------------------------------------------
class TestDistort:
    def test_smoke_and_shape(self):
        xy = torch.zeros(2, 3, 4, 2)
        assert T.distort_normalized(xy, torch.zeros(14)).shape == (2, 3, 4, 2)
        assert T.distort_normalized(xy, torch.zeros(3, 1, 14)).shape == (2, 3, 4, 2)
        assert T.distort_jacobian(xy, torch.zeros(14)).shape == (2, 3, 4, 2, 2)
        assert T.undistort_normalized(xy, torch.zeros(3, 1, 14)).shape == (2, 3, 4, 2)

    def test_bad_input(self):
        with pytest.raises(ShapeError, match="xy"):
            T.distort_normalized(torch.zeros(4, 3), torch.zeros(14))
        with pytest.raises(ShapeError, match="dist"):
            T.distort_normalized(torch.zeros(4, 2), torch.zeros(5))
        with pytest.raises(ShapeError, match="floating-point"):
            T.distort_normalized(torch.zeros(4, 2, dtype=torch.long), torch.zeros(14))
        with pytest.raises(ShapeError, match="torch.Tensor"):
            T.undistort_normalized(np.zeros((4, 2)), torch.zeros(14))
        with pytest.raises(ValueError, match="iterations"):
            T.undistort_normalized(torch.zeros(4, 2), torch.zeros(14), iterations=0)

    @pytest.mark.parametrize("n_dist", [4, 5, 8, 12, 14])
    def test_matches_numpy(self, n_dist):
        rng = np.random.default_rng(n_dist)
        xy = rng.uniform(-0.6, 0.6, (200, 2))
        dist = np.r_[FULL_DIST[:n_dist], np.zeros(14 - n_dist)]
        ours = T.distort_normalized(torch.as_tensor(xy), torch.as_tensor(dist))
        np.testing.assert_allclose(ours.numpy(), P.distort_normalized(xy, dist), rtol=0,
                                   atol=1e-14)

    def test_jacobian_matches_autograd(self):
        rng = np.random.default_rng(1)
        xy = torch.tensor(rng.uniform(-0.6, 0.6, (50, 2)), requires_grad=True)
        dist = torch.as_tensor(FULL_DIST)
        out = T.distort_normalized(xy, dist)
        rows = [torch.autograd.grad(out[:, i].sum(), xy, retain_graph=True)[0] for i in range(2)]
        torch.testing.assert_close(T.distort_jacobian(xy.detach(), dist),
                                   torch.stack(rows, dim=-2), rtol=0, atol=1e-13)

    def test_gradcheck(self):
        rng = np.random.default_rng(2)
        xy = torch.tensor(rng.uniform(-0.5, 0.5, (3, 2)), requires_grad=True)
        dist = torch.tensor(FULL_DIST, requires_grad=True)
        assert gradcheck(T.distort_normalized, (xy, dist))
        assert gradcheck(T.distort_jacobian, (xy, dist))

    def test_device(self, device):
        xy = torch.tensor([[0.3, -0.2], [0.0, 0.1]], dtype=F64, device=device)
        dist = torch.as_tensor(FULL_DIST, device=device)
        expected = P.distort_normalized(xy.cpu().numpy(), FULL_DIST)
        np.testing.assert_allclose(T.distort_normalized(xy, dist).cpu().numpy(), expected,
                                   atol=1e-14)


class TestUndistort:
    @pytest.mark.parametrize("dtype, tol", [(F64, 1e-13), (torch.float32, 1e-6)])
    def test_round_trip(self, dtype, tol):
        rng = np.random.default_rng(3)
        xy = torch.as_tensor(rng.uniform(-0.55, 0.55, (500, 2)), dtype=dtype)
        dist = torch.as_tensor(FULL_DIST, dtype=dtype)
        back = T.undistort_normalized(T.distort_normalized(xy, dist), dist)
        assert back.dtype == dtype
        torch.testing.assert_close(back, xy, rtol=0, atol=tol)

    def test_matches_numpy(self):
        rng = np.random.default_rng(4)
        xy_d = rng.uniform(-0.5, 0.5, (300, 2))
        ours = T.undistort_normalized(torch.as_tensor(xy_d), torch.as_tensor(FULL_DIST))
        np.testing.assert_allclose(ours.numpy(), P.undistort_normalized(xy_d, FULL_DIST),
                                   rtol=0, atol=F64_TOL)

    def test_zero_distortion_is_identity(self):
        xy = torch.tensor([[0.3, -0.7], [1.5, 2.0]], dtype=F64)
        torch.testing.assert_close(T.undistort_normalized(xy, torch.zeros(14, dtype=F64)), xy,
                                   rtol=0, atol=0)

    def test_gradient_is_inverse_jacobian(self):
        rng = np.random.default_rng(5)
        xy_d = torch.tensor(rng.uniform(-0.5, 0.5, (20, 2)), requires_grad=True)
        dist = torch.as_tensor(FULL_DIST)
        xy = T.undistort_normalized(xy_d, dist)
        rows = [torch.autograd.grad(xy[:, i].sum(), xy_d, retain_graph=True)[0] for i in range(2)]
        J_inv = torch.linalg.inv(T.distort_jacobian(xy.detach(), dist))
        torch.testing.assert_close(torch.stack(rows, dim=-2), J_inv, rtol=0, atol=1e-12)

    def test_gradcheck(self):
        rng = np.random.default_rng(6)
        xy_d = torch.tensor(rng.uniform(-0.5, 0.5, (3, 2)), requires_grad=True)
        dist = torch.tensor(FULL_DIST, requires_grad=True)
        assert gradcheck(T.undistort_normalized, (xy_d, dist))

    def test_device(self, device):
        xy_d = torch.tensor([[0.3, -0.2], [-0.4, 0.45]], dtype=F64, device=device)
        dist = torch.as_tensor(FULL_DIST, device=device)
        np.testing.assert_allclose(T.undistort_normalized(xy_d, dist).cpu().numpy(),
                                   P.undistort_normalized(xy_d.cpu().numpy(), FULL_DIST),
                                   atol=F64_TOL)


# --- projection ----------------------------------------------------------------------------------
class TestProject:
    def test_matches_numpy_batched(self, cameras, cams64):
        X = _volume_points(np.random.default_rng(7), (2, 15, 40))  # (B, C, N, 3)
        uv = T.project_points(torch.as_tensor(X), cams64)
        assert uv.shape == (2, 15, 40, 2) and uv.dtype == F64
        expected = _np_per_camera(P.project, cameras, X)
        np.testing.assert_allclose(uv.numpy(), expected, rtol=0, atol=F64_PX_TOL)

    def test_float32(self, cameras, cams64):
        X = _volume_points(np.random.default_rng(8), (15, 200))
        c32 = cams64.to(dtype=torch.float32)
        uv = T.project_points(torch.as_tensor(X, dtype=torch.float32), c32)
        assert uv.dtype == torch.float32
        np.testing.assert_allclose(uv.double().numpy(), _np_per_camera(P.project, cameras, X),
                                   rtol=0, atol=F32_PX_TOL)

    def test_shared_points_broadcast(self, cameras, cams64):
        X = _volume_points(np.random.default_rng(9), (30,))  # (N, 3) into all C cameras
        uv = T.project_points(torch.as_tensor(X), cams64)
        assert uv.shape == (15, 30, 2)
        for c, cam in enumerate(cameras):
            np.testing.assert_allclose(uv[c].numpy(), P.project(X, cam), atol=F64_PX_TOL)

    def test_camera_per_sample(self, cameras, cams64):
        idx = torch.tensor([3, 14, 3, 0, 9])
        X = _volume_points(np.random.default_rng(10), (5, 20))  # (B, N, 3)
        uv = T.project_points(torch.as_tensor(X), cams64[idx])
        assert uv.shape == (5, 20, 2)
        for b, c in enumerate(idx.tolist()):
            np.testing.assert_allclose(uv[b].numpy(), P.project(X[b], cameras[c]), atol=F64_PX_TOL)

    def test_camera_frame_variant(self, cams64):
        X = torch.as_tensor(_volume_points(np.random.default_rng(11), (15, 10)))
        X_cam = T.world_to_camera(X, cams64)
        expected = (X @ cams64.R_cam_world.transpose(-1, -2)) + cams64.t_cam_world[:, None]
        torch.testing.assert_close(X_cam, expected, rtol=0, atol=1e-14)
        torch.testing.assert_close(T.project_camera_points(X_cam, cams64),
                                   T.project_points(X, cams64), rtol=0, atol=0)

    def test_behind_camera(self, cams64):
        X_cam = torch.tensor([[[0.1, 0.2, -1.0], [0.1, 0.2, 0.0], [0.1, 0.2, 2.0]]], dtype=F64,
                             requires_grad=True)
        cam = cams64[:1]
        uv = T.project_camera_points(X_cam, cam)
        assert torch.isnan(uv[0, :2]).all() and torch.isfinite(uv[0, 2]).all()
        uv[torch.isfinite(uv)].sum().backward()
        assert torch.isfinite(X_cam.grad).all()
        assert (X_cam.grad[0, :2] == 0).all() and (X_cam.grad[0, 2] != 0).any()

    def test_bad_input(self, cams64):
        with pytest.raises(ShapeError, match="X_world"):
            T.project_points(torch.zeros(15, 4, 2, dtype=F64), cams64)
        with pytest.raises(ShapeError, match="X_world"):
            T.project_points(torch.zeros(3, dtype=F64), cams64)
        with pytest.raises(ShapeError, match=r"do not broadcast against the camera batch"):
            T.project_points(torch.zeros(4, 7, 3, dtype=F64), cams64)
        with pytest.raises(ShapeError, match="CameraTensors"):
            T.project_points(torch.zeros(4, 3, dtype=F64), [np.eye(3)])

    def test_gradcheck(self):
        rng = np.random.default_rng(12)
        (K, dist, R, t), size = _small_cams(rng, C=2, requires_grad=True)
        X = torch.tensor(rng.uniform(-0.5, 0.5, (2, 3, 3)), requires_grad=True)

        def fn(X, K, dist, R, t):
            return T.project_points(X, T.CameraTensors(K, dist, R, t, size))

        assert gradcheck(fn, (X, K, dist, R, t))

    def test_device(self, cameras, device):
        cams = T.cameras_to_tensors(cameras, dtype=F64, device=device)
        X = _volume_points(np.random.default_rng(13), (15, 8))
        uv = T.project_points(torch.as_tensor(X, device=device), cams)
        assert uv.device.type == device.type
        np.testing.assert_allclose(uv.cpu().numpy(), _np_per_camera(P.project, cameras, X),
                                   atol=F64_PX_TOL)
        with pytest.raises(ShapeError, match="move one"):
            T.project_points(torch.as_tensor(X, device="meta"), cams)


class TestUnproject:
    def test_matches_numpy_batched(self, cameras, cams64):
        uv = _in_image_pixels(np.random.default_rng(14), (2, 15, 50))  # (B, C, N, 2)
        d = T.unproject(torch.as_tensor(uv), cams64)
        assert d.shape == (2, 15, 50, 3)
        assert (d[..., 2] == 1).all()
        np.testing.assert_allclose(d.numpy(), _np_per_camera(P.unproject, cameras, uv),
                                   rtol=0, atol=F64_TOL)

    @pytest.mark.parametrize("dtype, tol", [(F64, 1e-9), (torch.float32, F32_PX_TOL)])
    def test_round_trip_whole_image(self, cams64, dtype, tol):
        """Every 16th pixel of the 1024 x 1024 image, every border pixel and the outer edge."""
        u = torch.cat([torch.arange(0, 1024, 16.0), torch.tensor([-0.5, 1023.0, 1023.5])])
        every = torch.arange(1024.0)
        edge = torch.full_like(every, 1023.0)
        border = torch.cat([torch.stack([every, every * 0], -1), torch.stack([every, edge], -1),
                            torch.stack([every * 0, every], -1), torch.stack([edge, every], -1)])
        grid = torch.stack(torch.meshgrid(u, u, indexing="xy"), -1).reshape(-1, 2)
        uv = torch.cat([grid, border]).to(dtype)
        cams = cams64.to(dtype=dtype)
        back = T.project_camera_points(T.unproject(uv, cams), cams)  # (C, N, 2)
        torch.testing.assert_close(back, uv.expand_as(back), rtol=0, atol=tol)

    def test_undistort_pixels(self, cameras, cams64):
        uv = _in_image_pixels(np.random.default_rng(15), (15, 20))
        ours = T.undistort_pixels(torch.as_tensor(uv), cams64)
        np.testing.assert_allclose(ours.numpy(), _np_per_camera(P.undistort_pixels, cameras, uv),
                                   rtol=0, atol=1e-9)

    def test_bad_input(self, cams64):
        with pytest.raises(ShapeError, match="uv"):
            T.unproject(torch.zeros(15, 4, 3, dtype=F64), cams64)
        with pytest.raises(ShapeError, match="uv"):
            T.rays_world(torch.zeros(2, 4, 2, dtype=F64), cams64)

    def test_gradcheck(self):
        rng = np.random.default_rng(16)
        (K, dist, R, t), size = _small_cams(rng, C=1, requires_grad=True)
        uv = torch.tensor(rng.uniform(200, 800, (1, 2, 2)), requires_grad=True)

        def fn(uv, K, dist):
            return T.unproject(uv, T.CameraTensors(K, dist, R, t, size))

        assert gradcheck(fn, (uv, K, dist))

    def test_device(self, cameras, device):
        cams = T.cameras_to_tensors(cameras, dtype=F64, device=device)
        uv = _in_image_pixels(np.random.default_rng(17), (15, 6))
        d = T.unproject(torch.as_tensor(uv, device=device), cams)
        np.testing.assert_allclose(d.cpu().numpy(), _np_per_camera(P.unproject, cameras, uv),
                                   atol=F64_TOL)


# --- rays, E, centres -------------------------------------------------------------------------
class TestRays:
    def test_rays_world_matches_numpy(self, cameras, cams64):
        uv = _in_image_pixels(np.random.default_rng(18), (3, 15, 20))
        o, d = T.rays_world(torch.as_tensor(uv), cams64)
        assert o.shape == d.shape == (3, 15, 20, 3)
        o_np = _np_per_camera(lambda x, c: P.rays_world(x, c)[0], cameras, uv)
        d_np = _np_per_camera(lambda x, c: P.rays_world(x, c)[1], cameras, uv)
        np.testing.assert_allclose(o.numpy(), o_np, rtol=0, atol=F64_TOL)
        np.testing.assert_allclose(d.numpy(), d_np, rtol=0, atol=F64_TOL)

    def test_rays_hit_projected_points(self, cams64):
        X = torch.as_tensor(_volume_points(np.random.default_rng(19), (15, 25)))
        o, d = T.rays_world(T.project_points(X, cams64), cams64)
        depth = ((X - o) * d).sum(-1, keepdim=True)
        assert (depth > 0).all()
        torch.testing.assert_close(o + depth * d, X, rtol=0, atol=1e-9)

    def test_centers_and_projection_matrices(self, cameras, cams64):
        o = T.camera_centers(cams64)
        E = T.projection_matrices(cams64)
        assert o.shape == (15, 3) and E.shape == (15, 4, 4)
        np.testing.assert_allclose(o.numpy(), np.stack([c.center_world for c in cameras]),
                                   rtol=0, atol=F64_TOL)
        np.testing.assert_allclose(E.numpy(), np.stack([c.projection_matrix() for c in cameras]),
                                   rtol=F64_TOL, atol=F64_TOL)
        assert T.projection_matrices(cams64[torch.tensor([[0, 1, 2]])]).shape == (1, 3, 4, 4)

    def test_float32(self, cameras, cams64):
        c32 = cams64.to(dtype=torch.float32)
        o_np = np.stack([c.center_world for c in cameras])
        np.testing.assert_allclose(T.camera_centers(c32).double().numpy(), o_np, rtol=0,
                                   atol=F32_CENTER_TOL_M)
        E_np = np.stack([c.projection_matrix() for c in cameras])
        np.testing.assert_allclose(T.projection_matrices(c32).double().numpy(), E_np,
                                   rtol=F32_TOL, atol=F32_TOL * np.abs(E_np).max())
        uv = _in_image_pixels(np.random.default_rng(20), (15, 30))
        d_np = _np_per_camera(lambda x, c: P.rays_world(x, c)[1], cameras, uv)
        _, d = T.rays_world(torch.as_tensor(uv, dtype=torch.float32), c32)
        np.testing.assert_allclose(d.double().numpy(), d_np, rtol=0, atol=F32_TOL)
        paper = _pixel_rays_paper(torch.as_tensor(uv, dtype=torch.float32), c32)
        np.testing.assert_allclose(paper.double().numpy(), d_np, rtol=0, atol=F32_PAPER_RAY_TOL)

    def test_rays_world_equals_the_papers_eq3(self, cams64):
        uv = torch.as_tensor(_in_image_pixels(np.random.default_rng(21), (2, 15, 30)))
        paper = _pixel_rays_paper(uv, cams64)
        assert paper.shape == (2, 15, 30, 3)
        torch.testing.assert_close(paper, T.rays_world(uv, cams64)[1], rtol=0, atol=F64_TOL)

    def test_gradcheck(self):
        rng = np.random.default_rng(22)
        (K, dist, R, t), size = _small_cams(rng, C=1, requires_grad=True)
        uv = torch.tensor(rng.uniform(200, 800, (1, 2, 2)), requires_grad=True)

        def rays(uv, R, t):
            o, d = T.rays_world(uv, T.CameraTensors(K, dist, R, t, size))
            return o, d

        def paper(uv, K, R, t):
            return _pixel_rays_paper(uv, T.CameraTensors(K, dist, R, t, size))

        assert gradcheck(rays, (uv, R, t))
        assert gradcheck(paper, (uv, K, R, t))

    def test_device(self, cameras, device):
        cams = T.cameras_to_tensors(cameras, dtype=F64, device=device)
        uv = torch.as_tensor(_in_image_pixels(np.random.default_rng(23), (15, 5)), device=device)
        o, d = T.rays_world(uv, cams)
        assert o.device.type == d.device.type == device.type
        torch.testing.assert_close(_pixel_rays_paper(uv, cams), d, rtol=0, atol=F64_TOL)
        np.testing.assert_allclose(T.camera_centers(cams).cpu().numpy(),
                                   np.stack([c.center_world for c in cameras]), atol=F64_TOL)


# --- rotations -----------------------------------------------------------------------------------
def _unit_axes(rng, n):
    v = rng.normal(size=(n, 3))
    return v / np.linalg.norm(v, axis=-1, keepdims=True)


class TestEuler:
    def test_matches_numpy(self):
        a = np.random.default_rng(24).uniform(-np.pi, np.pi, (4, 25, 3))
        R = T.euler_xyz_to_matrix(torch.as_tensor(a))
        assert R.shape == (4, 25, 3, 3)
        np.testing.assert_allclose(R.numpy(), rot.euler_xyz_to_matrix(a), rtol=0, atol=F64_TOL)
        R32 = T.euler_xyz_to_matrix(torch.as_tensor(a, dtype=torch.float32))
        np.testing.assert_allclose(R32.double().numpy(), rot.euler_xyz_to_matrix(a), atol=F32_TOL)

    def test_is_rz_ry_rx(self):
        a = torch.as_tensor(np.random.default_rng(25).uniform(-np.pi, np.pi, (30, 3)))
        Rx, Ry, Rz = (T.axis_rotation(k, a[:, i]) for i, k in enumerate("xyz"))
        torch.testing.assert_close(T.euler_xyz_to_matrix(a), Rz @ Ry @ Rx, rtol=0, atol=1e-14)

    def test_bad_input(self):
        with pytest.raises(ShapeError, match="angles"):
            T.euler_xyz_to_matrix(torch.zeros(5, 2))

    def test_gradcheck(self):
        a = torch.tensor([[0.3, -1.2, 2.0], [0.0, 0.0, 0.0]], dtype=F64, requires_grad=True)
        assert gradcheck(T.euler_xyz_to_matrix, (a,))

    def test_device(self, device):
        a = torch.tensor([[0.3, -1.2, 2.0]], dtype=F64, device=device)
        np.testing.assert_allclose(T.euler_xyz_to_matrix(a).cpu().numpy(),
                                   rot.euler_xyz_to_matrix(a.cpu().numpy()), atol=1e-14)


class TestAxisAngle:
    @pytest.mark.parametrize("angle", [0.0, 1e-12, 1e-5, 1e-3, 0.7, 2.0, 2.2, np.pi - 1e-3,
                                       np.pi - 1e-7])
    def test_matches_numpy_and_round_trips(self, angle):
        r = _unit_axes(np.random.default_rng(26), 20) * angle
        R = T.axis_angle_to_matrix(torch.as_tensor(r))
        np.testing.assert_allclose(R.numpy(), rot.rodrigues_to_matrix(r), rtol=0, atol=1e-14)
        back = T.matrix_to_axis_angle(R)
        np.testing.assert_allclose(back.numpy(), rot.matrix_to_rodrigues(R.numpy()), rtol=0,
                                   atol=1e-14)
        np.testing.assert_allclose(back.numpy(), r, rtol=0, atol=1e-14 * max(min(angle, 1), 1e-30))

    def test_at_pi(self):
        r = torch.as_tensor(_unit_axes(np.random.default_rng(27), 10) * np.pi)
        back = T.matrix_to_axis_angle(T.axis_angle_to_matrix(r))
        torch.testing.assert_close(torch.linalg.vector_norm(back, dim=-1),
                                   torch.full((10,), np.pi, dtype=F64), rtol=0, atol=1e-14)
        torch.testing.assert_close(T.axis_angle_to_matrix(back), T.axis_angle_to_matrix(r),
                                   rtol=0, atol=1e-14)

    def test_float32(self):
        r = _unit_axes(np.random.default_rng(28), 200) * np.random.default_rng(29).uniform(
            0, np.pi, (200, 1))
        R32 = T.axis_angle_to_matrix(torch.as_tensor(r, dtype=torch.float32))
        np.testing.assert_allclose(R32.double().numpy(), rot.rodrigues_to_matrix(r), atol=F32_TOL)
        back = T.matrix_to_axis_angle(torch.as_tensor(rot.rodrigues_to_matrix(r),
                                                      dtype=torch.float32))
        np.testing.assert_allclose(back.double().numpy(), r, atol=F32_TOL)

    def test_shape_and_bad_input(self):
        assert T.axis_angle_to_matrix(torch.zeros(2, 3, 3)).shape == (2, 3, 3, 3)
        assert T.matrix_to_axis_angle(torch.eye(3).expand(4, 5, 3, 3)).shape == (4, 5, 3)
        with pytest.raises(ShapeError, match="rvec"):
            T.axis_angle_to_matrix(torch.zeros(4))
        with pytest.raises(ShapeError, match="R"):
            T.matrix_to_axis_angle(torch.zeros(3, 4))

    def test_gradients_at_zero(self):
        """Finite and exact at the identity: dR/dr_k = [e_k]_x, d r / d R = vee of the skew part."""
        r = torch.zeros(3, dtype=F64, requires_grad=True)
        jac = torch.autograd.functional.jacobian(T.axis_angle_to_matrix, r)  # (3, 3, 3)
        expected = torch.stack([T._skew(e) for e in torch.eye(3, dtype=F64)], dim=-1)
        torch.testing.assert_close(jac, expected, rtol=0, atol=1e-15)
        R = torch.eye(3, dtype=F64, requires_grad=True)
        jac_inv = torch.autograd.functional.jacobian(T.matrix_to_axis_angle, R)  # (3, 3, 3)
        assert torch.isfinite(jac_inv).all()
        # composing both is the identity map on r
        torch.testing.assert_close(torch.einsum("kij,ijl->kl", jac_inv, jac),
                                   torch.eye(3, dtype=F64), rtol=0, atol=1e-15)

    def test_gradcheck(self):
        r = torch.tensor([[0.3, -0.5, 0.2], [0.0, 0.0, 0.0], [1e-5, 2e-5, -1e-5],
                          [1.5, 1.0, -1.2]], dtype=F64, requires_grad=True)
        assert gradcheck(T.axis_angle_to_matrix, (r,))
        assert gradcheck(lambda r: T.matrix_to_axis_angle(T.axis_angle_to_matrix(r)), (r,))
        R = T.axis_angle_to_matrix(r.detach()).requires_grad_(True)
        assert gradcheck(T.matrix_to_axis_angle, (R,))

    def test_device(self, device):
        r = torch.tensor([[0.3, -0.5, 0.2], [0.0, 0.0, 0.0], [2.0, 1.0, -1.2]], dtype=F64,
                         device=device)
        R = T.axis_angle_to_matrix(r)
        np.testing.assert_allclose(R.cpu().numpy(), rot.rodrigues_to_matrix(r.cpu().numpy()),
                                   atol=1e-14)
        torch.testing.assert_close(T.matrix_to_axis_angle(R), r, rtol=0, atol=1e-14)


class TestAxisRotation:
    def test_matches_axis_angle(self):
        rng = np.random.default_rng(30)
        axes = torch.as_tensor(_unit_axes(rng, 40))
        angles = torch.as_tensor(rng.uniform(-np.pi, np.pi, 40))
        R = T.axis_rotation(axes, angles)
        assert R.shape == (40, 3, 3)
        torch.testing.assert_close(R, T.axis_angle_to_matrix(axes * angles[:, None]),
                                   rtol=0, atol=1e-14)

    def test_coordinate_axes_match_numpy(self):
        angles = np.linspace(-3.0, 3.0, 7)
        for k in "xyz":
            R = T.axis_rotation(k, torch.as_tensor(angles))
            np.testing.assert_allclose(R.numpy(), rot.axis_rotation(k, angles), atol=1e-15)

    def test_broadcast_shapes(self):
        axes = torch.nn.functional.normalize(torch.randn(5, 1, 3, dtype=F64,
                                                         generator=torch.Generator().manual_seed(0)),
                                             dim=-1)
        assert T.axis_rotation(axes, torch.zeros(5, 7, dtype=F64)).shape == (5, 7, 3, 3)
        assert T.axis_rotation(torch.tensor([0.0, 0, 1]), torch.zeros(2, 4)).shape == (2, 4, 3, 3)

    def test_bad_input(self):
        with pytest.raises(ShapeError, match="axis"):
            T.axis_rotation(torch.zeros(4, 2), torch.zeros(4))
        with pytest.raises(ShapeError, match="angle"):
            T.axis_rotation(torch.zeros(4, 3), np.zeros(4))
        with pytest.raises(ValueError, match="axis must be"):
            T.axis_rotation("w", torch.zeros(4))

    def test_gradcheck(self):
        axes = torch.tensor([[0.0, 0.6, 0.8], [1.0, 0.0, 0.0], [0.48, -0.6, 0.64]], dtype=F64,
                            requires_grad=True)
        angles = torch.tensor([0.0, 1.3, -2.5], dtype=F64, requires_grad=True)
        assert gradcheck(T.axis_rotation, (axes, angles))

    def test_device(self, device):
        axes = torch.tensor([[0.0, 0.6, 0.8]], dtype=F64, device=device)
        angles = torch.tensor([0.9], dtype=F64, device=device)
        torch.testing.assert_close(T.axis_rotation(axes, angles),
                                   T.axis_angle_to_matrix(axes * angles[:, None]),
                                   rtol=0, atol=1e-14)
