"""The calibration pipeline: detections -> seed -> joint refinement -> world frame -> rig.

``calibrate_detections`` is the solver entry point (used by the CLI, the benchmark and tests);
``calibrate_capture`` adds image discovery and parallel detection.
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from calibrate.bundle import BundleAdjuster, BundleConfig, BundleResult, BundleState, Observation
from calibrate.capture_io import open_capture
from calibrate.detect import Detection, DetectionConfig, detect_capture
from calibrate.initial_estimate import init_extrinsics, init_intrinsics
from calibrate.video import FrameSampling
from rig.boards import Board
from rig.camera import Camera
from rig.errors import StudioError
from rig.geometry.rotations import rodrigues_to_matrix
from rig.rig import Rig, TriggerConfig, WorldFrame

LENS_MODELS = {"opencv5": 5, "opencv4": 4, "rational": 8, "thin-prism": 12}


class NoDetectionsError(StudioError):
    """The board was not found at all."""


@dataclass
class CalibrationConfig:
    """Options of ``studio calibrate``."""

    model: str = "opencv5"
    """Lens model: opencv5 (k1 k2 p1 p2 k3, default), opencv4, rational (8), thin-prism (12)."""
    weighting: str = "sigma"
    """``sigma``: weight each corner by 1 / its estimated sigma; ``uniform``: all ones."""
    ref_camera: int = 0
    floor_frame: str | None = None
    """Frame name in which the board lies on the floor: world = that board (z up, origin at
    its centre). ``None``: world = the first camera."""
    bundle: BundleConfig = field(default_factory=BundleConfig)
    detection: DetectionConfig = field(default_factory=DetectionConfig)
    sampling: FrameSampling = field(default_factory=FrameSampling)
    """Video captures: which frames are searched for the board (still ones are skipped)."""
    min_views_per_camera: int = 4
    lens_mode: str = "prior"
    """How lenses calibrated beforehand (``lenses=`` of :func:`calibrate_detections`: intrinsic
    takes, a previous calibration) enter the solve: ``prior`` (a Gaussian prior with the take's
    covariance, default; a file's lenses, which have none, stay held) or ``held`` (fixed).
    docs/calibration.md section 2 has the measurement that chose the default."""


@dataclass
class CalibrationResult:
    rig: Rig
    detections: list[Detection]
    observations: list[Observation]
    frames: list[str]
    """Frame names, indexed by ``Observation.frame``."""
    bundle: BundleResult
    state_ref: BundleState
    """The solution in the reference camera's frame."""
    T_world_ref: np.ndarray
    """(4, 4) reference-camera frame -> world."""
    tree_edges: list[tuple[int, int, int]]
    warnings: list[str] = field(default_factory=list)
    board: Board | None = None
    notes: list[str] = field(default_factory=list)
    """What the input stage did, for people (video: how many frame sets were searched)."""
    lenses: dict = field(default_factory=dict)
    """camera name -> :class:`calibrate.lenses.Lens` calibrated beforehand and used by the
    solve (empty: every lens was solved from these board views)."""
    bundle_config: BundleConfig | None = None
    """The joint solve's options (lenses held or their priors included)."""


def _T_from_rt(rt: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = rodrigues_to_matrix(rt[:3])
    T[:3, 3] = rt[3:]
    return T


def floor_world_from_board(board: Board) -> np.ndarray:
    """T_world_board of a board lying face up on the floor: origin at its centre, z up.

    The board frame's z points into the board, i.e. down for a face-up board: world z = -z_b,
    world x = x_b, world y = -y_b.
    """
    T = np.eye(4)
    T[:3, :3] = np.diag([1.0, -1.0, -1.0])
    T[:3, 3] = -T[:3, :3] @ board.center_board
    return T


def detections_to_observations(detections: list[Detection], cameras: list[str],
                               weighting: str = "sigma") -> tuple[list[Observation], list[str]]:
    frames = sorted({d.frame for d in detections}, key=_natural)
    fidx = {f: i for i, f in enumerate(frames)}
    cidx = {c: i for i, c in enumerate(cameras)}
    obs = []
    for d in detections:
        if d.camera not in cidx:
            continue
        if weighting == "sigma":
            s = np.asarray(d.sigma_px, dtype=np.float64)
            w = np.median(s) / s  # relative weights, median 1
            w = np.clip(w, 0.1, 4.0)
        else:
            w = np.ones(len(d.ids))
        obs.append(Observation(cidx[d.camera], fidx[d.frame], d.ids, d.uv, w))
    return obs, frames


def _natural(s: str):
    from calibrate.capture_io import natural_key

    return natural_key(s)


def calibrate_detections(detections: list[Detection], board: Board, cameras: list[str],
                         image_sizes: dict[str, tuple[int, int]],
                         config: CalibrationConfig | None = None,
                         lenses: dict | None = None) -> CalibrationResult:
    """Solve intrinsics and extrinsics of ``cameras`` from board detections. ``lenses``:
    camera name -> :class:`calibrate.lenses.Lens` calibrated beforehand (its own take, a
    previous calibration), held or a prior (``config.lens_mode``)."""
    from calibrate.lenses import lens_bundle_options, lenses_by_index

    cfg = config or CalibrationConfig()
    if cfg.model not in LENS_MODELS:
        raise StudioError(f"unknown lens model {cfg.model!r}; choose one of {', '.join(LENS_MODELS)}")
    n_dist = LENS_MODELS[cfg.model]
    if not detections:
        raise NoDetectionsError("the board was not detected in any image")
    seen = {d.camera for d in detections}
    never = [c for c in cameras if c not in seen]
    if never:
        raise StudioError(
            f"camera(s) {', '.join(never)} never saw the board: 0 usable views. Record board "
            f"views for them (hold the board where they and their neighbours see it).")
    obs, frames = detections_to_observations(detections, cameras, cfg.weighting)
    obj = board.corner_points()
    sizes = [image_sizes[c] for c in cameras]
    held = lenses_by_index(lenses or {}, cameras, sizes, n_dist)
    intr0 = init_intrinsics(obj, obs, len(cameras), sizes, cameras, n_dist=n_dist,
                            min_views=cfg.min_views_per_camera,
                            given={c: lens.intrinsics for c, lens in held.items()})
    ini = init_extrinsics(obj, obs, intr0, len(frames), cameras, ref_camera=cfg.ref_camera)
    obs_used = [o for o, ok in zip(obs, ini.board_pose_ok) if ok]
    bcfg = BundleConfig(**{**cfg.bundle.__dict__, "n_dist": n_dist,
                           **lens_bundle_options(held, cfg.lens_mode)})
    result = BundleAdjuster(obj, obs_used, bcfg, image_sizes=sizes).solve(ini.state)
    state = result.state
    # world frame
    if cfg.floor_frame is not None:
        if cfg.floor_frame not in frames:
            raise StudioError(f"floor frame {cfg.floor_frame!r}: the board was not detected in "
                              f"that frame by any camera")
        f = frames.index(cfg.floor_frame)
        T_world_ref = floor_world_from_board(board) @ np.linalg.inv(_T_from_rt(state.rt_ref_board[f]))
        world = WorldFrame(kind="floor-board", up="z",
                           description=f"board lying on the floor in frame {cfg.floor_frame}: "
                                       "z up, origin at the board centre")
    else:
        T_world_ref = np.eye(4)
        world = WorldFrame(kind="first-camera", up="-y",
                           description=f"world frame = camera {cameras[cfg.ref_camera]}'s frame")
    T_ref_world = np.linalg.inv(T_world_ref)
    cams = []
    for c, name in enumerate(cameras):
        intr = state.intrinsics[c]
        T_cam_world = _T_from_rt(state.rt_cam_ref[c]) @ T_ref_world
        cams.append(Camera(name=name, image_size=sizes[c],
                           K=np.array([[intr[0], 0, intr[2]], [0, intr[1], intr[3]], [0, 0, 1]]),
                           dist=intr[4:], R_cam_world=T_cam_world[:3, :3],
                           t_cam_world=T_cam_world[:3, 3]))
    rig = Rig(cams, TriggerConfig(), world)
    return CalibrationResult(rig=rig, detections=detections, observations=obs_used, frames=frames,
                             bundle=result, state_ref=state, T_world_ref=T_world_ref,
                             tree_edges=ini.tree_edges, board=board,
                             lenses={cameras[c]: lens for c, lens in held.items()},
                             bundle_config=bcfg,
                             warnings=[w for lens in held.values() for w in lens.warnings])


def calibrate_capture(capture: str | Path, board: Board, config: CalibrationConfig | None = None,
                      camera_order: list[str] | None = None, workers: int | None = None,
                      progress: bool = True, cache=None,
                      lenses: dict | None = None) -> CalibrationResult:
    """Detect the board in every image of a capture folder, every frame of a recorded
    session, or the moving frames of videos (:func:`calibrate.capture_io.open_capture`,
    :mod:`calibrate.video`) and calibrate. ``cache``: a
    :class:`calibrate.resume.DetectionCache` (image folders, sessions and videos), for resuming
    an interrupted run. ``lenses``: as :func:`calibrate_detections`."""
    cfg = config or CalibrationConfig()
    cap = open_capture(capture, camera_order)
    notes: list[str] = []
    if cap.kind == "video":
        from calibrate.video import detect_video

        try:
            vd = detect_video(cap.source, board, cfg.detection, cfg.sampling,
                              workers or max(1, os.cpu_count() or 1), progress, cache=cache)
        finally:
            cap.source.close()
        detections, warnings, sizes = vd.detections, vd.warnings, vd.image_sizes
        searched = f"{vd.detected_sets} of {vd.frame_sets} frame sets"
        notes.append(f"video, {len(cap.cameras)} cameras: board searched in {searched} (in the "
                     f"others nothing moved by min_motion {cfg.sampling.min_motion:g})")
        notes.append(f"video frames: {vd.decoded} decoded, {vd.searched} searched, "
                     f"{vd.quick_rejects} of them ended by the quick no-board test, "
                     f"{len(vd.detections)} with the board")
        n_items, what = vd.detected_sets * len(cap.cameras), f"frames ({searched} searched)"
    else:
        items = [(p, c, f) for (c, f), p in cap.images.items()]
        detections, warnings, sizes = detect_capture(items, board, cfg.detection, workers,
                                                     progress, cache=cache)
        n_items, what = len(items), "frames" if cap.kind == "session" else "images"
    if not detections:
        raise NoDetectionsError(
            f"{capture}: the board was not detected in any of {n_items} {what}. Expected "
            f"{board.describe()}. Check the board description (type, dictionary, square and "
            f"marker sizes, squares across x down; a white-on-black print needs inverted: "
            f"true).")
    for c, size in cap.image_sizes.items():
        sizes.setdefault(c, size)
    missing_size = [c for c in cap.cameras if c not in sizes]
    if missing_size:
        raise StudioError(f"camera(s) {', '.join(missing_size)}: no readable image")
    res = calibrate_detections(detections, board, cap.cameras, sizes, cfg, lenses)
    res.warnings = warnings + res.warnings
    res.notes = notes + res.notes
    return res
