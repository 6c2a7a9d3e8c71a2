"""Bone-length rescaling (paper Sec. 5) against a direct construction: a skeleton whose bones
are the truth's directions at other lengths comes back as the truth, and the scored metrics
then see only the pose."""

from __future__ import annotations

import numpy as np
import pytest

from deepcap.evaluate.bones import BONE_TREE, rescale_bones
from deepcap.evaluate.metrics import EVAL_JOINTS, pose_metrics
from rig.errors import ShapeError

NAMES = ["pelvis", "spine", *EVAL_JOINTS]  # one joint outside the tree


def _skeleton(rng: np.random.Generator, frames: int, lengths: dict) -> np.ndarray:
    """(F, J, 3) joints built along BONE_TREE from random directions and given lengths."""
    J = np.zeros((frames, len(NAMES), 3))
    J[:, 0] = rng.normal(0, 1, (frames, 3))
    J[:, 1] = J[:, 0] + [0, 0, 0.1]
    for parent, child in BONE_TREE:
        d = rng.normal(0, 1, (frames, 3))
        d /= np.linalg.norm(d, axis=1, keepdims=True)
        J[:, NAMES.index(child)] = J[:, NAMES.index(parent)] + lengths[child] * d
    return J


def test_other_lengths_same_directions_give_back_the_truth():
    rng = np.random.default_rng(0)
    true_len = {c: rng.uniform(0.1, 0.5) for _, c in BONE_TREE}
    gt = _skeleton(rng, 5, true_len)
    pred = gt.copy()  # the same directions, every bone 0.6-1.6 times as long, rebuilt
    for parent, child in BONE_TREE:
        a, b = NAMES.index(parent), NAMES.index(child)
        pred[:, b] = pred[:, a] + rng.uniform(0.6, 1.6) * (gt[:, b] - gt[:, a])
    assert np.abs(pred - gt).max() > 0.05
    out = rescale_bones(pred, gt, NAMES)
    assert np.allclose(out[:, [NAMES.index(n) for n in EVAL_JOINTS]],
                       gt[:, [NAMES.index(n) for n in EVAL_JOINTS]], atol=1e-12)
    assert np.array_equal(out[:, :2], pred[:, :2])  # the root and joints off the tree stay
    m = pose_metrics(out, gt, NAMES)
    assert m["MPJPE_mm"] < 1e-6 and m["3DPCK"] == 100.0 and m["GLE_mm"] == 0.0


def test_directions_are_kept_and_lengths_are_the_truths():
    rng = np.random.default_rng(1)
    gt = _skeleton(rng, 4, {c: 0.3 for _, c in BONE_TREE})
    pred = _skeleton(rng, 4, {c: 0.2 for _, c in BONE_TREE})
    out = rescale_bones(pred, gt, NAMES)
    for parent, child in BONE_TREE:
        a, b = NAMES.index(parent), NAMES.index(child)
        d_out, d_pred = out[:, b] - out[:, a], pred[:, b] - pred[:, a]
        assert np.allclose(np.linalg.norm(d_out, axis=1), 0.3)
        cos = (d_out * d_pred).sum(1) / np.linalg.norm(d_out, axis=1) / np.linalg.norm(
            d_pred, axis=1)
        assert np.allclose(cos, 1.0)


def test_a_skeleton_without_the_tree_is_named():
    x = np.zeros((1, 3, 3))
    with pytest.raises(ShapeError, match="r_wrist"):
        rescale_bones(x, x, ["pelvis", "neck", "head"])
