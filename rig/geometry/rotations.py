"""Rotation conversions in numpy. Conventions: docs/conventions.md.

Euler angles follow the deepcap convention ``R = Rz(g) @ Ry(b) @ Rx(a)`` for angles
``(a, b, g)`` (extrinsic x, then y, then z; ``roma.euler_to_rotmat('xyz', ...)``).
"""

from __future__ import annotations

import numpy as np
import numpy.typing as npt

from rig.errors import check_shape


def _skew(v: np.ndarray) -> np.ndarray:
    """(..., 3) -> (..., 3, 3) cross-product matrices ``[v]_x``."""
    x, y, z = v[..., 0], v[..., 1], v[..., 2]
    zero = np.zeros_like(x)
    return np.stack([zero, -z, y, z, zero, -x, -y, x, zero], axis=-1).reshape(v.shape[:-1] + (3, 3))


def rodrigues_to_matrix(rvec: np.ndarray) -> np.ndarray:
    """Axis-angle vectors ``(..., 3)`` (radians) to rotation matrices ``(..., 3, 3)``.

    ``R = I + sin(t)/t [r]_x + (1 - cos t)/t^2 [r]_x^2`` with ``t = |r|``, the two coefficients
    taken from their Taylor series near 0 so that tiny angles keep their full relative accuracy.
    """
    rvec = np.asarray(rvec, dtype=np.float64)
    check_shape(rvec, (..., 3), "rvec")
    t2 = np.sum(rvec * rvec, axis=-1)[..., None, None]  # (..., 1, 1)
    small = t2 < 1e-8
    t = np.sqrt(np.where(small, 1.0, t2))
    a = np.where(small, 1.0 - t2 / 6.0 + t2 * t2 / 120.0, np.sin(t) / t)
    b = np.where(small, 0.5 - t2 / 24.0 + t2 * t2 / 720.0, 2.0 * (np.sin(t / 2.0) / t) ** 2)
    Kx = _skew(rvec)
    return np.eye(3) + a * Kx + b * (Kx @ Kx)


def matrix_to_rodrigues(R: np.ndarray) -> np.ndarray:
    """Rotation matrices ``(..., 3, 3)`` to axis-angle vectors ``(..., 3)``, angle in [0, pi].

    The angle comes from ``atan2(|w|, (tr R - 1) / 2)`` with ``w = vee(R - R^T) / 2 = sin(t) axis``
    (accurate at every angle); near pi, where ``w`` vanishes, the axis comes from the symmetric
    part ``((R + R^T)/2 - cos(t) I) / (1 - cos(t)) = axis axis^T``.
    """
    R = np.asarray(R, dtype=np.float64)
    check_shape(R, (..., 3, 3), "R")
    w = 0.5 * np.stack([R[..., 2, 1] - R[..., 1, 2], R[..., 0, 2] - R[..., 2, 0],
                        R[..., 1, 0] - R[..., 0, 1]], axis=-1)  # (..., 3) sin(t) * axis
    s = np.linalg.norm(w, axis=-1)  # (...,) sin(t)
    c = 0.5 * (np.trace(R, axis1=-2, axis2=-1) - 1.0)  # (...,) cos(t)
    theta = np.arctan2(s, c)
    # generic: axis * t = w * t / sin(t); t / sin(t) -> 1 as t -> 0
    ratio = np.where(s < 1e-12, 1.0, theta / np.where(s < 1e-12, 1.0, s))
    out = w * ratio[..., None]
    near_pi = c < -0.5
    if np.any(near_pi):
        Rn, cn, wn, tn = R[near_pi], c[near_pi], w[near_pi], theta[near_pi]
        sym = 0.5 * (Rn + np.swapaxes(Rn, -1, -2))
        B = (sym - cn[:, None, None] * np.eye(3)) / (1.0 - cn)[:, None, None]  # axis axis^T
        k = np.argmax(np.diagonal(B, axis1=-2, axis2=-1), axis=-1)
        axis = np.take_along_axis(B, k[:, None, None], axis=-1)[..., 0]  # (P, 3) column k
        axis /= np.linalg.norm(axis, axis=-1, keepdims=True)
        axis *= np.where(np.sum(axis * wn, axis=-1) < 0, -1.0, 1.0)[:, None]
        out[near_pi] = axis * tn[:, None]
    return out


def euler_xyz_to_matrix(angles: np.ndarray) -> np.ndarray:
    """Euler angles ``(..., 3)`` = (a, b, g) radians to ``Rz(g) @ Ry(b) @ Rx(a)`` ``(..., 3, 3)``."""
    angles = np.asarray(angles, dtype=np.float64)
    check_shape(angles, (..., 3), "angles")
    ca, cb, cg = np.cos(angles[..., 0]), np.cos(angles[..., 1]), np.cos(angles[..., 2])
    sa, sb, sg = np.sin(angles[..., 0]), np.sin(angles[..., 1]), np.sin(angles[..., 2])
    R = np.empty(angles.shape[:-1] + (3, 3))
    R[..., 0, 0] = cg * cb
    R[..., 0, 1] = cg * sb * sa - sg * ca
    R[..., 0, 2] = cg * sb * ca + sg * sa
    R[..., 1, 0] = sg * cb
    R[..., 1, 1] = sg * sb * sa + cg * ca
    R[..., 1, 2] = sg * sb * ca - cg * sa
    R[..., 2, 0] = -sb
    R[..., 2, 1] = cb * sa
    R[..., 2, 2] = cb * ca
    return R


def axis_rotation(axis: str, angle: float | np.ndarray) -> np.ndarray:
    """Rotation about one coordinate axis ``'x' | 'y' | 'z'`` by ``angle`` radians: ``(..., 3, 3)``."""
    angle = np.asarray(angle, dtype=np.float64)
    c, s = np.cos(angle), np.sin(angle)
    one, zero = np.ones_like(c), np.zeros_like(c)
    rows = {
        "x": [one, zero, zero, zero, c, -s, zero, s, c],
        "y": [c, zero, s, zero, one, zero, -s, zero, c],
        "z": [c, -s, zero, s, c, zero, zero, zero, one],
    }[axis]
    return np.stack(rows, axis=-1).reshape(angle.shape + (3, 3))


def is_rotation(R: np.ndarray, tol: float = 1e-6) -> bool:
    """True when ``R`` (3, 3) is orthonormal with determinant +1 within ``tol``."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.all(np.isfinite(R)):
        return False
    return bool(np.abs(R.T @ R - np.eye(3)).max() < tol and abs(np.linalg.det(R) - 1.0) < tol)


def look_at(eye: npt.ArrayLike, target: npt.ArrayLike, up: npt.ArrayLike = (0.0, 0.0, 1.0)
            ) -> np.ndarray:
    """``R_cam_world`` of a camera at ``eye`` looking at ``target`` (OpenCV: x right, y down, z forward)."""
    eye, target, up = (np.asarray(v, dtype=np.float64) for v in (eye, target, up))
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, up)
    if np.linalg.norm(x) < 1e-9:
        raise ValueError("look_at: viewing direction is parallel to up")
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    return np.stack([x, y, z], axis=0)
