"""The real-data row's scoring (``bench/real_caliscope.py``, shared with
``tests/calibrate/test_real_caliscope.py``) on synthetic corners, without the recording: exact
corners of a known rig score zero, a calibration with the wrong focal length does not; the
row's table renders, and says so where the recording is missing."""

from __future__ import annotations

import cv2
import numpy as np

from bench.bench_calibration import markdown_real
from bench.real_caliscope import board_geometry, opencv_board

#: float64 DLT of exact projections: the board fits to well under a micrometre
EXACT_MM = 1e-3


def rig() -> dict[str, tuple]:
    K = np.array([[800.0, 0, 640], [0, 800, 360], [0, 0, 1]])
    d = np.array([-0.1, 0.02, 0, 0, 0])
    out = {}
    for k, yaw in enumerate((-0.3, 0.0, 0.3)):
        R = cv2.Rodrigues(np.array([0.0, yaw, 0.0]))[0]
        out[f"cam_{k}"] = (K, d, R, np.array([-0.3 * (k - 1), 0.0, 0.0]))
    return out


def corners(cams: dict, n: int = 6) -> dict:
    grid = np.asarray(opencv_board().getChessboardCorners(), np.float64)
    rng = np.random.default_rng(0)
    out = {}
    for f in range(n):
        R = cv2.Rodrigues(rng.normal(0, 0.3, 3))[0]
        t = np.array([rng.uniform(-0.1, 0.1), rng.uniform(-0.1, 0.1), rng.uniform(0.8, 1.2)])
        X = (grid - grid.mean(0)) @ R.T + t
        for c, (K, d, Rc, tc) in cams.items():
            uv, _ = cv2.projectPoints(X, cv2.Rodrigues(Rc)[0], tc, K, d)
            out[(c, f)] = (np.arange(len(grid)), uv.reshape(-1, 2))
    return out


def test_exact_corners_score_zero_and_a_wrong_focal_length_does_not():
    cams = rig()
    obs = corners(cams)
    g = board_geometry(cams, obs, list(range(6)))
    assert g["rms_mm"] < EXACT_MM and g["median_reprojection_px"] < 1e-6
    assert g["frame_sets"] == 6 and g["corners"] == 6 * 12
    wrong = {c: (K * np.diag([1.05, 1.05, 1.0]), d, R, t) for c, (K, d, R, t) in cams.items()}
    bad = board_geometry(wrong, obs, list(range(6)))
    assert bad["rms_mm"] > 100 * EXACT_MM and bad["median_reprojection_px"] > 0.01


def test_the_real_data_table_renders():
    assert "skipped (no data)" in markdown_real({"skipped": "no data"})
    g = {"rms_mm": 1.0, "median_mm": 0.5, "median_reprojection_px": 0.7, "frame_sets": 4,
         "corners": 40}
    row = {"ours": g, "peer": g, "ours_even_on_odd": g, "peer_on_odd": g, "verdict": "check",
           "calibrate_cpu_s": 10.0, "calibrate_wall_s": 20.0,
           "cameras": [{"camera": "cam_0", "views": 5, "rms_px": 0.5, "coverage": 0.2,
                        "fx": 800.0, "peer_fx": 900.0, "fx_vs_peer_pct": -11.1}]}
    text = markdown_real(row)
    assert "| ours, from the videos | every frame set (4) | 1.00 |" in text
    assert "| cam_0 | 5 | 0.50 | 20% | 800 / 900 | -11.1 % |" in text
