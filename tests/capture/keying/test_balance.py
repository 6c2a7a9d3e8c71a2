"""The screen re-measured in every frame (``KeyConfig.balance``, capture.keying.matte
.screen_gains): a take whose white balance or exposure changed after the plates were shot keys
as if it had not, against the simulator's truth; the gains found against the ones applied."""

from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture.keying.background import background_from_plates
from capture.keying.cli import run_key
from capture.keying.matte import KeyConfig, key_frame, screen_gains
from rig.cli.main import main
from tests.capture.keying.conftest import CAMERAS, iou, read_mask, read_rgb

N_FRAMES = 6
#: a webcam's automatic white balance and exposure after the subject walked in
DRIFT = (1.15 * 1.2, 1.2, 0.85 * 1.2)


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """IEC 61966-2-1, written out (independent of capture.keying.sensor)."""
    x = x / 255.0
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return 255.0 * np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


def drifted(rgb: np.ndarray, gains=DRIFT) -> np.ndarray:
    return np.rint(linear_to_srgb(srgb_to_linear(rgb.astype(np.float64)) * gains)).astype(
        np.uint8)


def tinted(rgb: np.ndarray) -> np.ndarray:
    """A light changed differently across the set: red +15 % and blue -15 % at the frame's
    right edge, the other way at its left (linear light)."""
    x = np.linspace(-1.0, 1.0, rgb.shape[1])[None, :]
    change = np.stack([1 + 0.15 * x, np.ones_like(x), 1 - 0.15 * x], -1)
    return np.rint(linear_to_srgb(srgb_to_linear(rgb.astype(np.float64)) * change)).astype(
        np.uint8)


def uneven_screen(rng: np.random.Generator):
    """(h, w, the screen (h, w, 3) linear, brighter to the right and down, a subject of every
    colour (h, w, 3), where it covers the frame (h, w) bool: 40 %)."""
    h, w = 96, 128
    ramp = np.linspace(0.5, 1.0, w)[None, :, None] * np.linspace(0.8, 1.0, h)[:, None, None]
    bg = (ramp * np.array([0.02, 0.30, 0.05])).astype(np.float32)
    subject = rng.uniform(0.0, 0.8, (h, w, 3))
    covered = np.zeros((h, w), bool)
    covered[10:80, 20:75] = True  # 40 % of the frame
    return h, w, bg, subject, covered


def test_screen_gains_against_the_applied_ones() -> None:
    """An uneven screen (the model holds it) with 40 % of the frame covered by a subject of
    every colour, in noise: the gains come back within 0.5 %; none for an unchanged frame or
    one the subject fills."""
    rng = np.random.default_rng(7)
    h, w, bg, subject, covered = uneven_screen(rng)
    noise = (1e-4, 3e-4)
    cfg = KeyConfig()

    def frame(gains, cover, noise=noise):
        lin = bg * np.asarray(gains, np.float64)
        lin = np.where(cover[..., None], subject, lin)
        sd = np.sqrt(noise[0] * np.abs(lin) + noise[1] ** 2)
        return (lin + rng.normal(0, 1, lin.shape) * sd).astype(np.float32)

    for gains in ((1.2, 1.0, 0.85), (0.9, 0.9, 0.9), (1.0, 1.3, 1.1)):
        g = screen_gains(frame(gains, covered), bg, noise, cfg)
        assert g is not None
        np.testing.assert_allclose(g, gains, rtol=0.005)
    assert screen_gains(frame((1, 1, 1), covered), bg, noise, cfg) is None
    full = np.ones((h, w), bool)
    full[:4, :4] = False  # the subject fills the frame: no screen to measure
    assert screen_gains(frame((1.2, 1.0, 0.85), full), bg, noise, cfg) is None
    # not one change for the whole screen: a light dimmed on one side (+-20 % across the
    # frame) is no level, only the tint is taken
    ramp = np.linspace(0.8, 1.2, w)[None, :, None]
    g = screen_gains(frame((1.1, 1.0, 0.9), covered) * ramp.astype(np.float32), bg, noise, cfg)
    assert g is not None and g.shape == (3,) and g[1] == 1.0
    np.testing.assert_allclose(g[[0, 2]], (1.1, 0.9), rtol=0.01)


def test_a_tint_that_changes_across_the_screen_is_a_field() -> None:
    """A light changed differently across the set: red +-30 % and blue -+30 % from one side
    of the frame to the other, 40 % of the frame covered by a subject of every colour. The
    gain comes back as a field within 1 % everywhere, behind the subject too (fitted where
    the screen shows), with the exposure change (20 %) on green; a radial tint (+-20 % from
    the centre to the corners, vignetting's colour shading) within 4 %; a patchwork of tints
    (no smooth field) is left alone."""
    rng = np.random.default_rng(3)
    h, w, bg, subject, covered = uneven_screen(rng)
    low = (1e-5, 1e-4)  # blocks of 4 x 4 pixels, as the keyer gives it at 384 px
    cfg = KeyConfig()

    def frame(change: np.ndarray) -> np.ndarray:
        lin = np.where(covered[..., None], subject, bg * change)
        sd = np.sqrt(low[0] * np.abs(lin) + low[1] ** 2)
        return (lin + rng.normal(0, 1, lin.shape) * sd).astype(np.float32)

    x = np.broadcast_to(np.linspace(-1, 1, w)[None, :], (h, w))
    y = np.broadcast_to(np.linspace(-1, 1, h)[:, None], (h, w))
    linear = 1.2 * np.stack([1 + 0.3 * x, np.ones_like(x), 1 - 0.3 * x], -1)
    g = screen_gains(frame(linear), bg, low, cfg)
    assert g is not None and g.shape == (h, w, 3)
    assert np.abs(g / linear - 1).max() < 0.01, np.abs(g / linear - 1).max()
    r2 = x * x + y * y - 0.5
    radial = np.stack([1 + 0.2 * r2, np.ones_like(x), 1 - 0.2 * r2], -1)
    g = screen_gains(frame(radial), bg, low, cfg)
    assert g is not None and g.shape == (h, w, 3)
    assert np.abs(g / radial - 1).max() < 0.04, np.abs(g / radial - 1).max()
    patch = np.repeat(np.repeat(rng.uniform(0.7, 1.3, (12, 16)), 8, 0), 8, 1)
    assert screen_gains(frame(np.stack([patch, np.ones_like(patch), 2 - patch], -1)), bg, low,
                        cfg) is None


@pytest.mark.parametrize("change", ["drift", "tint"])
def test_a_drifted_take_keys_like_the_original(small_session, keyed, tmp_path, capsys,
                                               change) -> None:
    """The test session's frames with their white balance and exposure changed (red +15 %,
    blue -15 %, 20 % brighter, in linear light; ``drift``) or their tint changed across the
    frame (:func:`tinted`; ``tint``) against the original plates. Measured: mean IoU 0.9807
    (drift) and 0.9803 (tint) rebalanced against 0.9804 for the original frames; without the
    balance 0.144 and 0.564 (the screen leaves the plate's colour line and is keyed as
    foreground), the tint also 0.564 before it was fitted as a field (one tint only)."""
    take = tmp_path / "take"
    change_of = drifted if change == "drift" else tinted
    for cam in CAMERAS:
        (take / cam).mkdir(parents=True)
        (take / "background" / cam).mkdir(parents=True)
        for i in range(N_FRAMES):
            rgb = read_rgb(small_session / cam / f"{i:06d}.png")
            cv2.imwrite(str(take / cam / f"{i:06d}.png"), change_of(rgb)[..., ::-1])
        for p in sorted((small_session / "background" / cam).glob("*.png")):
            cv2.imwrite(str(take / "background" / cam / p.name), read_rgb(p)[..., ::-1])

    def mean_iou(out: Path) -> float:
        return float(np.mean([iou(read_mask(out / cam / f"{i:06d}.png"),
                                  read_mask(small_session / "ground_truth" / "masks" / cam
                                            / f"{i:06d}.png"))
                              for cam in CAMERAS for i in range(N_FRAMES)]))

    out = tmp_path / "out"
    assert main(["key", str(take), "-o", str(out), "--workers", "2"]) == 0
    printed = capsys.readouterr().out
    original, balanced = mean_iou(keyed), mean_iou(out)
    report = json.loads((out / "key.json").read_text())
    for b in report["backgrounds"]:
        s = b["screen"]
        assert s["sampled"] == s["rescaled"] == N_FRAMES
        if change == "drift":
            assert s["across"] == 0
            np.testing.assert_allclose(s["median_gain"], DRIFT, rtol=0.01)
        else:
            assert s["across"] == N_FRAMES
            np.testing.assert_allclose(s["median_gain"], 1.0, atol=0.02)
            np.testing.assert_allclose(s["max_change"], 0.15, atol=0.03)
            assert "the tint changing across the screen in 6 of them" in " ".join(
                printed.split())
        assert f"camera {b['camera']}: the screen differs from its background model" in printed
    off = tmp_path / "off"
    run_key(take, off, workers=2, progress=False, key_config=KeyConfig(balance=False))
    unbalanced = mean_iou(off)
    print(f"original {original:.4f}, {change} and rebalanced {balanced:.4f}, "
          f"without the balance {unbalanced:.4f}")
    assert balanced >= original - 0.002 and unbalanced < 0.8, (original, balanced, unbalanced)


def test_an_unchanged_take_is_keyed_as_before(small_session) -> None:
    """Where the screen matches its model the balance finds nothing to change: the same
    matte, bit for bit, as with it off."""
    model = background_from_plates("cam01", [read_rgb(small_session / "background" / "cam01"
                                                      / "000000.png")])
    rgb = read_rgb(small_session / "cam01" / "000002.png")
    on, off = key_frame(rgb, model), key_frame(rgb, model, KeyConfig(balance=False))
    assert on.screen_gain is None
    np.testing.assert_array_equal(on.alpha, off.alpha)


@pytest.mark.parametrize("device", ["cpu"])
@pytest.mark.parametrize("change", ["drift", "tint"])
def test_torch_keyer_balances_as_numpy(small_session, device, change) -> None:
    """The torch keyer rescales the model as the numpy one does: one scale (``drift``), a
    field (``tint``, and a batch that mixes a field with an unchanged frame)."""
    torch = pytest.importorskip("torch")
    from capture.keying.torch_key import TorchKeyer

    model = background_from_plates("cam00", [read_rgb(small_session / "background" / "cam00"
                                                      / "000000.png")])
    first, second = (read_rgb(small_session / "cam00" / f"{i:06d}.png") for i in (1, 4))
    frames = np.stack([drifted(first), drifted(second)] if change == "drift"
                      else [tinted(first), second])
    keyer = TorchKeyer(model, device=device)
    result = keyer.key(torch.as_tensor(frames))
    masks = keyer.masks(result)
    for b in range(2):
        ref = key_frame(frames[b], model)
        if change == "tint":
            assert (ref.screen_gain is not None and ref.screen_gain.ndim == 3) == (b == 0)
        else:
            assert ref.screen_gain is not None
        assert (masks[b] != ref.mask).mean() <= 1e-3 and ref.mask.sum() > 1000


def test_a_take_whose_white_balance_changed_halfway_estimates_one_screen() -> None:
    """No plates: a background estimated from nine frames of a take whose last four are
    drifted (red +15 %, blue -15 %, 20 % brighter) while the subject walks from right to
    left. Each frame is brought to the first estimate's screen before the per-pixel median,
    so the model is one screen, not a patchwork: its ratio to the true screen varies by 1.1,
    0.5 and 0.7 % (R, G, B; 1st to 99th percentile: the dark red's 8-bit steps), where the
    median as it is holds the screen the subject left at the drifted level and the screen it
    walked into at the other (37, 20 and 1.7 %)."""
    from capture.keying.background import estimate_background
    from capture.keying.sensor import linear_to_tone

    rng = np.random.default_rng(11)
    h, w = 96, 160
    yy, xx = np.mgrid[0:h, 0:w] / float(w)
    screen = np.stack([0.03 + 0.01 * xx, 0.30 + 0.1 * xx * yy, 0.06 + 0.02 * yy], -1)
    frames = []
    for k in range(9):
        lin = screen * (np.asarray(DRIFT) if k >= 5 else 1.0)
        lin = lin + rng.normal(size=lin.shape) * np.sqrt(1e-5 * lin + 1e-8)
        x0 = (110, 60, 10)[k // 3]  # the subject: right, middle, left
        lin[20:90, x0:x0 + 40] = (0.4, 0.25, 0.2)
        frames.append(linear_to_tone(np.clip(lin, 0, 1)))
    cfg = KeyConfig(cfa="none")

    def spread(model) -> np.ndarray:
        """(3,) the 99th over the 1st percentile of the model's ratio to the screen, less 1"""
        ratio = (model.linear / screen)[5:-5, 5:-5].reshape(-1, 3)
        return np.percentile(ratio, 99, axis=0) / np.percentile(ratio, 1, axis=0) - 1.0

    balanced = spread(estimate_background("cam00", frames, cfg))
    plain = spread(estimate_background("cam00", frames, KeyConfig(cfa="none", balance=False)))
    print(balanced, plain)
    assert np.all(balanced < 0.02) and np.all(plain[[0, 1]] > 0.1), (balanced, plain)
