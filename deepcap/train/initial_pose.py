"""PoseNet's starting output, from the training set itself.

PoseNet's head starts at zero weights, so before training it outputs its bias. The bias starts
at the training set's own average pose, fitted by the multi-view tracker (no truth is read):

- **Root rotation.** The camera-relative root rotation alpha cannot start at 0: that is the
  subject lying along the camera's viewing axis, and at the paper's learning rate (1e-5) the
  bias would need on the order of 1e5 steps to turn upright. It starts at the chordal mean (the
  rotation nearest to the mean matrix) of ``R_cam_world[c] R_root(f)`` over training samples:
  the subject upright in the camera, facing the average way.
- **Joint angles** start at the rest pose (0) by default. With ``init_pose: fit`` they start
  at the mean over the same frames of the angles fitted to the triangulated landmarks, within
  the joint limits (the tracker's L-BFGS landmark fit, ``MultiViewTracker.fit_landmarks_3d``),
  and the network learns each sample's difference from the subject's average pose. In a short
  CPU run that gave better articulation but worse keypoints and root placement on the held-out
  camera (docs/training.md), so it is not the default.

Per frame, the world root rotation ``R_root`` comes from the tracker's closed-form start
(triangulated torso landmarks, Kabsch-aligned rest torso), refined by the landmark fit with the
angles when those are wanted. Where no frame is seen by two training cameras (the one-camera
training of the paper's Table 3), nothing can be triangulated and ``R_root`` is the identity:
the template's own orientation, upright on the calibrated floor and facing as in the T-pose
photos it was built from. The paper does not describe its initialisation.
"""

from __future__ import annotations

import numpy as np
import roma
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
    return initial_pose_bias(model, reader, samples, max_frames, fit_iterations=0)[1]


def initial_pose_bias(model: CharacterModel, reader: DatasetReader, samples: np.ndarray,
                      max_frames: int = 16, fit_iterations: int = 200,
                      cameras: np.ndarray | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """(theta (D,), alpha (3,)): the mean joint angles and the mean camera-relative root
    rotation (Euler angles) over up to ``max_frames`` training frames (module docstring).
    ``fit_iterations = 0`` skips the landmark fit: theta is then the rest pose (0). ``cameras``
    (C,) bool: only those cameras' keypoints are evidence (None: all)."""
    tracker = MultiViewTracker(model.character, model.cams, TrackConfig(
        min_confidence=model.min_confidence))
    frames_of = reader.index[samples, 0]
    frames = np.unique(frames_of)
    pick = frames[np.linspace(0, len(frames) - 1, min(max_frames, len(frames))).round()
                  .astype(int)]
    row_of = {int(f): i for i, f in enumerate(reader.frames)}
    Rs, thetas = [], []
    views = reader.table[[row_of[int(f)] for f in pick]] >= 0  # (F, C)
    if cameras is not None:
        views &= np.asarray(cameras, bool)
    if not (views.sum(1) >= 2).any():  # one camera: nothing to triangulate (module docstring)
        R_root = torch.eye(3, dtype=model.cams.R_cam_world.dtype,
                           device=model.cams.R_cam_world.device)
        Rs = [model.cams.R_cam_world[int(c)] @ R_root for c in np.unique(reader.index[samples, 1])]
        pick = pick[:0]
    for f in pick:
        obs = observation(reader, row_of[int(f)], cameras)
        try:
            pose = tracker.initial_pose(obs)
        except StudioError:
            continue  # a frame with too few views: the others decide
        if fit_iterations:
            pose = tracker.fit_landmarks_3d(pose, obs, fit_iterations)
            if not (torch.isfinite(pose.theta).all() and torch.isfinite(pose.alpha).all()):
                continue
            thetas.append(pose.theta)
        R_root = euler_xyz_to_matrix(pose.alpha)
        cams = reader.index[samples[frames_of == f], 1]
        for c in cams:
            Rs.append(model.cams.R_cam_world[int(c)] @ R_root)
    if not Rs:
        raise ConfigError(f"{reader.path}: no training frame has 3 or more torso landmarks "
                          f"seen confidently in 2 or more cameras; check the keypoints")
    R = roma.special_procrustes(torch.stack(Rs).double().mean(0))  # the chordal mean
    dtype = model.cams.R_cam_world.dtype
    D = model.character.n_dofs
    theta = (torch.stack(thetas).double().mean(0) if thetas
             else torch.zeros(D, dtype=torch.float64))
    limits = model.character.skeleton.limits.double().to(theta.device)  # (D, 2)
    theta = torch.maximum(torch.minimum(theta, limits[:, 1]), limits[:, 0])
    return theta.to(dtype), matrix_to_euler_xyz(R).to(dtype)
