"""The whole differentiable character: network outputs -> world landmarks, t, mesh, graph landmarks.

DeepCap path (:meth:`CharacterModel.forward`, paper Secs. 3.2-3.3)::

    theta, alpha  --kinematics (Eq. 1)-->  P_c' (B, M, 3), T_j (B, J, 4, 4)   camera-root-relative
    P_c', c', p, sigma  --global alignment (Eqs. 2-5)-->  t (B, 3),  P = R_c'^T P_c' + t
    A, T, T_j  --deformation (Eqs. 9-10)-->  V_c' (B, N, 3),  M_c' (B, M, 3)
    V = R_c'^T V_c' + t,   M = R_c'^T M_c' + t

World path (:meth:`CharacterModel.pose_world`, for trackers that optimise a world pose
directly): ``alpha`` is the world root rotation and ``t`` is given; no camera, no alignment.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from deepcap.character.subject import Character
from deepcap.layers.alignment import MIN_CONFIDENCE, GlobalAlignmentLayer
from deepcap.layers.checks import check_batch, check_tensor
from deepcap.layers.deformation import DeformationLayer
from deepcap.layers.kinematics import KinematicsLayer
from deepcap.layers.tensor_geometry import camera_to_world
from rig.geometry.torch_ops import CameraTensors


@dataclass(frozen=True)
class CharacterOutput:
    """Everything :class:`CharacterModel` computes for a batch of B samples."""

    landmarks: Tensor
    """(B, M, 3) world landmarks P of the skeleton (Eq. 1), for L_kp (Eq. 6)."""
    translation: Tensor
    """(B, 3) global translation t (Eq. 4; given in the world path)."""
    vertices: Tensor
    """(B, N, 3) world vertices V, for L_sil (Eq. 11)."""
    deformed_landmarks: Tensor
    """(B, M, 3) world landmarks M of the deformed graph, for L_kpg (Eq. 12)."""
    joint_transforms: Tensor
    """(B, J, 4, 4) joint transforms, camera-root-relative (world in the world path)."""
    landmarks_cam: Tensor
    """(B, M, 3) camera-root-relative landmarks P_c'."""
    vertices_cam: Tensor
    """(B, N, 3) camera-root-relative vertices V_c'."""
    deformed_rest: Tensor
    """(B, N, 3) the deformed template Y in the rest pose (Eq. 9)."""
    near_singular: Tensor
    """(B,) bool: the alignment system was regularised (too few or parallel rays)."""


class CharacterModel(torch.nn.Module):
    """Kinematics, global alignment and deformation layers of one character and studio.

    Args:
        character: the actor (:func:`deepcap.character.load_character`).
        cams: (C,) cameras (``rig.geometry.torch_ops.cameras_to_tensors``), same dtype/device.
        min_confidence: detections below it are ignored by the alignment.

    ``.to(device, dtype)``, ``.double()`` and ``.cuda()`` move the character and the cameras.
    """

    def __init__(self, character: Character, cams: CameraTensors,
                 min_confidence: float = MIN_CONFIDENCE) -> None:
        super().__init__()
        check_tensor(cams.K, (None, 3, 3), "cams.K", like=character.vertices)
        self.character = character
        self.cams = cams
        self.min_confidence = min_confidence
        self._build()

    def _build(self) -> None:
        self.kinematics = KinematicsLayer(self.character.skeleton)
        self.alignment = GlobalAlignmentLayer(self.cams, self.min_confidence)
        self.deformation = DeformationLayer(self.character)

    def _apply(self, fn, recurse: bool = True):  # moves the non-parameter tensors too
        super()._apply(fn, recurse)
        self.character = self.character.apply(fn)
        c = self.cams
        self.cams = CameraTensors(fn(c.K), fn(c.dist), fn(c.R_cam_world), fn(c.t_cam_world),
                                  fn(c.image_size))
        self._build()
        return self

    def forward(self, theta: Tensor, alpha: Tensor, cam_index: Tensor, keypoints: Tensor,
                confidence: Tensor, A: Tensor | None = None, T: Tensor | None = None
                ) -> CharacterOutput:
        """The DeepCap path.

        Args:
            theta: (B, D) joint angles; alpha: (B, 3) root rotation relative to camera c'.
            cam_index: (B,) long input camera c' of each sample.
            keypoints: (B, C, M, 2) multi-view detections, pixels.
            confidence: (B, C, M) detector confidences.
            A, T: (B, K, 3) node Euler angles and translations (DefNet), None for zero.
        """
        kin = self.kinematics(theta, alpha)
        check_tensor(cam_index, (theta.shape[0],), "cam_index", floating=False)
        _, aligned = self.alignment(kin.landmarks, cam_index, keypoints, confidence)
        R = self.cams.R_cam_world[cam_index.to(self.cams.device)]  # (B, 3, 3)
        return self.assemble(kin.joint_transforms, kin.landmarks, R, aligned.t, A, T,
                             aligned.near_singular)

    def pose_world(self, theta: Tensor, alpha: Tensor, t: Tensor, A: Tensor | None = None,
                   T: Tensor | None = None, vertex_index: Tensor | None = None
                   ) -> CharacterOutput:
        """The world path: ``alpha`` (B, 3) world root rotation, ``t`` (B, 3) root position;
        ``vertex_index`` (P,): only these vertices (``vertices`` (B, P, 3))."""
        kin = self.kinematics(theta, alpha)
        check_tensor(t, (None, 3), "t", like=theta)
        check_batch("t", t, theta.shape[0])
        eye = torch.eye(3, dtype=theta.dtype, device=theta.device).expand(theta.shape[0], 3, 3)
        near = torch.zeros(theta.shape[0], dtype=torch.bool, device=theta.device)
        return self.assemble(kin.joint_transforms, kin.landmarks, eye, t, A, T, near,
                             vertex_index)

    def assemble(self, joint_transforms: Tensor, landmarks_cam: Tensor, R_cam_world: Tensor,
                 t: Tensor, A: Tensor | None = None, T: Tensor | None = None,
                 near_singular: Tensor | None = None, vertex_index: Tensor | None = None
                 ) -> CharacterOutput:
        """Deform and pose the mesh from kinematics outputs and bring everything to the world.

        Args:
            joint_transforms: (B, J, 4, 4) and landmarks_cam: (B, M, 3) from the kinematics
                layer; R_cam_world: (B, 3, 3) rotation of each sample's input camera (identity
                for the world path); t: (B, 3) translation; A, T: (B, K, 3) or None;
                near_singular: (B,) bool from the alignment, or None; vertex_index: (P,)
                long, compute only these vertices, or None for all.
        """
        joints, R = joint_transforms, R_cam_world
        B = joints.shape[0]
        check_tensor(R, (B, 3, 3), "R_cam_world", like=self.character.vertices)
        check_tensor(t, (B, 3), "t", like=self.character.vertices)
        near = (torch.zeros(t.shape[0], dtype=torch.bool, device=t.device)
                if near_singular is None else near_singular)
        deformed = self.deformation(self.kinematics.skinning_transforms(joints), A, T,
                                    vertex_index)
        return CharacterOutput(
            landmarks=camera_to_world(landmarks_cam, R, t), translation=t,
            vertices=camera_to_world(deformed.vertices, R, t),
            deformed_landmarks=camera_to_world(deformed.landmarks, R, t),
            joint_transforms=joints, landmarks_cam=landmarks_cam,
            vertices_cam=deformed.vertices, deformed_rest=deformed.deformed_rest,
            near_singular=near)
