"""calibrate.evaluate.compare_to_truth, the score behind the calibration figures, against known
answers: a rig moved rigidly scores zero (the score is gauge-free), a rig scaled by a known
factor scores what a closed form says, and intrinsic errors are reported as given."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
from scipy.spatial.transform import Rotation

from calibrate.evaluate import compare_to_truth, volume_points
from rig.drivers.simulated.studio_rig import make_studio_rig
from rig.rig import Rig

#: Noise-free pixels triangulated over a few metres: float64 round-off, in mm.
EXACT_MM = 1e-6
#: The rotation error is ``arccos((tr dR - 1) / 2)``: at dR = I round-off eps in the trace gives
#: sqrt(2 eps) = 2e-8 rad (measured 1.7e-6 deg).
ROTATION_FLOOR_DEG = 1e-5


@pytest.fixture(scope="module")
def truth() -> Rig:
    return make_studio_rig(rng=np.random.default_rng(4))


def _seen_twice(rig: Rig, X: np.ndarray) -> np.ndarray:
    """(P,) points inside the image of at least two cameras (cv2.projectPoints)."""
    n = np.zeros(len(X), dtype=int)
    for cam in rig:
        uv, _ = cv2.projectPoints(X, cv2.Rodrigues(cam.R_cam_world)[0], cam.t_cam_world, cam.K,
                                  cam.dist)
        uv = uv[:, 0]
        z = X @ cam.R_cam_world[2] + cam.t_cam_world[2]
        n += (z > 0) & np.all((uv >= 0) & (uv <= np.array(cam.image_size) - 1), axis=1)
    return n >= 2


def test_a_rigidly_moved_rig_scores_zero(truth):
    R = Rotation.from_rotvec([0.2, -1.3, 2.0]).as_matrix()
    acc = compare_to_truth(truth.transformed(R, np.array([3.0, -1.0, 0.5])), truth)
    assert acc.triangulation_rms_mm < EXACT_MM
    assert acc.center_error_max_mm < EXACT_MM
    assert acc.rotation_error_max_deg < ROTATION_FLOOR_DEG
    assert acc.focal_error_max_pct == 0.0 and acc.principal_point_error_max_px == 0.0
    assert acc.n_points == int(_seen_twice(truth, volume_points()).sum())


def test_a_scaled_rig_scores_the_closed_form(truth):
    """Scaled by s about the world origin, the triangulated points are s X; the best rigid fit
    of s X onto X is the identity rotation and the centroid shift, leaving
    |(s - 1)(X - mean X)| per point, and likewise for the camera centres."""
    s = 1.002
    acc = compare_to_truth(truth.transformed(np.eye(3), np.zeros(3), scale=s), truth)
    X = volume_points()
    X = X[_seen_twice(truth, X)]
    m = X.mean(0)
    rms_mm = 1e3 * (s - 1) * np.sqrt(np.mean(np.sum((X - m) ** 2, axis=1)))
    centres = truth.centers_world()
    dc_mm = 1e3 * (s - 1) * np.linalg.norm(centres - m, axis=1)
    assert acc.triangulation_rms_mm == pytest.approx(rms_mm, rel=1e-6)
    assert acc.center_error_max_mm == pytest.approx(dc_mm.max(), rel=1e-6)
    assert acc.center_error_rms_mm == pytest.approx(np.sqrt(np.mean(dc_mm ** 2)), rel=1e-6)
    assert acc.rotation_error_max_deg < ROTATION_FLOOR_DEG


def test_intrinsic_errors_are_reported_as_made(truth):
    est = truth.copy()
    est[3].K[0, 0] *= 1.02
    est[5].K[1, 2] += 3.0
    est[5].K[0, 2] -= 4.0
    acc = compare_to_truth(est, truth)
    assert acc.focal_error_max_pct == pytest.approx(2.0, rel=1e-9)
    assert acc.principal_point_error_max_px == pytest.approx(5.0, rel=1e-9)
    assert acc.triangulation_rms_mm > 0.01  # the wrong intrinsics move the points
