"""The key on the simulator's hard cases (rig.sim.keying_cases; issue 16), against their truth at
the 50 % coverage edge: near-black and green-tinted clothing, hard, soft and contact shadows,
fast motion blur, uneven light, spill, area-sampled optics and the Bayer round trip; with the
take's plates and with a background estimated from the take."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from bench.bench_keying_cases import (
    CLASSES,
    FACINGS,
    attribute_errors,
    edge_facing,
    nearest_colour,
    take_config,
    unmix_alpha,
)
from capture.keying.background import background_from_plates, estimate_background
from capture.keying.matte import KeyConfig, key_frame
from rig.sim.keying_cases import DARK, SHADOW, write_keying_cases
from tests.capture.keying.conftest import boundary_error_px, iou

SIZE_PX = 384
# the target (mean IoU 0.99, no frame below 0.97 at 1024 px) scaled to 384 px as in
# test_matte.py: 1 - IoU grows as the image shrinks (measured 0.977 mean, 0.974 worst)
MEAN_IOU = 1 - 0.01 * 1024 / SIZE_PX
MIN_IOU = 1 - 0.03 * 1024 / SIZE_PX
# misclassified pixels per true-outline pixel: measured 0.30 (the keyer before the plate test
# and with its sharp-edge rule: 0.56, a pixel out along most of the outline)
MAX_BOUNDARY_PX = 0.4
# outward minus inward boundary errors over all boundary errors: 0 is an unbiased edge
# (measured about 0.1; 0.8 before)
MAX_EDGE_BIAS = 0.4


@pytest.fixture(scope="module")
def take(tmp_path_factory):
    cfg = take_config(quick=True)
    assert cfg.image_size == (SIZE_PX, SIZE_PX)
    return write_keying_cases(tmp_path_factory.mktemp("hard") / "take", cfg, seed=0)


def _read(path, flags=cv2.IMREAD_UNCHANGED):
    img = cv2.imread(str(path), flags)
    assert img is not None, path
    return img


def _rgb(path):
    return cv2.cvtColor(_read(path), cv2.COLOR_BGR2RGB)


@pytest.fixture(scope="module", params=["plates", "estimated"])
def keyed(request, take):
    info = json.loads((take / "ground_truth" / "cases.json").read_text())
    rows = []
    for cam in info["cameras"]:
        frames = [_rgb(take / cam / f"{f:06d}.png") for f in info["frames"]]
        if request.param == "plates":
            model = background_from_plates(cam, [_rgb(take / "background" / cam / "000000.png")])
        else:
            model = estimate_background(cam, frames)
        for f, image in zip(info["frames"], frames):
            gt = take / "ground_truth"
            stem = f"{f:06d}.png"
            res = key_frame(image, model)
            rows.append({"result": res, "truth": _read(gt / "masks" / cam / stem, 0) > 127,
                         "classes": _read(gt / "classes" / cam / stem, 0)})
    return request.param, rows


def test_iou_and_edge(keyed) -> None:
    _, rows = keyed
    ious = np.array([iou(r["result"].mask, r["truth"]) for r in rows])
    bnd = np.array([boundary_error_px(r["result"].mask, r["truth"]) for r in rows])
    assert ious.mean() >= MEAN_IOU and ious.min() >= MIN_IOU, ious
    assert bnd.mean() <= MAX_BOUNDARY_PX, bnd
    out = inward = 0
    for r in rows:
        cls = attribute_errors(r["result"].mask, r["truth"], r["classes"])
        edge = cls == CLASSES.index("boundary")
        out += int((edge & r["result"].mask).sum())
        inward += int((edge & ~r["result"].mask).sum())
    assert abs(out - inward) / max(out + inward, 1) <= MAX_EDGE_BIAS, (out, inward)


def test_dark_clothing_and_shadows(keyed) -> None:
    """Near-black clothing stays foreground, shadows (cast and contact, hard and soft) stay
    background: at most 0.5 % of either class's pixels wrong (measured 0.1 %)."""
    _, rows = keyed
    dark_n = dark_wrong = shadow_n = shadow_wrong = 0
    for r in rows:
        mask, cls = r["result"].mask, r["classes"]
        dark = (cls & DARK) > 0
        # the class's interior: its edge pixels are the boundary's
        dark &= cv2.erode(r["truth"].astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
        shadow = (cls & SHADOW) > 0
        dark_n += int(dark.sum())
        dark_wrong += int((dark & ~mask).sum())
        shadow_n += int(shadow.sum())
        shadow_wrong += int((shadow & mask).sum())
    assert dark_n > 1000 and shadow_n > 1000
    assert dark_wrong <= 0.005 * dark_n and shadow_wrong <= 0.005 * shadow_n, (
        dark_wrong, dark_n, shadow_wrong, shadow_n)


def test_the_mask_is_the_mattes_half_level(keyed) -> None:
    """The mask is the soft matte's 0.5 level up to the clean-up (specks dropped, small holes
    filled): they differ on at most 0.05 % of the image."""
    _, rows = keyed
    for r in rows:
        res = r["result"]
        assert np.mean(res.mask != (res.alpha > 0.5)) <= 5e-4


def test_blur_limit_unmixes_a_linear_mix() -> None:
    """The benchmark's blur-limit measurement: a ramp ``a F + (1 - a) b`` unmixed against the
    colour of the nearest fully covered pixel gives back ``a`` (float32 rounding), whatever
    the two foreground colours; a pixel covered by neither side's colour does not."""
    w = 40
    a = np.clip((np.arange(w, dtype=np.float32) - 10) / 20, 0, 1)  # 0 .. 1 over 20 px
    alpha = np.tile(a, (6, 1))  # (6, 40)
    fg = np.zeros((6, w, 3), np.float32)
    fg[:3] = (0.30, 0.12, 0.05)  # skin-like rows
    fg[3:] = (0.02, 0.02, 0.03)  # near-black rows
    bg = np.broadcast_to(np.array([0.022, 0.34, 0.055], np.float32), fg.shape)
    lin = alpha[..., None] * fg + (1 - alpha[..., None]) * bg
    full = alpha >= 1
    near = nearest_colour(lin, full)
    np.testing.assert_allclose(near, fg, atol=1e-6)
    np.testing.assert_allclose(unmix_alpha(lin, bg, near), alpha, atol=1e-5)
    off = lin.copy()
    off[:, 20] = (0.3, 0.3, 0.3)  # grey: not between the screen and either foreground colour
    assert np.all(np.abs(unmix_alpha(off, bg, near)[:, 20] - alpha[:, 20]) > 0.05)


def test_edge_facing_of_a_disc() -> None:
    """The benchmark's edge facing on a disc: the outline's top, bottom and sides (by the angle
    of the outward normal, 45 degrees about each axis less the diagonals' margin) get up, down
    and side; every labelled outline pixel lies where the true normal says."""
    h = w = 96
    yy, xx = np.mgrid[0:h, 0:w]
    disc = (xx - 48.0) ** 2 + (yy - 48.0) ** 2 <= 30.0 ** 2
    facing = edge_facing(disc)
    outline = disc & ~cv2.erode(disc.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    ny = (yy - 48.0) / np.hypot(xx - 48.0, yy - 48.0).clip(1e-6)
    nx = (xx - 48.0) / np.hypot(xx - 48.0, yy - 48.0).clip(1e-6)
    want = np.full(disc.shape, -1)
    want[np.abs(nx) > 0.75] = FACINGS.index("side")
    want[ny < -0.75] = FACINGS.index("up")
    want[ny > 0.75] = FACINGS.index("down")
    clear = outline & (want >= 0)  # away from the 0.7 boundaries
    assert clear.sum() > 100
    assert np.all(facing[clear] == want[clear])
    assert facing[18, 48] == FACINGS.index("up") and facing[78, 48] == FACINGS.index("down")


def test_tracking_marks_and_a_moved_camera(take, tmp_path) -> None:
    """The same take rendered with 16 crosses of grey tape on its screen (plates and frames
    alike; each camera sees 4-5 of them at 384 px): keyed with its plates it keys as the clean
    take does (mean IoU within 0.002; measured 0.9790 against 0.9789, frame by frame without
    the motion key), where the smoothed plate alone (``detail_sigma`` out of reach) keys the
    marks as foreground (0.9693). With the take moved (1.5, 0.5) px off its plates (a
    bumped camera; the plates sampled through the RGGB mosaic again) each camera's shift is
    found within 0.1 px or refused (too few marks to pin it), and found in one at least."""
    from dataclasses import replace

    from bench.bench_keying_cases import MOVED_PLATES_PX, shift_plates
    from capture.keying.background import BackgroundConfig, register_plates

    marked = write_keying_cases(tmp_path / "marked", replace(take_config(quick=True),
                                                             tape_marks=16), seed=0)
    moved = tmp_path / "moved"
    shift_plates(marked, moved, MOVED_PLATES_PX)
    info = json.loads((marked / "ground_truth" / "cases.json").read_text())

    def mean_iou(src, config=None) -> float:
        ious = []
        for cam in info["cameras"]:
            model = background_from_plates(
                cam, [_rgb(src / "background" / cam / "000000.png")], config=config)
            for f in info["frames"]:
                res = key_frame(_rgb(src / cam / f"{f:06d}.png"), model)
                truth = _read(src / "ground_truth" / "masks" / cam / f"{f:06d}.png", 0) > 127
                ious.append(iou(res.mask, truth))
        return float(np.mean(ious))

    clean, kept = mean_iou(take), mean_iou(marked)
    blurred = mean_iou(marked, BackgroundConfig(detail_sigma=1e6))
    print(f"clean {clean:.4f}, marked {kept:.4f}, the smoothed plate {blurred:.4f}")
    assert kept >= clean - 0.002 and blurred < kept - 0.003, (clean, kept, blurred)
    found = []
    for cam in info["cameras"]:
        model = background_from_plates(cam, [_rgb(moved / "background" / cam / "000000.png")])
        frames = [_rgb(moved / cam / f"{f:06d}.png") for f in info["frames"]]
        shift = register_plates(model, frames, KeyConfig())
        if shift is not None:
            assert np.hypot(shift[0] - MOVED_PLATES_PX[0], shift[1] - MOVED_PLATES_PX[1]) < 0.1
            found.append(shift)
    assert found, "no camera's shift found"
