"""Driver factory: STUDIO.yaml's ``driver:`` names -> driver objects.

Real drivers are imported lazily, only when a configuration names them; a missing optional
library gives a :class:`MissingDriverError` that names the camera and what to install.
``simulated`` cameras and trigger box come from
:func:`rig.drivers.simulated.hardware.make_simulated_studio_hardware`, seeded with
``simulation.seed``; the ``simulation`` section may also set ``image_size``, ``pixel_format``,
``frame_id_bits``, ``frame_id_start``, ``auto_reconnect``, ``buffer_frames``, ``image_pool``,
``box`` (SimTriggerBoxConfig fields) and ``faults`` (per camera, FaultPlan fields).

How each camera is triggered (:func:`camera_trigger`; a camera entry's ``trigger:`` key
overrides it): with a trigger box, ``line`` (DepthAI: FSYNC slave, its ``line_rate_hz`` set to
the box rate), except V4L2 cameras, which free-run unless ``externally_triggered: true`` says
they are wired to the box; without one (``trigger_box.driver: none``), the host software
trigger (:class:`~capture.record.softtrigger.HostTrigger`) for the cameras that have one
(simulated, Aravis) and ``free-run`` for the others (V4L2, DepthAI). Only ``line`` is
hardware-synchronized.
"""

from __future__ import annotations

import contextlib
import dataclasses
import importlib
import importlib.util
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, cast

import numpy as np

from rig.drivers.base import (
    CameraDriver,
    CameraSettings,
    DeviceError,
    TriggerBox,
    TriggerSource,
)
from rig.errors import ConfigError, StudioError
from rig.studio_config import CameraEntry, StudioConfig


class MissingDriverError(StudioError):
    """A camera's driver needs a library that is not installed."""


@dataclass(frozen=True)
class DriverSpec:
    module: str
    cls: str
    packages: tuple[str, ...]
    """Top-level Python packages the driver needs."""
    install: str
    """How to install them."""


CAMERA_DRIVERS: dict[str, DriverSpec] = {
    "aravis": DriverSpec("rig.drivers.aravis", "AravisCamera", ("gi",),
                         "pip install 'studio-suite[aravis]' (PyGObject) and the Aravis 0.8 "
                         "typelib: STUDIO_ARAVIS=1 bash scripts/install_system_deps.sh"),
    "v4l2": DriverSpec("rig.drivers.v4l2", "V4L2Camera", ("linuxpy",),
                       "pip install 'studio-suite[v4l2]' (linuxpy, GPL-3.0)"),
    "depthai": DriverSpec("rig.drivers.depthai_driver", "DepthAICamera", ("depthai",),
                          "pip install depthai"),
}

SIM_KEYS = ("seed", "n_cameras", "image_size", "pixel_format", "frame_id_bits",
            "frame_id_start", "auto_reconnect", "buffer_frames", "image_pool", "box", "faults")
TRIGGERS = ("line", "software", "free-run")
SOFTWARE_TRIGGER_DRIVERS = ("simulated", "aravis")
"""Drivers with a software trigger (V4L2 has no trigger API; DepthAI streams have none)."""
FACTORY_KEYS = ("trigger",)
"""Camera-entry keys the factory reads itself (the others are driver options)."""


def camera_driver_class(driver: str, camera: str) -> type:
    """The class of a real camera driver, imported now."""
    spec = CAMERA_DRIVERS.get(driver)
    if spec is None:
        known = ", ".join(["simulated", *CAMERA_DRIVERS])
        raise ConfigError(f"camera {camera!r}: unknown driver {driver!r}; known: {known}")
    for pkg in spec.packages:
        if importlib.util.find_spec(pkg) is None:
            raise MissingDriverError(f"camera {camera!r} uses driver {driver!r}, which needs the "
                                     f"Python package {pkg!r}: {spec.install}")
    if driver == "aravis":
        import gi
        try:
            gi.require_version("Aravis", "0.8")
        except ValueError as err:
            raise MissingDriverError(f"camera {camera!r} uses driver 'aravis' but the Aravis "
                                     f"0.8 typelib is missing ({err}): {spec.install}") from err
    try:
        module = importlib.import_module(spec.module)
    except ModuleNotFoundError as err:
        if err.name == spec.module:
            raise MissingDriverError(f"camera {camera!r}: driver {driver!r} is not part of this "
                                     f"installation (no module {spec.module})") from err
        raise MissingDriverError(f"camera {camera!r} uses driver {driver!r}, which needs "
                                 f"{err.name!r}: {spec.install}") from err
    try:
        return getattr(module, spec.cls)
    except AttributeError:
        raise MissingDriverError(f"camera {camera!r}: {spec.module} has no class "
                                 f"{spec.cls}") from None


def camera_trigger(entry: CameraEntry, box_driver: str) -> TriggerSource:
    """``line``, ``software`` or ``free-run`` for one camera (see the module docstring);
    a ``ConfigError`` names the camera and the fix when the choice cannot work."""
    has_box = box_driver != "none"
    wired = bool(entry.extra.get("externally_triggered", False))
    want = entry.extra.get("trigger")
    if want is None:
        if entry.driver == "v4l2":
            want = "line" if wired and has_box else "free-run"
        elif entry.driver == "depthai":
            want = "line" if has_box else "free-run"
        else:
            want = "line" if has_box else "software"
    cam = f"camera {entry.name!r}"
    if want not in TRIGGERS:
        raise ConfigError(f"{cam}: trigger must be one of {', '.join(TRIGGERS)}, got {want!r}")
    if want == "line" and not has_box:
        raise ConfigError(f"{cam}: trigger 'line' needs a trigger box, but trigger_box.driver "
                          f"is 'none'; use trigger: software or free-run")
    if entry.driver == "v4l2" and wired and not has_box:
        raise ConfigError(f"{cam} is externally_triggered (wired to a trigger box) but "
                          f"trigger_box.driver is 'none'; name the box, or set "
                          f"externally_triggered: false to let it free-run")
    if entry.driver == "v4l2" and want == "line" and not wired:
        raise ConfigError(f"{cam}: V4L2 cannot be switched to the trigger line; wire it to the "
                          f"box, set external trigger with its vendor tool and add "
                          f"externally_triggered: true, or let it free-run")
    if want == "software":
        if has_box:
            raise ConfigError(f"{cam}: the software trigger replaces a trigger box "
                              f"(trigger_box.driver: none); with a box, use trigger: line or "
                              f"free-run")
        if entry.driver not in SOFTWARE_TRIGGER_DRIVERS:
            raise ConfigError(f"{cam}: driver {entry.driver!r} has no software trigger; use "
                              f"trigger: free-run")
    return cast(TriggerSource, want)  # one of TRIGGERS, checked above


def camera_settings(entry: CameraEntry, pixel_format: str | None = None, *,
                    trigger: TriggerSource = "line", rate_hz: float | None = None
                    ) -> CameraSettings:
    """Settings from a STUDIO.yaml camera entry: ``trigger`` as :func:`camera_trigger` chose,
    free-running at ``rate_hz``."""
    return CameraSettings(exposure_us=entry.exposure_us, gain_db=entry.gain_db,
                          pixel_format=pixel_format or entry.pixel_format,
                          trigger_source=trigger,
                          trigger_line=(entry.trigger_line or "Line0") if trigger == "line"
                          else None,
                          frame_rate_hz=rate_hz if trigger == "free-run" else None)


def driver_options(entry: CameraEntry, trigger: str, rate_hz: float) -> dict[str, Any]:
    """The driver's options from a camera entry: its extra keys less the factory's; DepthAI
    cameras on the FSYNC line get the box rate as ``line_rate_hz`` (continuous mode needs the
    sensor at the trigger rate)."""
    options = {k: v for k, v in entry.extra.items() if k not in FACTORY_KEYS}
    if entry.driver == "depthai" and trigger == "line":
        given = options.setdefault("line_rate_hz", rate_hz)
        if not options.get("snapshot_trigger") and abs(float(given) - rate_hz) > 1e-9 * rate_hz:
            raise ConfigError(f"camera {entry.name!r}: line_rate_hz {given} differs from the "
                              f"trigger box rate {rate_hz}; in continuous FSYNC mode the sensor "
                              f"must run at the box rate (drop line_rate_hz, or set "
                              f"snapshot_trigger: true)")
    return options


@dataclass
class StudioHardware:
    """The devices of a studio configuration, ready for :class:`~capture.record.Recorder`."""

    cameras: list[CameraDriver]
    """In the configuration's (rig) order; not opened."""
    trigger_box: TriggerBox
    """The trigger box, or a :class:`~capture.record.softtrigger.HostTrigger` without one."""
    rate_hz: float
    settings: dict[str, CameraSettings]
    drivers: dict[str, str]
    """Driver name per camera."""
    simulated: Any = None
    """The :class:`~rig.drivers.simulated.hardware.SimulatedStudioHardware` (ground truth) or
    ``None``."""
    _closers: list[Callable[[], None]] = field(default_factory=list)

    def close(self) -> None:
        for close in self._closers:
            with contextlib.suppress(DeviceError):
                close()


def _fault_plans(sim: dict[str, Any], names: list[str]):
    from rig.drivers.simulated.faults import FaultPlan

    faults = sim.get("faults") or {}
    if not isinstance(faults, dict):
        raise ConfigError("simulation.faults must map camera names to fault plans")
    valid = {f.name for f in dataclasses.fields(FaultPlan) if f.init}
    plans = {}
    for cam, plan in faults.items():
        if cam not in names:
            raise ConfigError(f"simulation.faults: unknown camera {cam!r} (cameras: "
                              f"{', '.join(names)})")
        if not isinstance(plan, dict):
            raise ConfigError(f"simulation.faults.{cam}: expected a mapping of FaultPlan fields")
        bad = sorted(set(plan) - valid)
        if bad:
            raise ConfigError(f"simulation.faults.{cam}: unknown fields {bad}; valid: "
                              f"{sorted(valid)}")
        fields: dict[str, Any] = {k: tuple(v) if isinstance(v, list) else v
                                  for k, v in plan.items()}
        plans[cam] = FaultPlan(**fields)
    return plans


def _simulated(config: StudioConfig, triggers: dict[str, TriggerSource]) -> StudioHardware:
    from capture.record.softtrigger import HostTrigger
    from rig.drivers.simulated.hardware import make_simulated_studio_hardware
    from rig.drivers.simulated.studio_rig import StudioRigConfig, make_studio_rig
    from rig.drivers.simulated.usb_triggerbox import SimTriggerBoxConfig

    sim = dict(config.simulation)
    unknown = sorted(set(sim) - set(SIM_KEYS))
    if unknown:
        raise ConfigError(f"{config.path}: simulation: unknown keys {unknown}; valid: "
                          f"{', '.join(SIM_KEYS)}")
    names = [c.name for c in config.cameras]
    seed = int(sim.get("seed", 0))
    size = tuple(int(v) for v in sim["image_size"]) if sim.get("image_size") else None
    if size is not None and len(size) != 2:
        raise ConfigError(f"simulation.image_size must be [width, height], got {size}")
    rig = make_studio_rig(StudioRigConfig(n_cameras=max(2, len(names))),
                          rng=np.random.default_rng(seed)).subset(
                              [f"cam{i:02d}" for i in range(len(names))])
    for cam, entry in zip(rig.cameras, config.cameras):
        cam.name = entry.name
        cam.device.pixel_format = sim.get("pixel_format") or entry.pixel_format or "Mono8"
    box_cfg = sim.get("box") or {}
    valid_box = {f.name for f in dataclasses.fields(SimTriggerBoxConfig)}
    if set(box_cfg) - valid_box:
        raise ConfigError(f"simulation.box: unknown fields {sorted(set(box_cfg) - valid_box)}")
    if config.trigger_box.serial:
        box_cfg = {"serial": config.trigger_box.serial, **box_cfg}
    hw = make_simulated_studio_hardware(
        rig, _fault_plans(sim, names), rng=np.random.default_rng(seed), image_size=size,
        frame_id_bits=int(sim.get("frame_id_bits", 16)), frame_id_start=sim.get("frame_id_start"),
        box_config=SimTriggerBoxConfig(**box_cfg),
        auto_reconnect=bool(sim.get("auto_reconnect", False)),
        buffer_frames=int(sim.get("buffer_frames", 64)),
        image_pool=int(sim.get("image_pool", 4)))  # the recorder copies each frame at once
    rate = config.trigger_box.rate_hz
    settings = {c.name: camera_settings(c, cam.device.pixel_format, trigger=triggers[c.name],
                                        rate_hz=rate)
                for c, cam in zip(config.cameras, rig.cameras)}
    box = HostTrigger() if config.trigger_box.driver == "none" else hw.trigger_box
    return StudioHardware(list(hw.cameras), box, rate, settings,
                          {n: "simulated" for n in names}, hw, [hw.close])


def build_studio_hardware(config: StudioConfig) -> StudioHardware:
    """Driver objects for every camera and the trigger box of ``config`` (nothing opened).

    ``trigger_box.driver: none`` gives the host software trigger: a rig that records, but is
    not hardware-synchronized (docs/recording.md); the manifest and diagnostics say so."""
    drivers = {c.driver for c in config.cameras}
    box = config.trigger_box
    triggers = {c.name: camera_trigger(c, box.driver) for c in config.cameras}
    if "simulated" in drivers or box.driver == "simulated":
        if drivers != {"simulated"} or box.driver not in ("simulated", "none"):
            raise ConfigError(f"{config.path}: simulated cameras need the simulated trigger box "
                              f"(or none) and vice versa (cameras: {sorted(drivers)}, trigger "
                              f"box: {box.driver})")
        return _simulated(config, triggers)
    cameras = []
    for entry in config.cameras:
        cls = camera_driver_class(entry.driver, entry.name)
        options = driver_options(entry, triggers[entry.name], box.rate_hz)
        try:
            cameras.append(cls(entry.name, entry.device, **options))
        except TypeError as err:
            raise ConfigError(f"{config.path}: camera {entry.name!r}: driver {entry.driver!r} "
                              f"rejects the options {sorted(options)} ({err})") from err
    if box.driver == "none":
        from capture.record.softtrigger import HostTrigger

        trigger: TriggerBox = HostTrigger()
    else:
        from rig.drivers.triggerbox_usb import UsbTriggerBox

        trigger = UsbTriggerBox(box.serial)
    settings = {c.name: camera_settings(c, trigger=triggers[c.name], rate_hz=box.rate_hz)
                for c in config.cameras}
    return StudioHardware(cameras, trigger, box.rate_hz, settings,
                          {c.name: c.driver for c in config.cameras},
                          _closers=[trigger.close, *(c.close for c in cameras)])
