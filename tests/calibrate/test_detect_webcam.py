"""Detection on webcam-like views: a board held close to a 720p camera (markers 70-90 px),
blurred and low in contrast, printed white on black; a corner whose symmetry refinement fails.
The cascade must find the board wherever OpenCV's ``CharucoDetector`` does, and a failed
refinement must cost the corner's accuracy, never the view."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

import calibrate.detect as detect
from calibrate.detect import DetectionConfig, detect_board
from rig.boards import Board

#: caliscope's board (4 x 5 squares, 54 mm, markers 0.75 of the square, DICT_4X4_1000)
BOARD = Board.charuco((4, 5), 0.054, 0.0405, "DICT_4X4_1000")
INVERTED = Board.charuco((4, 5), 0.054, 0.0405, "DICT_4X4_1000", inverted=True)
#: the image: 90 px squares tilted by a homography, contrast halved, Gaussian blur 1.5 px.
#: Measured: the 3 px threshold window finds no marker and no outline in it (the cascade
#: before the half-resolution pass returned no board), OpenCV's detector all 12 corners
SQUARE_PX, BLUR_PX, CONTRAST = 90, 1.5, 0.5


def webcam_view(inverted: bool = False) -> np.ndarray:
    """(720, 1280) uint8 grey view of the board (module constants)."""
    sq = SQUARE_PX
    face = BOARD.cv2_board(0).generateImage((4 * sq, 5 * sq), marginSize=0)
    canvas = np.full((720, 1280), 255, np.uint8)
    y0, x0 = (720 - 5 * sq) // 2, (1280 - 4 * sq) // 2
    canvas[y0:y0 + 5 * sq, x0:x0 + 4 * sq] = face
    src = np.float32([[0, 0], [1280, 0], [1280, 720], [0, 720]])
    dst = np.float32([[40, 20], [1270, 60], [1220, 690], [10, 715]])
    img = cv2.warpPerspective(canvas, cv2.getPerspectiveTransform(src, dst), (1280, 720),
                              borderValue=255).astype(np.float32)
    img = cv2.GaussianBlur(60 + CONTRAST * img, (0, 0), BLUR_PX)
    img = np.clip(np.rint(img), 0, 255).astype(np.uint8)
    return 255 - img if inverted else img


def opencv_count(img: np.ndarray, inverted: bool = False) -> int:
    """Corners plain OpenCV finds (``detectInvertedMarker`` for a white-on-black print)."""
    params = cv2.aruco.DetectorParameters()
    params.detectInvertedMarker = inverted
    det = cv2.aruco.CharucoDetector(BOARD.cv2_board(0), cv2.aruco.CharucoParameters(), params)
    _c, ids, _mc, _mi = det.detectBoard(img)
    return 0 if ids is None else len(ids)


@pytest.mark.parametrize("inverted", [False, True])
def test_large_blurred_markers_are_found_where_opencv_finds_them(inverted):
    img = webcam_view(inverted)
    board = INVERTED if inverted else BOARD
    want = opencv_count(img, inverted)
    assert want == BOARD.corners_per_face  # the view is one OpenCV reads
    d = detect_board(img, board)
    assert d is not None and len(d.ids) >= want
    assert d.unrefined == 0 and np.all(d.sigma_px < 0.2)
    # without the half-resolution pass the cascade stopped after its first window
    old = DetectionConfig(aruco_coarse_window_px=None, aruco_last_windows_px=())
    assert detect_board(img, board, config=old) is None


def test_a_failed_refinement_keeps_opencv_corner_with_a_larger_sigma(monkeypatch):
    img = webcam_view()
    ref = detect_board(img, BOARD, config=DetectionConfig(refine="opencv"))
    assert ref is not None

    def failing(gray, corners, square_px, config=None, affine=None):
        c = np.asarray(corners, np.float64)
        return c + 5.0, np.full(len(c), np.inf), np.zeros(len(c), bool)

    monkeypatch.setattr(detect, "refine_corners_symmetry", failing)
    cfg = DetectionConfig()
    d = detect_board(img, BOARD, config=cfg)
    assert d is not None and np.array_equal(d.ids, ref.ids)
    assert np.allclose(d.uv, ref.uv)  # OpenCV's corners, not the failed refinement's
    assert d.unrefined == len(d.ids) and np.all(d.sigma_px == cfg.fallback_sigma_px)
