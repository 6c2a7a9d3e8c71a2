"""Gauge-free accuracy of an estimated calibration against the truth (simulated captures).

The estimated rig lives in its own world frame. Fixed points of the capture volume are projected
into every true camera (true pixels), triangulated with the estimated calibration, and the
triangulated cloud is aligned rigidly (no scale: the board fixes it) to the true points; the 3D
RMS after alignment is the headline figure. The same rigid alignment maps the estimated cameras
into the true frame for the rotation and centre errors. Triangulation and alignment are the
suite's own (:mod:`rig.geometry.triangulation`, the weighted DLT; :mod:`rig.geometry.alignment`).
"""

from __future__ import annotations

from dataclasses import asdict, dataclass

import numpy as np

from rig.geometry.alignment import align_points
from rig.geometry.projection import project
from rig.geometry.triangulation import triangulate
from rig.rig import Rig


@dataclass
class CalibrationAccuracy:
    triangulation_rms_mm: float
    """3D RMS of triangulated volume points after rigid alignment."""
    center_error_max_mm: float
    center_error_rms_mm: float
    rotation_error_max_deg: float
    focal_error_max_pct: float
    principal_point_error_max_px: float
    n_points: int

    def as_dict(self) -> dict:
        return asdict(self)


def volume_points(n: int = 2000, radius_m: float = 1.2, z_range_m: tuple[float, float] = (0.1, 2.0),
                  seed: int = 12345) -> np.ndarray:
    """(n, 3) fixed points filling the capture volume (a cylinder about the z axis)."""
    rng = np.random.default_rng(seed)
    r = radius_m * np.sqrt(rng.uniform(0, 1, n))
    a = rng.uniform(0, 2 * np.pi, n)
    return np.stack([r * np.cos(a), r * np.sin(a), rng.uniform(*z_range_m, n)], axis=1)


def compare_to_truth(estimated: Rig, truth: Rig, points_world: np.ndarray | None = None) -> CalibrationAccuracy:
    """Score ``estimated`` against ``truth`` (cameras matched by name)."""
    est = [estimated[c.name] for c in truth.cameras]
    X = volume_points() if points_world is None else points_world
    uv = np.stack([project(X, c) for c in truth.cameras])  # (C, P, 2)
    for c, cam in enumerate(truth.cameras):
        bad = ~((uv[c] >= 0) & (uv[c] <= np.array(cam.image_size) - 1)).all(axis=1)
        uv[c][bad] = np.nan
    X_est = triangulate(uv, est)
    ok = np.all(np.isfinite(X_est), axis=1)
    R, t, _ = align_points(X_est[ok], X[ok])
    err = np.linalg.norm(X_est[ok] @ R.T + t - X[ok], axis=1)
    centres_est = np.stack([c.center_world for c in est]) @ R.T + t
    centres_true = truth.centers_world()
    dc = np.linalg.norm(centres_est - centres_true, axis=1)
    rot_err = []
    for e, g in zip(est, truth.cameras):
        R_cam_true_est = e.R_cam_world @ R.T  # camera <- true world
        dR = R_cam_true_est @ g.R_cam_world.T
        rot_err.append(np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1))))
    f_err = [max(abs(e.fx / g.fx - 1), abs(e.fy / g.fy - 1)) * 100 for e, g in zip(est, truth.cameras)]
    pp_err = [np.hypot(e.cx - g.cx, e.cy - g.cy) for e, g in zip(est, truth.cameras)]
    return CalibrationAccuracy(
        triangulation_rms_mm=float(np.sqrt(np.mean(err**2)) * 1000),
        center_error_max_mm=float(dc.max() * 1000), center_error_rms_mm=float(np.sqrt(np.mean(dc**2)) * 1000),
        rotation_error_max_deg=float(max(rot_err)), focal_error_max_pct=float(max(f_err)),
        principal_point_error_max_px=float(max(pp_err)), n_points=int(ok.sum()))
