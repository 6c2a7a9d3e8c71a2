"""Sub-pixel refinement of chessboard-style corners by point symmetry.

A checkerboard corner is point-symmetric about itself: each of the two edges through the corner
is a straight line through it (perspective keeps lines straight), the sectors between them
alternate in colour, and a symmetric blur keeps the symmetry, so ``I(c + d) = I(c - d)`` for
offsets ``d`` around the corner ``c``. The refinement minimises

    E(c) = sum_d w(d) (I(c + d) - I(c - d))^2

over ``c`` by Gauss-Newton, all corners at once, with bilinear sampling of a lightly smoothed
image (bicubic measured no better on renders). (A linear illumination gradient across the window, solved with the corner, measured no
better on renders with graded light and vignetting once the window is this large, and was
dropped.)

The window must stay inside the corner's symmetric zone: the two black squares and the two
white squares up to their markers' inner bits on a ChArUco board. That zone is a disc in
*board* units, which a tilted board squeezes into an ellipse in the image. The window is
therefore that ellipse: offsets ``d`` whose board-unit preimage ``A^-1 d`` (``A`` the local
board-to-image Jacobian) lies within ``radius_fraction`` squares. A circular window sized by
the longer side would reach past the zone on strongly foreshortened views, where it biased
corners by up to several pixels. The Gauss-Newton covariance gives each corner's standard
deviation, used as its weight in the solve.

This is the idea of Schops et al., "Why having 10,000 parameters in your camera model is
better than twelve" (CVPR 2020), reduced to an image-space point reflection.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np


@dataclass(frozen=True)
class SymmetryRefineConfig:
    """Options of the point-symmetry corner refinement."""

    radius_fraction: float = 0.30
    """Window radius in board units, as a fraction of the square size (the window is that disc
    mapped into the image by the local board-to-image Jacobian)."""
    window: str = "disc"
    """``disc`` (|u| <= radius) or ``square`` (max(|u_x|, |u_y|) <= radius) in board units."""
    taper: float = 0.8
    """Gaussian taper of the weights: sigma = taper x radius."""
    min_radius_px: float = 2.5
    """The window's short semi-axis is at least this many pixels."""
    max_radius_px: float = 14.0
    """... and its long semi-axis at most this many (bounds the work per corner)."""
    smoothing_sigma_px: float = 0.7
    """Gaussian pre-smoothing; makes bilinear sampling's gradient continuous."""
    iterations: int = 12
    """Gauss-Newton iterations at most (2-3 on the simulated ring from OpenCV's corners)."""
    tolerance_px: float = 3e-3
    """A corner stops once its step is below this (a fifth of the corners' 0.015 px noise on
    the simulated ring). Measured there against 1e-3: 11 % fewer evaluations, corner RMS
    unchanged to 1e-5 px; 1e-2 saved 30 % and moved the RMS by 3e-5 px."""
    max_shift_px: float = 2.0
    """Corners that move further than this from the detector's estimate are rejected."""


#: corners are grouped by window half-size rounded up to this many pixels: each group is one
#: vectorised Gauss-Newton over a common grid. 4 px measured 20-25 % faster than 2 px (half as
#: many groups; the padding is zero weight) and faster than one group per image.
GROUP_STEP_PX = 4


def _half_grid(n: int) -> tuple[np.ndarray, np.ndarray]:
    """(K,) x and y offsets of the first half, in raster order, of the (2n + 1)^2 grid: one of
    each +-d pair (the centre pairs with itself and is left out)."""
    e = np.arange(-n, n + 1, dtype=np.float32)
    dx, dy = np.meshgrid(e, e)  # (S, S), indexed [dy, dx]
    K = ((2 * n + 1) ** 2 - 1) // 2
    return dx.reshape(-1)[:K], dy.reshape(-1)[:K]


def _window_weights(A: np.ndarray, sv: np.ndarray, cfg: SymmetryRefineConfig
                    ) -> tuple[int, np.ndarray]:
    """Half-size ``n`` of the common (2n + 1)^2 pixel grid of offsets and per-corner taper
    weights (P, K) over its first half (:func:`_half_grid`), zero outside each corner's window.
    ``sv``: (P, 2) singular values of ``A``, descending."""
    rho = cfg.radius_fraction
    # scale each Jacobian so that the window's semi-axes respect the pixel bounds
    scale = np.where(rho * sv[:, 1] < cfg.min_radius_px,
                     cfg.min_radius_px / np.maximum(rho * sv[:, 1], 1e-9), 1.0)
    scale = np.minimum(scale, cfg.max_radius_px / np.maximum(rho * sv[:, 0], 1e-9))
    A = A * scale[:, None, None]
    reach = 1.0 if cfg.window == "disc" else np.sqrt(2.0)
    n = int(np.ceil(min(cfg.max_radius_px, float(np.max(rho * sv[:, 0] * scale))) * reach))
    dx, dy = _half_grid(n)
    Ai = np.linalg.inv(A).astype(np.float32)  # (P, 2, 2)
    ux = Ai[:, 0, 0, None] * dx + Ai[:, 0, 1, None] * dy  # board units (squares), (P, K)
    uy = Ai[:, 1, 0, None] * dx + Ai[:, 1, 1, None] * dy
    r2 = (ux * ux + uy * uy) * np.float32(1.0 / rho**2)  # 1 at the window edge
    inside = r2 <= 1.0 if cfg.window == "disc" else np.maximum(np.abs(ux), np.abs(uy)) <= rho
    w = np.exp(r2 * np.float32(-0.5 / cfg.taper**2))
    w[~inside] = 0.0
    return n, w


def refine_corners_symmetry(
    gray: np.ndarray, corners: np.ndarray, square_px: np.ndarray,
    config: SymmetryRefineConfig | None = None, affine: np.ndarray | None = None,
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Refine corners of a chessboard pattern.

    Args:
        gray: (H, W) uint8 or float image.
        corners: (P, 2) initial corners (OpenCV pixel convention).
        square_px: (P,) local square size in pixels (used when ``affine`` is not given).
        config: options.
        affine: (P, 2, 2) local board-to-image Jacobian per corner: its columns are the image
            displacement, px, of one square step along the board's x and y. ``None``: an
            isotropic ``square_px`` (an untilted board).
    Returns:
        refined (P, 2), sigma_px (P,) estimated standard deviation per coordinate, ok (P,) bool.
    """
    cfg = config or SymmetryRefineConfig()
    P = len(corners)
    c0 = np.asarray(corners, dtype=np.float64).reshape(-1, 2)
    out = c0.copy()
    sigma = np.full(P, np.inf)
    ok = np.zeros(P, dtype=bool)
    if P == 0:
        return out, sigma, ok
    if affine is None:
        sq = np.broadcast_to(np.asarray(square_px, dtype=np.float64), (P,))
        affine = sq[:, None, None] * np.eye(2)
    A = np.asarray(affine, dtype=np.float64)
    # corners grouped by window size, so that small windows do not pay for the largest one
    sv = np.linalg.svd(A, compute_uv=False)
    reach = cfg.radius_fraction * sv[:, 0] * (1.0 if cfg.window == "disc" else np.sqrt(2.0))
    step = GROUP_STEP_PX
    size = step * np.clip(np.ceil(np.minimum(reach, cfg.max_radius_px * 1.5) / step), 1,
                          None).astype(int)
    img = _smoothed_crop(gray, c0, int(size.max()) + int(np.ceil(cfg.max_shift_px)) + 8, cfg)
    for group in np.unique(size):
        sel = np.flatnonzero(size == group)
        out[sel], sigma[sel], ok[sel] = _refine_group(img, c0[sel], A[sel], sv[sel], cfg)
    return out, sigma, ok


def _smoothed_crop(img: np.ndarray, c0: np.ndarray, margin: int, cfg: SymmetryRefineConfig):
    """The smoothed crop around all corners: ((h, w) float32, x0, y0)."""
    h_img, w_img = img.shape[:2]
    x_lo = int(max(0, np.floor(c0[:, 0].min()) - margin))
    y_lo = int(max(0, np.floor(c0[:, 1].min()) - margin))
    x_hi = int(min(w_img, np.ceil(c0[:, 0].max()) + margin + 1))
    y_hi = int(min(h_img, np.ceil(c0[:, 1].max()) + margin + 1))
    crop: np.ndarray = img[y_lo:y_hi, x_lo:x_hi].astype(np.float32)
    if cfg.smoothing_sigma_px > 0:
        crop = cv2.GaussianBlur(crop, (0, 0), cfg.smoothing_sigma_px, borderType=cv2.BORDER_REFLECT)
    return crop, x_lo, y_lo


def _sample_grids(crop: np.ndarray, q: np.ndarray, n: int) -> np.ndarray:
    """(P, S + 2, S + 2) bilinear samples of ``crop`` at ``q + d`` for the integer offsets
    d = -(n + 1) .. n + 1, indexed [dy, dx]. ``cv2.getRectSubPix`` interpolates with exact
    float weights (``cv2.remap`` would quantise the positions to 1/32 px) and replicates the
    border; one call per corner measured faster than one gather over all corners."""
    side = 2 * n + 3
    out = np.empty((len(q), side, side), np.float32)
    for i, (x, y) in enumerate(q.tolist()):
        out[i] = cv2.getRectSubPix(crop, (side, side), (x, y))
    return out


def _gauss_newton_terms(crop: np.ndarray, q: np.ndarray, wh: np.ndarray, n: int):
    """The symmetry cost's Gauss-Newton terms for corners at crop positions q (P, 2) with
    weights wh (P, K) over one of each +-d pair: normal matrix J^T W J (P, 2, 2), gradient
    J^T W r (P, 2), weighted squared residuals r^T W r (P,) and the sandwich middle term
    J^T W^2 J (P, 2, 2)."""
    P, K = wh.shape
    G = _sample_grids(crop, q, n)  # (P, S + 2, S + 2)
    v = G[:, 1:-1, 1:-1].reshape(P, -1)  # I(c + d) over the S x S grid
    gx = (G[:, 1:-1, 2:] - G[:, 1:-1, :-2]).reshape(P, -1)  # twice the central difference
    gy = (G[:, 2:, 1:-1] - G[:, :-2, 1:-1]).reshape(P, -1)
    # rows jx, jy, r: +d (the first half of the grid in raster order) against its mirror -d
    X = np.empty((P, 3, K), np.float32)
    np.subtract(gx[:, :K], gx[:, :K:-1], out=X[:, 0])
    np.subtract(gy[:, :K], gy[:, :K:-1], out=X[:, 1])
    np.subtract(v[:, :K], v[:, :K:-1], out=X[:, 2])
    Xw = X * wh[:, None, :]
    C = (Xw @ X.transpose(0, 2, 1)).astype(np.float64)  # (P, 3, 3): all weighted products
    C2 = ((Xw[:, :2] * wh[:, None, :]) @ X[:, :2].transpose(0, 2, 1)).astype(np.float64)
    H = 0.25 * C[:, :2, :2]  # the 0.5 of the central differences, squared
    eye = np.eye(2)
    H += 1e-9 * np.trace(H, axis1=1, axis2=2)[:, None, None] * eye + 1e-12 * eye
    return H, 0.5 * C[:, :2, 2], C[:, 2, 2], 0.25 * C2


def _refine_group(smoothed, c0: np.ndarray, A: np.ndarray, sv: np.ndarray,
                  cfg: SymmetryRefineConfig):
    """Gauss-Newton for corners (P, 2) with Jacobians A (P, 2, 2) (singular values sv (P, 2));
    returns (uv, sigma, ok).

    Every sample of a corner shares one sub-pixel phase, so the image at ``c + d`` over the
    whole grid of integer offsets ``d`` is one bilinear patch; ``c - d`` is the same grid
    reversed, and the image gradient is the grid's own central difference. Only half of the
    grid is used (the residual is odd in ``d``). The covariance comes from each corner's last
    evaluation, one step (under ``tolerance_px`` once converged) before its final position:
    that saves the extra evaluation at the end, a fifth of the work.
    """
    crop, x_lo, y_lo = smoothed
    P = len(c0)
    out = c0.copy()
    sigma = np.full(P, np.inf)
    ok = np.zeros(P, dtype=bool)
    n, w = _window_weights(A, sv, cfg)
    hc, wc = crop.shape[:2]
    q0 = c0 - np.array([x_lo, y_lo], dtype=np.float64)  # crop coordinates
    base = np.rint(q0).astype(np.int64)
    # near the image border the window shrinks to the offsets whose samples (and mirrors) stay
    # inside, wherever the corner moves within max_shift_px
    margin = int(np.ceil(cfg.max_shift_px)) + 2
    reach_x = np.minimum(base[:, 0], wc - 1 - base[:, 0]) - margin
    reach_y = np.minimum(base[:, 1], hc - 1 - base[:, 1]) - margin
    dx, dy = _half_grid(n)
    w[(np.abs(dx) > reach_x[:, None]) | (np.abs(dy) > reach_y[:, None])] = 0.0
    wh = w
    inside = np.sum(wh > 0, axis=1) >= 8  # enough of a window left
    q = q0.copy()
    alive = inside.copy()
    active = alive.copy()  # still moving
    H = np.tile(np.eye(2), (P, 1, 1))
    M = np.tile(np.eye(2), (P, 1, 1))
    wr2 = np.zeros(P)
    for _ in range(cfg.iterations):
        idx = np.flatnonzero(active)
        if len(idx) == 0:
            break
        H_a, g_a, wr2[idx], M[idx] = _gauss_newton_terms(crop, q[idx], wh[idx], n)
        H[idx] = H_a
        step = -np.linalg.solve(H_a, g_a[..., None])[..., 0]
        q[idx] += np.clip(step, -1.0, 1.0)
        alive &= np.hypot(*(q - q0).T) <= cfg.max_shift_px
        moving = np.zeros(P, dtype=bool)
        moving[idx] = np.hypot(step[:, 0], step[:, 1]) >= cfg.tolerance_px
        active &= alive & moving
    c = q + np.array([x_lo, y_lo])
    # covariance of the weighted least-squares estimate (sandwich form)
    wsum = np.maximum(wh.sum(axis=1, dtype=np.float64), 1e-12)
    n_s = np.maximum(np.sum(wh > 0, axis=1), 3)
    var_res = wr2 / wsum * n_s / (n_s - 2)
    Hinv = np.linalg.inv(H)
    cov = Hinv @ M @ Hinv * var_res[:, None, None]
    # each residual pairs two samples: a coordinate's variance is half the pair variance. The
    # pre-smoothing correlates the noise of neighbouring samples (autocorrelation sigma
    # sqrt(2) s), leaving about n / (8 pi s^2) independent ones: scale by that square root.
    corr = max(1.0, np.sqrt(8.0 * np.pi) * cfg.smoothing_sigma_px)
    s = corr * np.sqrt(np.maximum(0.5 * (cov[:, 0, 0] + cov[:, 1, 1]) / 2.0, 1e-12))
    good = alive & np.all(np.isfinite(c), axis=1) & np.isfinite(s)
    out[good] = c[good]
    sigma[good] = s[good]
    ok[good] = True
    return out, sigma, ok
