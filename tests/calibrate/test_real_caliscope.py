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
  triangulated corners (``bench/real_caliscope.py``, which the benchmark's real-data row
  shares).
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from bench.real_caliscope import (
    BOARD,
    CAMERAS,
    MIN_CORNERS,
    ROOTS,
    SET,
    board_geometry,
    corners_by_sync,
    find_data,
    opencv_corners,
    opencv_detector,
    peer_cameras,
    rig_cameras,
    sync_positions,
)
from calibrate.pipeline import CalibrationConfig, calibrate_capture

av = pytest.importorskip("av")


def data():
    root = find_data()
    if root is None:
        pytest.skip(f"real data set {SET!r} not found in {', '.join(map(str, ROOTS))}")
    return root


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
    by_sync = corners_by_sync(root, cv)  # frames that belong together: the same sync index
    frames = sorted({s for (_c, s) in by_sync})
    ours = board_geometry(rig_cameras(res.rig), by_sync, frames)
    peer = board_geometry(peer_cameras(root), by_sync, frames)
    rms_ours, rep_ours = ours["rms_mm"], ours["median_reprojection_px"]
    rms_peer, rep_peer = peer["rms_mm"], peer["median_reprojection_px"]
    # measured: 0.98 mm and 0.68 px against the peer's 1.09 mm and 0.74 px (45 frame sets;
    # bench/bench_calibration.py --real-only)
    assert rms_ours <= rms_peer and rep_ours <= rep_peer, (rms_ours, rep_ours, rms_peer, rep_peer)


#: webcam footage at its worst: a third of the contrast, JPEG quality 15. On it the inverted
#: image alone lost 7 of the views OpenCV's recipe (detectInvertedMarker) finds
LOW_CONTRAST, JPEG_QUALITY = 0.35, 15


@pytest.mark.slow
@pytest.mark.parametrize("cam", ["cam_0", "cam_1"])
def test_degraded_views_opencv_finds_are_found(cam):
    from calibrate.detect import detect_board

    root = data()
    det = opencv_detector()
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
