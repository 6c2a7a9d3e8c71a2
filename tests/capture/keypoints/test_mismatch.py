"""The multi-view filter's test of each detection (FilterConfig.mismatch): with OpenPose-like
confidences (near 0.65) the filtered bones are no less steady than the raw ones, the decision
does not depend on the confidence's level, and a camera whose detections all sit ~30 px off (a
miscalibrated camera) is reported with its offset instead of losing its detections."""

from __future__ import annotations

import numpy as np
import pytest

from capture.keypoints.filtering import FilterConfig, filter_keypoints
from rig.formats.keypoints import SOURCE_REPROJECTED, Keypoints
from rig.geometry.triangulation import triangulate
from tests.capture.keypoints.simsession import keypoints_against
from tests.capture.keypoints.synthetic import as_keypoints, synthetic_tracks

F = 100
NOISE_PX = 2.0
OUTLIER_PX = 60.0
#: the miscalibrated camera's constant offset: 30 px
OFFSET_PX = np.array([24.0, -18.0])
#: stick-figure bones (studio landmark indices): arms, legs, the trunk
BONES = ((1, 2), (2, 3), (3, 4), (1, 5), (5, 6), (6, 7), (8, 9), (9, 10), (10, 11), (8, 12),
         (12, 13), (13, 14), (1, 8))


@pytest.fixture(scope="module")
def four_cameras():
    return synthetic_tracks(F, n_cameras=4)


def _detections(rig, uv, seed: int, *, outlier_rate: float, conf_range=(0.55, 0.75),
                offset_camera: int | None = None) -> tuple[Keypoints, np.ndarray]:
    rng = np.random.default_rng(seed)
    noisy = uv + rng.normal(0.0, NOISE_PX, uv.shape)
    jump = rng.random(uv.shape[:3]) < outlier_rate
    angle = rng.uniform(0.0, 2 * np.pi, int(jump.sum()))
    noisy[jump] += OUTLIER_PX * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    if offset_camera is not None:
        noisy[:, offset_camera] += OFFSET_PX
    conf = rng.uniform(*conf_range, uv.shape[:3])
    return as_keypoints(rig, noisy, conf), jump


def bone_std_mm(kp: Keypoints, rig) -> float:
    """Mean over the bones of the std over frames of the bone lengths triangulated from the
    confident detections (confidences as weights), millimetres."""
    ok = kp.confident()
    X = triangulate(np.where(ok[..., None], kp.uv, np.nan), [rig[c] for c in kp.cameras],
                    np.where(ok, kp.confidence, 0.0))
    lengths = np.stack([np.linalg.norm(X[:, a] - X[:, b], axis=-1) for a, b in BONES], axis=1)
    return 1000.0 * float(np.nanmean(np.nanstd(lengths, axis=0)))


@pytest.mark.parametrize("outlier_rate", [0.0, 0.03])
def test_openpose_like_bones_no_less_steady(four_cameras, outlier_rate) -> None:
    rig, _, uv = four_cameras
    raw, _ = _detections(rig, uv, 1, outlier_rate=outlier_rate)
    for temporal in ("none", "savgol"):
        out, _ = filter_keypoints(raw, rig, FilterConfig(temporal=temporal))
        assert bone_std_mm(out, rig) <= bone_std_mm(raw, rig)
        assert out.confident().mean() >= 0.99


def test_decision_does_not_depend_on_the_confidence_level(four_cameras) -> None:
    """The same pixels with confidences near 0.65 (OpenPose) and the same scaled to near 0.9
    (BlazePose): the residual test drops the same detections; the Cauchy down-weighting drops
    more of the first. (A common scale leaves the weighted triangulation unchanged.)"""
    rig, _, uv = four_cameras
    low, jump = _detections(rig, uv, 2, outlier_rate=0.03)
    high = as_keypoints(rig, low.uv, low.confidence / 0.75)
    cfg = FilterConfig(temporal="none", fill_gaps=False, temporal_outlier_frac=0.0,
                       max_gap_frames=0)
    a, rep_a = filter_keypoints(low, rig, cfg)
    b, rep_b = filter_keypoints(high, rig, cfg)
    np.testing.assert_array_equal(a.confident(), b.confident())
    # the 60 px jumps are caught but where two fall on the same landmark and frame (with 4
    # cameras, about 6 x 0.03^2 of them); a jump also spoils the point the other views are
    # judged by, so some of its neighbours go too
    assert (a.confident() & jump).sum() <= 0.01 * jump.sum()
    assert rep_a.downweighted_to_missing < 2.5 * jump.sum()
    cauchy = FilterConfig(temporal="none", fill_gaps=False, temporal_outlier_frac=0.0,
                          max_gap_frames=0, mismatch="cauchy")
    _, rep_c_low = filter_keypoints(low, rig, cauchy)
    _, rep_c_high = filter_keypoints(high, rig, cauchy)
    assert rep_c_low.downweighted_to_missing > rep_c_high.downweighted_to_missing


def test_miscalibrated_camera_reported_not_rejected(four_cameras) -> None:
    rig, _, uv = four_cameras
    clean, _ = _detections(rig, uv, 3, outlier_rate=0.03)
    shifted, _ = _detections(rig, uv, 3, outlier_rate=0.03, offset_camera=1)
    out0, rep0 = filter_keypoints(clean, rig, FilterConfig(temporal="none"))
    out1, rep1 = filter_keypoints(shifted, rig, FilterConfig(temporal="none"))
    # the offset is the camera's, to a pixel (2 px noise, 2,100 points); the others near 0
    np.testing.assert_allclose(rep1.camera_offsets_px["cam01"], OFFSET_PX, atol=1.0)
    for name in ("cam00", "cam02", "cam03"):
        assert np.linalg.norm(rep1.camera_offsets_px[name]) < 1.0
        assert np.linalg.norm(rep0.camera_offsets_px[name]) < 1.0
    # its detections are judged as a well-calibrated camera's are
    n0, n1 = rep0.downweighted_per_camera["cam01"], rep1.downweighted_per_camera["cam01"]
    assert n1 <= 1.1 * n0 + 5
    filled = (out1.source == SOURCE_REPROJECTED)[:, 1]
    assert filled.sum() <= 1.1 * (out0.source == SOURCE_REPROJECTED)[:, 1].sum() + 5
    # fills in that camera land where its detector would have seen the point: offset included
    err = np.linalg.norm(out1.uv[:, 1] - (uv[:, 1] + OFFSET_PX), axis=-1)
    assert np.median(err[filled]) < 2 * NOISE_PX
    # the old rule takes the offset for detection errors
    _, rep_c = filter_keypoints(shifted, rig, FilterConfig(temporal="none", mismatch="cauchy"))
    assert rep_c.downweighted_per_camera["cam01"] > 10 * n1


def test_cli_reports_a_miscalibrated_camera(sim_session, tmp_path, capsys) -> None:
    """The true detections against a calibration whose cam01 looks 30 px off (its principal
    point moved): the offset is printed and recorded, opposite to the move."""
    from rig.formats.keypoints import read_keypoints
    from rig.formats.studio import read_calibration

    rig = read_calibration(sim_session / "ground_truth" / "calibration.yaml")
    rig.cameras[1].K[0, 2] += 24.0
    rig.cameras[1].K[1, 2] -= 18.0
    rc, out = keypoints_against(sim_session, rig, tmp_path)
    printed = capsys.readouterr().out
    assert rc == 0
    assert "cam01 (-24.0, +18.0) px" in printed.replace("\n", " ")
    report = read_keypoints(out).info["filter"]["report"]
    np.testing.assert_allclose(report["camera_offsets_px"]["cam01"], -OFFSET_PX, atol=0.5)
    assert report["downweighted_per_camera"]["cam01"] == 0


def test_single_frame_still_judged(four_cameras) -> None:
    """One frame of 4 cameras (the T-pose set's case): too few samples per landmark for its own
    noise estimate, so the pooled one judges it; the jumps still go."""
    rig, _, uv = four_cameras
    raw, jump = _detections(rig, uv[:1], 4, outlier_rate=0.05)
    out, rep = filter_keypoints(raw, rig, FilterConfig(temporal="none", fill_gaps=False))
    assert jump.any() and rep.downweighted_to_missing >= jump.sum() - 1
    assert (out.confident() & jump).sum() <= 1
