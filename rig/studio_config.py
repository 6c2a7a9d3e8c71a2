"""The studio configuration ``STUDIO.yaml``: which driver and device runs each camera, and the
trigger box. ``studio record`` reads it; ``studio sim rig`` writes one for simulated hardware.

```
format: studio-config/1
calibration: calibration.yaml        # optional, relative to this file
trigger_box: {driver: usb, serial: TB0001, rate_hz: 50.0}
cameras:                              # the rig's order
  - {name: cam00, driver: aravis, device: "Basler-12345", pixel_format: BayerRG8,
     exposure_us: 2000, gain_db: 0, trigger_line: Line0}
simulation: {seed: 0, n_cameras: 14}  # only for driver: simulated
```
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from rig.errors import FileFormatError
from rig.fileio import atomic_write_text
from rig.formats.fields import check_unique_names
from rig.formats.yamlio import dump_yaml, load_yaml
from rig.names import name_problem

FORMAT = "studio-config/1"
CAMERA_DRIVERS = ("simulated", "aravis", "v4l2", "depthai")
TRIGGER_DRIVERS = ("simulated", "usb", "none")


@dataclass
class CameraEntry:
    """One camera of the studio configuration."""

    name: str
    driver: str
    """One of CAMERA_DRIVERS."""
    device: str
    """Driver-specific device id: Aravis device id, /dev/videoN, DepthAI MxId, simulated serial."""
    pixel_format: str | None = None
    exposure_us: float | None = None
    gain_db: float | None = None
    trigger_line: str | None = None
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class TriggerBoxEntry:
    driver: str = "usb"
    """One of TRIGGER_DRIVERS."""
    serial: str | None = None
    rate_hz: float = 50.0
    extra: dict[str, Any] = field(default_factory=dict)


@dataclass
class StudioConfig:
    cameras: list[CameraEntry]
    trigger_box: TriggerBoxEntry = field(default_factory=TriggerBoxEntry)
    calibration: str | None = None
    """Path of the calibration file, relative to the config file."""
    simulation: dict[str, Any] = field(default_factory=dict)
    """Parameters that rebuild the simulated studio (seed, n_cameras, faults)."""
    path: Path | None = None
    """Where the config was read from (not written)."""

    def calibration_path(self) -> Path | None:
        if self.calibration is None:
            return None
        p = Path(self.calibration)
        return p if p.is_absolute() or self.path is None else self.path.parent / p


_CAM_KEYS = ("name", "driver", "device", "pixel_format", "exposure_us", "gain_db", "trigger_line")


def read_studio_config(path: str | Path) -> StudioConfig:
    path = Path(path)
    data = load_yaml(path)
    if not isinstance(data, dict) or data.get("format") != FORMAT:
        raise FileFormatError(path, f"expected a studio configuration with format: {FORMAT}",
                              field="format")
    cams_d = data.get("cameras")
    if not isinstance(cams_d, list) or not cams_d:
        raise FileFormatError(path, "expected a non-empty list of cameras", field="cameras")
    cameras = []
    for i, c in enumerate(cams_d):
        if not isinstance(c, dict):
            raise FileFormatError(path, "camera entry must be a mapping", camera=f"#{i}")
        for key in ("name", "driver", "device"):
            if c.get(key) is None:
                raise FileFormatError(path, "missing required field", camera=str(c.get("name", f"#{i}")),
                                      field=key)
        problem = name_problem(str(c["name"]))
        if problem is not None:
            raise FileFormatError(path, f"camera name {str(c['name'])!r} cannot be used as a "
                                        f"folder name: {problem}", camera=f"#{i}", field="name")
        if c["driver"] not in CAMERA_DRIVERS:
            raise FileFormatError(path, f"unknown driver {c['driver']!r}; expected one of "
                                        f"{', '.join(CAMERA_DRIVERS)}", camera=str(c["name"]),
                                  field="driver")
        cameras.append(CameraEntry(
            name=str(c["name"]), driver=c["driver"], device=str(c["device"]),
            pixel_format=c.get("pixel_format"), exposure_us=c.get("exposure_us"),
            gain_db=c.get("gain_db"), trigger_line=c.get("trigger_line"),
            extra={k: v for k, v in c.items() if k not in _CAM_KEYS}))
    check_unique_names(cameras, path)
    tb = data.get("trigger_box") or {}
    if not isinstance(tb, dict):
        raise FileFormatError(path, "expected a mapping", field="trigger_box")
    driver = tb.get("driver", "usb")
    if driver not in TRIGGER_DRIVERS:
        raise FileFormatError(path, f"unknown trigger-box driver {driver!r}; expected one of "
                                    f"{', '.join(TRIGGER_DRIVERS)}", field="trigger_box.driver")
    try:
        rate = float(tb.get("rate_hz", 50.0))
    except (TypeError, ValueError):
        raise FileFormatError(path, "expected a number", field="trigger_box.rate_hz") from None
    if not rate > 0:
        raise FileFormatError(path, f"must be positive, got {rate}", field="trigger_box.rate_hz")
    trigger = TriggerBoxEntry(driver=driver, serial=tb.get("serial"), rate_hz=rate,
                              extra={k: v for k, v in tb.items() if k not in ("driver", "serial", "rate_hz")})
    return StudioConfig(cameras=cameras, trigger_box=trigger, calibration=data.get("calibration"),
                        simulation=dict(data.get("simulation") or {}), path=path)


def write_studio_config(config: StudioConfig, path: str | Path) -> None:
    d: dict[str, Any] = {"format": FORMAT}
    if config.calibration is not None:
        d["calibration"] = config.calibration
    tb = config.trigger_box
    d["trigger_box"] = {"driver": tb.driver, **({"serial": tb.serial} if tb.serial else {}),
                        "rate_hz": float(tb.rate_hz), **tb.extra}
    d["cameras"] = [
        {k: v for k, v in (("name", c.name), ("driver", c.driver), ("device", c.device),
                           ("pixel_format", c.pixel_format), ("exposure_us", c.exposure_us),
                           ("gain_db", c.gain_db), ("trigger_line", c.trigger_line)) if v is not None}
        | c.extra for c in config.cameras]
    if config.simulation:
        d["simulation"] = config.simulation
    atomic_write_text(path, dump_yaml(d))
