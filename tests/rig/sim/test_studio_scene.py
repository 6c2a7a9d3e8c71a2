"""The simulated studio scene (:mod:`rig.sim.studio_scene`): green paint, shadows, spill,
sensor noise, the Bayer mosaic and motion blur, rendered with :mod:`rig.render` at 256 px and
checked against the renderer's own mask and depth and against the physics it models."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from rig.errors import ConfigError, ShapeError
from rig.geometry.projection import project
from rig.render import Mesh
from rig.sim.studio_scene import (
    StudioLight,
    StudioSceneConfig,
    bayer_mosaic,
    render_empty_studio,
    render_studio_frame,
    tone_lut,
)
from tests.rig.render.references import SIZE, boundary_band, person, rig_camera


@pytest.fixture(scope="module")
def studio():
    """(renderer, camera, subject mesh, config) for a quick studio at 256 px."""
    cam = rig_camera(3)
    body = person()
    colours = np.tile([0.45, 0.22, 0.18], (len(body.vertices), 1))  # a red-brown garment
    return cam, Mesh(body.vertices, body.faces, vertex_colors=colours)


def test_studio_background_is_green_and_mask_is_the_subjects(studio, renderer1):
    cam, subject = studio
    cfg = StudioSceneConfig()
    frame = render_studio_frame(renderer1, cam, subject, cfg, np.random.default_rng(0))
    alone = renderer1.render_mesh(cam, subject.vertices, subject.faces)
    np.testing.assert_array_equal(frame.mask, alone.mask)
    np.testing.assert_array_equal(frame.depth, alone.depth)
    np.testing.assert_array_equal(frame.face_id, alone.face_id)
    assert frame.rgb.dtype == np.uint8 and frame.rgb.shape == (SIZE, SIZE, 3)
    hsv = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2HSV)
    away = ~cv2.dilate(frame.mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    hue = hsv[..., 0][away]  # OpenCV hue in [0, 180): green is 60
    assert np.mean((hue > 45) & (hue < 80)) > 0.99
    assert np.mean(hsv[..., 1][away] > 100) > 0.99  # saturated, as chroma paint is
    inner = cv2.erode(frame.mask.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    assert np.mean((hsv[..., 0][inner] < 20) | (hsv[..., 0][inner] > 160)) > 0.95  # red-brown


def test_empty_studio_and_shadows(studio, renderer1):
    cam, subject = studio
    cfg = StudioSceneConfig(noise=False)
    frame = render_studio_frame(renderer1, cam, subject, cfg, np.random.default_rng(0))
    empty = render_empty_studio(renderer1, cam, cfg, np.random.default_rng(0))
    assert not empty.mask.any() and np.all(np.isinf(empty.depth)) and np.all(empty.face_id == -1)
    bg = ~cv2.dilate(frame.mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    ratio = frame.linear_rgb[..., 1][bg] / empty.linear_rgb[..., 1][bg]
    # the subject only takes light away (shadows); most of the studio is untouched
    assert ratio.max() < 1.0 + 1e-4
    assert np.mean(np.abs(ratio - 1.0) < 1e-4) > 0.7


@pytest.mark.parametrize("surface", ["floor", "wall"])
def test_shadows_fall_where_the_light_is_blocked(surface, studio, renderer1):
    """One shadow-casting light: the body's shadow lies on the line from the light through it."""
    _, subject = studio
    if surface == "floor":
        light = StudioLight((1.8, 1.3, 3.6), irradiance=1.0, casts_shadow=True)
        through = np.array([0.0, 0.0, 0.8])
    else:
        light = StudioLight((-2.3, -1.5, 1.9), (0.0, 0.0, 1.2), irradiance=1.0,
                            casts_shadow=True)
        through = np.array([0.0, 0.0, 1.45])
    cfg = StudioSceneConfig(noise=False, lights=(light,), ambient=0.02, vignetting=0.0)
    eye = np.array(light.position_m)
    d = through - eye
    if surface == "floor":
        hit = eye + d * eye[2] / -d[2]
    else:  # the cylinder r = wall_radius_m (above the cove)
        a, b = d[:2] @ d[:2], 2 * eye[:2] @ d[:2]
        c = eye[:2] @ eye[:2] - cfg.wall_radius_m ** 2
        hit = eye + d * (-b + np.sqrt(b * b - 4 * a * c)) / (2 * a)
        assert hit[2] > cfg.cove_radius_m
    # a camera that sees the shadow point well away from the body's image
    cams = [rig_camera(i) for i in range(14)]

    def clearance_deg(cam):
        c = cam.center_world
        u1, u2 = hit - c, through - c
        return np.degrees(np.arccos(u1 @ u2 / np.linalg.norm(u1) / np.linalg.norm(u2)))

    inside = [cam for cam in cams if np.all((project(hit, cam) > 10) & (project(hit, cam) < 246))]
    cam = max(inside, key=clearance_deg)
    assert clearance_deg(cam) > 8.0
    frame = render_studio_frame(renderer1, cam, subject, cfg, np.random.default_rng(0))
    empty = render_empty_studio(renderer1, cam, cfg, np.random.default_rng(0))
    u, v = np.rint(project(hit, cam)).astype(int)
    assert not frame.mask[v, u]
    ratio = frame.linear_rgb[v - 1:v + 2, u - 1:u + 2, 1] / empty.linear_rgb[v - 1:v + 2,
                                                                             u - 1:u + 2, 1]
    # umbra: only the ambient 0.02 remains of roughly 0.2-0.5 irradiance
    print(f"{surface} shadow: {ratio.max():.3f} of the unshadowed radiance")
    assert ratio.max() < 0.25, f"no shadow on the {surface} ({ratio.max():.2f})"


def test_green_spill_on_the_subject(studio, renderer1):
    cam, subject = studio
    off = StudioSceneConfig(noise=False, spill_bounce=0.0, spill_rim=0.0, vignetting=0.0)
    on = StudioSceneConfig(noise=False, vignetting=0.0)
    f_off = render_studio_frame(renderer1, cam, subject, off, np.random.default_rng(0))
    f_on = render_studio_frame(renderer1, cam, subject, on, np.random.default_rng(0))
    inner = cv2.erode(f_off.mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    # white lights, no spill: colour ratios are the albedo's everywhere on the subject
    g_over_r = f_off.linear_rgb[..., 1][inner] / f_off.linear_rgb[..., 0][inner]
    np.testing.assert_allclose(g_over_r, 0.22 / 0.45, rtol=1e-4)
    # spill raises green, most near the silhouette (grazing angles)
    gain = f_on.linear_rgb[..., 1] / f_off.linear_rgb[..., 1]
    rim = inner & boundary_band(f_off.mask, 3)
    core = cv2.erode(f_off.mask.astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool)
    assert np.all(gain[inner] > 1.0)
    assert np.median(gain[rim]) > np.median(gain[core]) + 0.1
    red_gain = f_on.linear_rgb[..., 0][inner] / f_off.linear_rgb[..., 0][inner]
    assert np.median(gain[inner]) > np.median(red_gain)


def test_noise_is_seeded_and_poisson_gaussian(studio, renderer1):
    cam, subject = studio
    cfg = StudioSceneConfig()
    a = render_studio_frame(renderer1, cam, subject, cfg, np.random.default_rng(42))
    b = render_studio_frame(renderer1, cam, subject, cfg, np.random.default_rng(42))
    c = render_studio_frame(renderer1, cam, subject, cfg, np.random.default_rng(43))
    assert a.rgb.tobytes() == b.rgb.tobytes() and a.bayer.tobytes() == b.bayer.tobytes()
    assert a.rgb.tobytes() != c.rgb.tobytes()
    # the noise statistics on a linear 12-bit three-chip sensor: var = e + read^2 (electrons)
    lin = StudioSceneConfig(sensor="rgb", tone="linear", adc_bits=8, full_well_e=2000.0,
                            read_noise_e=10.0)
    clean = render_studio_frame(renderer1, cam, subject, StudioSceneConfig(
        sensor="rgb", tone="linear", adc_bits=8, noise=False), np.random.default_rng(0))
    noisy = render_studio_frame(renderer1, cam, subject, lin, np.random.default_rng(1))
    x = clean.linear_rgb[..., 1]
    sel = (x > 0.1) & (x < 0.8)
    e = x[sel] * lin.full_well_e
    lsb_e = lin.full_well_e / 255.0
    resid = noisy.rgb[..., 1][sel].astype(float) * lsb_e - e
    expected_var = e + lin.read_noise_e ** 2 + lsb_e ** 2 / 12.0  # + quantisation
    z = resid / np.sqrt(expected_var)
    assert abs(np.mean(z)) < 0.05
    assert np.std(z) == pytest.approx(1.0, rel=0.05)


def test_bayer_mosaic_layout(studio, renderer1):
    cam, subject = studio
    cfg = StudioSceneConfig(noise=False)
    frame = render_studio_frame(renderer1, cam, subject, cfg, np.random.default_rng(0))
    assert frame.bayer.shape == (SIZE, SIZE) and frame.bayer.dtype == np.uint8
    levels = 2 ** cfg.adc_bits - 1
    code = np.clip(np.rint(frame.linear_rgb * levels), 0, levels).astype(int)
    want = tone_lut(cfg)[code]  # (H, W, 3) what each channel's photosite would read
    np.testing.assert_array_equal(frame.bayer[0::2, 0::2], want[0::2, 0::2, 0])  # R
    np.testing.assert_array_equal(frame.bayer[0::2, 1::2], want[0::2, 1::2, 1])  # G
    np.testing.assert_array_equal(frame.bayer[1::2, 0::2], want[1::2, 0::2, 1])  # G
    np.testing.assert_array_equal(frame.bayer[1::2, 1::2], want[1::2, 1::2, 2])  # B
    np.testing.assert_array_equal(frame.rgb, cv2.cvtColor(frame.bayer, cv2.COLOR_BayerRGGB2RGB))
    tiny = np.arange(2 * 2 * 3).reshape(2, 2, 3)
    np.testing.assert_array_equal(bayer_mosaic(tiny), [[0, 4], [7, 11]])


def test_motion_blur_keeps_the_midpoint_ground_truth(studio, renderer1):
    cam, subject = studio
    cfg = StudioSceneConfig(noise=False, motion_blur_subframes=3, shutter_fraction=1.0)
    sharp = render_studio_frame(renderer1, cam, subject, StudioSceneConfig(noise=False),
                                np.random.default_rng(0))
    prev = subject.vertices - np.array([0.0, 0.06, 0.0])  # 6 cm per frame sideways
    blurred = render_studio_frame(renderer1, cam, subject, cfg, np.random.default_rng(0),
                                  previous_vertices=prev)
    np.testing.assert_array_equal(blurred.mask, sharp.mask)
    np.testing.assert_array_equal(blurred.depth, sharp.depth)
    diff = np.abs(blurred.linear_rgb - sharp.linear_rgb).max(axis=-1) > 1e-3
    assert diff.any()
    # colour changes only near the moving silhouette (and in the moving shadow's penumbra):
    # the subject moves about 3 px per sub-frame here
    near = cv2.dilate(sharp.mask.astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool)
    inner = cv2.erode(sharp.mask.astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool)
    assert np.mean(diff[near & ~inner]) > 5 * np.mean(diff[~near])
    with pytest.raises(ShapeError):
        render_studio_frame(renderer1, cam, subject, cfg, np.random.default_rng(0),
                            previous_vertices=prev[:10])


def test_tape_marks_on_the_screen(renderer1):
    """Tracking crosses (``tape_marks``) change the screen's reflectance to the tape's where
    they lie, in every camera that sees them, and nowhere else: next to each cross's centre
    the noise-free radiance is the clean studio's times the tape's over the paint's
    reflectance (the same light), and half an arm beyond its arms' ends the clean studio's;
    no pixel changes away from the crosses, and none is brighter or darker than the tape
    and the paint allow (edge pixels mix the two)."""
    from rig.render.mesh import srgb_to_linear
    from rig.sim.studio_scene import _tape_arrays

    # crosses wider than the test's 256 px resolve into pixels of tape alone
    cfg = StudioSceneConfig(noise=False, tape_marks=8, tape_arm_m=0.3, tape_width_m=0.15)
    tape = _tape_arrays(cfg)
    ratio = srgb_to_linear(np.asarray(cfg.tape_srgb)) / srgb_to_linear(
        np.asarray(cfg.screen_srgb))
    seen = 0
    for k in range(8):
        cam = rig_camera(k)
        marked = render_empty_studio(renderer1, cam, cfg, np.random.default_rng(0)).linear_rgb
        clean = render_empty_studio(renderer1, cam, StudioSceneConfig(noise=False),
                                    np.random.default_rng(0)).linear_rgb
        changed = np.any(np.abs(marked - clean) > 1e-6, axis=-1)
        near = np.zeros(changed.shape, bool)
        for i in range(cfg.tape_marks):
            c, a, b = tape["c"][i], tape["a"][i], tape["b"][i]
            u, v = project(c, cam)
            corner = project(c + 1.5 * cfg.tape_arm_m * (a + b), cam)
            if not (np.isfinite(u) and np.all(np.isfinite(corner))):
                continue  # behind the camera
            reach = int(np.ceil(np.linalg.norm(corner - (u, v)))) + 2
            if -reach < u < SIZE + reach and -reach < v < SIZE + reach:
                near[max(0, int(v) - reach):max(0, int(v) + reach + 1),
                     max(0, int(u) - reach):max(0, int(u) + reach + 1)] = True
            half = [np.linalg.norm(project(c + sgn * cfg.tape_width_m / 2 * e, cam) - (u, v))
                    for e in (a, b) for sgn in (-1, 1)]
            if not (8 <= u < SIZE - 8 and 8 <= v < SIZE - 8) or min(half) < 2.5:
                continue  # the tape's width does not resolve into pixels of tape alone
            seen += 1
            y, x = int(round(v)), int(round(u))
            window = (marked[y - 1:y + 2, x - 1:x + 2] / clean[y - 1:y + 2, x - 1:x + 2])
            best = np.abs(window / ratio - 1).max(axis=-1).min()  # a pixel of tape alone
            assert best < 0.01, (k, i, best)
            cu, cv = np.rint(corner).astype(int)
            if 0 <= cu < SIZE and 0 <= cv < SIZE:
                np.testing.assert_allclose(marked[cv, cu], clean[cv, cu], rtol=1e-5)
        assert not (changed & ~near).any()
        r = (marked / clean)[changed]
        assert np.all((r >= np.minimum(1, ratio) - 1e-3) & (r <= np.maximum(1, ratio) + 1e-3))
    assert seen >= 3, seen


def test_studio_config_rejects_bad_values():
    with pytest.raises(ConfigError):
        StudioSceneConfig(motion_blur_subframes=0)
    with pytest.raises(ConfigError):
        StudioSceneConfig(adc_bits=20)
    with pytest.raises(ConfigError):
        StudioSceneConfig(sensor="foveon")  # type: ignore[arg-type]
    with pytest.raises(ConfigError):
        StudioSceneConfig(tape_marks=17)
