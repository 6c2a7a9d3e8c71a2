"""Multi-view evidence of known poses for the tracker tests, made with the suite's numpy
reference code (rig.skeleton, rig.sim.subject's skinning, rig.geometry.projection, OpenCV's
rasteriser and distance transform), independent of deepcap."""

from __future__ import annotations

import cv2
import numpy as np
import torch

from deepcap.track.mvbl import FrameObservation
from rig.geometry.projection import project
from rig.rig import Rig
from rig.sim.subject.subject import SimSubject


def dt_crop(mask_fn, box: tuple[float, float, float], size: int) -> tuple[np.ndarray, ...]:
    """Distance image (size, size) of the silhouette outline on a square crop ``box`` = (x0, y0,
    side) of the image, with the crop's image -> DT scale and offset (deepcap's crop_affine)."""
    x0, y0, side = box
    s = size / side
    mask = mask_fn(s, np.array([s * (0.5 - x0) - 0.5, s * (0.5 - y0) - 0.5]))
    inside = cv2.distanceTransform(mask, cv2.DIST_L2, 5)
    outside = cv2.distanceTransform((1 - mask).astype(np.uint8), cv2.DIST_L2, 5)
    dt = np.where(mask > 0, inside, outside).astype(np.float32)
    return dt, np.array([s, s]), np.array([s * (0.5 - x0) - 0.5, s * (0.5 - y0) - 0.5])


def observe(sim: SimSubject, rig: Rig, theta: np.ndarray, alpha: np.ndarray, t: np.ndarray,
            *, frame: int = 0, dt_size: int = 128, noise_px: float = 0.0,
            rng: np.random.Generator | None = None, silhouettes: bool = True
            ) -> tuple[FrameObservation, dict]:
    """The evidence of one pose in every camera of ``rig``, and the truth (joints (J, 3),
    landmarks (M, 3), vertices (N, 3))."""
    sk = sim.skeleton
    T = sk.forward_kinematics(theta, alpha, t)
    joints = T[:, :3, 3]
    landmarks = sk.landmarks_from_transforms(T)
    vertices = sim.pose_vertices(theta, alpha, t)
    C, M = len(rig), len(landmarks)
    kp = np.zeros((C, M, 2))
    for c, cam in enumerate(rig.cameras):
        kp[c] = project(landmarks, cam)
    if noise_px:
        kp = kp + rng.normal(0.0, noise_px, kp.shape)
    conf = np.ones((C, M))
    obs = FrameObservation(frame, torch.from_numpy(kp), torch.from_numpy(conf))
    if silhouettes:
        dts, scales, offsets = [], [], []
        for cam in rig.cameras:
            uv = project(vertices, cam)
            lo, hi = uv.min(0), uv.max(0)
            side = float((hi - lo).max() * 1.3)
            centre = 0.5 * (lo + hi)
            box = (centre[0] - side / 2, centre[1] - side / 2, side)

            def mask_fn(s, off, uv=uv):
                m = np.zeros((dt_size, dt_size), np.uint8)
                q = np.round((uv * s + off) * 256).astype(np.int32)  # 8 sub-pixel bits
                for f in sim.faces:
                    cv2.fillConvexPoly(m, q[f], 1, cv2.LINE_8, 8)
                return m

            dt, sc, of = dt_crop(mask_fn, box, dt_size)
            dts.append(dt)
            scales.append(sc)
            offsets.append(of)
        obs.dt = torch.from_numpy(np.stack(dts))
        obs.dt_scale = torch.from_numpy(np.stack(scales))
        obs.dt_offset = torch.from_numpy(np.stack(offsets))
    return obs, {"joints": joints, "landmarks": landmarks, "vertices": vertices}
