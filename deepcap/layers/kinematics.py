"""The kinematics layer (paper Sec. 3.2, Eq. 1): joint angles -> joint transforms and landmarks.

Forward kinematics exactly as ``rig.skeleton.Skeleton.forward_kinematics`` (docs/skeleton.md)::

    T_root = Translate(t) @ R_euler(alpha)            R_euler = Rz(g) @ Ry(b) @ Rx(a)
    T_j    = T_parent(j) @ Translate(offset_j) @ prod_d Rot(axis_d, theta_d)   (DOFs in order)

In the paper's use ``t = 0``: the skeleton is posed *camera-root-relative* (``alpha`` is the root
rotation relative to the input camera c', the root at the origin), and the global alignment layer
brings it to the world with ``P_m = R_c'^T P_c',m + t``
(:func:`deepcap.layers.tensor_geometry.camera_to_world`).
Joints at the same depth of the tree are composed together, so a batch costs one step per tree
level (7 for the studio skeleton), not one per joint.
"""

from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor

from deepcap.character.subject import SkeletonTensors
from deepcap.layers.checks import check_batch, check_tensor
from deepcap.layers.tensor_geometry import (
    mat_mul,
    mat_vec,
    rigid_compose,
    rigid_inverse,
    rigid_to_matrix,
)
from rig.geometry.torch_ops import axis_rotation, euler_xyz_to_matrix


@dataclass(frozen=True)
class KinematicsOutput:
    """Result of :class:`KinematicsLayer`."""

    joint_transforms: Tensor
    """(B, J, 4, 4) joint-to-(camera-root-relative or world) transforms ``T_j``."""
    landmarks: Tensor
    """(B, M, 3) landmark positions ``P`` (``P_c'`` of the paper when ``t = 0``)."""


class KinematicsLayer:
    """Differentiable forward kinematics of one skeleton, batched over samples.

    Args:
        skeleton: the character's :class:`SkeletonTensors`; inputs must share its dtype and
            device (make a new layer after ``Character.to``).
    """

    def __init__(self, skeleton: SkeletonTensors) -> None:
        self.skeleton = skeleton
        parents = skeleton.parents.tolist()
        dev = skeleton.parents.device
        depth = [0] * len(parents)
        for j in range(1, len(parents)):
            depth[j] = depth[parents[j]] + 1
        self._levels = [
            (torch.tensor([j for j in range(len(parents)) if depth[j] == lv], device=dev),
             torch.tensor([parents[j] for j in range(len(parents)) if depth[j] == lv], device=dev))
            for lv in range(1, max(depth) + 1)]
        # (J, S) DOF indices of each joint in product order, padded with D (an identity slot)
        joint_dofs: list[list[int]] = [[] for _ in parents]
        for d, j in enumerate(skeleton.dof_joints.tolist()):
            joint_dofs[j].append(d)
        slots = max([len(x) for x in joint_dofs] + [1])
        pad = skeleton.n_dofs
        self._slots = torch.tensor([x + [pad] * (slots - len(x)) for x in joint_dofs],
                                   dtype=torch.long, device=dev)
        self._rest_inverse: Tensor | None = None

    def __call__(self, theta: Tensor, alpha: Tensor, t: Tensor | None = None) -> KinematicsOutput:
        """Pose the skeleton.

        Args:
            theta: (B, D) joint angles, radians, in the skeleton's DOF order.
            alpha: (B, 3) root rotation (Euler a, b, g: ``R = Rz(g) Ry(b) Rx(a)``), or the
                rotation matrix itself (B, 3, 3) (PoseNet's 6D output, docs/training.md).
            t: (B, 3) root translation; ``None`` for 0 (the camera-root-relative pose).
        Returns:
            joint transforms (B, J, 4, 4) and landmarks (B, M, 3).
        Raises:
            ShapeError: wrong shapes, dtype or device.
        """
        sk = self.skeleton
        check_tensor(theta, (None, sk.n_dofs), "theta", like=sk.offsets)
        B = theta.shape[0]
        if alpha.dim() == 3:
            check_tensor(alpha, (None, 3, 3), "alpha", like=sk.offsets)
        else:
            check_tensor(alpha, (None, 3), "alpha", like=sk.offsets)
        check_batch("alpha", alpha, B)
        if t is not None:
            check_tensor(t, (None, 3), "t", like=sk.offsets)
            check_batch("t", t, B)
        J = sk.n_joints
        eye = torch.eye(3, dtype=theta.dtype, device=theta.device)
        R_dof = axis_rotation(sk.dof_axes, theta)  # (B, D, 3, 3)
        R_dof = torch.cat([R_dof, eye.expand(B, 1, 3, 3)], dim=1)  # (B, D + 1, 3, 3)
        R_local = R_dof[:, self._slots[:, 0]]  # (B, J, 3, 3)
        for s in range(1, self._slots.shape[1]):
            R_local = mat_mul(R_local, R_dof[:, self._slots[:, s]])
        root_R = alpha if alpha.dim() == 3 else euler_xyz_to_matrix(alpha)  # (B, 3, 3)
        root_p = theta.new_zeros(B, 3) if t is None else t
        # joint 0 is the root; deeper levels are filled in order (index_copy keeps autograd)
        R = torch.cat([root_R.unsqueeze(1), theta.new_zeros(B, J - 1, 3, 3)], dim=1)
        p = torch.cat([root_p.unsqueeze(1), theta.new_zeros(B, J - 1, 3)], dim=1)
        for joints, par in self._levels:
            R_par = R[:, par]  # (B, n, 3, 3)
            p_lv = p[:, par] + mat_vec(R_par, sk.offsets[joints])
            R_lv = mat_mul(R_par, R_local[:, joints])
            R = R.index_copy(1, joints, R_lv)
            p = p.index_copy(1, joints, p_lv)
        Rm = R[:, sk.landmark_joints]  # (B, M, 3, 3)
        landmarks = mat_vec(Rm, sk.landmark_offsets) + p[:, sk.landmark_joints]
        return KinematicsOutput(rigid_to_matrix(R, p), landmarks)

    def rest_transforms(self) -> Tensor:
        """(J, 4, 4) joint transforms of the rest pose (theta = 0, alpha = 0, the root at its
        rest position): the frames the template is skinned from."""
        sk = self.skeleton
        zero = sk.offsets.new_zeros(1, sk.n_dofs)
        return self(zero, sk.offsets.new_zeros(1, 3), sk.offsets[:1]).joint_transforms[0]

    def skinning_transforms(self, joint_transforms: Tensor) -> Tensor:
        """``T_j @ inv(T_j,rest)`` (B, J, 4, 4): maps rest-pose (subject-frame) points to posed
        points; the identity in the rest pose.

        Args:
            joint_transforms: (B, J, 4, 4) from :meth:`__call__`.
        """
        check_tensor(joint_transforms, (None, self.skeleton.n_joints, 4, 4), "joint_transforms",
                     like=self.skeleton.offsets)
        if self._rest_inverse is None:
            self._rest_inverse = rigid_inverse(self.rest_transforms())
        return rigid_compose(joint_transforms, self._rest_inverse)
