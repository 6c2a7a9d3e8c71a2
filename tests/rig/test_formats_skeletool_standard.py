"""The standard Skeletool .calibration that the field's readers open, checked by an independent
strict reader; its side file; the projection error of the one radial term it holds.

The strict reader below is written from the format's public description and from how its
users read it, not from rig.formats.skeletool:

- the first line is exactly ``Skeletool Camera Calibration File V1.0``;
- then one block of seven lines per camera: ``name i`` with i = 0 .. N-1 in order, then
  ``sensor`` (2 numbers, mm), ``size`` (2 integers, px), ``animated`` (0), ``intrinsic`` and
  ``extrinsic`` (16 numbers each, a row-major 4x4: ``[[K, 0], [0, 1]]`` and
  ``[[R, t], [0, 0, 0, 1]]`` world -> camera with t in millimetres), ``radial`` (1 number);
- every line ends in CRLF, as the datasets ship them: Skeletool's C++ loader reads a line up to
  LF and drops its last character on Linux;
- the Python readers of MPI-INF-3DHP open the file in text mode (CRLF becomes LF), take lines
  ``7 i + 5`` and ``7 i + 6`` and parse ``line[11:-2]``; another asserts the six keys in order
  and ``int(name) == i``.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from rig.cli.main import main
from rig.errors import FileFormatError, StudioError
from rig.formats.registry import read_rig, write_rig
from rig.formats.skeletool import (
    dumps_skeletool,
    fit_radial,
    read_skeletool,
    side_file_path,
    write_skeletool,
)
from rig.formats.studio import read_calibration, write_calibration
from rig.geometry.projection import project

HEADER = "Skeletool Camera Calibration File V1.0"
KEYS = ["sensor", "size", "animated", "intrinsic", "extrinsic", "radial"]
COUNTS = {"sensor": 2, "size": 2, "animated": 1, "intrinsic": 16, "extrinsic": 16, "radial": 1}
#: t_mm = 1000 t_m: one rounding of half an ulp (and one more for the reader's division)
RTOL_MM = 2.3e-16
#: the strict reader's pinhole + radial projection in millimetres against the suite's in metres,
#: both float64, same lens: rounding only (1e-9 px is ~1e6 ulp of a 1000 px coordinate)
PROJECTION_TOL_PX = 1e-9
#: a point anywhere in the image against the largest error on the fit's 33 x 33 grid: the error
#: grows smoothly towards the corners, which the grid holds; 2 % covers the cells in between
GRID_MARGIN = 0.02


# ----------------------------------------------------------------------------------------------
# the independent strict reader
def strict_read(path: Path) -> list[dict]:
    """The cameras of a standard ``.calibration`` as its public readers see them; an
    AssertionError for anything one of them would not accept."""
    data = path.read_bytes()
    assert data.endswith(b"\r\n"), "the last line must end in CRLF"
    lines = data.split(b"\r\n")[:-1]
    assert not any(b"\n" in ln or b"\r" in ln for ln in lines), "a line ending other than CRLF"
    text = [ln.decode("ascii") for ln in lines]
    assert text[0] == HEADER
    assert len(text) > 1 and (len(text) - 1) % 7 == 0, "blocks of 7 lines per camera"
    cameras = []
    for i in range((len(text) - 1) // 7):
        block = text[1 + 7 * i: 8 + 7 * i]
        assert block[0].split() == ["name", str(i)], f"camera {i}: {block[0]!r}"
        assert [ln.split()[0] for ln in block[1:]] == KEYS, f"camera {i}: keys"
        values = {}
        for key, ln in zip(KEYS, block[1:], strict=True):
            tokens = ln.split()[1:]
            assert len(tokens) == COUNTS[key], f"camera {i}: {key}"
            values[key] = [float(t) for t in tokens]
            assert np.all(np.isfinite(values[key]))
        width, height = values["size"]
        assert width == int(width) > 0 and height == int(height) > 0
        assert values["animated"] == [0.0]
        intrinsic = np.array(values["intrinsic"]).reshape(4, 4)  # row-major
        assert np.all(intrinsic[:3, 3] == 0) and intrinsic[3].tolist() == [0, 0, 0, 1]
        K = intrinsic[:3, :3]
        assert K[1, 0] == K[2, 0] == K[2, 1] == 0 and K[2, 2] == 1 and K[0, 0] > 0 < K[1, 1]
        extrinsic = np.array(values["extrinsic"]).reshape(4, 4)
        assert extrinsic[3].tolist() == [0, 0, 0, 1]
        R = extrinsic[:3, :3]
        assert np.abs(R.T @ R - np.eye(3)).max() < 1e-12 and abs(np.linalg.det(R) - 1) < 1e-12
        cameras.append({"size": (int(width), int(height)), "K": K, "R": R,
                        "t_mm": extrinsic[:3, 3], "radial": values["radial"][0],
                        "intrinsic": intrinsic, "extrinsic": extrinsic})
    # Skeletool's C++ loader on Linux: getline up to LF, then the last character dropped
    for raw in data.split(b"\n")[:-1]:
        assert raw.endswith(b"\r"), "the C++ loader would drop a character of the line"
    # the MPI-INF-3DHP Python readers: text mode, fixed lines, columns [11:-2]
    with open(path, encoding="ascii") as fh:
        content = fh.readlines()
    for i, cam in enumerate(cameras):
        for offset, key in ((5, "intrinsic"), (6, "extrinsic")):
            line = content[7 * i + offset]
            assert line[:11] == f"  {key}"
            matrix = np.array([float(s) for s in line[11:-2].split()]).reshape(4, 4)
            assert np.array_equal(matrix, cam[key]), f"camera {i}: {key}[11:-2]"
    return cameras


def strict_project(cam: dict, X_world_m: np.ndarray) -> np.ndarray:
    """(N, 3) world points in metres -> (N, 2) pixels through a strictly read camera: the 4x4
    matrices in millimetres, ``radial`` as ``x (1 + k r^2)`` on normalised coordinates."""
    X_cam_mm = (1000.0 * X_world_m) @ cam["R"].T + cam["t_mm"]  # (N, 3)
    xy = X_cam_mm[:, :2] / X_cam_mm[:, 2:3]  # (N, 2)
    xy = xy * (1.0 + cam["radial"] * np.sum(xy * xy, axis=1, keepdims=True))
    return xy @ cam["K"][:2, :2].T + cam["K"][:2, 2]


def points_in_view(cam, rng: np.random.Generator, n: int = 400) -> np.ndarray:
    """(M, 3) points of the capture volume that land inside ``cam``'s image (M <= n)."""
    X = rng.uniform([-1.5, -1.5, 0.0], [1.5, 1.5, 2.2], (n, 3))  # (n, 3) m, z up
    uv = project(X, cam)
    inside = np.all((uv >= 0) & (uv <= np.array(cam.image_size) - 1), axis=1)
    assert inside.sum() > n // 4
    return X[inside]


def radial_only(rig):
    out = rig.copy()
    for cam in out:
        cam.dist = np.array([cam.dist[0], 0.0, 0.0, 0.0, 0.0])
    return out


# ----------------------------------------------------------------------------------------------
# the export against the strict reader
def test_export_is_the_standard_form(tmp_path, rig14_dist):
    rig = rig14_dist
    path = tmp_path / "cameras.calibration"
    write_skeletool(rig, path)
    cams = strict_read(path)
    assert len(cams) == 14
    for got, want in zip(cams, rig, strict=True):
        assert got["size"] == want.image_size
        assert np.array_equal(got["K"], want.K) and np.array_equal(got["R"], want.R_cam_world)
        np.testing.assert_allclose(got["t_mm"], 1000.0 * want.t_cam_world, rtol=RTOL_MM)
        assert got["radial"] == fit_radial(want).k1


def test_radial_only_lens_writes_its_own_k1(tmp_path, rig14):
    rig = radial_only(rig14)
    write_skeletool(rig, tmp_path / "c.calibration")
    cams = strict_read(tmp_path / "c.calibration")
    assert [c["radial"] for c in cams] == [cam.dist[0] for cam in rig]


def test_projection_through_the_strict_reader(tmp_path, rig14_dist):
    rng = np.random.default_rng(7)
    # a lens the standard form holds: the same pixels up to rounding
    exact = radial_only(rig14_dist)
    write_skeletool(exact, tmp_path / "exact.calibration", side_file=False)
    for cam, strict in zip(exact, strict_read(tmp_path / "exact.calibration"), strict=True):
        X = points_in_view(cam, rng)
        np.testing.assert_allclose(strict_project(strict, X), project(X, cam), rtol=0,
                                   atol=PROJECTION_TOL_PX, err_msg=cam.name)
    # more distortion terms: off by the dropped terms only, as fit_radial measures them
    write_skeletool(rig14_dist, tmp_path / "full.calibration", side_file=False)
    for cam, strict in zip(rig14_dist, strict_read(tmp_path / "full.calibration"), strict=True):
        X = points_in_view(cam, rng)
        err_px = np.linalg.norm(strict_project(strict, X) - project(X, cam), axis=1)  # (M,)
        assert err_px.max() <= fit_radial(cam).max_px * (1 + GRID_MARGIN), cam.name


def test_registry_and_rig_convert_write_the_standard_form(capsys, tmp_path, rig14):
    write_rig(rig14, tmp_path / "registry.calibration", "skeletool")  # studio calibrate --export
    assert len(strict_read(tmp_path / "registry.calibration")) == 14
    write_calibration(rig14, tmp_path / "calibration.yaml")
    out = tmp_path / "out.calibration"
    assert main(["rig", "convert", str(tmp_path / "calibration.yaml"), "-o", str(out),
                 "--to", "skeletool"]) == 0
    capsys.readouterr()
    assert len(strict_read(out)) == 14
    assert read_rig(side_file_path(out)).names == rig14.names  # a calibration.yaml itself


def test_extended_form_is_not_the_standard_form(tmp_path, rig14):
    (tmp_path / "e.calibration").write_text(dumps_skeletool(rig14, extended=True), newline="")
    with pytest.raises(AssertionError):  # the suite's names, and a distortion line
        strict_read(tmp_path / "e.calibration")


# ----------------------------------------------------------------------------------------------
# the side file
def test_standard_file_and_side_file_round_trip_exactly(tmp_path, rig14_dist, assert_rigs_match):
    rig = rig14_dist.copy()
    for i, cam in enumerate(rig):
        cam.name = f"cam_{i}"  # string order would put cam_10 before cam_2
    path = tmp_path / "cameras.calibration"
    write_skeletool(rig, path)
    assert side_file_path(path) == tmp_path / "cameras.calibration.yaml"
    back = read_skeletool(path)
    assert back.names == [f"cam_{i}" for i in range(14)]
    assert_rigs_match(back, rig, rtol=0.0, R_atol=0.0, check_serial=True)
    assert back.world == rig.world and back.trigger == rig.trigger


def test_standard_file_alone(tmp_path, rig14):
    path = tmp_path / "cameras.calibration"
    write_skeletool(rig14, path, side_file=False)
    assert not side_file_path(path).exists()
    back = read_skeletool(path)
    assert back.names == [str(i) for i in range(14)]
    for got, want in zip(back, rig14, strict=True):
        assert np.array_equal(got.K, want.K) and np.array_equal(got.R_cam_world, want.R_cam_world)
        assert got.dist.tolist() == [fit_radial(want).k1, 0.0, 0.0, 0.0, 0.0]
    write_skeletool(rig14, path)  # the side file is there, but not wanted
    assert read_skeletool(path, side_file=False).names == back.names


def test_stale_side_file_is_refused(tmp_path, rig14):
    path = tmp_path / "cameras.calibration"
    write_skeletool(rig14, path)
    moved = rig14.copy()
    moved.cameras[3].t_cam_world = moved.cameras[3].t_cam_world + [0.0, 0.0, 0.01]
    write_skeletool(moved, path, side_file=False)  # the .calibration changes, the side file not
    with pytest.raises(FileFormatError, match="stale") as info:
        read_skeletool(path)
    err = info.value
    assert (err.path, err.camera, err.field) == (side_file_path(path), "cam03", "extrinsic")
    assert "delete cameras.calibration.yaml" in str(err)
    assert read_skeletool(path, side_file=False).names[3] == "3"
    write_skeletool(rig14.subset(["cam00", "cam01"]), path, side_file=False)
    with pytest.raises(FileFormatError, match="holds 14 cameras"):
        read_skeletool(path)


def test_broken_side_file_names_itself(tmp_path, rig14):
    path = tmp_path / "cameras.calibration"
    write_skeletool(rig14, path)
    side = side_file_path(path)
    side.write_text(side.read_text().replace("units: metres", "units: inches"))
    with pytest.raises(FileFormatError, match="the side file of cameras.calibration") as info:
        read_skeletool(path)
    assert info.value.path == side and info.value.field == "units"


def test_side_file_agrees_with_a_float32_resave(tmp_path, rig14):
    """Skeletool's own writer re-saves the file as float32 (9 digits): still its side file."""
    path = tmp_path / "cameras.calibration"
    write_skeletool(rig14, path)
    lines = path.read_bytes().decode().split("\r\n")
    resaved = [" ".join([ln.split()[0]] + [f"{np.float32(v):.9g}" for v in ln.split()[1:]])
               if ln.split()[:1] in (["intrinsic"], ["extrinsic"], ["radial"]) else ln
               for ln in lines]
    path.write_bytes("\r\n".join(resaved).encode())
    assert read_skeletool(path).names == rig14.names


def test_refused_camera_writes_nothing(tmp_path, rig14):
    rig = rig14.copy()
    rig.cameras[5].model = "mrcal:LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=8_Ny=6_fov_x_deg=60"
    rig.cameras[5].mrcal_intrinsics = np.ones(4 + 2 * 8 * 6)
    with pytest.raises(StudioError, match="cam05"):
        write_skeletool(rig, tmp_path / "c.calibration")
    assert list(tmp_path.iterdir()) == []


# ----------------------------------------------------------------------------------------------
# reading every form
def test_reads_lf_and_crlf_of_both_forms(tmp_path, rig14, assert_rigs_match):
    standard = rig14.copy()  # what the standard form alone holds: names 0..N-1, one k1
    for i, cam in enumerate(standard):
        cam.name = str(i)
        cam.dist = np.array([fit_radial(rig14[i]).k1, 0.0, 0.0, 0.0, 0.0])
    for extended, want in ((False, standard), (True, rig14)):
        text = dumps_skeletool(rig14, extended=extended)
        for eol in ("\r\n", "\n"):  # no side file here
            path = tmp_path / f"{'extended' if extended else 'standard'}{len(eol)}.calibration"
            path.write_bytes(text.replace("\r\n", eol).encode())
            assert_rigs_match(read_skeletool(path), want, rtol=RTOL_MM, R_atol=0.0)


# ----------------------------------------------------------------------------------------------
# what the one radial term costs (the figures in docs/formats.md, "Distortion")
#: (coefficients, lowest RMS, highest RMS, lowest max, highest max) in px over the 14 cameras
DOC_FIGURES = [(5, 0.04, 0.21, 0.16, 1.06), (14, 0.06, 0.31, 0.19, 1.27)]


@pytest.mark.parametrize("n, rms_lo, rms_hi, max_lo, max_hi", DOC_FIGURES)
def test_documented_radial_fit_figures(rig14, distorted, n, rms_lo, rms_hi, max_lo, max_hi):
    rig = rig14 if n == 5 else distorted(rig14, n, np.random.default_rng(n))
    fits = [fit_radial(cam) for cam in rig]
    rms, worst = [f.rms_px for f in fits], [f.max_px for f in fits]
    got = (min(rms), max(rms), min(worst), max(worst))
    np.testing.assert_allclose(got, (rms_lo, rms_hi, max_lo, max_hi), rtol=0, atol=0.005)


def test_fit_beats_dropping_the_other_terms(rig14):
    for cam in rig14:
        fit = fit_radial(cam)
        truncated = cam.copy()
        truncated.dist = np.array([cam.dist[0], 0.0, 0.0, 0.0, 0.0])
        X = points_in_view(cam, np.random.default_rng(3))
        fitted = cam.copy()
        fitted.dist = np.array([fit.k1, 0.0, 0.0, 0.0, 0.0])
        err_fit = np.linalg.norm(project(X, fitted) - project(X, cam), axis=1)
        err_k1 = np.linalg.norm(project(X, truncated) - project(X, cam), axis=1)
        assert np.sqrt(np.mean(err_fit ** 2)) < np.sqrt(np.mean(err_k1 ** 2)), cam.name


def test_side_file_is_the_suites_calibration(tmp_path, rig14):
    write_skeletool(rig14, tmp_path / "c.calibration")
    assert read_calibration(tmp_path / "c.calibration.yaml").names == rig14.names
