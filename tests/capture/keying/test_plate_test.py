"""The plate test (issue 16) on frames built pixel by pixel from a known screen colour and noise:
a shadow of the screen's own chroma is background however dark, near-black spill-lit cloth is
foreground whatever its chroma, a screen-green garment brighter than the screen is foreground
against a plate (not against an estimated background, which may hold a shadow)."""

from __future__ import annotations

import numpy as np
import pytest

from capture.keying.background import BackgroundModel
from capture.keying.matte import (
    KeyConfig,
    chroma_distance,
    key_frame,
    plate_corrected_distance,
    plate_distance,
)
from capture.keying.sensor import linear_to_tone, linearize

SIZE = 96
GAIN, FLOOR = 1.0 / 8000.0, 6.0 / 8000.0  # the noise the frames are drawn with
SCREEN = np.array([0.022, 0.34, 0.055], np.float32)  # the studio's lit chroma green, linear


def _frame(regions: dict[str, tuple[slice, slice, np.ndarray]], rng: np.random.Generator
           ) -> tuple[np.ndarray, np.ndarray]:
    """(8-bit sRGB frame (SIZE, SIZE, 3), its noise-free linear colour) of the screen with
    the given patches (rows, cols, linear colour) painted on it, noise drawn per channel."""
    clean = np.broadcast_to(SCREEN, (SIZE, SIZE, 3)).copy()
    for ys, xs, colour in regions.values():
        clean[ys, xs] = colour
    noisy = clean + np.sqrt(GAIN * clean + FLOOR ** 2) * rng.standard_normal(clean.shape)
    return linear_to_tone(noisy.astype(np.float32)), clean


def _model(source: str = "plates") -> BackgroundModel:
    return BackgroundModel("cam", np.broadcast_to(SCREEN, (SIZE, SIZE, 3)).copy(),
                           noise=(GAIN, FLOOR), source=source)


# patches well apart (the test erodes by one pixel; the matte needs its band)
SHADOW = (slice(8, 40), slice(8, 40), 0.12 * SCREEN)  # deep contact shadow: 12 % of the light
# near-black cloth: 3 % albedo under 0.1 light plus green bounce of 8 % of the screen
BLACK = (slice(8, 40), slice(56, 88), 0.03 * 0.1 * np.ones(3, np.float32) + 0.004 * SCREEN)
# a garment of the screen's own chroma in 1.6 times the screen's light
BRIGHT = (slice(56, 88), slice(30, 62), 1.6 * SCREEN)


@pytest.fixture(scope="module")
def frame():
    return _frame({"shadow": SHADOW, "black": BLACK, "bright": BRIGHT},
                  np.random.default_rng(3))


def _inner(region) -> tuple[slice, slice]:
    ys, xs, _ = region
    return slice(ys.start + 2, ys.stop - 2), slice(xs.start + 2, xs.stop - 2)


def test_plate_distance_is_calibrated(frame) -> None:
    """On the bare screen and in the shadow D is the norm of 2 unit Gaussians (median 1.18 for
    chi with 2 degrees of freedom; the 3x3 mean of independent pixels has 9 samples, the model
    assumes 4, so the measured D is smaller, never larger); the black cloth is far off."""
    rgb, _ = frame
    lin = linearize(rgb, KeyConfig())
    D, s = plate_distance(lin, _model().linear, (GAIN, FLOOR), 0.0)
    screen = np.zeros((SIZE, SIZE), bool)
    screen[44:52, :] = True
    assert np.median(D[screen]) < 1.18
    assert np.median(D[_inner(SHADOW)]) < 1.18
    np.testing.assert_allclose(np.median(s[_inner(SHADOW)]), 0.12, rtol=0.05)
    assert np.quantile(D[_inner(BLACK)], 0.01) > KeyConfig().plate_fg_sigma


def test_classes(frame) -> None:
    rgb, _ = frame
    cfg = KeyConfig()
    lin = linearize(rgb, cfg)
    bg = _model().linear
    d = chroma_distance(lin, bg, cfg.eps)
    out = plate_corrected_distance(d, lin, bg, (GAIN, FLOOR), cfg)
    # the bright garment has the screen's chroma: only the plate test sees it
    assert np.all(out[_inner(SHADOW)] == 0.0)
    assert np.all(out[_inner(BLACK)] > cfg.chroma_fg)
    assert np.all(out[_inner(BRIGHT)] > cfg.chroma_fg)
    assert np.median(d[_inner(BRIGHT)]) < cfg.chroma_bg
    est = plate_corrected_distance(d, lin, bg, (GAIN, FLOOR), cfg, bright_test=False)
    assert np.all(est[_inner(BRIGHT)] <= cfg.chroma_bg)


@pytest.mark.parametrize("source", ["plates", "estimated"])
def test_key_frame(frame, source) -> None:
    """The whole key: the patches come out as they were painted (the bright garment only
    against a plate); within a pixel of each patch's edge is the matte's to place."""
    rgb, _ = frame
    res = key_frame(rgb, _model(source), KeyConfig(cfa="none"))
    truth = np.zeros((SIZE, SIZE), bool)
    for region in (BLACK, BRIGHT) if source == "plates" else (BLACK,):
        truth[region[0], region[1]] = True
    edge = np.zeros_like(truth)
    for ys, xs, _ in (SHADOW, BLACK, BRIGHT):
        edge[ys.start - 1:ys.stop + 1, xs.start - 1:xs.stop + 1] = True
        edge[ys.start + 1:ys.stop - 1, xs.start + 1:xs.stop - 1] = False
    assert not np.any((res.mask != truth) & ~edge)
    assert np.mean(res.mask[edge] != truth[edge]) < 0.25
    old = key_frame(rgb, _model(source), KeyConfig(cfa="none", plate_test=False))
    assert not old.mask[_inner(BRIGHT)].any()  # the chroma key alone cannot see it


@pytest.mark.parametrize("source", ["plates", "estimated"])
def test_torch_keyer_agrees(frame, source) -> None:
    """The torch path runs the same plate test (the brightness test only against plates)."""
    torch = pytest.importorskip("torch")
    from capture.keying.torch_key import TorchKeyer

    rgb, _ = frame
    cfg = KeyConfig(cfa="none")
    ref = key_frame(rgb, _model(source), cfg)
    keyer = TorchKeyer(_model(source), cfg)
    res = keyer.key(torch.from_numpy(rgb[None]))
    assert res.boxes[0] == ref.box
    np.testing.assert_allclose(res.alpha[0].numpy(), ref.alpha, atol=1e-4)
    assert np.array_equal(keyer.masks(res)[0], ref.mask)
