"""Skeletool .calibration (DeepCap / DynaCap camera files): round trip, the dataset layout
projected by its own 4x4 matrices, millimetres, and bad input."""

from __future__ import annotations

import numpy as np
import pytest

from rig.errors import FileFormatError
from rig.formats.skeletool import HEADER, dumps_skeletool, read_skeletool, write_skeletool
from rig.geometry.projection import project
from rig.geometry.rotations import is_rotation
from tests.rig.format_errors import assert_names, read_refused, write_refused

#: t_mm = 1000 t_m then t_m = t_mm / 1000: two roundings of half an ulp each
RTOL_MM = 2.3e-16
#: our projection vs the 4x4 matrices of the file applied by hand (float64)
PROJECTION_TOL_PX = 1e-9

# Two cameras in the layout of the datasets' files (float32 values printed with ~7 digits).
DATASET_FILE = """Skeletool Camera Calibration File V1.0
name          0
  sensor      14.1864 10.3776
  size        1024 1024
  animated    0
  intrinsic   1497.693 0 511.704 0 0 1497.103 513.394 0 0 0 1 0 0 0 0 1
  extrinsic   0.9650164 0.00488022 0.262144 -562.8666 -0.004488356 -0.9993728 0.0351275 1398.138 0.262151 -0.03507521 -0.9643893 3852.623 0 0 0 1
  radial      0
name          1
  sensor      14.1864 10.3776
  size        1024 1024
  animated    0
  intrinsic   1430.12 0 509.5 0 0 1431.7 515.25 0 0 0 1 0 0 0 0 1
  extrinsic   -0.453446 -0.3859819 -0.8033708 703.8229 0.6526945 -0.7576083 -0.004404724 150.761 -0.6069403 -0.5263531 0.5954627 4868.044 0 0 0 1
  radial      0
"""  # noqa: E501


def test_round_trip(tmp_path, rig14_dist, assert_rigs_match):
    path = tmp_path / "cameras.calibration"
    write_skeletool(rig14_dist, path)
    back = read_skeletool(path)
    # K, dist and R are written with repr(): exact; t goes through millimetres
    assert_rigs_match(back, rig14_dist, rtol=RTOL_MM, R_atol=0.0)
    for got, want in zip(back, rig14_dist, strict=True):
        assert np.array_equal(got.K, want.K) and np.array_equal(got.dist, want.dist)


def test_order_is_kept(tmp_path, rig14_underscore):
    write_skeletool(rig14_underscore, tmp_path / "c.calibration")
    assert read_skeletool(tmp_path / "c.calibration").names == [f"cam_{i}" for i in range(14)]


def test_layout_and_units(rig14):
    # the extended form; the standard form: tests/rig/test_formats_skeletool_standard.py
    text = dumps_skeletool(rig14, extended=True)
    lines = text.splitlines()
    assert lines[0] == HEADER
    assert [ln.split()[0] for ln in lines[1:9]] == [
        "name", "sensor", "size", "animated", "intrinsic", "extrinsic", "radial", "distortion"]
    extrinsic = np.array([float(v) for v in lines[6].split()[1:]]).reshape(4, 4)  # row-major
    np.testing.assert_allclose(extrinsic[:3, 3], 1000.0 * rig14[0].t_cam_world, rtol=RTOL_MM)
    assert np.array_equal(extrinsic[:3, :3], rig14[0].R_cam_world)
    intrinsic = np.array([float(v) for v in lines[5].split()[1:]]).reshape(4, 4)
    assert np.array_equal(intrinsic[:3, :3], rig14[0].K)
    assert float(lines[7].split()[1]) == rig14[0].dist[0]  # radial = k1


def test_radial_only_camera_has_the_plain_dataset_layout(rig14):
    rig = rig14.subset(["cam00"])
    rig.cameras[0].dist = np.array([-0.05, 0.0, 0.0, 0.0, 0.0])
    assert [ln.split()[0] for ln in dumps_skeletool(rig).splitlines()[1:]] == [
        "name", "sensor", "size", "animated", "intrinsic", "extrinsic", "radial"]


def test_reads_the_dataset_layout(tmp_path):
    path = tmp_path / "cameras.calibration"
    path.write_text(DATASET_FILE)
    rig = read_skeletool(path)
    assert rig.names == ["0", "1"]
    cam = rig[0]
    assert cam.image_size == (1024, 1024)
    assert cam.K.tolist() == [[1497.693, 0, 511.704], [0, 1497.103, 513.394], [0, 0, 1]]
    assert cam.dist.tolist() == [0.0] * 5
    assert cam.extra["sensor_size_mm"] == [14.1864, 10.3776]
    np.testing.assert_allclose(cam.t_cam_world, [-0.5628666, 1.398138, 3.852623], rtol=1e-15)
    # the file's float32 rotations are made orthonormal, so every other format accepts them
    assert all(is_rotation(c.R_cam_world, tol=1e-12) for c in rig)


def test_projection_matches_the_files_own_matrices(tmp_path):
    path = tmp_path / "cameras.calibration"
    path.write_text(DATASET_FILE)
    rig = read_skeletool(path)
    blocks = DATASET_FILE.split("name")[1:]
    X_m = np.random.default_rng(0).uniform(-0.8, 0.8, (100, 3)) + [0.0, 0.0, 1.0]  # (N, 3)
    for cam, block in zip(rig, blocks, strict=True):
        rows = {ln.split()[0]: ln.split()[1:] for ln in block.splitlines()[1:] if ln.strip()}
        intrinsic = np.array(rows["intrinsic"], dtype=float).reshape(4, 4)
        extrinsic = np.array(rows["extrinsic"], dtype=float).reshape(4, 4)
        # the file's rotation is not exactly orthonormal: project with the one we keep
        extrinsic[:3, :3] = cam.R_cam_world
        p = (intrinsic @ extrinsic @ np.c_[1000.0 * X_m, np.ones(len(X_m))].T).T  # (N, 4), mm
        np.testing.assert_allclose(p[:, :2] / p[:, 2:3], project(X_m, cam), rtol=0,
                                   atol=PROJECTION_TOL_PX)


def test_unknown_lines_are_kept(tmp_path):
    path = tmp_path / "c.calibration"
    path.write_text(DATASET_FILE.replace("  radial      0\nname          1",
                                         "  radial      0\n  skeletool   2 3\nname          1"))
    rig = read_skeletool(path)
    assert rig[0].extra["skeletool_extra"] == {"skeletool": "2 3"}
    write_skeletool(rig, tmp_path / "again.calibration", extended=True)
    assert "  skeletool   2 3\n" in (tmp_path / "again.calibration").read_text()
    assert "skeletool_extra" not in read_skeletool(tmp_path / "again.calibration")[1].extra
    # the standard form holds only its six keys: the line lives in the side file
    write_skeletool(rig, tmp_path / "standard.calibration")
    assert "skeletool   2 3" not in (tmp_path / "standard.calibration").read_text()
    back = read_skeletool(tmp_path / "standard.calibration")
    assert back[0].extra["skeletool_extra"] == {"skeletool": "2 3"}
    assert "skeletool_extra" not in back[1].extra


@pytest.mark.parametrize("name", ["cam 0", ""])
def test_names_with_white_space_refused(tmp_path, rig14, name):
    rig = rig14.subset(["cam00"])
    rig.cameras[0].name = name
    write_refused(write_skeletool, rig, tmp_path / "c.calibration", "white space")


# ----------------------------------------------------------------------------------------------
# bad input
def _line(camera: int, key: str) -> str:
    """The text of the ``key`` line of camera block ``camera`` in DATASET_FILE."""
    block = DATASET_FILE.split("name          ")[camera + 1]
    return next(ln for ln in block.splitlines() if ln.split()[:1] == [key])


BAD = {
    # case: (old text, new text, camera named, field named)
    "header": (HEADER, "Skeletool Camera Calibration File V2.0", None, "header"),
    "missing intrinsic": (_line(1, "intrinsic") + "\n", "", "1", "intrinsic"),
    "missing extrinsic": (_line(1, "extrinsic") + "\n", "", "1", "extrinsic"),
    "missing size": (_line(1, "size") + "\n", "", "1", "size"),
    "intrinsic 15 numbers": (_line(1, "intrinsic"), _line(1, "intrinsic")[:-2], "1",
                             "intrinsic"),
    "intrinsic word": (_line(1, "intrinsic"), _line(1, "intrinsic").replace("1430.12", "f"),
                       "1", "intrinsic"),
    "intrinsic NaN": (_line(1, "intrinsic"), _line(1, "intrinsic").replace("1430.12", "nan"),
                      "1", "intrinsic"),
    "intrinsic last column": (_line(1, "intrinsic"), _line(1, "intrinsic").replace(
        "509.5 0", "509.5 7"), "1", "intrinsic"),
    "intrinsic negative focal": (_line(1, "intrinsic"), _line(1, "intrinsic").replace(
        "1430.12", "-1430.12"), "1", "intrinsic"),
    "extrinsic not a rotation": (_line(1, "extrinsic"), _line(1, "extrinsic").replace(
        "-0.453446", "-0.9"), "1", "extrinsic"),
    "extrinsic last row": (_line(1, "extrinsic"), _line(1, "extrinsic")[:-1] + "2", "1",
                           "extrinsic"),
    "extrinsic infinite": (_line(1, "extrinsic"), _line(1, "extrinsic").replace(
        "703.8229", "inf"), "1", "extrinsic"),
    "size float": (_line(1, "size"), "  size        1024.5 1024", "1", "size"),
    "radial two numbers": (_line(1, "radial"), "  radial      0 1", "1", "radial"),
    "animated": (_line(1, "animated"), "  animated    1", "1", "animated"),
    "fisheye": (_line(1, "radial"), _line(1, "radial") + "\n  polynomial  3 1 2 3", "1",
                "polynomial"),
    "field twice": (_line(1, "radial"), _line(1, "radial") + "\n  radial 0", "1", "radial"),
    "distortion length 6": (_line(1, "radial"), _line(1, "radial") + "\n  distortion 0 0 0 0 0 0",
                            "1", "distortion"),
    "distortion disagrees with radial": (_line(1, "radial"), _line(1, "radial")
                                         + "\n  distortion 0.1 0 0 0 0", "1", "distortion"),
    "duplicate name": ("name          1", "name          0", "0", "name"),
    "name two words": ("name          1", "name          cam 1", "#1", "name"),
    "field before any camera": (HEADER, HEADER + "\n  size 10 10", None, "size"),
}


@pytest.mark.parametrize("case", list(BAD), ids=list(BAD))
def test_bad_input_names_file_camera_and_field(tmp_path, case):
    old, new, camera, field = BAD[case]
    assert old in DATASET_FILE
    path = tmp_path / "broken.calibration"
    i = DATASET_FILE.rindex(old)  # the last camera's line where both cameras have it
    path.write_text(DATASET_FILE[:i] + new + DATASET_FILE[i + len(old):])
    with pytest.raises(FileFormatError) as info:
        read_skeletool(path)
    assert_names(info.value, path, camera, field)


@pytest.mark.parametrize("text", ["", HEADER + "\n"])
def test_empty_files(tmp_path, text):
    read_refused(read_skeletool, tmp_path / "c.calibration", text, "first line|no cameras")


def test_missing_file(tmp_path):
    with pytest.raises(FileFormatError, match="file not found"):
        read_skeletool(tmp_path / "none.calibration")
