"""``studio keypoints`` on real multi-view video (issue 16): Pose2Sim's multi-person demo (4
synchronised video cameras, 1088 x 1920, 60 fps, 100 frames; a man on a treadmill, a woman
beside it, a bystander in the background of two cameras; the lab's Qualisys calibration; README
and LICENSE beside the data), run as a user would: MediaPipe on the videos, ``--people 3``, the
lab's ``Calib.qca.txt`` as ``--calibration``. Scored by the independent held-out check of
``bench/real_keypoints.py`` (OpenCV and a plain DLT; the points the suite filled in excluded),
which the benchmark shares (``bench/bench_keypoints.py``; the figures are in docs/keypoints.md).

Asserted: one person is the subject throughout (his mid-hip, triangulated here from every
view's own points, never jumps and stays on the treadmill; single views can still hold someone
else: in cam03's last frames the woman behind him, whom the filters partly remove,
docs/keypoints.md); what is met of the issue's targets. Not met, and so not asserted as met:
see :func:`test_targets_not_met_are_as_documented`.
"""

from __future__ import annotations

import numpy as np
import pytest

from bench import real_keypoints as rk

pytestmark = pytest.mark.slow

#: at 60 fps the subject's mid-hip moves a few cm a frame (measured on the output: at most
#: 0.053 m); 0.15 m a frame (9 m/s) is another person
MAX_STEP_M = 0.15
#: the subject stays on the treadmill (measured: within 0.40 m of the median mid-hip, 0.45 m in
#: the raw detections); the woman beside it stands 1.5-2 m from the man
MAX_FROM_MEDIAN_M = 0.8


@pytest.fixture(scope="module")
def result(tmp_path_factory) -> dict:
    pytest.importorskip("av")
    from capture.keypoints.mediapipe_detector import mediapipe_available

    if not mediapipe_available():
        pytest.skip("mediapipe is not installed (scripts/install_python_deps.sh)")
    root = rk.find_data()
    if root is None:
        pytest.skip(f"real data set {rk.SET!r} not found in {', '.join(map(str, rk.ROOTS))}")
    from bench.bench_keypoints import run_keypoints, score_run

    run = run_keypoints(root, tmp_path_factory.mktemp("real_kp"), "people3", workers=2)
    res = score_run(root, run)
    res["kp"] = rk.load_keypoints(run["kp"])
    res["raw_kp"] = rk.load_keypoints(run["raw"])
    res["cal"] = rk.read_qca(root / "Calib.qca.txt")
    return res


def _mid_hips(kp: dict, cal: dict) -> np.ndarray:
    """(F, 3) the mid-hip (landmark 8) triangulated from every view's own confident point."""
    F, C = kp["confidence"].shape[:2]
    P = rk.projection_matrices(cal, kp["cameras"])
    xn = np.stack([rk.undistort(kp["uv"][:, c, 8], *cal[n][:2])
                   for c, n in enumerate(kp["cameras"])], axis=1)  # (F, C, 2)
    use = (kp["confidence"][:, :, 8] >= rk.THRESHOLD) & (kp["source"][:, :, 8]
                                                         == rk.SOURCE_DETECTED)
    return rk.dlt(xn, P, use)


def test_one_subject_throughout(result) -> None:
    """The man on the treadmill in every frame: the association never lost him, and his mid-hip,
    triangulated here from every view's own points, stays on the treadmill without a jump (the
    raw detections' triangulation jumps by up to 0.24 m where one view holds a mirrored or
    wrong person, which the filters remove: only its spread is checked)."""
    assoc = result["association"]
    assert assoc["frames_without_subject"] == 0
    assert result["detector"]["person"] == "associate"
    for key in ("kp", "raw_kp"):
        X = _mid_hips(result[key], result["cal"])
        ok = np.all(np.isfinite(X), axis=-1)
        assert ok.mean() > 0.95, key
        spread = np.linalg.norm(X[ok] - np.median(X[ok], axis=0), axis=-1)
        assert spread.max() < MAX_FROM_MEDIAN_M, key
    steps = np.linalg.norm(np.diff(_mid_hips(result["kp"], result["cal"]), axis=0), axis=-1)
    assert np.nanmax(steps) < MAX_STEP_M, np.nanargmax(steps)


def test_what_is_met(result) -> None:
    """Of the issue's targets, on this clip with the lab calibration: the filtered bones are
    steadier than the raw detections' (measured 11.6 against 46.3 mm), and the filters halve
    the held-out p90 (70.0 against 152.1 px)."""
    t = result["targets"]
    assert t["filtered_bones_no_less_steady"], t
    assert result["filtered"]["held_out"]["p90_px"] < 0.6 * result["raw"]["held_out"]["p90_px"]


def test_targets_not_met_are_as_documented(result) -> None:
    """Not met on this clip with the lab calibration (docs/keypoints.md, "Real video"):
    held-out median <= 0.7 x the raw detections' (measured 0.88 x: 23.6 against 26.8 px),
    bone-length std <= 10 mm (11.6 mm); coverage >= 0.95 is (0.978; 0.948 before the
    association's consensus check); against the output's own views (``held_out_own``,
    measured 0.76 x: 20.5 against 26.8 px). Guarded here only against getting worse than
    measured."""
    t = result["targets"]
    assert t["held_out_median_ratio"] < 0.9, t
    assert t["held_out_own_median_ratio"] < 0.8, t
    assert t["bone_std_mm"] < 13.0, t
    assert t["coverage"] > 0.93, t
