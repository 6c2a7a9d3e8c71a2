"""The paper's training objectives assembled from the layers and losses (Secs. 3.2-3.3).

PoseNet (Eq. 6-8): ``w_kp L_kp + w_limit L_limit`` on the landmarks of the predicted pose, put in
the world by the closed-form multi-view alignment (Eqs. 4-5) with every camera of the sample's
frame. DefNet (Eqs. 11-13), PoseNet frozen: ``w_sil L_sil + w_kpg L_kpg + w_arap L_arap`` on the
deformed mesh, the silhouette term over every camera's distance image of the frame. Detections
below the confidence threshold do not count (the layers zero them). Each loss is the batch mean
of the per-sample values the loss functions return; the objective returns the weighted total
and the unweighted terms, so a log and a NaN check can name each one.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

from torch import Tensor

from deepcap.layers.character_model import CharacterModel
from deepcap.layers.tensor_geometry import camera_to_world
from deepcap.losses import arap_loss, keypoint_graph_loss, keypoint_loss, limit_loss
from deepcap.losses.silhouette import boundary_silhouette


@dataclass
class PosePrediction:
    """PoseNet's outputs and what the layers make of them for a batch of B samples."""

    theta: Tensor
    """(B, D) joint angles."""
    alpha: Tensor
    """(B, 3) camera-relative root rotation (Euler angles), or (B, 3, 3) (PoseNet's 6D root)."""
    joint_transforms: Tensor
    """(B, J, 4, 4) camera-root-relative joint transforms."""
    landmarks_cam: Tensor
    """(B, M, 3) camera-root-relative landmarks."""
    R_cam_world: Tensor
    """(B, 3, 3) input cameras' rotations."""
    translation: Tensor
    """(B, 3) global translation from the alignment layer."""
    landmarks: Tensor
    """(B, M, 3) world landmarks."""
    near_singular: Tensor | None = None
    """(B,) bool: the alignment's rays were nearly parallel (Eqs. 4-5 ill-conditioned)."""

    def world_joints(self) -> Tensor:
        """(B, J, 3) world joint positions."""
        return camera_to_world(self.joint_transforms[..., :3, 3], self.R_cam_world,
                               self.translation)


def pose_prediction(model: CharacterModel, theta: Tensor, alpha: Tensor, camera: Tensor,
                    keypoints: Tensor, confidence: Tensor) -> PosePrediction:
    """Kinematics and global alignment of PoseNet's outputs.

    Args:
        theta (B, D), alpha (B, 3): PoseNet's outputs; camera (B,) long input cameras;
        keypoints (B, C, M, 2), confidence (B, C, M): the detections the alignment uses (every
            camera of the frame in training; the input camera alone for a monocular result).
    """
    kin = model.kinematics(theta, alpha)
    Q, aligned = model.alignment(kin.landmarks, camera, keypoints, confidence)
    R = model.cams.R_cam_world[camera]
    return PosePrediction(theta, alpha, kin.joint_transforms, kin.landmarks, R, aligned.t,
                          Q + aligned.t[:, None], aligned.near_singular)


def posenet_objective(model: CharacterModel, pred: PosePrediction, keypoints: Tensor,
                      confidence: Tensor, landmark_weights: Tensor, w_keypoints: float,
                      w_limits: float) -> tuple[Tensor, dict[str, Tensor]]:
    """PoseNet's loss: (total (), {"keypoints": L_kp mean, "limits": L_limit mean})."""
    kp = keypoint_loss(pred.landmarks, model.cams, keypoints, confidence, landmark_weights,
                       model.min_confidence).mean()
    lim = limit_loss(pred.theta, model.character.skeleton.limits).mean()
    return w_keypoints * kp + w_limits * lim, {"keypoints": kp, "limits": lim}


@dataclass
class DeformedPrediction:
    vertices: Tensor
    """(B, N, 3) world vertices of the deformed, posed template."""
    deformed_landmarks: Tensor
    """(B, M, 3) world landmarks of the deformed graph."""


def deformed_prediction(model: CharacterModel, pose: PosePrediction, A: Tensor | None,
                        T: Tensor | None) -> DeformedPrediction:
    """The posed template deformed by DefNet's node rotations A and translations T (B, K, 3)
    (None: the skinned template, PoseNet only)."""
    out = model.assemble(pose.joint_transforms, pose.landmarks_cam, pose.R_cam_world,
                         pose.translation, A, T)
    return DeformedPrediction(out.vertices, out.deformed_landmarks)


def defnet_objective(model: CharacterModel, pred: DeformedPrediction, A: Tensor, T: Tensor,
                     keypoints: Tensor, confidence: Tensor, dt: Tensor, dt_scale: Tensor,
                     dt_offset: Tensor, views: Tensor, w_silhouette: float, w_kpgraph: float,
                     w_arap: float, front_only: bool = False, raster: str = "outline",
                     mark: Callable[[str], None] | None = None, data_to_model: bool = True
                     ) -> tuple[Tensor, dict[str, Tensor]]:
    """DefNet's loss: (total (), {"silhouette", "kpgraph", "arap"} batch means).

    Args:
        dt: (B, C, D, D) distance images; dt_scale, dt_offset: (B, C, 2) image -> DT pixels;
        views: (B, C) bool, the frame has a sample (a DT) of camera c.
        raster: the coverage rasteriser (``deepcap.layers.visibility.coverage_mask``); the
            default ``'outline'`` gives the exact ``'torch'`` mask's boundary set at a third of
            its cost (up to pixel centres within float rounding of the outline).
        mark: called with ``raster_boundary``, ``rho`` and ``losses`` after each part (the
            layer benchmark times them).
    """
    c, cams = model.character, model.cams
    sil = boundary_silhouette(pred.vertices, c.faces, cams, dt, dt_scale, dt_offset, views=views,
                              raster=raster,  # type: ignore[arg-type]
                              front_only=front_only, data_to_model=data_to_model,
                              mark=mark)[0].mean()
    kpg = keypoint_graph_loss(pred.deformed_landmarks, cams, keypoints, confidence,
                              model.min_confidence).mean()
    arap = arap_loss(A, T, c.nodes, c.edges, c.edge_weights).mean()
    total = w_silhouette * sil + w_kpgraph * kpg + w_arap * arap
    if mark:
        mark("losses")
    return total, {"silhouette": sil, "kpgraph": kpg, "arap": arap}
