"""OpenCV FileStorage rig files: exact round trip, OpenCV opens them, order, bad input."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from rig.camera import Camera
from rig.errors import FileFormatError, StudioError
from rig.formats.opencv import FORMAT, read_opencv, write_opencv
from tests.rig.format_errors import assert_names, read_refused, write_refused


@pytest.mark.parametrize("suffix", [".yml", ".xml"])
def test_round_trip_is_exact(tmp_path, rig14_dist, suffix, assert_rigs_match):
    path = tmp_path / f"rig{suffix}"
    write_opencv(rig14_dist, path)
    back = read_opencv(path)
    # OpenCV writes doubles with 17 significant digits: every value reads back bit for bit
    assert_rigs_match(back, rig14_dist, check_serial=True)
    assert back.world == rig14_dist.world
    assert back.trigger == rig14_dist.trigger


def test_opencv_itself_reads_the_file(tmp_path, rig14):
    path = tmp_path / "rig.yml"
    write_opencv(rig14, path)
    assert path.read_text().startswith("%YAML")
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    try:
        assert fs.getNode("format").string() == FORMAT
        cams = fs.getNode("cameras")
        assert cams.size() == 14
        for i, cam in enumerate(rig14):
            node = cams.at(i)
            assert node.getNode("name").string() == cam.name
            assert int(node.getNode("image_width").real()) == cam.width
            assert np.array_equal(node.getNode("camera_matrix").mat(), cam.K)
            assert np.array_equal(node.getNode("distortion_coefficients").mat().ravel(), cam.dist)
            assert np.array_equal(node.getNode("R").mat(), cam.R_cam_world)
            assert node.getNode("T").mat().shape == (3, 1)
            assert np.array_equal(node.getNode("T").mat().ravel(), cam.t_cam_world)
    finally:
        fs.release()


def test_awkward_doubles_survive_exactly(tmp_path, rig14):
    rig = rig14.subset(["cam00", "cam01"])
    awkward = [5e-324, 1.0 / 3.0, np.pi * 1e-300, -2.0 ** -40, 1e300]  # subnormal, repeating...
    rig.cameras[0].dist = np.array(awkward)
    rig.cameras[1].t_cam_world = np.array([np.nextafter(1.0, 2.0), -0.1, 1e-17])
    write_opencv(rig, tmp_path / "rig.yml")
    back = read_opencv(tmp_path / "rig.yml")
    assert back[0].dist.tolist() == awkward
    assert back[1].t_cam_world.tolist() == rig[1].t_cam_world.tolist()


def test_order_is_kept(tmp_path, rig14_underscore):
    write_opencv(rig14_underscore, tmp_path / "rig.yml")
    assert read_opencv(tmp_path / "rig.yml").names == [f"cam_{i}" for i in range(14)]


def test_reads_a_single_camera_opencv_calibration(tmp_path):
    # the layout of OpenCV's calibration sample (OpenCV 4 header), no pose
    path = tmp_path / "left.yml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.write("image_width", 640)
    fs.write("image_height", 480)
    K = np.array([[500.0, 0.0, 319.5], [0.0, 501.0, 239.5], [0.0, 0.0, 1.0]])
    fs.write("camera_matrix", K)
    fs.write("distortion_coefficients", np.array([[0.1, -0.2, 0.001, 0.002, 0.03]]).T)
    fs.release()
    path.write_text(path.read_text().replace("%YAML 1.2", "%YAML:1.0"))
    rig = read_opencv(path)
    assert rig.names == ["left"]
    assert np.array_equal(rig[0].K, K) and rig[0].image_size == (640, 480)
    assert np.array_equal(rig[0].R_cam_world, np.eye(3))


@pytest.mark.parametrize("name", ["true", "null"])
def test_names_opencv_cannot_keep_are_refused(tmp_path, rig14, name):
    rig = rig14.subset(["cam00"])
    rig.cameras[0].name = name
    write_refused(write_opencv, rig, tmp_path / "rig.yml", "read(s)? back")


def test_refuses_non_opencv_lens(tmp_path, rig14):
    rig = rig14.subset(["cam00"])
    cam = rig.cameras[0]
    cam.model = "mrcal:LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=8_Ny=6_fov_x_deg=60"
    cam.mrcal_intrinsics = np.ones(4 + 2 * 8 * 6)
    with pytest.raises(StudioError, match="OpenCV lens model"):
        write_opencv(rig, tmp_path / "rig.yml")
    assert not (tmp_path / "rig.yml").exists()


def test_refuses_unknown_suffix(tmp_path, rig14):
    with pytest.raises(StudioError, match=".yml"):
        write_opencv(rig14, tmp_path / "rig.txt")


# ----------------------------------------------------------------------------------------------
# bad input, written with cv2.FileStorage itself so that only the content is wrong
def _entries(rig):
    return [{"name": c.name, "image_width": c.width, "image_height": c.height,
             "camera_matrix": c.K, "distortion_coefficients": c.dist.reshape(-1, 1),
             "R": c.R_cam_world, "T": c.t_cam_world.reshape(3, 1)} for c in rig]


def _write_storage(path, entries, top=None):
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    for key, value in (top or {"format": FORMAT}).items():
        fs.write(key, value)
    fs.startWriteStruct("cameras", cv2.FILE_NODE_SEQ)
    for entry in entries:
        fs.startWriteStruct("", cv2.FILE_NODE_MAP)
        for key, value in entry.items():
            fs.write(key, value)
        fs.endWriteStruct()
    fs.endWriteStruct()
    fs.release()


def _reflect(R):
    return R * np.array([[1.0], [1.0], [-1.0]])


BAD = {
    # case: (camera index, key, new value or None to delete, camera named, field named)
    "missing camera_matrix": (3, "camera_matrix", None, "cam03", "camera_matrix"),
    "missing R": (3, "R", None, "cam03", "R"),
    "missing T": (3, "T", None, "cam03", "T"),
    "missing image_width": (3, "image_width", None, "cam03", "image_width"),
    "missing name": (3, "name", None, "#3", "name"),
    "name a number": (3, "name", 12, "#3", "name"),
    "width a string": (3, "image_width", "wide", "cam03", "image_width"),
    "width a real": (3, "image_width", 1024.5, "cam03", "image_width"),
    "K 2x3": (3, "camera_matrix", np.ones((2, 3)), "cam03", "camera_matrix"),
    "K a string": (3, "camera_matrix", "eye", "cam03", "camera_matrix"),
    "K NaN": (3, "camera_matrix", np.array([[np.nan, 0, 1], [0, 1, 1], [0, 0, 1]]), "cam03",
              "camera_matrix"),
    "K skewed bottom row": (3, "camera_matrix", np.array([[9.0, 0, 1], [0, 9, 1], [1, 0, 1]]),
                            "cam03", "camera_matrix"),
    "T 4x1": (3, "T", np.ones((4, 1)), "cam03", "T"),
    "T infinite": (3, "T", np.array([[0.0], [np.inf], [1.0]]), "cam03", "T"),
    "R 3x4": (3, "R", np.ones((3, 4)), "cam03", "R"),
    "R scaled": (3, "R", "scaled", "cam03", "R"),
    "R reflection": (3, "R", "reflect", "cam03", "R"),
    "dist 6": (3, "distortion_coefficients", np.zeros((6, 1)), "cam03",
               "distortion_coefficients"),
    "dist 2x5": (3, "distortion_coefficients", np.zeros((2, 5)), "cam03",
                 "distortion_coefficients"),
    "duplicate name": (3, "name", "cam01", "cam01", "name"),
}


@pytest.mark.parametrize("case", list(BAD), ids=list(BAD))
def test_bad_input_names_file_camera_and_field(tmp_path, rig14, case):
    index, key, value, camera, field = BAD[case]
    entries = _entries(rig14)
    if value is None:
        del entries[index][key]
    elif isinstance(value, str) and value in ("scaled", "reflect"):
        R = entries[index]["R"]
        entries[index]["R"] = 1.1 * R if value == "scaled" else _reflect(R)
    else:
        entries[index][key] = value
    path = tmp_path / "broken.yml"
    _write_storage(path, entries)
    with pytest.raises(FileFormatError) as info:
        read_opencv(path)
    assert_names(info.value, path, camera, field)


@pytest.mark.parametrize("top, field", [
    ({"format": "studio-opencv/7"}, "format"),
    ({"format": FORMAT, "units": "mm"}, "units"),
    ({"format": FORMAT, "camera_count": 13}, "camera_count"),
    ({"format": FORMAT, "world": "z up"}, "world"),
    ({"format": FORMAT, "trigger": 50.0}, "trigger"),
])
def test_bad_top_level_fields(tmp_path, rig14, top, field):
    path = tmp_path / "broken.yml"
    _write_storage(path, _entries(rig14), top=top)
    with pytest.raises(FileFormatError) as info:
        read_opencv(path)
    assert info.value.field == field and str(path) in str(info.value)


@pytest.mark.parametrize("text, message", [
    ("%YAML:1.0\n---\ncameras: [ {name: a,\n", "cannot parse"),
    ("", "empty"),
    ("%YAML:1.0\n---\nformat: studio-opencv/1\n", "missing required field"),
    ("%YAML:1.0\n---\ncameras: []\n", "non-empty sequence"),
])
def test_malformed_files(tmp_path, text, message):
    read_refused(read_opencv, tmp_path / "broken.yml", text, message)


def test_missing_file(tmp_path):
    with pytest.raises(FileFormatError, match="file not found"):
        read_opencv(tmp_path / "nope.yml")


def test_plain_sequences_accepted_for_vectors(tmp_path, rig14):
    entries = _entries(rig14.subset(["cam00"]))
    path = tmp_path / "seq.yml"
    fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_WRITE)
    fs.startWriteStruct("cameras", cv2.FILE_NODE_SEQ)
    fs.startWriteStruct("", cv2.FILE_NODE_MAP)
    for key, value in entries[0].items():
        if key == "T":
            fs.startWriteStruct("T", cv2.FILE_NODE_SEQ | cv2.FILE_NODE_FLOW)
            for v in value.ravel():
                fs.write("", float(v))
            fs.endWriteStruct()
        else:
            fs.write(key, value)
    fs.endWriteStruct()
    fs.endWriteStruct()
    fs.release()
    cam: Camera = read_opencv(path)[0]
    assert np.array_equal(cam.t_cam_world, rig14[0].t_cam_world)
