"""The held-out check's floor (bench/real_keypoints.py, issue 16): what an output without
error scores against detections with independent noise, on the real clip's rig and poses (the
lab's calibration and the committed keypoints of ``tests/data/pose2sim_multiperson_4cam``)."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from bench import real_keypoints as rk

DATA = Path(__file__).resolve().parents[2] / "data" / rk.SET


@pytest.fixture(scope="module")
def rig() -> tuple[dict, list[str], np.ndarray]:
    cal = rk.read_qca(DATA / "Calib.qca.txt")
    kp = rk.load_keypoints(DATA / "keypoints" / "people3.npz")
    return cal, kp["cameras"], rk.triangulate_own(kp, cal).reshape(-1, 3)


def test_floor_against_error_propagation(rig) -> None:
    """With Gaussian noise the held-out vector of the truth is the reference's error alone and
    the raw detections' adds their own, independent, error in the held-out view: the mean
    squares differ by the 2D noise variance, 2 sigma^2 (to the Monte Carlo's error). The
    ratio of the medians is the same at any noise scale and below 1 / sqrt(2) (the
    reference is triangulated from three views, so its error is smaller than one view's):
    measured 0.61."""
    cal, cams, X = rig
    ratios = []
    for sigma in (4.0, 16.0):
        f = rk.held_out_floor(X, cal, cams, sigma_px=sigma, seed=1)
        assert f["points"] > 1000
        gap = f["raw_mean_square_px2"] - f["output_mean_square_px2"]
        assert gap == pytest.approx(2 * sigma ** 2, rel=0.05)
        ratios.append(f["ratio"])
    assert ratios[0] == pytest.approx(ratios[1], abs=0.02)
    assert 0.5 < ratios[0] < 0.68
    for noise in ("laplace", "t3"):  # heavier tails: about the same floor
        assert rk.held_out_floor(X, cal, cams, noise=noise)["ratio"] == pytest.approx(
            ratios[0], abs=0.04)
    with pytest.raises(ValueError, match="noise"):
        rk.held_out_floor(X, cal, cams, noise="uniform")


def test_held_out_against_own_views(rig) -> None:
    """``held_out_own`` triangulates the reference from the scored output's own detections:
    for raw detections it is the raw-reference check itself; points an output filled in
    (here: far off, marked interpolated) are neither scored nor a reference; and an output
    corrected in every view (the truth) scores 0 against its own views while the raw
    reference still puts it at the check's floor."""
    cal, cams, X = rig
    X = X[np.all(np.isfinite(X), axis=1)][:400]
    truth = np.stack([rk.project(X, *cal[c]) for c in cams], axis=1)  # (N, C, 2)
    rng = np.random.default_rng(3)
    raw = rk._as_keypoints(truth + rng.normal(0.0, 8.0, truth.shape), cams)
    assert rk.held_out(raw, rk.own_detections(raw), cal) == rk.held_out(raw, raw, cal)
    filled = {**raw, "uv": raw["uv"].copy(), "source": raw["source"].copy()}
    filled["uv"][::7, 1] += 300.0
    filled["source"][::7, 1] = 2  # interpolated
    own = rk.held_out(filled, rk.own_detections(filled), cal)
    base = rk.held_out(raw, raw, cal)
    assert own["median_px"] < 1.2 * base["median_px"] and own["p90_px"] < 1.2 * base["p90_px"]
    assert own["points"] < base["points"]
    exact = rk._as_keypoints(truth, cams)
    assert rk.held_out(exact, rk.own_detections(exact), cal)["median_px"] < 1e-3
    assert rk.held_out(exact, raw, cal)["median_px"] > 3.0
