"""Kinematics layer (Eq. 1) against rig.skeleton's numpy forward kinematics."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from deepcap.character import SkeletonTensors
from deepcap.layers import KinematicsLayer
from rig.errors import ShapeError
from tests.deepcap.synthetic import random_pose

FK_TOL = 1e-10
"""float64 FK vs numpy: the same products in another order (observed ~2e-15 m)."""
DEVICE_TOL = 1e-5
"""float32 on another device vs float64 on the CPU, metres and matrix entries."""


@pytest.fixture(scope="module")
def skeleton(subject_fixture):
    return subject_fixture.sim.skeleton


@pytest.fixture(scope="module")
def layer(skeleton):
    return KinematicsLayer(SkeletonTensors.from_dict(skeleton.to_dict(), dtype=torch.float64))


def _pose(rng, skeleton, batch):
    theta = rng.uniform(-np.pi, np.pi, (batch, skeleton.n_dofs))  # beyond the limits too
    return theta, rng.uniform(-np.pi, np.pi, (batch, 3)), rng.normal(0.0, 1.0, (batch, 3))


def test_matches_rig_forward_kinematics(layer, skeleton):
    theta, alpha, t = _pose(np.random.default_rng(0), skeleton, 16)
    out = layer(torch.tensor(theta), torch.tensor(alpha), torch.tensor(t))
    np.testing.assert_allclose(out.joint_transforms.numpy(),
                               skeleton.forward_kinematics(theta, alpha, t), rtol=0, atol=FK_TOL)
    np.testing.assert_allclose(out.landmarks.numpy(), skeleton.landmarks(theta, alpha, t),
                               rtol=0, atol=FK_TOL)


def test_a_root_matrix_equals_its_euler_angles(layer, skeleton):
    """PoseNet's 6D root arrives as a matrix: the same pose as the angles, against rig's FK."""
    import roma

    theta, alpha, t = _pose(np.random.default_rng(5), skeleton, 8)
    R = roma.euler_to_rotmat("xyz", torch.tensor(alpha))  # extrinsic x, y, z: Rz Ry Rx
    out = layer(torch.tensor(theta), R, torch.tensor(t))
    np.testing.assert_allclose(out.landmarks.numpy(), skeleton.landmarks(theta, alpha, t),
                               rtol=0, atol=1e-9)


def test_root_relative_is_translation_zero(layer, skeleton):
    theta, alpha, _ = _pose(np.random.default_rng(1), skeleton, 4)
    out = layer(torch.tensor(theta), torch.tensor(alpha))
    np.testing.assert_allclose(out.landmarks.numpy(),
                               skeleton.landmarks(theta, alpha, np.zeros((4, 3))), atol=FK_TOL)
    np.testing.assert_array_equal(out.joint_transforms[:, 0, :3, 3].numpy(), 0.0)


def test_identity_at_rest(layer, skeleton):
    T = layer.rest_transforms().numpy()
    np.testing.assert_array_equal(T[:, :3, :3], np.broadcast_to(np.eye(3), (len(T), 3, 3)))
    np.testing.assert_allclose(T[:, :3, 3], skeleton.rest_joint_positions(), atol=1e-15)
    S = layer.skinning_transforms(layer.rest_transforms()[None])[0].numpy()
    np.testing.assert_allclose(S, np.broadcast_to(np.eye(4), S.shape), atol=1e-15)


def test_single_elbow_rotation(layer, skeleton):
    """r_elbow_flex (axis +z) by 90 degrees turns the forearm about the elbow by Rz(90)."""
    theta = np.zeros((1, skeleton.n_dofs))
    theta[0, skeleton.dof_index("r_elbow_flex")] = np.pi / 2
    out = layer(torch.tensor(theta), torch.zeros(1, 3, dtype=torch.float64),
                torch.tensor(skeleton.offsets_m[:1]))
    P = out.joint_transforms[0, :, :3, 3].numpy()
    rest = skeleton.rest_joint_positions()
    e, w = skeleton.joint_index("r_elbow"), skeleton.joint_index("r_wrist")
    Rz = np.array([[0.0, -1.0, 0.0], [1.0, 0.0, 0.0], [0.0, 0.0, 1.0]])
    np.testing.assert_allclose(P[w], rest[e] + Rz @ (rest[w] - rest[e]), atol=1e-15)
    np.testing.assert_allclose(out.joint_transforms[0, w, :3, :3].numpy(), Rz, atol=1e-15)
    others = [j for j in range(skeleton.n_joints)
              if j not in (skeleton.joint_index(n) for n in ("r_wrist", "r_hand"))]
    np.testing.assert_allclose(P[others], rest[others], atol=1e-15)


def test_bad_shapes(layer, skeleton):
    d = skeleton.n_dofs
    f64 = torch.float64
    with pytest.raises(ShapeError, match="theta"):
        layer(torch.zeros(2, d - 1, dtype=f64), torch.zeros(2, 3, dtype=f64))
    with pytest.raises(ShapeError, match="alpha"):
        layer(torch.zeros(2, d, dtype=f64), torch.zeros(3, 3, dtype=f64))
    with pytest.raises(ShapeError, match="t"):
        layer(torch.zeros(2, d, dtype=f64), torch.zeros(2, 3, dtype=f64),
              torch.zeros(2, 2, dtype=f64))
    with pytest.raises(ShapeError, match="float64"):
        layer(torch.zeros(2, d), torch.zeros(2, 3))


def test_gradcheck(layer, skeleton):
    rng = np.random.default_rng(2)
    theta, alpha, t = (torch.tensor(x, requires_grad=True) for x in _pose(rng, skeleton, 2))

    def f(theta, alpha, t):
        out = layer(theta, alpha, t)
        return out.landmarks, out.joint_transforms
    assert torch.autograd.gradcheck(f, (theta, alpha, t), fast_mode=True)


def test_device_agreement(skeleton, device):
    theta = random_pose(np.random.default_rng(3), skeleton.limits_rad, 8)
    alpha = np.random.default_rng(4).uniform(-1, 1, (8, 3))
    sk64 = SkeletonTensors.from_dict(skeleton.to_dict(), dtype=torch.float64)
    sk32 = SkeletonTensors.from_dict(skeleton.to_dict(), dtype=torch.float32, device=device)
    ref = KinematicsLayer(sk64)(torch.tensor(theta), torch.tensor(alpha))
    got = KinematicsLayer(sk32)(torch.tensor(theta, dtype=torch.float32, device=device),
                                torch.tensor(alpha, dtype=torch.float32, device=device))
    assert got.landmarks.device.type == device.type
    np.testing.assert_allclose(got.landmarks.cpu().double().numpy(), ref.landmarks.numpy(),
                               atol=DEVICE_TOL)
    np.testing.assert_allclose(got.joint_transforms.cpu().double().numpy(),
                               ref.joint_transforms.numpy(), atol=DEVICE_TOL)
