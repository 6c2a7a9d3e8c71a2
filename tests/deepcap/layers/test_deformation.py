"""Deformation layer (Eqs. 9-10, 12) against per-vertex loops and rig.sim's numpy DQS."""

from __future__ import annotations

import numpy as np
import pytest
import torch
import trimesh

from deepcap.character import Character
from deepcap.layers import DeformationLayer, KinematicsLayer, dual_quaternion_blend
from deepcap.layers.deformation import (
    blend_dual_quaternions,
    embedded_deformation,
    matrix_to_quaternion,
    quaternion_to_matrix,
    rigid_to_dual_quaternion,
)
from rig.errors import ShapeError
from rig.geometry.rotations import euler_xyz_to_matrix, rodrigues_to_matrix
from rig.sim.subject import skinning
from tests.deepcap.synthetic import cylinder_arrays, random_pose

LOOP_TOL = 1e-12
"""float64 vectorised vs loop: the same sums in another order (metres, ~1e-15 observed)."""
DQS_TOL = 1e-12
"""float64 DQS vs rig.sim's numpy DQS (different quaternion code paths)."""
DEVICE_TOL = 2e-5
"""float32 on another device vs float64 on the CPU (metres, coordinates ~1 m)."""


@pytest.fixture(scope="module")
def cylinder():
    return Character.from_arrays(**cylinder_arrays(), dtype=torch.float64)


def _random_deformation(rng, B, K, scale=0.2):
    return (torch.tensor(rng.normal(0, scale, (B, K, 3))),
            torch.tensor(rng.normal(0, 0.05, (B, K, 3))))


def _loop_eq9(c: Character, A: np.ndarray, T: np.ndarray) -> np.ndarray:
    """Eq. 9 one vertex and one node at a time (A, T: (K, 3))."""
    V, G = c.vertices.numpy(), c.nodes.numpy()
    idx, w = c.vertex_node_indices.numpy(), c.vertex_node_weights.numpy()
    out = np.zeros_like(V)
    for i in range(len(V)):
        for j in range(idx.shape[1]):
            k = idx[i, j]
            if k < 0:
                continue
            out[i] += w[i, j] * (euler_xyz_to_matrix(A[k]) @ (V[i] - G[k]) + G[k] + T[k])
    return out


def test_eq9_matches_loop(character64):
    c = character64
    A, T = _random_deformation(np.random.default_rng(0), 2, c.n_nodes)
    layer = DeformationLayer(c)
    eye = torch.eye(4, dtype=torch.float64).expand(2, c.n_joints, 4, 4)
    out = layer(eye, A, T)
    for b in range(2):
        np.testing.assert_allclose(out.deformed_rest[b].numpy(),
                                   _loop_eq9(c, A[b].numpy(), T[b].numpy()), atol=LOOP_TOL)
    # identity skinning: V_c' = Y
    np.testing.assert_allclose(out.vertices.numpy(), out.deformed_rest.numpy(), atol=LOOP_TOL)
    literal = embedded_deformation(c.vertices, c.nodes, c.vertex_node_indices,
                                   c.vertex_node_weights, A, T)
    np.testing.assert_allclose(literal.numpy(), out.deformed_rest.numpy(), atol=LOOP_TOL)


def test_identity_at_zero(character64):
    c = character64
    out = DeformationLayer(c)(torch.eye(4, dtype=torch.float64).expand(1, c.n_joints, 4, 4))
    np.testing.assert_allclose(out.deformed_rest[0].numpy(), c.vertices.numpy(), atol=1e-15)
    np.testing.assert_allclose(out.vertices[0].numpy(), c.vertices.numpy(), atol=1e-15)
    np.testing.assert_allclose(out.landmarks[0].numpy(), c.rest_landmarks().numpy(), atol=1e-15)


def test_rigid_motion_of_all_nodes_moves_the_mesh_rigidly(character64):
    c = character64
    a = np.array([0.3, -0.7, 1.9])
    R, t0 = euler_xyz_to_matrix(a), np.array([0.2, -0.1, 0.4])
    G = c.nodes.numpy()
    A = torch.tensor(np.broadcast_to(a, G.shape)[None].copy())
    T = torch.tensor((t0 - G + G @ R.T)[None])  # node k: R (V - G_k) + G_k + T_k = R V + t0
    eye = torch.eye(4, dtype=torch.float64).expand(1, c.n_joints, 4, 4)
    out = DeformationLayer(c)(eye, A, T)
    np.testing.assert_allclose(out.deformed_rest[0].numpy(), c.vertices.numpy() @ R.T + t0,
                               atol=LOOP_TOL)
    np.testing.assert_allclose(out.landmarks[0].numpy(), c.rest_landmarks().numpy() @ R.T + t0,
                               atol=LOOP_TOL)


def _posed(character, rng, B):
    kin = KinematicsLayer(character.skeleton)
    theta = torch.tensor(random_pose(rng, character.skeleton.limits.numpy(), B, fraction=1.0))
    alpha = torch.tensor(rng.uniform(-np.pi, np.pi, (B, 3)))
    return kin.skinning_transforms(kin(theta, alpha).joint_transforms)


def _rig_dqs_rigid(points, weights, S):
    """(R, t) of rig.sim's numpy DQS at ``points`` (P, 3): applied to p, p + e_x, e_y, e_z."""
    P = len(points)
    probe = np.concatenate([points] + [points + e for e in np.eye(3)])
    out = skinning.dqs(probe, np.tile(weights, (4, 1)), S)  # (B, 4P, 3)
    p = out[:, :P]
    R = np.stack([out[:, (a + 1) * P:(a + 2) * P] - p for a in range(3)], axis=-1)
    return R, p - np.einsum("bpij,pj->bpi", R, points)


def test_node_transforms_match_rig_dqs(character64):
    c = character64
    S = _posed(c, np.random.default_rng(1), 3)
    R, t = DeformationLayer(c).node_transforms(S)
    R_ref, t_ref = _rig_dqs_rigid(c.nodes.numpy(), c.node_skin_weights.numpy(), S.numpy())
    np.testing.assert_allclose(R.numpy(), R_ref, atol=DQS_TOL)
    np.testing.assert_allclose(t.numpy(), t_ref, atol=DQS_TOL)


def test_vertex_dqs_matches_rig_dqs(character64):
    """dual_quaternion_blend with vertex skin weights is classic DQS (rig.sim.subject.skinning)."""
    c = character64
    S = _posed(c, np.random.default_rng(2), 2)
    R, t = dual_quaternion_blend(S, c.vertex_skin_weights)
    got = torch.einsum("bnij,nj->bni", R, c.vertices) + t
    want = skinning.dqs(c.vertices.numpy(), c.vertex_skin_weights.numpy(), S.numpy())
    np.testing.assert_allclose(got.numpy(), want, atol=DQS_TOL)


def _loop_dqs(S: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """One point's DQS written out (S: (J, 4, 4), w: (J,)), quaternions by hand."""
    def quat(R):
        ang = np.arccos(np.clip((np.trace(R) - 1) / 2, -1, 1))
        if ang < 1e-9:
            return np.array([1.0, 0, 0, 0])
        if np.pi - ang < 1e-6:  # 180 degrees: axis from R + I
            axis = (R + np.eye(3))[:, np.argmax(np.diag(R))]
            return np.concatenate([[0.0], axis / np.linalg.norm(axis)])
        axis = np.array([R[2, 1] - R[1, 2], R[0, 2] - R[2, 0], R[1, 0] - R[0, 1]])
        return np.concatenate([[np.cos(ang / 2)], np.sin(ang / 2) * axis / np.linalg.norm(axis)])

    def mul(a, b):
        w1, v1, w2, v2 = a[0], a[1:], b[0], b[1:]
        return np.concatenate([[w1 * w2 - v1 @ v2], w1 * v2 + w2 * v1 + np.cross(v1, v2)])

    qs = [quat(S[j, :3, :3]) for j in range(len(w))]
    ds = [0.5 * mul(np.concatenate([[0.0], S[j, :3, 3]]), qs[j]) for j in range(len(w))]
    ref = qs[int(np.argmax(w))]
    br, bd = np.zeros(4), np.zeros(4)
    for j in range(len(w)):
        s = -1.0 if qs[j] @ ref < 0 else 1.0
        br += w[j] * s * qs[j]
        bd += w[j] * s * ds[j]
    n = np.linalg.norm(br)
    r, d = br / n, bd / n
    conj = r * np.array([1, -1, -1, -1])
    t = 2 * mul(d, conj)[1:]
    wq, x, y, z = r
    R = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - wq * z), 2 * (x * z + wq * y)],
                  [2 * (x * y + wq * z), 1 - 2 * (x * x + z * z), 2 * (y * z - wq * x)],
                  [2 * (x * z - wq * y), 2 * (y * z + wq * x), 1 - 2 * (x * x + y * y)]])
    return R, t


def test_dqs_matches_loop():
    rng = np.random.default_rng(3)
    J, P = 5, 7
    S = np.tile(np.eye(4), (1, J, 1, 1))
    for j in range(J):
        S[0, j, :3, :3] = rodrigues_to_matrix(rng.normal(0, 1.5, 3))
        S[0, j, :3, 3] = rng.normal(0, 1, 3)
    W = rng.random((P, J)) * (rng.random((P, J)) < 0.6) + np.eye(P, J)
    R, t = dual_quaternion_blend(torch.tensor(S), torch.tensor(W))
    for p in range(P):
        R_ref, t_ref = _loop_dqs(S[0], W[p])
        np.testing.assert_allclose(R[0, p].numpy(), R_ref, atol=1e-12)
        np.testing.assert_allclose(t[0, p].numpy(), t_ref, atol=1e-12)


def test_antipodal_quaternions_blend_alike():
    rng = np.random.default_rng(4)
    J, P = 4, 6
    S = np.tile(np.eye(4), (2, J, 1, 1))
    for b in range(2):
        for j in range(J):
            S[b, j, :3, :3] = rodrigues_to_matrix(rng.normal(0, 1.5, 3))
            S[b, j, :3, 3] = rng.normal(0, 1, 3)
    dq = rigid_to_dual_quaternion(torch.tensor(S))
    flip = torch.tensor(np.where(rng.random((2, J, 1)) < 0.5, -1.0, 1.0))
    W = torch.tensor(rng.random((P, J)))
    R1, t1 = blend_dual_quaternions(dq, W)
    R2, t2 = blend_dual_quaternions(dq * flip, W)
    np.testing.assert_allclose(R2.numpy(), R1.numpy(), atol=1e-14)
    np.testing.assert_allclose(t2.numpy(), t1.numpy(), atol=1e-14)


def test_blend_across_180_degrees_takes_the_short_way():
    """Rotations of 170 and 190 degrees about z, half and half: 180 degrees, not 0."""
    S = np.tile(np.eye(4), (1, 2, 1, 1))
    for j, deg in enumerate((170.0, 190.0)):
        S[0, j, :3, :3] = rodrigues_to_matrix(np.radians(deg) * np.array([0.0, 0.0, 1.0]))
    R, _ = dual_quaternion_blend(torch.tensor(S), torch.tensor([[0.5, 0.5]], dtype=torch.float64))
    np.testing.assert_allclose(R[0, 0].numpy(), np.diag([-1.0, -1.0, 1.0]), atol=1e-12)


def test_equals_lbs_for_pure_translations(character64):
    c = character64
    rng = np.random.default_rng(5)
    S = np.tile(np.eye(4), (2, c.n_joints, 1, 1))
    S[..., :3, 3] = rng.normal(0, 0.3, (2, c.n_joints, 3))
    R, t = dual_quaternion_blend(torch.tensor(S), c.vertex_skin_weights)
    got = torch.einsum("bnij,nj->bni", R, c.vertices) + t
    want = skinning.lbs(c.vertices.numpy(), c.vertex_skin_weights.numpy(), S)
    np.testing.assert_allclose(got.numpy(), want, atol=LOOP_TOL)


def test_eq10_matches_loop(character64):
    c = character64
    rng = np.random.default_rng(6)
    S = _posed(c, rng, 2)
    A, T = _random_deformation(rng, 2, c.n_nodes, 0.1)
    out = DeformationLayer(c)(S, A, T)
    idx, w = c.vertex_node_indices.numpy(), c.vertex_node_weights.numpy()
    R, t = out.node_rotations.numpy(), out.node_translations.numpy()
    for b in range(2):
        Y = out.deformed_rest[b].numpy()
        want = np.zeros_like(Y)
        for i in range(len(Y)):
            for j in range(idx.shape[1]):
                k = idx[i, j]
                if k >= 0:
                    want[i] += w[i, j] * (R[b, k] @ Y[i] + t[b, k])
        np.testing.assert_allclose(out.vertices[b].numpy(), want, atol=LOOP_TOL)
        # landmarks: their node only, weight 1 (Eq. 12)
        L = c.rest_landmarks().numpy()
        for m, k in enumerate(c.landmark_node.tolist()):
            G = c.nodes[k].numpy()
            y = euler_xyz_to_matrix(A[b, k].numpy()) @ (L[m] - G) + G + T[b, k].numpy()
            np.testing.assert_allclose(out.landmarks[b, m].numpy(), R[b, k] @ y + t[b, k],
                                       atol=LOOP_TOL)


def _twist(cylinder, angle_rad):
    kin = KinematicsLayer(cylinder.skeleton)
    theta = torch.tensor([[angle_rad, 0.0]], dtype=torch.float64)
    S = kin.skinning_transforms(kin(theta, torch.zeros(1, 3, dtype=torch.float64))
                                .joint_transforms)
    return DeformationLayer(cylinder)(S)


def test_twist_does_not_collapse(cylinder):
    """170 degrees of twist. The DQS node transforms are exact rotations (the middle nodes turn by
    85 degrees, radius kept); the mesh keeps over 80 % of the middle ring's radius and over 90 %
    of its volume - the rest is Eq. 10's linear blend of neighbouring node rotations, 42.5
    degrees apart on this coarse 11-ring graph. Linear blending of the joint transforms (LBS)
    keeps cos(85 deg) = 9 % of the radius."""
    out = _twist(cylinder, np.radians(170.0))
    G = cylinder.nodes.numpy()
    mid_nodes = np.abs(G[:, 2] - 0.5) < 1e-9
    Rz85 = rodrigues_to_matrix(np.radians(85.0) * np.array([0.0, 0.0, 1.0]))
    np.testing.assert_allclose(out.node_rotations[0, mid_nodes].numpy(),
                               np.broadcast_to(Rz85, (mid_nodes.sum(), 3, 3)), atol=1e-12)
    V = out.vertices[0].numpy()
    middle = np.abs(cylinder.vertices[:, 2].numpy() - 0.5) < 1e-9
    assert np.linalg.norm(V[middle, :2], axis=1).min() > 0.8 * 0.1
    rest = trimesh.Trimesh(cylinder.vertices.numpy(), cylinder.faces.numpy(), process=False)
    posed = trimesh.Trimesh(V, cylinder.faces.numpy(), process=False)
    assert posed.volume > 0.9 * rest.volume
    kin = KinematicsLayer(cylinder.skeleton)
    T = kin(torch.tensor([[np.radians(170.0), 0.0]], dtype=torch.float64),
            torch.zeros(1, 3, dtype=torch.float64)).joint_transforms
    lbs = skinning.lbs(cylinder.vertices.numpy(), cylinder.vertex_skin_weights.numpy(),
                       kin.skinning_transforms(T).numpy())
    assert np.linalg.norm(lbs[0, middle, :2], axis=1).max() < 0.2 * 0.1


def test_quaternion_round_trip_near_180_degrees():
    rng = np.random.default_rng(7)
    axes = rng.normal(size=(64, 3))
    axes /= np.linalg.norm(axes, axis=1, keepdims=True)
    angles = np.concatenate([rng.uniform(0, np.pi, 32), np.pi - 10.0 ** -rng.uniform(3, 9, 32)])
    R = np.stack([rodrigues_to_matrix(a * x) for a, x in zip(angles, axes, strict=True)])
    q = matrix_to_quaternion(torch.tensor(R))
    np.testing.assert_allclose(quaternion_to_matrix(q).numpy(), R, atol=1e-14)


def test_gradcheck_through_pose_and_graph(cylinder):
    rng = np.random.default_rng(8)
    kin = KinematicsLayer(cylinder.skeleton)
    layer = DeformationLayer(cylinder)
    theta = torch.tensor(rng.uniform(-1, 1, (1, 2)), requires_grad=True)
    alpha = torch.tensor(rng.uniform(-1, 1, (1, 3)), requires_grad=True)
    A, T = (x.requires_grad_() for x in _random_deformation(rng, 1, cylinder.n_nodes))

    def f(theta, alpha, A, T):
        S = kin.skinning_transforms(kin(theta, alpha).joint_transforms)
        out = layer(S, A, T)
        return out.vertices, out.landmarks
    assert torch.autograd.gradcheck(f, (theta, alpha, A, T), fast_mode=True)


def test_bad_shapes(cylinder):
    layer = DeformationLayer(cylinder)
    S = torch.eye(4, dtype=torch.float64).expand(2, 2, 4, 4)
    A = torch.zeros(2, cylinder.n_nodes, 3, dtype=torch.float64)
    with pytest.raises(ShapeError, match="skinning_transforms"):
        layer(S[:, :1])
    with pytest.raises(ShapeError, match="A and T"):
        layer(S, A)
    with pytest.raises(ShapeError, match="A"):
        layer(S, A[:, 1:], A[:, 1:])
    with pytest.raises(ShapeError, match="T"):
        layer(S, A, A[:1])
    with pytest.raises(ShapeError, match="weights"):
        dual_quaternion_blend(S, torch.ones(5, 3, dtype=torch.float64))


def test_device_agreement(character64, device):
    c64 = character64
    rng = np.random.default_rng(9)
    S = _posed(c64, rng, 3)
    A, T = _random_deformation(rng, 3, c64.n_nodes, 0.1)
    ref = DeformationLayer(c64)(S, A, T)
    c32 = c64.to(device=device, dtype=torch.float32)
    got = DeformationLayer(c32)(*(x.to(device=device, dtype=torch.float32) for x in (S, A, T)))
    np.testing.assert_allclose(got.vertices.cpu().double().numpy(), ref.vertices.numpy(),
                               atol=DEVICE_TOL)
    np.testing.assert_allclose(got.landmarks.cpu().double().numpy(), ref.landmarks.numpy(),
                               atol=DEVICE_TOL)


def test_vertex_subset_equals_the_full_rows(character64):
    """``vertex_index`` (the trackers' boundary subsets) gives exactly those rows of the full
    result, with the same gradient."""
    c = character64
    rng = np.random.default_rng(8)
    S = _posed(c, rng, 2)
    A, T = _random_deformation(rng, 2, c.n_nodes, 0.1)
    layer = DeformationLayer(c)
    idx = torch.tensor(np.sort(rng.choice(c.n_vertices, 37, replace=False)))
    full = layer(S, A, T)
    sub = layer(S, A, T, vertex_index=idx)
    assert sub.vertices.shape == (2, 37, 3)
    np.testing.assert_allclose(sub.vertices.numpy(), full.vertices[:, idx].numpy(), atol=1e-14)
    np.testing.assert_allclose(sub.deformed_rest.numpy(), full.deformed_rest[:, idx].numpy(),
                               atol=1e-14)
    np.testing.assert_allclose(sub.landmarks.numpy(), full.landmarks.numpy(), atol=1e-14)
    A1 = A.clone().requires_grad_(True)
    layer(S, A1, T, vertex_index=idx).vertices.sum().backward()
    A2 = A.clone().requires_grad_(True)
    layer(S, A2, T).vertices[:, idx].sum().backward()
    np.testing.assert_allclose(A1.grad.numpy(), A2.grad.numpy(), atol=1e-12)
