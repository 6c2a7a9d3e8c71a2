"""Scoring a calibration on the subject's keypoints (:mod:`calibrate.subject_refine`'s module
doc, "Held out"): per camera, the reprojection error of points triangulated from all views and
the leave-one-out error (the point from the other views, projected into the camera).

Shapes: C cameras, F frames, M landmarks, P points.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rig.geometry.projection import project
from rig.geometry.triangulation import triangulate
from rig.rig import Rig

#: Gauss-Newton steps after the DLT when scoring: the reprojection error of the DLT's point
#: mixes in its algebraic weighting (rig.geometry.triangulation); 2 steps reach the
#: maximum-likelihood point to well under 0.01 px at keypoint noise
SCORE_REFINE_ITERATIONS = 2


@dataclass
class ReprojectionScore:
    """Per camera and overall: ``rms_px`` and ``median_px`` of the reprojection error with
    points triangulated from all views, ``loo_median_px`` of the leave-one-out error."""

    per_camera: dict[str, dict[str, float]]
    rms_px: float
    median_px: float
    loo_median_px: float
    observations: int


def _views(uv: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F, C, M, 2) / (F, C, M) -> (C, F M, 2) / (C, F M)."""
    C = uv.shape[1]
    return np.moveaxis(uv, 1, 0).reshape(C, -1, 2), np.moveaxis(w, 1, 0).reshape(C, -1)


def _loo_errors(rig: Rig, uvv: np.ndarray, ww: np.ndarray, c: int) -> np.ndarray:
    """Leave-one-out errors (n,) of camera c: its keypoints against the projection of the
    point triangulated from the other cameras (2 or more), px; views (C, P, 2) / (C, P)."""
    others = ww.copy()
    others[c] = 0.0
    ok = (ww[c] > 0) & ((others > 0).sum(axis=0) >= 2)
    X = triangulate(uvv[:, ok], rig.cameras, others[:, ok],
                    refine_iterations=SCORE_REFINE_ITERATIONS)
    e = np.linalg.norm(project(X, rig[c]) - uvv[c, ok], axis=-1)
    return e[np.isfinite(e)]


def loo_median(rig: Rig, uv: np.ndarray, w: np.ndarray, c: int) -> float:
    """Median leave-one-out error of camera c (NaN with none), px, of keypoints (F, C, M, 2) /
    weights (F, C, M)."""
    e = _loo_errors(rig, *_views(uv, w), c)
    return float(np.median(e)) if e.size else float("nan")


def reprojection_score(rig: Rig, uv: np.ndarray, w: np.ndarray) -> ReprojectionScore:
    """Reprojection errors of keypoints (F, C, M, 2) / weights (F, C, M) (cameras in rig
    order) with points triangulated through ``rig`` (module doc, "Held out")."""
    uvv, ww = _views(uv, w)  # (C, F M, 2), (C, F M)
    X = triangulate(uvv, rig.cameras, ww, refine_iterations=SCORE_REFINE_ITERATIONS)
    per, all_e, all_loo = {}, [], []
    for c, cam in enumerate(rig.cameras):
        seen = ww[c] > 0
        e = np.linalg.norm(project(X[seen], cam) - uvv[c, seen], axis=-1)
        e, eo = e[np.isfinite(e)], _loo_errors(rig, uvv, ww, c)
        per[cam.name] = {"observations": int(e.size),
                         "rms_px": float(np.sqrt(np.mean(e**2))) if e.size else float("nan"),
                         "median_px": float(np.median(e)) if e.size else float("nan"),
                         "loo_median_px": float(np.median(eo)) if eo.size else float("nan")}
        all_e.append(e)
        all_loo.append(eo)
    e, eo = np.concatenate(all_e), np.concatenate(all_loo)
    nan = float("nan")
    return ReprojectionScore(per, float(np.sqrt(np.mean(e**2))) if e.size else nan,
                             float(np.median(e)) if e.size else nan,
                             float(np.median(eo)) if eo.size else nan, int(e.size))

