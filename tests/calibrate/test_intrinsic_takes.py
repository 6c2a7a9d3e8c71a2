"""Intrinsics from each camera's own take (issue 15): the simulator renders one intrinsic take
per camera of the 512 px test capture's rig (16 views, the board into every part of the image,
``rig.sim.intrinsic_takes``); each lens is calibrated from its take, then the extrinsics with
the lenses held (or as priors).

- The take lenses find the true focal lengths and principal points.
- The extrinsic solve with them is at least as accurate as the one-stage solve of the same
  capture (which has 6-7 views a camera covering about a third of each image).
- ``studio calibrate --intrinsic-capture`` writes both stages into the report and says which
  one limits; ``--intrinsics`` reuses a calibration's lenses exactly.
- A video take gives the lens of the same frames as images.
- Bad input is one line naming the file or camera, exit code 2, no output.
"""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from calibrate.evaluate import compare_to_truth
from calibrate.intrinsics import calibrate_takes
from calibrate.pipeline import CalibrationConfig, calibrate_capture
from rig.boards import read_board
from rig.camera import Camera
from rig.cli.main import main
from rig.formats.studio import read_calibration, write_calibration
from rig.rig import Rig
from rig.sim.intrinsic_takes import IntrinsicTakeConfig, simulate_intrinsic_takes

#: 16 views a camera at 512 px: measured focal errors 0.000-0.135 % (the takes' own fx standard
#: deviations are 0.25-0.38 px, 0.04-0.05 %), principal points within 0.5-0.9 px
FOCAL_TOL_PCT = 0.3
PRINCIPAL_POINT_TOL_PX = 2.0
#: the grid of 4 x 3 cells reaching past the edges fills 92-98 % of the 8 x 8 coverage cells
MIN_TAKE_COVERAGE = 0.85
#: lossless luma through the video's range conversion (+-1 grey level) moves fx by
#: a few hundredths of a px
VIDEO_FOCAL_TOL_PCT = 0.05
TAKE_FRAMES, TAKE_SEED = 16, 5


@pytest.fixture(scope="module")
def truth(capture512):
    return read_calibration(capture512 / "ground_truth" / "calibration.yaml")


@pytest.fixture(scope="module")
def takes(capture512, truth, tmp_path_factory):
    root = tmp_path_factory.mktemp("takes") / "intrinsic"
    simulate_intrinsic_takes(root, truth, read_board(capture512 / "board.yaml"),
                             IntrinsicTakeConfig(n_frames=TAKE_FRAMES),
                             np.random.default_rng(TAKE_SEED))
    return root


@pytest.fixture(scope="module")
def lenses(takes, capture512):
    return calibrate_takes(takes, read_board(capture512 / "board.yaml"), CalibrationConfig(),
                           workers=1)


def run(capsys, *args) -> tuple[int, str, str]:
    code = main(["calibrate", *map(str, args)])
    out, err = capsys.readouterr()
    return code, out, err


def test_take_lenses_find_the_true_focal_lengths(lenses, truth):
    assert list(lenses) == truth.names
    for name, lens in lenses.items():
        true = truth[name]
        assert lens.kind == "take" and lens.quality.views == TAKE_FRAMES
        assert lens.quality.coverage >= MIN_TAKE_COVERAGE, (name, lens.quality.coverage)
        for est, ref in ((lens.fx, true.fx), (lens.fy, true.fy)):
            assert abs(est / ref - 1) * 100 < FOCAL_TOL_PCT, (name, est, ref)
        pp = np.hypot(lens.intrinsics[2] - true.cx, lens.intrinsics[3] - true.cy)
        assert pp < PRINCIPAL_POINT_TOL_PX, (name, pp)
        sd = lens.stddev()
        assert np.all(np.isfinite(sd[:4])) and 0 < sd[0] < 0.01 * lens.fx


@pytest.mark.parametrize("mode", ["held", "prior"])
def test_extrinsics_with_take_lenses_at_least_as_accurate(capture512, truth, lenses, mode):
    board = read_board(capture512 / "board.yaml")
    plain = calibrate_capture(capture512, board, CalibrationConfig(), workers=1, progress=False)
    two = calibrate_capture(capture512, board, CalibrationConfig(lens_mode=mode), workers=1,
                            progress=False, lenses=lenses)
    acc0, acc = compare_to_truth(plain.rig, truth), compare_to_truth(two.rig, truth)
    # measured: 0.265 mm / 9.2 mm one-stage; held 0.078 mm / 4.7 mm; prior 0.055 mm / 2.9 mm
    assert acc.triangulation_rms_mm <= acc0.triangulation_rms_mm, (acc, acc0)
    assert acc.center_error_max_mm <= acc0.center_error_max_mm, (acc, acc0)
    assert acc.focal_error_max_pct < FOCAL_TOL_PCT
    for cam in two.rig.cameras:
        intr = np.array([cam.fx, cam.fy, cam.cx, cam.cy, *cam.dist])
        if mode == "held":  # the take's lens, to the bit
            assert np.array_equal(intr, lenses[cam.name].intrinsics)
        else:  # the prior lets the extrinsic views move it, by a fraction of its sigma
            sd = lenses[cam.name].stddev()
            assert np.all(np.abs(intr - lenses[cam.name].intrinsics)[:4] < 5 * sd[:4])


def test_cli_reports_both_stages_and_reuses_the_lenses_exactly(capture512, takes, tmp_path,
                                                                capsys):
    out, report = tmp_path / "a" / "calibration.yaml", tmp_path / "a" / "report.html"
    code, stdout, err = run(capsys, capture512, "--board", capture512 / "board.yaml", "-o", out,
                            "--report", report, "--intrinsic-capture", takes,
                            "--intrinsics-as", "held", "--workers", "1")
    assert code == 0, err
    assert "lens cam00: intrinsic take" in stdout and "stage limits the result" in stdout
    page = report.read_text()
    assert "Stage 1: the lenses" in page and "Stage 2: the extrinsic solve" in page
    assert "limits the result" in page
    first = read_calibration(out)
    assert first[0].extra["lens"]["from"] == "intrinsic take"
    assert first.extra["calibration"]["limiting_stage"] in ("intrinsic", "extrinsic")
    again = tmp_path / "b" / "calibration.yaml"
    code, stdout, err = run(capsys, capture512, "--board", capture512 / "board.yaml", "-o",
                            again, "--intrinsics", out, "--workers", "1")
    assert code == 0, err
    assert f"lens cam00: file {out}" in stdout
    second = read_calibration(again)
    for a, b in zip(first, second, strict=True):
        assert np.array_equal(a.K, b.K) and np.array_equal(a.dist, b.dist), a.name
        assert b.extra["lens"] == {"from": "file", "source": str(out), "mode": "held"}
    # the same lenses and the same corners: the same extrinsics
    assert np.abs(first.centers_world() - second.centers_world()).max() < 1e-9


def test_a_video_take_gives_the_lens_of_its_frames(capture512, takes, lenses, truth, tmp_path):
    from tests.calibrate.test_video_input import write_video

    root = tmp_path / "video_takes"
    root.mkdir()
    frames = [cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
              for p in sorted((takes / "cam02").glob("*.png"))]
    write_video(root / "cam02.mp4", frames)
    video = calibrate_takes(root, read_board(capture512 / "board.yaml"), CalibrationConfig(),
                            workers=1)
    assert list(video) == ["cam02"] and video["cam02"].quality.views == TAKE_FRAMES
    assert abs(video["cam02"].fx / lenses["cam02"].fx - 1) * 100 < VIDEO_FOCAL_TOL_PCT
    assert abs(video["cam02"].fx / truth["cam02"].fx - 1) * 100 < FOCAL_TOL_PCT


# ----------------------------------------------------------------------------------------------
# bad input: one line naming the file or the camera, exit code 2, no output
def _bad_takes(takes, tmp_path, how: str):
    root = tmp_path / f"takes_{how}"
    if how == "empty":
        root.mkdir()
        return root, "no intrinsic takes found"
    shutil.copytree(takes, root)
    if how == "unknown_camera":
        shutil.copytree(root / "cam00", root / "cam99")
        return root, "camera(s) cam99, which the capture does not have"
    if how == "no_board":
        for p in (root / "cam03").glob("*.png"):
            cv2.imwrite(str(p), np.full((512, 512), 90, np.uint8))
        return root, f"{root / 'cam03'}: camera 'cam03': intrinsic take: the board was not detected"
    if how == "two_videos":
        shutil.rmtree(root / "cam01")
        (root / "cam01").mkdir()
        for n in ("a.mp4", "b.mp4"):
            (root / "cam01" / n).write_bytes(b"")
        return root, f"{root / 'cam01'}: holds 2 videos"
    if how == "wrong_size":
        for p in (root / "cam04").glob("*.png"):
            g = cv2.imread(str(p), cv2.IMREAD_GRAYSCALE)
            cv2.imwrite(str(p), cv2.resize(g, (384, 384), interpolation=cv2.INTER_AREA))
        return root, "camera 'cam04': the lens was calibrated on 384x384 images, the capture's are 512x512"
    raise AssertionError(how)


@pytest.mark.parametrize("how", ["empty", "unknown_camera", "no_board", "two_videos",
                                 "wrong_size"])
def test_bad_takes_are_one_line_naming_the_file(capture512, takes, tmp_path, capsys, how):
    root, message = _bad_takes(takes, tmp_path, how)
    out = tmp_path / "calibration.yaml"
    code, _o, err = run(capsys, capture512, "--board", capture512 / "board.yaml", "-o", out,
                        "--intrinsic-capture", root, "--workers", "1")
    assert code == 2 and message in err, err
    assert err.strip().count("\n") == 0 and "Traceback" not in err
    assert not out.exists()


def _lens_file(truth, tmp_path, name: str, change) -> str:
    cams = []
    for cam in truth.cameras:
        cam = cam.copy()
        if cam.name == "cam01":
            cam = change(cam)
        cams.append(cam)
    path = tmp_path / name
    write_calibration(Rig(cams, truth.trigger, truth.world), path)
    return path


def test_bad_lens_files_and_options_are_one_line(capture512, takes, truth, tmp_path, capsys):
    board = capture512 / "board.yaml"
    out = tmp_path / "calibration.yaml"

    def rational(cam: Camera) -> Camera:
        cam.dist = np.r_[cam.dist, 0.01, 0.0, 0.0]
        return cam

    def skewed(cam: Camera) -> Camera:
        cam.K = np.array(cam.K)
        cam.K[0, 1] = 0.5
        return cam

    eight = _lens_file(truth, tmp_path, "eight.yaml", rational)
    skew = _lens_file(truth, tmp_path, "skew.yaml", skewed)
    cases = [
        (["--intrinsics", eight], f"{eight}: camera 'cam01': field 'dist': 8 distortion "
                                  f"coefficients"),
        (["--intrinsics", skew], f"{skew}: camera 'cam01': field 'K'"),
        (["--intrinsics", tmp_path / "none.yaml"], "none.yaml: file not found"),
        (["--intrinsic-capture", tmp_path / "nowhere"], "nowhere: no such folder"),
        (["--intrinsic-capture", takes, "--intrinsics-as", "loose"], "--intrinsics-as must be"),
        (["--intrinsic-capture", takes, "--intrinsics",
          capture512 / "ground_truth" / "calibration.yaml"], "have both an intrinsic take"),
    ]
    for extra, message in cases:
        code, _o, err = run(capsys, capture512, "--board", board, "-o", out, "--workers", "1",
                            *extra)
        assert code == 2 and message in err, (extra, err)
        assert err.strip().count("\n") == 0 and "Traceback" not in err
        assert not out.exists()
