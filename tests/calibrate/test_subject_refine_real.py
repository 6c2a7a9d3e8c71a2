"""``studio calibrate refine`` on real video: the lab's Qualisys calibration of Pose2Sim's
multi-person demo (4 cameras; cam01 and cam03 about 20 px off, docs/keypoints.md) refined from
the suite's own MediaPipe keypoints of the clip (``tests/data/pose2sim_multiperson_4cam/
keypoints``, ``--people 3``), scored by the independent held-out check of
``bench/real_keypoints.py`` (OpenCV and a plain DLT; the refined calibration written as a
Qualisys file and read back by that module's own reader) on the frames the fit did not use.

Measured (docs/calibration.md): every camera's change accepted (5.0-6.9 sigmas once the
keypoints' frame-to-frame correlation widens the sigmas 3.5 times); filtered keypoints'
held-out median 26.0 -> 17.5 px on those frames, raw detections' 31.7 -> 23.9 px; cam01's
offset (+23.4, +4.8) and cam03's (+24.7, +3.7) px down to under 1 px.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bench import real_keypoints as rk
from calibrate.subject_refine import SubjectRefineConfig, split_frames
from rig.cli.main import main
from rig.formats.registry import write_rig
from rig.formats.studio import read_calibration

DATA = Path(__file__).resolve().parents[1] / "data" / "pose2sim_multiperson_4cam"
#: the held-out medians must fall at least this much (measured 0.67 filtered, 0.75 raw; 0.76
#: and 0.81 when only cam03's change was accepted, an earlier version)
MAX_FILTERED_RATIO, MAX_RAW_RATIO = 0.85, 0.9
#: the lab calibration's constant offsets in cam01 and cam03 (23-25 px) gone (measured 0.6 and
#: 2.3 px; 4.9 and 2.4 with cam03's change alone)
MAX_OFFSET_PX = 8.0


def _frames(kp: dict, rows: np.ndarray) -> dict:
    out = dict(kp)
    for key in ("frames", "uv", "confidence", "source"):
        out[key] = kp[key][rows]
    return out


@pytest.fixture(scope="module")
def refined(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("refine_real")
    out = tmp / "refined.yaml"
    code = main(["calibrate", "refine", str(DATA / "Calib.qca.txt"), "--keypoints",
                 str(DATA / "keypoints" / "people3.npz"), "-o", str(out)])
    assert code == 0
    rig = read_calibration(out)
    qca = tmp / "refined.qca.txt"
    write_rig(rig, qca, "qualisys")
    return rig, rk.read_qca(qca)


def test_held_out_error_falls(refined):
    rig, cal_after = refined
    cal_before = rk.read_qca(DATA / "Calib.qca.txt")
    kp = rk.load_keypoints(DATA / "keypoints" / "people3.npz")
    raw = rk.load_keypoints(DATA / "keypoints" / "people3_raw.npz")
    cfg = SubjectRefineConfig()
    rows = split_frames(len(kp["frames"]), cfg.block_frames, cfg.held_out_every)
    assert rig.extra["subject_refinement"]["held_out_frames"] == int(rows.sum()) == 50
    kp, raw = _frames(kp, rows), _frames(raw, rows)
    b, a = rk.held_out(kp, raw, cal_before), rk.held_out(kp, raw, cal_after)
    rb, ra = rk.held_out(raw, raw, cal_before), rk.held_out(raw, raw, cal_after)
    print(f"held-out median filtered {b['median_px']:.1f} -> {a['median_px']:.1f} px, raw "
          f"{rb['median_px']:.1f} -> {ra['median_px']:.1f} px")
    assert a["median_px"] < MAX_FILTERED_RATIO * b["median_px"]
    assert ra["median_px"] < MAX_RAW_RATIO * rb["median_px"]
    for cam in ("cam01", "cam03"):
        assert np.hypot(*b["per_camera"][cam]["offset_px"]) > 20.0
        assert np.hypot(*a["per_camera"][cam]["offset_px"]) < MAX_OFFSET_PX


def test_lenses_held_and_qualisys_round_trip(refined):
    """The refined calibration keeps every lens as the lab's file has it, and its Qualisys copy
    reads back (independently) as the same cameras."""
    rig, cal_after = refined
    lab = rk.read_qca(DATA / "Calib.qca.txt")
    for cam in rig.cameras:
        K, dist, R, t = cal_after[cam.name]
        np.testing.assert_allclose(K, lab[cam.name][0], atol=1e-9)
        np.testing.assert_allclose(dist, lab[cam.name][1], atol=1e-12)
        np.testing.assert_allclose(R, cam.R_cam_world, atol=1e-9)
        np.testing.assert_allclose(t, cam.t_cam_world, atol=1e-6)
