"""Board detection on rendered boards against the true corners: every board type, inverted and
double-sided boards, the point-symmetry refinement against OpenCV's corners on the same
renders, wrong board descriptions and corrupt images."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calibrate.corner_refinement import refine_corners_symmetry
from calibrate.detect import (
    DetectionConfig,
    detect_board,
    detect_capture,
    local_affine,
    read_gray_image,
    search_board,
)
from rig.boards import Board
from rig.camera import Camera
from rig.drivers.simulated.studio_rig import make_studio_rig
from rig.sim.boards import BoardLighting, camera_rays, render_board
from tests.rig.sim.board_poses import facing_pose

BOARDS = {
    "charuco": Board.charuco((9, 7), 0.11, 0.085, "DICT_5X5_250"),
    "chessboard": Board.chessboard((9, 7), 0.11),
    "aprilgrid": Board.aprilgrid((6, 5), 0.12, 0.3),
}
# RMS per axis of our corners on default renders (2x2 box filter, blur 0.6 px, noise 2 grey
# levels) at 2.5-3.5 m (squares ~40-60 px), tilted up to 0.6 rad, measured over 8 poses:
# charuco 0.021 px, chessboard 0.018 px (OpenCV: 0.076 and 0.040); AprilTag outline corners
# from pupil-apriltags 0.05-0.08 px (docs/implementation-notes.md Sec. 1). Bounds: about 2x the
# measured values.
RMS_BOUND_PX = {"charuco": 0.045, "chessboard": 0.04, "aprilgrid": 0.16}
#: the renders' board poses: up to 0.6 rad of tilt and roll, the board's centre within 0.1
#: (normalised) of the optical axis
TILT_RAD = 0.6
OFF_AXIS = 0.1
#: a detector may miss corners at the image border or behind a steep angle, not more
MIN_FOUND_FRACTION = 0.9
#: symmetry corners against OpenCV's on the same renders (measured 0.28x and 0.44x)
MAX_RATIO_TO_OPENCV = 0.7


@pytest.fixture(scope="module")
def cam() -> Camera:
    return make_studio_rig(rng=np.random.default_rng(1))[0]


@pytest.fixture(scope="module")
def rays(cam):
    return camera_rays(cam, 2)


def renders(cam, rays, board: Board, n: int, seed: int, *, back: bool = False):
    rng = np.random.default_rng(seed)
    out = []
    for k in range(n):
        R, t = facing_pose(cam, board, rng.uniform(2.5, 3.5), rng, tilt_rad=TILT_RAD,
                           off_axis=OFF_AXIS, back=back)
        out.append(render_board(cam, board, R, t, rng=np.random.default_rng(seed * 100 + k),
                                rays=rays, lighting=BoardLighting.random(rng)))
    return out


def errors(board: Board, images, config: DetectionConfig | None = None):
    """(detected - true (N, 2), found, visible) over renders."""
    errs, found, visible = [], 0, 0
    for r in images:
        visible += int(r.visible.sum())
        d = detect_board(r.image, board, config=config)
        assert d is not None, "the board was not detected"
        e = d.uv - r.corners_px[d.ids]
        if board.kind == "chessboard" and np.abs(e).max() > 5:  # 180-degree ambiguity
            e = d.uv[::-1] - r.corners_px[d.ids]
        errs.append(e)
        found += len(d.ids)
    return np.concatenate(errs), found, visible


@pytest.mark.parametrize("kind", list(BOARDS))
def test_detects_each_board_type_at_subpixel_accuracy(cam, rays, kind):
    board = BOARDS[kind]
    E, found, visible = errors(board, renders(cam, rays, board, 2, seed=3))
    assert found >= MIN_FOUND_FRACTION * visible
    rms = np.sqrt(np.mean(E**2, axis=0))
    assert np.all(rms < RMS_BOUND_PX[kind]), rms


@pytest.mark.parametrize("kind", ["charuco", "chessboard"])
def test_symmetry_corners_beat_opencv_corners_on_the_same_renders(cam, rays, kind):
    board = BOARDS[kind]
    images = renders(cam, rays, board, 3, seed=11)
    ours, _, _ = errors(board, images)
    opencv, _, _ = errors(board, images, DetectionConfig(refine="opencv"))
    assert np.sqrt(np.mean(ours**2)) < MAX_RATIO_TO_OPENCV * np.sqrt(np.mean(opencv**2))


def test_inverted_board_is_found(cam, rays):
    board = Board.charuco((9, 7), 0.11, 0.085, "DICT_5X5_250", inverted=True)
    (r,) = renders(cam, rays, board, 1, seed=5)
    assert r.visible.any()  # the board is in view
    E, found, visible = errors(board, [r])
    assert found >= MIN_FOUND_FRACTION * visible
    assert np.sqrt(np.mean(E**2)) < RMS_BOUND_PX["charuco"]


def test_double_sided_board_reports_the_face_it_sees(cam, rays):
    board = Board.charuco((9, 7), 0.11, 0.085, "DICT_5X5_250", double_sided=True,
                          thickness_m=0.01)
    P = board.corners_per_face
    for back in (False, True):
        (r,) = renders(cam, rays, board, 1, seed=7 + back, back=back)
        d = detect_board(r.image, board)
        assert d is not None
        assert np.all(d.ids >= P) if back else np.all(d.ids < P)
        e = d.uv - r.corners_px[d.ids]
        assert len(d.ids) >= MIN_FOUND_FRACTION * r.visible.sum()
        assert np.sqrt(np.mean(e**2)) < RMS_BOUND_PX["charuco"]


def test_affine_window_keeps_foreshortened_corners_accurate(cam, rays):
    """A board seen 65-70 degrees off its normal: a circular window sized by the long side
    reaches past the symmetric zone along the short one."""
    board = BOARDS["charuco"]
    rng = np.random.default_rng(21)
    R, t = facing_pose(cam, board, 2.8, rng, tilt_rad=0.0, off_axis=OFF_AXIS)
    axis = R[:, 1]  # tilt about the board's y axis: squares squeezed along x
    R = cv2.Rodrigues(axis * np.radians(67.0))[0] @ R
    r = render_board(cam, board, R, t, rng=np.random.default_rng(0), rays=rays)
    d = detect_board(r.image, board, config=DetectionConfig(refine="opencv"))
    assert d is not None and len(d.ids) >= 12
    from calibrate.detect import _local_square_px

    sq = _local_square_px(board, d.ids, d.uv)
    A = local_affine(board, d.ids, d.uv, sq)
    sv = np.linalg.svd(A, compute_uv=False)
    assert np.median(sv[:, 0] / sv[:, 1]) > 2.0  # strongly foreshortened indeed
    err = {}
    for name, affine in (("affine", A), ("isotropic", None)):
        uv, _s, ok = refine_corners_symmetry(r.image, d.uv, sq, affine=affine)
        err[name] = np.linalg.norm(uv[ok] - r.corners_px[d.ids][ok], axis=1)
    assert np.sqrt(np.mean(err["affine"] ** 2)) < 0.06
    assert np.sqrt(np.mean(err["affine"] ** 2)) < 0.7 * np.sqrt(np.mean(err["isotropic"] ** 2))


@pytest.mark.parametrize("wrong", [
    Board.charuco((9, 7), 0.11, 0.085, "DICT_4X4_250"),  # wrong dictionary
    Board.charuco((9, 7), 0.11, 0.085, "DICT_6X6_250"),
])
def test_wrong_dictionary_detects_nothing(cam, rays, wrong):
    (r,) = renders(cam, rays, BOARDS["charuco"], 1, seed=13)
    assert detect_board(r.image, wrong) is None


def test_corrupt_images_are_skipped_with_a_warning(cam, rays, tmp_path):
    board = BOARDS["charuco"]
    (r,) = renders(cam, rays, board, 1, seed=17)
    good = tmp_path / "cam00" / "000000.png"
    good.parent.mkdir()
    cv2.imwrite(str(good), r.image)
    bad = tmp_path / "cam00" / "000001.png"
    bad.write_bytes(b"\x89PNG\r\n\x1a\n this is not an image")
    items = [(good, "cam00", "000000"), (bad, "cam00", "000001")]
    dets, warnings, sizes = detect_capture(items, board, workers=1, progress=False)
    assert [d.frame for d in dets] == ["000000"]
    assert len(warnings) == 1 and str(bad) in warnings[0] and "corrupt" in warnings[0]
    assert sizes == {"cam00": cam.image_size}


def test_detection_config_modes_and_sigma(cam, rays):
    board = BOARDS["charuco"]
    (r,) = renders(cam, rays, board, 1, seed=19)
    sym = detect_board(r.image, board)
    sub = detect_board(r.image, board, config=DetectionConfig(refine="subpix"))
    assert sym is not None and sub is not None
    assert sym.image_size == cam.image_size
    # sigma: at least the floor (added in quadrature), ids sorted
    assert np.all(sym.sigma_px >= DetectionConfig().sigma_floor_px)
    assert np.all(np.diff(sym.ids) > 0)


def test_no_board_in_view_gives_none(cam):
    empty = np.full((cam.height, cam.width), 100, dtype=np.uint8)
    assert detect_board(empty, BOARDS["charuco"]) is None
    assert detect_board(empty, BOARDS["chessboard"]) is None


@pytest.mark.parametrize("kind", ["charuco", "chessboard"])
def test_a_frame_without_the_board_ends_at_the_quick_test_and_one_with_it_does_not(cam, rays,
                                                                                    kind):
    """The early exit: the studio without the board (a plain wall, and the rendered studio with
    the board far above it) ends at the cheap first test; a view of the board never does, and
    neither does a frame of a wrong board's markers (outlines were found: the rest runs)."""
    board = BOARDS[kind]
    empty = render_board(cam, board, np.eye(3), np.array([0.0, 0.0, 1e4]),
                         rng=np.random.default_rng(0), rays=rays).image
    wall = np.full((cam.height, cam.width), 100, dtype=np.uint8)
    for image in (wall, empty):
        found = search_board(image, board)
        assert found.detection is None and found.quick_reject
    for r in renders(cam, rays, board, 2, seed=23):
        found = search_board(r.image, board)
        assert found.detection is not None and not found.quick_reject
    if kind == "charuco":
        (r,) = renders(cam, rays, board, 1, seed=13)
        wrong = search_board(r.image, Board.charuco((9, 7), 0.11, 0.085, "DICT_4X4_250"))
        assert wrong.detection is None and not wrong.quick_reject


def test_png_decoding_gives_opencvs_grey(tmp_path):
    # PNGs decode through imagecodecs (faster than cv2.imread): the same bytes for 8-bit grey
    # and 16-bit grey, OpenCV's conversion to grey (+-1 rounding) for colour and alpha
    rng = np.random.default_rng(0)
    images = {"grey": rng.integers(0, 256, (20, 30), np.uint8),
              "grey16": rng.integers(0, 65536, (20, 30), np.uint16),
              "bgr": rng.integers(0, 256, (20, 30, 3), np.uint8),
              "bgra": rng.integers(0, 256, (20, 30, 4), np.uint8)}
    for name, img in images.items():
        path = tmp_path / f"{name}.png"
        cv2.imwrite(str(path), img)
        ours = read_gray_image(path)
        ref = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
        assert ours.dtype == np.uint8 and ours.shape == ref.shape
        assert np.abs(ours.astype(int) - ref).max() <= (0 if name.startswith("grey") else 1)
    (tmp_path / "bad.png").write_bytes(b"\x89PNG\r\n\x1a\n truncated")
    assert read_gray_image(tmp_path / "bad.png") is None
