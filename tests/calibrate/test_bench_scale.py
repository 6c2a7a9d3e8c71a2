"""The scale benchmark (bench/bench_calibration_scale.py) on a small take: the hand-held
trajectory is smooth, holds still at its key poses and reaches each; the capture is rendered
once and reused; ``studio calibrate`` runs on it end to end and its input counts add up; OpenCV
searches the same frames; the tables are written from the result."""

from __future__ import annotations

import numpy as np
import pytest

from bench import bench_calibration_scale as bs
from bench.scale_capture import FPS, ScaleCaptureSpec, hand_held_trajectory, plate_in_view
from rig.drivers.simulated.studio_rig import StudioRigConfig, make_studio_rig
from rig.sim.calibration_capture import default_calibration_board

pytest.importorskip("av")

#: a hand-held board moves at most this fast (m/s; a brisk arm movement is 1-3 m/s)
MAX_SPEED_M_S = 4.0
#: the holds: the board's centre moves less than this between frames (tremor only), mm
HOLD_STEP_MM = 0.5
SMALL = ScaleCaptureSpec(n_cameras=4, n_frames=240, image_size=(640, 360), seed=3)


def test_hand_held_trajectory_is_smooth_holds_still_and_leaves_cameras():
    rng = np.random.default_rng(5)
    rig = make_studio_rig(StudioRigConfig(n_cameras=6, image_size=(1280, 720)), rng=rng)
    board = default_calibration_board()
    R, t = hand_held_trajectory(rig, board, 450, rng)
    assert R.shape == (450, 3, 3) and t.shape == (450, 3)
    assert np.allclose(R @ R.transpose(0, 2, 1), np.eye(3), atol=1e-9)
    centre = np.einsum("fij,j->fi", R, board.center_board) + t
    step = np.linalg.norm(np.diff(centre, axis=0), axis=1)  # (F - 1,) metres a frame
    assert step.max() * FPS < MAX_SPEED_M_S
    assert np.mean(step < HOLD_STEP_MM * 1e-3) > 0.1  # it holds still, now and then
    assert np.mean(step > 10 * HOLD_STEP_MM * 1e-3) > 0.3  # and it moves
    assert abs(centre[0, 2]) < 0.01  # the take starts with the board on the floor
    from rig.sim.boards import corner_visibility

    seen = np.array([[corner_visibility(c, board, R[f], t[f])[1].sum() >= 6
                      for f in range(0, 450, 15)] for c in rig.cameras])
    assert seen.any(axis=1).all()  # every camera sees the face at some point
    assert seen.mean() < 0.7  # and not all the time
    cam = rig.cameras[0]
    axis = cam.R_cam_world.T @ [0.0, 0.0, 1.0]  # the optical axis, world frame
    point = np.zeros((1, 3))
    assert plate_in_view(cam, point, np.eye(3), cam.center_world + 2.0 * axis)
    assert not plate_in_view(cam, point, np.eye(3), cam.center_world - 2.0 * axis)  # behind


@pytest.mark.slow  # about 40 CPU s: a render, `studio calibrate` and OpenCV over 960 frames
def test_measured_run_times_studio_calibrate_and_opencv_on_the_same_frames(tmp_path):
    res = bs.measured_run(tmp_path, SMALL, workers=2)
    capture = tmp_path / "cache" / SMALL.name
    stamp = (capture / "cam00.mp4").stat().st_mtime_ns
    o, cv = res["ours"], res["opencv"]
    assert "error" not in o, o.get("error")
    n = SMALL.n_cameras * SMALL.n_frames
    assert o["frames_decoded"] == n and cv["frames"] == n
    assert o["frames_skipped_by_subsampling"] + o["frames_searched"] == n
    assert 0 <= o["frames_ended_by_quick_test"] <= o["frames_searched"] - o["views"]
    assert o["views"] > 0 and res["truth"]["views"] > 0
    assert cv["views"] > 0 and cv["decode_cpu_s"] > 0 and cv["detect_cpu_s"] > 0
    assert o["cpu_s"] > 0 and o["wall_s"] > 0 and len(o["load_start"]) == 3
    assert np.isfinite(o["triangulation_rms_mm"]) and o["verdict"]
    # the capture is rendered once: a second run reuses it
    again = bs.render_scale_capture(capture, SMALL)
    assert again == res["render"] and (capture / "cam00.mp4").stat().st_mtime_ns == stamp
    full = {"machine": {"cpus": 2}, "measured": res, "solvers": {"skipped": "test"}}
    table = bs.markdown_tables(full)
    assert "`studio calibrate`, end to end" in table and "skipped (test)" in table
    assert set(bs.summary(full)) == {"scale_wall_s", "scale_cpu_s", "scale_target_met",
                                     "scale_triangulation_rms_mm", "scale_opencv_detection_cpu_s"}


def test_input_notes_that_are_not_there_give_no_counts():
    assert bs.parse_input_notes("calibrated 4 cameras in 3.0 s") == {}


def test_make_bench_runs_the_scale_benchmark_after_the_one_that_measures_the_corner_noise():
    from bench.run_all import discover

    order = [m for m, runnable in discover() if runnable]
    assert order.index("bench_calibration") < order.index("bench_calibration_scale")
