"""The pose prior (paper Eqs. 7-8): a squared penalty outside each joint angle's range.

``L_limit(theta) = sum_i Psi(theta_i)`` with ``Psi(x) = (x - max_i)^2`` above the range,
``(min_i - x)^2`` below it and 0 inside.
"""

from __future__ import annotations

import torch
from torch import Tensor

from deepcap.layers.checks import check_tensor


def limit_loss(theta: Tensor, limits: Tensor) -> Tensor:
    """Eqs. 7-8 per sample.

    Args:
        theta: (B, D) joint angles, radians.
        limits: (D, 2) [min, max] per angle (``Character.skeleton.limits``).
    Returns:
        (B,) squared radians; exactly 0 (with zero gradient) inside the ranges.
    """
    check_tensor(theta, (None, None), "theta")
    check_tensor(limits, (theta.shape[1], 2), "limits", like=theta)
    above = torch.relu(theta - limits[:, 1])
    below = torch.relu(limits[:, 0] - theta)
    return (above * above + below * below).sum(-1)
