"""Bone-length rescaling before the pose metrics (DeepCap Sec. 5: "We rescale the bone length
for all methods to the ground truth").

The paper does not give the tree it rescales along. The tree used here joins the 14 scored
joints (:data:`deepcap.evaluate.metrics.EVAL_JOINTS`) and the root (``pelvis``) the way the
14-joint benchmarks of its comparisons do (VNect, MPI-INF-3DHP):

    pelvis -> neck -> head;  neck -> shoulder -> elbow -> wrist (each side);
    pelvis -> hip -> knee -> ankle (each side)

Per frame, starting at the predicted root, each child is placed at its rescaled parent plus the
predicted bone direction times the true bone length:

    q_child = q_parent + |g_child - g_parent| * (p_child - p_parent) / |p_child - p_parent|

So the root (hence GLE) and every predicted bone direction are kept, and only the lengths
change. A zero-length predicted bone keeps the predicted child (no direction to scale).
"""

from __future__ import annotations

from collections.abc import Sequence

import numpy as np

from rig.errors import ShapeError, check_shape

BONE_TREE: tuple[tuple[str, str], ...] = (
    ("pelvis", "neck"), ("neck", "head"),
    ("neck", "r_shoulder"), ("r_shoulder", "r_elbow"), ("r_elbow", "r_wrist"),
    ("neck", "l_shoulder"), ("l_shoulder", "l_elbow"), ("l_elbow", "l_wrist"),
    ("pelvis", "r_hip"), ("r_hip", "r_knee"), ("r_knee", "r_ankle"),
    ("pelvis", "l_hip"), ("l_hip", "l_knee"), ("l_knee", "l_ankle"))
"""(parent, child) pairs, parents before children: the root and the 14 scored joints."""


def rescale_bones(pred: np.ndarray, gt: np.ndarray, joint_names: Sequence[str],
                  tree: Sequence[tuple[str, str]] = BONE_TREE) -> np.ndarray:
    """``pred`` with the bones of ``tree`` rescaled to the lengths of ``gt``.

    Args:
        pred, gt: (F, J, 3) joint positions of the same skeleton.
        joint_names: (J,) names; must hold every joint of ``tree``.
    Returns:
        (F, J, 3) a copy of ``pred`` whose tree joints (all but the tree's root) have moved.
    """
    check_shape(pred, (None, None, 3), "pred")
    if pred.shape != gt.shape:
        raise ShapeError(f"pred {pred.shape} and gt {gt.shape} differ")
    names = list(joint_names)
    missing = sorted({n for pair in tree for n in pair} - set(names))
    if missing:
        raise ShapeError(f"the skeleton has no joints {missing} (needed to rescale bones)")
    out = np.array(pred, dtype=np.float64, copy=True)
    for parent, child in tree:
        a, b = names.index(parent), names.index(child)
        d = pred[:, b] - pred[:, a]  # (F, 3) predicted bone
        n = np.linalg.norm(d, axis=-1, keepdims=True)
        length = np.linalg.norm(gt[:, b] - gt[:, a], axis=-1, keepdims=True)
        unit = np.divide(d, n, out=np.zeros_like(d, dtype=np.float64), where=n > 0)
        out[:, b] = np.where(n > 0, out[:, a] + length * unit, out[:, a] + d)
    return out
