"""The checks the calibration formats share (:mod:`rig.formats.fields`): numbers of a text
line and unique camera names, each failure naming the file, the camera and the field."""

from __future__ import annotations

from pathlib import Path

import pytest

from rig.errors import FileFormatError
from rig.formats.fields import check_unique_names, parse_numbers


def test_numbers_are_parsed():
    assert parse_numbers(["1", "-2.5", "3e-3"], Path("c.txt"), 4, camera="a", field="F") == [
        1.0, -2.5, 0.003]


@pytest.mark.parametrize("tokens, message", [
    (["1", "x"], "line 7: expected numbers, got '1 x'"),
    (["1", "nan"], "line 7: contains NaN or infinity"),
    (["inf"], "line 7: contains NaN or infinity"),
])
def test_bad_numbers_name_file_line_camera_and_field(tokens, message):
    with pytest.raises(FileFormatError, match=message) as info:
        parse_numbers(tokens, Path("cams.txt"), 7, camera="cam03", field="PARAMS")
    assert info.value.path == Path("cams.txt")
    assert (info.value.camera, info.value.field) == ("cam03", "PARAMS")


def test_unique_names_pass(rig14):
    check_unique_names(rig14.cameras, Path("rig.yml"))


def test_a_repeated_name_names_the_second_camera(rig14):
    cams = [rig14[0], rig14[1], rig14[0].copy()]
    with pytest.raises(FileFormatError, match="camera serial used more than once") as info:
        check_unique_names(cams, Path("q.xml"), field="serial", what="camera serial")
    assert (info.value.path, info.value.camera, info.value.field) == (
        Path("q.xml"), rig14[0].name, "serial")


def test_one_file_per_camera_names_the_repeat_s_file(rig14):
    files = [Path("a.cameramodel"), Path("b.cameramodel"), Path("c.cameramodel")]
    with pytest.raises(FileFormatError, match="camera name used more than once") as info:
        check_unique_names([rig14[0], rig14[1], rig14[1]], files, field="file name")
    assert info.value.path == files[2] and info.value.field == "file name"


def test_studio_yaml_refuses_a_camera_name_used_twice(tmp_path):
    """STUDIO.yaml goes through the same check as the calibration files."""
    from rig.studio_config import FORMAT, read_studio_config

    path = tmp_path / "STUDIO.yaml"
    cams = "".join(f"  - {{name: {n}, driver: simulated, device: sim{i}}}\n"
                   for i, n in enumerate(["cam00", "cam01", "cam01"]))
    path.write_text(f"format: {FORMAT}\ncameras:\n{cams}")
    with pytest.raises(FileFormatError, match="camera name used more than once") as info:
        read_studio_config(path)
    assert (info.value.path, info.value.camera, info.value.field) == (path, "cam01", "name")
