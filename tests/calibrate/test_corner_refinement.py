"""The point-symmetry corner refinement on analytic corner images: exact where the image is
exact, unbiased under perspective-like affine maps and blur, its sigma tracks the noise, and it
gives up on corners it cannot reach."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calibrate.corner_refinement import SymmetryRefineConfig, refine_corners_symmetry

#: noise-free analytic corners: exact at whole and half pixels, elsewhere bilinear sampling
#: leaves up to ~0.009 px (measured; edges along the pixel axes are the worst case)
EXACT_TOL_PX = 0.02
#: 4 grey levels of noise on a 190-level corner, 12 px window: measured 0.014 px per axis
NOISY_TOL_PX = 0.03


def corner_image(c: np.ndarray, A: np.ndarray, size: int = 64, supersample: int = 20,
                 blur_px: float = 0.8, contrast: float = 190.0, base: float = 30.0) -> np.ndarray:
    """A checkerboard corner at pixel ``c`` whose board axes map to the columns of ``A``
    (px per square): box-filtered over ``supersample``^2 sub-samples on a rotated grid (a
    regular grid quantises an edge along a pixel axis to 1/s px, a rotated one to 1/s^2),
    then blurred."""
    s = supersample
    off = (np.arange(s) + 0.5) / s - 0.5
    du, dv = np.meshgrid(off, off)
    du, dv = du - dv / s, du / s + dv  # rotated grid, as rig.sim.boards.subsample_offsets
    y, x = np.mgrid[0:size, 0:size].astype(np.float64)
    X = (x[..., None, None] + du) - c[0]
    Y = (y[..., None, None] + dv) - c[1]
    Ai = np.linalg.inv(A)
    u = Ai[0, 0] * X + Ai[0, 1] * Y
    v = Ai[1, 0] * X + Ai[1, 1] * Y
    white = ((np.floor(u) + np.floor(v)) % 2 == 0).astype(np.float64)
    img = base + contrast * white.mean(axis=(-1, -2))
    return cv2.GaussianBlur(img.astype(np.float32), (0, 0), blur_px)


@pytest.mark.parametrize("A", [
    np.diag([40.0, 40.0]),                      # fronto-parallel
    np.array([[38.0, 9.0], [-6.0, 33.0]]),      # sheared and rotated
    np.array([[16.0, -3.0], [4.0, 42.0]]),      # strongly foreshortened (2.6:1)
], ids=["frontal", "sheared", "foreshortened"])
def test_recovers_an_exact_corner(A):
    c = np.array([31.37, 32.81])
    img = corner_image(c, A)
    start = c + [0.6, -0.4]
    uv, sigma, ok = refine_corners_symmetry(img, start[None], np.array([np.abs(A).sum(0).min()]),
                                            affine=A[None])
    assert ok[0]
    assert np.linalg.norm(uv[0] - c) < EXACT_TOL_PX
    assert sigma[0] < 0.02


def test_noise_sigma_tracks_the_actual_scatter():
    A = np.diag([40.0, 40.0])
    rng = np.random.default_rng(0)
    c = np.array([31.2, 32.6])
    clean = corner_image(c, A)
    errs, sig = {}, {}
    for noise in (1.0, 8.0):
        e, s = [], []
        for _ in range(40):
            img = clean + rng.normal(0.0, noise, clean.shape).astype(np.float32)
            uv, sigma, ok = refine_corners_symmetry(img, c[None] + 0.3, np.array([40.0]),
                                                    affine=A[None])
            assert ok[0]
            e.append(uv[0] - c)
            s.append(sigma[0])
        errs[noise] = np.sqrt(np.mean(np.square(e)))
        sig[noise] = np.median(s)
    assert errs[1.0] < NOISY_TOL_PX
    # measured: 1 grey level 0.009 px error / 0.004 px sigma (the interpolation bias is no
    # noise), 8 grey levels 0.020 / 0.017: sigma follows the noise and is the right size
    # when noise dominates; the detector adds a floor in quadrature for the rest
    assert sig[8.0] / sig[1.0] > 2.5
    assert 0.5 < sig[8.0] / errs[8.0] < 2.0


def test_a_corner_out_of_reach_is_rejected():
    A = np.diag([40.0, 40.0])
    c = np.array([31.0, 32.0])
    img = corner_image(c, A)
    cfg = SymmetryRefineConfig(max_shift_px=0.5)
    uv, sigma, ok = refine_corners_symmetry(img, (c + [1.5, 0.0])[None], np.array([40.0]), cfg,
                                            affine=A[None])
    assert not ok[0] and not np.isfinite(sigma[0])
    assert np.allclose(uv[0], c + [1.5, 0.0])  # unrefined corners are returned as given


def test_corners_at_the_image_border_use_a_smaller_window():
    A = np.diag([40.0, 40.0])
    c = np.array([6.4, 31.7])  # 6 px from the left border
    img = corner_image(c, A)
    uv, _sigma, ok = refine_corners_symmetry(img, (c + 0.3)[None], np.array([40.0]),
                                             affine=A[None])
    assert ok[0] and np.linalg.norm(uv[0] - c) < 3 * EXACT_TOL_PX


def test_empty_and_isotropic_inputs():
    img = corner_image(np.array([32.0, 32.0]), np.diag([30.0, 30.0]))
    uv, sigma, ok = refine_corners_symmetry(img, np.zeros((0, 2)), np.zeros(0))
    assert uv.shape == (0, 2) and sigma.shape == (0,) and ok.shape == (0,)
    uv, sigma, ok = refine_corners_symmetry(img, np.array([[32.3, 31.8]]), np.array([30.0]))
    assert ok[0] and np.linalg.norm(uv[0] - 32.0) < EXACT_TOL_PX
