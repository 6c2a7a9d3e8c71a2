"""A real 4-webcam recording straight from its videos: caliscope's ``charuco_calibration`` test
session (1280x720 compressed webcam video, a hand-held 4 x 5 ChArUco board printed white on
black, ``timestamps.csv``; README and LICENSE beside the data, see ``data()``).

- All four cameras calibrate from the videos (``calibrate_capture`` on the folder).
- Detection finds every view plain OpenCV finds: per camera, every frame where
  ``cv2.aruco.CharucoDetector`` with ``detectInvertedMarker`` finds 6 or more corners is a view
  of ours (and so our count is at least OpenCV's).
- The board geometry is at least as good as the peer's published calibration
  (``caliscope_camera_array.toml``) by a check that uses neither our detector nor our solver:
  OpenCV's own corners, triangulated with each calibration (undistorted by OpenCV, linear
  triangulation over every camera that saw the corner), the board's known corner grid fitted
  rigidly per frame; RMS of the 3D residuals and median reprojection error of the
  triangulated corners.
"""

from __future__ import annotations

import csv
import tomllib
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibrate.pipeline import CalibrationConfig, calibrate_capture
from rig.boards import Board

av = pytest.importorskip("av")

_ROOTS = [Path(__file__).resolve().parents[1] / "data", Path(__file__).resolve().parents[1]
          / "data" / "real", Path("/work/shared/data/real")]
SET = "caliscope_charuco_4cam"
#: caliscope_charuco.toml: 4 columns x 5 rows, DICT_4X4_1000, square 5.4 cm (the override),
#: aruco_scale 0.75, inverted
SQUARE_M = 0.054
BOARD = Board.charuco((4, 5), SQUARE_M, 0.75 * SQUARE_M, "DICT_4X4_1000", inverted=True)
CAMERAS = ["cam_0", "cam_1", "cam_2", "cam_3"]
MIN_CORNERS = 6


def data() -> Path:
    for root in _ROOTS:
        if (root / SET / "cam_0.mp4").is_file():
            return root / SET
    pytest.skip(f"real data set {SET!r} not found in {', '.join(map(str, _ROOTS))}")


def opencv_corners(root: Path) -> dict[tuple[str, int], tuple[np.ndarray, np.ndarray]]:
    """(camera, decoded position) -> (ids (P,), uv (P, 2)) of plain OpenCV, every frame."""
    board = cv2.aruco.CharucoBoard((4, 5), SQUARE_M, 0.75 * SQUARE_M,
                                   cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_1000))
    params = cv2.aruco.DetectorParameters()
    params.detectInvertedMarker = True
    det = cv2.aruco.CharucoDetector(board, cv2.aruco.CharucoParameters(), params)
    out = {}
    for cam in CAMERAS:
        with av.open(str(root / f"{cam}.mp4")) as f:
            for i, frame in enumerate(f.decode(video=0)):
                uv, ids, _mc, _mi = det.detectBoard(frame.to_ndarray(format="gray"))
                if ids is not None:
                    out[(cam, i)] = (ids.reshape(-1), uv.reshape(-1, 2).astype(np.float64))
    return out


def sync_positions(root: Path) -> dict[tuple[str, int], int]:
    """(camera, sync index) -> decoded position, read from timestamps.csv as caliscope does
    (a camera's first video frame is its smallest frame_index)."""
    rows = list(csv.DictReader((root / "timestamps.csv").open()))
    first = {}
    for r in rows:
        cam = f"cam_{r['cam_id']}"
        first[cam] = min(first.get(cam, 10**9), int(r["frame_index"]))
    return {(f"cam_{r['cam_id']}", int(r["sync_index"])):
            int(r["frame_index"]) - first[f"cam_{r['cam_id']}"] for r in rows}


def peer_cameras(root: Path) -> dict[str, tuple]:
    """caliscope_camera_array.toml: camera -> (K, dist, R_cam_world, t_cam_world)."""
    with (root / "caliscope_camera_array.toml").open("rb") as f:
        t = tomllib.load(f)
    return {f"cam_{k}": (np.array(v["matrix"]), np.array(v["distortions"]),
                         np.array(v["rotation"]), np.array(v["translation"]))
            for k, v in t["cameras"].items()}


def board_geometry(cameras: dict[str, tuple], corners: dict, frames: list[int]
                   ) -> tuple[float, float]:
    """(RMS mm of the rigid board fit, median reprojection px) of OpenCV's corners
    ((camera, sync index) -> (ids, uv)) triangulated with ``cameras``, over the frame sets
    where 6+ corners were seen by 2+ cameras each."""
    grid = np.asarray(cv2.aruco.CharucoBoard(
        (4, 5), SQUARE_M, 0.75 * SQUARE_M,
        cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_1000)).getChessboardCorners(),
        np.float64)
    residuals, reproj = [], []
    for f in frames:
        views = {c: corners[(c, f)] for c in cameras if (c, f) in corners}
        X = {}
        for i in sorted(set().union(*[set(v[0].tolist()) for v in views.values()])):
            obs = [(c, v[1][v[0] == i][0]) for c, v in views.items() if i in v[0]]
            if len(obs) < 2:
                continue
            A = []
            for c, uv in obs:
                K, d, R, t = cameras[c]
                x = cv2.undistortPoints(uv.reshape(1, 1, 2), K, d).reshape(2)
                P = np.hstack([R, t.reshape(3, 1)])
                A += [x[0] * P[2] - P[0], x[1] * P[2] - P[1]]
            Xh = np.linalg.svd(np.asarray(A))[2][-1]
            X[i] = Xh[:3] / Xh[3]
            for c, uv in obs:
                K, d, R, t = cameras[c]
                p, _ = cv2.projectPoints(X[i].reshape(1, 3), cv2.Rodrigues(R)[0], t, K, d)
                reproj.append(np.linalg.norm(p.reshape(2) - uv))
        if len(X) < MIN_CORNERS:
            continue
        ids = sorted(X)
        P, Q = np.array([X[i] for i in ids]), grid[ids]
        Pc, Qc = P - P.mean(0), Q - Q.mean(0)
        U, _S, Vt = np.linalg.svd(Qc.T @ Pc)
        D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
        R = (U @ D @ Vt).T  # board -> world, rigid (no scale: a wrong scale counts)
        residuals.append(Pc - Qc @ R.T)
    e = np.concatenate(residuals)
    return 1e3 * float(np.sqrt(np.mean(np.sum(e**2, axis=1)))), float(np.median(reproj))


@pytest.fixture(scope="module")
def recording():
    root = data()
    res = calibrate_capture(root, BOARD, CalibrationConfig(), workers=2, progress=False)
    return root, res, opencv_corners(root)


@pytest.mark.slow
def test_all_four_cameras_calibrate_from_the_videos(recording):
    _root, res, _cv = recording
    assert res.rig.names == CAMERAS
    for cam in res.rig.cameras:
        assert np.isfinite(cam.K).all() and 300 < cam.fx < 1500  # 1280x720 webcams
    assert any("searched in 111 of 111 frame sets" in n for n in res.notes)  # 6 fps: it moves


@pytest.mark.slow
def test_every_view_opencv_finds_is_found(recording):
    root, res, cv = recording
    pos = sync_positions(root)
    ours = {(d.camera, pos[(d.camera, int(d.frame))]): len(d.ids) for d in res.detections}
    for cam in CAMERAS:
        theirs = {i for (c, i), (ids, _uv) in cv.items() if c == cam and len(ids) >= MIN_CORNERS}
        mine = {i for (c, i) in ours if c == cam}
        assert theirs <= mine, f"{cam}: views OpenCV finds and we do not: {sorted(theirs - mine)}"
        assert len(mine) >= len(theirs)


@pytest.mark.slow
def test_board_geometry_at_least_as_good_as_the_peer(recording):
    root, res, cv = recording
    ours = {c.name: (np.asarray(c.K), np.asarray(c.dist), np.asarray(c.R_cam_world),
                     np.asarray(c.t_cam_world)) for c in res.rig.cameras}
    # frames that belong together: the same sync index
    by_sync = {(c, s): cv[(c, p)] for (c, s), p in sync_positions(root).items() if (c, p) in cv}
    frames = sorted({s for (_c, s) in by_sync})
    rms_ours, rep_ours = board_geometry(ours, by_sync, frames)
    rms_peer, rep_peer = board_geometry(peer_cameras(root), by_sync, frames)
    # measured: 0.94 mm and 0.68 px against the peer's 1.08 mm and 0.74 px
    assert rms_ours <= rms_peer and rep_ours <= rep_peer, (rms_ours, rep_ours, rms_peer, rep_peer)


#: webcam footage at its worst: a third of the contrast, JPEG quality 15. On it the inverted
#: image alone lost 7 of the views OpenCV's recipe (detectInvertedMarker) finds
LOW_CONTRAST, JPEG_QUALITY = 0.35, 15


@pytest.mark.slow
@pytest.mark.parametrize("cam", ["cam_0", "cam_1"])
def test_degraded_views_opencv_finds_are_found(cam):
    from calibrate.detect import detect_board

    root = data()
    board = cv2.aruco.CharucoBoard((4, 5), SQUARE_M, 0.75 * SQUARE_M,
                                   cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_1000))
    params = cv2.aruco.DetectorParameters()
    params.detectInvertedMarker = True
    det = cv2.aruco.CharucoDetector(board, cv2.aruco.CharucoParameters(), params)
    lost, theirs, ours = [], 0, 0
    with av.open(str(root / f"{cam}.mp4")) as f:
        for i, frame in enumerate(f.decode(video=0)):
            g = frame.to_ndarray(format="gray").astype(np.float32)
            g = np.clip(100 + LOW_CONTRAST * (g - 100), 0, 255).astype(np.uint8)
            g = cv2.imdecode(cv2.imencode(".jpg", g, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])[1],
                             cv2.IMREAD_GRAYSCALE)
            _uv, ids, _mc, _mi = det.detectBoard(g)
            d = detect_board(g, BOARD, cam, str(i))
            theirs += ids is not None and len(ids) >= MIN_CORNERS
            ours += d is not None
            if ids is not None and len(ids) >= MIN_CORNERS and d is None:
                lost.append(i)
    assert not lost and ours >= theirs, (lost, ours, theirs)
