"""The multi-view baseline against known poses: its closed-form pieces against independent
implementations, and tracking against the truth of synthetic evidence (tests/deepcap/track/
observe.py, made by the numpy reference code)."""

from __future__ import annotations

import numpy as np
import pytest
import roma
import torch

from deepcap.evaluate.metrics import pose_metrics
from deepcap.track.mvbl import (
    FrameObservation,
    MultiViewTracker,
    TrackConfig,
    matrix_to_euler_xyz,
    triangulate_landmarks,
)
from rig.errors import ConfigError, ShapeError
from rig.geometry.projection import project
from rig.geometry.rotations import euler_xyz_to_matrix
from rig.geometry.triangulation import triangulate
from tests.deepcap.synthetic import random_pose
from tests.deepcap.track.observe import observe

GLE_TOLERANCE_MM = 2.0
"""Root error allowed with exact keypoints (the root is fixed by the hips and the torso in 14
views; what is left is Adam's stopping point)."""
MPJPE_TOLERANCE_MM = 2.0
"""Procrustes-aligned joint error allowed with exact keypoints: the landmarks fix every joint
that carries one; joints without one (e.g. the toes' tips) follow their neighbours."""


def test_triangulation_matches_the_numpy_reference(rig14, cams64):
    rng = np.random.default_rng(0)
    X = rng.uniform([-0.5, -0.5, 0.2], [0.5, 0.5, 1.8], (21, 3))
    uv = np.stack([project(X, cam) for cam in rig14.cameras])  # (C, M, 2)
    conf = rng.uniform(0.5, 1.0, uv.shape[:2])
    conf[:12, 3] = 0.1  # only two confident views of landmark 3
    conf[:, 5] = 0.0  # landmark 5 is never seen
    got, n = triangulate_landmarks(torch.from_numpy(uv), torch.from_numpy(conf), cams64)
    w = np.where(conf >= 0.4, conf, 0.0)
    ref = triangulate(np.where(w[..., None] > 0, uv, np.nan), list(rig14.cameras), w)
    ok = np.isfinite(ref).all(-1)
    assert not ok[5] and torch.isnan(got[5]).all() and int(n[3]) == 2
    assert np.abs(got.numpy()[ok] - ref[ok]).max() < 1e-9
    assert np.abs(got.numpy()[ok] - X[ok]).max() < 1e-9  # exact rays meet at the point


def test_triangulation_checks_shapes(cams64):
    with pytest.raises(ShapeError):
        triangulate_landmarks(torch.zeros(3, 21, 2, dtype=torch.float64),
                              torch.ones(3, 21, dtype=torch.float64), cams64)


def test_kabsch_and_euler_recover_a_rigid_motion():
    """The closed-form start: roma's Kabsch (tests/rig/geometry/test_alignment.py checks it
    against the numpy home) and the paper's Euler angles of its rotation."""
    rng = np.random.default_rng(1)
    angles = np.array([0.3, -1.1, 2.5])
    R = euler_xyz_to_matrix(angles)
    src = rng.normal(size=(8, 3))
    dst = src @ R.T + np.array([0.1, -2.0, 0.7])
    R_est, t_est = roma.rigid_points_registration(torch.from_numpy(src), torch.from_numpy(dst))
    assert np.abs(R_est.numpy() - R).max() < 1e-12
    assert np.abs(t_est.numpy() - [0.1, -2.0, 0.7]).max() < 1e-12
    assert np.abs(matrix_to_euler_xyz(torch.from_numpy(R)).numpy() - angles).max() < 1e-12


def _truth_sequence(subject_fixture, n_frames: int, seed: int = 2):
    """A short smooth motion: a random pose inside the limits moving to another one."""
    sim = subject_fixture.sim
    rng = np.random.default_rng(seed)
    lim = np.array([[d.min_rad, d.max_rad] for d in sim.skeleton.dofs])
    a, b = random_pose(rng, lim, 2, fraction=0.3)
    root = sim.skeleton.rest_root_translation_m
    for f in range(n_frames):
        s = f / max(n_frames - 1, 1) * 0.15
        yield ((1 - s) * a + s * b, np.array([0.0, 0.0, 0.4 + 0.05 * f]),
               root + np.array([0.1 + 0.01 * f, -0.2, 0.0]))


@pytest.mark.parametrize("silhouettes", [False, True])
def test_tracks_known_poses(subject_fixture, character64, rig14, cams64, silhouettes):
    cfg = TrackConfig(first_iterations=100, iterations=30, init_3d_iterations=300,
                      silhouette=silhouettes)
    tracker = MultiViewTracker(character64, cams64, cfg)
    truth, observations = [], []
    for f, (theta, alpha, t) in enumerate(_truth_sequence(subject_fixture, 3)):
        obs, gt = observe(subject_fixture.sim, rig14, theta, alpha, t, frame=f,
                          silhouettes=silhouettes)
        observations.append(obs)
        truth.append(gt)
    poses = list(tracker.track(observations))
    assert [p.frame for p in poses] == [0, 1, 2]
    with torch.no_grad():
        out = tracker.model.pose_world(torch.stack([p.theta for p in poses]),
                                       torch.stack([p.alpha for p in poses]),
                                       torch.stack([p.t for p in poses]))
    joints = (out.joint_transforms[..., :3, 3] + torch.stack([p.t for p in poses])[:, None])
    m = pose_metrics(joints.numpy(), np.stack([g["joints"] for g in truth]),
                     character64.skeleton.joint_names)
    assert m["GLE_mm"] < GLE_TOLERANCE_MM, m
    assert m["MPJPE_mm"] < MPJPE_TOLERANCE_MM, m
    assert all(p.stats["keypoint_rms_px"] < 2.0 for p in poses)
    if silhouettes:
        assert all(p.stats["silhouette_rms_dt_px"] < 2.0 for p in poses)


def test_deformation_stage_keeps_the_pose_and_moves_the_graph(subject_fixture, character64,
                                                              rig14, cams64):
    theta, alpha, t = next(_truth_sequence(subject_fixture, 1))
    obs, _ = observe(subject_fixture.sim, rig14, theta, alpha, t)
    tracker = MultiViewTracker(character64, cams64, TrackConfig(
        first_iterations=50, init_3d_iterations=300, deform=True, deform_iterations=20))
    pose = tracker.track_frame(obs)
    assert pose.A is not None and pose.A.shape == (character64.n_nodes, 3)
    assert float(pose.T.abs().max()) > 0  # the silhouettes moved the nodes
    assert float(pose.T.abs().max()) < 0.05  # ... by a few cm at most: ARAP holds them


def test_no_confident_view_is_a_clear_error(character64, cams64):
    C, M = len(cams64), character64.n_landmarks
    obs = FrameObservation(7, torch.zeros(C, M, 2, dtype=torch.float64),
                           torch.zeros(C, M, dtype=torch.float64))
    with pytest.raises(ConfigError, match="frame 7"):
        MultiViewTracker(character64, cams64).track_frame(obs)


def test_closed_templates_are_recognised():
    from deepcap.track.mvbl import is_closed
    from tests.deepcap.synthetic import cylinder_arrays

    faces = torch.as_tensor(cylinder_arrays()["faces"])
    assert is_closed(faces)
    assert not is_closed(faces[1:])  # a hole
