"""rig.geometry.crops.input_box, the one person-crop box (the training set and inference both
use it), against a box written straight from its definition, pixel by pixel."""

from __future__ import annotations

import math

import numpy as np
import pytest

from rig.geometry.crops import input_box


def reference_box(mask: np.ndarray | None, uv: np.ndarray, margin_frac: float,
                  image_size: tuple[int, int]) -> tuple[int, int, int]:
    """The definition with Python loops: the bounding box of the mask's pixels and of the
    keypoints inside the image ([-0.5, W - 0.5] x [-0.5, H - 0.5]; floor / ceil), the square of
    its longer side plus ``margin_frac`` of it on every side, centred (ties to the upper-left)."""
    w, h = image_size
    pts: list[tuple[float, float]] = []
    if mask is not None:
        pts += [(float(x), float(y)) for y in range(h) for x in range(w) if mask[y, x]]
    for u, v in uv:
        if -0.5 <= u <= w - 0.5 and -0.5 <= v <= h - 0.5:
            pts += [(math.floor(u), math.floor(v)), (math.ceil(u), math.ceil(v))]
    x_lo, x_hi = min(p[0] for p in pts), max(p[0] for p in pts)
    y_lo, y_hi = min(p[1] for p in pts), max(p[1] for p in pts)
    side = math.ceil(max(x_hi - x_lo + 1, y_hi - y_lo + 1) * (1 + 2 * margin_frac))
    return (math.floor((x_lo + x_hi + 1 - side) / 2), math.floor((y_lo + y_hi + 1 - side) / 2),
            side)


@pytest.mark.parametrize("seed", range(40))
def test_input_box_matches_its_definition(seed):
    """Random blobs and keypoints (some outside the image, some beyond the mask), with and
    without a mask: the box is the same integers."""
    rng = np.random.default_rng(seed)
    w, h = int(rng.integers(8, 40)), int(rng.integers(8, 40))
    mask = np.zeros((h, w), bool)
    x0, y0 = int(rng.integers(0, w - 2)), int(rng.integers(0, h - 2))
    mask[y0:y0 + int(rng.integers(1, 8)), x0:x0 + int(rng.integers(1, 8))] = True
    mask &= rng.random((h, w)) < 0.8
    mask[y0, x0] = True
    uv = rng.uniform([-5.0, -5.0], [w + 5.0, h + 5.0], size=(int(rng.integers(0, 6)), 2))
    margin = float(rng.choice([0.0, 0.05, 0.1, 0.25]))
    assert input_box(mask, uv, margin) == reference_box(mask, uv, margin, (w, h))
    if len(uv) and np.any(np.all((uv >= -0.5) & (uv <= np.array([w, h]) - 0.5), axis=-1)):
        assert input_box(None, uv, margin, (w, h)) == reference_box(None, uv, margin, (w, h))


def test_input_box_refuses_nothing_to_box():
    with pytest.raises(ValueError, match="image size"):
        input_box(None, np.zeros((1, 2)), 0.1)
    with pytest.raises(ValueError, match="non-empty mask or keypoints"):
        input_box(np.zeros((4, 4), bool), np.full((1, 2), 10.0), 0.1)
