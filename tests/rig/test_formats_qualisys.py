"""Qualisys (QTM) ``.qca.txt`` calibrations: the lab file of Pose2Sim's multi-person demo against
its own values and Pose2Sim's published conversion, projection against an independent reading
(bench/real_keypoints.read_qca, OpenCV), round trips and bad input."""

from __future__ import annotations

from pathlib import Path

import cv2
import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from bench.real_keypoints import read_qca
from rig.errors import FileFormatError, StudioError
from rig.formats.qualisys import (
    FLIP_YZ,
    SUBPIXELS,
    T_ATOL_M,
    dumps_qualisys,
    pose_from_qualisys,
    pose_to_qualisys,
    read_qualisys,
    write_qualisys,
)
from rig.formats.registry import detect_format, read_rig, write_rig
from rig.geometry.projection import project
from tests.fuzzing import DEFAULT, broken_bytes, case_folder, run_reader

#: the lab's file, copied with its licence from ../shared/data/real (tests/data/.../README.md)
QCA = Path(__file__).resolve().parents[1] / "data" / "pose2sim_multiperson_4cam" / "Calib.qca.txt"

#: Pose2Sim's own conversion of this calibration, as it publishes it
#: (perfanalytics/pose2sim, Pose2Sim/Demo/calibration/Calib_qualisys.toml, BSD-3-Clause): K,
#: Rodrigues rotation and translation (world -> camera, metres) per camera. Its distortions
#: are the file's divided by 64 (module doc of rig.formats.qualisys: we do not divide)
POSE2SIM = {
    "cam01": ([[1681.244873046875, 0.0, 532.97369384375], [0.0, 1681.075439453125,
                                                            948.137390140625], [0, 0, 1]],
              [1.6882754799999993, 1.0483220499999997, -0.41955852000000016],
              [0.3211048899999996, 0.9563320600000009, 2.8907130499999996],
              [-0.000721609375, 0.002187234375, 9.5e-06, 1.078125e-05]),
    "cam02": ([[1673.729614265625, 0.0, 534.494567875], [0.0, 1673.79724121875,
                                                          963.225891109375], [0, 0, 1]],
              [1.34975875, 1.5963809099999993, -1.1983285799999999],
              [-0.1115282900000002, 0.7766184800000001, 3.0675519599999994],
              [-0.000747609375, 0.00213728125, 1.51875e-05, 4.546875e-06]),
    "cam03": ([[1681.598388671875, 0.0, 513.20837403125], [0.0, 1681.509887703125,
                                                            955.005126953125], [0, 0, 1]],
              [0.8109654899999995, -2.1972129299999996, 1.3760277799999996],
              [-0.7934803899999995, 0.32283594000000126, 4.353514870000001],
              [-0.000729765625, 0.00215034375, -8.46875e-06, -8.078125e-06]),
    "cam04": ([[1675.234985359375, 0.0, 540.106201171875], [0.0, 1675.204223640625,
                                                             964.0302734375], [0, 0, 1]],
              [1.4045571699999995, -1.3887412699999993, 0.42535743000000026],
              [0.5030217200000006, 0.04894934000000085, 4.406564460000002],
              [-0.000744265625, 0.002104171875, 4.328125e-06, 3.109375e-06]),
}
#: Pose2Sim prints its values with about 16 significant digits after its own arithmetic
PUBLISHED_RTOL = 1e-12
#: Rodrigues vectors: OpenCV's conversion of our matrix against theirs
PUBLISHED_RVEC_ATOL = 1e-9
#: the same file read twice, by the suite and by the independent reader: the same arithmetic
#: up to its order (a few ulps of ~2000 px)
PROJECTION_TOL_PX = 1e-9


def test_the_files_own_values() -> None:
    rig = read_qualisys(QCA)
    assert rig.names == ["cam01", "cam02", "cam03", "cam04"]
    cam = rig["cam01"]
    assert cam.image_size == (1088, 1920)  # fov_video 0..1087 x 0..1919
    # 1/64 pixel: focalLengthU="107599.671875" centerPointV="60680.792969"
    assert cam.fx == 107599.671875 / 64 and cam.cy == 60680.792969 / 64
    assert cam.dist.tolist() == [-0.046183, 0.139983, 0.000608, 0.00069, 0.0]
    # x y z is the camera centre in the lab frame, millimetres
    np.testing.assert_allclose(cam.center_world, [1.4602323709212087, -1.9091590482454608,
                                                  1.8965058524092062], rtol=1e-15)
    assert rig.world.up == "z"
    for c in rig:  # every camera stands 1.7-2.1 m above the lab floor, around the volume
        assert 1.6 < c.center_world[2] < 2.2
        assert c.serial == c.name


def test_matches_pose2sims_published_conversion() -> None:
    rig = read_qualisys(QCA)
    for name, (K, rvec, t, dist64) in POSE2SIM.items():
        cam = rig[name]
        np.testing.assert_allclose(cam.K, K, rtol=PUBLISHED_RTOL, err_msg=name)
        np.testing.assert_allclose(cv2.Rodrigues(cam.R_cam_world)[0].ravel(), rvec,
                                   atol=PUBLISHED_RVEC_ATOL, err_msg=name)
        np.testing.assert_allclose(cam.t_cam_world, t, rtol=PUBLISHED_RTOL, err_msg=name)
        np.testing.assert_allclose(cam.dist[:4] / SUBPIXELS, dist64, rtol=PUBLISHED_RTOL,
                                   err_msg=name)


def test_projection_agrees_with_an_independent_reading() -> None:
    """The suite's rig and the README's recipe read by other code (bench.real_keypoints.read_qca,
    OpenCV's projectPoints) put the same world points on the same pixels; the capture volume's
    centre (the lab origin, on the treadmill) is in front of every camera and inside its image."""
    rig = read_qualisys(QCA)
    other = read_qca(QCA)
    g = np.linspace(-1.0, 1.0, 5)
    X = np.stack(np.meshgrid(g, g, np.linspace(0.0, 1.8, 4)), axis=-1).reshape(-1, 3)
    for cam in rig:
        K, dist, R, t = other[cam.name]
        theirs = cv2.projectPoints(X.reshape(-1, 1, 3), cv2.Rodrigues(R)[0], t, K,
                                   dist)[0].reshape(-1, 2)
        np.testing.assert_allclose(project(X, cam), theirs, rtol=0, atol=PROJECTION_TOL_PX,
                                   err_msg=cam.name)
        origin = project(np.zeros((1, 3)), cam)[0]
        assert (cam.R_cam_world @ np.zeros(3) + cam.t_cam_world)[2] > 0, cam.name
        assert 0 <= origin[0] < cam.width and 0 <= origin[1] < cam.height, (cam.name, origin)


def test_a_point_triangulated_in_one_reading_reprojects_in_the_other() -> None:
    """Project a point with the suite's rig, triangulate it back with the independent reading
    (undistort + DLT through OpenCV): the same point."""
    rig = read_qualisys(QCA)
    other = read_qca(QCA)
    X = np.array([0.3, -0.2, 1.1])
    uv = [project(X[None], cam)[0] for cam in rig]
    a, b = other["cam01"], other["cam03"]
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 100, 1e-14)
    xa = cv2.undistortPoints(uv[0].reshape(1, 1, 2), a[0], a[1], criteria=crit)
    xb = cv2.undistortPoints(uv[2].reshape(1, 1, 2), b[0], b[1], criteria=crit)
    Xh = cv2.triangulatePoints(np.hstack([a[2], a[3][:, None]]), np.hstack([b[2], b[3][:, None]]),
                               xa.reshape(2, 1), xb.reshape(2, 1))
    np.testing.assert_allclose(Xh[:3, 0] / Xh[3, 0], X, atol=1e-6)


def test_pose_conversion_is_an_exact_inverse_pair() -> None:
    rng = np.random.default_rng(0)
    for _ in range(20):
        M = cv2.Rodrigues(rng.normal(size=3))[0]
        c = rng.uniform(-5000, 5000, 3)
        R, t = pose_from_qualisys(M, c)
        M2, c2 = pose_to_qualisys(R, t)
        assert np.array_equal(M2, M)  # sign flips only
        np.testing.assert_allclose(c2, c, rtol=0, atol=1e3 * T_ATOL_M)
    assert np.array_equal(FLIP_YZ @ FLIP_YZ, np.eye(3))


def test_round_trip(tmp_path, rig14) -> None:
    path = tmp_path / "rig.qca.txt"
    write_qualisys(rig14, path)
    back = read_qualisys(path)
    assert back.names == rig14.names  # cam00 .. cam13, the rig's order
    for got, want in zip(back, rig14, strict=True):
        assert np.array_equal(got.K, want.K), got.name  # x 64 and / 64: exact
        assert np.array_equal(got.dist, want.dist), got.name
        assert np.array_equal(got.R_cam_world, want.R_cam_world), got.name
        np.testing.assert_allclose(got.t_cam_world, want.t_cam_world, rtol=0, atol=T_ATOL_M)


def test_round_trip_of_the_lab_file_keeps_its_attributes(tmp_path) -> None:
    rig = read_qualisys(QCA)
    write_qualisys(rig, tmp_path / "a.qca.txt")
    again = read_qualisys(tmp_path / "a.qca.txt")
    for got, want in zip(again, rig, strict=True):
        assert got.extra == want.extra  # avg-residual, fov_marker, focallength, ...
        assert np.array_equal(got.K, want.K) and np.array_equal(got.dist, want.dist)
        np.testing.assert_allclose(got.t_cam_world, want.t_cam_world, rtol=0, atol=T_ATOL_M)
    assert again.extra == rig.extra
    text = (tmp_path / "a.qca.txt").read_text()
    assert 'avg-residual="0.402000"' in text and "<fov_marker_max " in text


def test_through_the_registry_and_the_studio_format(tmp_path) -> None:
    assert detect_format(QCA) == "qualisys"
    (tmp_path / "lab.xml").write_text(QCA.read_text())  # a QTM export named .xml
    assert detect_format(tmp_path / "lab.xml") == "qualisys"
    rig = read_rig(QCA)
    write_rig(rig, tmp_path / "calibration.yaml", "studio")
    back = read_rig(tmp_path / "calibration.yaml")
    write_rig(back, tmp_path / "again.qca.txt", "qualisys")
    again = read_rig(tmp_path / "again.qca.txt")
    for got, want in zip(again, rig, strict=True):
        assert np.array_equal(got.K, want.K) and got.extra == want.extra


def test_what_the_format_cannot_hold(rig14, distorted) -> None:
    skewed = rig14.copy()
    skewed[0].K[0, 1] = 0.5
    with pytest.raises(StudioError, match="skew"):
        dumps_qualisys(skewed)
    with pytest.raises(StudioError, match="k1 k2 p1 p2 k3"):
        dumps_qualisys(distorted(rig14, 8, np.random.default_rng(0)))
    four = distorted(rig14, 4, np.random.default_rng(0))
    back_text = dumps_qualisys(four)  # four coefficients: k3 = 0, the same lens
    assert 'radialDistortion3="0.0"' in back_text


def _edit(tmp_path, old: str, new: str, count: int = 1) -> Path:
    text = QCA.read_text()
    assert old in text
    path = tmp_path / "bad.qca.txt"
    path.write_text(text.replace(old, new, count))
    return path


@pytest.mark.parametrize(("old", "new", "camera", "field", "match"), [
    ('focalLengthU="107599.671875"', 'focalLengthU="big"', "cam01", "intrinsic.focalLengthU",
     "number"),
    ('focalLengthU="107599.671875"', "", "cam01", "intrinsic.focalLengthU", "no 'focalLengthU'"),
    ('r11="0.5536380477336265"', 'r11="0.9"', "cam01", "transform", "not a rotation"),
    ('skew="0.000000"', 'skew="3.0"', "cam01", "intrinsic.skew", "skew"),
    ('viewrotation="0"', 'viewrotation="90"', "cam01", "viewrotation", "rotated"),
    ('serial="cam02"', 'serial="cam01"', "cam01", "serial", "more than once"),
    ('<fov_video bottom="1919"', '<fov_video bottom="-5"', "cam01", "fov_video", "left <= right"),
    ('x="1460.2323709212087"', 'x="nan"', "cam01", "transform.x", "NaN"),
])
def test_bad_input_names_the_camera_and_field(tmp_path, old, new, camera, field, match) -> None:
    with pytest.raises(FileFormatError, match=match) as err:
        read_qualisys(_edit(tmp_path, old, new))
    assert err.value.camera == camera and err.value.field == field
    assert "bad.qca.txt" in str(err.value)


def test_refuses_entities_and_broken_xml(tmp_path) -> None:
    bomb = tmp_path / "bomb.qca.txt"
    bomb.write_text('<?xml version="1.0"?><!DOCTYPE c [<!ENTITY a "aaaa">]>'
                    "<calibration><cameras>&a;</cameras></calibration>")
    with pytest.raises(FileFormatError, match="document type"):
        read_qualisys(bomb)
    cut = tmp_path / "cut.qca.txt"
    cut.write_text(QCA.read_text()[:1000])
    with pytest.raises(FileFormatError, match="well-formed"):
        read_qualisys(cut)
    other = tmp_path / "other.qca.txt"
    other.write_text("<opencv_storage/>")
    with pytest.raises(FileFormatError, match="<calibration>"):
        read_qualisys(other)


@DEFAULT
@given(data=st.data())
def test_fuzz_qualisys(tmp_path_factory, data) -> None:
    """Broken copies of the lab file: a rig or one line naming the file, nothing written."""
    case = data.draw(broken_bytes(QCA.read_bytes()), label="file")
    with case_folder(tmp_path_factory.getbasetemp() / "fuzz_qualisys") as folder:
        path = folder / "c.qca.txt"
        path.write_bytes(case)
        msg = run_reader(lambda: read_qualisys(path))
        assert msg is None or str(path) in msg, msg
