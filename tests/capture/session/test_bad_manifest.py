"""A session whose manifest part has mistyped fields (issue 17: ``frames_written: "x"`` was
called consistent): every `studio session` command answers with one error line, exit code 2."""

from __future__ import annotations

import json
from pathlib import Path

import pytest

from rig.cli.main import main
from rig.errors import FileFormatError
from rig.formats.session import check_part_manifest, open_session
from tests.capture.session.recorded import write_two_camera_session
from tests.one_line import one_line_error


@pytest.fixture
def session(tmp_path) -> Path:
    return write_two_camera_session(tmp_path / "s", 4, (8, 12))


def _edit(session: Path, change) -> Path:
    path = session / "parts" / "h" / "manifest.json"
    m = json.loads(path.read_text())
    change(m)
    path.write_text(json.dumps(m))
    return path


@pytest.mark.parametrize("change, field", [
    (lambda m: m.update(frames_written="x"), "frames_written"),
    (lambda m: m.update(frames_expected=-3), "frames_expected"),
    (lambda m: m.update(frames_expected=True), "frames_expected"),
    (lambda m: m.update(status=1), "status"),
    (lambda m: m.update(trigger=[50]), "trigger"),
    (lambda m: m.update(take=["a"]), "take"),
    (lambda m: m.pop("cameras"), "cameras"),
    (lambda m: m.update(cameras="cam00"), "cameras"),
    (lambda m: m.update(cameras=["../../etc"]), "cameras"),
    (lambda m: m.update(rig_cameras=["cam00", "/abs"]), "rig_cameras"),
    (lambda m: m.update(calibration={"file": "../../calibration.yaml"}), "calibration.file"),
    (lambda m: m.update(studio_config={"file": "/etc/passwd"}), "studio_config.file"),
    (lambda m: m["trigger"].update(rate_hz="x"), "trigger.rate_hz"),
    (lambda m: m["trigger"].update(rate_hz=[50]), "trigger.rate_hz"),
    (lambda m: m["trigger"].update(rate_hz=0), "trigger.rate_hz"),
    (lambda m: m.update(status="recording", trigger={"rate_hz": True}), "trigger.rate_hz"),
])
def test_mistyped_fields_are_one_error_line(session, capsys, change, field, tmp_path):
    path = _edit(session, change)
    for command in (["session", "verify", str(session)], ["session", "info", str(session)],
                    ["session", "verify", "--repair", str(session)],
                    ["session", "export", str(session), "--images", str(tmp_path / "png")]):
        one_line_error(capsys, main(command), str(path), repr(field))
    with pytest.raises(FileFormatError, match=repr(field)):
        open_session(session)


def test_a_written_manifest_passes_and_unknown_fields_are_kept(session, capsys):
    path = _edit(session, lambda m: m.update(note={"by": "hand"}))
    assert check_part_manifest(path, json.loads(path.read_text()))["note"] == {"by": "hand"}
    assert main(["session", "verify", str(session)]) == 0, capsys.readouterr().err


def test_a_manifest_that_is_not_json(session, capsys):
    path = session / "parts" / "h" / "manifest.json"
    path.write_bytes(b'{"format": "studio-session/1", \xff')
    one_line_error(capsys, main(["session", "verify", str(session)]), str(path))
