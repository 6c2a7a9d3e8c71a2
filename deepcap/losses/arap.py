"""The as-rigid-as-possible loss of the embedded graph (paper Eq. 13).

``L_arap(A, T) = sum_k sum_{l in N_n(k)} u_kl || d_kl(A, T) ||_1`` with
``d_kl = R(A_k)(G_l - G_k) + T_k + G_k - (G_l + T_l)``: each stored edge (k, l) enters in both
directions (k -> l and l -> k) with the same weight ``u_kl`` (``Character.edge_weights``). The
norm is the L1 norm of the 3-vector (sum of absolute components).
"""

from __future__ import annotations

import torch
from torch import Tensor

from deepcap.layers.checks import check_batch, check_tensor
from deepcap.layers.tensor_geometry import mat_vec
from rig.geometry.torch_ops import euler_xyz_to_matrix


def arap_residuals(A: Tensor, T: Tensor, nodes: Tensor, edges: Tensor) -> Tensor:
    """``d_kl`` for both directions of every edge: (B, 2E, 3), rows (k, l) then (l, k).

    Args:
        A: (B, K, 3) node Euler angles; T: (B, K, 3) node translations.
        nodes: (K, 3) rest positions G; edges: (E, 2) long.
    """
    check_tensor(nodes, (None, 3), "nodes")
    K = nodes.shape[0]
    check_tensor(A, (None, K, 3), "A", like=nodes)
    check_tensor(T, (None, K, 3), "T", like=nodes)
    check_batch("T", T, A.shape[0])
    check_tensor(edges, (None, 2), "edges", floating=False)
    k = torch.cat([edges[:, 0], edges[:, 1]])
    l = torch.cat([edges[:, 1], edges[:, 0]])
    R = euler_xyz_to_matrix(A[:, k])  # (B, 2E, 3, 3)
    e = nodes[l] - nodes[k]  # (2E, 3)
    # = R e + T_k + G_k - (G_l + T_l), grouped so that A = T = 0 gives exactly 0
    return (mat_vec(R, e) - e) + (T[:, k] - T[:, l])


def arap_loss(A: Tensor, T: Tensor, nodes: Tensor, edges: Tensor, edge_weights: Tensor) -> Tensor:
    """Eq. 13 per sample.

    Args:
        A, T: (B, K, 3) node parameters; nodes: (K, 3); edges: (E, 2) long;
        edge_weights: (E,) ``u_kl``.
    Returns:
        (B,) metres (weighted).
    """
    d = arap_residuals(A, T, nodes, edges)
    check_tensor(edge_weights, (edges.shape[0],), "edge_weights", like=nodes)
    u = torch.cat([edge_weights, edge_weights])  # (2E,)
    return (u * d.abs().sum(-1)).sum(-1)
