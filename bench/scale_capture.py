"""The scale benchmark's capture: a hand-held board take of 14 webcams x 2,000 frames at 30 fps,
rendered once as one MPEG-4 video per camera (``CAPTURE/<camera>.mp4``, the layout
``studio calibrate CAPTURE`` reads), with the truth beside it.

Trajectory (:func:`hand_held_trajectory`): key poses from ``rig.sim.boards.board_pose_sequence``
(the board walked once around the ring, each key pose seen whole by 4-6 cameras; the first lies
on the floor), joined by moves of 0.8-1.4 s with minimum-jerk timing (the board speeds up and
stops at each key pose), the rotation slerped, and a hold of 0.2-0.8 s at each key pose in which
only a hand tremor (0.3 mm and 0.03 deg RMS, 3-8 Hz) moves it. The board is out of view of most
cameras most of the time, as in a real take.

Rendering (:func:`render_scale_capture`): the simulator's physically exact board renderer
(``rig.sim.boards.render_board``), with two savings that keep 28,000 frames affordable (about
25 CPU ms a frame with the board in view, 3 without, then 4 ms to encode), each a choice of the
benchmark and named here:

- one sample per pixel (the simulator's captures use 2 x 2) and a Gaussian blur of 0.8 px (the
  simulator's 0.6): a webcam's optics and compression are softer than the studio cameras', and
  2 x 2 samples cost five times as much at this size;
- frames where the plate is out of a camera's view are that camera's empty studio image
  (rendered once) plus sensor noise, and the noise of every frame comes from a bank of 16
  noise images per camera (sigma 1.5 grey levels) instead of a fresh draw: the pixels are
  real, but two frames 16 apart carry the same noise.

Frames are 1280 x 720, the commonest webcam mode and the resolution of the real webcam
recording of docs/calibration.md section 5, encoded with FFmpeg's MPEG-4 part 2 encoder (as that
recording) at 4 Mbit/s, a webcam's rate at 720p. Not modelled: motion blur and rolling shutter.

Layout of ``OUT``::

    OUT/board.yaml, OUT/<camera>.mp4
    OUT/ground_truth/calibration.yaml    the true rig
    OUT/ground_truth/corners.npz         visible (C, F, P) and corners_px (C, F, P, 2) float32
"""

from __future__ import annotations

import multiprocessing
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from rig.boards import Board, write_board
from rig.camera import Camera
from rig.fileio import atomic_dir
from rig.formats.studio import write_calibration
from rig.rig import Rig

FPS = 30
IMAGE_SIZE = (1280, 720)
BIT_RATE = 4_000_000
NOISE_SIGMA_GREY = 1.5
NOISE_BANK = 16
TREMOR_MM = 0.3
TREMOR_DEG = 0.03


@dataclass(frozen=True)
class ScaleCaptureSpec:
    n_cameras: int = 14
    n_frames: int = 2000
    image_size: tuple[int, int] = IMAGE_SIZE
    seed: int = 7

    @property
    def name(self) -> str:
        w, h = self.image_size
        return f"video{self.n_cameras}_f{self.n_frames}_{w}x{h}_seed{self.seed}"


def _min_jerk(s: np.ndarray) -> np.ndarray:
    return s ** 3 * (10.0 - 15.0 * s + 6.0 * s * s)


def _tremor(n: int, rng: np.random.Generator, rms: float) -> np.ndarray:
    """(n, 3) smooth tremor: three sinusoids of 3-8 Hz per axis, ``rms`` overall per axis."""
    t = np.arange(n) / FPS
    out = np.zeros((n, 3))
    for k in range(3):
        f = rng.uniform(3.0, 8.0, 3)
        ph = rng.uniform(0.0, 2.0 * np.pi, 3)
        out[:, k] = np.sin(2.0 * np.pi * f[:, None] * t[None, :] + ph[:, None]).sum(axis=0)
    return out * (rms / np.sqrt(1.5))  # three unit sinusoids: variance 1.5


def hand_held_trajectory(rig: Rig, board: Board, n_frames: int, rng: np.random.Generator
                         ) -> tuple[np.ndarray, np.ndarray]:
    """(F, 3, 3) ``R_world_board`` and (F, 3) ``t_world_board`` of a hand-held take at
    :data:`FPS` (module docstring)."""
    from scipy.spatial.transform import Rotation, Slerp

    from rig.sim.boards import board_pose_sequence

    mean_segment_s = 1.1 + 0.5
    n_keys = max(2, int(np.ceil(n_frames / (mean_segment_s * FPS))) + 1)
    keys = board_pose_sequence(rig, board, n_keys, rng, floor_pose=True)
    centre_b = board.center_board
    Rs, cs = [], []  # per frame rotation and face-centre position
    k = 0
    while len(Rs) < n_frames:
        a, b = keys[k % len(keys)], keys[(k + 1) % len(keys)]
        hold = int(rng.uniform(0.2, 0.8) * FPS) if k else int(1.0 * FPS)  # the floor pose: 1 s
        ca = a.R_world_board @ centre_b + a.t_world_board
        cb = b.R_world_board @ centre_b + b.t_world_board
        Rs += [a.R_world_board] * hold
        cs += [ca] * hold
        n_move = int(rng.uniform(0.8, 1.4) * FPS)
        s = _min_jerk((np.arange(n_move) + 1.0) / (n_move + 1.0))
        slerp = Slerp([0.0, 1.0], Rotation.from_matrix([a.R_world_board, b.R_world_board]))
        Rs += list(slerp(s).as_matrix())
        cs += list(ca[None, :] + s[:, None] * (cb - ca)[None, :])
        k += 1
    R = np.asarray(Rs[:n_frames])
    c = np.asarray(cs[:n_frames])
    c = c + _tremor(n_frames, rng, TREMOR_MM * 1e-3)
    wobble = Rotation.from_rotvec(_tremor(n_frames, rng, np.radians(TREMOR_DEG))).as_matrix()
    R = wobble @ R
    t = c - R @ centre_b
    return R, t


# ----------------------------------------------------------------------------------------------
# rendering
def _plate_probe(board: Board) -> np.ndarray:
    """(N, 3) board-frame points on the plate (a 9 x 9 grid and its outline, both faces)."""
    x0, x1, y0, y1 = board.plate_bounds_m
    g = np.linspace(0.0, 1.0, 9)
    gx, gy = np.meshgrid(x0 + (x1 - x0) * g, y0 + (y1 - y0) * g)
    pts = np.stack([gx.ravel(), gy.ravel(), np.zeros(gx.size)], axis=-1)
    e = np.linspace(0.0, 1.0, 33)
    edge = np.concatenate([np.stack([x0 + (x1 - x0) * e, np.full(33, y), np.zeros(33)], -1)
                           for y in (y0, y1)]
                          + [np.stack([np.full(33, x), y0 + (y1 - y0) * e, np.zeros(33)], -1)
                             for x in (x0, x1)])
    both = np.concatenate([pts, edge])
    return np.concatenate([both, both + [0.0, 0.0, board.thickness_m]])


def plate_in_view(camera: Camera, probe: np.ndarray, R: np.ndarray, t: np.ndarray,
                  margin_px: float = 40.0) -> bool:
    """Whether any probe point of the plate lands within ``margin_px`` of the image, in front of
    the camera: such frames are rendered; the others show the studio only."""
    from rig.geometry.projection import project

    X_world = probe @ R.T + t
    X_cam = X_world @ camera.R_cam_world.T + camera.t_cam_world
    front = X_cam[:, 2] > 0.05
    if not np.any(front):
        return False
    uv = project(X_world[front], camera)
    w, h = camera.image_size
    m = margin_px
    return bool(np.any((uv[:, 0] > -m) & (uv[:, 0] < w + m) & (uv[:, 1] > -m) & (uv[:, 1] < h + m)))


@dataclass
class _Job:
    camera: Camera
    index: int
    board: Board
    R: np.ndarray
    t: np.ndarray
    entropy: int
    path: str


def _render_camera(job: _Job) -> tuple[np.ndarray, np.ndarray, int, float]:
    """Render and encode one camera's video; (corners (F, P, 2) float32, visible (F, P),
    frames rendered with the board, CPU s)."""
    import av

    from rig.sim.boards import BoardRenderConfig, camera_rays, corner_visibility, render_board

    c0 = time.process_time()
    cv2.setNumThreads(1)
    cam, board = job.camera, job.board
    cfg = BoardRenderConfig(supersample=1, blur_sigma_px=0.8, noise_sigma_grey=0.0)
    rays = camera_rays(cam, 1, cfg.subsample_pattern)
    rng = np.random.default_rng(np.random.SeedSequence(job.entropy, spawn_key=(job.index,)))
    far = np.array([0.0, 0.0, 1e4])  # the board far above the studio: the empty image
    empty = render_board(cam, board, np.eye(3), far, rng=rng, config=cfg, rays=rays).image
    w, h = cam.image_size
    bank = np.clip(np.rint(rng.normal(0.0, NOISE_SIGMA_GREY, (NOISE_BANK, h, w))),
                   -127, 127).astype(np.int16)
    probe = _plate_probe(board)
    n = len(job.R)
    corners = np.full((n, board.n_corners, 2), np.nan, np.float32)
    visible = np.zeros((n, board.n_corners), bool)
    rendered = 0
    container = av.open(job.path, "w")
    stream = container.add_stream("mpeg4", rate=FPS)
    stream.codec_context.width, stream.codec_context.height = w, h
    stream.codec_context.pix_fmt = "yuv420p"
    stream.codec_context.bit_rate = BIT_RATE
    stream.codec_context.thread_count = 1
    try:
        for f in range(n):
            R, t = job.R[f], job.t[f]
            uv, vis = corner_visibility(cam, board, R, t)
            corners[f], visible[f] = uv, vis
            if plate_in_view(cam, probe, R, t):
                img = render_board(cam, board, R, t, rng=rng, config=cfg, rays=rays).image
                rendered += 1
            else:
                img = empty
            noisy = np.clip(img.astype(np.int16) + bank[rng.integers(NOISE_BANK)], 0, 255)
            frame = av.VideoFrame.from_ndarray(noisy.astype(np.uint8), format="gray")
            for packet in stream.encode(frame):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)
    finally:
        container.close()
    return corners, visible, rendered, time.process_time() - c0


def render_scale_capture(path: Path, spec: ScaleCaptureSpec, workers: int = 2) -> dict:
    """Render the capture of ``spec`` into ``path`` (atomically) unless it is there; returns
    what was rendered (read back from ``path/ground_truth/render.json`` when cached)."""
    import json

    from rig.drivers.simulated.studio_rig import StudioRigConfig, make_studio_rig
    from rig.fileio import atomic_write_text
    from rig.sim.calibration_capture import default_calibration_board
    from rig.workers import process_pool

    info = path / "ground_truth" / "render.json"
    if info.is_file():
        return json.loads(info.read_text())
    t0 = time.perf_counter()
    rng = np.random.default_rng(spec.seed)
    rig = make_studio_rig(StudioRigConfig(n_cameras=spec.n_cameras, image_size=spec.image_size),
                          rng=rng)
    board = default_calibration_board()
    R, t = hand_held_trajectory(rig, board, spec.n_frames, rng)
    entropy = int(rng.integers(0, 2**63))
    print(f"rendering the scale capture into {path} (once; {spec.n_cameras} cameras x "
          f"{spec.n_frames} frames, {workers} processes)", flush=True)
    with atomic_dir(path, overwrite=True) as tmp:
        write_board(board, tmp / "board.yaml")
        jobs = [_Job(cam, c, board, R, t, entropy, str(tmp / f"{cam.name}.mp4"))
                for c, cam in enumerate(rig.cameras)]
        if workers <= 1:
            results = [_render_camera(j) for j in jobs]
        else:
            ctx = multiprocessing.get_context("spawn")
            with process_pool(workers, ctx) as pool:
                results = list(pool.map(_render_camera, jobs))
        gt = tmp / "ground_truth"
        write_calibration(rig, gt / "calibration.yaml")
        from rig.fileio import atomic_path

        with atomic_path(gt / "corners.npz") as p, open(p, "wb") as fh:
            np.savez_compressed(fh, camera_names=np.array(rig.names),
                                corners_px=np.stack([r[0] for r in results]),
                                visible=np.stack([r[1] for r in results]),
                                R_world_board=R, t_world_board=t)
        out = {"cameras": spec.n_cameras, "frames": spec.n_frames,
               "image_size": list(spec.image_size), "fps": FPS, "codec": "mpeg4",
               "bit_rate": BIT_RATE, "board": board.describe(),
               "frames_rendered_with_board": int(sum(r[2] for r in results)),
               "render_cpu_s": float(sum(r[3] for r in results)),
               "render_wall_s": time.perf_counter() - t0}
        atomic_write_text(gt / "render.json", json.dumps(out, indent=2) + "\n")
    print(f"  rendered in {out['render_wall_s']:.0f} s ({out['render_cpu_s']:.0f} CPU s)",
          flush=True)
    return out
