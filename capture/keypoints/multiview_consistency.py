"""Steps 2-4 of :mod:`capture.keypoints.filtering` on a chunk of frames: robust triangulation,
left/right swaps (:mod:`capture.keypoints.limb_swaps`), each camera's constant offset, the test
that makes contradicted detections missing, and the fills by reprojection. Dimensions: F
frames, C cameras, M landmarks."""

from __future__ import annotations

import numpy as np

from capture.keypoints.filter_config import FilterConfig, FilterReport
from capture.keypoints.limb_swaps import fix_swaps_multiview, temporal_swaps
from capture.keypoints.robust_triangulation import (
    image_scale,
    loo_residuals,
    project_all,
    solve_terms,
    triangulate_robust,
    view_terms,
)
from rig.camera import Camera
from rig.formats.keypoints import SOURCE_DETECTED, SOURCE_MISSING, SOURCE_REPROJECTED


def _camera_offsets(uv, ok, w0, cams, s, cfg: FilterConfig, terms, X, w, X_loo):
    """Each camera's constant pixel offset (C, 2), found greedily, and the robust triangulation
    (terms, X, w, X_loo) of the detections without it.

    An offset is only defined up to what a common motion of the points explains (with few
    cameras a miscalibrated camera's error also shows in the views opposite it), so per round
    the (at most 3) cameras with the largest median residual vectors each try taking it as their
    offset, and the one that lowers the median residual over all views most keeps it; the rounds
    stop when none lowers it.
    """
    C = len(cams)
    offset = np.zeros((C, 2))

    def cost(res):
        r = np.linalg.norm(res, axis=-1)
        use = ok & np.isfinite(r)
        return float(np.median(r[use])) if use.any() else 0.0

    res = loo_residuals(uv, offset, X_loo, cams)
    best_cost = cost(res)
    for _ in range(cfg.camera_offset_rounds):
        med = np.zeros((C, 2))
        for c in range(C):
            use = ok[:, c] & np.all(np.isfinite(res[:, c]), axis=-1)
            if use.sum() >= 10:
                med[c] = np.median(res[:, c][use], axis=0)
        size = np.linalg.norm(med, axis=1)
        trial = None
        for c in np.argsort(-size)[:3]:
            if size[c] < cfg.camera_offset_min_px:
                break
            off = offset.copy()
            off[c] += med[c]
            uv_c = uv - off[None, :, None]
            t = view_terms(uv_c, ok, cams)
            tri = triangulate_robust(t, w0, uv_c, cams, s, cfg.irls_iterations)
            r = loo_residuals(uv, off, tri[2], cams)
            e = cost(r)
            if e < best_cost and (trial is None or e < trial[0]):
                trial = (e, off, t, tri, r)
        if trial is None:
            break
        best_cost, offset, terms, (X, w, X_loo), res = trial
    return offset, terms, X, w, X_loo


def multiview_chunk(uv, conf, cams: list[Camera], cfg: FilterConfig, report: FilterReport,
                    names) -> np.ndarray:
    """Steps 2-4 on a chunk of frames: uv (F, C, M, 2) and conf (F, C, M) are modified in
    place; returns the source flags (F, C, M) uint8."""
    C = len(cams)
    scale = np.array([image_scale(c) for c in cams])
    s = cfg.consistency_scale_frac * scale
    source = np.where(conf >= cfg.threshold, SOURCE_DETECTED, SOURCE_MISSING).astype(np.uint8)
    ok = conf >= cfg.threshold
    terms = view_terms(uv, ok, cams)
    w0 = np.where(ok, conf, 0.0)
    X, w, X_loo = triangulate_robust(terms, w0, uv, cams, s, cfg.irls_iterations)
    if cfg.fix_swaps:
        fix_swaps_multiview(uv, conf, ok, terms, w0, source, X, w, X_loo, cams, cfg, report,
                            names, scale)
    offset = np.zeros((C, 2))
    if cfg.downweight and cfg.mismatch == "residual" and cfg.camera_offset_rounds > 0:
        offset, terms, X, w, X_loo = _camera_offsets(uv, ok, w0, cams, s, cfg, terms, X, w,
                                                     X_loo)
        if not report.camera_offsets_px:
            report.camera_offsets_px = {n: [round(float(v), 2) for v in offset[c]]
                                        for c, n in enumerate(names)}
    if cfg.fix_swaps and cfg.swap_temporal and len(uv) > 1:
        # after the offsets: a camera 20 px off would otherwise make near sides look swapped
        temporal_swaps(uv, conf, ok, terms, w0, source, X, w, X_loo, cams, cfg, report,
                       names, scale, offset)
    if cfg.downweight:
        dropped = _contradicted(uv, conf, ok, X_loo, offset, cams, cfg, report, scale)
        report.downweighted_to_missing += int(dropped.sum())
        for c, n in enumerate(names):
            report.downweighted_per_camera[n] = (report.downweighted_per_camera.get(n, 0)
                                                 + int(dropped[:, c].sum()))
        ok = ok & ~dropped
        source[dropped] = SOURCE_MISSING
    if cfg.fill_gaps:
        fill, p = _reprojection_fills(conf, ok, terms, offset, cams, cfg)
        uv[fill] = p[fill]
        conf[fill] = cfg.fill_confidence
        source[fill] = SOURCE_REPROJECTED
        report.reprojected += int(fill.sum())
        ok = ok | fill
    uv[~ok] = np.nan
    conf[~ok] = 0.0
    return source


def _detector_noise(r: np.ndarray, judged: np.ndarray) -> np.ndarray:
    """(M,) the detector's noise per landmark (standard deviation per coordinate) from the
    residual lengths r (F, C, M) where ``judged``; NaN where it cannot be told."""
    M = r.shape[-1]
    # |r| of 2D Gaussian noise (sigma per coordinate) is Rayleigh: median 1.1774 sigma
    sigma = np.array([np.median(r[..., m][judged[..., m]]) / np.sqrt(2 * np.log(2))
                      if judged[..., m].sum() >= 10 else np.nan for m in range(M)])
    # landmarks with too few samples (a single frame, few cameras) take the pooled one
    pooled = (np.median(r[judged]) / np.sqrt(2 * np.log(2)) if judged.sum() >= 10
              else np.nan)
    return np.where(np.isfinite(sigma), sigma, pooled)


def _contradicted(uv, conf, ok, X_loo, offset, cams: list[Camera], cfg: FilterConfig,
                  report: FilterReport, scale: np.ndarray) -> np.ndarray:
    """Step 3: (F, C, M) bool, the confident detections the other views contradict
    (``cfg.mismatch``, module docstring of :mod:`capture.keypoints.filtering`). The rule
    ``'cauchy'`` multiplies the confidences ``conf`` by its factor, in place."""
    p_loo = project_all(X_loo, cams)
    r = np.linalg.norm(uv - offset[None, :, None] - p_loo, axis=-1)
    if cfg.mismatch == "residual":
        judged = ok & np.isfinite(r)
        sigma = _detector_noise(r, judged)
        if not np.isfinite(sigma).any():
            return np.zeros_like(ok)
        sigma = np.where(np.isfinite(sigma), sigma, np.nanmedian(sigma))
        bound = np.maximum(cfg.residual_sigmas * sigma[None, None, :],
                           cfg.residual_floor_frac * scale[None, :, None])
        if not report.noise_px:
            report.noise_px = [round(float(v), 3) for v in sigma]
        return judged & (r > bound)
    s = cfg.consistency_scale_frac * scale
    factor = np.where(np.isfinite(r), 1.0 / (1.0 + (r / s[None, :, None]) ** 2), 1.0)
    new_conf = np.where(ok, conf * factor, conf)
    conf[:] = new_conf
    return ok & (new_conf < cfg.threshold)


def _reprojection_fills(conf, ok, terms, offset, cams: list[Camera], cfg: FilterConfig
                        ) -> tuple[np.ndarray, np.ndarray]:
    """Step 4: where to fill (F, C, M) bool, the missing detections whose landmark at least
    ``fill_min_views`` confident views triangulate and whose projection lies in the image, and
    the pixels to fill them with (F, C, M, 2): that projection plus the camera's offset."""
    views = ok.sum(axis=1)
    X = solve_terms(terms, np.where(ok, conf, 0.0), views)
    X[views < cfg.fill_min_views] = np.nan
    # a camera's constant offset is its calibration's: the detector would see it there too
    p = project_all(X, cams) + offset[None, :, None]
    W = np.array([c.width for c in cams])[None, :, None]
    H = np.array([c.height for c in cams])[None, :, None]
    inside = (np.all(np.isfinite(p), axis=-1) & (p[..., 0] >= -0.5) & (p[..., 1] >= -0.5)
              & (p[..., 0] <= W - 0.5) & (p[..., 1] <= H - 0.5))
    return ~ok & inside, p
