"""Distance transforms and the paper's 350 x 350 crops: values against brute force, the crop
map's exact inverse, resampling, edge cases."""

from __future__ import annotations

import numpy as np
import pytest

from rig.errors import ConfigError, ShapeError
from rig.geometry.distance_crops import (
    DT_SIZE,
    CropParams,
    crop_for_mask,
    distance_transform,
    distance_transform_crop,
    sample_crop,
    signed_distance,
)

# OpenCV's DIST_MASK_PRECISE is exact Euclidean; float32 output
EXACT_PX = 1e-4


def _brute_signed(mask: np.ndarray, border_background: bool = True) -> np.ndarray:
    """The module's definition, literally: +(distance to the nearest foreground centre - 1/2)
    on background pixels, -(distance to the nearest background centre - 1/2) on foreground
    pixels, outside the image counting as background (or, without ``border_background``, as
    nothing)."""
    h, w = mask.shape
    pad = np.pad(mask, 1) if border_background else mask
    o = 1 if border_background else 0
    ys, xs = np.mgrid[-o:h + o, -o:w + o]
    fg = np.stack([ys[pad], xs[pad]], -1)
    bg = np.stack([ys[~pad], xs[~pad]], -1)
    out = np.zeros((h, w))
    for y in range(h):
        for x in range(w):
            other = bg if mask[y, x] else fg
            dist = np.sqrt(((other - (y, x)) ** 2).sum(-1)).min()
            out[y, x] = -(dist - 0.5) if mask[y, x] else dist - 0.5
    return out


@pytest.fixture
def tiny_mask() -> np.ndarray:
    rng = np.random.default_rng(4)
    m = np.zeros((13, 17), bool)
    m[3:9, 4:12] = True
    m[5:7, 6:9] = False  # a hole
    m[10, 2] = True  # a detached pixel
    m[0, 14:17] = True  # touching the image border
    m |= rng.random(m.shape) < 0.05
    return m


def test_unknown_border_against_brute_force(tiny_mask) -> None:
    """``border="unknown"`` (the visual hull's): the image's own pixels only."""
    m = tiny_mask.copy()
    m[:, -4:] = True  # a silhouette cut by the frame
    ref = _brute_signed(m, border_background=False)
    np.testing.assert_allclose(signed_distance(m, border="unknown"), ref, atol=EXACT_PX)
    assert np.abs(ref - _brute_signed(m)).max() >= 2.0  # not closed at the frame
    with pytest.raises(ConfigError):
        signed_distance(tiny_mask, border="outside")


def test_values_against_brute_force(tiny_mask) -> None:
    ref = _brute_signed(tiny_mask)
    np.testing.assert_allclose(signed_distance(tiny_mask), ref, atol=EXACT_PX)
    np.testing.assert_allclose(distance_transform(tiny_mask), np.abs(ref), atol=EXACT_PX)
    np.testing.assert_allclose(distance_transform(tiny_mask, "outside"), np.maximum(ref, 0),
                               atol=EXACT_PX)
    boundary = distance_transform(tiny_mask)
    # zero set between the pixels: the pixels on either side of the outline are 1/2 off it
    assert np.all(boundary >= 0.5 - EXACT_PX)
    assert np.isclose(boundary[3, 4], 0.5) and np.isclose(boundary[2, 4], 0.5)
    assert np.all(distance_transform(tiny_mask, "outside")[tiny_mask] == 0)


def test_crop_round_trip() -> None:
    crop = CropParams(x0=-37, y0=112, scale_x=0.61, scale_y=0.61, size=350)
    rng = np.random.default_rng(0)
    uv = rng.uniform(-50, 1100, (4, 5, 2))
    np.testing.assert_allclose(crop.crop_to_image(crop.image_to_crop(uv)), uv, atol=1e-9)
    np.testing.assert_allclose(crop.image_to_crop(crop.crop_to_image(uv)), uv, atol=1e-9)
    # the window's first image pixel's outer corner is the crop's outer corner
    np.testing.assert_allclose(crop.image_to_crop(np.array([-37.5, 111.5])), [-0.5, -0.5])
    np.testing.assert_allclose(crop.crop_to_image(np.array([349.5, 349.5])),
                               [-37.5 + 350 / 0.61, 111.5 + 350 / 0.61])
    assert CropParams.from_array(crop.to_array()) == crop
    with pytest.raises(ShapeError):
        crop.image_to_crop(np.zeros((3, 3)))


def _blob(h=720, w=900) -> np.ndarray:
    vv, uu = np.mgrid[0:h, 0:w]
    m = (uu - 430) ** 2 / 120 ** 2 + (vv - 380) ** 2 / 260 ** 2 <= 1
    m |= (uu - 640) ** 2 + (vv - 200) ** 2 <= 25 ** 2  # a detached hand
    return m


def test_crop_geometry() -> None:
    m = _blob()
    dt, crop = distance_transform_crop(m, margin_frac=0.1)
    assert dt.shape == (DT_SIZE, DT_SIZE) and dt.dtype == np.float32
    assert crop.scale_x == crop.scale_y  # square: one scale, Euclidean distances
    ys, xs = np.nonzero(m)
    corners = np.array([[xs.min(), ys.min()], [xs.max(), ys.max()]], float)
    c = crop.image_to_crop(corners)
    margin_crop = 0.1 * max(np.ptp(xs) + 1, np.ptp(ys) + 1) * crop.scale_x
    assert np.all(c >= margin_crop - 1.5) and np.all(c <= DT_SIZE - margin_crop + 0.5)


@pytest.mark.parametrize("units", ["crop", "image"])
def test_crop_values_match_full_resolution(units) -> None:
    """Crop pixels sample the full-resolution DT at their image position (bilinear), in crop
    pixels (x scale) or image pixels; the resampling of a 1-Lipschitz function by area
    averaging over 1/scale ~ 1.7 image pixels moves values by well under a pixel."""
    m = _blob()
    full = signed_distance(m)
    dt, crop = distance_transform_crop(m, mode="signed", units=units)
    rng = np.random.default_rng(1)
    ij = rng.integers(5, DT_SIZE - 5, (400, 2))
    uv = crop.crop_to_image(ij[:, ::-1].astype(float))
    x0, y0 = np.floor(uv).astype(int).T
    fx, fy = (uv - np.floor(uv)).T
    ref = (full[y0, x0] * (1 - fx) * (1 - fy) + full[y0, x0 + 1] * fx * (1 - fy)
           + full[y0 + 1, x0] * (1 - fx) * fy + full[y0 + 1, x0 + 1] * fx * fy)
    scale = crop.scale_x if units == "crop" else 1.0
    np.testing.assert_allclose(dt[ij[:, 0], ij[:, 1]], ref * scale, atol=0.5)
    # the zero set survives: image points on the outline sample ~0 from the crop
    boundary = distance_transform_crop(m)[0]
    on = np.argwhere(np.abs(full) == 0.5)[:50][:, ::-1].astype(float)  # pixels by the outline
    assert np.all(sample_crop(boundary, crop, on) < 0.5 * crop.scale_x + 0.35)


def test_empty_and_border_masks() -> None:
    empty = np.zeros((60, 80), bool)
    dt, crop = distance_transform_crop(empty, size=50)
    assert dt.shape == (50, 50) and np.all(dt > 0) and np.all(np.isfinite(dt))
    assert crop.window_px == (80.0, 80.0)
    assert np.all(np.isinf(signed_distance(empty)))
    # a mask touching the image border: the window reaches beyond the image (background)
    m = np.zeros((60, 80), bool)
    m[0:30, 0:20] = True
    dt, crop = distance_transform_crop(m, size=64)
    assert crop.x0 < 0 and crop.y0 < 0
    # outside the image is background: the image's edge is part of the outline
    s = crop.scale_x
    assert sample_crop(dt, crop, np.array([-0.5, 15.0])) < 0.5 * s + 0.35
    np.testing.assert_allclose(sample_crop(dt, crop, np.array([[10.0, 15.0], [25.0, 15.0]])),
                               np.array([9.5, 5.5]) * s, atol=0.35)


def test_bad_arguments() -> None:
    with pytest.raises(ShapeError):
        distance_transform_crop(np.zeros((4, 4, 3), bool))
    with pytest.raises(ConfigError):
        crop_for_mask(np.ones((4, 4), bool), margin_frac=-0.1)
    with pytest.raises(ConfigError):
        distance_transform(np.ones((4, 4), bool), mode="inside")  # type: ignore[arg-type]


def test_distances_are_the_correctly_rounded_roots_every_time() -> None:
    """Bit for bit the float32 of sqrt(integer squared distance), on every call: OpenCV's
    precise transform alone gave one of two neighbouring floats for the same mask from call to
    call (one thread), so two runs of ``studio key --dt`` differed (tests/test_rerun_equality)."""
    from scipy import ndimage

    yy, xx = np.mgrid[:100, :100]
    mask = ((xx - 50) / 25.0) ** 2 + ((yy - 50) / 33.0) ** 2 < 1  # OpenCV alone: 1,682 px a float off
    pad = np.pad(mask, 1)
    d_fg = ndimage.distance_transform_edt(~pad)[1:-1, 1:-1]  # float64, exact
    d_bg = ndimage.distance_transform_edt(pad)[1:-1, 1:-1]
    want = np.where(mask, -(d_bg.astype(np.float32) - 0.5), d_fg.astype(np.float32) - 0.5)
    for _ in range(3):
        np.testing.assert_array_equal(signed_distance(mask), want.astype(np.float32))
