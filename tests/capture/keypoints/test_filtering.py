"""Keypoint filters on synthetic tracks with known truth (tests/capture/keypoints/synthetic.py):
noise reduced, swaps fixed, gaps filled, outliers down-weighted, the 0.4 threshold."""

from __future__ import annotations

import numpy as np
import pytest

from capture.keypoints.filtering import (
    FilterConfig,
    filter_keypoints,
    savgol,
    savgol_matrix,
    temporal_filter,
)
from rig.errors import ConfigError
from rig.formats.keypoints import (
    SOURCE_DETECTED,
    SOURCE_INTERPOLATED,
    SOURCE_REPROJECTED,
    Keypoints,
)
from tests.capture.keypoints.synthetic import as_keypoints, mirror_views, synthetic_tracks

F = 100
NOISE_PX = 2.0
TEMPORAL_ONLY = FilterConfig(multiview=False)


@pytest.fixture(scope="module")
def tracks():
    return synthetic_tracks(F)


def _err(kp: Keypoints, truth: np.ndarray) -> np.ndarray:
    return np.linalg.norm(kp.uv - truth, axis=-1)


def test_savgol_reproduces_cubics_and_shrinks_white_noise() -> None:
    t = np.arange(60, dtype=np.float64)
    cubic = np.stack([0.01 * t**3 - 0.5 * t**2 + 3 * t + 1, -0.002 * t**3 + t], axis=1)
    # exact for polynomials of the filter's order, edges included (mode 'interp')
    np.testing.assert_allclose(savgol(cubic, 21, 3), cubic, atol=1e-9)
    # white noise: the interior output variance is sum(c^2) of the centre row
    rng = np.random.default_rng(0)
    x = rng.normal(0, 1, (20000, 1))
    c = savgol_matrix(21, 3)[10]
    assert abs(c.sum() - 1) < 1e-12
    got = savgol(x, 21, 3)[10:-10].var()
    assert got == pytest.approx((c**2).sum(), rel=0.05)  # 20k samples: about 1 % std error


def test_temporal_filter_reduces_noise(tracks) -> None:
    rig, _, uv = tracks
    noisy = uv + np.random.default_rng(1).normal(0, NOISE_PX, uv.shape)
    out, _ = filter_keypoints(as_keypoints(rig, noisy), None, TEMPORAL_ONLY)
    before, after = np.median(_err(as_keypoints(rig, noisy), uv)), np.median(_err(out, uv))
    # 11/3 Savitzky-Golay: interior noise std x 0.46 (root sum of squares of the centre row)
    assert after < 0.7 * before, (before, after)


def test_butterworth_needs_a_frame_rate_and_smooths(tracks) -> None:
    rig, _, uv = tracks
    noisy = uv + np.random.default_rng(2).normal(0, NOISE_PX, uv.shape)
    kp = as_keypoints(rig, noisy)
    with pytest.raises(ConfigError, match="frame rate"):
        filter_keypoints(kp, None, FilterConfig(multiview=False, temporal="butterworth"))
    out, _ = filter_keypoints(kp, None, FilterConfig(multiview=False, temporal="butterworth",
                                                     frame_rate_hz=50.0))
    assert np.median(_err(out, uv)) < 0.6 * np.median(_err(kp, uv))


def test_confidence_threshold_is_0_4(tracks) -> None:
    rig, _, uv = tracks
    conf = np.ones(uv.shape[:3])
    conf[:, :, 0] = 0.39
    conf[:, :, 1] = 0.40
    out, rep = filter_keypoints(as_keypoints(rig, uv, conf), None,
                                FilterConfig(multiview=False, temporal="none", max_gap_frames=0,
                                             temporal_outlier_frac=0))
    assert np.isnan(out.uv[:, :, 0]).all() and (out.confidence[:, :, 0] == 0).all()
    assert np.isfinite(out.uv[:, :, 1]).all()
    np.testing.assert_allclose(out.confidence[:, :, 1], 0.4, rtol=1e-12)
    assert rep.below_threshold == F * len(rig)


def test_swaps_fixed_across_views(tracks) -> None:
    rig, _, uv = tracks
    rng = np.random.default_rng(3)
    swapped = rng.random((F, len(rig))) < 0.2
    noisy = mirror_views(uv + rng.normal(0, NOISE_PX, uv.shape), swapped)
    # the test across views alone (the one against the previous frames: test_swaps_temporal)
    out, rep = filter_keypoints(as_keypoints(rig, noisy), rig,
                                FilterConfig(temporal="none", downweight=False, fill_gaps=False,
                                             swap_temporal=False))
    # a view still mirrored: its shoulders and hips far from the truth
    err = _err(out, uv)[:, :, [2, 5, 9, 12]].mean(axis=-1)
    separation = np.linalg.norm(uv[:, :, 2] - uv[:, :, 5], axis=-1)
    # views where the two sides are less than the 10 px margin apart cannot be judged; just
    # above it a few near-profile views stay ambiguous (0.3-1 % over five seeds)
    judged = separation > 20
    assert (err[judged] < 4 * NOISE_PX).mean() > 0.98
    total = swapped.sum()
    assert rep.swaps["arms"] == pytest.approx(total, rel=0.05)
    assert rep.swaps["legs"] == pytest.approx(total, rel=0.05)


def test_no_swaps_on_clean_views(tracks) -> None:
    rig, _, uv = tracks
    noisy = uv + np.random.default_rng(4).normal(0, NOISE_PX, uv.shape)
    _, rep = filter_keypoints(as_keypoints(rig, noisy), rig, FilterConfig(temporal="none"))
    assert sum(rep.swaps.values()) == 0


def test_gaps_filled_by_reprojection_and_interpolation(tracks) -> None:
    rig, _, uv = tracks
    rng = np.random.default_rng(5)
    noisy = uv + rng.normal(0, NOISE_PX, uv.shape)
    conf = np.ones(uv.shape[:3])
    drop = rng.random(conf.shape) < 0.2
    conf[drop] = rng.uniform(0.0, 0.39, int(drop.sum()))
    # a whole-camera outage: only the other views can fill it
    conf[40:60, 3] = 0.0
    out, rep = filter_keypoints(as_keypoints(rig, noisy, conf), rig, FilterConfig())
    assert out.confident().mean() > 0.999
    err = _err(out, uv)
    filled = out.source == SOURCE_REPROJECTED
    assert filled[40:60, 3].all()
    # triangulated from ~11 views with 2 px noise: well under the noise itself
    assert np.median(err[filled]) < NOISE_PX
    assert np.median(err[out.source == SOURCE_DETECTED]) < NOISE_PX
    assert rep.reprojected == int(filled.sum())


def test_temporal_gaps_interpolated_without_calibration(tracks) -> None:
    rig, _, uv = tracks
    conf = np.ones(uv.shape[:3])
    conf[30:33, :, 4] = 0.0   # a 3-frame gap: interpolated
    conf[60:75, :, 4] = 0.0   # a 15-frame gap: left open
    out, rep = filter_keypoints(as_keypoints(rig, uv, conf), None, TEMPORAL_ONLY)
    assert (out.source[30:33, :, 4] == SOURCE_INTERPOLATED).all()
    assert np.isnan(out.uv[60:75, :, 4]).all()
    # linear interpolation over 60 ms of a swinging wrist: within a few pixels
    assert _err(out, uv)[30:33, :, 4].max() < 5.0
    assert rep.interpolated == 3 * len(rig)


def test_outliers_downweighted(tracks) -> None:
    rig, _, uv = tracks
    rng = np.random.default_rng(6)
    noisy = uv + rng.normal(0, NOISE_PX, uv.shape)
    jump = rng.random(uv.shape[:3]) < 0.05
    angle = rng.uniform(0, 2 * np.pi, int(jump.sum()))
    noisy[jump] += 80 * np.stack([np.cos(angle), np.sin(angle)], axis=1)
    raw = as_keypoints(rig, noisy)
    out, rep = filter_keypoints(raw, rig, FilterConfig(temporal="none", fill_gaps=False))
    assert rep.downweighted_to_missing >= 0.95 * jump.sum()
    kept = out.confident()
    assert _err(out, uv)[kept].max() < 10 * NOISE_PX
    # clean detections keep most of their confidence
    assert np.median(out.confidence[kept & ~jump]) > 0.95


def test_trigger_index_gaps_are_gaps(tracks) -> None:
    rig, _, uv = tracks
    frames = np.arange(F)
    frames[50:] += 30  # 30 triggers lost: two separate runs
    kp = as_keypoints(rig, uv, frames=frames)
    out = temporal_filter(kp, FilterConfig(max_gap_frames=5))
    assert np.isfinite(out.uv).all()
    assert np.median(_err(out, uv)) < 0.5


def test_filter_records_settings(tracks) -> None:
    rig, _, uv = tracks
    out, rep = filter_keypoints(as_keypoints(rig, uv), rig, FilterConfig())
    assert out.info["filter"]["multiview"] is True
    assert out.info["filter"]["config"]["savgol_window_frames"] == 11
    assert out.info["filter"]["report"] == rep.to_dict()


def test_unknown_camera_is_an_error(tracks) -> None:
    rig, _, uv = tracks
    kp = as_keypoints(rig, uv)
    kp.cameras[0] = "camXX"
    with pytest.raises(ConfigError, match="camXX"):
        filter_keypoints(kp, rig)
