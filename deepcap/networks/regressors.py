"""PoseNet and DefNet (paper Secs. 3.2, 3.3): a backbone and one fully connected layer.

- PoseNet: ``(B, 3, S, S) -> theta (B, D)`` joint angles (radians, the skeleton's DOF order) and
  ``alpha`` the root rotation relative to the input camera: a rotation matrix (B, 3, 3) from six
  outputs (the default, ``root_rotation: 6d``), or the paper's Euler angles (B, 3) (``R = Rz Ry
  Rx``, docs/conventions.md). The global translation is not regressed: the global alignment layer
  solves it in closed form (Eqs. 4-5).
- DefNet: ``(B, 3, S, S) -> A (B, K, 3)`` node Euler angles (radians) and ``T (B, K, 3)`` node
  translations (metres), the 6K outputs of the paper.

D and K come from the subject (``Character.n_dofs``, ``Character.n_nodes``), never constants.
The heads start at zero weights, so an untrained network outputs its bias: PoseNet the rest
pose with a root rotation set by the trainer from the data (``set_output_bias``), DefNet no
deformation (A = T = 0, the template as skinned) - training starts from the skinned template,
which is what the weak silhouette supervision can correct.
"""

from __future__ import annotations

import torch
from torch import Tensor, nn

from deepcap.networks.backbone import NetworkConfig, make_backbone
from rig.errors import ConfigError


class PoseNet(nn.Module):
    """Joint angles and camera-relative root rotation from a crop.

    Args:
        n_dofs: D, the skeleton's joint angles.
        cfg: backbone, input size, normalisation.
    """

    def __init__(self, n_dofs: int, cfg: NetworkConfig | None = None) -> None:
        super().__init__()
        if n_dofs < 1:
            raise ConfigError(f"PoseNet needs at least one joint angle, got {n_dofs}")
        self.cfg = cfg or NetworkConfig()
        self.n_dofs = int(n_dofs)
        self.backbone = make_backbone(self.cfg)
        self.six_d = self.cfg.root_rotation == "6d"
        self.head = nn.Linear(self.backbone.features, self.n_dofs + (6 if self.six_d else 3))
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)
        if self.six_d:
            self.set_output_bias(alpha=torch.zeros(3))

    def set_output_bias(self, theta: Tensor | None = None, alpha: Tensor | None = None) -> None:
        """Start the head at joint angles ``theta`` (D,) and root rotation ``alpha`` (3,) Euler
        angles (or a (3, 3) matrix)."""
        from rig.geometry.torch_ops import euler_xyz_to_matrix

        with torch.no_grad():
            if theta is not None:
                self.head.bias[:self.n_dofs] = theta.to(self.head.bias)
            if alpha is not None:
                alpha = alpha.to(self.head.bias)
                if self.six_d:
                    R = alpha if alpha.dim() == 2 else euler_xyz_to_matrix(alpha[None])[0]
                    self.head.bias[self.n_dofs:] = R[:, :2].reshape(6)
                else:
                    if alpha.dim() == 2:
                        from rig.geometry.torch_ops import matrix_to_euler_xyz

                        alpha = matrix_to_euler_xyz(alpha)
                    self.head.bias[self.n_dofs:] = alpha

    def forward(self, image: Tensor) -> tuple[Tensor, Tensor]:
        """image (B, 3, S, S) in [0, 1] -> theta (B, D), alpha (B, 3, 3) rotation matrices
        (``root_rotation: 6d``) or (B, 3) Euler angles (``euler``)."""
        out = self.head(self.backbone(image))
        theta, root = out[:, :self.n_dofs], out[:, self.n_dofs:]
        if self.six_d:
            import roma

            root = roma.special_gramschmidt(root.reshape(-1, 3, 2), epsilon=1e-6)
        return theta, root


class DefNet(nn.Module):
    """Embedded-graph node rotations and translations from a crop.

    Args:
        n_nodes: K, the graph's nodes.
        cfg: backbone, input size, normalisation.
        translation_scale_m: the head's translation outputs are multiplied by this (metres per
            unit), so that rotations (radians) and translations (a few centimetres) have
            outputs of similar size for Adam's per-parameter steps.
    """

    def __init__(self, n_nodes: int, cfg: NetworkConfig | None = None,
                 translation_scale_m: float = 0.1) -> None:
        super().__init__()
        if n_nodes < 1:
            raise ConfigError(f"DefNet needs at least one graph node, got {n_nodes}")
        self.cfg = cfg or NetworkConfig()
        self.n_nodes = int(n_nodes)
        self.translation_scale_m = float(translation_scale_m)
        self.backbone = make_backbone(self.cfg)
        self.head = nn.Linear(self.backbone.features, 6 * self.n_nodes)
        nn.init.zeros_(self.head.weight)
        nn.init.zeros_(self.head.bias)

    def forward(self, image: Tensor) -> tuple[Tensor, Tensor]:
        """image (B, 3, S, S) in [0, 1] -> A (B, K, 3) radians, T (B, K, 3) metres."""
        out = self.head(self.backbone(image)).view(-1, self.n_nodes, 6)
        return out[..., :3], out[..., 3:] * self.translation_scale_m
