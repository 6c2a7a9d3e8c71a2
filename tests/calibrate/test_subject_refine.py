"""``studio calibrate refine``: the extrinsics refined from a subject's keypoints
(:mod:`calibrate.subject_refine`), against the truth of a simulated ring.

The scene: the 21-landmark stick figure of ``tests/capture/keypoints/synthetic.py`` (turning,
swinging its limbs, on a 0.3 m circle) seen by the simulated 8-camera ring; keypoints are its
true projections with 2 px noise and 3 % gross outliers (60 px), all at confidence 0.9. The
"board calibration" is the true rig with two cameras moved by a known 0.5 degree rotation and
a 30 mm centre move (seeded directions): the refinement must bring those two back and keep
the other six exactly as they were.
"""

from __future__ import annotations

import numpy as np
import pytest

from calibrate.evaluate import compare_to_truth
from calibrate.subject_acceptance import correlation_inflation
from calibrate.subject_observations import Observations
from calibrate.subject_refine import SubjectRefineConfig, refine_from_subject, split_frames
from calibrate.subject_report import pose_error
from calibrate.subject_solver import Problem, changed_pose, left_jacobian
from rig.cli.main import main
from rig.errors import ConfigError
from rig.formats.keypoints import Keypoints, write_keypoints
from rig.formats.studio import read_calibration, write_calibration
from rig.geometry.projection import project
from rig.geometry.rotations import matrix_to_rodrigues, rodrigues_to_matrix
from tests.capture.keypoints.synthetic import synthetic_tracks

MOVED = (2, 5)
MOVE_DEG, MOVE_MM = 1.0, 50.0
NOISE_PX, OUTLIER_RATE, OUTLIER_PX = 2.0, 0.03, 60.0
#: the moved cameras must come back to within this fraction of how far they were moved: the
#: noise leaves 0.09-0.21 degrees and 5-14 mm (seeds 4 and 5, 60 frames of 2 px keypoints, the
#: default prior of 1 degree and 50 mm), mostly along the two weak motions (a camera orbiting
#: the small figure while it turns to keep it in view: standard deviations 3-5 mm there,
#: 0.05 mm in the others)
MAX_REMAINING_FRACTION = 0.35
#: the remaining error against the reported covariance: chi-square 6 dof at 0.999 (measured
#: 1.8-4.2 sigmas)
MAX_ERROR_SIGMAS = 4.7


def _scene(n_frames: int = 60, seed: int = 4):
    rng = np.random.default_rng(seed)
    truth, _, uv = synthetic_tracks(n_frames, n_cameras=8)
    F, C, M, _ = uv.shape
    noisy = uv + rng.normal(0.0, NOISE_PX, uv.shape)
    out = rng.random((F, C, M)) < OUTLIER_RATE
    noisy[out] += rng.choice([-1.0, 1.0], (int(out.sum()), 2)) * OUTLIER_PX
    board = truth.copy()
    for c in MOVED:
        cam = truth[c]
        phi, d = rng.normal(size=3), rng.normal(size=3)
        phi *= np.radians(MOVE_DEG) / np.linalg.norm(phi)
        d *= MOVE_MM / 1000.0 / np.linalg.norm(d)
        board.cameras[c] = cam.with_pose(*changed_pose(cam.R_cam_world, cam.center_world,
                                                       phi, d))
    kp = Keypoints(truth.names, np.arange(F), noisy, np.full((F, C, M), 0.9), "test")
    return truth, board, kp


@pytest.fixture(scope="module")
def scene():
    return _scene()


@pytest.fixture(scope="module")
def refined(scene):
    _, board, kp = scene
    return refine_from_subject(board, kp)


def test_left_jacobian_first_order():
    rng = np.random.default_rng(0)
    for phi in (rng.normal(size=3) * 0.3, np.array([1e-6, -2e-6, 0.0]), np.zeros(3)):
        d = rng.normal(size=3) * 1e-6
        lhs = rodrigues_to_matrix(phi + d)
        rhs = rodrigues_to_matrix(left_jacobian(phi) @ d) @ rodrigues_to_matrix(phi)
        assert np.abs(lhs - rhs).max() < 1e-11  # second order in |d| = 1e-6


def test_jacobian_matches_finite_differences(scene):
    """The analytic d r / d X and d r / d (phi, dC) against central differences of the
    residuals, at a state away from zero (non-zero phi exercises the left Jacobian)."""
    truth, board, kp = scene
    rng = np.random.default_rng(1)
    F = 3
    uv = np.moveaxis(kp.uv[:F], 1, 0).reshape(len(truth), -1, 2)
    cam, point = np.nonzero(np.isfinite(uv[..., 0]))
    obs = Observations(cam, point, uv[cam, point], rng.uniform(0.5, 1.0, len(cam)),
                        uv.shape[1], np.zeros(uv.shape[1], dtype=np.int64),
                        np.zeros(uv.shape[1], dtype=np.int64))
    X = np.moveaxis(synthetic_tracks(F, n_cameras=8)[1], 0, 0).reshape(-1, 3)
    prob = Problem(board, obs, np.array([0, 3, 5]), "mean")
    p = rng.normal(size=(3, 6)) * np.array([0.05] * 3 + [0.02] * 3)
    r, JX, Jc = prob.evaluate(p, X)
    h = 1e-7
    for k in range(18):
        dp = np.zeros(18)
        dp[k] = h
        num = (prob.evaluate(p + dp.reshape(3, 6), X, False)[0]
               - prob.evaluate(p - dp.reshape(3, 6), X, False)[0]) / (2 * h)
        slot = prob.slot[obs.cam]
        ana = np.where((slot == k // 6)[:, None], Jc[:, :, k % 6], 0.0)
        assert np.abs(num - ana).max() < 1e-4 * max(1.0, np.abs(ana).max())
    for i in range(3):
        dX = np.zeros_like(X)
        dX[:, i] = h
        num = (prob.evaluate(p, X + dX, False)[0] - prob.evaluate(p, X - dX, False)[0]) / (2 * h)
        assert np.abs(num - JX[:, :, i]).max() < 1e-4 * np.abs(JX).max()


def test_moved_cameras_come_back_and_the_others_are_kept(scene, refined):
    truth, board, _ = scene
    res = refined
    before, after = pose_error(board, truth), pose_error(res.rig, truth)
    assert res.accepted == [truth[c].name for c in MOVED]
    for c in MOVED:
        (_, rb, cb), (_, ra, ca) = before[c], after[c]
        assert rb == pytest.approx(MOVE_DEG, abs=1e-9) and cb == pytest.approx(MOVE_MM, abs=1e-6)
        print(truth[c].name, f"{rb:.3f} -> {ra:.3f} deg, {cb:.1f} -> {ca:.1f} mm")
        assert ra < MAX_REMAINING_FRACTION * rb and ca < MAX_REMAINING_FRACTION * cb
        # the remaining error is within the reported uncertainty
        ch = res.changes[c]
        e = np.concatenate([matrix_to_rodrigues(truth[c].R_world_cam @ res.rig[c].R_cam_world),
                            truth[c].center_world - res.rig[c].center_world])
        assert np.sqrt(e @ np.linalg.solve(ch.covariance, e)) < MAX_ERROR_SIGMAS
    for c in range(len(truth)):
        if c in MOVED:
            continue
        assert not res.changes[c].accepted and "not significant" in res.changes[c].reason
        np.testing.assert_array_equal(res.rig[c].R_cam_world, board[c].R_cam_world)
        np.testing.assert_array_equal(res.rig[c].t_cam_world, board[c].t_cam_world)
        np.testing.assert_array_equal(res.rig[c].K, board[c].K)
    assert "kept" in res.gauge
    # the volume triangulated through the rig (gauge-free): the moved cameras' error gone
    acc_b, acc_a = compare_to_truth(board, truth), compare_to_truth(res.rig, truth)
    assert acc_a.triangulation_rms_mm < 0.3 * acc_b.triangulation_rms_mm
    # the held-out frames: the error falls, in the moved cameras most
    hb, ha = res.held_out_before, res.held_out_after
    assert len(res.held_out_frames) == 30 and not set(res.held_out_frames) & set(res.fit_frames)
    assert ha.loo_median_px < 0.8 * hb.loo_median_px
    for c in MOVED:
        n = truth[c].name
        assert ha.per_camera[n]["loo_median_px"] < 0.6 * hb.per_camera[n]["loo_median_px"]
    # the noise level is found (2 px per coordinate; the outliers are down-weighted)
    assert res.sigma_px == pytest.approx(NOISE_PX, rel=0.15)
    assert res.n_outliers > 0


def test_nothing_moved_nothing_changes(scene):
    truth, _, kp = scene
    res = refine_from_subject(truth, kp)
    assert res.accepted == []
    for a, b in zip(res.rig, truth):
        np.testing.assert_array_equal(a.R_cam_world, b.R_cam_world)
        np.testing.assert_array_equal(a.t_cam_world, b.t_cam_world)


def test_no_gauge_round_is_a_config_error(scene):
    truth, board, kp = scene
    with pytest.raises(ConfigError, match="max_gauge_rounds is 0"):
        refine_from_subject(board, kp, SubjectRefineConfig(max_gauge_rounds=0))


def test_too_little_evidence_is_refused(scene):
    """A moved camera with keypoints in 5 frames only keeps its board pose, and says why."""
    truth, board, kp = scene
    kp = kp.copy()
    c = MOVED[0]
    kp.uv[5:, c] = np.nan
    kp.confidence[5:, c] = 0.0
    res = refine_from_subject(board, Keypoints(kp.cameras, kp.frames, kp.uv, kp.confidence,
                                               "test"))
    assert not res.changes[c].accepted and "too little evidence" in res.changes[c].reason
    np.testing.assert_array_equal(res.rig[c].R_cam_world, board[c].R_cam_world)
    assert res.changes[MOVED[1]].accepted


def test_a_change_the_held_out_frames_contradict_is_refused(scene):
    """A camera that 'moved' only in the fitted frames (its keypoints there made through a pose
    turned by 1 degree, in the held-out frames through its board pose): significant in the fit,
    refused by the held-out frames."""
    truth, _, kp = scene
    c = MOVED[0]
    cam = truth[c]
    moved = cam.with_pose(*changed_pose(cam.R_cam_world, cam.center_world,
                                        np.radians([1.0, 0.0, 0.0]), np.zeros(3)))
    X = synthetic_tracks(kp.n_frames, n_cameras=8)[1]
    fit = ~split_frames(kp.n_frames, 10, 2)
    uv = kp.uv.copy()
    rng = np.random.default_rng(9)
    uv[fit, c] = project(X[fit], moved) + rng.normal(0.0, NOISE_PX, (int(fit.sum()), 21, 2))
    res = refine_from_subject(truth, Keypoints(kp.cameras, kp.frames, uv, kp.confidence, "t"))
    ch = res.changes[c]
    assert not ch.accepted and "held-out frames do not support" in ch.reason
    assert ch.mahalanobis > 4.7  # the fit alone would have taken it
    np.testing.assert_array_equal(res.rig[c].R_cam_world, truth[c].R_cam_world)


def _tracks_obs(F: int, C: int = 3, M: int = 21) -> Observations:
    f, c, m = np.meshgrid(np.arange(F), np.arange(C), np.arange(M), indexing="ij")
    return Observations(c.reshape(-1), (f * M + m).reshape(-1), np.zeros((F * C * M, 2)),
                         np.ones(F * C * M), F * M, np.repeat(np.arange(F), M),
                         np.tile(np.arange(M), F))


@pytest.mark.parametrize("rho", [0.0, 0.6, 0.9])
def test_correlation_inflation_of_an_ar1_series(rho):
    """Residuals that follow an AR(1) series along each (camera, landmark) track widen sigma by
    sqrt((1 + rho) / (1 - rho)) (1, 2 and 4.36; the sum stops where rho^k < 0.05, 3 % low at
    0.9); frames 100 apart give no pairs within 50 lags: no widening."""
    rng = np.random.default_rng(2)
    C, M, F = 3, 21, 400
    e = np.zeros((F, C, M, 2))
    e[0] = rng.normal(size=(C, M, 2))
    for t in range(1, F):
        e[t] = rho * e[t - 1] + np.sqrt(1 - rho**2) * rng.normal(size=(C, M, 2))
    obs = _tracks_obs(F, C, M)
    got = correlation_inflation(obs, e.reshape(-1, 2), np.arange(F), 1.0)
    assert got == pytest.approx(np.sqrt((1 + rho) / (1 - rho)), rel=0.06)
    assert correlation_inflation(obs, e.reshape(-1, 2), 100 * np.arange(F), 1.0) == 1.0


def test_correlation_inflation_of_smoothed_noise():
    """White noise through an 11-tap moving average (as a keypoint filter smooths): sqrt(11)."""
    rng = np.random.default_rng(3)
    C, M, F, n = 3, 21, 600, 11
    w = rng.normal(size=(F + n - 1, C, M, 2))
    e = np.stack([w[t: t + n].mean(axis=0) for t in range(F)])
    got = correlation_inflation(_tracks_obs(F, C, M), e.reshape(-1, 2), np.arange(F), 1.0)
    assert got == pytest.approx(np.sqrt(n), rel=0.06)


def test_split_frames():
    held = split_frames(45, 10, 2)
    assert held.tolist() == [False] * 10 + [True] * 10 + [False] * 10 + [True] * 10 + [False] * 5
    assert not split_frames(45, 10, 0).any()


def test_cli(scene, tmp_path, capsys):
    truth, board, kp = scene
    cal, kpf, true = tmp_path / "board.yaml", tmp_path / "kp.npz", tmp_path / "truth.yaml"
    write_calibration(board, cal)
    write_calibration(truth, true)
    write_keypoints(kpf, kp)
    out = tmp_path / "refined.yaml"
    code = main(["calibrate", "refine", str(cal), "--keypoints", str(kpf), "-o", str(out),
                 "--report", str(tmp_path / "r.html"), "--truth", str(true)])
    text = capsys.readouterr().out
    assert code == 0, text
    refined = read_calibration(out)
    assert refined.extra["subject_refinement"]["accepted"] == [truth[c].name for c in MOVED]
    assert refined[MOVED[0]].extra["refined_from_subject"]["accepted"] is True
    assert "ACCEPTED" in text and "rotation error 1.000 ->" in text
    assert "Extrinsics refined" in (tmp_path / "r.html").read_text()
    # an existing output is not overwritten
    code = main(["calibrate", "refine", str(cal), "--keypoints", str(kpf), "-o", str(out)])
    err = capsys.readouterr().err
    assert code == 2 and "already exists" in err


@pytest.mark.parametrize("case", ["no keypoints file", "not keypoints", "other cameras",
                                  "bad calibration", "bad prior"])
def test_cli_bad_input_is_one_line(scene, tmp_path, capsys, case):
    truth, board, kp = scene
    cal, kpf = tmp_path / "board.yaml", tmp_path / "kp.npz"
    write_calibration(board, cal)
    write_keypoints(kpf, kp)
    args = ["calibrate", "refine", str(cal), "--keypoints", str(kpf), "-o",
            str(tmp_path / "out.yaml")]
    if case == "no keypoints file":
        args[4] = str(tmp_path / "missing.npz")
        expect = "missing.npz"
    elif case == "not keypoints":
        np.savez(tmp_path / "other.npz", a=np.zeros(3))
        args[4] = str(tmp_path / "other.npz")
        expect = "other.npz"
    elif case == "other cameras":
        write_keypoints(kpf, Keypoints([f"x{c}" for c in range(len(truth))], kp.frames, kp.uv,
                                       kp.confidence, "test"))
        expect = "not in"
    elif case == "bad calibration":
        (tmp_path / "bad.yaml").write_text("cameras: [1, 2\n")
        args[2] = str(tmp_path / "bad.yaml")
        expect = "bad.yaml"
    else:
        args += ["--prior-deg", "0.5", "--prior-mm", "0"]
        expect = "--prior-mm"
    code = main(args)
    err = capsys.readouterr().err
    assert code == 2
    assert len(err.strip().splitlines()) == 1 and expect in err, err
    assert not (tmp_path / "out.yaml").exists()


def test_board_calibration_cli_is_unchanged(tmp_path, capsys):
    """``studio calibrate CAPTURE ...`` still runs the board calibration (here: its error for a
    missing board file), and a folder named like the sub-command is a capture."""
    (tmp_path / "refine").mkdir()
    import os

    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        code = main(["calibrate", "refine", "--board", "nope.yaml", "-o", "c.yaml"])
    finally:
        os.chdir(cwd)
    err = capsys.readouterr().err
    assert code == 2 and "nope.yaml" in err
