"""A simulated synchronized calibration capture: a board carried through the studio, every
camera writing every frame, with the exact truth beside it.

Layout of ``OUT`` (documented again in ``OUT/ground_truth/README.md``)::

    OUT/board.yaml                       the board (rig/boards.py)
    OUT/<camera>/<frame:06d>.png         8-bit grey images, every camera, every frame
    OUT/ground_truth/calibration.yaml    the true rig (rig/formats/studio.py)
    OUT/ground_truth/board_poses.yaml    R_world_board, t_world_board, floor flag per frame
    OUT/ground_truth/corners.npz         true corner pixels and visibility per camera and frame
    OUT/ground_truth/README.md

Per-image noise comes from ``numpy.random.SeedSequence(entropy, spawn_key=(frame, camera))``
with the entropy drawn from the caller's generator, so the bytes do not depend on the number of
worker processes.
"""

from __future__ import annotations

import multiprocessing
import os
import queue
import time
from concurrent.futures import Future
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from rig.boards import Board, write_board
from rig.camera import Camera
from rig.drivers.simulated.studio_rig import StudioRigConfig, make_studio_rig
from rig.errors import ConfigError, StudioError
from rig.fileio import atomic_dir, atomic_write_text
from rig.formats.studio import write_calibration
from rig.formats.yamlio import dump_yaml, flow
from rig.rig import Rig
from rig.sim.boards import (
    BoardLighting,
    BoardPose,
    BoardRenderConfig,
    board_pose_sequence,
    camera_rays,
    render_board,
)
from rig.workers import manager, process_pool

POSES_FORMAT = "studio-board-poses/1"
#: face_seen codes in corners.npz
FACE_NONE, FACE_PLAIN_BACK = -2, -1
MAX_BOARD_SIZE_M = 2.0


def default_calibration_board() -> Board:
    """ChArUco 9x7 squares of 0.11 m (0.99 x 0.77 m pattern), 0.085 m DICT_5X5_250 markers."""
    return Board.charuco((9, 7), 0.11, 0.085, "DICT_5X5_250")


@dataclass(frozen=True)
class CalibrationCaptureConfig:
    """What a simulated calibration capture renders."""

    n_cameras: int = 14
    """Cameras of the simulated ring (ignored when a rig is given)."""
    n_frames: int = 40
    """Synchronized frames, one board pose each (the floor pose included)."""
    image_size: tuple[int, int] = (1024, 1024)
    """(width, height) of the simulated cameras (ignored when a rig is given)."""
    board: Board = field(default_factory=default_calibration_board)
    """The board carried through the studio."""
    supersample: int = 2
    """Sub-samples per pixel along each axis (box filter)."""
    blur_sigma_px: float = 0.6
    """Gaussian blur, pixels; 0 turns it off."""
    noise_sigma_grey: float = 2.0
    """Gaussian sensor noise, grey levels."""
    poisson_noise: bool = False
    """Add photon shot noise."""
    floor_board: bool = True
    """Frame 0 shows the board flat on the floor, centred at the world origin (marks the frame)."""
    image_format: Literal["png", "tiff"] = "png"
    """Lossless image format of the frames."""
    min_cameras_per_pose: int = 4
    """Poses are drawn until at least this many cameras see a whole face..."""
    max_cameras_per_pose: int = 6
    """... and at most this many."""
    lighting_variation: bool = True
    """Vary the light on the board from frame to frame (gain and gradient)."""

    def __post_init__(self) -> None:
        if self.n_cameras < 2:
            raise ConfigError(f"n_cameras must be at least 2, got {self.n_cameras}")
        if self.n_frames < 1:
            raise ConfigError(f"n_frames must be at least 1, got {self.n_frames}")
        if self.image_format not in ("png", "tiff"):
            raise ConfigError(f"image_format must be png or tiff, got {self.image_format!r}")
        if max(self.board.size_m) > MAX_BOARD_SIZE_M:
            w, h = self.board.size_m
            raise ConfigError(f"the board plate is {w:.2f} x {h:.2f} m; a board larger than "
                              f"{MAX_BOARD_SIZE_M} m does not fit the ~3 m capture volume and the "
                              "cameras' views")

    def render_config(self) -> BoardRenderConfig:
        return BoardRenderConfig(supersample=self.supersample, blur_sigma_px=self.blur_sigma_px,
                                 noise_sigma_grey=self.noise_sigma_grey,
                                 poisson_noise=self.poisson_noise)


@dataclass
class CalibrationCaptureSummary:
    """What was written."""

    out_dir: Path
    cameras: list[str]
    n_frames: int
    board: str
    full_views: dict[str, int]
    """Per camera: frames where it sees every corner of a face."""
    partial_views: dict[str, int]
    """Per camera: frames where it sees at least one corner."""
    elapsed_s: float

    @property
    def n_images(self) -> int:
        return len(self.cameras) * self.n_frames

    def __str__(self) -> str:
        full = list(self.full_views.values())
        return (f"{self.n_images} images ({len(self.cameras)} cameras x {self.n_frames} frames) "
                f"of {self.board}; full board views per camera {min(full)}-{max(full)}; "
                f"{self.elapsed_s:.0f} s")


@dataclass
class _CameraJob:
    camera: Camera
    index: int
    board: Board
    poses: list[tuple[np.ndarray, np.ndarray]]
    lighting: list[BoardLighting]
    render: BoardRenderConfig
    entropy: list[int]
    folder: str
    image_format: str


def _render_camera(job: _CameraJob, progress: Any = None) -> tuple[np.ndarray, np.ndarray,
                                                                   np.ndarray]:
    """Render and write every frame of one camera; returns corners (F, P, 2), visible (F, P),
    face_seen (F,)."""
    rays = camera_rays(job.camera, job.render.supersample, job.render.subsample_pattern)
    n_frames, n_corners = len(job.poses), job.board.n_corners
    corners = np.empty((n_frames, n_corners, 2))
    visible = np.zeros((n_frames, n_corners), dtype=bool)
    faces = np.full(n_frames, FACE_NONE, dtype=np.int8)
    folder = Path(job.folder)
    folder.mkdir(parents=True, exist_ok=True)
    for f, ((R, t), light) in enumerate(zip(job.poses, job.lighting, strict=True)):
        seq = np.random.SeedSequence(job.entropy, spawn_key=(f, job.index))
        out = render_board(job.camera, job.board, R, t, rng=np.random.default_rng(seq),
                           config=job.render, lighting=light, rays=rays)
        ok, data = cv2.imencode(f".{job.image_format}", out.image)
        if not ok:
            raise StudioError(f"camera {job.camera.name!r}: OpenCV could not encode frame {f}")
        (folder / f"{f:06d}.{job.image_format}").write_bytes(data.tobytes())
        corners[f], visible[f] = out.corners_px, out.visible
        faces[f] = FACE_NONE if out.face is None else out.face
        if progress is not None:
            progress.put(1)
    return corners, visible, faces


def simulate_calibration_capture(out_dir: str | Path,
                                 config: CalibrationCaptureConfig | None = None,
                                 rng: np.random.Generator | None = None, rig: Rig | None = None,
                                 *, workers: int | None = None, overwrite: bool = False,
                                 progress: bool = True) -> CalibrationCaptureSummary:
    """Render a synchronized calibration capture into ``out_dir`` (written atomically).

    Args:
        out_dir: the folder to create (see the module docstring for its layout).
        config: what to render; default :class:`CalibrationCaptureConfig`.
        rng: the only source of randomness (rig, poses, lighting, the noise seeds); required.
        rig: the true rig; default a ring of ``config.n_cameras`` drawn from ``rng``.
        workers: render processes (default: the machine's cores, at most one per camera);
            the output is the same for any number.
        overwrite: replace an existing ``out_dir``.
        progress: show a progress bar on stderr.
    """
    if rng is None:
        raise ConfigError("simulate_calibration_capture needs an explicit rng "
                          "(numpy.random.default_rng(seed))")
    cfg = config or CalibrationCaptureConfig()
    start = time.monotonic()
    out_dir = Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise ConfigError(f"{out_dir} already exists; choose another folder or overwrite it")
    if rig is None:
        rig = make_studio_rig(StudioRigConfig(n_cameras=cfg.n_cameras, image_size=cfg.image_size),
                              rng=rng)
    poses = board_pose_sequence(rig, cfg.board, cfg.n_frames, rng, floor_pose=cfg.floor_board,
                                min_cameras=cfg.min_cameras_per_pose,
                                max_cameras=cfg.max_cameras_per_pose)
    lighting = [BoardLighting.random(rng) if cfg.lighting_variation else BoardLighting()
                for _ in poses]
    entropy = [int(v) for v in rng.integers(0, 2**63, size=4)]
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        write_board(cfg.board, tmp / "board.yaml")
        jobs = [_CameraJob(cam, c, cfg.board, [(p.R_world_board, p.t_world_board) for p in poses],
                           lighting, cfg.render_config(), entropy, str(tmp / cam.name),
                           cfg.image_format) for c, cam in enumerate(rig.cameras)]
        results = _run_jobs(jobs, workers, progress)
        gt = tmp / "ground_truth"
        write_calibration(rig, gt / "calibration.yaml")
        _write_poses(gt / "board_poses.yaml", poses, lighting)
        corners = np.stack([r[0] for r in results])  # (C, F, P, 2)
        visible = np.stack([r[1] for r in results])  # (C, F, P)
        faces_seen = np.stack([r[2] for r in results])  # (C, F)
        full = _full_views(cfg.board, visible)  # (C, F)
        _write_corners(gt / "corners.npz", rig, cfg.board, corners, visible, faces_seen, full)
        atomic_write_text(gt / "README.md", _readme(rig, cfg, poses))
    names = rig.names
    return CalibrationCaptureSummary(
        out_dir, names, len(poses), cfg.board.describe(),
        {n: int(full[c].sum()) for c, n in enumerate(names)},
        {n: int(visible[c].any(axis=-1).sum()) for c, n in enumerate(names)},
        time.monotonic() - start)


def _run_jobs(jobs: list[_CameraJob], workers: int | None, show: bool) -> list[tuple]:
    n_images = sum(len(j.poses) for j in jobs)
    workers = min(workers or os.cpu_count() or 1, len(jobs))
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeRemainingColumn

    bar = Progress("rendering calibration frames", BarColumn(), MofNCompleteColumn(),
                   TimeRemainingColumn(), disable=not show, transient=False)
    with bar:
        task = bar.add_task("render", total=n_images)
        if workers <= 1:
            results = []
            for job in jobs:
                results.append(_render_camera(job))
                bar.advance(task, len(job.poses))
            return results
        ctx = multiprocessing.get_context("spawn")  # no fork of a threaded parent
        with manager(ctx) as mgr, process_pool(workers, ctx) as pool:  # die with this one
            ticks = mgr.Queue()
            futures: list[Future] = [pool.submit(_render_camera, job, ticks) for job in jobs]
            done = 0
            while done < n_images:
                try:
                    done += ticks.get(timeout=0.2)
                    bar.advance(task, 1)
                except queue.Empty:
                    for f in futures:
                        if f.done() and f.exception() is not None:
                            f.result()  # re-raises the worker's error
            return [f.result() for f in futures]


def _full_views(board: Board, visible: np.ndarray) -> np.ndarray:
    """(C, F) bool: every corner of some face visible."""
    faces = board.corner_faces()
    return np.any(np.stack([visible[..., faces == f].all(axis=-1)
                            for f in range(board.n_faces)]), axis=0)


def _write_poses(path: Path, poses: list[BoardPose], lighting: list[BoardLighting]) -> None:
    frames = [{"frame": f, "floor": bool(p.floor), "R_world_board": flow(p.R_world_board),
               "t_world_board": flow(p.t_world_board), "cameras": flow(list(p.cameras)),
               "lighting": {"gain": light.gain, "gradient_per_m": flow(list(light.gradient_per_m))}}
              for f, (p, light) in enumerate(zip(poses, lighting, strict=True))]
    header = ("# X_world = R_world_board @ X_board + t_world_board (metres); board frame and "
              "corner ids: rig/boards.py\n# cameras: those that see every corner of one face "
              "within 65 deg of its normal (70 deg for the floor pose)\n")
    atomic_write_text(path, header + dump_yaml({"format": POSES_FORMAT, "units": "metres",
                                                "frames": frames}))


def _write_corners(path: Path, rig: Rig, board: Board, corners: np.ndarray, visible: np.ndarray,
                   faces_seen: np.ndarray, full: np.ndarray) -> None:
    from rig.fileio import atomic_path

    with atomic_path(path) as tmp, open(tmp, "wb") as fh:
        np.savez_compressed(
            fh, camera_names=np.array(rig.names), frames=np.arange(corners.shape[1]),
            corner_ids=np.arange(board.n_corners), board_points=board.corner_points(),
            corner_faces=board.corner_faces(), corners_px=corners, visible=visible,
            face_seen=faces_seen, full_view=full)


def _readme(rig: Rig, cfg: CalibrationCaptureConfig, poses: list[BoardPose]) -> str:
    floor = "frame 0 (floor: true)" if cfg.floor_board else "none"
    return f"""# Ground truth of a simulated calibration capture

{len(rig)} cameras x {len(poses)} synchronized frames of {cfg.board.describe()}.
Rendered physically: {cfg.supersample}x{cfg.supersample} sub-samples per pixel (box filter), each
unprojected through the camera's lens model onto the board plane, the board's albedo evaluated
analytically (no texture), then lighting, blur sigma {cfg.blur_sigma_px} px, noise sigma
{cfg.noise_sigma_grey} grey levels{" + shot noise" if cfg.poisson_noise else ""}, 8-bit.
Every camera has every frame; where the board is out of view the image shows the studio only.

Conventions (docs/conventions.md): metres; `X_cam = R_cam_world @ X_world + t_cam_world`; pixel
centres at integer coordinates (OpenCV). World frame `simulation`: z up, floor at z = 0, origin
at the centre of the capture volume. Board frame and corner ids: `rig/boards.py` (printed face
z = 0, origin at the pattern's top-left corner, x along columns, y along rows, z into the board).

## Files
- `../board.yaml`: the board (`rig.boards.read_board`).
- `../<camera>/<frame:06d>.{cfg.image_format}`: the images.
- `calibration.yaml`: the true rig (`rig.formats.studio.read_calibration`), cameras in order.
- `board_poses.yaml`: per frame `R_world_board` (3x3), `t_world_board` (3), `floor` (the board
  lies face up on the floor, its face centre at the world origin: {floor}), `cameras` (those
  that see every corner of one face well) and the `lighting` used.
- `corners.npz` (`rig.formats.arrays.read_npz`, or `numpy.load(path, allow_pickle=False)`), C
  cameras, F frames, P corners:
  - `camera_names` (C,), `frames` (F,), `corner_ids` (P,),
  - `board_points` (P, 3): `Board.corner_points()`, board frame, metres,
  - `corner_faces` (P,): 0 front, 1 back print (double-sided boards),
  - `corners_px` (C, F, P, 2): the exact projection of every corner (NaN behind the camera),
  - `visible` (C, F, P): inside the image, in front of the camera, on a face turned towards it
    and seen within 80 deg of its normal (detectors may still miss some),
  - `face_seen` (C, F): 0 front, 1 back print, -1 the plain back of a one-sided board,
    -2 board not in view or edge-on,
  - `full_view` (C, F): every corner of one face visible.
"""
