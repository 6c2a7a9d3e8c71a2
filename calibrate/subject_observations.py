"""The subject's keypoints as the observations of :mod:`calibrate.subject_refine`'s bundle
adjustment: which keypoints are used (confident, detected, inside the image, of a (frame,
landmark) seen by 2 or more cameras), flattened into observations of (frame, landmark) points,
the points' first positions, and the observations kept after outliers are dropped.

Shapes: C cameras, F frames, M landmarks, N points (frame, landmark), O observations.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rig.formats.keypoints import SOURCE_DETECTED, Keypoints
from rig.geometry.projection import project
from rig.geometry.triangulation import triangulate
from rig.rig import Rig


@dataclass
class Observations:
    """O observations of N points: camera (O,), point (O,), uv (O, 2), weight (O,)."""

    cam: np.ndarray
    point: np.ndarray
    uv: np.ndarray
    w: np.ndarray
    n_points: int
    point_frame: np.ndarray
    """(N,) row of the keypoints' frame of each point."""
    point_landmark: np.ndarray
    """(N,) landmark of each point."""


def select_keypoints(kp: Keypoints, rig: Rig, frame_rows: np.ndarray, min_confidence: float,
                     detected_only: bool) -> tuple[np.ndarray, np.ndarray]:
    """(F', C, M, 2) pixels and (F', C, M) weights of the usable keypoints of ``frame_rows``
    (cameras in rig order; NaN / 0 where unused): of at least ``min_confidence``, the
    detector's own (with ``detected_only``), inside the image, and of a (frame, landmark) seen
    by 2 or more cameras."""
    F, M = len(frame_rows), kp.uv.shape[2]
    uv = np.full((F, len(rig), M, 2), np.nan)
    w = np.zeros((F, len(rig), M))
    for c, cam in enumerate(rig.cameras):
        if cam.name not in kp.cameras:
            continue
        k = kp.cameras.index(cam.name)
        u = kp.uv[frame_rows, k]
        ok = kp.confident(min_confidence)[frame_rows, k]
        if detected_only and kp.source is not None:
            ok &= kp.source[frame_rows, k] == SOURCE_DETECTED
        W, H = cam.image_size
        with np.errstate(invalid="ignore"):
            ok &= (u[..., 0] >= -0.5) & (u[..., 0] <= W - 0.5) & (u[..., 1] >= -0.5) & (
                u[..., 1] <= H - 0.5)
        uv[:, c][ok] = u[ok]
        w[:, c][ok] = kp.confidence[frame_rows, k][ok]
    seen = (w > 0).sum(axis=1) >= 2  # (F', M)
    w = np.where(seen[:, None], w, 0.0)
    uv = np.where((w > 0)[..., None], uv, np.nan)
    return uv, w


def observations_of(uv: np.ndarray, w: np.ndarray) -> Observations:
    """Flatten (F, C, M, 2) pixels / (F, C, M) weights into observations of (frame, landmark)
    points (those with 2+ views)."""
    F, C, M = w.shape
    used = (w > 0).sum(axis=1) >= 2  # (F, M)
    pid = np.full((F, M), -1, dtype=np.int64)
    pid[used] = np.arange(int(used.sum()))
    f, c, m = np.nonzero((w > 0) & used[:, None, :])
    pf, pm = np.nonzero(used)
    return Observations(c.astype(np.int64), pid[f, m], uv[f, c, m], w[f, c, m],
                         int(used.sum()), pf, pm)


def observation_views(obs: Observations, n_cameras: int) -> tuple[np.ndarray, np.ndarray]:
    """Observations -> (C, N, 2) pixels (NaN where unseen) and (C, N) weights."""
    uv = np.full((n_cameras, obs.n_points, 2), np.nan)
    w = np.zeros((n_cameras, obs.n_points))
    uv[obs.cam, obs.point] = obs.uv
    w[obs.cam, obs.point] = obs.w
    return uv, w

def initial_points(rig: Rig, obs: Observations) -> np.ndarray:
    """(N, 3) points triangulated from the observations through ``rig``: the solve's start."""
    uv, w = observation_views(obs, len(rig))
    return triangulate(uv, rig.cameras, w, refine_iterations=5)


def compact_observations(obs: Observations, X: np.ndarray, keep: np.ndarray
             ) -> tuple[Observations, np.ndarray]:
    """The observations ``keep`` (O,) of points with a finite position and 2+ kept views,
    points renumbered; and those points (N', 3)."""
    keep = keep & np.all(np.isfinite(X[obs.point]), axis=1)
    views = np.bincount(obs.point[keep], minlength=obs.n_points)
    keep &= views[obs.point] >= 2
    used = np.zeros(obs.n_points, dtype=bool)
    used[obs.point[keep]] = True
    new_id = np.cumsum(used) - 1
    return (Observations(obs.cam[keep], new_id[obs.point[keep]], obs.uv[keep], obs.w[keep],
                          int(used.sum()), obs.point_frame[used], obs.point_landmark[used]),
            X[used])


def residuals_px(rig: Rig, obs: Observations, X: np.ndarray) -> np.ndarray:
    """(O, 2) projected - observed pixels."""
    r = np.full((len(obs.cam), 2), np.nan)
    for c, cam in enumerate(rig.cameras):
        sel = obs.cam == c
        r[sel] = project(X[obs.point[sel]], cam) - obs.uv[sel]
    return r[np.all(np.isfinite(r), axis=1)]

