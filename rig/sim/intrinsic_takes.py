"""Simulated intrinsic takes: the board waved in front of each camera alone, into every part of
its image, as a studio records them before the extrinsic take.

Layout of ``OUT`` (what ``studio calibrate --intrinsic-capture OUT`` reads)::

    OUT/board.yaml                      the board (rig/boards.py)
    OUT/<camera>/<frame:06d>.png        8-bit grey images of that camera's take
    OUT/ground_truth/calibration.yaml   the true rig (the lenses to find)

Poses (:func:`intrinsic_take_poses`), in the camera's frame: the image is cut into a grid of
cells visited in a shuffled order (again and again for more frames than cells); each pose puts
the board centre on the ray through a random point of its cell, the grid reaching a little past
the image edges so that partial boards fill the corners. The board spans a random fraction of
the image width, is rolled up to 30 degrees and tilted by 10-45 degrees about a random axis in
the image plane (tilt is what fixes the focal length). A pose is kept when enough corners are
visible. The images are rendered by :func:`rig.sim.boards.render_board`, with the noise of
image ``(camera c, frame f)`` drawn from ``SeedSequence(entropy, spawn_key=(c, f))``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import numpy.typing as npt

from rig.boards import Board, write_board
from rig.camera import Camera
from rig.errors import ConfigError, StudioError
from rig.fileio import atomic_dir
from rig.formats.studio import write_calibration
from rig.rig import Rig
from rig.sim.boards import (
    BoardLighting,
    BoardRenderConfig,
    camera_rays,
    corner_visibility,
    render_board,
)


@dataclass(frozen=True)
class IntrinsicTakeConfig:
    """What each camera's simulated intrinsic take renders."""

    n_frames: int = 20
    """Board views per camera."""
    grid: tuple[int, int] = (4, 3)
    """Cells across and down that the board centres visit."""
    reach: float = 0.08
    """How far past the image edges the cells reach, as a fraction of the image size."""
    board_width_fraction: tuple[float, float] = (0.3, 0.55)
    """The board pattern's width as a fraction of the image width (sets the distance)."""
    tilt_deg: tuple[float, float] = (10.0, 45.0)
    roll_deg: float = 30.0
    min_visible_fraction: float = 0.35
    """A pose is kept when at least this fraction of the corners is visible."""
    render: BoardRenderConfig = field(default_factory=BoardRenderConfig)

    def __post_init__(self) -> None:
        if self.n_frames < 1:
            raise ConfigError(f"n_frames must be at least 1, got {self.n_frames}")
        lo, hi = self.board_width_fraction
        if not 0 < lo <= hi:
            raise ConfigError(f"board_width_fraction must be 0 < low <= high, got "
                              f"{self.board_width_fraction}")


def _rotation(axis: npt.ArrayLike, angle: float) -> np.ndarray:
    return cv2.Rodrigues(np.asarray(axis, dtype=np.float64) * angle)[0]


def intrinsic_take_poses(camera: Camera, board: Board, config: IntrinsicTakeConfig,
                         rng: np.random.Generator, max_tries: int = 60
                         ) -> list[tuple[np.ndarray, np.ndarray]]:
    """``config.n_frames`` board poses ``(R_world_board, t_world_board)`` of one camera's take
    (module docstring)."""
    w, h = camera.image_size
    gx, gy = config.grid
    cells = [(i, j) for j in range(gy) for i in range(gx)]
    pattern_w = float(np.ptp(board.corner_points()[:, 0]))  # corner to corner, metres
    R_wc, C = camera.R_cam_world.T, camera.center_world
    n_corners = board.n_corners
    poses: list[tuple[np.ndarray, np.ndarray]] = []
    order: list[tuple[int, int]] = []
    while len(poses) < config.n_frames:
        if not order:
            order = [cells[k] for k in rng.permutation(len(cells))]
        i, j = order.pop()
        best: tuple[np.ndarray, np.ndarray] | None = None
        best_seen = -1
        for _ in range(max_tries):
            r = config.reach
            u = (-r + (1 + 2 * r) * (i + rng.uniform()) / gx) * (w - 1)
            v = (-r + (1 + 2 * r) * (j + rng.uniform()) / gy) * (h - 1)
            frac = rng.uniform(*config.board_width_fraction)
            depth = camera.fx * pattern_w / (frac * w)
            ray = np.array([(u - camera.cx) / camera.fx, (v - camera.cy) / camera.fy, 1.0])
            phi = rng.uniform(0.0, 2.0 * np.pi)
            tilt = np.radians(rng.uniform(*config.tilt_deg))
            roll = np.radians(rng.uniform(-config.roll_deg, config.roll_deg))
            R_cb = _rotation([np.cos(phi), np.sin(phi), 0.0], tilt) @ _rotation([0, 0, 1], roll)
            t_cb = ray * depth - R_cb @ board.center_board
            R_wb, t_wb = R_wc @ R_cb, R_wc @ t_cb + C
            seen = int(corner_visibility(camera, board, R_wb, t_wb)[1].sum())
            if seen > best_seen:
                best, best_seen = (R_wb, t_wb), seen
            if seen >= config.min_visible_fraction * n_corners:
                break
        if best_seen < 6:
            raise StudioError(f"camera {camera.name!r}: no intrinsic-take pose shows the board "
                              f"in cell {(i, j)}; is the board far too large for the image?")
        assert best is not None  # best_seen >= 6
        poses.append(best)
    return poses


def simulate_intrinsic_takes(out_dir: str | Path, rig: Rig, board: Board,
                             config: IntrinsicTakeConfig | None = None,
                             rng: np.random.Generator | None = None, *,
                             overwrite: bool = False) -> dict[str, int]:
    """Render one intrinsic take per camera of ``rig`` into ``out_dir`` (written atomically;
    layout in the module docstring). ``rng`` is the only source of randomness (poses, light,
    noise seeds). Returns the views rendered per camera."""
    if rng is None:
        raise ConfigError("simulate_intrinsic_takes needs an explicit rng "
                          "(numpy.random.default_rng(seed))")
    cfg = config or IntrinsicTakeConfig()
    out_dir = Path(out_dir)
    if out_dir.exists() and not overwrite:
        raise ConfigError(f"{out_dir} already exists; choose another folder or overwrite it")
    poses = {cam.name: intrinsic_take_poses(cam, board, cfg, rng) for cam in rig.cameras}
    lighting = {cam.name: [BoardLighting.random(rng) for _ in range(cfg.n_frames)]
                for cam in rig.cameras}
    entropy = [int(v) for v in rng.integers(0, 2**63, size=4)]
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        write_board(board, tmp / "board.yaml")
        write_calibration(rig, tmp / "ground_truth" / "calibration.yaml")
        for c, cam in enumerate(rig.cameras):
            folder = tmp / cam.name
            folder.mkdir(parents=True)
            rays = camera_rays(cam, cfg.render.supersample, cfg.render.subsample_pattern)
            for f, ((R, t), light) in enumerate(zip(poses[cam.name], lighting[cam.name],
                                                    strict=True)):
                seq = np.random.SeedSequence(entropy, spawn_key=(c, f))
                out = render_board(cam, board, R, t, rng=np.random.default_rng(seq),
                                   config=cfg.render, lighting=light, rays=rays)
                ok, data = cv2.imencode(".png", out.image)
                if not ok:
                    raise StudioError(f"camera {cam.name!r}: OpenCV could not encode frame {f}")
                (folder / f"{f:06d}.png").write_bytes(data.tobytes())
    return {cam.name: cfg.n_frames for cam in rig.cameras}
