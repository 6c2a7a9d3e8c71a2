"""Tensor geometry shared by the deepcap layers and losses: batched matrix-vector and matrix
products, rigid 4x4 transforms, the paper's camera-to-world map and vertex normals.

The 3x3 products (``mat_vec``, ``mat_mul``, from ``rig.geometry.torch_ops``) are elementwise
sums rather than ``matmul``, so a GPU's TF32 matmul setting cannot cost accuracy and the results
do not depend on the BLAS.
"""

from __future__ import annotations

import torch
from torch import Tensor

from rig.geometry.torch_ops import mat_mul, mat_vec


def rigid_to_matrix(R: Tensor, t: Tensor) -> Tensor:
    """(..., 3, 3) rotations and (..., 3) translations -> (..., 4, 4) homogeneous transforms."""
    top = torch.cat([R, t.unsqueeze(-1)], dim=-1)  # (..., 3, 4)
    bottom = torch.zeros_like(top[..., :1, :])
    bottom[..., 0, 3] = 1.0
    return torch.cat([top, bottom], dim=-2)


def rigid_inverse(T: Tensor) -> Tensor:
    """Inverse of rigid (..., 4, 4) transforms: ``[R^T, -R^T t]``."""
    Rt = T[..., :3, :3].transpose(-1, -2)
    return rigid_to_matrix(Rt, -mat_vec(Rt, T[..., :3, 3]))


def rigid_compose(A: Tensor, B: Tensor) -> Tensor:
    """``A @ B`` for rigid (..., 4, 4) transforms, exact in the last row."""
    R = mat_mul(A[..., :3, :3], B[..., :3, :3])
    t = mat_vec(A[..., :3, :3], B[..., :3, 3]) + A[..., :3, 3]
    return rigid_to_matrix(R, t)


def camera_to_world(points: Tensor, R_cam_world: Tensor, t: Tensor) -> Tensor:
    """The paper's ``X = R_c'^T X_c' + t`` (Eq. 1 and Sec. 3.3).

    Args:
        points: (B, P, 3) camera-root-relative points.
        R_cam_world: (B, 3, 3) rotation of each sample's input camera c'.
        t: (B, 3) global translation.
    Returns:
        (B, P, 3) world points.
    """
    return mat_vec(R_cam_world.transpose(-1, -2).unsqueeze(-3), points) + t.unsqueeze(-2)


def vertex_normals(vertices: Tensor, faces: Tensor) -> Tensor:
    """Area-weighted unit vertex normals (..., N, 3) of meshes (..., N, 3) with faces (T, 3)
    (counter-clockwise seen from outside gives outward normals); zero for isolated vertices."""
    v0, v1, v2 = (vertices[..., faces[:, i], :] for i in range(3))  # (..., T, 3)
    fn = torch.linalg.cross(v1 - v0, v2 - v0, dim=-1)  # twice the area times the unit normal
    n = torch.zeros_like(vertices)
    for i in range(3):
        n = n.index_add(-2, faces[:, i], fn)
    norm = torch.linalg.vector_norm(n, dim=-1, keepdim=True)
    return n / torch.where(norm > 0, norm, torch.ones_like(norm))
