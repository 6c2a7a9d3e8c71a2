"""Step 5 of :mod:`capture.keypoints.filtering`, per camera and landmark track on the
trigger-index grid: temporal outliers (a running median), linear interpolation of short gaps,
and a zero-phase filter (Savitzky-Golay, or Butterworth forward-backward) of every run of
consecutive samples; longer gaps split runs."""

from __future__ import annotations

import functools
import warnings

import numpy as np

from capture.keypoints.filter_config import FilterConfig, FilterReport
from rig.errors import ConfigError
from rig.formats.keypoints import (
    CONFIDENCE_THRESHOLD,
    SOURCE_DETECTED,
    SOURCE_INTERPOLATED,
    SOURCE_MISSING,
    Keypoints,
)


def _runs(valid: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of the runs of True in a 1D bool array."""
    v = np.concatenate([[False], valid, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(v))
    return list(zip(edges[::2], edges[1::2]))


def person_size_px(kp: Keypoints, threshold: float = CONFIDENCE_THRESHOLD) -> np.ndarray:
    """(C,) median over frames of the diagonal of the confident landmarks' bounding box."""
    ok = kp.confident(threshold)
    uv = np.where(ok[..., None], kp.uv, np.nan)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        ext = np.nanmax(uv, axis=2) - np.nanmin(uv, axis=2)  # (F, C, 2)
        diag = np.linalg.norm(ext, axis=-1)
        diag[ok.sum(axis=2) < 2] = np.nan
        return np.nanmedian(diag, axis=0)


def _nan_median_last(x: np.ndarray) -> np.ndarray:
    """Median over the last axis ignoring NaN (NaN where all are NaN); vectorised."""
    srt = np.sort(x, axis=-1)  # NaN sort last
    n = np.isfinite(x).sum(axis=-1)
    lo = np.take_along_axis(srt, np.maximum((n - 1) // 2, 0)[..., None], axis=-1)[..., 0]
    hi = np.take_along_axis(srt, np.maximum(n // 2, 0)[..., None], axis=-1)[..., 0]
    return np.where(n > 0, 0.5 * (lo + hi), np.nan)


def _temporal_outliers(x: np.ndarray, valid: np.ndarray, window: int, limit_px: np.ndarray
                       ) -> np.ndarray:
    """(G, T) bool: valid samples of tracks x (G, T, 2) further than ``limit_px`` (T,) from
    the running median (NaN-aware, ``window`` samples centred) of their track."""
    h = window // 2
    G = x.shape[0]
    xs = np.where(valid[..., None], x, np.nan)
    pad = np.full((h,) + x.shape[1:], np.nan)
    win = np.lib.stride_tricks.sliding_window_view(np.concatenate([pad, xs, pad]), window,
                                                   axis=0)[:G]  # (G, T, 2, w)
    med = _nan_median_last(win)
    # a sample needs at least two neighbours to be judged
    support = np.isfinite(win[..., 0, :]).sum(axis=-1) >= 3
    with np.errstate(invalid="ignore"):
        dev = np.linalg.norm(x - med, axis=-1)
        return valid & support & (dev > limit_px[None])


def _interpolate_gaps(x: np.ndarray, conf: np.ndarray, valid: np.ndarray, max_gap: int
                      ) -> np.ndarray:
    """Fill interior gaps of at most ``max_gap`` samples of tracks x (G, T, 2) linearly, in
    place; filled samples get the lower confidence (G, T) of their ends. Returns the filled mask
    (G, T)."""
    G = x.shape[0]
    if max_gap <= 0 or G < 3:
        return np.zeros_like(valid)
    idx = np.arange(G)[:, None]
    prev = np.maximum.accumulate(np.where(valid, idx, -1), axis=0)
    nxt = np.minimum.accumulate(np.where(valid, idx, G)[::-1], axis=0)[::-1]
    fill = ~valid & (prev >= 0) & (nxt < G) & (nxt - prev - 1 <= max_gap)
    p, q = np.clip(prev, 0, G - 1), np.clip(nxt, 0, G - 1)
    t = np.where(fill, (idx - p) / np.maximum(q - p, 1), 0.0)
    cols = np.arange(x.shape[1])[None]
    xp, xq = x[p, cols], x[q, cols]
    x[fill] = (xp + t[..., None] * (xq - xp))[fill]
    conf[fill] = np.minimum(conf[p, cols], conf[q, cols])[fill]
    return fill


@functools.lru_cache(maxsize=64)
def savgol_matrix(window: int, order: int) -> np.ndarray:
    """(window, window) Savitzky-Golay smoothing matrix: row i gives the value at sample i of the
    least-squares polynomial of degree ``order`` through the window's samples."""
    t = np.arange(window, dtype=np.float64) - window // 2
    V = np.vander(t, order + 1, increasing=True)  # (w, p+1)
    return V @ np.linalg.pinv(V)


def savgol(x: np.ndarray, window: int, order: int) -> np.ndarray:
    """Savitzky-Golay filter of x (L, ...) along axis 0 (zero phase); the first and last half
    windows take the polynomial fitted to the first and last window (scipy's ``mode='interp'``).
    Needs L >= window."""
    L, h = len(x), window // 2
    S = savgol_matrix(window, order)
    flat = x.reshape(L, -1)
    y = np.empty_like(flat)
    win = np.lib.stride_tricks.sliding_window_view(flat, window, axis=0)  # (L-w+1, D, w)
    y[h:L - h] = win @ S[h]
    y[:h] = (S @ flat[:window])[:h]
    y[L - h:] = (S @ flat[L - window:])[window - h:]
    return y.reshape(x.shape)


def _smooth_run(x: np.ndarray, cfg: FilterConfig, sos) -> np.ndarray | None:
    """Zero-phase filter of runs x (L, ...) along axis 0; None when too short to filter."""
    L = len(x)
    if cfg.temporal == "savgol":
        w = min(cfg.savgol_window_frames, L if L % 2 else L - 1)
        if w <= cfg.savgol_order:
            return None
        return savgol(x, w, cfg.savgol_order)
    from scipy.signal import sosfiltfilt

    # sosfiltfilt needs padlen < L; very short runs are left as they are
    if L < 4 * cfg.butterworth_order:
        return None
    padlen = min(3 * (2 * len(sos) + 1), L - 1)
    return sosfiltfilt(sos, x, axis=0, padlen=padlen)


def temporal_filter(kp: Keypoints, cfg: FilterConfig, report: FilterReport | None = None
                    ) -> Keypoints:
    """Step 5 on every camera and landmark track of ``kp`` (frames on the trigger-index grid;
    missing trigger indices are gaps)."""
    report = report if report is not None else FilterReport()
    out = kp.copy()
    if out.source is None:
        out.source = np.where(kp.confident(cfg.threshold), SOURCE_DETECTED,
                              SOURCE_MISSING).astype(np.uint8)
    if cfg.temporal not in ("savgol", "butterworth", "none"):
        raise ConfigError(f"temporal filter must be savgol, butterworth or none, got "
                          f"{cfg.temporal!r}")
    if cfg.temporal == "savgol" and (cfg.savgol_window_frames % 2 == 0
                                     or cfg.savgol_window_frames <= cfg.savgol_order):
        raise ConfigError("savgol_window_frames must be odd and larger than savgol_order")
    sos = None
    if cfg.temporal == "butterworth":
        from scipy.signal import butter

        if not cfg.frame_rate_hz:
            raise ConfigError("the Butterworth filter needs the frame rate (frame_rate_hz); "
                              "pass --fps or a calibration with a trigger rate")
        if not 0 < cfg.butterworth_cutoff_hz < cfg.frame_rate_hz / 2:
            raise ConfigError(f"butterworth_cutoff_hz must be in (0, {cfg.frame_rate_hz / 2}) "
                              f"(the Nyquist frequency)")
        sos = butter(cfg.butterworth_order, cfg.butterworth_cutoff_hz, fs=cfg.frame_rate_hz,
                     output="sos")
    if len(kp.frames) == 0:
        return out
    size = person_size_px(kp, cfg.threshold)
    grid = kp.frames - kp.frames[0]
    G = int(grid[-1]) + 1
    F, C, M = kp.confidence.shape
    T = C * M
    # every (camera, landmark) track on the trigger-index grid: (G, T, ...)
    x = np.full((G, T, 2), np.nan)
    conf = np.zeros((G, T))
    src = np.full((G, T), SOURCE_MISSING, dtype=np.uint8)
    ok = out.confident(cfg.threshold).reshape(F, T)
    x[grid] = np.where(ok[..., None], out.uv.reshape(F, T, 2), np.nan)
    conf[grid] = np.where(ok, out.confidence.reshape(F, T), 0.0)
    src[grid] = np.where(ok, out.source.reshape(F, T), SOURCE_MISSING)
    valid = np.zeros((G, T), dtype=bool)
    valid[grid] = ok
    if cfg.temporal_outlier_frac > 0:
        limit = np.repeat(cfg.temporal_outlier_frac * size, M)  # NaN size: never an outlier
        bad = _temporal_outliers(x, valid, cfg.temporal_outlier_window_frames, limit)
        report.temporal_outliers += int(bad.sum())
        valid &= ~bad
        x[bad], conf[bad], src[bad] = np.nan, 0.0, SOURCE_MISSING
    filled = _interpolate_gaps(x, conf, valid, cfg.max_gap_frames)
    src[filled] = SOURCE_INTERPOLATED
    report.interpolated += int(filled[grid].sum())
    valid |= filled
    if cfg.temporal != "none":
        # runs with the same extent (usually whole tracks) are filtered together
        by_extent: dict[tuple[int, int], list[int]] = {}
        for t in range(T):
            for a, b in _runs(valid[:, t]):
                by_extent.setdefault((int(a), int(b)), []).append(t)
        for (a, b), ts in by_extent.items():
            y = _smooth_run(x[a:b, ts], cfg, sos)
            if y is not None:
                x[a:b, ts] = y
                report.smoothed_tracks += len(ts)
    keep = valid[grid]
    out.uv = np.where(keep[..., None], x[grid], np.nan).reshape(F, C, M, 2)
    out.confidence = np.where(keep, conf[grid], 0.0).reshape(F, C, M)
    out.source = np.where(keep, src[grid], SOURCE_MISSING).reshape(F, C, M).astype(np.uint8)
    return out
