"""PoseNet's starting output from the training set (deepcap/train/initial_pose.py) against the
simulator's true poses of the same frames (read here only to score)."""

from __future__ import annotations

import numpy as np
import torch

from deepcap.character import load_character
from deepcap.data.loader import DatasetReader
from deepcap.layers.character_model import CharacterModel
from deepcap.track.run import cameras_from_dataset
from deepcap.train.initial_pose import initial_pose_bias
from rig.geometry.torch_ops import euler_xyz_to_matrix


def test_the_start_is_the_data_average_pose(train_dataset, truth_motion):
    reader = DatasetReader(train_dataset)
    character = load_character(train_dataset / "subject", dtype=torch.float64)
    model = CharacterModel(character, cameras_from_dataset(reader, torch.float64, "cpu"), 0.4)
    samples = np.arange(len(reader.index))
    theta, alpha = initial_pose_bias(model, reader, samples)
    rest_theta, rest_alpha = initial_pose_bias(model, reader, samples, fit_iterations=0)
    with np.load(truth_motion) as z:
        rows = [list(z["frames"]).index(int(f)) for f in np.unique(reader.index[:, 0])]
        true_theta = z["theta"][rows].mean(0)
        R_root = euler_xyz_to_matrix(torch.as_tensor(z["root_rotation"][rows]))  # (F, 3, 3)
    assert not rest_theta.any()  # the rest pose
    lim = character.skeleton.limits
    assert ((theta >= lim[:, 0]) & (theta <= lim[:, 1])).all()
    # the fitted mean is nearer the true mean articulation than the rest pose is
    err_fit = float(np.abs(theta.numpy() - true_theta).mean())
    err_rest = float(np.abs(true_theta).mean())
    assert err_fit < 0.5 * err_rest, (err_fit, err_rest)
    # the root: the chordal mean of the true camera-relative rotations over the samples
    frame_row = {int(f): i for i, f in enumerate(np.unique(reader.index[:, 0]))}
    Rs = torch.stack([model.cams.R_cam_world[int(c)].double() @ R_root[frame_row[int(f)]]
                      for f, c in reader.index[:, :2]])
    U, _, Vt = torch.linalg.svd(Rs.mean(0))
    R_true = U @ torch.diag(torch.tensor([1.0, 1.0, float(torch.det(U @ Vt))], dtype=U.dtype)) @ Vt
    for a in (alpha, rest_alpha):
        R = euler_xyz_to_matrix(a.double())
        angle = torch.arccos(((R.T @ R_true).trace() - 1).clamp(-2, 2) / 2)
        assert float(angle) < np.radians(10), np.degrees(float(angle))
