"""The peer calibrators, run on the same detections as ours: mrcal and ``cv2.calibrateMultiview``.

Both are used as their own tools use them, so the benchmark (bench/bench_calibration.py) compares
solvers rather than set-ups:

- :func:`solve_mrcal`: the staged solve of ``mrcal-calibrate-cameras`` through mrcal's Python
  API (the command itself refuses more than 10 cameras): ``mrcal.seed_stereographic``, a
  geometry-only and then a geometry + core solve of the stereographic seed, the intrinsics
  expanded to the requested model with tiny random distortions, then the full solve with
  outlier rejection and regularization. The board is a grid of ``(rows - 1) x (cols - 1)``
  corners with spacing ``square_size_m``; missing corners carry weight -1.
- :func:`solve_cv2_multiview`: OpenCV 5's ``cv2.calibrateMultiview`` on full board views only
  (a partial view wrecks it, docs/implementation-notes.md Sec. 1), intrinsics seeded per camera by
  ``cv2.calibrateCamera``.

Both return a :class:`rig.rig.Rig` whose world frame is the first camera's frame, with the
solver's own statistics under ``rig.extra["solver"]``.
"""

from __future__ import annotations

import time
from collections import defaultdict

import cv2
import numpy as np

from calibrate.detect import Detection
from rig.boards import Board
from rig.camera import Camera
from rig.errors import ConfigError, StudioError
from rig.geometry.rotations import rodrigues_to_matrix
from rig.rig import Rig, TriggerConfig, WorldFrame

#: mrcal lens models this module turns into OpenCV cameras (same coefficient order).
MRCAL_OPENCV_MODELS = {"LENSMODEL_OPENCV4": 4, "LENSMODEL_OPENCV5": 5, "LENSMODEL_OPENCV8": 8,
                       "LENSMODEL_OPENCV12": 12}


def _check_grid_board(board: Board, who: str) -> None:
    if board.kind == "aprilgrid" or board.double_sided:
        raise ConfigError(f"{who} takes a one-sided chessboard or ChArUco board (a regular grid "
                          f"of corners); got {board.describe()}")


def _by_camera(detections: list[Detection], cameras: list[str]) -> dict[str, list[Detection]]:
    out: dict[str, list[Detection]] = defaultdict(list)
    for d in detections:
        if d.camera in cameras:
            out[d.camera].append(d)
    never = [c for c in cameras if not out.get(c)]
    if never:
        raise StudioError(f"camera(s) {', '.join(never)} never saw the board")
    return out


def _rig_from_solution(cameras: list[str], image_sizes: dict[str, tuple[int, int]],
                       intrinsics: np.ndarray, R_cam_ref: list[np.ndarray],
                       t_cam_ref: list[np.ndarray], solver: dict) -> Rig:
    cams = []
    for c, name in enumerate(cameras):
        fx, fy, cx, cy = intrinsics[c][:4]
        width, height = image_sizes[name]
        cams.append(Camera(name=name, image_size=(width, height),
                           K=np.array([[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]]),
                           dist=np.asarray(intrinsics[c][4:], dtype=np.float64),
                           R_cam_world=R_cam_ref[c], t_cam_world=t_cam_ref[c]))
    world = WorldFrame(kind="first-camera", up="-y",
                       description=f"world frame = camera {cameras[0]}'s frame")
    return Rig(cams, TriggerConfig(), world, extra={"solver": solver})


# ----------------------------------------------------------------------------------------------
# mrcal
def _focal_seed(board: Board, dets: list[Detection], size: tuple[int, int]) -> float:
    """Zhang's closed-form focal length from the views' homographies (principal point at the
    image centre): mrcal-calibrate-cameras asks the user for ``--focal``; this is that guess."""
    obj = board.corner_points()
    views = sorted(dets, key=lambda d: -len(d.ids))[:40]
    objp = [obj[d.ids].astype(np.float32) for d in views if len(d.ids) >= 6]
    imgp = [d.uv.astype(np.float32).reshape(-1, 1, 2) for d in views if len(d.ids) >= 6]
    K = cv2.initCameraMatrix2D(objp, imgp, tuple(size))
    f = float(0.5 * (K[0, 0] + K[1, 1]))
    return f if np.isfinite(f) and f > 0 else 0.9 * max(size)


def mrcal_problem(detections: list[Detection], board: Board, cameras: list[str],
                  weights: str = "uniform") -> tuple[np.ndarray, np.ndarray, list[str]]:
    """The board observations in mrcal's layout.

    Returns ``observations`` (N, rows - 1, cols - 1, 3) of (x, y, weight) with weight -1 for
    missing corners, ``indices_frame_camera`` (N, 2) int32 sorted by frame then camera with the
    frames renumbered 0, 1, ... in natural order, and the frame names.
    ``weights``: ``uniform`` (1 for every corner, as with OpenCV corners) or ``sigma``
    (the median sigma over each corner's own sigma: the detector's relative weights).
    """
    from calibrate.capture_io import natural_key

    _check_grid_board(board, "mrcal")
    if weights not in ("uniform", "sigma"):
        raise ConfigError(f"weights must be 'uniform' or 'sigma', got {weights!r}")
    cols, rows = board.chessboard_pattern_size
    cidx = {c: i for i, c in enumerate(cameras)}
    dets = [d for d in detections if d.camera in cidx and len(d.ids)]
    frames = sorted({d.frame for d in dets}, key=natural_key)
    fidx = {f: i for i, f in enumerate(frames)}
    dets.sort(key=lambda d: (fidx[d.frame], cidx[d.camera]))
    obs = np.full((len(dets), rows, cols, 3), -1.0)
    for k, d in enumerate(dets):
        r, c = np.divmod(np.asarray(d.ids), cols)
        obs[k, r, c, :2] = d.uv
        if weights == "sigma":
            s = np.asarray(d.sigma_px, dtype=np.float64)
            obs[k, r, c, 2] = np.clip(np.median(s) / s, 0.1, 4.0)
        else:
            obs[k, r, c, 2] = 1.0
    idx = np.array([(fidx[d.frame], cidx[d.camera]) for d in dets], dtype=np.int32).reshape(-1, 2)
    return obs, idx, frames


def solve_mrcal(detections: list[Detection], board: Board, cameras: list[str],
                image_sizes: dict[str, tuple[int, int]], lensmodel: str = "LENSMODEL_OPENCV5",
                *, weights: str = "uniform", solve_board_warp: bool = False,
                rng: np.random.Generator | None = None) -> Rig:
    """mrcal's staged calibration of ``cameras`` (world = the first camera).

    Args:
        detections: board corners per (camera, frame), e.g. from ``calibrate.detect``.
        board: a one-sided chessboard or ChArUco board.
        cameras: camera names in rig order; the first is mrcal's reference camera.
        image_sizes: camera -> (width, height).
        lensmodel: an mrcal OpenCV model (``LENSMODEL_OPENCV4/5/8/12``).
        weights: ``uniform`` or ``sigma`` (see :func:`mrcal_problem`).
        solve_board_warp: also solve mrcal's board flex (``calobject_warp``), as
            mrcal-calibrate-cameras does unless told not to; off by default (flat boards).
        rng: draws the tiny initial distortions mrcal seeds with (default seed 0).
    Returns:
        The rig; ``rig.extra["solver"]`` holds ``rms_px`` (per coordinate), ``n_outliers``,
        ``n_corners``, ``solve_s`` and the board warp when solved.
    """
    import mrcal

    if lensmodel not in MRCAL_OPENCV_MODELS:
        raise ConfigError(f"lensmodel must be one of {', '.join(MRCAL_OPENCV_MODELS)}, "
                          f"got {lensmodel!r}")
    rng = rng or np.random.default_rng(0)
    t0 = time.perf_counter()
    per_cam = _by_camera(detections, cameras)
    obs, idx_fc, _frames = mrcal_problem(detections, board, cameras, weights)
    sizes = np.array([image_sizes[c] for c in cameras], dtype=np.int32)
    focal = [_focal_seed(board, per_cam[c], image_sizes[c]) for c in cameras]
    assert board.square_size_m is not None  # a chessboard or charuco board
    spacing = float(board.square_size_m)
    idx3 = np.column_stack([idx_fc, idx_fc[:, 1] - 1]).astype(np.int32)
    try:
        intr, rt_cam_ref, rt_ref_frame = mrcal.seed_stereographic(
            imagersizes=sizes, focal_estimate=focal, indices_frame_camera=idx_fc,
            observations=obs, object_spacing=spacing)
        common = dict(observations_board=obs, indices_frame_camintrinsics_camextrinsics=idx3,
                      imagersizes=sizes, calibration_object_spacing=spacing,
                      do_optimize_calobject_warp=False, do_apply_outlier_rejection=False,
                      do_apply_regularization=False, verbose=False)
        # stage 1: geometry only; stage 2: geometry and the stereographic core
        for core in (False, True):
            mrcal.optimize(intrinsics=intr, rt_cam_ref=rt_cam_ref, rt_ref_frame=rt_ref_frame,
                           lensmodel="LENSMODEL_STEREOGRAPHIC", do_optimize_intrinsics_core=core,
                           do_optimize_intrinsics_distortions=False, **common)
        n_new = mrcal.lensmodel_num_params(lensmodel) - intr.shape[-1]
        intr = np.hstack([intr, (rng.random((len(cameras), n_new)) - 0.5) * 2e-6])
        inputs = dict(
            intrinsics=np.ascontiguousarray(intr), rt_cam_ref=rt_cam_ref, rt_ref_frame=rt_ref_frame,
            points=None, observations_board=obs, indices_frame_camintrinsics_camextrinsics=idx3,
            observations_point=None, indices_point_camintrinsics_camextrinsics=None,
            lensmodel=lensmodel, imagersizes=sizes, calobject_warp=None,
            do_optimize_intrinsics_core=True, do_optimize_intrinsics_distortions=True,
            do_optimize_extrinsics=True, do_optimize_frames=True,
            do_optimize_calobject_warp=False, calibration_object_spacing=spacing,
            do_apply_outlier_rejection=True, do_apply_regularization=True, verbose=False)
        missing = int(np.sum(obs[..., 2] <= 0))  # mrcal marks its outliers in place
        stats = mrcal.optimize(**inputs)
        if solve_board_warp:
            inputs["calobject_warp"] = np.zeros(2)
            inputs["do_optimize_calobject_warp"] = True
            stats = mrcal.optimize(**inputs)
    except Exception as err:  # mrcal raises plain Exception / RuntimeError on bad problems
        raise StudioError(f"mrcal failed: {err}") from None
    n_corners = int(np.sum(obs[..., 2] > 0))
    R = [np.eye(3)] + [rodrigues_to_matrix(rt[:3]) for rt in inputs["rt_cam_ref"]]
    t = [np.zeros(3)] + [np.asarray(rt[3:], dtype=np.float64) for rt in inputs["rt_cam_ref"]]
    solver = {"name": "mrcal", "lensmodel": lensmodel,
              "rms_px": float(stats["rms_reproj_error__pixels"]),
              "n_outliers": int(np.sum(obs[..., 2] <= 0)) - missing,
              "n_corners": n_corners, "solve_s": time.perf_counter() - t0}
    if solve_board_warp:
        solver["calobject_warp_m"] = [float(v) for v in inputs["calobject_warp"]]
    return _rig_from_solution(cameras, image_sizes, inputs["intrinsics"], R, t, solver)


# ----------------------------------------------------------------------------------------------
# cv2.calibrateMultiview
def solve_cv2_multiview(detections: list[Detection], board: Board, cameras: list[str],
                        image_sizes: dict[str, tuple[int, int]]) -> Rig:
    """``cv2.calibrateMultiview`` (OpenCV >= 5) on the full board views (world = first camera).

    Per-camera intrinsics (k1 k2 p1 p2 k3) are seeded by ``cv2.calibrateCamera`` on that
    camera's full views and passed with ``CALIB_USE_INTRINSIC_GUESS``. OpenCV's outputs:
    ``Rs`` are Rodrigues vectors and ``x_cam_i = R_i x_cam_0 + T_i``.
    ``rig.extra["solver"]``: ``rms_px`` (OpenCV's per-point RMS), ``n_views``, ``n_corners``,
    ``solve_s``.
    """
    if not hasattr(cv2, "calibrateMultiview"):
        raise StudioError(f"cv2.calibrateMultiview needs OpenCV >= 5; this is {cv2.__version__}")
    _check_grid_board(board, "cv2.calibrateMultiview")
    from calibrate.capture_io import natural_key

    t0 = time.perf_counter()
    P = board.corners_per_face
    full = [d for d in detections if d.camera in cameras and len(d.ids) == P]
    per_cam = _by_camera(full, cameras)  # raises if a camera has no full view
    frames = sorted({d.frame for d in full}, key=natural_key)
    fidx = {f: i for i, f in enumerate(frames)}
    C, F = len(cameras), len(frames)
    obj = board.corner_points().astype(np.float32)
    image_points = np.full((C, F, P, 2), -1.0, dtype=np.float32)
    mask = np.zeros((C, F), dtype=np.uint8)
    for c, name in enumerate(cameras):
        for d in per_cam[name]:
            image_points[c, fidx[d.frame]] = d.uv[np.argsort(d.ids)]
            mask[c, fidx[d.frame]] = 1
    Ks, dists = [], []
    for c, name in enumerate(cameras):
        views = np.flatnonzero(mask[c])
        if len(views) < 3:
            raise StudioError(f"cv2.calibrateMultiview: camera {name!r} has {len(views)} full "
                              f"board view(s); its intrinsics seed needs at least 3")
        _rms, K, dist, _r, _t = cv2.calibrateCamera(
            [obj] * len(views), [image_points[c, f].reshape(-1, 1, 2) for f in views],
            tuple(image_sizes[name]), None, None)
        Ks.append(K)
        dists.append(dist.reshape(1, -1))
    sizes = [tuple(int(v) for v in image_sizes[c]) for c in cameras]
    models = np.full(C, cv2.CALIB_MODEL_PINHOLE, dtype=np.uint8)
    try:
        rms, Ks, dists, Rs, Ts = cv2.calibrateMultiview(  # type: ignore[call-overload]  # stub
            [obj] * F, list(image_points), sizes, mask, models, Ks, dists, None, None,
            flagsForIntrinsics=np.zeros(C, dtype=int), flags=cv2.CALIB_USE_INTRINSIC_GUESS)
    except cv2.error as err:
        raise StudioError(f"cv2.calibrateMultiview failed: {err.msg.strip()}") from None
    intr = np.array([[K[0, 0], K[1, 1], K[0, 2], K[1, 2], *np.asarray(d).reshape(-1)[:5]]
                     for K, d in zip(Ks, dists)])
    R = [rodrigues_to_matrix(np.asarray(r, dtype=np.float64).reshape(3)) for r in Rs]
    t = [np.asarray(v, dtype=np.float64).reshape(3) for v in Ts]
    solver = {"name": "cv2.calibrateMultiview", "rms_px": float(rms),
              "n_views": int(mask.sum()), "n_corners": int(mask.sum()) * P,
              "n_outliers": 0, "solve_s": time.perf_counter() - t0}
    return _rig_from_solution(cameras, image_sizes, intr, R, t, solver)


__all__ = ["MRCAL_OPENCV_MODELS", "mrcal_problem", "solve_cv2_multiview", "solve_mrcal"]
