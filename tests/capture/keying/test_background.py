"""Background models: from plates, estimated from the take without plates, the noise model,
storage."""

from __future__ import annotations

import json

import numpy as np
import pytest

from capture.keying.background import (
    BackgroundConfig,
    BackgroundModel,
    background_from_plates,
    estimate_background,
    fit_noise,
    load_background,
    robust_plate_mean,
    save_background,
)
from capture.keying.matte import KeyConfig, chroma_distance, key_frame
from capture.keying.sensor import linearize
from rig.errors import ConfigError, FileFormatError, ShapeError
from tests.capture.keying.conftest import iou, read_mask, read_rgb


def test_estimated_without_plates(small_session) -> None:
    """Estimated from the 6 frames alone (the plates ignored), the model matches the plate's
    where the screen was seen (both are smoothed noisy frames: chroma distance between them
    well below the key's sure-background threshold, green within 1 % median) and keys as well
    as the plates do (mean IoU within 0.003)."""
    for cam in ("cam00", "cam01", "cam02"):
        frames = sorted((small_session / cam).iterdir())
        images = [read_rgb(p) for p in frames]
        est = estimate_background(cam, images)
        plate = background_from_plates(cam, [read_rgb(small_session / "background" / cam /
                                                      "000000.png")])
        assert est.source == "estimated" and est.n_frames == 6 and est.cfa == "RGGB"
        assert 0.8 < est.coverage <= 1.0
        truths = [read_mask(small_session / "ground_truth" / "masks" / cam / p.name)
                  for p in frames]
        always_fg = np.logical_and.reduce(truths)  # the subject hid it in every frame
        screen = ~np.logical_or.reduce(truths)  # screen in every frame
        # what the key compares: chroma (shadow-invariant) and, for the shadow factor, green
        d = chroma_distance(est.linear, plate.linear)[screen]
        assert np.median(d) < 0.005 and np.quantile(d, 0.99) < 0.02  # chroma_bg is 0.035
        # green: 1 % median; darker only where the subject's shadow stayed put for most of
        # the 6 frames (the median then sees the shadow: harmless, shadows only scale)
        rel_g = (est.linear[..., 1] / plate.linear[..., 1] - 1)[screen]
        assert np.median(np.abs(rel_g)) < 0.01 and np.quantile(rel_g, 0.99) < 0.03
        assert np.mean(rel_g < -0.03) < 0.1
        # behind the subject in every frame (~5 % of the image): filled in from around it
        assert always_fg.any() and np.all(est.linear > 0)
        assert np.median(chroma_distance(est.linear, plate.linear)[always_fg]) < 0.02
        i_est = np.mean([iou(key_frame(im, est).mask, t) for im, t in zip(images, truths)])
        i_plate = np.mean([iou(key_frame(im, plate).mask, t) for im, t in zip(images, truths)])
        assert i_est >= i_plate - 0.003, (cam, i_est, i_plate)


def test_noise_model_fit() -> None:
    """A flat-ish plate with Poisson-Gaussian noise of known gain and floor (linear units):
    the fit recovers the gain within 15 % (bins of a 256 x 256 plate)."""
    rng = np.random.default_rng(2)
    h, w = 256, 256
    yy, xx = np.mgrid[0:h, 0:w] / 256.0
    clean = np.stack([0.02 + 0.01 * xx, 0.1 + 0.4 * xx * yy, 0.04 + 0.02 * yy], -1)
    gain, floor = 2e-4, 1e-3
    noisy = clean + rng.normal(size=clean.shape) * np.sqrt(gain * clean + floor ** 2)
    g, f = fit_noise(noisy.astype(np.float32), clean.astype(np.float32), None)
    assert abs(g / gain - 1) < 0.15
    assert f < 3 * floor


def test_plates_with_someone_in_them() -> None:
    """Five noisy plates of an uneven screen, the third 8 % brighter (a plate video's
    exposure settling) and with a person-sized patch of something else in it, the fourth with
    a flicker-dark band: the mean leaves out the patch and the band (within 3 px of them) and
    equals the clean plates' mean elsewhere, to the noise of the means."""
    rng = np.random.default_rng(5)
    h, w = 160, 192
    yy, xx = np.mgrid[0:h, 0:w] / float(w)
    clean = np.stack([0.02 + 0.01 * xx, 0.25 + 0.1 * xx * yy, 0.05 + 0.02 * yy], -1)
    gain, floor = 1e-4, 3e-4

    def plate() -> np.ndarray:
        return (clean + rng.normal(size=clean.shape) * np.sqrt(gain * clean + floor ** 2)
                ).astype(np.float32)

    plates = [plate() for _ in range(5)]
    plates[2] = plates[2] * np.float32(1.08)
    plates[2][40:120, 60:100] = (0.3, 0.2, 0.15)  # someone walking out
    plates[3][10:14, :] *= np.float32(0.7)          # a dark band
    mean, typical = robust_plate_mean(plates, None, KeyConfig(), BackgroundConfig())
    assert typical is not None and typical.shape == clean.shape
    sd = np.sqrt(gain * clean + floor ** 2)
    err = (mean - clean) / sd
    # inside the patch 4 plates remain (sd / 2), elsewhere 5 with the brighter one rescaled
    assert np.abs(err[40:120, 60:100]).max() < 3.0
    assert np.abs(err[10:14]).max() < 3.0
    assert np.sqrt(np.mean(err[130:, :] ** 2)) < 0.6  # the mean of 5: sd / sqrt(5) = 0.45
    naive = np.mean(plates, axis=0)
    assert np.abs((naive - clean) / sd)[40:120, 60:100].max(axis=-1).min() > 5  # plain mean


def test_plate_video_with_the_subject_in_its_first_frame(small_session, keyed, tmp_path
                                                         ) -> None:
    """Plates of four empty-studio frames and one with the subject in it (the take's first
    frame): keyed as with the clean plate alone. Measured on the 384 px hard-case take
    (plates + motion key): 0.9800 mean IoU with one or two such frames among six plates, the
    plain mean of the plates 0.909 and 0.891; here (the test session) within 0.002 of the
    clean plate's 0.980."""
    import shutil

    from rig.cli.main import main
    from tests.capture.keying.conftest import CAMERAS

    take = tmp_path / "take"
    for cam in CAMERAS:
        shutil.copytree(small_session / cam, take / cam)
        (take / "background" / cam).mkdir(parents=True)
        for i in range(4):
            shutil.copy(small_session / "background" / cam / "000000.png",
                        take / "background" / cam / f"{i:06d}.png")
        shutil.copy(small_session / cam / "000000.png", take / "background" / cam / "000004.png")
    out = tmp_path / "out"
    assert main(["key", str(take), "-o", str(out), "--workers", "2"]) == 0

    def mean_iou(folder):
        return float(np.mean([iou(read_mask(folder / cam / f"{i:06d}.png"),
                                  read_mask(small_session / "ground_truth" / "masks" / cam
                                            / f"{i:06d}.png"))
                              for cam in CAMERAS for i in range(6)]))

    clean, robust = mean_iou(keyed), mean_iou(out)
    assert robust >= clean - 0.002, (clean, robust)


def test_marks_on_the_screen_stay_in_the_model() -> None:
    """Tracking crosses taped on the screen (2 px lines, a grey of 5-6 % linear), the same in
    the plate and the frame, a subject in front: the model keeps the marks where the plate's
    smoothing would blur them (:func:`capture.keying.background.keep_detail`), so not one
    mark pixel is keyed as foreground and the subject's mask is the constructed one. Against
    the smoothed plate alone (``detail_sigma`` out of reach) the marks are foreground. On a
    plate without marks the model is the smoothed plate, bit for bit."""
    import cv2

    from capture.keying.background import keep_detail
    from capture.keying.matte import gaussian
    from capture.keying.sensor import linear_to_tone

    rng = np.random.default_rng(5)
    h, w = 120, 160
    ramp = np.linspace(0.8, 1.0, w)[None, :, None]
    screen = (ramp * np.array([0.03, 0.30, 0.06])).repeat(h, axis=0).astype(np.float32)
    marks = np.zeros((h, w), np.uint8)
    for y, x in rng.integers(12, (h - 12, w - 12), (14, 2)):
        cv2.line(marks, (int(x) - 6, int(y)), (int(x) + 6, int(y)), 255, 2)
        cv2.line(marks, (int(x), int(y) - 6), (int(x), int(y) + 6), 255, 2)
    marks[30:90, 60:100] = 0  # none behind the subject
    cover = marks[..., None] / np.float32(255.0)
    marked = screen * (1 - cover) + cover * np.array([0.05, 0.06, 0.05], np.float32)
    subject = np.zeros((h, w), bool)
    subject[30:90, 60:100] = True
    noise = (1e-4, 3e-4)

    def shot(lin: np.ndarray) -> np.ndarray:
        sd = np.sqrt(noise[0] * lin + noise[1] ** 2)
        return linear_to_tone(np.clip(lin + rng.normal(size=lin.shape) * sd, 0, 1))

    frame_lin = np.where(subject[..., None], np.float32([0.4, 0.25, 0.2]), marked)
    plate, frame = shot(marked), shot(frame_lin)
    key = KeyConfig(cfa="none")
    away = (marks > 0) & ~cv2.dilate(subject.astype(np.uint8), np.ones((7, 7), np.uint8)
                                     ).astype(bool)
    kept = key_frame(frame, background_from_plates("cam00", [plate], key), key)
    blurred = key_frame(frame, background_from_plates(
        "cam00", [plate], key, BackgroundConfig(detail_sigma=1e6)), key)
    assert kept.mask[away].sum() == 0 and iou(kept.mask, subject) > 0.97, \
        (kept.mask[away].sum(), iou(kept.mask, subject))
    assert blurred.mask[away].sum() > 200, blurred.mask[away].sum()
    # nothing to keep on a plain plate
    plain = linearize(shot(screen), key)
    smooth = gaussian(plain, BackgroundConfig().smooth_sigma_px)
    np.testing.assert_array_equal(keep_detail(plain, smooth, noise, 1, BackgroundConfig()),
                                  smooth)


def test_plates_registered_to_a_shifted_take(tmp_path, capsys) -> None:
    """The camera moved after the plates were shot: the take's screen, tracking crosses and
    all, is the plates' shifted by (1.3, -0.6) px (rendered exactly, area-sampled at 4 x 4,
    through a lens blur of 0.7 px), with a subject in front and a vignetting that stays with
    the sensor. The shift comes back
    within 0.15 px, and the moved model keys the marks as background where the unmoved one
    keys their edges as foreground (641 pixels away from the subject); unshifted, or on a
    screen without marks (nothing to pin a shift to), none is given. (Without the lens blur
    the area-sampled edges of the shifted marks are not what interpolating the plate gives:
    about 220 pixels stay foreground even at the true shift.)"""
    import cv2

    from capture.keying.background import register_plates, shifted_model
    from capture.keying.sensor import linear_to_tone

    rng = np.random.default_rng(9)
    h, w, ss = 120, 160, 4
    crosses = rng.uniform((12, 12), (h - 12, w - 12), (16, 2))

    def screen(shift: tuple[float, float], marks: bool = True) -> np.ndarray:
        """(h, w, 3) linear: the screen moved by ``shift`` (its content at x + shift seen at
        x, as the plates' model shifted), area-sampled."""
        yy, xx = np.mgrid[0:h * ss, 0:w * ss] / ss + (0.5 / ss - 0.5)
        xs, ys = xx + shift[0], yy + shift[1]
        base = (0.8 + 0.2 * xs / w)[..., None] * np.array([0.03, 0.30, 0.06])
        on = np.zeros(xs.shape, bool)
        if marks:
            for cy, cx in crosses:
                dx, dy = np.abs(xs - cx), np.abs(ys - cy)
                on |= ((dx < 6) & (dy < 1.2)) | ((dy < 6) & (dx < 1.2))
        img = np.where(on[..., None], np.array([0.05, 0.06, 0.05]), base)
        img = img.reshape(h, ss, w, ss, 3).mean(axis=(1, 3))
        img = cv2.GaussianBlur(img, (0, 0), 0.7)  # the lens (the sim's takes: 0.5 px)
        vig = 1 - 0.3 * (((np.mgrid[0:h, 0:w][1] - w / 2) / w) ** 2
                         + ((np.mgrid[0:h, 0:w][0] - h / 2) / h) ** 2)[..., None]
        return (img * vig).astype(np.float32)

    subject = np.zeros((h, w), bool)
    subject[35:95, 60:100] = True
    noise = (1e-4, 3e-4)

    def shot(lin: np.ndarray, with_subject: bool) -> np.ndarray:
        if with_subject:
            lin = np.where(subject[..., None], np.float32([0.4, 0.25, 0.2]), lin)
        sd = np.sqrt(noise[0] * lin + noise[1] ** 2)
        return linear_to_tone(np.clip(lin + rng.normal(size=lin.shape) * sd, 0, 1))

    key = KeyConfig(cfa="none")
    true = (1.3, -0.6)
    for marks in (True, False):
        model = background_from_plates("cam00", [shot(screen((0, 0), marks), False)], key)
        frames = [shot(screen(true, marks), True) for _ in range(3)]
        found = register_plates(model, frames, key)
        if not marks:
            assert found is None, found
            continue
        assert found is not None and np.hypot(found[0] - true[0], found[1] - true[1]) < 0.15, found
        assert register_plates(model, [shot(screen((0, 0)), True) for _ in range(3)],
                               key) is None
        moved = shifted_model(model, found)
        assert moved.shift_px == found
        away = ~cv2.dilate(subject.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
        before = key_frame(frames[0], model, key).mask & away
        after = key_frame(frames[0], moved, key).mask & away
        assert after.sum() == 0 and before.sum() > 20, (before.sum(), after.sum())
        # `studio key` moves the plates, reports it and keys the take against them
        take = tmp_path / "take"
        (take / "cam00").mkdir(parents=True)
        (take / "background" / "cam00").mkdir(parents=True)
        cv2.imwrite(str(take / "background" / "cam00" / "000000.png"),
                    shot(screen((0, 0)), False)[..., ::-1])
        for i, fr in enumerate(frames):
            cv2.imwrite(str(take / "cam00" / f"{i:06d}.png"), fr[..., ::-1])
        from rig.cli.main import main

        assert main(["key", str(take), "-o", str(tmp_path / "out"), "--cfa", "none"]) == 0
        printed = " ".join(capsys.readouterr().out.split())
        report = json.loads((tmp_path / "out" / "key.json").read_text())
        shift = report["backgrounds"][0]["shift_px"]
        assert np.hypot(shift[0] - true[0], shift[1] - true[1]) < 0.15, shift
        assert "camera cam00: the take is shifted by (+1." in printed, printed
        for i in range(len(frames)):
            mask = read_mask(tmp_path / "out" / "cam00" / f"{i:06d}.png")
            assert not (mask & away).any() and iou(mask, subject) > 0.95


def test_storage_round_trip(tmp_path) -> None:
    rng = np.random.default_rng(0)
    model = BackgroundModel("cam07", rng.uniform(0.01, 0.5, (20, 30, 3)).astype(np.float32),
                            noise=(1e-4, 2e-4), source="estimated", n_frames=12, coverage=0.93,
                            cfa="GRBG")
    save_background(model, tmp_path / "b.npz")
    back = load_background(tmp_path / "b.npz")
    assert (back.camera, back.noise, back.source, back.n_frames, back.coverage, back.cfa) == (
        "cam07", (1e-4, 2e-4), "estimated", 12, 0.93, "GRBG")
    np.testing.assert_allclose(back.linear, model.linear, rtol=1e-3)  # stored as float16
    (tmp_path / "bad.npz").write_bytes(b"not a zip")
    with pytest.raises(FileFormatError):
        load_background(tmp_path / "bad.npz")


def test_errors() -> None:
    grey = np.full((64, 64, 3), 128, np.uint8)
    with pytest.raises(ConfigError):
        estimate_background("c", [grey, grey])
    with pytest.raises(ConfigError):
        background_from_plates("c", [])
    with pytest.raises(ShapeError):
        background_from_plates("c", [grey, grey[:32]])
    # a raw mosaic is demosaiced first
    raw = np.full((64, 64), 90, np.uint8)
    model = background_from_plates("c", [raw], raw_pattern="RGGB")
    assert model.linear.shape == (64, 64, 3) and model.cfa == "RGGB"
    np.testing.assert_allclose(model.linear, linearize(np.full((64, 64, 3), 90, np.uint8),
                                                       KeyConfig()), rtol=1e-5)
