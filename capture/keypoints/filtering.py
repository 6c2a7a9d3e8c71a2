"""Cleaning 2D keypoints: confidence threshold, multi-view consistency (left/right swap fixing,
down-weighting contradicted detections, filling gaps by reprojection) and zero-phase temporal
filtering of each camera's tracks across gaps.

Order of the steps (docs/keypoints.md):

1. detections below ``threshold`` (0.4, paper Eq. 2) count as missing;
2. with a calibration, per frame: robust triangulation (the weighted DLT of
   :mod:`rig.geometry.triangulation`, iteratively reweighted by Cauchy weights of the pixel
   residuals); for each camera and limb group (arms, legs, face) the left/right swap is kept
   when the swapped labels agree with the point triangulated from the *other* views clearly
   better than the given ones (a ratio and a pixel margin); repeated until nothing changes;
3. each camera's constant offset (the median vector from the other views' points to its
   detections; a miscalibrated camera) is found greedily and reported, then a detection is
   missing when its distance r to the projection of the point triangulated from the other views,
   less that offset, exceeds ``residual_sigmas`` times the detector's noise (estimated per
   landmark from the same residuals); confidences are kept (``mismatch='residual'``). The older
   rule (``mismatch='cauchy'``) multiplies each confidence by ``1 / (1 + (r / s)^2)``, s =
   ``consistency_scale_frac`` of the image size, and drops what falls below the threshold;
4. missing detections whose landmark is triangulated from at least ``fill_min_views`` confident
   views are filled with its projection plus the camera's offset (``SOURCE_REPROJECTED``,
   confidence ``fill_confidence``);
5. per camera and landmark: gaps up to ``max_gap_frames`` are interpolated linearly
   (``SOURCE_INTERPOLATED``), then every run of consecutive samples is filtered with a zero-phase
   filter (Savitzky-Golay, or Butterworth forward-backward); longer gaps split runs.

Units: pixels of the images the detections came from; the calibration's cameras must describe
those images.

This module runs the pipeline (:func:`filter_keypoints`); the steps live beside it:
:mod:`~capture.keypoints.filter_config` (the settings and the report),
:mod:`~capture.keypoints.robust_triangulation` (step 2's triangulation),
:mod:`~capture.keypoints.limb_swaps` (step 2's swaps),
:mod:`~capture.keypoints.multiview_consistency` (steps 2-4 on a chunk of frames) and
:mod:`~capture.keypoints.track_smoothing` (step 5).
"""

from __future__ import annotations

from dataclasses import asdict

import numpy as np

from capture.keypoints.filter_config import FilterConfig, FilterReport
from capture.keypoints.limb_swaps import SWAP_HYPOTHESES
from capture.keypoints.multiview_consistency import multiview_chunk
from capture.keypoints.track_smoothing import (
    person_size_px,
    savgol,
    savgol_matrix,
    temporal_filter,
)
from rig.camera import Camera
from rig.errors import ConfigError
from rig.formats.keypoints import SOURCE_DETECTED, SOURCE_MISSING, Keypoints
from rig.rig import Rig

__all__ = ["SWAP_HYPOTHESES", "FilterConfig", "FilterReport", "filter_keypoints", "match_rig",
           "person_size_px", "savgol", "savgol_matrix", "temporal_filter"]


def match_rig(kp: Keypoints, rig: Rig) -> list[Camera]:
    """The rig's cameras in the keypoints' camera order (each keypoint camera must be in it)."""
    missing = [c for c in kp.cameras if c not in rig.names]
    if missing:
        raise ConfigError(f"camera(s) {', '.join(missing)} of the keypoints are not in the "
                          f"calibration (cameras: {', '.join(rig.names)})")
    return [rig[c] for c in kp.cameras]


def filter_keypoints(kp: Keypoints, rig: Rig | None = None,
                     config: FilterConfig | None = None) -> tuple[Keypoints, FilterReport]:
    """The whole cleaning pipeline (module docstring); multi-view steps need ``rig``.

    Returns:
        filtered keypoints (with ``source`` flags; ``info['filter']`` holds the settings and the
        report) and the :class:`FilterReport`.
    """
    cfg = config or FilterConfig()
    report = FilterReport()
    out = kp.copy()
    below = (out.confidence < cfg.threshold) & np.all(np.isfinite(out.uv), axis=-1) \
        & (out.confidence > 0)
    report.below_threshold = int(below.sum())
    ok = out.confident(cfg.threshold)
    out.uv[~ok] = np.nan
    out.confidence[~ok] = 0.0
    source = np.where(ok, SOURCE_DETECTED, SOURCE_MISSING).astype(np.uint8)
    if cfg.multiview and rig is not None and len(kp.cameras) >= 2:
        cams = match_rig(kp, rig)
        for a in range(0, len(out.frames), cfg.chunk_frames):
            sl = slice(a, a + cfg.chunk_frames)
            uv, conf = out.uv[sl].copy(), out.confidence[sl].copy()
            source[sl] = multiview_chunk(uv, conf, cams, cfg, report, kp.cameras)
            out.uv[sl], out.confidence[sl] = uv, conf
    out.source = source
    out = temporal_filter(out, cfg, report)
    out.info = dict(kp.info)
    out.info["filter"] = {"config": asdict(cfg), "report": report.to_dict(),
                          "multiview": bool(cfg.multiview and rig is not None)}
    return out, report
