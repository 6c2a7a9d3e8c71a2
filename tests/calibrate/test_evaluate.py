"""calibrate.evaluate.compare_to_truth, the score behind the calibration figures, against known
answers: a rig moved rigidly scores zero (the score is gauge-free), a rig scaled by a known
factor scores what a closed form says, intrinsic errors are reported as given, and a rig
perturbed camera by camera scores what an independent loop (OpenCV, scipy) computes."""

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


#: The same least-squares problems solved another way (SVD of the stacked DLT rows instead of
#: the eigenvectors of their normal matrix; scipy's Kabsch): float64 round-off on a 5 m studio,
#: amplified by the DLT's conditioning (measured 6e-9 mm and 7e-11 deg).
REFERENCE_MM = 1e-6
REFERENCE_DEG = 1e-8


def _brute_force_score(est: Rig, truth: Rig, X: np.ndarray) -> dict:
    """compare_to_truth's figures computed point by point and camera by camera with OpenCV and
    scipy: project with cv2.projectPoints, keep pixels inside the image, undistort with
    cv2.undistortPoints, triangulate each point by the SVD of its DLT rows, align with scipy's
    Kabsch, rotation errors as scipy's rotation magnitudes."""
    views = []
    for g, e in zip(truth.cameras, est.cameras, strict=True):
        uv, _ = cv2.projectPoints(X, cv2.Rodrigues(g.R_cam_world)[0], g.t_cam_world, g.K, g.dist)
        uv = uv[:, 0]
        inside = np.all((uv >= 0) & (uv <= np.array(g.image_size) - 1), axis=1)
        und = cv2.undistortPoints(uv.reshape(-1, 1, 2), e.K, e.dist, P=e.K)[:, 0]
        P = e.K @ np.hstack([e.R_cam_world, e.t_cam_world[:, None]])
        views.append((inside, und, P))
    pts, kept = [], []
    for i in range(len(X)):
        rows = []
        for inside, und, P in views:
            if inside[i]:
                u, v = und[i]
                rows += [u * P[2] - P[0], v * P[2] - P[1]]
        if len(rows) >= 4:
            h = np.linalg.svd(np.array(rows))[2][-1]
            pts.append(h[:3] / h[3])
            kept.append(i)
    Xe, Xt = np.array(pts), X[kept]
    me, mt = Xe.mean(0), Xt.mean(0)
    rot, _ = Rotation.align_vectors(Xt - mt, Xe - me)
    R = rot.as_matrix()
    t = mt - R @ me
    err = [np.linalg.norm(R @ p + t - q) for p, q in zip(Xe, Xt, strict=True)]
    dc, dr = [], []
    for g, e in zip(truth.cameras, est.cameras, strict=True):
        dc.append(np.linalg.norm(R @ e.center_world + t - g.center_world))
        dR = e.R_cam_world @ R.T @ g.R_cam_world.T
        dr.append(np.degrees(Rotation.from_matrix(dR).magnitude()))
    return {"triangulation_rms_mm": 1e3 * np.sqrt(np.mean(np.square(err))),
            "center_error_max_mm": 1e3 * max(dc),
            "center_error_rms_mm": 1e3 * np.sqrt(np.mean(np.square(dc))),
            "rotation_error_max_deg": max(dr), "n_points": len(kept)}


def test_a_perturbed_rig_scores_what_a_brute_force_loop_computes(truth):
    """Every camera moved by its own small rotation (about 0.1 deg) and shift (about 2 mm): no
    closed form, so the score is recomputed independently (:func:`_brute_force_score`)."""
    rng = np.random.default_rng(5)
    est = truth.copy()
    for cam in est.cameras:
        dR = Rotation.from_rotvec(rng.normal(0.0, np.radians(0.1), 3)).as_matrix()
        cam.R_cam_world = dR @ cam.R_cam_world
        cam.t_cam_world = cam.t_cam_world + rng.normal(0.0, 0.002, 3)
    X = volume_points(400)
    acc = compare_to_truth(est, truth, X)
    ref = _brute_force_score(est, truth, X)
    assert acc.n_points == ref["n_points"]
    assert acc.triangulation_rms_mm > 0.1  # a real error, not round-off
    for key in ("triangulation_rms_mm", "center_error_max_mm", "center_error_rms_mm"):
        assert abs(getattr(acc, key) - ref[key]) < REFERENCE_MM, key
    assert abs(acc.rotation_error_max_deg - ref["rotation_error_max_deg"]) < REFERENCE_DEG
