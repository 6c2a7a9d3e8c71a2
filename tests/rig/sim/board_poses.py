"""A board pose in front of one camera, for the tests that render boards (tests/rig/sim/
test_board_render.py, tests/calibrate/test_detect.py)."""

from __future__ import annotations

import cv2
import numpy as np

from rig.boards import Board
from rig.camera import Camera
from rig.sim.boards import facing_rotation


def facing_pose(cam: Camera, board: Board, distance_m: float, rng: np.random.Generator, *,
                tilt_rad: float = 0.5, off_axis: float = 0.15, back: bool = False
                ) -> tuple[np.ndarray, np.ndarray]:
    """``(R_world_board, t_world_board)``: the face centre ``distance_m`` from ``cam`` along a
    ray up to ``off_axis`` (normalised units) from its optical axis, the face turned towards
    the camera with up to ``tilt_rad`` of tilt and roll (``back``: the back face)."""
    ray = np.array([rng.uniform(-off_axis, off_axis), rng.uniform(-off_axis, off_axis), 1.0])
    centre = cam.center_world + distance_m * cam.R_cam_world.T @ (ray / np.linalg.norm(ray))
    to_cam = cam.center_world - centre
    tilt = cv2.Rodrigues(np.array([rng.uniform(-tilt_rad, tilt_rad),
                                   rng.uniform(-tilt_rad, tilt_rad), 0.0]))[0]
    normal = tilt @ (to_cam / np.linalg.norm(to_cam))
    R = facing_rotation(normal / np.linalg.norm(normal), rng.uniform(-tilt_rad, tilt_rad), back)
    face_centre = board.center_board + ([0.0, 0.0, board.thickness_m] if back else 0.0)
    return R, centre - R @ face_centre
