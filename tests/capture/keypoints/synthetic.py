"""Synthetic 2D tracks with known truth: a 21-landmark stick figure turning and swinging its limbs
in the middle of the simulated 14-camera ring, projected through the true cameras."""

from __future__ import annotations

import numpy as np

from rig.drivers.simulated.studio_rig import StudioRigConfig, make_studio_rig
from rig.formats.keypoints import Keypoints
from rig.geometry.projection import project
from rig.rig import Rig

# the figure's own frame: x = its left, y = forward, z up; metres
REST = np.array([
    [0.0, 0.10, 1.62], [0.0, 0.0, 1.45],                        # Nose, Neck
    [-0.20, 0.0, 1.42], [-0.25, 0.0, 1.15], [-0.28, 0.05, 0.90],  # R shoulder, elbow, wrist
    [0.20, 0.0, 1.42], [0.25, 0.0, 1.15], [0.28, 0.05, 0.90],     # L shoulder, elbow, wrist
    [0.0, 0.0, 0.95],                                           # MidHip
    [-0.10, 0.0, 0.95], [-0.11, 0.02, 0.52], [-0.12, 0.0, 0.08],  # R hip, knee, ankle
    [0.10, 0.0, 0.95], [0.11, 0.02, 0.52], [0.12, 0.0, 0.08],     # L hip, knee, ankle
    [-0.035, 0.08, 1.67], [0.035, 0.08, 1.67],                  # REye, LEye
    [-0.075, 0.0, 1.64], [0.075, 0.0, 1.64],                    # REar, LEar
    [0.13, 0.18, 0.02], [-0.13, 0.18, 0.02],                    # LBigToe, RBigToe
])
SWING = {3: 0.6, 4: 1.0, 6: -0.6, 7: -1.0, 10: -0.5, 11: -0.8, 13: 0.5, 14: 0.8,
         19: 0.8, 20: -0.8}
"""Landmark -> forward swing amplitude scale (arms against legs, left against right)."""


def figure_world(n_frames: int, fps: float = 50.0) -> np.ndarray:
    """(F, 21, 3) world landmarks: a full turn every 4 s, limbs swinging at 1 Hz (0.25 m), the
    body on a 0.3 m circle around the capture volume's centre."""
    t = np.arange(n_frames) / fps
    heading = 2 * np.pi * t / 4.0
    swing = 0.25 * np.sin(2 * np.pi * t)
    local = np.repeat(REST[None], n_frames, axis=0)
    for m, a in SWING.items():
        local[:, m, 1] += a * swing
    c, s = np.cos(heading), np.sin(heading)
    R = np.zeros((n_frames, 3, 3))
    R[:, 0, 0], R[:, 0, 1], R[:, 1, 0], R[:, 1, 1], R[:, 2, 2] = c, -s, s, c, 1.0
    centre = np.stack([0.3 * np.cos(0.5 * heading), 0.3 * np.sin(0.5 * heading),
                       np.zeros(n_frames)], axis=1)
    return np.einsum("fij,fmj->fmi", R, local) + centre[:, None]


def synthetic_tracks(n_frames: int = 100, fps: float = 50.0, n_cameras: int = 14
                     ) -> tuple[Rig, np.ndarray, np.ndarray]:
    """The rig, the world landmarks (F, M, 3) and their true projections (F, C, M, 2)."""
    rig = make_studio_rig(StudioRigConfig(n_cameras=n_cameras, frame_rate_hz=fps),
                          rng=np.random.default_rng(7))
    X = figure_world(n_frames, fps)
    uv = np.stack([project(X.reshape(-1, 3), cam).reshape(n_frames, -1, 2) for cam in rig],
                  axis=1)
    return rig, X, uv


def as_keypoints(rig: Rig, uv: np.ndarray, confidence: np.ndarray | None = None,
                 frames: np.ndarray | None = None) -> Keypoints:
    F = uv.shape[0]
    conf = np.ones(uv.shape[:3]) if confidence is None else confidence
    return Keypoints(rig.names, np.arange(F) if frames is None else frames, uv, conf, "test")


def mirror_views(uv: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """``uv`` with the left/right labels of whole views (F, C) ``mask`` swapped."""
    from capture.keypoints.truth import mirror_permutation

    out = uv.copy()
    perm = mirror_permutation()
    f, c = np.nonzero(mask)
    out[f, c] = uv[f, c][:, perm]
    return out
