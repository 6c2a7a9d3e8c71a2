"""Board detection with sub-pixel corners and a per-corner uncertainty.

- ChArUco: ``cv2.aruco.CharucoDetector`` finds markers and interpolates the chessboard corners;
  then every corner is refined by point symmetry (:mod:`calibrate.corner_refinement`) in a
  window that is a disc on the board (an ellipse in the image, from a homography of the face's
  corners) as large as the corner's symmetric zone allows: 0.016 px per axis (robust) against
  OpenCV's 0.08 on the simulated ring, 0.022 px RMS against 0.15.
- AprilTag grids: pupil-apriltags; its corners sit +0.5 px off OpenCV's convention (pixel centre
  at integer coordinates) and are shifted here, at the boundary.
- Chessboards: ``cv2.checkChessboard`` first (an image without the board costs 20 ms, not the
  1-7 s of the full detectors), then ``cv2.findChessboardCornersSB``, orientation fixed by the
  colour of the first square, then the symmetry refinement.
- White-on-black prints (``inverted: true`` in board.yaml) are inverted before detection.

Sources are image files or the frames of a recorded session (:mod:`calibrate.capture_io`),
read inside the worker processes.

Partial boards are used. Gross errors are rejected by a RANSAC homography check over the board
plane (loose: lens distortion bends a global homography by a pixel or two); the bundle
adjustment's outlier rejection does the rest.
"""

from __future__ import annotations

import multiprocessing
import os
from collections.abc import Callable
from contextlib import contextmanager
from dataclasses import dataclass, field
from functools import partial
from pathlib import Path
from typing import Any

import cv2
import numpy as np

from calibrate.corner_refinement import SymmetryRefineConfig, refine_corners_symmetry
from rig.boards import Board
from rig.workers import process_pool


@dataclass
class Detection:
    """The board corners found in one image."""

    camera: str
    frame: str
    ids: np.ndarray
    """(P,) corner ids (rows of ``Board.corner_points()``)."""
    uv: np.ndarray
    """(P, 2) pixels, OpenCV convention."""
    sigma_px: np.ndarray
    """(P,) estimated standard deviation per coordinate, px."""
    image_size: tuple[int, int]
    """(width, height) of the image."""
    rejected: int = 0
    """Corners dropped by the consistency checks."""
    unrefined: int = 0
    """Corners where the symmetry refinement failed: they keep OpenCV's position, with
    ``DetectionConfig.fallback_sigma_px``."""


@dataclass
class DetectionConfig:
    """Options of the board detector."""

    refine: str = "symmetry"
    """``symmetry`` (default), ``opencv`` (the detector's own corners) or ``subpix``
    (``cv2.cornerSubPix``)."""
    min_corners: int = 6
    """Views with fewer corners are dropped."""
    homography_threshold_px: float = 3.0
    """RANSAC threshold of the gross-error check (plus 10 % of the local square size)."""
    sigma_floor_px: float = 0.01
    """Error floor added in quadrature to each corner's sigma (what the refinement's own
    estimate cannot see: residual model errors of the image formation)."""
    aruco_threshold_windows_px: tuple[int, ...] | None = (3, 13)
    """Adaptive-threshold window sizes of the ArUco marker search (ChArUco boards), an
    arithmetic sequence; ``None``: OpenCV's default (3, 13, 23). Each window is one pass over
    the image; on the simulated ring, the lead's 40-frame capture, two more renders, boards at
    1.3-2.5 m (markers up to ~90 px) and the OpenCV tutorial photos, (3, 13) found every view
    the default found at 65-70 % of its cost."""
    aruco_cascade: bool = True
    """Search with the first threshold window alone and run the others only when that pass
    leaves the board incomplete: a marker that a homography of the markers found puts inside
    the image at a readable size (8 px) is missing, or no marker but at least
    ``min_marker_candidates`` marker-shaped outlines were found. On the simulated ring the
    3 px window alone found 1,101 of the 1,106 markers of the two-window search; the cascade
    found the same 196 views (4 corners more, the same corner errors) at 80 % of the cost,
    and the tutorial photos and boards at 1.3-3.5 m (markers 30-85 px) gave the same markers.
    Only used with ``aruco_threshold_windows_px``."""
    min_marker_candidates: int = 2
    """With the cascade: an image whose first pass finds no marker and fewer marker-shaped
    outlines than this holds no board, and gets no second pass. On the simulated ring that
    ended 261 of the 284 images without the board after one pass; every image the two-window
    search found markers in had markers in the first pass already."""
    aruco_coarse_window_px: int | None = 7
    """With the cascade: where the first pass finds neither a marker nor
    ``min_marker_candidates`` outlines, one more pass on the image downsampled by 2 with this
    threshold window (about 14 px at full resolution) before the image is taken to hold no
    board. The 3 px window alone misses large markers: on caliscope's real 4-webcam recording
    (1280x720, markers 15-75 px) it saw nothing in 22 of the 239 frames with markers, 3 of
    them views where OpenCV finds 6-12 corners; with this pass nothing was missed. ``None``:
    no such pass."""
    aruco_last_windows_px: tuple[int, ...] = (23,)
    """With the cascade: the windows of OpenCV's default search (3, 13, 23) that
    ``aruco_threshold_windows_px`` leaves out, tried last where the board is still incomplete,
    so that the cascade finds every marker OpenCV's default search finds."""
    aruco_inverted_as_recorded: bool = True
    """With the cascade, for a white-on-black board (``inverted: true``): where the board is
    still incomplete after every window, OpenCV's default search with
    ``detectInvertedMarker`` on the image as recorded (:func:`_find_markers`, step 5), the
    recipe OpenCV's users apply to such prints: its markers can differ from those of the
    inverted image."""
    bayer: str = "white-balance"
    """How a recorded session's Bayer frames become grey: ``white-balance`` (each site scaled
    to neutral, full resolution, no interpolation) or ``demosaic`` (OpenCV's bilinear
    demosaicing to grey); :func:`calibrate.capture_io.to_gray` has the measurement."""
    max_sigma_px: float = 0.2
    """Refined corners less certain than this count as failed refinements and keep OpenCV's
    corner (``fallback_sigma_px``): on the simulated ring the only one above 0.1 px (of 8,678)
    was a corner OpenCV had placed 3.5 px off, which the refinement could not bring back (the
    99.9th percentile of sigma was 0.1 px). Before the fallback such corners were dropped."""
    fallback_sigma_px: float = 0.25
    """Sigma of a corner whose symmetry refinement failed (it did not converge, moved more
    than ``SymmetryRefineConfig.max_shift_px``, or came out less certain than
    ``max_sigma_px``): it keeps OpenCV's corner with this uncertainty instead of being
    dropped. OpenCV's ChArUco corners on the simulated ring: 0.13 px RMS per axis, 99th
    percentile 0.95 px; blurred, compressed webcam frames are worse, so about twice the RMS.
    Its weight in the solve is then small (clipped at a tenth of the median corner's)."""
    symmetry: SymmetryRefineConfig = field(default_factory=SymmetryRefineConfig)


def _gray(image: np.ndarray) -> np.ndarray:
    if image.ndim == 3:
        return cv2.cvtColor(image, cv2.COLOR_BGR2GRAY)
    if image.dtype != np.uint8:
        image = cv2.normalize(image, None, 0, 255, cv2.NORM_MINMAX).astype(np.uint8)
    return image


def _local_square_px(board: Board, ids: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """(P,) local square size in px from the nearest detected neighbour in board units."""
    obj = board.corner_points()[ids]
    pitch = board.square_size_m if board.kind != "aprilgrid" else board.tag_size_m
    out = np.full(len(ids), np.nan)
    if len(ids) < 2:
        return out
    d_obj = np.linalg.norm(obj[:, None, :] - obj[None, :, :], axis=-1)
    d_img = np.linalg.norm(uv[:, None, :] - uv[None, :, :], axis=-1)
    np.fill_diagonal(d_obj, np.inf)
    j = np.argmin(d_obj, axis=1)
    out = d_img[np.arange(len(ids)), j] / (d_obj[np.arange(len(ids)), j] / pitch)
    return out


def symmetry_radius(board: Board, config: SymmetryRefineConfig) -> float:
    """Window radius, in squares, that stays (mostly) inside a corner's symmetric zone.

    ChArUco: around a corner the two white squares hold markers whose black border is
    symmetric under the point reflection and whose inner bits are not; the zone reaches
    ``z = ((s - m) / 2 + m / (bits + 2)) / s`` squares along the board axes (0.224 for
    0.085 m DICT_5X5 markers in 0.11 m squares) and further along the diagonals. A disc of
    1.35 z with the Gaussian taper measured best there; the configured radius caps it.
    Chessboards: the zone is the whole square; 0.42 keeps the blurred neighbouring edges out.
    """
    if board.kind == "chessboard":
        return max(config.radius_fraction, 0.42)
    if board.kind == "charuco":
        bits = int(board.cv2_dictionary().markerSize)
        s, m = board.square_size_m, board.marker_size_m
        assert s is not None and m is not None  # a charuco board has both
        zone = ((s - m) / 2.0 + m / (bits + 2.0)) / s
        return float(min(config.radius_fraction, 1.35 * zone))
    return config.radius_fraction


def local_affine(board: Board, ids: np.ndarray, uv: np.ndarray,
                 square_px: np.ndarray) -> np.ndarray:
    """(P, 2, 2) local board-to-image Jacobian per corner, px per square step along the face's
    x and y, from a homography fitted to each face's corners (isotropic ``square_px`` where a
    face has too few corners for one)."""
    A = np.asarray(square_px, dtype=np.float64)[:, None, None] * np.eye(2)
    faces = board.corner_faces()[ids]
    obj = board.corner_points()
    pitch = board.square_size_m if board.kind != "aprilgrid" else board.tag_size_m
    for face in np.unique(faces):
        sel = np.flatnonzero(faces == face)
        if len(sel) < 6:
            continue
        P = obj[ids[sel]]
        if face == 1:
            P = (P - board.t_board_back) @ board.R_board_back
        H, _mask = cv2.findHomography(P[:, :2], uv[sel], cv2.RANSAC, 3.0)
        if H is None:
            continue
        X = np.column_stack([P[:, :2], np.ones(len(sel))]) @ H.T  # (n, 3)
        proj = X[:, :2] / X[:, 2:]
        # d(u, v) / d(x, y) of a homography: (H[:2, :2] - proj H[2, :2]) / (h3 . X)
        J = (H[None, :2, :2] - proj[:, :, None] * H[None, 2, None, :2]) / X[:, 2, None, None]
        J = J * pitch
        good = np.all(np.isfinite(J), axis=(1, 2)) & (np.abs(np.linalg.det(J)) > 1.0)
        A[sel[good]] = J[good]
    return A


def _homography_inliers(board: Board, ids: np.ndarray, uv: np.ndarray, square_px: np.ndarray,
                        threshold_px: float) -> np.ndarray:
    """(P,) bool: consistent with one plane-to-image homography per face (loose threshold)."""
    keep = np.ones(len(ids), dtype=bool)
    faces = board.corner_faces()[ids]
    obj = board.corner_points()
    for face in np.unique(faces):
        sel = np.flatnonzero(faces == face)
        if len(sel) < 8:
            continue
        # face-local 2D coordinates
        P = obj[ids[sel]]
        if face == 1:
            P = (P - board.t_board_back) @ board.R_board_back
        H, _mask = cv2.findHomography(P[:, :2], uv[sel], cv2.RANSAC, threshold_px * 2)
        if H is None:
            continue
        proj = cv2.perspectiveTransform(P[None, :, :2], H)[0]
        err = np.linalg.norm(proj - uv[sel], axis=1)
        thr = threshold_px + 0.1 * np.nan_to_num(square_px[sel], nan=0.0)
        keep[sel] = err <= thr
    return keep


_MARKER_DETECTORS: dict = {}


#: OpenCV's default adaptive-threshold windows (``DetectorParameters``: 3 to 23 in steps of 10)
OPENCV_WINDOWS_PX = (3, 13, 23)


def _marker_detector(board: Board, windows: tuple[int, ...], inverted_markers: bool = False):
    """A ``cv2.aruco.ArucoDetector`` for the board's dictionary and adaptive-threshold windows
    (an arithmetic sequence), with ``detectInvertedMarker`` if asked, one per process."""
    key = (board.dictionary_name, tuple(windows), inverted_markers)
    det = _MARKER_DETECTORS.get(key)
    if det is None:
        params = cv2.aruco.DetectorParameters()
        params.detectInvertedMarker = bool(inverted_markers)
        params.adaptiveThreshWinSizeMin = int(windows[0])
        params.adaptiveThreshWinSizeMax = int(windows[-1])
        params.adaptiveThreshWinSizeStep = int(windows[1] - windows[0]) if len(windows) > 1 else 10
        det = _MARKER_DETECTORS[key] = cv2.aruco.ArucoDetector(board.cv2_dictionary(), params)
    return det


def _missing_markers(board: Board, corners, ids: np.ndarray, image_size: tuple[int, int],
                     min_side_px: float = 8.0, margin_px: float = 3.0) -> int:
    """Markers of the faces seen that a homography of the found markers puts inside the image,
    at least ``min_side_px`` on a side, and that were not found."""
    w, h = image_size
    missing = 0
    for face in range(board.n_faces):
        face_ids = board.marker_ids(face)
        sel = np.flatnonzero(np.isin(ids, face_ids))
        if len(sel) == 0:
            continue
        obj = np.asarray(board.cv2_board(face).getObjPoints(), np.float64)[:, :, :2]  # (M, 4, 2)
        row = {int(i): k for k, i in enumerate(face_ids)}
        src = np.concatenate([obj[row[int(ids[k])]] for k in sel])
        dst = np.concatenate([np.asarray(corners[k], np.float64).reshape(4, 2) for k in sel])
        H, _mask = cv2.findHomography(src, dst, 0)
        if H is None:
            continue
        proj = cv2.perspectiveTransform(obj.reshape(1, -1, 2), H).reshape(-1, 4, 2)
        side = np.linalg.norm(proj - np.roll(proj, 1, axis=1), axis=2).min(axis=1)
        inside = np.all((proj >= margin_px) & (proj <= np.array([w, h]) - 1 - margin_px),
                        axis=(1, 2))
        missing += int(np.sum(inside & (side >= min_side_px) & ~np.isin(face_ids, ids)))
    return missing


def _merge_markers(corners: tuple, ids: np.ndarray, more, more_ids) -> tuple[tuple, np.ndarray]:
    """``corners, ids`` plus the markers of ``more`` whose ids are not in ``ids`` yet."""
    if more_ids is None or len(more_ids) == 0:
        return corners, ids
    have = set(ids.tolist())
    more_ids = np.asarray(more_ids).reshape(-1)
    new = [k for k, i in enumerate(more_ids.tolist()) if i not in have]
    return corners + tuple(more[k] for k in new), np.concatenate([ids, more_ids[new]])


def _coarse_markers(gray: np.ndarray, board: Board, window: int) -> tuple[tuple, np.ndarray, int]:
    """Markers found on the image downsampled by 2 (area average) with one threshold window,
    their corners mapped back to full resolution (pixel centres at integers: x = 2 x' + 0.5),
    and the number of marker-shaped outlines that did not decode."""
    h, w = gray.shape[:2]
    small = cv2.resize(gray, (w // 2, h // 2), interpolation=cv2.INTER_AREA)
    corners, ids, rejected = _marker_detector(board, (window,)).detectMarkers(small)
    ids = np.zeros(0, np.int64) if ids is None else ids.reshape(-1).astype(np.int64)
    corners = tuple((np.asarray(c, np.float32) * 2.0 + 0.5).astype(np.float32) for c in corners)
    return corners, ids, len(rejected)


def _find_markers(gray: np.ndarray, board: Board, windows: tuple[int, ...], cascade: bool,
                  min_candidates: int, coarse_window: int | None = None,
                  last_windows: tuple[int, ...] = (), as_recorded: bool = True
                  ) -> tuple[tuple, np.ndarray, bool]:
    """ArUco markers ((M,) corner arrays (1, 4, 2), (M,) ids) with the threshold windows,
    as a cascade (``DetectionConfig.aruco_cascade``) or in one search, and whether the
    cascade's quick no-board test (steps 1 and 2 below) ended the search.

    The cascade, each step only where the steps before leave the board incomplete (no marker,
    or a marker missing that a homography of the found ones puts in the image at a readable
    size): (1) the first window at full resolution; (2) where that found no marker and fewer
    than ``min_candidates`` outlines, the half-resolution pass with ``coarse_window`` (large
    markers, which the 3 px window misses: the board held close to a 720p webcam), and no
    board when that finds nothing either; (3) the other windows at full resolution; (4)
    ``last_windows`` (the rest of OpenCV's default search); (5) for a white-on-black board
    (``gray`` is then the inverted image) and ``as_recorded``, OpenCV's own recipe for such prints: its default
    search with ``detectInvertedMarker`` on the image as recorded. Adaptive thresholding is
    not symmetric in polarity (the threshold is the local mean minus a constant), so the two
    polarities find different markers on low-contrast, compressed views: on caliscope's
    recording degraded to a third of its contrast and JPEG quality 15, 7 views OpenCV's recipe
    found (6-8 corners) had fewer than 6 corners from the inverted image alone. Full-resolution
    markers take precedence over half-resolution ones of the same id."""
    if not cascade or len(windows) == 1 and coarse_window is None and not last_windows:
        corners, ids, _rej = _marker_detector(board, windows).detectMarkers(gray)
        return tuple(corners), np.zeros(0, np.int64) if ids is None else ids.reshape(-1), False
    size = (gray.shape[1], gray.shape[0])
    corners, ids, rejected = _marker_detector(board, windows[:1]).detectMarkers(gray)
    ids = np.zeros(0, np.int64) if ids is None else ids.reshape(-1)
    corners = tuple(corners)
    coarse: tuple[tuple, np.ndarray] = ((), np.zeros(0, np.int64))
    if len(ids) == 0 and len(rejected) < min_candidates:
        if coarse_window is None:
            return corners, ids, True
        c_corners, c_ids, c_rejected = _coarse_markers(gray, board, coarse_window)
        if len(c_ids) == 0 and c_rejected < min_candidates:
            return corners, ids, True  # no board: most images of a studio capture end here
        coarse = (c_corners, c_ids)

    def complete(c, i) -> bool:
        return len(i) > 0 and not _missing_markers(board, c, i, size)

    steps = [(windows[1:], False), (tuple(last_windows), False)]
    if board.inverted and as_recorded:  # one window at a time, while still incomplete
        steps += [((w,), True) for w in OPENCV_WINDOWS_PX]
    for step, as_recorded in steps:
        both = _merge_markers(corners, ids, *coarse)
        if complete(*both):
            return (*both, False)
        if step:
            image = 255 - gray if as_recorded else gray
            more, more_ids, _rej = _marker_detector(board, step, as_recorded).detectMarkers(image)
            corners, ids = _merge_markers(corners, ids, more, more_ids)
    return (*_merge_markers(corners, ids, *coarse), False)


def _detect_charuco(gray: np.ndarray, board: Board, windows: tuple[int, ...] | None = None,
                    cascade: bool = True, min_candidates: int = 2,
                    coarse_window: int | None = None, last_windows: tuple[int, ...] = (),
                    as_recorded: bool = True) -> tuple[np.ndarray, np.ndarray, bool]:
    """(P,) corner ids and (P, 2) OpenCV ChArUco corners, and whether the marker search's quick
    no-board test ended the search (:func:`_find_markers`). ``windows=None``: OpenCV's own
    marker search per face (its defaults, as OpenCV's users get them); else one marker search
    for all faces (:func:`_find_markers`) and OpenCV's corner interpolation per face."""
    ids_all, uv_all = [], []
    none = np.zeros(0, dtype=np.int64), np.zeros((0, 2))
    if windows is not None:
        markers, marker_ids, early = _find_markers(gray, board, tuple(windows), cascade,
                                                   min_candidates, coarse_window,
                                                   tuple(last_windows), as_recorded)
        if len(marker_ids) == 0:
            return (*none, early)
    for face in range(board.n_faces):
        det = cv2.aruco.CharucoDetector(board.cv2_board(face))
        if windows is None:
            corners, ids, _mc, _mi = det.detectBoard(gray)
        else:
            sel = np.flatnonzero(np.isin(marker_ids, board.marker_ids(face)))
            if len(sel) == 0:
                continue
            corners, ids, _mc, _mi = det.detectBoard(
                gray, markerCorners=tuple(markers[k] for k in sel),
                markerIds=marker_ids[sel].astype(np.int32).reshape(-1, 1))
        if ids is None or len(ids) == 0:
            continue
        ids_all.append(ids.reshape(-1).astype(np.int64) + face * board.corners_per_face)
        uv_all.append(corners.reshape(-1, 2).astype(np.float64))
    if not ids_all:
        return (*none, False)
    return np.concatenate(ids_all), np.concatenate(uv_all), False


_APRIL: dict[str, Any] = {}


def _detect_aprilgrid(gray: np.ndarray, board: Board) -> tuple[np.ndarray, np.ndarray, bool]:
    import pupil_apriltags

    fam = board.family or "tag36h11"
    if fam not in _APRIL:
        _APRIL[fam] = pupil_apriltags.Detector(families=fam, quad_decimate=1.0, refine_edges=1)
    dets = _APRIL[fam].detect(gray)
    per_face = board.n_markers_per_face
    ids: list[int] = []
    uv: list[np.ndarray] = []
    for d in dets:
        tag = int(d.tag_id)
        if tag >= per_face * board.n_faces:
            continue
        # pupil-apriltags lists the corners in the tag's own frame starting at its top-right
        # (TR TL BL BR as the board names them, measured against rendered truth); the board
        # lists TL TR BR BL. Its pixels sit +0.5 px off OpenCV's convention.
        c = np.asarray(d.corners, dtype=np.float64)[[1, 0, 3, 2]] - 0.5
        base = tag * 4  # corner ids: 4 per tag, tag ids already count the back face
        ids.extend(range(base, base + 4))
        uv.append(c)
    if not ids:
        return np.zeros(0, dtype=np.int64), np.zeros((0, 2)), False
    return np.asarray(ids, dtype=np.int64), np.concatenate(uv), False


def _detect_chessboard(gray: np.ndarray, board: Board) -> tuple[np.ndarray, np.ndarray, bool]:
    size = board.chessboard_pattern_size
    none = np.zeros(0, dtype=np.int64), np.zeros((0, 2), dtype=np.float64), False
    # the quick test first: on an image without the board findChessboardCornersSB takes about
    # 0.9 s and the classic detector up to 7 s (1024 px studio frames), checkChessboard 20 ms
    if not cv2.checkChessboard(gray, size):
        return none[0], none[1], True
    ok, corners = cv2.findChessboardCornersSB(gray, size, flags=cv2.CALIB_CB_NORMALIZE_IMAGE
                                              | cv2.CALIB_CB_EXHAUSTIVE | cv2.CALIB_CB_ACCURACY)
    if not ok:
        ok, corners = cv2.findChessboardCorners(gray, size, flags=cv2.CALIB_CB_ADAPTIVE_THRESH
                                                | cv2.CALIB_CB_NORMALIZE_IMAGE
                                                | cv2.CALIB_CB_FAST_CHECK)
        if not ok:
            return none
    uv = corners.reshape(-1, 2).astype(np.float64)
    cols = size[0]
    # orientation: corner 0 touches square (0, 0); compare it with its horizontal neighbour
    # square (1, 0), which has the other colour. Boards with an odd number of squares in both
    # directions look the same turned by 180 degrees: their orientation stays ambiguous.
    c0, c1, cr = uv[0], uv[1], uv[cols]
    dx, dy = c1 - c0, cr - c0
    sq00 = c0 - 0.5 * dx - 0.5 * dy
    sq10 = c0 + 0.5 * dx - 0.5 * dy

    def level(p: np.ndarray) -> float:
        x, y = int(round(p[0])), int(round(p[1]))
        if not (0 <= x < gray.shape[1] and 0 <= y < gray.shape[0]):
            return np.nan
        return float(gray[y, x])

    a, b = level(sq00), level(sq10)
    first_black = bool(board.charuco_black_squares()[0, 0])
    if np.isfinite(a) and np.isfinite(b) and a != b and ((a < b) != first_black):
        uv = uv[::-1].copy()  # seen turned by 180 degrees
    return np.arange(len(uv), dtype=np.int64), uv, False


@dataclass
class BoardSearch:
    """What the search of one image found."""

    detection: Detection | None
    """The board's corners; ``None`` when fewer than ``min_corners`` survive."""
    quick_reject: bool
    """The image was taken to hold no board by the cheap test at the start of the search (the
    marker cascade's first pass and its half-resolution pass found neither a marker nor
    ``min_marker_candidates`` marker-shaped outlines; for chessboards ``cv2.checkChessboard``
    failed): nothing else was run on it. Most frames of a studio take end here."""


def detect_board(image: np.ndarray, board: Board, camera: str = "", frame: str = "",
                 config: DetectionConfig | None = None) -> Detection | None:
    """Detect ``board`` in one image; ``None`` when fewer than ``min_corners`` corners survive."""
    return search_board(image, board, camera, frame, config).detection


def search_board(image: np.ndarray, board: Board, camera: str = "", frame: str = "",
                 config: DetectionConfig | None = None) -> BoardSearch:
    """:func:`detect_board`, and whether the quick no-board test ended the search."""
    cfg = config or DetectionConfig()
    gray = _gray(image)
    finders: dict[str, Callable[[np.ndarray, Board], tuple[np.ndarray, np.ndarray, bool]]] = {
        "charuco": partial(_detect_charuco, windows=cfg.aruco_threshold_windows_px,
                           cascade=cfg.aruco_cascade, min_candidates=cfg.min_marker_candidates,
                           coarse_window=cfg.aruco_coarse_window_px,
                           last_windows=cfg.aruco_last_windows_px,
                           as_recorded=cfg.aruco_inverted_as_recorded),
        "aprilgrid": _detect_aprilgrid, "chessboard": _detect_chessboard}
    finder = finders[board.kind]
    if board.inverted:
        gray = 255 - gray  # a white-on-black print seen as the detectors expect it
    # (no second pass with the other polarity: it doubled the cost of every image without the
    # board, which is most images of a studio capture; board.yaml says which print it is)
    ids, uv, early = finder(gray, board)
    if len(ids) < cfg.min_corners:
        return BoardSearch(None, early)
    order = np.argsort(ids, kind="stable")
    ids, uv = ids[order], uv[order]
    square_px = _local_square_px(board, ids, uv)
    fallback = np.nanmedian(square_px) if np.any(np.isfinite(square_px)) else 20.0
    square_px = np.where(np.isfinite(square_px), square_px, fallback)
    sigma = np.full(len(ids), 0.1)
    fell_back = np.zeros(len(ids), dtype=bool)
    if board.kind != "aprilgrid" and cfg.refine == "symmetry":
        sym = SymmetryRefineConfig(**{**cfg.symmetry.__dict__,
                                      "radius_fraction": symmetry_radius(board, cfg.symmetry)})
        refined, s, ok = refine_corners_symmetry(gray, uv, square_px, sym,
                                                 affine=local_affine(board, ids, uv, square_px))
        sigma = np.hypot(s, cfg.sigma_floor_px)
        ok &= sigma <= cfg.max_sigma_px
        # where the symmetry refinement fails (blur, compression, a corner at the image edge),
        # the corner keeps OpenCV's position with OpenCV's uncertainty: the view is not lost
        uv = np.where(ok[:, None], refined, uv)
        sigma = np.where(ok, sigma, cfg.fallback_sigma_px)
        fell_back = ~ok
    elif cfg.refine == "subpix":
        win = int(np.clip(0.2 * np.median(square_px), 2, 8))
        uv = cv2.cornerSubPix(gray, uv.astype(np.float32).reshape(-1, 1, 2), (win, win), (-1, -1),
                              (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_MAX_ITER, 40, 1e-3))
        uv = uv.reshape(-1, 2).astype(np.float64)
    keep = _homography_inliers(board, ids, uv, square_px, cfg.homography_threshold_px)
    rejected = int(np.sum(~keep))
    ids, uv, sigma = ids[keep], uv[keep], sigma[keep]
    if len(ids) < cfg.min_corners:
        return BoardSearch(None, False)
    h, w = gray.shape[:2]
    return BoardSearch(Detection(camera=camera, frame=frame, ids=ids, uv=uv, sigma_px=sigma,
                                 image_size=(w, h), rejected=rejected,
                                 unrefined=int(np.sum(fell_back[keep]))), False)


# ----------------------------------------------------------------------------------------------
# parallel detection over a capture
def _read_item(source, bayer: str) -> tuple[np.ndarray | None, str | None]:
    """(grey image, None) or (None, warning) for an image path or a session frame."""
    from calibrate.capture_io import SessionFrame, read_session_frame
    from rig.errors import StudioError

    if isinstance(source, SessionFrame):
        try:
            return read_session_frame(source, bayer), None
        except (StudioError, OSError, ValueError) as err:
            return None, f"{source}: unreadable frame ({err})"
    img = read_gray_image(source)
    if img is None:
        return None, f"{source}: unreadable or corrupt image"
    return img, None


def read_gray_image(path) -> np.ndarray | None:
    """(H, W) uint8 grey image of an image file, ``None`` when it does not decode.

    PNG goes through imagecodecs (libpng with zlib-ng): 11.4 against OpenCV's 14.3 CPU ms for
    a 1024 px benchmark image, the biggest single cost of calibrating from image folders;
    other formats, and PNG where imagecodecs is missing, through ``cv2.imread``. 8-bit grey
    PNGs decode to the same bytes either way (tested)."""
    if str(path).lower().endswith(".png"):
        try:
            import imagecodecs
        except ImportError:
            imagecodecs = None  # type: ignore[assignment]  # cv2.imread below
        if imagecodecs is not None:
            try:
                img = imagecodecs.png_decode(Path(path).read_bytes())
            except (imagecodecs.PngError, OSError, ValueError):
                return None
            if img.dtype == np.uint16:
                img = (img >> 8).astype(np.uint8)  # as cv2.IMREAD_GRAYSCALE does
            if img.ndim == 3:
                code = {2: None, 3: cv2.COLOR_RGB2GRAY, 4: cv2.COLOR_RGBA2GRAY}[img.shape[2]]
                img = np.ascontiguousarray(img[..., 0]) if code is None else cv2.cvtColor(img, code)
            return img
    # pixels as stored, an EXIF orientation ignored, as every reader of the suite does
    # (rig.formats.images)
    return cv2.imread(str(path), cv2.IMREAD_GRAYSCALE | cv2.IMREAD_IGNORE_ORIENTATION)


def _detect_item(args: tuple) -> tuple[str, str, Detection | None, str | None, tuple[int, int] | None]:
    source, camera, frame, board, cfg = args
    img, warning = _read_item(source, cfg.bayer)
    if img is None:
        return camera, frame, None, warning, None
    try:
        det = detect_board(img, board, camera, frame, cfg)
    except cv2.error as err:
        return camera, frame, None, f"{source}: detection failed ({err.msg.strip()})", None
    return camera, frame, det, None, (img.shape[1], img.shape[0])


def _init_worker() -> None:
    cv2.setNumThreads(1)


@contextmanager
def _worker_pool(workers: int):
    """A process pool whose workers run OpenCV on one thread each: with its default (one
    thread per core) the workers' threads compete for the same cores; on the simulated ring
    the marker search of an image with the board took 8.3 CPU ms on one thread against 12.8
    on two. A forked child must not call ``cv2.setNumThreads`` (it hangs on the parent's
    thread pool), so the parent sets it before forking and restores it after."""
    ctx = multiprocessing.get_context()
    fork = ctx.get_start_method() == "fork"
    threads = cv2.getNumThreads()
    if fork:
        cv2.setNumThreads(1)
    try:
        # the workers die with this process (rig.workers): no orphan detects on after a kill
        with process_pool(workers, ctx, None if fork else _init_worker) as pool:
            yield pool
    finally:
        if fork:
            cv2.setNumThreads(threads)


def detect_capture(items: list[tuple], board: Board, config: DetectionConfig | None = None,
                   workers: int | None = None, progress: bool = True, cache=None):
    """Detect the board in every (source, camera, frame) with a process pool and a progress
    bar; a source is an image path or a :class:`calibrate.capture_io.SessionFrame`.

    ``cache``: a :class:`calibrate.resume.DetectionCache`; images it holds (same camera, frame
    and source) are not detected again, and every new result is added to it (resuming an
    interrupted run; the results are the same, in the same order).

    Returns (detections, warnings, image_sizes) where image_sizes maps camera -> (w, h).
    Unreadable images and frames are skipped with a warning each.
    """
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    from calibrate.capture_io import BAYER_MODES
    from rig.errors import ConfigError

    cfg = config or DetectionConfig()
    if cfg.bayer not in BAYER_MODES:
        raise ConfigError(f"DetectionConfig.bayer must be one of {', '.join(BAYER_MODES)}, "
                          f"got {cfg.bayer!r}")
    workers = workers or max(1, os.cpu_count() or 1)
    jobs = [(p, c, f, board, cfg) for p, c, f in items]
    detections: list[Detection] = []
    warnings: list[str] = []
    sizes: dict[str, tuple[int, int]] = {}
    if cache is not None:
        from calibrate.resume import source_id

        keys = [(c, f, source_id(p)) for p, c, f in items]
        done = cache.load()
    else:
        keys, done = [(c, f, "") for _p, c, f in items], {}
    todo = [(j, k) for j, k in zip(jobs, keys) if k not in done]
    found = dict(done)

    def keep(key, r) -> None:
        found[key] = r
        if cache is not None:
            cache.add(key[2], r)

    with Progress("[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(),
                  TimeRemainingColumn(), disable=not progress, transient=True) as bar:
        task = bar.add_task("detecting board", total=len(jobs), completed=len(jobs) - len(todo))
        if workers == 1 or len(todo) <= 1:
            for j, k in todo:
                keep(k, _detect_item(j))
                bar.advance(task)
        else:
            with _worker_pool(workers) as pool:
                for (_j, k), r in zip(todo, pool.map(_detect_item, [j for j, _ in todo],
                                                     chunksize=4)):
                    keep(k, r)
                    bar.advance(task)
        if cache is not None:
            cache.flush()
    for camera, _frame, det, warn, size in (found[k] for k in keys):
        if warn:
            warnings.append(warn)
        if size is not None:
            sizes.setdefault(camera, size)
        if det is not None:
            detections.append(det)
    return detections, warnings, sizes
