"""PoseNet's starting root rotation, from the training set itself.

PoseNet's head starts at zero weights, so before training it outputs its bias. Joint angles
start at the rest pose (0). The camera-relative root rotation alpha cannot start at 0: that is
the subject lying along the camera's viewing axis, and at the paper's learning rate (1e-5) the
bias would need on the order of 1e5 steps to turn upright. It starts instead at the chordal mean
(the rotation nearest to the mean matrix) of ``R_cam_world[c] R_root(f)`` over training samples,
with the world root rotation ``R_root`` of a frame from the multi-view tracker's closed-form
start (triangulated torso landmarks, Kabsch-aligned rest torso): the subject upright in the
camera, facing the average way. No truth is read.
"""

from __future__ import annotations

import numpy as np
import torch

from deepcap.data.loader import DatasetReader
from deepcap.layers.character_model import CharacterModel
from deepcap.track.mvbl import MultiViewTracker, TrackConfig
from deepcap.track.run import observation
from rig.errors import ConfigError, StudioError
from rig.geometry.torch_ops import euler_xyz_to_matrix, matrix_to_euler_xyz


def initial_root_rotation(model: CharacterModel, reader: DatasetReader, samples: np.ndarray,
                          max_frames: int = 16) -> torch.Tensor:
    """alpha (3,) Euler angles of the mean camera-relative root rotation (module docstring)."""
    tracker = MultiViewTracker(model.character, model.cams, TrackConfig(
        min_confidence=model.min_confidence))
    frames_of = reader.index[samples, 0]
    frames = np.unique(frames_of)
    pick = frames[np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).round()
                  .astype(int)]
    row_of = {int(f): i for i, f in enumerate(reader.frames)}
    Rs = []
    for f in pick:
        try:
            pose = tracker.initial_pose(observation(reader, row_of[int(f)]))
        except StudioError:
            continue  # a frame with too few views: the others decide
        R_root = euler_xyz_to_matrix(pose.alpha)
        cams = reader.index[samples[frames_of == f], 1]
        for c in cams:
            Rs.append(model.cams.R_cam_world[int(c)] @ R_root)
    if not Rs:
        raise ConfigError(f"{reader.path}: no training frame has 3 or more torso landmarks "
                          f"seen confidently in 2 or more cameras; check the keypoints")
    M = torch.stack(Rs).double().mean(0)
    U, _, Vt = torch.linalg.svd(M)
    d = torch.sign(torch.det(U @ Vt))
    R = U @ torch.diag(torch.stack([torch.ones_like(d), torch.ones_like(d), d])) @ Vt
    return matrix_to_euler_xyz(R).to(model.cams.R_cam_world.dtype)
