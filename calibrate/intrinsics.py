"""Intrinsics from each camera's own take: the first stage of a two-stage calibration.

A studio waves the board in front of each camera alone, close enough to fill a good part of
the image and into every corner, then records the extrinsic take. ``studio calibrate
--intrinsic-capture DIR`` reads one take per camera from ``DIR``:

- ``DIR/<camera>.mp4`` (any container PyAV reads, :data:`rig.formats.frames.VIDEO_SUFFIXES`);
- ``DIR/<camera>/<frame>.png|jpg|...``, a folder of images;
- ``DIR/<camera>/<name>.mp4``, one video in a camera folder.

Other files (``board.yaml``, notes) and ``ground_truth/`` are ignored. The takes are not
synchronised and need not share a length; each is detected on its own, with the board and
detection options of the extrinsic take (videos subsampled by the same motion rule,
:mod:`calibrate.video`).

Each lens is solved alone (:func:`calibrate_take`) by the suite's own joint solve with one
camera: ``cv2.calibrateCamera`` seeds it, then :class:`calibrate.bundle.BundleAdjuster`
refines the same lens model with the same corner weights, outlier rejection and k3 prior as
the extrinsic solve, the camera's pose being the fixed gauge. The take's quality figures are
those of the extrinsic solve (:func:`calibrate.quality.camera_quality`: RMS, the 8 x 8
coverage grid; mrcal's projection uncertainty), and the information matrix of the lens
(:meth:`calibrate.bundle.BundleAdjuster.intrinsics_information`) is what a ``prior`` solve
weighs it with (:mod:`calibrate.lenses`).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, replace
from pathlib import Path

import numpy as np

from calibrate.bundle import BundleAdjuster, BundleConfig
from calibrate.capture_io import IMAGE_SUFFIXES, NOT_CAMERAS
from calibrate.detect import Detection, detect_capture
from calibrate.initial_estimate import init_extrinsics, init_intrinsics
from calibrate.lenses import Lens
from calibrate.pipeline import (
    LENS_MODELS,
    CalibrationConfig,
    CalibrationResult,
    detections_to_observations,
)
from rig.boards import Board
from rig.camera import Camera
from rig.errors import ConfigError, FileFormatError, StudioError
from rig.formats.frames import VIDEO_SUFFIXES, natural_key
from rig.rig import Rig, TriggerConfig, WorldFrame


@dataclass(frozen=True)
class IntrinsicTake:
    """One camera's intrinsic take."""

    camera: str
    path: Path
    """The video file, or the folder of images."""
    kind: str
    """``video`` or ``images``."""


def _files(folder: Path, suffixes: tuple[str, ...]) -> list[Path]:
    return sorted((p for p in folder.iterdir() if p.is_file() and not p.name.startswith(".")
                   and p.suffix.lower() in suffixes), key=lambda p: natural_key(p.name))


def find_intrinsic_takes(root: str | Path) -> dict[str, IntrinsicTake]:
    """The takes of ``root`` by camera, in natural order of the names (module docstring).
    Raises :class:`FileFormatError` naming the path for a folder that is not there, holds no
    take, or holds two takes of one camera."""
    root = Path(root)
    if not root.is_dir():
        raise FileFormatError(root, "no such folder; --intrinsic-capture takes a folder of "
                                    "per-camera takes: DIR/<camera>.mp4 or DIR/<camera>/*.png")
    takes: dict[str, IntrinsicTake] = {}

    def add(take: IntrinsicTake) -> None:
        if take.camera in takes:
            raise FileFormatError(take.path, f"a second intrinsic take of camera {take.camera!r} "
                                             f"(the first: {takes[take.camera].path}); keep one")
        takes[take.camera] = take

    for p in sorted(root.iterdir(), key=lambda q: natural_key(q.name)):
        if p.name.startswith(".") or p.name in NOT_CAMERAS:
            continue
        if p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES:
            add(IntrinsicTake(p.stem, p, "video"))
        elif p.is_dir():
            images, videos = _files(p, IMAGE_SUFFIXES), _files(p, VIDEO_SUFFIXES)
            if images and videos:
                raise FileFormatError(p, "holds both images and videos; an intrinsic take is "
                                         "one video or one folder of images")
            if len(videos) > 1:
                raise FileFormatError(p, f"holds {len(videos)} videos "
                                         f"({', '.join(v.name for v in videos)}); an intrinsic "
                                         f"take is one video per camera")
            if images:
                add(IntrinsicTake(p.name, p, "images"))
            elif videos:
                add(IntrinsicTake(p.name, videos[0], "video"))
            else:
                raise FileFormatError(p, f"no images ({', '.join(IMAGE_SUFFIXES)}) and no video: "
                                         f"an intrinsic take folder holds its camera's frames")
    if not takes:
        raise FileFormatError(root, "no intrinsic takes found; expected DIR/<camera>.mp4 or "
                                    "DIR/<camera>/<frame>.png, one take per camera")
    return takes


def detect_take(take: IntrinsicTake, board: Board, config: CalibrationConfig,
                workers: int = 1, progress: bool = False, cache=None
                ) -> tuple[list[Detection], list[str], tuple[int, int] | None, int]:
    """Detect the board in one take: (detections, warnings, image size, frames searched).
    ``cache``: a :class:`calibrate.resume.DetectionCache` (resuming an interrupted run; its
    keys hold the image or video file, so the takes and the extrinsic capture share one)."""
    if take.kind == "images":
        items = [(p, take.camera, p.stem) for p in _files(take.path, IMAGE_SUFFIXES)]
        dets, warnings, sizes = detect_capture(items, board, config.detection, workers, progress,
                                               cache=cache)
        return dets, warnings, sizes.get(take.camera), len(items)
    from calibrate.video import detect_video
    from rig.formats.frames import VideoSource

    src = VideoSource(take.path)
    try:
        vd = detect_video(src, board, config.detection, config.sampling, workers, progress,
                          cache=cache)
        size = vd.image_sizes.get(src.cameras[0])
    finally:
        src.close()
    dets = [replace(d, camera=take.camera) for d in vd.detections]
    return dets, vd.warnings, size, vd.detected_sets


def _one_camera_result(lens_intr: np.ndarray, camera: str, size: tuple[int, int], board: Board,
                       detections, observations, frames, bundle) -> CalibrationResult:
    """The take's solve as a one-camera :class:`CalibrationResult` (for the quality figures)."""
    K = np.array([[lens_intr[0], 0.0, lens_intr[2]], [0.0, lens_intr[1], lens_intr[3]],
                  [0.0, 0.0, 1.0]])
    cam = Camera(name=camera, image_size=size, K=K, dist=lens_intr[4:], R_cam_world=np.eye(3),
                 t_cam_world=np.zeros(3))
    world = WorldFrame(kind="first-camera", description=f"camera {camera}'s frame")
    return CalibrationResult(rig=Rig([cam], TriggerConfig(), world), detections=detections,
                             observations=observations, frames=frames, bundle=bundle,
                             state_ref=bundle.state, T_world_ref=np.eye(4), tree_edges=[],
                             board=board)


def calibrate_take(detections: list[Detection], board: Board, camera: str,
                   image_size: tuple[int, int], config: CalibrationConfig | None = None,
                   source: str = "", uncertainty: bool = True) -> Lens:
    """One camera's lens from its own take's board detections (module docstring). Raises
    :class:`StudioError` naming ``source`` and the camera where the take cannot fix a lens."""
    from calibrate.quality import camera_quality, mrcal_uncertainty

    cfg = config or CalibrationConfig()
    where = f"{source}: intrinsic take of camera {camera!r}"
    if not detections:
        raise StudioError(f"{where}: the board was not detected in any frame. Expected "
                          f"{board.describe()}")
    n_dist = LENS_MODELS[cfg.model]
    obs, frames = detections_to_observations(detections, [camera], cfg.weighting)
    obj = board.corner_points()
    try:
        intr0 = init_intrinsics(obj, obs, 1, [image_size], [camera], n_dist=n_dist,
                                min_views=cfg.min_views_per_camera)
        ini = init_extrinsics(obj, obs, intr0, len(frames), [camera])
    except StudioError as err:
        raise StudioError(f"{where}: {err}") from None
    used = [o for o, ok in zip(obs, ini.board_pose_ok) if ok]
    if len(used) < cfg.min_views_per_camera:
        raise StudioError(f"{where}: only {len(used)} board views with a pose; calibrating a "
                          f"lens needs at least {cfg.min_views_per_camera}")
    bcfg = BundleConfig(**{**cfg.bundle.__dict__, "n_dist": n_dist,
                           "fixed_intrinsics_cameras": (), "intrinsics_prior": ()})
    ba = BundleAdjuster(obj, used, bcfg, image_sizes=[image_size])
    bundle = ba.solve(ini.state)
    intr = bundle.state.intrinsics[0].copy()
    if not np.all(np.isfinite(intr)) or intr[0] <= 0 or intr[1] <= 0:
        raise StudioError(f"{where}: the lens solve diverged (fx {intr[0]:.1f}); add views of "
                          f"the board tilted in varied directions")
    info = ba.intrinsics_information(bundle)[0]
    one = _one_camera_result(intr, camera, image_size, board, detections, used, frames, bundle)
    quality = camera_quality(one)[0]
    warnings: list[str] = []
    if uncertainty:
        try:
            mrcal_uncertainty(one, [quality])
        except StudioError as err:
            warnings.append(f"{where}: {err}")
    return Lens(camera=camera, image_size=(image_size[0], image_size[1]), intrinsics=intr,
                source=source,
                kind="take", information=info, quality=quality, sigma_px=bundle.sigma_px,
                warnings=warnings)


def calibrate_takes(root: str | Path, board: Board, config: CalibrationConfig | None = None,
                    workers: int | None = None, progress: bool = False,
                    cameras: list[str] | None = None, cache=None) -> dict[str, Lens]:
    """Every take of ``root`` (:func:`find_intrinsic_takes`), detected and solved. ``cameras``:
    the extrinsic capture's cameras; a take of another camera is an error, found before any
    detection. ``cache``: as :func:`detect_take`."""
    cfg = config or CalibrationConfig()
    takes = find_intrinsic_takes(root)
    if cameras is not None:
        unknown = [c for c in takes if c not in cameras]
        if unknown:
            raise StudioError(f"{takes[unknown[0]].path}: an intrinsic take of camera(s) "
                              f"{', '.join(unknown)}, which the capture does not have (it has "
                              f"{', '.join(cameras)})")
    workers = workers or max(1, os.cpu_count() or 1)
    lenses = {}
    for cam, take in takes.items():
        dets, warnings, size, n = detect_take(take, board, cfg, workers, progress, cache)
        if size is None:
            raise FileFormatError(take.path, "no readable frame", camera=cam)
        if not dets:
            raise FileFormatError(take.path, f"intrinsic take: the board was not detected in any "
                                             f"of {n} frames. Expected {board.describe()}",
                                  camera=cam)
        lens = calibrate_take(dets, board, cam, size, cfg, source=str(take.path))
        lens.warnings[:0] = warnings
        lenses[cam] = lens
    return lenses


def capture_cameras(capture: str | Path, camera_order: list[str] | None = None) -> list[str]:
    """The cameras of an extrinsic capture (folder, session or videos), without detecting."""
    from calibrate.capture_io import open_capture

    cap = open_capture(capture, camera_order)
    if cap.source is not None:
        cap.source.close()
    return list(cap.cameras)


def lens_settings(intrinsic_capture: Path | None, intrinsics: Path | None,
                  mode: str) -> dict[str, str | None]:
    """What identifies the lens options of a ``studio calibrate`` run (for resuming it);
    checks them first (a bad mode, a file or folder that is not there: one line, before any
    detection)."""
    import hashlib

    from calibrate.lenses import LENS_MODES

    if mode not in LENS_MODES:
        raise ConfigError(f"--intrinsics-as must be one of {', '.join(LENS_MODES)}, got {mode!r}")
    if intrinsic_capture is not None and not Path(intrinsic_capture).is_dir():
        raise FileFormatError(intrinsic_capture, "no such folder; --intrinsic-capture takes a "
                                                 "folder of per-camera takes: DIR/<camera>.mp4 "
                                                 "or DIR/<camera>/*.png")
    if intrinsics is not None and not Path(intrinsics).exists():
        raise FileFormatError(intrinsics, "file not found; --intrinsics takes a previous "
                                          "calibration.yaml")
    digest = None
    if intrinsics is not None:
        p = Path(intrinsics)
        digest = hashlib.sha256(p.read_bytes()).hexdigest() if p.is_file() else str(p.resolve())
    return {"intrinsic_capture": str(Path(intrinsic_capture).resolve()) if intrinsic_capture
            else None, "intrinsics": digest, "intrinsics_as": mode}


def lenses_for(capture: str | Path, camera_order: list[str] | None,
               intrinsic_capture: str | Path | None, intrinsics: str | Path | None, board: Board,
               config: CalibrationConfig, workers: int | None = None,
               progress: bool = True, cache=None) -> dict[str, Lens]:
    """The lenses ``studio calibrate`` holds or takes as priors: those of the intrinsic takes
    (:func:`calibrate_takes`) and of a previous calibration
    (:func:`calibrate.lenses.read_lenses`), checked against the capture's cameras before the
    extrinsic take is detected. Empty when neither is given. ``cache``: the takes' detections
    for resuming (:func:`detect_take`)."""
    from calibrate.lenses import merge_lenses, read_lenses

    if intrinsic_capture is None and intrinsics is None:
        return {}
    cameras = capture_cameras(capture, camera_order)
    files = read_lenses(intrinsics, LENS_MODELS[config.model]) if intrinsics is not None else {}
    if files and not any(c in cameras for c in files):
        raise StudioError(f"{intrinsics}: none of its cameras ({', '.join(files)}) is a camera "
                          f"of the capture ({', '.join(cameras)})")
    # a file of the whole rig serves a capture of some of its cameras
    files = {c: lens for c, lens in files.items() if c in cameras}
    takes = {} if intrinsic_capture is None else calibrate_takes(
        intrinsic_capture, board, config, workers, progress, cameras, cache)
    return merge_lenses(takes, files)
