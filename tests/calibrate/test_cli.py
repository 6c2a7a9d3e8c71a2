"""``studio calibrate`` end to end on a small rendered capture (6 cameras x 20 frames at
512 px): outputs, report, exports, the floor-board world frame, and the exit codes and
messages of the ways it can fail (with no output file left behind)."""

from __future__ import annotations

import shutil
from html.parser import HTMLParser

import numpy as np
import pytest

from calibrate.evaluate import compare_to_truth
from rig.boards import Board, write_board
from rig.cli.main import main
from rig.formats.studio import read_calibration
from tests.calibrate.conftest import render_capture

#: 512 px, 20 board poses seen whole by 2-4 cameras each, 6-7 views a camera, ~20 px squares
#: (measured: 0.26 mm triangulation RMS, 9 mm worst centre, 0.3 % focal): a loose check that
#: the whole chain holds, not an accuracy figure (bench/bench_calibration.py is that)
CLI_TRI_MM, CLI_CENTRE_MM = 1.0, 30.0
#: the world frame from the floor board (768 px, 3 cameras see it): camera centres within a few
#: mm of the simulation's, without any alignment (measured 2-5 mm)
FLOOR_CENTRE_MM = 15.0


_render = render_capture


@pytest.fixture(scope="module")
def capture(capture512):
    return capture512


def run(capsys, *args) -> tuple[int, str, str]:
    code = main(["calibrate", *map(str, args)])
    out, err = capsys.readouterr()
    return code, out, err


def test_calibrates_a_capture_with_report_and_exports(capture, tmp_path, capsys):
    out = tmp_path / "calibration.yaml"
    report = tmp_path / "report.html"
    code, stdout, err = run(capsys, capture, "--board", capture / "board.yaml", "-o", out,
                            "--report", report, "--export", "opencv", "--export", "colmap",
                            "--workers", "1")
    assert code == 0, err
    assert "calibrated 6 cameras" in stdout and f"wrote {out}" in stdout
    rig = read_calibration(out)
    truth = read_calibration(capture / "ground_truth" / "calibration.yaml")
    assert rig.names == truth.names and rig.world.kind == "first-camera"
    acc = compare_to_truth(rig, truth)
    assert acc.triangulation_rms_mm < CLI_TRI_MM and acc.center_error_max_mm < CLI_CENTRE_MM
    assert rig.extra["calibration"]["verdict"] in ("good", "check")
    assert "rms_px" in rig[0].extra
    check_report(report.read_text(), rig)
    assert (tmp_path / "calibration.opencv.yml").is_file()
    assert (tmp_path / "calibration_colmap").is_dir()


class _Page(HTMLParser):
    """The parts of the report a reader looks at: the verdict, the section headings, every
    table's rows of cell texts, the held-out RMS in bold, the embedded pictures."""

    def __init__(self) -> None:
        super().__init__()
        self.verdict, self.h2, self.bold = "", [], []
        self.tables: list[list[list[str]]] = []
        self.images: list[str] = []
        self._open: str | None = None
        self._text = ""

    def handle_starttag(self, tag, attrs):
        attrs = dict(attrs)
        if tag == "table":
            self.tables.append([])
        elif tag == "tr" and self.tables:
            self.tables[-1].append([])
        elif tag == "img":
            self.images.append(attrs.get("src") or "")
        if tag in ("td", "th", "h2", "b") or (tag == "div" and attrs.get("class") == "verdict"):
            self._open, self._text = tag, ""

    def handle_data(self, data):
        if self._open:
            self._text += data

    def handle_endtag(self, tag):
        if tag != self._open:
            return
        text = self._text.strip()
        if tag in ("td", "th"):
            self.tables[-1][-1].append(text)
        elif tag == "h2":
            self.h2.append(text)
        elif tag == "b":
            self.bold.append(text)
        else:
            self.verdict = text
        self._open = None


def check_report(page_html: str, rig) -> None:
    """The report says what the calibration it reports says: its verdict, per camera (in the
    rig's order) the views, RMS and focal lengths written to calibration.yaml, the held-out RMS,
    and every section with its picture."""
    page = _Page()
    page.feed(page_html)
    info = rig.extra["calibration"]
    assert page.verdict == info["verdict"].upper()
    for section in ("Per camera", "Reprojection error", "Corner coverage", "Camera layout",
                    "Held-out triangulation check (extrinsics)"):
        assert section in page.h2, (section, page.h2)
    # RMS, residuals, coverage, layout (and the lenses' coverage with a lens stage)
    assert len(page.images) >= 4 and all(s.startswith("data:image/png;base64,")
                                         for s in page.images)
    (table,) = [t for t in page.tables if t and t[0][:5] == ["camera", "views", "corners",
                                                             "outliers", "RMS/coord px"]]
    head, rows = table[0], table[1:]
    col = {name: i for i, name in enumerate(head)}
    assert [r[col["camera"]] for r in rows] == rig.names
    for cam, r in zip(rig.cameras, rows, strict=True):
        assert int(r[col["views"]]) == cam.extra["views"]
        assert r[col["RMS/coord px"]] == f"{cam.extra['rms_px']:.3f}"
        assert float(r[col["RMS/point px"]]) >= float(r[col["RMS/coord px"]])
        assert r[col["fx"]] == f"{cam.fx:.2f}" and r[col["cy"]] == f"{cam.cy:.2f}"
    if info["held_out_rms_mm"] is not None:
        assert f"{info['held_out_rms_mm']:.3f} mm" in page.bold


def test_a_floor_frame_nobody_saw_fails_without_output(capture, tmp_path, capsys):
    # at 512 px the board lying on the floor is too small and oblique to detect
    out = tmp_path / "calibration.yaml"
    code, _o, err = run(capsys, capture, "--board", capture / "board.yaml", "-o", out,
                        "--floor-frame", "000000", "--workers", "1")
    assert code == 2 and "floor frame '000000'" in err and not out.exists()


@pytest.mark.slow
def test_floor_frame_world_is_the_simulation_frame(tmp_path, capsys):
    capture = _render(tmp_path / "capture", 768)
    out = tmp_path / "calibration.yaml"
    code, _o, err = run(capsys, capture, "--board", capture / "board.yaml", "-o", out,
                        "--floor-frame", "000000")
    assert code == 0, err
    rig = read_calibration(out)
    truth = read_calibration(capture / "ground_truth" / "calibration.yaml")
    assert rig.world.kind == "floor-board" and rig.world.up == "z"
    # z up, origin at the centre of the board on the floor: the simulation's world frame
    err_mm = np.linalg.norm(rig.centers_world() - truth.centers_world(), axis=1) * 1e3
    assert err_mm.max() < FLOOR_CENTRE_MM


def test_wrong_board_says_nothing_was_detected_and_what_was_expected(capture, tmp_path, capsys):
    wrong = tmp_path / "board.yaml"
    write_board(Board.charuco((9, 7), 0.11, 0.085, "DICT_4X4_250"), wrong)
    out = tmp_path / "calibration.yaml"
    code, _stdout, err = run(capsys, capture, "--board", wrong, "-o", out, "--workers", "1")
    assert code == 2
    assert "not detected in any of 120 images" in err and "DICT_4X4_250" in err
    assert "Traceback" not in err
    assert not out.exists()


def test_existing_output_needs_force_and_bad_options_fail_cleanly(capture, tmp_path, capsys):
    out = tmp_path / "calibration.yaml"
    out.write_text("keep me\n")
    code, _o, err = run(capsys, capture, "--board", capture / "board.yaml", "-o", out)
    assert code == 2 and "already exists" in err and out.read_text() == "keep me\n"
    code, _o, err = run(capsys, capture, "--board", capture / "board.yaml", "-o",
                        tmp_path / "x.yaml", "--model", "fisheye")
    assert code == 2 and "--model" in err and not (tmp_path / "x.yaml").exists()
    code, _o, err = run(capsys, tmp_path / "nowhere", "--board", capture / "board.yaml", "-o",
                        tmp_path / "y.yaml")
    assert code == 2 and "not a folder" in err and not (tmp_path / "y.yaml").exists()


def test_corrupt_images_are_skipped_with_a_warning(capture, tmp_path, capsys):
    copy = tmp_path / "capture"
    shutil.copytree(capture, copy)
    bad = copy / "cam02" / "000013.png"  # one of cam02's 7 board views
    bad.write_bytes(b"not a png at all")
    out = tmp_path / "calibration.yaml"
    code, stdout, err = run(capsys, copy, "--board", copy / "board.yaml", "-o", out,
                            "--workers", "1")
    assert code == 0, err
    assert f"warning: {bad}: unreadable or corrupt image" in err
    assert out.is_file() and "calibrated 6 cameras" in stdout
