"""The pose metrics behind the headline figures (deepcap.evaluate.metrics) against independent
references: scipy's Kabsch (Rotation.align_vectors) with Umeyama's scale, a known similarity
transform, and a brute-force loop over frames and joints."""

from __future__ import annotations

import numpy as np
from scipy.spatial.transform import Rotation

from deepcap.evaluate.metrics import (
    AUC_THRESHOLDS_MM,
    EVAL_JOINTS,
    PCK_THRESHOLD_MM,
    pose_metrics,
    procrustes_align,
)

#: Closed forms in another order: float64 round-off on millimetre-sized values.
TOL = 1e-9
NAMES = ["pelvis", *EVAL_JOINTS, "r_toe"]
"""A skeleton with the root first, the 14 joints and one the metrics ignore."""


def _poses(rng, frames=6):
    gt = rng.normal(0.0, 0.4, (frames, len(NAMES), 3)) + [0.0, 0.0, 1.0]
    pred = gt + rng.normal(0.0, 0.05, gt.shape) + rng.normal(0.0, 0.1, (frames, 1, 3))
    return pred, gt


def _scipy_procrustes(P, G):
    """Kabsch rotation by scipy (no reflection, unlike scipy.spatial.procrustes), Umeyama's
    scale ``sum (R p) . g / sum |p|^2`` on centred points."""
    p, g = P - P.mean(0), G - G.mean(0)
    R, _ = Rotation.align_vectors(g, p)
    Rp = R.apply(p)
    return (Rp * g).sum() / (p * p).sum() * Rp + G.mean(0)


def test_procrustes_equals_scipy_kabsch_with_umeyama_scale():
    rng = np.random.default_rng(0)
    pred, gt = _poses(rng)
    got = procrustes_align(pred, gt)  # (F, J, 3): batched over frames
    for f in range(len(pred)):
        np.testing.assert_allclose(got[f], _scipy_procrustes(pred[f], gt[f]), rtol=0, atol=TOL)


def test_a_known_similarity_leaves_no_procrustes_error():
    rng = np.random.default_rng(1)
    _, gt = _poses(rng)
    R = Rotation.from_rotvec([0.3, -0.8, 1.9]).as_matrix()
    pred = 1.3 * gt @ R.T + [0.5, -0.2, 0.1]
    m = pose_metrics(pred, gt, NAMES)
    assert m["MPJPE_mm"] < 1e-9
    assert m["MPJPE_raw_mm"] > 100.0  # but the raw and root-aligned errors see it
    assert m["MPJPE_root_mm"] > 10.0


def test_pose_metrics_equal_a_brute_force_loop():
    rng = np.random.default_rng(2)
    pred, gt = _poses(rng)
    m = pose_metrics(pred, gt, NAMES)
    idx = [NAMES.index(n) for n in EVAL_JOINTS]
    gle, pa, root, raw, pck, auc = [], [], [], [], [], []
    for f in range(len(pred)):
        p, g = pred[f] * 1e3, gt[f] * 1e3
        gle.append(np.linalg.norm(p[0] - g[0]))
        aligned = _scipy_procrustes(p[idx], g[idx])
        e_root = []
        for k, j in enumerate(idx):
            pa.append(np.linalg.norm(aligned[k] - g[j]))
            raw.append(np.linalg.norm(p[j] - g[j]))
            e_root.append(np.linalg.norm((p[j] - p[0]) - (g[j] - g[0])))
        root += e_root
        pck.append(100.0 * np.mean([e <= PCK_THRESHOLD_MM for e in e_root]))
        auc.append(np.mean([100.0 * np.mean([e <= t for e in e_root]) for t in AUC_THRESHOLDS_MM]))
    assert abs(m["GLE_mm"] - np.mean(gle)) < TOL
    assert abs(m["MPJPE_mm"] - np.mean(pa)) < TOL
    assert abs(m["MPJPE_root_mm"] - np.mean(root)) < TOL
    assert abs(m["MPJPE_raw_mm"] - np.mean(raw)) < TOL
    assert abs(m["3DPCK"] - np.mean(pck)) < TOL
    assert abs(m["AUC"] - np.mean(auc)) < TOL
    assert 0 < m["3DPCK"] < 100 and 0 < m["AUC"] < 100  # neither saturated: the test has teeth


def test_mask_iou_against_a_pixel_loop():
    """The IoU of the silhouette metrics (AMVIoU, SVIoU, RVIoU) against counting pixels one by
    one; 1 where both masks are empty (nothing to disagree on)."""
    from deepcap.evaluate.metrics import mask_iou

    rng = np.random.default_rng(3)
    pred = rng.random((4, 3, 9, 7)) < 0.4
    gt = rng.random((4, 3, 9, 7)) < 0.5
    pred[0, 0] = gt[0, 0] = False
    got = mask_iou(pred, gt)
    for b in range(4):
        for c in range(3):
            inter = union = 0
            for y in range(9):
                for x in range(7):
                    inter += bool(pred[b, c, y, x] and gt[b, c, y, x])
                    union += bool(pred[b, c, y, x] or gt[b, c, y, x])
            assert got[b, c] == (inter / union if union else 1.0)
    assert got[0, 0] == 1.0
