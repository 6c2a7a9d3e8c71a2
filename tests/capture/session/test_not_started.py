"""Sessions a recorder left behind when it was killed during start-up (issue 17): cameras
without a folder, without ``camera.json`` or without an index are cameras that never started.
They are reported, never fatal: `studio session verify --repair`, `info` and `export` handle
the session and export every frame of the other cameras."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from capture.session.verify import verify_session
from rig.cli.main import main
from rig.errors import ConfigError, FileFormatError
from rig.formats.session import SessionWriter, open_session
from tests.one_line import one_line_error

CAMERAS = ["cam00", "cam01", "cam02", "cam03"]
FRAMES = 5


def _images(cam: str) -> list[np.ndarray]:
    rng = np.random.default_rng(CAMERAS.index(cam))
    return [rng.integers(0, 256, (6, 8), dtype=np.uint8) for _ in range(FRAMES)]


def _session(path: Path, status: str = "recording") -> Path:
    with SessionWriter(path, CAMERAS, host="h", frame_rate_hz=100.0) as w:
        for cam in CAMERAS:
            for ti, image in enumerate(_images(cam)):
                w.write(cam, ti, image)
    manifest = path / "parts" / "h" / "manifest.json"
    m = json.loads(manifest.read_text())
    m["status"] = status  # "recording": the recorder was killed
    manifest.write_text(json.dumps(m))
    return path


def _stop_during_startup(path: Path) -> Path:
    """cam01: folder made, camera.json not yet; cam02: camera.json only; cam03: no folder."""
    cams = path / "cameras"
    shutil.rmtree(cams / "cam01")
    (cams / "cam01").mkdir()
    for p in (cams / "cam02").iterdir():
        if p.name != "camera.json":
            p.unlink()
    shutil.rmtree(cams / "cam03")
    return path


def test_cameras_that_never_started_are_left_out_and_named(tmp_path):
    path = _stop_during_startup(_session(tmp_path / "s"))
    with open_session(path) as s:
        assert s.cameras == ["cam00", "cam02"]
        assert s.not_started == {"cam01": "no camera.json", "cam03": "no camera folder"}
        assert s.trigger_indices("cam02").size == 0
        assert s.frames().tolist() == list(range(FRAMES))
        with pytest.raises(ConfigError, match="'cam03' never started"):
            s.read("cam03", 0)


def test_a_session_killed_during_startup_verifies_repairs_and_exports(tmp_path, capsys):
    path = _stop_during_startup(_session(tmp_path / "s"))
    report = verify_session(path)
    assert [p for p in report.problems if "recording" not in p] == [
        f"{path}/cameras/cam02/index.bin: the index is missing"]
    assert sum("never started" in n for n in report.notes) == 2
    assert main(["session", "export", str(path), "--images", str(tmp_path / "early")]) == 0
    assert "warning: part 'h' is still marked 'recording'" in capsys.readouterr().err
    assert main(["session", "verify", "--repair", str(path)]) == 0
    out = capsys.readouterr().out
    assert "cam03      h" in out and "never started (no camera folder)" in out
    assert "consistent" in out
    assert main(["session", "info", str(path)]) == 0
    assert "cam01: never started (no camera.json)" in capsys.readouterr().out
    out_dir = tmp_path / "png"
    assert main(["session", "export", str(path), "--images", str(out_dir)]) == 0
    out = capsys.readouterr().out
    assert "cam00: 5, cam02: 0" in out and "never started (no frames): cam01, cam03" in out
    assert sorted(p.name for p in (out_dir / "cam00").iterdir()) == [
        f"{ti:06d}.png" for ti in range(FRAMES)]
    assert not (out_dir / "cam01").exists()
    one_line_error(capsys, main(["session", "export", str(path), "--images",
                                 str(tmp_path / "x"), "--cameras", "cam03"]), "never started")


def test_a_complete_part_missing_a_camera_is_a_problem_but_still_reads(tmp_path, capsys):
    path = _session(tmp_path / "s", status="complete")
    shutil.rmtree(path / "cameras" / "cam03")
    report = verify_session(path, repair=True)
    assert report.problems == [f"{path}/cameras/cam03: no camera folder in a complete "
                               f"recording: the camera's files are missing (copied without "
                               f"them?)"]
    assert main(["session", "info", str(path)]) == 0
    assert main(["session", "export", str(path), "--images", str(tmp_path / "png")]) == 0


def test_a_lost_camera_description_is_rebuilt_from_the_chunks(tmp_path, capsys):
    path = _session(tmp_path / "s")
    original = json.loads((path / "cameras" / "cam01" / "camera.json").read_text())
    (path / "cameras" / "cam01" / "camera.json").unlink()
    with pytest.raises(FileFormatError, match=r"cam01/camera.json: camera 'cam01': file not "
                                              r"found, but the folder holds 1 chunk file.*"
                                              r"--repair"):
        open_session(path)
    one_line_error(capsys, main(["session", "info", str(path)]), "cam01/camera.json")
    report = verify_session(path, repair=True)
    assert report.ok, report.problems
    assert any("camera.json: rebuilt from the chunks (Mono8 8x6" in r for r in report.repaired)
    rebuilt = json.loads((path / "cameras" / "cam01" / "camera.json").read_text())
    assert {k: rebuilt[k] for k in ("name", "image_size", "pixel_format", "codec", "host")} == {
        k: original[k] for k in ("name", "image_size", "pixel_format", "codec", "host")}
    with open_session(path) as s:
        for ti, image in enumerate(_images("cam01")):
            np.testing.assert_array_equal(s.read("cam01", ti), image)


def test_a_part_folder_without_a_manifest(tmp_path, capsys):
    empty = tmp_path / "empty"
    (empty / "parts" / "h").mkdir(parents=True)
    line = one_line_error(capsys, main(["session", "verify", str(empty)]), str(empty))
    assert "nothing was recorded: parts/h/ has no manifest.json" in line
    path = _session(tmp_path / "s", status="complete")
    (path / "parts" / "h2").mkdir()
    report = verify_session(path)
    assert report.ok and any("part 'h2' has no manifest" in n for n in report.notes)
