"""A simulated studio rig: cameras on a ring around the capture volume, at two heights.

World frame (``simulation``): z up, floor at z = 0, origin at the centre of the capture volume,
metres. Cameras alternate between a low and a high ring and look at the volume centre.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rig.camera import Camera, DeviceSettings
from rig.errors import ConfigError
from rig.geometry.rotations import look_at
from rig.rig import Rig, TriggerConfig, WorldFrame


@dataclass(frozen=True)
class StudioRigConfig:
    """Geometry and lens statistics of a simulated studio."""

    n_cameras: int = 14
    """Number of cameras on the ring (11-14 typical; any number >= 2 works)."""
    image_size: tuple[int, int] = (1024, 1024)
    """(width, height) pixels."""
    ring_radius_m: float = 3.6
    """Horizontal distance of the cameras from the volume centre."""
    heights_m: tuple[float, float] = (1.0, 2.4)
    """Camera heights above the floor of the low and high rings (cameras alternate)."""
    target_height_m: float = 1.0
    """Height of the point every camera looks at."""
    horizontal_fov_deg: float = 40.0
    """Nominal horizontal field of view; each camera's focal length varies by +-3 %."""
    principal_point_jitter_px: float = 8.0
    """Standard deviation of the principal point around the image centre."""
    k1_range: tuple[float, float] = (-0.12, -0.02)
    """Barrel distortion k1, drawn uniformly."""
    frame_rate_hz: float = 50.0


def make_studio_rig(config: StudioRigConfig | None = None, *,
                    rng: np.random.Generator) -> Rig:
    """Draw a simulated rig. Cameras are named ``cam00``, ``cam01``, ... in ring order."""
    cfg = config or StudioRigConfig()
    if cfg.n_cameras < 2:
        raise ConfigError(f"a simulated rig needs at least 2 cameras, got {cfg.n_cameras}")
    w, h = cfg.image_size
    f_nominal = 0.5 * w / np.tan(np.radians(cfg.horizontal_fov_deg) / 2.0)
    cameras = []
    for i in range(cfg.n_cameras):
        azimuth = 2.0 * np.pi * i / cfg.n_cameras + rng.uniform(-0.05, 0.05)
        height = cfg.heights_m[i % 2] + rng.uniform(-0.05, 0.05)
        eye = np.array([cfg.ring_radius_m * np.cos(azimuth), cfg.ring_radius_m * np.sin(azimuth), height])
        target = np.array([0.0, 0.0, cfg.target_height_m]) + rng.normal(0.0, 0.05, 3)
        R = look_at(eye, target, up=(0.0, 0.0, 1.0))
        # a small roll about the optical axis, as a real mount has
        roll = rng.normal(0.0, np.radians(1.0))
        c, s = np.cos(roll), np.sin(roll)
        R = np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]]) @ R
        t = -R @ eye
        fx = f_nominal * rng.uniform(0.97, 1.03)
        fy = fx * rng.uniform(0.999, 1.001)
        cx = (w - 1) / 2.0 + rng.normal(0.0, cfg.principal_point_jitter_px)
        cy = (h - 1) / 2.0 + rng.normal(0.0, cfg.principal_point_jitter_px)
        k1 = rng.uniform(*cfg.k1_range)
        dist = np.array([k1, rng.normal(0.0, 0.02),
                         rng.normal(0.0, 2e-4), rng.normal(0.0, 2e-4), rng.normal(0.0, 0.01)])
        cameras.append(Camera(
            name=f"cam{i:02d}", image_size=(w, h),
            K=np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]),
            dist=dist, R_cam_world=R, t_cam_world=t, serial=f"SIM{i:04d}",
            device=DeviceSettings(exposure_us=2000.0, gain_db=0.0, pixel_format="BayerRG8",
                                  trigger_line="Line0")))
    return Rig(cameras, TriggerConfig(frame_rate_hz=cfg.frame_rate_hz, source="trigger-box"),
               WorldFrame(kind="simulation", up="z",
                          description="simulated studio: z up, floor at z = 0, origin at the "
                                      "centre of the capture volume"))
