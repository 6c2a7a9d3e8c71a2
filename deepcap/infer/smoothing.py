"""Temporal smoothing of a result (paper Sec. 5: "we temporally smooth the output mesh vertices
with a Gaussian kernel of size 5 frames")."""

from __future__ import annotations

import numpy as np

KERNEL_FRAMES = 5
"""Kernel size of the paper."""
SIGMA_FRAMES = 1.0
"""Gaussian sigma in frames (the paper gives the size only; 1 frame puts 2 sigma at the edge)."""


def gaussian_kernel(size: int = KERNEL_FRAMES, sigma: float = SIGMA_FRAMES) -> np.ndarray:
    """(size,) normalised weights, size odd."""
    if size < 1 or size % 2 == 0:
        raise ValueError(f"kernel size must be odd and positive, got {size}")
    x = np.arange(size) - size // 2
    w = np.exp(-0.5 * (x / sigma) ** 2)
    return w / w.sum()


def smooth_sequence(values: np.ndarray, frames: np.ndarray, size: int = KERNEL_FRAMES,
                    sigma: float = SIGMA_FRAMES) -> np.ndarray:
    """Gaussian smoothing along axis 0 of ``values`` (F, ...), within runs of consecutive
    ``frames`` (a gap, e.g. a skipped frame, starts a new run); at a run's ends the kernel is
    renormalised over the frames it has."""
    v = np.asarray(values, np.float64)
    out = v.copy()
    w = gaussian_kernel(size, sigma)
    half = size // 2
    breaks = np.flatnonzero(np.diff(frames) != 1) + 1
    for run in np.split(np.arange(len(frames)), breaks):
        n = len(run)
        for k in range(n):
            lo, hi = max(0, k - half), min(n, k + half + 1)
            wk = w[lo - k + half:hi - k + half]
            out[run[k]] = np.tensordot(wk / wk.sum(), v[run[lo:hi]], axes=1)
    return out.astype(values.dtype)
