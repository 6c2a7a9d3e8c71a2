"""``studio record`` and ``studio session info | verify | export``: exit codes and messages
(library errors: one ``error:`` line and exit 2; verify problems: exit 1)."""

from __future__ import annotations

import importlib.util

import pytest

from rig.cli.main import main
from rig.drivers.simulated.index_pattern import decode_test_pattern
from rig.formats.session import open_session
from tests.capture.simstudio import write_studio_yaml


def run(capsys, *args):
    code = main([str(a) for a in args])
    out = capsys.readouterr()
    return code, out.out, out.err


def test_record_info_verify_export(tmp_path, capsys):
    studio = write_studio_yaml(tmp_path / "STUDIO.yaml", 3,
                               faults={"cam02": {"drop_trigger_indices": [4, 5]}})
    s = tmp_path / "S"
    code, out, err = run(capsys, "record", studio, "--session", s, "--frames", 40, "--take",
                         "t7", "--subject", "bob", "--compress", "zstd", "--host", "h1")
    assert code == 0, err
    assert "recorded 118 frames" in out and "cam02: 4-5" in out
    assert "pulses" in out  # the plain status line (not a terminal)
    with open_session(s) as sess:
        assert sess.manifest["take"] == "t7" and sess.manifest["subject"] == "bob"
        assert decode_test_pattern(sess.read("cam01", 39)) == 39
        assert (s / "parts" / "h1" / "studio.yaml").read_text() == studio.read_text()
    code, out, err = run(capsys, "session", "info", s)
    assert code == 0, err
    assert "take t7" in out and "cam02" in out and "4-5" in out
    code, out, err = run(capsys, "session", "verify", s)
    assert code == 0 and "consistent" in out
    code, out, err = run(capsys, "session", "export", s, "--images", tmp_path / "png",
                         "--cameras", "cam00,cam02", "--frames", "2:8")
    assert code == 0, err
    assert sorted(p.name for p in (tmp_path / "png" / "cam02").iterdir()) == [
        "000002.png", "000003.png", "000006.png", "000007.png"]
    assert not (tmp_path / "png" / "cam01").exists()
    # the session folder exists now: refused, naming it
    code, out, err = run(capsys, "record", studio, "--session", s, "--frames", 5, "--host", "h1")
    assert code == 2 and f"session folder {s} exists" in err


def test_verify_exits_1_with_the_problems(tmp_path, capsys):
    studio = write_studio_yaml(tmp_path / "STUDIO.yaml", 2)
    s = tmp_path / "S"
    assert run(capsys, "record", studio, "--session", s, "--frames", 20, "--host", "h")[0] == 0
    chunk = s / "cameras" / "cam01" / "chunk-000000.sfr"
    chunk.write_bytes(chunk.read_bytes()[:-100])
    code, out, err = run(capsys, "session", "verify", s)
    assert code == 1 and "torn tail" in out and "problem(s)" in out
    code, out, err = run(capsys, "session", "verify", s, "--repair")
    assert code == 0 and "repaired:" in out


def test_bad_input_messages(tmp_path, capsys):
    code, _, err = run(capsys, "record", tmp_path / "missing.yaml", "--session", tmp_path / "S")
    assert code == 2 and "missing.yaml" in err
    bad = tmp_path / "BAD.yaml"
    bad.write_text(write_studio_yaml(tmp_path / "x.yaml", 2).read_text().replace(
        "driver: simulated\n  device: SIM0001", "driver: gige\n  device: SIM0001"))
    code, _, err = run(capsys, "record", bad, "--session", tmp_path / "S")
    assert code == 2 and "camera 'cam01'" in err and "unknown driver 'gige'" in err
    nocal = write_studio_yaml(tmp_path / "nocal.yaml", 2, calibration="nope/calibration.yaml")
    code, _, err = run(capsys, "record", nocal, "--session", tmp_path / "S")
    assert code == 2 and "calibration" in err and "not found" in err
    code, _, err = run(capsys, "record", nocal, "--session", tmp_path / "S", "--compress", "lz4")
    assert code == 2 and "--compress" in err
    code, _, err = run(capsys, "session", "info", tmp_path)
    assert code == 2 and "not a session folder" in err
    code, _, err = run(capsys, "session", "verify", tmp_path / "none")
    assert code == 2 and "session folder not found" in err


def test_missing_driver_library_names_the_camera(tmp_path, capsys, monkeypatch):
    real = importlib.util.find_spec
    monkeypatch.setattr(importlib.util, "find_spec",
                        lambda name, *a: None if name == "depthai" else real(name, *a))
    yaml = write_studio_yaml(tmp_path / "S.yaml", 2, driver="depthai")
    code, _, err = run(capsys, "record", yaml, "--session", tmp_path / "S")
    assert code == 2
    assert "camera 'cam00' uses driver 'depthai'" in err and "pip install depthai" in err


@pytest.mark.parametrize("args", [["--frames", "0"], ["--seconds", "-1"]])
def test_bad_duration(tmp_path, capsys, args):
    studio = write_studio_yaml(tmp_path / "STUDIO.yaml", 2)
    code, _, err = run(capsys, "record", studio, "--session", tmp_path / "S", *args)
    assert code == 2 and args[0] in err


def test_missing_device_names_the_camera_and_device(tmp_path, capsys):
    pytest.importorskip("linuxpy", reason="the v4l2 extra is not installed")
    yaml = tmp_path / "V4L2.yaml"
    yaml.write_text("format: studio-config/1\n"
                    "trigger_box: {driver: usb, serial: TB0001, rate_hz: 50}\n"
                    "cameras:\n  - {name: cam07, driver: v4l2, device: /dev/video99}\n")
    code, _, err = run(capsys, "record", yaml, "--session", tmp_path / "S", "--frames", 5)
    assert code == 2 and "cam07" in err and "/dev/video99" in err
    assert not (tmp_path / "S").exists()
