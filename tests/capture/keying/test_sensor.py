"""capture.keying.sensor: tone curves, the Bayer mosaic, the pattern behind demosaiced RGB and
the channel weights of the matte."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from capture.keying.matte import KeyConfig
from capture.keying.sensor import (
    CFA_PATTERNS,
    as_rgb,
    cfa_channel_map,
    channel_weights,
    demosaic,
    detect_cfa,
    linear_to_tone,
    linearize,
    prepare_frame,
)
from rig.errors import ConfigError, ShapeError


@pytest.mark.parametrize("tone", ["srgb", "gamma", "linear"])
def test_tone_round_trip(tone) -> None:
    """Every 8-bit code linearised and encoded again is itself (the two curves are inverse),
    and the linear values rise with the code from 0 to 1."""
    codes = np.arange(256, dtype=np.uint8)
    cfg = KeyConfig(tone=tone)
    lin = linearize(codes, cfg)
    assert lin[0] == 0 and lin[-1] == pytest.approx(1.0) and np.all(np.diff(lin) > 0)
    np.testing.assert_array_equal(linear_to_tone(lin, tone, cfg.gamma), codes)
    lin16 = linearize(np.array([0, 65535], np.uint16), cfg)
    np.testing.assert_allclose(lin16, [0.0, 1.0], atol=1e-6)
    with pytest.raises(ShapeError):
        linearize(codes.astype(np.float32), cfg)


@pytest.mark.parametrize("pattern", CFA_PATTERNS)
def test_detect_cfa(pattern) -> None:
    rng = np.random.default_rng(1)
    smooth = cv2.GaussianBlur(rng.uniform(40, 200, (96, 96, 3)).astype(np.float32), (0, 0), 6)
    noisy = np.clip(smooth + rng.normal(0, 3, smooth.shape), 0, 255).astype(np.uint8)
    ch = cfa_channel_map(96, 96, pattern)
    mosaic = np.take_along_axis(noisy, ch[..., None].astype(np.int64), axis=2)[..., 0]
    rgb = demosaic(mosaic, pattern)
    # bilinear demosaicing keeps each photosite's own value
    inner = (slice(2, -2), slice(2, -2))
    np.testing.assert_array_equal(
        np.take_along_axis(rgb, ch[..., None].astype(np.int64), axis=2)[..., 0][inner],
        mosaic[inner])
    assert detect_cfa(rgb) == pattern
    assert detect_cfa(noisy) is None  # never demosaiced
    # an (H, W) mosaic as read is demosaiced with its pattern, which then weights the matte
    lin, cfa = prepare_frame(mosaic, KeyConfig(), raw_pattern=pattern)
    assert cfa == pattern and lin.shape == (96, 96, 3)
    w = channel_weights((96, 96), pattern, 0.05)
    assert np.all(np.sum(w == 1.0, axis=-1) == 1) and np.all(w[w != 1.0] == np.float32(0.05))
    np.testing.assert_array_equal(np.argmax(w, axis=-1), ch)


def test_bad_input() -> None:
    with pytest.raises(ShapeError):
        demosaic(np.zeros((8, 8, 3), np.uint8))
    with pytest.raises(ConfigError):
        demosaic(np.zeros((8, 8), np.uint8), "RGBG")
    with pytest.raises(ConfigError):
        cfa_channel_map(8, 8, "RGBG")
    with pytest.raises(ShapeError):
        as_rgb(np.zeros((8, 8, 4), np.uint8), KeyConfig())
    assert np.all(channel_weights((4, 4), None, 0.05) == 1.0)
