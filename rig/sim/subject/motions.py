"""A library of named motions for the studio skeleton (docs/skeleton.md).

Each motion is a function of time giving joint angles by DOF name and the root's orientation;
a common finishing step turns it into ``theta`` (F, 27), ``root_rotation`` (F, 3) (Euler, R =
Rz Ry Rx) and ``root_translation`` (F, 3):

* angles are clipped to the joint limits;
* for motions on foot the root moves so that the supporting (lowest) foot does not slide
  ("planting"); walking on a circle comes out of the gait itself;
* the root height is set every frame so that the lowest sole point touches the floor z = 0;
* the horizontal path is centred on the origin of the capture volume.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
from scipy import ndimage
from scipy.interpolate import PchipInterpolator

from rig.errors import ConfigError
from rig.skeleton import STUDIO_DOFS, Skeleton

_DEG = np.pi / 180.0


@dataclass(frozen=True)
class Motion:
    """A pose sequence sampled at ``fps``."""

    name: str
    fps: float
    theta: np.ndarray
    """(F, 27) joint angles, radians, in the skeleton's DOF order."""
    root_rotation: np.ndarray
    """(F, 3) Euler angles alpha of the root, R = Rz(g) Ry(b) Rx(a)."""
    root_translation: np.ndarray
    """(F, 3) root position t, metres, world frame."""

    @property
    def n_frames(self) -> int:
        return len(self.theta)

    @property
    def times_s(self) -> np.ndarray:
        return np.arange(self.n_frames) / self.fps


@dataclass
class _Spec:
    angles_deg: dict[str, np.ndarray | float]
    """DOF name -> (F,) or constant degrees (DOFs not named stay 0)."""
    root_deg: np.ndarray
    """(F, 3) root Euler angles (lean forward, lean left, heading), degrees."""
    plant: bool = True
    xy_m: np.ndarray | None = None
    """(F, 2) prescribed horizontal root path when not planting."""


def _bump(phase: np.ndarray, centre: float, width: float) -> np.ndarray:
    """Periodic Gaussian bump in a cycle fraction ``phase`` (any real), peak 1 at ``centre``."""
    d = (phase - centre + 0.5) % 1.0 - 0.5
    return np.exp(-0.5 * (d / width) ** 2)


def _smoothstep(x: np.ndarray) -> np.ndarray:
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3.0 - 2.0 * x)


def _both(angles: dict[str, np.ndarray | float], name: str, right, left) -> None:
    angles["r_" + name] = right
    angles["l_" + name] = left


# ----------------------------------------------------------------------------------------------
# the motions: t (F,) seconds, duration_s -> _Spec
def _tpose(t: np.ndarray, duration_s: float, rng: np.random.Generator | None) -> _Spec:
    return _Spec({}, np.zeros((len(t), 3)), plant=False, xy_m=np.zeros((len(t), 2)))


def _gait(t: np.ndarray, amp: np.ndarray) -> dict[str, np.ndarray | float]:
    """Joint angles of a walking cycle (1.1 s), scaled by ``amp`` (F,) in [0, 1].

    Knees and ankles reach their full swing early (the feet lift even on the first short
    steps), so a swinging toe never drags along the floor.
    """
    a: dict[str, np.ndarray | float] = {}
    lift = np.minimum(1.0, 3.0 * amp)
    phase = t / 1.1
    for side, ph in (("r", phase), ("l", phase + 0.5)):
        hip = 10.0 + 20.0 * np.cos(2.0 * np.pi * ph)
        knee = 5.0 + 12.0 * _bump(ph, 0.15, 0.08) + 58.0 * _bump(ph, 0.72, 0.1)
        # plantar flexion at toe-off, then toes up for clearance during the swing
        ankle = (3.0 + 8.0 * _bump(ph, 0.45, 0.12) - 8.0 * _bump(ph, 0.6, 0.04)
                 + 10.0 * _bump(ph, 0.82, 0.07))
        a[f"{side}_hip_flex"] = amp * hip
        a[f"{side}_knee_flex"] = lift * knee + 3.0
        a[f"{side}_ankle_flex"] = lift * ankle
        a[f"{side}_hip_abd"] = 2.0
        # the arm swings with the opposite leg
        a[f"{side}_shoulder_fwd"] = 5.0 - amp * 18.0 * np.cos(2.0 * np.pi * (ph + 0.45))
        a[f"{side}_shoulder_elev"] = -78.0
        a[f"{side}_elbow_flex"] = 15.0 + amp * 10.0 * (1.0 - np.cos(2.0 * np.pi * (ph + 0.45)))
    a["spine_twist"] = -amp * 5.0 * np.sin(2.0 * np.pi * phase)
    a["spine_flex"] = 3.0
    return a


def _walk(t: np.ndarray, duration_s: float, rng: np.random.Generator | None) -> _Spec:
    ramp = _smoothstep(t / 0.8) * _smoothstep((duration_s - t) / 0.8)
    angles = _gait(t, ramp)
    phase = t / 1.1
    root = np.zeros((len(t), 3))
    root[:, 1] = ramp * 3.0 * np.sin(2.0 * np.pi * phase)  # pelvic list
    root[:, 2] = ramp * 4.0 * np.sin(2.0 * np.pi * phase)  # pelvic rotation
    # heading: turning left at 70 deg/s walks a circle of about 1 m radius
    dt = t[1] - t[0] if len(t) > 1 else 0.0
    root[:, 2] += 70.0 * dt * np.cumsum(ramp)
    return _Spec(angles, root)


def _turn(t: np.ndarray, duration_s: float, rng: np.random.Generator | None) -> _Spec:
    # a full turn to the left in 2.5 s, hold 0.5 s, back to the right, hold: 6 s period
    c = t % 6.0
    heading = 360.0 * (_smoothstep((c - 0.25) / 2.5) - _smoothstep((c - 3.25) / 2.5))
    a: dict[str, np.ndarray | float] = {}
    _both(a, "shoulder_elev", -55.0, -55.0)
    _both(a, "elbow_flex", 20.0, 20.0)
    _both(a, "knee_flex", 8.0, 8.0)
    _both(a, "hip_flex", 5.0, 5.0)
    root = np.zeros((len(t), 3))
    root[:, 2] = heading
    return _Spec(a, root, plant=False, xy_m=np.zeros((len(t), 2)))


def _arm_swings(t: np.ndarray, duration_s: float, rng: np.random.Generator | None) -> _Spec:
    w = 2.0 * np.pi * t / 2.0
    a: dict[str, np.ndarray | float] = {}
    _both(a, "shoulder_elev", -30.0 + 55.0 * np.sin(w), -30.0 + 55.0 * np.sin(w + 0.6))
    _both(a, "shoulder_fwd", 30.0 + 40.0 * np.sin(0.5 * w), 30.0 - 40.0 * np.sin(0.5 * w))
    _both(a, "shoulder_twist", 30.0 * np.sin(w + 1.0), 30.0 * np.sin(w + 1.0))
    _both(a, "elbow_flex", 40.0 + 35.0 * np.sin(1.5 * w), 40.0 + 35.0 * np.sin(1.5 * w + 1.0))
    _both(a, "wrist_flex", 25.0 * np.sin(2.0 * w), 25.0 * np.sin(2.0 * w + 0.5))
    a["spine_twist"] = 10.0 * np.sin(0.5 * w)
    a["neck_twist"] = 20.0 * np.sin(0.5 * w)
    return _Spec(a, np.zeros((len(t), 3)))


def _squat(t: np.ndarray, duration_s: float, rng: np.random.Generator | None) -> _Spec:
    d = 0.5 - 0.5 * np.cos(2.0 * np.pi * t / 3.0)  # depth 0..1, 3 s period
    lean, hip, knee = 20.0 * d, 85.0 * d, 95.0 * d
    a: dict[str, np.ndarray | float] = {}
    _both(a, "hip_flex", hip, hip)
    _both(a, "knee_flex", knee, knee)
    _both(a, "ankle_flex", lean - hip + knee, lean - hip + knee)  # keeps the feet flat
    _both(a, "hip_abd", 8.0 * d, 8.0 * d)
    _both(a, "shoulder_elev", -78.0 + 70.0 * d, -78.0 + 70.0 * d)
    _both(a, "shoulder_fwd", 10.0 + 70.0 * d, 10.0 + 70.0 * d)
    _both(a, "elbow_flex", 15.0, 15.0)
    a["spine_flex"] = 10.0 * d
    a["neck_flex"] = -15.0 * d
    root = np.zeros((len(t), 3))
    root[:, 0] = lean
    return _Spec(a, root)


def _reach(t: np.ndarray, duration_s: float, rng: np.random.Generator | None) -> _Spec:
    c = (t % 8.0) / 8.0
    up_r, up_l = _bump(c, 0.125, 0.06), _bump(c, 0.375, 0.06)
    low = _bump(c, 0.7, 0.08)
    a: dict[str, np.ndarray | float] = {}
    _both(a, "shoulder_elev", -78.0 + 150.0 * up_r + 40.0 * low, -78.0 + 150.0 * up_l + 40.0 * low)
    _both(a, "shoulder_fwd", 10.0 + 30.0 * up_r + 60.0 * low, 10.0 + 30.0 * up_l + 60.0 * low)
    _both(a, "elbow_flex", 20.0 - 15.0 * up_r, 20.0 - 15.0 * up_l)
    _both(a, "wrist_flex", -20.0 * up_r, -20.0 * up_l)
    a["spine_bend"] = 15.0 * up_r - 15.0 * up_l
    a["spine_twist"] = -10.0 * up_r + 10.0 * up_l
    a["neck_flex"] = -25.0 * (up_r + up_l) + 20.0 * low
    a["spine_flex"] = 40.0 * low
    hip, knee, lean = 45.0 * low, 50.0 * low, 10.0 * low
    _both(a, "hip_flex", hip, hip)
    _both(a, "knee_flex", knee, knee)
    _both(a, "ankle_flex", lean - hip + knee, lean - hip + knee)
    root = np.zeros((len(t), 3))
    root[:, 0] = lean
    return _Spec(a, root)


def _kick(t: np.ndarray, duration_s: float, rng: np.random.Generator | None) -> _Spec:
    c = (t % 2.0) / 2.0  # one kick with the right leg every 2 s
    chamber = _bump(c, 0.45, 0.1)
    snap = _bump(c, 0.55, 0.07)
    a: dict[str, np.ndarray | float] = {}
    a["r_hip_flex"] = 75.0 * chamber
    a["r_knee_flex"] = np.maximum(90.0 * chamber - 85.0 * snap, 0.0)  # chamber, then extend
    a["r_ankle_flex"] = -30.0 * snap
    a["l_knee_flex"] = 10.0 * chamber
    lean = -10.0 * chamber
    a["l_ankle_flex"] = lean + a["l_knee_flex"]
    _both(a, "shoulder_elev", -60.0 + 30.0 * chamber, -60.0 + 30.0 * chamber)
    _both(a, "shoulder_fwd", 20.0 + 30.0 * chamber, 20.0 - 20.0 * chamber)
    _both(a, "elbow_flex", 70.0, 70.0)
    a["spine_flex"] = 10.0 * chamber
    root = np.zeros((len(t), 3))
    root[:, 0] = lean
    root[:, 1] = -4.0 * chamber  # weight over the left foot
    return _Spec(a, root)


def _dance(t: np.ndarray, duration_s: float, rng: np.random.Generator | None) -> _Spec:
    beat = t / 0.5  # 120 bpm
    w = np.pi * beat  # one left-right step every two beats
    a: dict[str, np.ndarray | float] = {}
    bounce = 12.0 + 10.0 * (0.5 - 0.5 * np.cos(2.0 * w))
    _both(a, "knee_flex", bounce + 10.0 * np.maximum(np.sin(w), 0.0),
          bounce + 10.0 * np.maximum(-np.sin(w), 0.0))
    _both(a, "hip_flex", 0.7 * bounce, 0.7 * bounce)
    _both(a, "ankle_flex", 0.3 * bounce, 0.3 * bounce)
    _both(a, "hip_abd", 6.0 + 6.0 * np.sin(w), 6.0 - 6.0 * np.sin(w))
    _both(a, "shoulder_elev", -5.0 + 40.0 * np.sin(w), -5.0 - 40.0 * np.sin(w))
    _both(a, "shoulder_fwd", 35.0 + 20.0 * np.cos(w), 35.0 - 20.0 * np.cos(w))
    _both(a, "elbow_flex", 50.0 + 25.0 * np.sin(2.0 * w), 50.0 - 25.0 * np.sin(2.0 * w))
    _both(a, "wrist_flex", 30.0 * np.sin(2.0 * w), -30.0 * np.sin(2.0 * w))
    a["spine_bend"] = 12.0 * np.sin(w)
    a["spine_twist"] = 15.0 * np.sin(0.5 * w)
    a["neck_bend"] = -10.0 * np.sin(w)
    a["neck_flex"] = 8.0 * np.sin(2.0 * w)
    root = np.zeros((len(t), 3))
    root[:, 1] = -5.0 * np.sin(w)
    root[:, 2] = 60.0 * np.sin(2.0 * np.pi * t / 8.0)  # sway round to face other cameras
    return _Spec(a, root)


_RANDOM_RANGE_DEG = {
    "hip_flex": (-10.0, 40.0), "hip_abd": (-5.0, 20.0), "hip_rot": (-15.0, 15.0),
    "knee_flex": (0.0, 45.0), "ankle_flex": (-15.0, 15.0), "shoulder_elev": (-85.0, 60.0),
    "shoulder_fwd": (-20.0, 90.0), "shoulder_twist": (-45.0, 45.0), "elbow_flex": (0.0, 110.0),
    "wrist_flex": (-40.0, 40.0),
}
"""Key-frame ranges of ``random`` per DOF (without the side prefix), degrees; DOFs not listed
use the middle half of their limits. Legs stay modest so that a foot stays on the floor."""


def _random(t: np.ndarray, duration_s: float, rng: np.random.Generator | None) -> _Spec:
    if rng is None:
        raise ConfigError("motion 'random' needs an rng (numpy.random.Generator)")
    key_s = 0.8
    keys = np.arange(-1.0, t[-1] / key_s + 2.0 if len(t) else 1.0) * key_s
    angles = {}
    for name, _, _, lo, hi in STUDIO_DOFS:
        lo_c, hi_c = _RANDOM_RANGE_DEG.get(name.removeprefix("r_").removeprefix("l_"),
                                           (0.75 * lo + 0.25 * hi, 0.25 * lo + 0.75 * hi))
        angles[name] = PchipInterpolator(keys, rng.uniform(lo_c, hi_c, len(keys)))(t)
    root = np.stack([PchipInterpolator(keys, rng.uniform(-8.0, 8.0, len(keys)))(t),
                     PchipInterpolator(keys, rng.uniform(-6.0, 6.0, len(keys)))(t),
                     PchipInterpolator(keys, np.cumsum(rng.uniform(-60.0, 60.0, len(keys))))(t)],
                    axis=-1)
    xy = np.stack([PchipInterpolator(keys, rng.uniform(-0.5, 0.5, len(keys)))(t)
                   for _ in range(2)], axis=-1)
    return _Spec(angles, root, plant=False, xy_m=xy)


_MOTIONS: dict[str, tuple[Callable[..., _Spec], float]] = {
    "tpose": (_tpose, 1.0), "walk": (_walk, 8.0), "turn": (_turn, 6.0),
    "arm_swings": (_arm_swings, 4.0), "squat": (_squat, 6.0), "reach": (_reach, 8.0),
    "kick": (_kick, 4.0), "dance": (_dance, 8.0), "random": (_random, 8.0),
}


def motion_names() -> tuple[str, ...]:
    """Names accepted by :func:`make_motion`."""
    return tuple(_MOTIONS)


# ----------------------------------------------------------------------------------------------
# finishing: limits, planting, floor contact, centring
def sole_points(skeleton: Skeleton) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Contact points of the soles: joint indices (6,), offsets in the joint frames (6, 3) and
    foot index (6,) (0 right, 1 left). Heel under the ankle's back, ball under the toe joint and
    tip under the big toe, all at z = 0 in the rest pose."""
    P = skeleton.rest_joint_positions()
    L = skeleton.rest_landmarks()
    names = skeleton.landmark_names
    joints, offsets, foot = [], [], []
    for k, (side, tip) in enumerate((("r", "RBigToe"), ("l", "LBigToe"))):
        ankle, toe = skeleton.joint_index(f"{side}_ankle"), skeleton.joint_index(f"{side}_toe")
        heel = P[ankle] + 0.45 * (P[ankle] - P[toe])
        for j, point in ((ankle, heel), (toe, P[toe]), (toe, L[names.index(tip)])):
            joints.append(j)
            offsets.append(point * (1.0, 1.0, 0.0) - P[j])
            foot.append(k)
    return np.array(joints), np.array(offsets), np.array(foot)


def sole_positions(skeleton: Skeleton, T_world_joint: np.ndarray) -> np.ndarray:
    """World positions (..., 6, 3) of :func:`sole_points` from transforms (..., J, 4, 4)."""
    joints, offsets, _ = sole_points(skeleton)
    T = T_world_joint[..., joints, :, :]
    return (T[..., :3, :3] @ offsets[..., None])[..., 0] + T[..., :3, 3]


_CONTACT_SOFTNESS_M = 0.01
"""Sole points this much above the lowest one carry e^-1 of its share of the support."""


_PATH_SMOOTHING_FRAMES = 4.0
"""Gaussian smoothing (frames) of the planted root path."""


def _planted_path(soles: np.ndarray) -> np.ndarray:
    """Root path (F, 2) that keeps the supporting sole points fixed on the floor.

    The support is shared among the six sole points by a softmax of their heights (the lowest
    carries most), and the root moves against their weighted horizontal velocity. The shares
    change smoothly, so the root velocity never jumps when one foot takes over from the other
    or the heel rolls over to the toe.
    """
    z = soles[..., 2]
    w = np.exp(-(z - z.min(axis=1, keepdims=True)) / _CONTACT_SOFTNESS_M)
    w /= w.sum(axis=1, keepdims=True)  # (F, 6)
    path = np.zeros((len(soles), 2))
    if len(soles) > 1:
        wm = 0.5 * (w[1:] + w[:-1])  # (F-1, 6)
        step = -np.einsum("fk,fkc->fc", wm, soles[1:, :, :2] - soles[:-1, :, :2])
        path[1:] = np.cumsum(step, axis=0)
    # the procedural gait's feet do not keep a constant distance during double support; a
    # short smoothing turns the resulting speed jitter into a few millimetres of foot slide
    return ndimage.gaussian_filter1d(path, _PATH_SMOOTHING_FRAMES, axis=0, mode="nearest")


def _finish(name: str, spec: _Spec, skeleton: Skeleton, fps: float) -> Motion:
    n = len(spec.root_deg)
    theta = np.zeros((n, skeleton.n_dofs))
    for dof, values in spec.angles_deg.items():
        theta[:, skeleton.dof_index(dof)] = np.broadcast_to(values, (n,)) * _DEG
    theta = skeleton.clamp_to_limits(theta)
    alpha = spec.root_deg * _DEG
    rest = skeleton.rest_root_translation_m
    t = np.tile(rest, (n, 1))
    soles = sole_positions(skeleton, skeleton.forward_kinematics(theta, alpha, t))  # (F, 6, 3)
    if spec.plant:
        t[:, :2] = _planted_path(soles)
    elif spec.xy_m is not None:
        t[:, :2] = spec.xy_m
    if n:
        t[:, :2] -= 0.5 * (t[:, :2].min(axis=0) + t[:, :2].max(axis=0))
        t[:, 2] -= soles[..., 2].min(axis=1)
    return Motion(name, float(fps), theta, alpha, t)


def make_motion(name: str, skeleton: Skeleton, *, n_frames: int | None = None,
                fps: float = 50.0, rng: np.random.Generator | None = None) -> Motion:
    """The named motion (see :func:`motion_names`) for ``skeleton``, ``n_frames`` at ``fps``.

    ``n_frames`` defaults to the motion's natural length (1-8 s); ``rng`` is needed by
    ``random`` only. Same arguments, same arrays.
    """
    if name not in _MOTIONS:
        raise ConfigError(f"unknown motion {name!r}; choose one of {', '.join(_MOTIONS)}")
    if fps <= 0:
        raise ConfigError(f"fps must be positive, got {fps}")
    fn, default_s = _MOTIONS[name]
    n = int(round(default_s * fps)) if n_frames is None else int(n_frames)
    if n < 1:
        raise ConfigError(f"n_frames must be at least 1, got {n}")
    t = np.arange(n) / fps
    return _finish(name, fn(t, n / fps, rng), skeleton, fps)
