"""Secondary motion of the skirt: what skinning alone does not explain.

The skirt is cut into horizontal rings from the waist (h = 0) to the hem (h = 1). Each ring is a
damped spring-mass system driven by its anchor, the point of the skirt's axis at that height
skinned with the skirt's weights:

* lag: a 3D displacement x with ``x'' + 2 zeta w x' + w^2 x = -a_anchor`` (the cloth stays behind
  when the body accelerates, then swings back); vertical motion is damped more;
* twist: an angle phi about the pelvis' up axis with ``phi'' + 2 zeta w phi' + w^2 phi =
  -yaw''`` (the hem lags behind a turn);
* flare: the hem opens outward (and rises a little) with the square of the low-passed yaw rate,
  as a spinning skirt does.

Springs start in equilibrium with the first frame's inputs, integrate with sub-steps, and every
output saturates smoothly (tanh), so the result is deterministic, bounded, smooth in time and
exactly zero for a motionless pose. Effects grow with h^2 (h^1.5 for the flare) and fade to zero
across the seams (the soft ``mask``), so the waist and the legs are untouched.

Offsets are in WORLD coordinates, (F, N, 3), added to the skinned vertices.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np
from scipy import ndimage

from rig.sim.subject.skinning import dqs, skinning_transforms, skirt_weights
from rig.skeleton import Skeleton


@dataclass(frozen=True)
class GarmentModel:
    """The skirt of a subject and its dynamics parameters."""

    top_z: float
    """Rest height of the waistband (h = 0)."""
    hem_z: float
    """Rest height of the hem (h = 1)."""
    hip_half_width_m: float
    """Sets the left/right split of the skirt's skinning weights."""
    mask: np.ndarray
    """(N,) in [0, 1]: how much each vertex moves with the skirt (soft across the seams)."""
    n_rings: int = 8
    top_frequency_hz: float = 2.0
    """Natural frequency of the ring at the waist."""
    hem_frequency_hz: float = 1.2
    """Natural frequency of the ring at the hem (longer cloth swings slower)."""
    damping_ratio: float = 0.3
    vertical_gain: float = 0.3
    """Scale of the vertical lag relative to the horizontal one."""
    max_lag_m: float = 0.08
    """Saturation of the lag displacement."""
    max_twist_rad: float = 0.35
    """Saturation of the twist lag."""
    flare_per_rate2_s2: float = 0.02
    """Flare (fraction of the radius) per (rad/s)^2 of yaw rate."""
    max_flare: float = 0.35
    """Saturation of the flare fraction."""
    flare_time_constant_s: float = 0.25
    """Low-pass time constant of the yaw rate that drives the flare."""
    substeps: int = 8
    """Integration sub-steps per frame."""
    drive_smoothing_s: float = 0.03
    """Gaussian smoothing (standard deviation) of the anchor paths before differentiation: the
    cloth does not feel kinks of the motion (e.g. a foot taking over the support)."""

    def height_fraction(self, z: np.ndarray) -> np.ndarray:
        """h in [0, 1] for rest heights ``z`` (...)."""
        return np.clip((self.top_z - np.asarray(z)) / (self.top_z - self.hem_z), 0.0, 1.0)


class _Subject(Protocol):
    skeleton: Skeleton
    vertices_rest: np.ndarray
    garment: GarmentModel | None


class _Motion(Protocol):  # read-only: a Motion is frozen
    @property
    def fps(self) -> float: ...
    @property
    def theta(self) -> np.ndarray: ...
    @property
    def root_rotation(self) -> np.ndarray: ...
    @property
    def root_translation(self) -> np.ndarray: ...


def _second_difference(x: np.ndarray, dt: float) -> np.ndarray:
    """Central second derivative along axis 0, edges copied from their neighbours."""
    if len(x) < 3:
        return np.zeros_like(x)
    a = np.empty_like(x)
    a[1:-1] = (x[2:] - 2.0 * x[1:-1] + x[:-2]) / dt**2
    a[0], a[-1] = a[1], a[-2]
    return a


def _first_difference(x: np.ndarray, dt: float) -> np.ndarray:
    if len(x) < 2:
        return np.zeros_like(x)
    return np.gradient(x, dt, axis=0)


def _springs(drive: np.ndarray, omega: np.ndarray, zeta: float, dt: float,
             substeps: int) -> np.ndarray:
    """Damped springs ``x'' + 2 zeta w x' + w^2 x = drive(t)``, (F, R, ...) -> (F, R, ...).

    Semi-implicit Euler with ``substeps`` per frame; the drive is held per frame; the state
    starts in equilibrium with the first frame's drive.
    """
    w = omega.reshape((-1,) + (1,) * (drive.ndim - 2))
    x = drive[0] / w**2
    v = np.zeros_like(x)
    out = np.empty_like(drive)
    h = dt / substeps
    for f in range(len(drive)):
        for _ in range(substeps):
            v = v + h * (drive[f] - 2.0 * zeta * w * v - w**2 * x)
            x = x + h * v
        out[f] = x
    return out


def _saturate(x: np.ndarray, limit: float) -> np.ndarray:
    return limit * np.tanh(x / limit)


def _yaw(R: np.ndarray) -> np.ndarray:
    """Unwrapped heading (F,) of frames (F, 3, 3) whose forward is -y at rest."""
    fwd = -R[:, :, 1]
    return np.unwrap(np.arctan2(fwd[:, 1], fwd[:, 0]))


def simulate_garment(subject: _Subject, motion: _Motion) -> np.ndarray:
    """World-space offsets (F, N, 3) of the skirt, to add after skinning; zeros without one."""
    n_frames, n_vertices = len(motion.theta), len(subject.vertices_rest)
    g = subject.garment
    offsets = np.zeros((n_frames, n_vertices, 3))
    if g is None or n_frames == 0:
        return offsets
    sk = subject.skeleton
    dt = 1.0 / motion.fps
    T = sk.forward_kinematics(motion.theta, motion.root_rotation, motion.root_translation)
    R_pelvis = T[:, sk.joint_index("pelvis"), :3, :3]  # (F, 3, 3)
    up = R_pelvis[:, :, 2]  # (F, 3)

    # ring anchors: the skirt's axis skinned with the skirt's weights
    ring_h = np.linspace(0.0, 1.0, g.n_rings)
    ring_rest = np.zeros((g.n_rings, 3))
    ring_rest[:, 2] = g.top_z + ring_h * (g.hem_z - g.top_z)
    W_ring = skirt_weights(sk, ring_rest, g.top_z, g.hem_z, g.hip_half_width_m)
    anchors = dqs(ring_rest, W_ring, skinning_transforms(sk, T))  # (F, R, 3)
    omega = 2.0 * np.pi * (g.top_frequency_hz
                           + ring_h * (g.hem_frequency_hz - g.top_frequency_hz))  # (R,)
    sigma = g.drive_smoothing_s * motion.fps
    if sigma > 0 and n_frames > 1:
        anchors = ndimage.gaussian_filter1d(anchors, sigma, axis=0, mode="nearest")
    accel = _second_difference(anchors, dt) * (1.0, 1.0, g.vertical_gain)
    lag = _springs(-accel, omega, g.damping_ratio, dt, g.substeps)  # (F, R, 3)
    norm = np.linalg.norm(lag, axis=-1, keepdims=True)
    lag = lag * _saturate(norm, g.max_lag_m) / np.maximum(norm, 1e-12)

    yaw = _yaw(R_pelvis)
    if sigma > 0 and n_frames > 1:
        yaw = ndimage.gaussian_filter1d(yaw, sigma, mode="nearest")
    yaw_acc = _second_difference(yaw, dt)
    twist = _springs(np.repeat(-yaw_acc[:, None], g.n_rings, axis=1), omega, g.damping_ratio,
                     dt, g.substeps)  # (F, R)
    twist = _saturate(twist, g.max_twist_rad)
    rate = _first_difference(yaw, dt)
    alpha = dt / (g.flare_time_constant_s + dt)
    rate_lp = np.empty_like(rate)
    state = rate[0] if len(rate) else 0.0
    for f in range(len(rate)):
        state = state + alpha * (rate[f] - state)
        rate_lp[f] = state
    flare = _saturate(g.flare_per_rate2_s2 * rate_lp**2, g.max_flare)  # (F,)

    # per vertex: interpolate the rings at the vertex's height
    sel = np.flatnonzero(g.mask > 0)
    v_rest = subject.vertices_rest[sel]
    h = g.height_fraction(v_rest[:, 2])  # (S,)
    pos = h * (g.n_rings - 1)
    r0 = np.minimum(pos.astype(int), g.n_rings - 2)
    t = pos - r0  # (S,)
    lag_v = (1.0 - t)[None, :, None] * lag[:, r0] + t[None, :, None] * lag[:, r0 + 1]
    twist_v = (1.0 - t)[None] * twist[:, r0] + t[None] * twist[:, r0 + 1]  # (F, S)
    radial_rest = v_rest * (1.0, 1.0, 0.0)  # from the skirt's axis, horizontal
    radial = np.einsum("fab,sb->fsa", R_pelvis, radial_rest)  # (F, S, 3)
    tangent = np.cross(up[:, None, :], radial)
    profile = h**2
    flare_v = flare[:, None] * h**1.5  # (F, S)
    off = (profile[None, :, None] * (lag_v + twist_v[..., None] * tangent)
           + flare_v[..., None] * radial
           + 0.5 * (flare_v * np.linalg.norm(radial_rest, axis=1))[..., None] * up[:, None, :])
    offsets[:, sel] = g.mask[sel][None, :, None] * off
    return offsets
