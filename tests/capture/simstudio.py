"""Test helpers: small simulated studios, their ground truth, STUDIO.yaml files."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rig.drivers.simulated.faults import Fate
from rig.drivers.simulated.hardware import make_simulated_studio_hardware
from rig.drivers.simulated.studio_rig import StudioRigConfig, make_studio_rig
from rig.formats.yamlio import dump_yaml

#: High trigger rate and small images keep the recording tests short.
RATE_HZ = 200.0
IMAGE_SIZE = (64, 48)


def sim_studio(n_cameras: int, fault_plans=None, *, seed: int = 0, **kw):
    """Simulated hardware for ``n_cameras`` cameras (cam00, ...), 64x48 Mono8 by default."""
    rig = make_studio_rig(StudioRigConfig(n_cameras=max(2, n_cameras)),
                          rng=np.random.default_rng(seed)).subset(
                              [f"cam{i:02d}" for i in range(n_cameras)])
    kw.setdefault("image_size", IMAGE_SIZE)
    kw.setdefault("pixel_format", "Mono8")
    kw.setdefault("buffer_frames", 256)
    return make_simulated_studio_hardware(rig, fault_plans, rng=np.random.default_rng(seed + 1),
                                          **kw)


def delivered(camera, n_pulses: int) -> set[int]:
    """Ground truth: trigger indices < n_pulses whose frame reached the host."""
    return {r.trigger_index for r in camera.log
            if r.fate == Fate.DELIVERED and r.trigger_index < n_pulses}


def fates(camera, n_pulses: int) -> dict[int, Fate]:
    return {r.trigger_index: r.fate for r in camera.log if r.trigger_index < n_pulses}


def write_studio_yaml(path: Path, n_cameras: int = 3, *, rate_hz: float = RATE_HZ,
                      faults: dict | None = None, driver: str = "simulated",
                      calibration: str | None = None, **sim) -> Path:
    """A STUDIO.yaml for simulated hardware (64x48 images unless ``image_size`` is given)."""
    d = {"format": "studio-config/1"}
    if calibration is not None:
        d["calibration"] = calibration
    d["trigger_box"] = {"driver": "simulated" if driver == "simulated" else "usb",
                        "serial": "TBTEST", "rate_hz": rate_hz}
    d["cameras"] = [{"name": f"cam{i:02d}", "driver": driver, "device": f"SIM{i:04d}",
                     "pixel_format": "Mono8", "exposure_us": 2000.0, "trigger_line": "Line0"}
                    for i in range(n_cameras)]
    d["simulation"] = {"seed": 0, "n_cameras": n_cameras, "image_size": list(IMAGE_SIZE),
                       "buffer_frames": 256, **sim, **({"faults": faults} if faults else {})}
    path.write_text(dump_yaml(d), encoding="utf-8")
    return path
