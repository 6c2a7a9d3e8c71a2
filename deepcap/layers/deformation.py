"""The deformation layer (paper Sec. 3.3, Eqs. 9-10 and the landmarks of Eq. 12).

* Embedded deformation (Eq. 9), node Euler angles ``A`` (R = Rz(g) Ry(b) Rx(a)) and translations
  ``T``: ``Y_i = sum_k w_ik (R(A_k)(V^_i - G_k) + G_k + T_k)``.
* Skeletal pose (Eq. 10): ``V_c',i = sum_k w_ik (R_sk,k Y_i + t_sk,k)``, where the node transform
  ``(R_sk,k, t_sk,k)`` is the dual-quaternion blend (Kavan et al. 2008) of the joints' skinning
  transforms ``T_j @ inv(T_j,rest)`` with the node's skinning weights (``node_skin_weights``).
  Antipodality: before blending, every joint quaternion is flipped into the hemisphere of the
  quaternion of the node's most weighted joint (its reference), so a blend never takes the long
  way round; the reference is fixed per node, so the flips (not differentiable) change only
  where a joint rotation crosses 180 degrees relative to the reference.
* Landmarks (Eq. 12): each canonical landmark follows its node ``g = landmark_node[m]`` with
  weight 1 through Eqs. 9 and 10.

The per-vertex sums over ``N_vn(i)`` are one sparse (N, K) matrix product for Eq. 9 and Eq. 10
together (12 + 12 numbers per node and sample).
"""

from __future__ import annotations

from dataclasses import dataclass

import roma
import torch
from torch import Tensor

from deepcap.character.subject import Character
from deepcap.layers.checks import check_batch, check_tensor
from deepcap.layers.tensor_geometry import mat_vec
from rig.errors import ShapeError
from rig.geometry.torch_ops import euler_xyz_to_matrix


# --- quaternions -----------------------------------------------------------------------------
# roma computes them (its XYZW layout); these wrappers keep this layer's q_wxyz
# (docs/conventions.md) in one place.
def matrix_to_quaternion(R: Tensor) -> Tensor:
    """Rotation matrices (..., 3, 3) -> unit quaternions (..., 4) ``q_wxyz``.

    ``roma.rotmat_to_unitquat``: Markley's variant of Shepperd's method, the formula with the
    largest pivot (``1 + tr``, ``1 + 2 R_ii - tr``), so it is exact and differentiable at every
    angle, 180 degrees included. The sign is that of the chosen pivot's component (positive).
    """
    check_tensor(R, (..., 3, 3), "R")
    return roma.quat_xyzw_to_wxyz(roma.rotmat_to_unitquat(R))


def quaternion_to_matrix(q: Tensor) -> Tensor:
    """Unit quaternions (..., 4) ``q_wxyz`` -> rotation matrices (..., 3, 3)."""
    check_tensor(q, (..., 4), "q")
    return roma.unitquat_to_rotmat(roma.quat_wxyz_to_xyzw(q))


def quaternion_multiply(a: Tensor, b: Tensor) -> Tensor:
    """Hamilton products (..., 4) of ``q_wxyz`` quaternions (broadcasting)."""
    return roma.quat_xyzw_to_wxyz(roma.quat_product(roma.quat_wxyz_to_xyzw(a),
                                                    roma.quat_wxyz_to_xyzw(b)))


def rigid_to_dual_quaternion(T: Tensor) -> Tensor:
    """Rigid transforms (..., 4, 4) -> unit dual quaternions (..., 8) = (real wxyz, dual wxyz),
    dual part ``0.5 (0, t) q``."""
    check_tensor(T, (..., 4, 4), "T")
    q = matrix_to_quaternion(T[..., :3, :3])
    t = torch.cat([torch.zeros_like(T[..., :1, 3]), T[..., :3, 3]], dim=-1)  # (..., 4)
    return torch.cat([q, 0.5 * quaternion_multiply(t, q)], dim=-1)


def dual_quaternion_to_rigid(dq: Tensor) -> tuple[Tensor, Tensor]:
    """Blended (non-unit) dual quaternions (..., 8) -> rotations (..., 3, 3), translations (..., 3).

    Divides by the norm of the real part; the translation is ``2 vec(d conj(r))``, to which a
    component of ``d`` along ``r`` (left by blending) does not contribute.
    """
    check_tensor(dq, (..., 8), "dq")
    norm = torch.linalg.vector_norm(dq[..., :4], dim=-1, keepdim=True)
    r, d = dq[..., :4] / norm, dq[..., 4:] / norm
    w, v = r[..., :1], r[..., 1:]
    dw, dv = d[..., :1], d[..., 1:]
    t = 2.0 * (w * dv - dw * v + torch.linalg.cross(v, dv, dim=-1))
    return quaternion_to_matrix(r), t


def blend_dual_quaternions(dq: Tensor, weights: Tensor, reference: Tensor | None = None
                           ) -> tuple[Tensor, Tensor]:
    """Blend unit dual quaternions (B, J, 8) with weights (P, J) into P rigid transforms.

    Each joint's dual quaternion is first flipped into the hemisphere of the real part of joint
    ``reference[p]`` (default: the most weighted joint of row p), so that ``q`` and ``-q`` (the
    same transform) blend alike. Returns ``R`` (B, P, 3, 3) and ``t`` (B, P, 3).
    """
    check_tensor(dq, (None, None, 8), "dq")
    J = dq.shape[1]
    check_tensor(weights, (None, J), "weights", like=dq)
    if reference is None:
        reference = weights.argmax(-1)
    check_tensor(reference, (weights.shape[0],), "reference", floating=False)
    real = dq[..., :4]
    dots = (real.unsqueeze(-2) * real.unsqueeze(-3)).sum(-1)  # (B, J, J)
    sign = torch.where(dots[:, reference] < 0, -1.0, 1.0).to(dq.dtype)  # (B, P, J)
    ws = weights * sign  # (B, P, J)
    blend = (ws.unsqueeze(-1) * dq.unsqueeze(-3)).sum(-2)  # (B, P, 8), no matmul: no TF32
    return dual_quaternion_to_rigid(blend)


def dual_quaternion_blend(transforms: Tensor, weights: Tensor,
                          reference: Tensor | None = None) -> tuple[Tensor, Tensor]:
    """Dual-quaternion skinning transforms of P points (nodes or vertices).

    Args:
        transforms: (B, J, 4, 4) rigid skinning transforms of the joints.
        weights: (P, J) non-negative blend weights (rows need not be normalised: the blend is
            normalised by its real part).
        reference: (P,) long joint whose quaternion hemisphere each point's blend uses; default
            the most weighted joint of each row.
    Returns:
        ``R`` (B, P, 3, 3) and ``t`` (B, P, 3): the point's blended rigid transform.
    """
    check_tensor(transforms, (None, None, 4, 4), "transforms")
    return blend_dual_quaternions(rigid_to_dual_quaternion(transforms), weights, reference)


# --- embedded deformation --------------------------------------------------------------------
def embedded_deformation(points: Tensor, nodes: Tensor, node_indices: Tensor,
                         node_weights: Tensor, A: Tensor, T: Tensor) -> Tensor:
    """Eq. 9 for any point set, written literally (gathers every (point, node) pair).

    Args:
        points: (P, 3) rest-pose points V^.
        nodes: (K, 3) node positions G.
        node_indices: (P, S) long nodes of each point; -1 pads (with weight 0).
        node_weights: (P, S) weights w.
        A: (B, K, 3) node Euler angles; T: (B, K, 3) node translations.
    Returns:
        (B, P, 3) deformed points Y.
    """
    check_tensor(points, (None, 3), "points")
    check_tensor(nodes, (None, 3), "nodes", like=points)
    check_tensor(node_indices, (points.shape[0], None), "node_indices", floating=False)
    check_tensor(node_weights, tuple(node_indices.shape), "node_weights", like=points)
    _check_node_params(A, T, nodes.shape[0], points)
    idx = node_indices.clamp_min(0)
    R = euler_xyz_to_matrix(A)[:, idx]  # (B, P, S, 3, 3)
    G = nodes[idx]  # (P, S, 3)
    y = mat_vec(R, (points.unsqueeze(-2) - G)) + G + T[:, idx]  # (B, P, S, 3)
    return (node_weights.unsqueeze(-1) * y).sum(-2)


def _check_node_params(A: Tensor, T: Tensor, K: int, like: Tensor) -> None:
    check_tensor(A, (None, K, 3), "A", like=like)
    check_tensor(T, (None, K, 3), "T", like=like)
    check_batch("T", T, A.shape[0])


def sparse_weight_matrix(indices: Tensor, weights: Tensor, n_columns: int) -> Tensor:
    """The sparse (P, K) matrix of padded index/weight rows (P, S) (entries with index -1 or
    weight 0 dropped), coalesced."""
    P, S = indices.shape
    keep = (indices >= 0) & (weights != 0)
    rows = torch.arange(P, device=indices.device).unsqueeze(-1).expand(P, S)[keep]
    return torch.sparse_coo_tensor(torch.stack([rows, indices[keep]]), weights[keep],
                                   (P, n_columns), check_invariants=True).coalesce()


def blend_rows(W: Tensor, X: Tensor) -> Tensor:
    """``sum_k W[p, k] X[b, k]``: sparse (P, K) times (B, K, F) -> (B, P, F)."""
    B, K, F = X.shape
    out = torch.sparse.mm(W, X.permute(1, 0, 2).reshape(K, B * F))  # (P, B * F)
    return out.reshape(W.shape[0], B, F).permute(1, 0, 2)


# --- the layer -------------------------------------------------------------------------------
@dataclass(frozen=True)
class DeformationOutput:
    """Result of :meth:`DeformationLayer.__call__` (camera-root-relative unless stated)."""

    vertices: Tensor
    """(B, N, 3) posed, deformed vertices ``V_c'`` (Eq. 10)."""
    landmarks: Tensor
    """(B, M, 3) posed, deformed landmarks ``M_c'`` (Eq. 12)."""
    deformed_rest: Tensor
    """(B, N, 3) the non-rigidly deformed template ``Y`` in the rest pose (Eq. 9)."""
    node_rotations: Tensor
    """(B, K, 3, 3) ``R_sk,k`` of the nodes (dual-quaternion skinning)."""
    node_translations: Tensor
    """(B, K, 3) ``t_sk,k``."""


class DeformationLayer:
    """Eqs. 9-10 and the graph landmarks of one character, batched over samples.

    Args:
        character: inputs must share its dtype and device (make a new layer after ``.to``).
    """

    def __init__(self, character: Character) -> None:
        self.character = c = character
        self._W = sparse_weight_matrix(c.vertex_node_indices, c.vertex_node_weights, c.n_nodes)
        self._node_reference = c.node_skin_weights.argmax(-1)  # (K,) hemisphere of each node
        self._rest_landmarks = c.rest_landmarks()  # (M, 3)

    def node_transforms(self, skinning_transforms: Tensor) -> tuple[Tensor, Tensor]:
        """``(R_sk (B, K, 3, 3), t_sk (B, K, 3))`` from the joints' skinning transforms
        (B, J, 4, 4) (``KinematicsLayer.skinning_transforms``)."""
        c = self.character
        check_tensor(skinning_transforms, (None, c.n_joints, 4, 4), "skinning_transforms",
                     like=c.vertices)
        return dual_quaternion_blend(skinning_transforms, c.node_skin_weights,
                                     self._node_reference)

    def _rows(self, vertex_index: Tensor | None) -> tuple[Tensor, Tensor]:
        """The weight matrix and rest vertices of all vertices or of ``vertex_index`` (the
        last subset is cached: trackers reuse one subset for many iterations)."""
        c = self.character
        if vertex_index is None:
            return self._W, c.vertices
        cached = getattr(self, "_subset", None)
        if cached is not None and cached[0] is vertex_index:
            return cached[1], cached[2]
        check_tensor(vertex_index, (None,), "vertex_index", floating=False)
        idx = vertex_index.to(c.vertices.device)
        W = sparse_weight_matrix(c.vertex_node_indices[idx], c.vertex_node_weights[idx],
                                 c.n_nodes)
        self._subset = (vertex_index, W, c.vertices[idx])
        return W, c.vertices[idx]

    def __call__(self, skinning_transforms: Tensor, A: Tensor | None = None,
                 T: Tensor | None = None, vertex_index: Tensor | None = None
                 ) -> DeformationOutput:
        """Deform (Eq. 9) and pose (Eq. 10) the template and the landmarks.

        Args:
            skinning_transforms: (B, J, 4, 4) ``T_j @ inv(T_j,rest)``.
            A: (B, K, 3) node Euler angles, ``None`` for zero (no non-rigid deformation).
            T: (B, K, 3) node translations, ``None`` for zero; give both or neither.
            vertex_index: (P,) long, compute only these vertices (``vertices`` and
                ``deformed_rest`` are then (B, P, 3)); None for all N.
        """
        c = self.character
        R_sk, t_sk = self.node_transforms(skinning_transforms)
        B, K = R_sk.shape[0], c.n_nodes
        if (A is None) != (T is None):
            raise ShapeError("give both A and T, or neither")
        if A is None or T is None:  # both (checked above)
            A = T = R_sk.new_zeros(B, K, 3)
        _check_node_params(A, T, K, c.vertices)
        check_batch("A", A, B)
        R_A = euler_xyz_to_matrix(A)  # (B, K, 3, 3)
        offset = c.nodes + T - mat_vec(R_A, c.nodes)  # (B, K, 3): Y = R V^ + (G + T - R G)
        X = torch.cat([R_A.flatten(-2), offset, R_sk.flatten(-2), t_sk], dim=-1)  # (B, K, 24)
        W, V_rest = self._rows(vertex_index)
        blend = blend_rows(W, X)  # (B, N, 24)
        Y = mat_vec(blend[..., :9].unflatten(-1, (3, 3)), V_rest) + blend[..., 9:12]
        V = mat_vec(blend[..., 12:21].unflatten(-1, (3, 3)), Y) + blend[..., 21:24]
        return DeformationOutput(V, self.landmarks(A, T, R_sk, t_sk), Y, R_sk, t_sk)

    def landmarks(self, A: Tensor, T: Tensor, R_sk: Tensor, t_sk: Tensor) -> Tensor:
        """(B, M, 3) landmarks deformed by their node (Eq. 9 with one node of weight 1) and
        posed by the node's transform (Eq. 10)."""
        g = self.character.landmark_node  # (M,)
        R_A = euler_xyz_to_matrix(A[:, g])  # (B, M, 3, 3)
        G = self.character.nodes[g]  # (M, 3)
        Y = mat_vec(R_A, self._rest_landmarks - G) + G + T[:, g]  # (B, M, 3)
        return mat_vec(R_sk[:, g], Y) + t_sk[:, g]
