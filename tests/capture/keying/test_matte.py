"""Chroma key against the simulated studio's true masks: accuracy with spill and shadows (the
studio's defaults), raw Bayer input, motion blur, hands, clean-up, spill removal (CFA detection:
test_sensor.py)."""

from __future__ import annotations

import functools
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture.keying.background import background_from_plates
from capture.keying.matte import KeyConfig, key_frame, suppress_spill, unmix_coverage
from capture.keying.sensor import demosaic, linearize
from rig.errors import ConfigError, ShapeError
from rig.formats.studio import read_calibration
from rig.formats.subject import read_subject
from rig.geometry.projection import project, world_to_camera
from rig.render import linear_to_srgb
from rig.sim.studio_scene import bayer_mosaic
from tests.capture.keying.conftest import boundary_error_px, iou, read_mask, read_rgb

SIZE_PX = 384
# The target is mean IoU >= 0.99 and no frame below 0.97 at the studio's 1024 px
# (checked in test_full_resolution.py, slow tier). 1 - IoU is the outline error over the area,
# which grows linearly as the image shrinks: at 384 px the same keyer gives
# 1 - 0.01 * 1024/384 = 0.973 mean and 1 - 0.03 * 1024/384 = 0.92 worst.
MEAN_IOU = 1 - 0.01 * 1024 / SIZE_PX
MIN_IOU = 1 - 0.03 * 1024 / SIZE_PX
# resolution-independent: misclassified pixels per outline pixel (measured 0.24 mean, 0.34
# worst at 384 px; 0.21 / 0.26 at 1024 px)
MEAN_BOUNDARY_PX = 0.3
MAX_BOUNDARY_PX = 0.45
HAND_MAX_BOUNDARY_PX = 0.6
# motion blur: the simulator averages 4 sub-frames, so pixels swept by the edge during
# exactly half the exposure have alpha 0.5 with the truth on either side (measured 0.29 / 0.39)
BLUR_MEAN_BOUNDARY_PX = 0.4
BLUR_MAX_BOUNDARY_PX = 0.55
# The studio sessions point-sample their colour (one ray per pixel centre, the truth the same
# ray): a pixel is either the subject's colour or the screen's, demosaicing apart. The key's
# default is made for area-sampled edges (real lenses and sensors, rig.sim.keying_cases);
# point-sampled edges take its sharp-edge rule, step_ratio=0.5 (docs/keying.md)
POINT_SAMPLED = KeyConfig(step_ratio=0.5)


def _cameras(session: Path) -> list[str]:
    return sorted(d.name for d in session.iterdir() if d.name.startswith("cam"))


@functools.lru_cache(maxsize=8)
def _plate_model(session: Path, camera: str):
    return background_from_plates(camera, [read_rgb(session / "background" / camera /
                                                     "000000.png")])


def _key_all(session: Path, raw: bool = False) -> list[dict]:
    out = []
    for cam in _cameras(session):
        model = _plate_model(session, cam)
        for path in sorted((session / cam).iterdir()):
            if raw:
                image = cv2.imread(str(session / "raw" / cam / path.name), cv2.IMREAD_UNCHANGED)
            else:
                image = read_rgb(path)
            truth = read_mask(session / "ground_truth" / "masks" / cam / path.name)
            res = key_frame(image, model, POINT_SAMPLED, raw_pattern="RGGB" if raw else None)
            out.append({"camera": cam, "frame": path.name, "mask": res.mask, "alpha": res.alpha,
                        "iou": iou(res.mask, truth),
                        "boundary": boundary_error_px(res.mask, truth)})
    return out


@pytest.fixture(scope="module")
def keyed(small_session) -> list[dict]:
    return _key_all(small_session)


def test_iou_with_spill_and_shadows(keyed) -> None:
    ious = np.array([k["iou"] for k in keyed])
    bnd = np.array([k["boundary"] for k in keyed])
    assert ious.mean() >= MEAN_IOU and ious.min() >= MIN_IOU, ious
    assert bnd.mean() <= MEAN_BOUNDARY_PX and bnd.max() <= MAX_BOUNDARY_PX, bnd
    alphas = np.concatenate([k["alpha"].ravel() for k in keyed])
    assert alphas.min() >= 0.0 and alphas.max() <= 1.0


def test_raw_bayer_input_matches_rgb(small_session, keyed) -> None:
    """Raw RGGB frames demosaiced by the keyer give what the demosaiced PNGs give (the PNGs are
    that demosaic, up to OpenCV's 2-pixel image border)."""
    raw = _key_all(small_session, raw=True)
    ious = np.array([k["iou"] for k in raw])
    assert ious.mean() >= MEAN_IOU and ious.min() >= MIN_IOU, ious
    for a, b in zip(raw, keyed):
        inner = (slice(2, -2), slice(2, -2))
        assert np.array_equal(a["mask"][inner], b["mask"][inner]), (a["camera"], a["frame"])


def test_motion_blur(blur_session) -> None:
    res = _key_all(blur_session)
    bnd = np.array([k["boundary"] for k in res])
    ious = np.array([k["iou"] for k in res])
    assert bnd.mean() <= BLUR_MEAN_BOUNDARY_PX and bnd.max() <= BLUR_MAX_BOUNDARY_PX, bnd
    assert ious.min() >= MIN_IOU, ious


@functools.lru_cache(maxsize=2)
def _truth(session: Path):
    """(rig, joint names, joints (F, J, 3)) of a simulated session."""
    rig = read_calibration(session / "ground_truth" / "calibration.yaml")
    names = read_subject(session / "ground_truth" / "subject").skeleton.joint_names
    return rig, names, np.load(session / "ground_truth" / "motion.npz")["joints"]


def _hand_pixels(session: Path, camera_index: int, frame: int, truth: np.ndarray) -> list:
    """True-mask pixels of each hand: within 5 cm (projected) of the wrist-to-fingertip
    segment of the subject's skeleton at that frame."""
    rig, names, all_joints = _truth(session)
    joints = all_joints[frame]
    cam = rig.cameras[camera_index]
    h, w = truth.shape
    vv, uu = np.mgrid[0:h, 0:w]
    regions = []
    for side in ("l", "r"):
        a, b = joints[names.index(f"{side}_wrist")], joints[names.index(f"{side}_hand")]
        pts = a + np.linspace(0, 1, 7)[:, None] * (b - a)
        uv = project(pts, cam)
        z = world_to_camera(pts, cam)[:, 2]
        near = np.zeros((h, w), bool)
        for (u, v), zi in zip(uv, z):
            r = 0.05 * cam.K[0, 0] / zi
            near |= (uu - u) ** 2 + (vv - v) ** 2 <= r * r
        regions.append(near & truth)
    return regions


def test_hands_are_kept(small_session, keyed) -> None:
    """Per-part recall on the hands (the parts most often detached from the body's outline,
    and what an area-based clean-up would lose first). At 384 px a hand is 5-6 px thick, so
    every pixel of outline error costs it 15-20 % of its area: the test bounds the misses per
    hand-outline pixel and the recall. A hand's outline is mostly grazing-angle surface, dark
    and lit by the green floor from below (its last row of pixels is the hardest of the whole
    body): measured 0.48 px and 0.85 recall at worst, against 0.34 px for the whole outline."""
    cams = _cameras(small_session)
    cross = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], np.uint8)
    checked = 0
    for k in keyed:
        truth = read_mask(small_session / "ground_truth" / "masks" / k["camera"] / k["frame"])
        outline = truth & ~cv2.erode(truth.astype(np.uint8), cross).astype(bool)
        for hand in _hand_pixels(small_session, cams.index(k["camera"]),
                                 int(Path(k["frame"]).stem), truth):
            if hand.sum() < 30:  # hidden behind the body in this view
                continue
            missed = (hand & ~k["mask"]).sum()
            recall = 1 - missed / hand.sum()
            per_outline = missed / max((hand & outline).sum(), 1)
            assert recall >= 0.8 and per_outline <= HAND_MAX_BOUNDARY_PX, (
                k["camera"], k["frame"], recall, per_outline)
            checked += 1
    assert checked >= 10


def _paint(plate: np.ndarray, rgb_linear, mask: np.ndarray) -> np.ndarray:
    """The plate with ``mask`` painted in a linear colour, re-imaged through the RGGB sensor
    (mosaic + bilinear demosaic) like the simulated camera."""
    cfg = KeyConfig()
    lin = linearize(plate, cfg)
    lin[mask] = rgb_linear
    srgb = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * np.power(lin, 1 / 2.4) - 0.055)
    rgb = np.round(np.clip(srgb, 0, 1) * 255).astype(np.uint8)
    return demosaic(bayer_mosaic(rgb), "RGGB")


def test_clean_up_keeps_small_parts_drops_noise(small_session) -> None:
    cam = _cameras(small_session)[0]
    plate = read_rgb(small_session / "background" / cam / "000000.png")
    model = _plate_model(small_session, cam)
    h, w = plate.shape[:2]
    vv, uu = np.mgrid[0:h, 0:w]
    body = (uu - 190) ** 2 / 40 ** 2 + (vv - 200) ** 2 / 110 ** 2 <= 1
    hand = (uu - 300) ** 2 + (vv - 120) ** 2 <= 5 ** 2  # 81 px, detached from the body
    ring = ((uu - 190) ** 2 + (vv - 200) ** 2 <= 30 ** 2) & (
        (uu - 190) ** 2 + (vv - 200) ** 2 > 12 ** 2)  # real gap in the middle of the body
    specks = np.zeros((h, w), bool)
    rng = np.random.default_rng(3)
    for y, x in zip(rng.integers(20, h - 20, 12), rng.integers(20, 80, 12)):
        specks[y, x] = True  # single pixels of sensor-noise-like colour
    skin = (0.55, 0.33, 0.22)
    img = _paint(plate, skin, (body & ~((uu - 190) ** 2 + (vv - 200) ** 2 <= 12 ** 2)) | hand)
    lin = linearize(img, KeyConfig())
    lin[specks] *= (1.6, 1.0, 1.5)  # a few noise sigmas off the screen's chroma
    srgb = np.where(lin <= 0.0031308, 12.92 * lin, 1.055 * np.power(lin, 1 / 2.4) - 0.055)
    img = np.round(np.clip(srgb, 0, 1) * 255).astype(np.uint8)
    mask = key_frame(img, model, POINT_SAMPLED).mask
    assert (mask & hand).sum() >= 0.9 * hand.sum()
    assert not (mask & specks).any()
    gap = (uu - 190) ** 2 + (vv - 200) ** 2 <= 10 ** 2  # the gap minus its outline pixels
    assert not (mask & gap).any(), "a clean-screen hole was filled"
    assert (mask & ring).sum() >= 0.97 * ring.sum()


def test_spill_suppression() -> None:
    """Screen-coloured light added to non-green colours is removed (green no longer exceeds
    max(R, B), the colour moves back towards the original); other colours are unchanged."""
    rng = np.random.default_rng(0)
    bg = np.broadcast_to(np.array([0.015, 0.22, 0.036], np.float32), (500, 3))
    f = rng.uniform(0.02, 0.9, (500, 3)).astype(np.float32)
    f[:, 1] = np.minimum(f[:, 1], np.maximum(f[:, 0], f[:, 2]))  # no green-dominant colour
    k = rng.uniform(0.1, 0.6, (500, 1)).astype(np.float32)
    spilled = f + k * bg
    out = suppress_spill(spilled[:, None], bg[:, None])[:, 0]
    assert np.all(out[:, 1] <= np.maximum(out[:, 0], out[:, 2]) + 1e-6)
    err_out = np.linalg.norm(out - f, axis=1)
    err_in = np.linalg.norm(spilled - f, axis=1)
    green = spilled[:, 1] > np.maximum(spilled[:, 0], spilled[:, 2])
    assert green.sum() > 100 and np.all(err_out[green] < err_in[green])
    assert np.all(err_out <= err_in + 1e-6)
    same = suppress_spill(f[:, None], bg[:, None])[:, 0]
    np.testing.assert_allclose(same, f, atol=1e-6)


def test_bad_input() -> None:
    model = background_from_plates("c", [np.full((64, 64, 3), (40, 140, 60), np.uint8)])
    with pytest.raises(ShapeError):
        key_frame(np.zeros((32, 32, 3), np.uint8), model)
    with pytest.raises(ShapeError):
        key_frame(np.zeros((64, 64, 3), np.float32), model)
    with pytest.raises(ConfigError):
        KeyConfig(chroma_bg=0.2, chroma_key=0.1)
    with pytest.raises(ConfigError):
        KeyConfig(cfa="XYZW")  # type: ignore[arg-type]
    with pytest.raises(ConfigError, match="bg_clear_px"):
        KeyConfig(bg_clear_px=-1)
    empty = key_frame(np.full((64, 64, 3), (40, 140, 60), np.uint8), model)
    assert not empty.mask.any() and empty.box is None


def test_unmix_coverage_against_lstsq() -> None:
    """The two-parameter unmix of ``p = alpha F + (1 - a) B`` agrees with numpy's least
    squares of the stacked system (the three channels plus the prior's row); with a small
    prior it recovers the coverage of a foreground darker than ``F`` (alpha < a), which the
    one-parameter unmix undercounts, and a large prior gives the one-parameter unmix."""
    rng = np.random.default_rng(7)
    n = 200
    f = rng.uniform(0.05, 0.8, (n, 3))
    b = rng.uniform(0.05, 0.5, (n, 3))
    a_true = rng.uniform(0.1, 0.9, n)
    shade = rng.uniform(0.5, 1.0, n)  # the edge's foreground is this much darker than F
    r = (shade * a_true)[:, None] * f - a_true[:, None] * b
    c = f - b

    def dots(x, y):
        return np.einsum("nc,nc->n", x, y)

    terms = (dots(c, c), dots(c, b), dots(b, b), dots(c, r), dots(b, r))
    for prior in (1e-6, 0.03, 1.0, 1e6):
        got = unmix_coverage(*terms, prior)
        for i in range(0, n, 37):
            w = np.sqrt(prior * dots(c, c)[i])
            m = np.array([[*f[i], w], [*-b[i], -w]]).T  # unknowns (alpha, a)
            sol = np.linalg.lstsq(m, np.r_[r[i], 0.0], rcond=None)[0]
            assert got[i] == pytest.approx(sol[1], rel=1e-6, abs=1e-9)
    np.testing.assert_allclose(unmix_coverage(*terms, 1e-6), a_true, atol=2e-3)
    one = terms[3] / terms[0]
    np.testing.assert_allclose(unmix_coverage(*terms, 1e6), one, atol=1e-5)
    assert np.mean(np.abs(one - a_true)) > 0.05  # the darker edge is undercounted without it
    for bad in ({"brightness_prior": 0.0}, {"smear_brightness_prior": -1.0}):
        with pytest.raises(ConfigError, match="brightness_prior"):
            KeyConfig(**bad)


# a column of the hard-case take's arm underside (rig.sim.keying_cases, docs/keying.md "Motion
# blur"): linear colour and coverage of each row from the arm's shaded interior down across its
# spill-lit rim (the screen's chroma, darker than the screen) to the screen
_SCREEN = np.array([0.015, 0.235, 0.038], np.float32)
_RIM = [((0.007, 0.050, 0.007), 1.0), ((0.007, 0.056, 0.009), 1.0), ((0.007, 0.068, 0.011), 1.0),
        ((0.007, 0.084, 0.014), 1.0), ((0.009, 0.130, 0.021), 0.78), ((0.011, 0.198, 0.031), 0.31),
        ((0.013, 0.216, 0.034), 0.0)]
# a contact shadow under a dark shoe: the screen's colour at these fractions of its brightness
_CONTACT = [(tuple(_SCREEN * f), 0.0) for f in (0.28, 0.3, 0.34, 0.42, 0.55, 0.7, 0.85, 0.95)]


def _profile_frame(rng: np.random.Generator, rows, above) -> tuple[np.ndarray, np.ndarray]:
    """(96, 96, 3) uint8 sRGB of the screen with, in columns 24-71, ``above`` (linear RGB) in
    rows 20-47 and ``rows`` (colour, coverage) from row 48 down (the screen elsewhere), with
    shot noise; and the (96, 96) coverage."""
    lin = np.broadcast_to(_SCREEN, (96, 96, 3)).copy()
    cov = np.zeros((96, 96), np.float32)
    if rows:
        lin[20:48, 24:72], cov[20:48, 24:72] = above, 1.0
        for i, (colour, c) in enumerate(rows):
            lin[48 + i, 24:72], cov[48 + i, 24:72] = colour, c
    lin += rng.normal(0.0, 1.0, lin.shape).astype(np.float32) * np.sqrt(4e-4 * lin + 2e-3 ** 2)
    return (np.clip(linear_to_srgb(lin), 0, 1) * 255 + 0.5).astype(np.uint8), cov


@pytest.mark.parametrize("seed", [0, 3])
def test_spill_lit_rim_and_contact_shadow(seed: int) -> None:
    """A rim of the screen's chroma at full coverage (an underside lit by the screen's bounce)
    stays foreground: the sure background keeps ``bg_clear_px`` clear of the coarse key, which
    the rim misses (with the old 1 px and a 4 px shadow factor about a covered row, 48 pixels,
    was keyed out: 43-62 over seeds 0-7, now 1-23). A contact shadow under a dark shoe stays
    background from its fourth row on; the darkest rows next to the shoe are keyed as a mix
    with it (29-65 pixels over seeds 0-19, 72-95 with the old settings)."""
    rng = np.random.default_rng(seed)
    plate, _ = _profile_frame(rng, [], None)
    old = KeyConfig(bg_clear_px=1, shadow_sigma_px=4.0)
    img, cov = _profile_frame(rng, _RIM, (0.30, 0.16, 0.10))
    truth = cov >= 0.5
    missed = {}
    for name, cfg in (("default", KeyConfig()), ("old", old)):
        res = key_frame(img, background_from_plates("c", [plate], cfg), cfg)
        missed[name] = int((truth & ~res.mask).sum())
        assert not (~truth & res.mask).any()
    assert missed["default"] <= 24 and missed["old"] >= 40, missed
    img, cov = _profile_frame(rng, _CONTACT, (0.03, 0.03, 0.032))
    extra = {}
    for name, cfg in (("default", KeyConfig()), ("old", old)):
        res = key_frame(img, background_from_plates("c", [plate], cfg), cfg)
        assert res.mask[20:48, 24:72].all()
        assert res.mask[51:].sum() <= 2  # the shadow from its fourth row
        extra[name] = int((res.mask & (cov < 0.5)).sum())
    assert extra["default"] <= 72 and extra["default"] < extra["old"], extra
