"""OpenGL clip matrices for OpenCV cameras (x right, y down, z forward; pixel centres at
integer coordinates) and for square perspective views such as shadow maps."""

from __future__ import annotations

import numpy as np
import numpy.typing as npt


def opencv_clip_from_camera(K: np.ndarray, image_size: tuple[int, int], near_m: float,
                            far_m: float) -> np.ndarray:
    """(4, 4) OpenGL clip matrix for an OpenCV camera (x right, y down, z forward).

    A camera point projecting to pixel (u, v) lands at window coordinates (u + 0.5, v + 0.5),
    i.e. in row v of the framebuffer as read back: no y flip is needed on readback (the
    triangles' winding appears reversed in window space; culling is off).
    """
    w, h = image_size
    fx, s, cx = K[0]
    fy, cy = K[1, 1], K[1, 2]
    P = np.zeros((4, 4))
    P[0] = [2 * fx / w, 2 * s / w, 2 * (cx + 0.5) / w - 1.0, 0.0]
    P[1] = [0.0, 2 * fy / h, 2 * (cy + 0.5) / h - 1.0, 0.0]
    P[2] = [0.0, 0.0, (far_m + near_m) / (far_m - near_m), -2 * far_m * near_m / (far_m - near_m)]
    P[3] = [0.0, 0.0, 1.0, 0.0]
    return P


def perspective_look_at(eye: npt.ArrayLike, target: npt.ArrayLike, fov_rad: float, near_m: float,
                        far_m: float, up: npt.ArrayLike = (0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) clip-from-world matrix of a square perspective view (for shadow maps)."""
    eye, target = np.asarray(eye, dtype=np.float64), np.asarray(target, dtype=np.float64)
    fwd = target - eye
    fwd /= np.linalg.norm(fwd)
    up = np.asarray(up, dtype=np.float64)
    if abs(fwd @ up) > 0.99:
        up = np.array([1.0, 0.0, 0.0])
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, down, fwd])
    T[:3, 3] = -T[:3, :3] @ eye
    f = 1.0 / np.tan(fov_rad / 2.0)
    # a 2 x 2 pixel "image" centred at 0.5: the field of view spans the whole clip square
    K = np.array([[f, 0.0, 0.5], [0.0, f, 0.5], [0.0, 0.0, 1.0]])
    return opencv_clip_from_camera(K, (2, 2), near_m, far_m) @ T


__all__ = ["opencv_clip_from_camera", "perspective_look_at"]
