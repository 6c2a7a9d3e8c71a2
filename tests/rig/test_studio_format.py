"""calibration.yaml (studio-calibration/1): exact round trip, unknown fields, order, bad input."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import yaml

from rig.drivers.simulated.studio_rig import make_studio_rig
from rig.errors import FileFormatError
from rig.formats.studio import (
    dumps_calibration,
    read_calibration,
    rig_from_dict,
    rig_to_dict,
    write_calibration,
)
from tests.rig.format_errors import assert_names, read_refused

_DUMPER = getattr(yaml, "CSafeDumper", yaml.SafeDumper)  # libyaml when present: fast


def _unknown_fields(rig):
    """rig with unknown fields at every level a user or a later tool might add them."""
    rig = rig.copy()
    rig.extra = {"calibrated_on": "2024-05-01", "board": {"rows": 9, "cols": 12,
                                                          "square_m": 0.04}}
    rig.world.extra = {"floor_plane": [0.0, 0.0, 1.0, 0.0]}
    rig.trigger.extra = {"jitter_us": 2.5}
    for i, cam in enumerate(rig):
        cam.extra = {"rms_px": 0.1 + 0.01 * i, "uncertainty": {"pose_deg": 0.02, "t_mm": 0.4}}
        cam.device.extra = {"white_balance": [1.9, 1.0, 1.6]}
    return rig


def test_round_trip_exact_with_unknown_fields(tmp_path, rig14, assert_rigs_match):
    rig = _unknown_fields(rig14)
    path = tmp_path / "calibration.yaml"
    write_calibration(rig, path)
    back = read_calibration(path)
    # repr() of a double reads back bit for bit: exact, no tolerance
    assert_rigs_match(back, rig, check_serial=True)
    assert back.extra == rig.extra
    assert back.world == rig.world
    assert back.trigger == rig.trigger
    for got, want in zip(back, rig, strict=True):
        assert got.extra == want.extra
        assert got.device == want.device
    # a second trip gives the same bytes: nothing drifts, nothing is re-ordered
    write_calibration(back, tmp_path / "again.yaml")
    assert (tmp_path / "again.yaml").read_text() == path.read_text()


def test_order_is_the_rig_order_not_string_order(tmp_path, rig14_underscore):
    path = tmp_path / "calibration.yaml"
    write_calibration(rig14_underscore, path)
    text = path.read_text()
    assert text.index("name: cam_2\n") < text.index("name: cam_10\n")
    assert read_calibration(path).names == [f"cam_{i}" for i in range(14)]


@pytest.mark.parametrize("name", ["007", "1e3", "true", "null", "cam 01", "kamera-ä", "12"])
def test_names_that_look_like_other_yaml_types_survive(tmp_path, rig14, name):
    rig = rig14.subset(["cam00", "cam01"])
    rig.cameras[0].name = name
    write_calibration(rig, tmp_path / "c.yaml")
    assert read_calibration(tmp_path / "c.yaml").names == [name, "cam01"]


def test_header_states_the_convention(rig14):
    head = dumps_calibration(rig14).splitlines()[:2]
    assert "world -> camera" in head[0] and "metres" in head[0]


# ----------------------------------------------------------------------------------------------
# bad input: every message names the file, the camera (where there is one) and the field
def _set(path, value):
    def mutate(d):
        target = d
        for key in path[:-1]:
            target = target[key]
        target[path[-1]] = value
    return mutate


def _delete(path):
    def mutate(d):
        target = d
        for key in path[:-1]:
            target = target[key]
        del target[path[-1]]
    return mutate


def _duplicate_name(d):
    d["cameras"][5]["name"] = d["cameras"][2]["name"]


def _reflection(d):
    R = np.array(d["cameras"][3]["R"])
    d["cameras"][3]["R"] = (R * [[1], [1], [-1]]).tolist()  # det -1


def _scaled_rotation(d):
    d["cameras"][3]["R"] = (1.1 * np.array(d["cameras"][3]["R"])).tolist()


BAD_CASES = {
    # name: (mutation, camera named in the message, field named in the message)
    "missing format": (_delete(["format"]), None, "format"),
    "wrong format version": (_set(["format"], "studio-calibration/9"), None, "format"),
    "units mm": (_set(["units"], "mm"), None, "units"),
    "no cameras": (_set(["cameras"], []), None, "cameras"),
    "cameras not a list": (_set(["cameras"], {"cam00": {}}), None, "cameras"),
    "camera not a mapping": (_set(["cameras", 4], [1, 2, 3]), "#4", None),
    "missing name": (_delete(["cameras", 4, "name"]), "#4", "name"),
    "missing K": (_delete(["cameras", 4, "K"]), "cam04", "K"),
    "missing R": (_delete(["cameras", 4, "R"]), "cam04", "R"),
    "missing t": (_delete(["cameras", 4, "t"]), "cam04", "t"),
    "missing image_size": (_delete(["cameras", 4, "image_size"]), "cam04", "image_size"),
    "K 2x3": (_set(["cameras", 4, "K"], [[1.0, 0.0, 2.0], [0.0, 1.0, 2.0]]), "cam04", "K"),
    "K of strings": (_set(["cameras", 4, "K"], [["a", "b", "c"]] * 3), "cam04", "K"),
    "K negative focal": (_set(["cameras", 4, "K"], [[-9.0, 0, 5], [0, 9.0, 5], [0, 0, 1]]),
                         "cam04", "K"),
    "K bottom row": (_set(["cameras", 4, "K"], [[9.0, 0, 5], [0, 9.0, 5], [0, 1, 1]]),
                     "cam04", "K"),
    "t of quoted numbers": (_set(["cameras", 4, "t"], ["1", "2", "3"]), "cam04", "t"),
    "t of booleans": (_set(["cameras", 4, "t"], [True, False, True]), "cam04", "t"),
    "t 4 values": (_set(["cameras", 4, "t"], [1.0, 2.0, 3.0, 4.0]), "cam04", "t"),
    "t NaN": (_set(["cameras", 4, "t"], [1.0, float("nan"), 3.0]), "cam04", "t"),
    "K infinite": (_set(["cameras", 4, "K"], [[float("inf"), 0, 5], [0, 9, 5], [0, 0, 1]]),
                   "cam04", "K"),
    "R scaled": (_scaled_rotation, "cam03", "R"),
    "R reflection": (_reflection, "cam03", "R"),
    "R not a matrix": (_set(["cameras", 4, "R"], "identity"), "cam04", "R"),
    "dist 6": (_set(["cameras", 4, "dist"], [0.0] * 6), "cam04", "dist"),
    "dist a number": (_set(["cameras", 4, "dist"], 0.1), "cam04", "dist"),
    "image_size floats": (_set(["cameras", 4, "image_size"], [1024.0, 1024.0]), "cam04",
                          "image_size"),
    "image_size negative": (_set(["cameras", 4, "image_size"], [-1, 1024]), "cam04",
                            "image_size"),
    "image_size three": (_set(["cameras", 4, "image_size"], [1, 2, 3]), "cam04", "image_size"),
    "name a list": (_set(["cameras", 4, "name"], ["cam04"]), "#4", "name"),
    "duplicate name": (_duplicate_name, "cam02", "name"),
    "unknown model": (_set(["cameras", 4, "model"], "fisheye"), "cam04", "model"),
    "mrcal model without intrinsics": (_set(["cameras", 4, "model"],
                                            "mrcal:LENSMODEL_SPLINED_STEREOGRAPHIC_order=3"),
                                       "cam04", "mrcal_intrinsics"),
    "device not a mapping": (_set(["cameras", 4, "device"], "fast"), "cam04", "device"),
    "exposure a word": (_set(["cameras", 4, "device", "exposure_us"], "fast"), "cam04",
                        "device.exposure_us"),
    "gain a boolean": (_set(["cameras", 4, "device", "gain_db"], True), "cam04",
                       "device.gain_db"),
    "pixel format a number": (_set(["cameras", 4, "device", "pixel_format"], 8), "cam04",
                              "device.pixel_format"),
    "frame rate a word": (_set(["trigger", "frame_rate_hz"], "fast"), None,
                          "trigger.frame_rate_hz"),
    "frame rate a boolean": (_set(["trigger", "frame_rate_hz"], True), None,
                             "trigger.frame_rate_hz"),
    "frame rate negative": (_set(["trigger", "frame_rate_hz"], -50.0), None,
                            "trigger.frame_rate_hz"),
    "trigger not a mapping": (_set(["trigger"], [50]), None, "trigger"),
    "world not a mapping": (_set(["world"], "z-up"), None, "world"),
}


@pytest.fixture(scope="module")
def good_dict():
    """A valid file's content as plain dicts and lists, as a user edits them."""
    return yaml.safe_load(dumps_calibration(make_studio_rig(rng=np.random.default_rng(1))))


@pytest.mark.parametrize("case", list(BAD_CASES), ids=list(BAD_CASES))
def test_bad_input_names_file_camera_and_field(tmp_path, good_dict, case):
    mutate, camera, field = BAD_CASES[case]
    d = copy.deepcopy(good_dict)
    mutate(d)
    path = tmp_path / "broken-calibration.yaml"
    path.write_text(yaml.dump(d, Dumper=_DUMPER, sort_keys=False))
    with pytest.raises(FileFormatError) as info:
        read_calibration(path)
    assert_names(info.value, path, camera, field)


@pytest.mark.parametrize("text, where", [
    ("format: studio-calibration/1\ncameras:\n  - name: a\n   K: [1, 2]\n", "line 4"),
    ("format: studio-calibration/1\ncameras: [\n", "line"),
    ("\tformat: x\n", "line 1"),
])
def test_malformed_yaml_names_file_and_line(tmp_path, text, where):
    err = read_refused(read_calibration, tmp_path / "calibration.yaml", text, "not valid YAML")
    assert where in str(err)


@pytest.mark.parametrize("text", ["", "just a string\n", "- 1\n- 2\n"])
def test_not_a_mapping(tmp_path, text):
    read_refused(read_calibration, tmp_path / "calibration.yaml", text, "expected a mapping")


def test_missing_file(tmp_path):
    with pytest.raises(FileFormatError, match="file not found"):
        read_calibration(tmp_path / "nope.yaml")


def test_dict_round_trip_without_files(rig14, assert_rigs_match):
    d = rig_to_dict(rig14)
    assert_rigs_match(rig_from_dict(copy.deepcopy(d)), rig14, check_serial=True)
