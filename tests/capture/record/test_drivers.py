"""The driver factory: STUDIO.yaml driver names to driver objects, clear errors."""

from __future__ import annotations

import importlib.util

import pytest

from capture.record.drivers import (
    MissingDriverError,
    build_studio_hardware,
    camera_driver_class,
)
from rig.drivers.base import CameraDriver, TriggerBox
from rig.drivers.simulated.hardware import SimulatedCamera
from rig.errors import ConfigError
from rig.studio_config import read_studio_config
from tests.capture.simstudio import write_studio_yaml


def test_simulated_studio_from_config(tmp_path):
    cfg = read_studio_config(write_studio_yaml(tmp_path / "S.yaml", 3, faults={
        "cam01": {"drop_trigger_indices": [2, 3]}}, frame_id_bits=32))
    hw = build_studio_hardware(cfg)
    try:
        assert [c.name for c in hw.cameras] == ["cam00", "cam01", "cam02"]
        assert all(isinstance(c, SimulatedCamera) and isinstance(c, CameraDriver)
                   for c in hw.cameras)
        assert isinstance(hw.trigger_box, TriggerBox) and hw.rate_hz == 200.0
        assert hw.cameras[1].fault_plan.drop_trigger_indices == (2, 3)
        assert hw.cameras[0].frame_id_bits == 32
        assert hw.settings["cam00"].trigger_source == "line"
        assert hw.trigger_box.serial == "TBTEST"
    finally:
        hw.close()


def test_bad_simulation_settings_name_the_camera_and_field(tmp_path):
    cfg = read_studio_config(write_studio_yaml(tmp_path / "S.yaml", 2, faults={
        "cam01": {"drop_rate": 0.1}}))
    with pytest.raises(ConfigError,
                       match=r"simulation.faults.cam01: unknown fields \['drop_rate'\]"):
        build_studio_hardware(cfg)
    cfg = read_studio_config(write_studio_yaml(tmp_path / "T.yaml", 2, faults={
        "cam07": {"drop_probability": 0.1}}))
    with pytest.raises(ConfigError, match="unknown camera 'cam07'"):
        build_studio_hardware(cfg)
    cfg = read_studio_config(write_studio_yaml(tmp_path / "U.yaml", 2, fps=3))
    with pytest.raises(ConfigError, match=r"unknown keys \['fps'\]"):
        build_studio_hardware(cfg)


def test_simulated_cameras_need_the_simulated_box(tmp_path):
    cfg = read_studio_config(write_studio_yaml(tmp_path / "S.yaml", 2))
    cfg.trigger_box.driver = "usb"
    with pytest.raises(ConfigError, match="simulated cameras need the simulated trigger box"):
        build_studio_hardware(cfg)


def test_missing_optional_library_names_camera_and_extra(monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "linuxpy" else real(name, *a))
    with pytest.raises(MissingDriverError,
                       match=r"camera 'cam05'.*'linuxpy'.*studio-suite\[v4l2\]"):
        camera_driver_class("v4l2", "cam05")
    with pytest.raises(ConfigError, match="camera 'cam05': unknown driver 'gige'"):
        camera_driver_class("gige", "cam05")


def test_real_driver_classes_load_lazily():
    gi = pytest.importorskip("gi", reason="PyGObject (the aravis extra) is not installed")
    try:
        gi.require_version("Aravis", "0.8")
    except ValueError:
        pytest.skip("the Aravis 0.8 typelib is not installed")
    cls = camera_driver_class("aravis", "cam00")
    assert cls.__name__ == "AravisCamera"
    cam = cls("cam00", "Fake_1")
    assert isinstance(cam, CameraDriver) and cam.name == "cam00"
