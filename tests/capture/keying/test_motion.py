"""The motion-blur key (capture.keying.motion): the smear width from the neighbouring frames,
and the frame keyed again with it, on frames whose coverage is known by construction (a bar
swept across the screen during the exposure, integrated exactly), and through ``studio key``.
"""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture.keying.background import background_from_plates
from capture.keying.cli import frame_neighbours, parse_shutter
from capture.keying.matte import KeyConfig, key_frame
from capture.keying.motion import MotionConfig, key_moving, smear_width
from rig.cli.main import main
from rig.errors import ConfigError, ShapeError
from rig.render import linear_to_srgb
from tests.capture.keying.conftest import read_mask

H, W = 160, 320
SHUTTER = 0.5
SCREEN = np.array([0.10, 0.45, 0.12], np.float32)  # linear green screen
SKIN = np.array([0.45, 0.22, 0.14], np.float32)     # linear skin-like foreground


def swept_coverage(left: float, width: float, shift_before: float, shift_after: float,
                   shutter: float = SHUTTER, samples: int = 64) -> np.ndarray:
    """(H, W) coverage of a vertical bar ``[left, left + width)`` (pixels, at the frame's own
    time) that moves by ``shift_before`` px a frame before the middle of the exposure and
    ``shift_after`` after it (the simulator's piecewise-linear motion), integrated over the
    exposure and over each pixel's width."""
    xs = np.arange(W, dtype=np.float64)
    cov = np.zeros(W)
    for k in range(samples):
        tau = ((k + 0.5) / samples - 0.5) * shutter  # frame intervals
        x0 = left + (shift_before if tau < 0 else shift_after) * tau
        cov += np.clip(np.minimum(xs + 1, x0 + width) - np.maximum(xs, x0), 0, 1)
    cov /= samples
    out = np.zeros((H, W), np.float32)
    out[30:130] = cov
    return out


def frame_rgb(coverage: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """8-bit sRGB of the bar over the screen, mixed by ``coverage``, with sensor noise."""
    lin = coverage[..., None] * SKIN + (1 - coverage[..., None]) * SCREEN
    lin = lin + rng.normal(0, 0.004, lin.shape).astype(np.float32)
    return np.round(linear_to_srgb(np.clip(lin, 0, 1)) * 255).astype(np.uint8)


def plate(rng: np.random.Generator) -> np.ndarray:
    return frame_rgb(np.zeros((H, W), np.float32), rng)


def test_smear_width_steady_motion() -> None:
    """A bar moving 40 px a frame with half a frame's shutter is smeared over 20 px at both
    edges; a still bar is not smeared at all."""
    v = 40.0
    alphas = [swept_coverage(100 + v * d, 60, v, v) for d in (-1, 0, 1)]
    mask = alphas[1] > 0.5
    w = smear_width(mask, alphas[1], alphas[0], alphas[2], MotionConfig(shutter=SHUTTER))
    assert w is not None
    edge = mask & ~cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    rows = slice(40, 120)  # away from the bar's ends, whose normal is vertical
    assert np.median(w[rows][edge[rows]]) == pytest.approx(SHUTTER * v, rel=0.15)
    # one neighbour stands for both sides
    w1 = smear_width(mask, alphas[1], None, alphas[2], MotionConfig(shutter=SHUTTER))
    assert w1 is not None
    assert np.median(w1[rows][edge[rows]]) == pytest.approx(SHUTTER * v, rel=0.15)
    still = swept_coverage(100, 60, 0, 0)
    assert smear_width(still > 0.5, still, still, still, MotionConfig(shutter=SHUTTER)) is None
    assert smear_width(mask, alphas[1], None, None, MotionConfig(shutter=SHUTTER)) is None


def test_smear_width_turning_edge() -> None:
    """An edge that turns back during the exposure (the neighbours both lie behind it) sweeps
    half as far: ``(e / 2) (max(0, f, g) - min(0, f, g))`` with f = g = -40 px."""
    v = 40.0
    prev = swept_coverage(100 - v, 60, v, v)
    cur = swept_coverage(100, 60, v, -v)
    nxt = swept_coverage(100 - v, 60, v, v)
    mask = cur > 0.5
    w = smear_width(mask, cur, prev, nxt, MotionConfig(shutter=SHUTTER, min_smear_px=4))
    assert w is not None
    right = (slice(40, 120), slice(145, 165))  # the right edge: its 0.5 level is at x = 155
    edge = mask & ~cv2.erode(mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    assert np.median(w[right][edge[right]]) == pytest.approx(0.5 * SHUTTER * v, rel=0.2)


def test_config_and_shapes() -> None:
    for bad in (0.0, 1.5, -0.1):
        with pytest.raises(ConfigError, match="shutter"):
            MotionConfig(shutter=bad)
    with pytest.raises(ConfigError):
        MotionConfig(shutter=0.5, min_smear_px=10, max_smear_px=5)
    a = np.zeros((H, W), np.float32)
    with pytest.raises(ShapeError, match="previous"):
        smear_width(a > 0, a, np.zeros((H, W + 1), np.float32), None, MotionConfig(shutter=0.5))
    assert parse_shutter("auto") == "auto" and parse_shutter("OFF") is None
    assert parse_shutter("0.25") == 0.25
    for bad in ("2", "0", "fast", "nan"):
        with pytest.raises(ConfigError, match="--shutter"):
            parse_shutter(bad)


def test_frame_neighbours() -> None:
    n = frame_neighbours(["000004.png", "000005.png", "000007.png", "take.png"])
    assert n == {"000004.png": (None, "000005.png"), "000005.png": ("000004.png", None),
                 "000007.png": (None, None), "take.png": (None, None)}
    assert frame_neighbours(["000010", "000011"])["000011"] == ("000010", None)


def _swept_take(v: float, rng: np.random.Generator, width: float = 34):
    """Three consecutive frames of a fast bar and their coverages."""
    covs = [swept_coverage(120 + v * d, width, v, v) for d in (-1, 0, 1)]
    return covs, [frame_rgb(c, rng) for c in covs]


def test_key_moving_places_the_smeared_edge() -> None:
    """A skin-coloured bar moving 48 px a frame: keyed on its own, the smear's strong chroma
    makes its low-coverage pixels sure foreground and the mask runs several pixels beyond the
    50 % edge on both sides; keyed again with the smear from its neighbours, the edge is where
    the coverage is one half, to about a pixel."""
    rng = np.random.default_rng(3)
    covs, frames = _swept_take(48.0, rng)
    model = background_from_plates("cam", [plate(rng)], KeyConfig())
    own = [key_frame(f, model) for f in frames]
    truth = covs[1] >= 0.5
    moved = key_moving(frames[1], model, own[1], own[0], own[2], MotionConfig(shutter=SHUTTER))
    rows = slice(40, 120)
    err_own = (own[1].mask ^ truth)[rows].sum(axis=1).mean()  # misclassified px per row
    err_moved = (moved.mask ^ truth)[rows].sum(axis=1).mean()
    assert err_own >= 10, err_own  # the frame alone: the smear kept (measured 20)
    # the smeared pixels unmixed against the bar's most covered colour inside the smear's
    # reach: measured 0.14 (2.5 against the nearest coarse key beyond the smear)
    assert err_moved <= 1, err_moved
    assert err_moved < 0.5 * err_own
    # the matte's 0.5 level is the mask edge
    assert ((moved.alpha > 0.5) != moved.mask).mean() < 0.002
    # no neighbour, or no motion: the frame's own key
    assert key_moving(frames[1], model, own[1], None, None,
                      MotionConfig(shutter=SHUTTER)) is own[1]
    with pytest.raises(ShapeError, match="smear"):
        key_frame(frames[1], model, smear=np.zeros((H, W + 2), np.float32))


def test_narrow_limb_faster_than_its_width() -> None:
    """A bar 26 px wide moving 48 px a frame: consecutive frames do not overlap, so a flow of
    the mattes themselves matched it backwards and the smear stayed (measured 20 px
    misclassified per row); the flow of their signed distances finds it, and with a 24 px
    smear no pixel beyond the smear is fully covered, so the foreground colour is the most
    covered pixel within its reach (measured 0.19 px)."""
    rng = np.random.default_rng(3)
    covs, frames = _swept_take(48.0, rng, width=26)
    model = background_from_plates("cam", [plate(rng)], KeyConfig())
    own = [key_frame(f, model) for f in frames]
    truth = covs[1] >= 0.5
    moved = key_moving(frames[1], model, own[1], own[0], own[2], MotionConfig(shutter=SHUTTER))
    rows = slice(40, 120)
    assert (own[1].mask ^ truth)[rows].sum(axis=1).mean() >= 10
    assert (moved.mask ^ truth)[rows].sum(axis=1).mean() <= 1
    w = smear_width(own[1].mask, own[1].alpha, own[0].alpha, own[2].alpha,
                    MotionConfig(shutter=SHUTTER))
    assert w is not None
    edge = own[1].mask & ~cv2.erode(own[1].mask.astype(np.uint8),
                                    np.ones((3, 3), np.uint8)).astype(bool)
    assert np.median(w[rows][edge[rows]]) == pytest.approx(SHUTTER * 48.0, rel=0.1)


def test_still_frames_unchanged() -> None:
    """Frames of a still subject key the same with and without the motion key."""
    rng = np.random.default_rng(4)
    covs = [swept_coverage(120, 34, 0, 0)] * 3
    frames = [frame_rgb(c, rng) for c in covs]
    model = background_from_plates("cam", [plate(rng)], KeyConfig())
    own = [key_frame(f, model) for f in frames]
    moved = key_moving(frames[1], model, own[1], own[0], own[2], MotionConfig(shutter=SHUTTER))
    assert np.array_equal(moved.mask, own[1].mask)


@pytest.fixture(scope="module")
def swept_capture(tmp_path_factory) -> tuple[Path, list[np.ndarray]]:
    """An image folder: 5 consecutive frames of the fast bar in camera ``cam00``, a plate."""
    rng = np.random.default_rng(5)
    root = tmp_path_factory.mktemp("swept") / "take"
    (root / "cam00").mkdir(parents=True)
    (root / "background" / "cam00").mkdir(parents=True)
    v, covs = 48.0, []
    for i in range(5):
        c = swept_coverage(60 + v * i, 34, v, v)
        covs.append(c)
        cv2.imwrite(str(root / "cam00" / f"{i + 10:06d}.png"),
                    cv2.cvtColor(frame_rgb(c, rng), cv2.COLOR_RGB2BGR))
    cv2.imwrite(str(root / "background" / "cam00" / "000000.png"),
                cv2.cvtColor(plate(rng), cv2.COLOR_RGB2BGR))
    return root, covs


def test_cli_shutter(swept_capture, tmp_path, capsys) -> None:
    """``studio key --shutter 0.5`` keys the swept bar's edges where the coverage is one half;
    without it (an image folder has no exposure: auto is off) the smear stays; a rerun resumes;
    a bad value is one line and exit code 2."""
    root, covs = swept_capture
    errs = {}
    for name, extra in (("off", []), ("motion", ["--shutter", "0.5"])):
        out = tmp_path / name
        assert main(["key", str(root), "-o", str(out), "--workers", "1"] + extra) == 0
        report = json.loads((out / "key.json").read_text())
        assert (report["motion"]["cam00"] is None) == (name == "off")
        errs[name] = np.mean([(read_mask(out / "cam00" / f"{i + 10:06d}.png")
                               ^ (covs[i] >= 0.5))[40:120].sum(axis=1).mean()
                              for i in range(5)])
    assert errs["motion"] < 0.5 * errs["off"], errs
    # resume: nothing left to key
    capsys.readouterr()
    assert main(["key", str(root), "-o", str(tmp_path / "motion"), "--shutter", "0.5"]) == 0
    assert "keyed 0 frames" in capsys.readouterr().out
    assert main(["key", str(root), "-o", str(tmp_path / "bad"), "--shutter", "2"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--shutter" in err[0]
    assert not (tmp_path / "bad" / "key.json").exists()
