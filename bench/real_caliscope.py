"""An independent check of a calibration of caliscope's real 4-webcam recording (the
``charuco_calibration`` test session of mprib/caliscope: 1280x720 compressed webcam video, a
hand-held 4 x 5 ChArUco board printed white on black, ``timestamps.csv``; README and LICENSE
beside the data), shared by ``tests/calibrate/test_real_caliscope.py`` and the real-data row of
``bench/bench_calibration.py``.

The board geometry (:func:`board_geometry`) uses neither our detector nor our solver: OpenCV's
own corners (``cv2.aruco.CharucoDetector`` with ``detectInvertedMarker``, every frame), matched
across cameras by ``timestamps.csv`` read as caliscope reads it, undistorted by OpenCV and
triangulated linearly (DLT) over every camera that saw the corner, the board's known corner
grid fitted rigidly in each frame set where 6+ corners were triangulated (no scale: a wrong
scale counts); the figures are the RMS of the 3D residuals and the median reprojection error
of the triangulated corners. Any calibration given as ``camera -> (K, dist, R_cam_world,
t_cam_world)`` is scored the same way: ours (:func:`rig_cameras`) and the peer's published
one (:func:`peer_cameras`, ``caliscope_camera_array.toml``).
"""

from __future__ import annotations

import csv
import tomllib
from pathlib import Path

import cv2
import numpy as np

from rig.boards import Board

SET = "caliscope_charuco_4cam"
ROOTS = [Path(__file__).resolve().parents[1] / "tests" / "data",
         Path(__file__).resolve().parents[1] / "tests" / "data" / "real",
         Path("/work/shared/data/real")]
#: caliscope_charuco.toml: 4 columns x 5 rows, DICT_4X4_1000, square 5.4 cm (the override),
#: aruco_scale 0.75, inverted
SQUARE_M = 0.054
BOARD = Board.charuco((4, 5), SQUARE_M, 0.75 * SQUARE_M, "DICT_4X4_1000", inverted=True)
CAMERAS = ["cam_0", "cam_1", "cam_2", "cam_3"]
MIN_CORNERS = 6


def find_data() -> Path | None:
    """The recording's folder, or ``None`` where it is not installed."""
    for root in ROOTS:
        if (root / SET / "cam_0.mp4").is_file():
            return root / SET
    return None


def opencv_board():
    return cv2.aruco.CharucoBoard((4, 5), SQUARE_M, 0.75 * SQUARE_M,
                                  cv2.aruco.getPredefinedDictionary(cv2.aruco.DICT_4X4_1000))


def opencv_detector():
    """Plain OpenCV as its users detect this print: ``CharucoDetector``, ``detectInvertedMarker``."""
    params = cv2.aruco.DetectorParameters()
    params.detectInvertedMarker = True
    return cv2.aruco.CharucoDetector(opencv_board(), cv2.aruco.CharucoParameters(), params)


def opencv_corners(root: Path) -> dict[tuple[str, int], tuple[np.ndarray, np.ndarray]]:
    """(camera, decoded position) -> (ids (P,), uv (P, 2)) of plain OpenCV, every frame."""
    import av

    det = opencv_detector()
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
    with (root / "timestamps.csv").open() as fh:
        rows = list(csv.DictReader(fh))
    first: dict[str, int] = {}
    for r in rows:
        cam = f"cam_{r['cam_id']}"
        first[cam] = min(first.get(cam, 10**9), int(r["frame_index"]))
    return {(f"cam_{r['cam_id']}", int(r["sync_index"])):
            int(r["frame_index"]) - first[f"cam_{r['cam_id']}"] for r in rows}


def corners_by_sync(root: Path, corners: dict) -> dict[tuple[str, int], tuple]:
    """:func:`opencv_corners` keyed by (camera, sync index): frames that belong together."""
    return {(c, s): corners[(c, p)] for (c, s), p in sync_positions(root).items()
            if (c, p) in corners}


def peer_cameras(root: Path) -> dict[str, tuple]:
    """caliscope_camera_array.toml: camera -> (K, dist, R_cam_world, t_cam_world)."""
    with (root / "caliscope_camera_array.toml").open("rb") as f:
        t = tomllib.load(f)
    return {f"cam_{k}": (np.array(v["matrix"]), np.array(v["distortions"]),
                         np.array(v["rotation"]), np.array(v["translation"]))
            for k, v in t["cameras"].items()}


def rig_cameras(rig) -> dict[str, tuple]:
    """A :class:`rig.rig.Rig` as camera -> (K, dist, R_cam_world, t_cam_world)."""
    return {c.name: (np.asarray(c.K), np.asarray(c.dist), np.asarray(c.R_cam_world),
                     np.asarray(c.t_cam_world)) for c in rig.cameras}


def board_geometry(cameras: dict[str, tuple], corners: dict, frames: list[int]) -> dict:
    """The board-geometry score (module docstring) of ``cameras`` on OpenCV's ``corners``
    ((camera, sync index) -> (ids, uv)) over ``frames``: ``rms_mm`` (3D residuals of the rigid
    board fits), ``median_mm``, ``median_reprojection_px``, ``frame_sets`` and ``corners``
    scored."""
    grid = np.asarray(opencv_board().getChessboardCorners(), np.float64)
    residuals, reproj = [], []
    for f in frames:
        views = {c: corners[(c, f)] for c in cameras if (c, f) in corners}
        if not views:
            continue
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
    e = np.linalg.norm(np.concatenate(residuals), axis=1)
    return {"rms_mm": 1e3 * float(np.sqrt(np.mean(e**2))), "median_mm": 1e3 * float(np.median(e)),
            "median_reprojection_px": float(np.median(reproj)), "frame_sets": len(residuals),
            "corners": int(e.size)}
