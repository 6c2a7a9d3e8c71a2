"""The synthetic subject's body: proportions, rest-pose joints, an implicit clothed surface, and
its closed mesh with clothing labels.

The surface is a smooth union of ellipsoids, tapered capsules and (optionally) a flared skirt
frustum, clipped at the floor z = 0. It is meshed with marching cubes at a resolution chosen for
the target vertex count, decimated mildly (quadric), relaxed tangentially and projected back onto
the implicit surface, which keeps the triangles close to uniform. Rest pose: T-pose facing -y,
left = +x, z up, soles on z = 0 (docs/skeleton.md).
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass

import fast_simplification
import numpy as np
import scipy.sparse as sp
import trimesh
from skimage.measure import marching_cubes

from rig.errors import StudioError
from rig.skeleton import STUDIO_JOINTS, STUDIO_LANDMARKS

LABEL_NAMES: tuple[str, ...] = ("skin", "face", "hair", "shirt", "skirt", "pants", "shoes")
"""Clothing labels; a vertex's label is an index into this tuple."""
LABEL_RIGIDITY: tuple[float, ...] = (200.0, 200.0, 200.0, 10.0, 10.0, 15.0, 200.0)
"""ARAP rigidity per label (docs/implementation-notes.md Sec. 2: loose cloth 10, pants 15, skin/face/shoes 200; short
hair moves with the head and counts as skin)."""

_J = {name: i for i, (name, _) in enumerate(STUDIO_JOINTS)}
_L = {name: i for i, (name, _) in enumerate(STUDIO_LANDMARKS)}


@dataclass(frozen=True)
class BodyParams:
    """Proportions of one subject (metres)."""

    height_m: float
    """Floor to the top of the head."""
    leg_fraction: float
    """Hip-joint height / height."""
    shoulder_half_width_m: float
    """|x| of the shoulder joints."""
    hip_half_width_m: float
    """|x| of the hip joints."""
    girth: float
    """Scale of all limb and torso radii (1 = average)."""
    arm_length_m: float
    """Shoulder joint to wrist joint."""
    head_scale: float
    """Scale of the head (1 = average for the height)."""
    skirt_hem_height_m: float
    """Height of the skirt's hem above the floor."""
    skirt_hem_radius_m: float
    """Half-width (x) of the skirt at the hem; the depth (y) is 0.85 of it."""


def draw_body_params(rng: np.random.Generator,
                     height_range_m: tuple[float, float] = (1.62, 1.88)) -> BodyParams:
    """Plausible proportions drawn around a 1.75 m adult."""
    H = float(rng.uniform(*height_range_m))
    s = H / 1.75
    leg = float(rng.uniform(0.505, 0.535))
    return BodyParams(
        height_m=H, leg_fraction=leg,
        shoulder_half_width_m=float(0.175 * s * rng.uniform(0.93, 1.07)),
        hip_half_width_m=float(0.088 * s * rng.uniform(0.93, 1.08)),
        girth=float(rng.uniform(0.9, 1.15)),
        arm_length_m=float(0.55 * s * rng.uniform(0.96, 1.04)),
        head_scale=float(rng.uniform(0.95, 1.05)),
        skirt_hem_height_m=float(leg * H * rng.uniform(0.5, 0.62)),
        skirt_hem_radius_m=float(0.30 * s * rng.uniform(0.9, 1.12)),
    )


def reference_body_params(height_m: float = 1.75) -> BodyParams:
    """The middle of every range of :func:`draw_body_params`, scaled to ``height_m``."""
    s = height_m / 1.75
    leg = 0.52
    return BodyParams(height_m=height_m, leg_fraction=leg, shoulder_half_width_m=0.175 * s,
                      hip_half_width_m=0.088 * s * 1.005, girth=1.025, arm_length_m=0.55 * s,
                      head_scale=1.0, skirt_hem_height_m=leg * height_m * 0.56,
                      skirt_hem_radius_m=0.30 * s * 1.01)


# ----------------------------------------------------------------------------------------------
# rest-pose joints and landmarks
@dataclass(frozen=True)
class _Frame:
    """Derived rest-pose measurements shared by joints, landmarks and primitives."""

    s: float          # H / 1.75
    hip_z: float
    up: Callable[[float], float]  # canonical height above the hips (1.75 m body) -> z
    head_c: np.ndarray  # head ellipsoid centre
    head_r: np.ndarray  # head ellipsoid radii
    waist_z: float


def _frame(p: BodyParams) -> _Frame:
    s = p.height_m / 1.75
    hip_z = p.leg_fraction * p.height_m
    head_r = np.array([0.077, 0.097, 0.115]) * s * p.head_scale
    # the canonical upper body is 0.84 m from the hips to the top of the head
    k = (p.height_m - hip_z) / 0.84

    def up(c: float) -> float:
        return hip_z + c * k

    head_c = np.array([0.0, 0.0, p.height_m - head_r[2]])
    return _Frame(s, hip_z, up, head_c, head_r, up(0.17))


def joint_positions(p: BodyParams) -> np.ndarray:
    """Rest-pose (T-pose) joint positions (23, 3) in :data:`rig.skeleton.STUDIO_JOINTS` order."""
    f = _frame(p)
    s, sx = f.s, p.shoulder_half_width_m
    shoulder_z = f.up(0.515)
    elbow_x = sx + 0.545 * p.arm_length_m
    wrist_x = sx + p.arm_length_m
    hand_x = wrist_x + 0.185 * s
    knee_z = 0.54 * f.hip_z
    ankle_z, hx = 0.085 * s, p.hip_half_width_m
    P = {
        "pelvis": (0.0, 0.0, f.hip_z + 0.035 * s),
        "spine_lower": (0.0, 0.01 * s, f.up(0.14)),
        "spine_upper": (0.0, 0.0, f.up(0.33)),
        "neck": (0.0, 0.012 * s, f.up(0.545)),
        "head": (0.0, 0.0, f.head_c[2] - 0.03 * s),
    }
    for side, sign in (("r", -1.0), ("l", 1.0)):
        P[f"{side}_clavicle"] = (sign * 0.025 * s, 0.0, shoulder_z - 0.01 * s)
        P[f"{side}_shoulder"] = (sign * sx, 0.0, shoulder_z)
        P[f"{side}_elbow"] = (sign * elbow_x, 0.0, shoulder_z)
        P[f"{side}_wrist"] = (sign * wrist_x, 0.0, shoulder_z)
        P[f"{side}_hand"] = (sign * hand_x, 0.0, shoulder_z)
        P[f"{side}_hip"] = (sign * hx, 0.0, f.hip_z)
        P[f"{side}_knee"] = (sign * hx, -0.005 * s, knee_z)
        P[f"{side}_ankle"] = (sign * hx, 0.03 * s, ankle_z)
        P[f"{side}_toe"] = (sign * hx, -0.10 * s, 0.03 * s)
    return np.array([P[name] for name, _ in STUDIO_JOINTS], dtype=np.float64)


def landmark_positions(p: BodyParams) -> np.ndarray:
    """Rest-pose landmark positions (21, 3) in :data:`rig.skeleton.STUDIO_LANDMARKS` order."""
    f = _frame(p)
    P = joint_positions(p)
    c, r, s = f.head_c, f.head_r, f.s
    L = {
        "Nose": (0.0, c[1] - r[1] - 0.014 * s, c[2] - 0.02 * s),
        "Neck": (0.0, 0.0, P[_J["r_shoulder"], 2]),
        "MidHip": (0.0, 0.0, f.hip_z),
    }
    for side, sign, S in (("r", -1.0, "R"), ("l", 1.0, "L")):
        for joint, name in (("shoulder", "Shoulder"), ("elbow", "Elbow"), ("wrist", "Wrist"),
                            ("hip", "Hip"), ("knee", "Knee"), ("ankle", "Ankle")):
            L[S + name] = tuple(P[_J[f"{side}_{joint}"]])
        L[S + "Eye"] = (sign * 0.4 * r[0], c[1] - 0.9 * r[1], c[2] + 0.1 * r[2])
        L[S + "Ear"] = (sign * r[0], c[1] + 0.05 * r[1], c[2] - 0.05 * r[2])
        hx = P[_J[f"{side}_toe"], 0]
        L[S + "BigToe"] = (hx - sign * 0.018 * s, -0.16 * s, 0.025 * s)
    return np.array([L[name] for name, _ in STUDIO_LANDMARKS], dtype=np.float64)


# ----------------------------------------------------------------------------------------------
# implicit surface
def _sd_ellipsoid(q: np.ndarray, c, r) -> np.ndarray:
    """Approximate signed distance to an axis-aligned ellipsoid (exact on the surface)."""
    d = (q - np.asarray(c)) / np.asarray(r)
    k0 = np.linalg.norm(d, axis=-1)
    k1 = np.linalg.norm(d / np.asarray(r), axis=-1)
    return k0 * (k0 - 1.0) / np.maximum(k1, 1e-12)


def _sd_round_cone(q: np.ndarray, a, b, ra: float, rb: float) -> np.ndarray:
    """Signed distance to a capsule tapering from radius ``ra`` at ``a`` to ``rb`` at ``b``."""
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    ab = b - a
    t = np.clip(((q - a) @ ab) / (ab @ ab), 0.0, 1.0)
    # radius interpolated along the axis: close enough to the exact round cone for slow tapers
    return np.linalg.norm(q - (a + t[..., None] * ab), axis=-1) - (ra + (rb - ra) * t)


def _sd_skirt(q: np.ndarray, top_z: float, hem_z: float, top_r, hem_r,
              round_m: float) -> np.ndarray:
    """Approximate signed distance to a bell-flared elliptic frustum with a rounded hem."""
    u = np.clip((top_z - q[..., 2]) / (top_z - hem_z), 0.0, 1.0) ** 0.85
    a = top_r[0] + (hem_r[0] - top_r[0]) * u - round_m
    b = top_r[1] + (hem_r[1] - top_r[1]) * u - round_m
    side = (np.hypot(q[..., 0] / a, q[..., 1] / b) - 1.0) * np.minimum(a, b)
    cap = np.maximum(hem_z + round_m - q[..., 2], q[..., 2] - top_z)
    outside = np.hypot(np.maximum(side, 0.0), np.maximum(cap, 0.0))
    return outside + np.minimum(np.maximum(side, cap), 0.0) - round_m


def _smooth_min(a: np.ndarray, b: np.ndarray, k: float) -> np.ndarray:
    """Polynomial smooth minimum: blends two distance fields over a band of width ``k``."""
    h = np.maximum(k - np.abs(a - b), 0.0) / k
    return np.minimum(a, b) - h * h * k * 0.25


@dataclass(frozen=True)
class Primitive:
    """One part of the implicit body: ``sdf`` maps points (..., 3) to signed distances (...)."""

    name: str
    sdf: Callable[[np.ndarray], np.ndarray]
    blend_m: float
    """Smooth-union band with the parts before it."""
    lo: np.ndarray
    """(3,) corner of a box outside which the part is farther than its blend band + 3 cm."""
    hi: np.ndarray


def _prim(name: str, sdf: Callable[[np.ndarray], np.ndarray], blend_m: float, lo, hi) -> Primitive:
    margin = blend_m + 0.03
    return Primitive(name, sdf, blend_m, np.asarray(lo, dtype=np.float64) - margin,
                     np.asarray(hi, dtype=np.float64) + margin)


def _ellipsoid(name: str, c, r, blend_m: float) -> Primitive:
    c, r = np.asarray(c, dtype=np.float64), np.asarray(r, dtype=np.float64)
    return _prim(name, lambda q: _sd_ellipsoid(q, c, r), blend_m, c - r, c + r)


def _cone(name: str, a, b, ra: float, rb: float, blend_m: float) -> Primitive:
    a, b = np.asarray(a, dtype=np.float64), np.asarray(b, dtype=np.float64)
    rmax = max(ra, rb)
    return _prim(name, lambda q: _sd_round_cone(q, a, b, ra, rb), blend_m,
                 np.minimum(a, b) - rmax, np.maximum(a, b) + rmax)


@dataclass(frozen=True)
class SkirtShape:
    """The skirt frustum (rest pose, metres); the skirt's axis is vertical through (0, 0)."""

    top_z: float
    hem_z: float
    top_radii_m: tuple[float, float]
    hem_radii_m: tuple[float, float]

    def radii_at(self, z: np.ndarray) -> np.ndarray:
        """(..., 2) half-width and half-depth of the frustum at heights ``z`` (...)."""
        u = np.clip((self.top_z - np.asarray(z)) / (self.top_z - self.hem_z), 0.0, 1.0) ** 0.85
        top, hem = np.array(self.top_radii_m), np.array(self.hem_radii_m)
        return top + (hem - top) * u[..., None]


def skirt_shape(p: BodyParams) -> SkirtShape:
    f = _frame(p)
    top = (0.135 * f.s * p.girth, 0.10 * f.s * p.girth)
    return SkirtShape(f.waist_z, p.skirt_hem_height_m, top,
                      (p.skirt_hem_radius_m, 0.85 * p.skirt_hem_radius_m))


def body_primitives(p: BodyParams, dress: bool) -> list[Primitive]:
    """The parts of the implicit surface, in union order."""
    f = _frame(p)
    P = joint_positions(p)
    s, g = f.s, p.girth
    gs = g * s
    sh_r, sh_l = (P[_J[n]] * (0.9, 1.0, 1.0) - (0.0, 0.0, 0.015 * s)
                  for n in ("r_shoulder", "l_shoulder"))
    prims = [
        _ellipsoid("pelvis", (0.0, 0.005 * s, f.up(0.04)),
                   (1.85 * p.hip_half_width_m * g, 0.11 * gs, 0.12 * s), 0.03 * s),
        _ellipsoid("waist", (0.0, 0.0, f.up(0.22)), (0.13 * gs, 0.095 * gs, 0.14 * s), 0.04 * s),
        _ellipsoid("chest", (0.0, 0.0, f.up(0.385)),
                   (0.88 * p.shoulder_half_width_m * g, 0.105 * gs, 0.16 * s), 0.04 * s),
        _cone("shoulders", sh_r, sh_l, 0.052 * gs, 0.052 * gs, 0.04 * s),
        _cone("neck", (0.0, 0.012 * s, f.up(0.47)), (0.0, 0.005 * s, f.head_c[2] - 0.05 * s),
              0.058 * gs, 0.05 * gs, 0.03 * s),
        _ellipsoid("head", f.head_c, f.head_r, 0.03 * s),
        _ellipsoid("nose", f.head_c + (0.0, -f.head_r[1] + 0.004 * s, -0.02 * s),
                   (0.012 * s, 0.022 * s, 0.024 * s), 0.012 * s),
    ]
    for side in ("r", "l"):
        J = {n: P[_J[f"{side}_{n}"]] for n in ("shoulder", "elbow", "wrist", "hip", "knee",
                                               "ankle")}
        sign = -1.0 if side == "r" else 1.0
        calf = J["knee"] + 0.3 * (J["ankle"] - J["knee"]) + (0.0, 0.012 * s, 0.0)
        prims += [
            _cone(f"{side}_upper_arm", J["shoulder"], J["elbow"], 0.05 * gs, 0.04 * gs, 0.03 * s),
            _cone(f"{side}_forearm", J["elbow"], J["wrist"], 0.04 * gs, 0.029 * gs, 0.02 * s),
            _ellipsoid(f"{side}_hand", J["wrist"] + (sign * 0.09 * s, 0.0, 0.0),
                       (0.088 * s, 0.045 * s, 0.021 * s), 0.02 * s),
            _cone(f"{side}_thigh", J["hip"] + (0.0, 0.0, 0.02 * s), J["knee"], 0.083 * gs,
                  0.056 * gs, 0.03 * s),
            _cone(f"{side}_shin", J["knee"], J["ankle"], 0.054 * gs, 0.035 * gs, 0.02 * s),
            _ellipsoid(f"{side}_calf", calf, (0.056 * gs, 0.06 * gs, 0.11 * s), 0.03 * s),
            _ellipsoid(f"{side}_foot", (J["hip"][0], -0.045 * s, 0.035 * s),
                       (0.047 * s, 0.13 * s, 0.05 * s), 0.02 * s),
        ]
    if dress:
        sk = skirt_shape(p)
        hem = np.array(sk.hem_radii_m)
        prims.append(_prim("skirt", lambda q: _sd_skirt(
            q, sk.top_z, sk.hem_z, sk.top_radii_m, sk.hem_radii_m, 0.012 * s), 0.02 * s,
            (-hem[0], -hem[1], sk.hem_z), (hem[0], hem[1], sk.top_z)))
    return prims


_FAR_M = 10.0
"""Stand-in distance of a part outside its box: far beyond every blend band."""


def evaluate_sdf(prims: list[Primitive], q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Signed distance of the body (N,) and of every part (N, P) at points ``q`` (N, 3).

    The body is the smooth union of the parts, in list order, intersected with the half-space
    z >= 0. A part is evaluated only inside its box (elsewhere it reads ``_FAR_M``), which changes
    nothing within 3 cm of the surface.
    """
    q = np.asarray(q)
    parts = np.full(q.shape[:-1] + (len(prims),), _FAR_M, dtype=q.dtype)
    d = np.full(q.shape[:-1], _FAR_M, dtype=q.dtype)
    for i, pr in enumerate(prims):
        inside = np.all((q >= pr.lo) & (q <= pr.hi), axis=-1)
        parts[inside, i] = pr.sdf(q[inside])
        d[inside] = _smooth_min(d[inside], parts[inside, i], pr.blend_m)
    return np.maximum(d, -q[..., 2]), parts


def _grid_sdf(prims: list[Primitive], axes: list[np.ndarray]) -> np.ndarray:
    """:func:`evaluate_sdf` on the grid ``axes[0] x axes[1] x axes[2]``, box by box: (X, Y, Z)."""
    d = np.full([len(a) for a in axes], _FAR_M, dtype=np.float32)
    for pr in prims:
        sl = tuple(slice(np.searchsorted(a, pr.lo[k]), np.searchsorted(a, pr.hi[k], "right"))
                   for k, a in enumerate(axes))
        sub = [a[s] for a, s in zip(axes, sl)]
        if min(len(x) for x in sub) == 0:
            continue
        q = np.stack(np.meshgrid(*sub, indexing="ij"), axis=-1)
        d[sl] = _smooth_min(d[sl], pr.sdf(q).astype(np.float32), pr.blend_m)
    return np.maximum(d, -axes[2].astype(np.float32)[None, None, :])


# ----------------------------------------------------------------------------------------------
# meshing
_MC_OVERSAMPLE = 1.6
"""Marching cubes makes this many times the target vertices; quadric decimation removes the rest
(mostly marching-cubes slivers), so the final density stays close to uniform."""


def _grid_bounds(p: BodyParams) -> tuple[np.ndarray, np.ndarray]:
    P = joint_positions(p)
    span_x = abs(P[_J["l_hand"], 0]) + 0.05 * p.height_m
    lo = np.array([-span_x, -0.5 * p.height_m / 1.75, -0.03])
    hi = np.array([span_x, 0.5 * p.height_m / 1.75, p.height_m + 0.05])
    return lo, hi


def _marching_cubes(prims: list[Primitive], lo: np.ndarray, hi: np.ndarray,
                    voxel_m: float) -> tuple[np.ndarray, np.ndarray]:
    # shift the grid by half a voxel so that the floor plane z = 0 falls between samples
    n = np.ceil((hi - lo) / voxel_m).astype(int) + 1
    axes = [lo[i] + voxel_m * (np.arange(n[i]) + 0.5) for i in range(3)]
    d = _grid_sdf(prims, axes)
    verts, faces, _, _ = marching_cubes(d, 0.0, spacing=(voxel_m,) * 3, allow_degenerate=False)
    return verts + np.array([a[0] for a in axes]), faces


def _largest_component(v: np.ndarray, f: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    mesh = trimesh.Trimesh(v, f, process=True, validate=False)
    parts = mesh.split(only_watertight=False)
    if len(parts) > 1:
        mesh = max(parts, key=lambda m: len(m.faces))
    return np.asarray(mesh.vertices), np.asarray(mesh.faces)


def _vertex_normals(v: np.ndarray, f: np.ndarray) -> np.ndarray:
    fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # area-weighted
    n = np.zeros_like(v)
    for k in range(3):
        np.add.at(n, f[:, k], fn)
    return n / np.maximum(np.linalg.norm(n, axis=1, keepdims=True), 1e-12)


def _project(prims: list[Primitive], v: np.ndarray, steps: int = 2) -> np.ndarray:
    """Newton steps along the finite-difference gradient onto the zero level set."""
    eps = 1e-4
    for _ in range(steps):
        d, _ = evaluate_sdf(prims, v)
        grad = np.stack([(evaluate_sdf(prims, v + eps * e)[0] - d) / eps for e in np.eye(3)],
                        axis=-1)
        g2 = np.maximum((grad * grad).sum(axis=1, keepdims=True), 1e-6)
        v = v - np.clip(d, -0.01, 0.01)[:, None] * grad / g2
    return v


def _relax(prims: list[Primitive], v: np.ndarray, f: np.ndarray, iterations: int) -> np.ndarray:
    """Tangential Laplacian smoothing + projection: evens out triangle sizes, keeps the shape."""
    n = len(v)
    e = np.concatenate([f[:, [0, 1]], f[:, [1, 2]], f[:, [2, 0]]])
    A = sp.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n, n)).tocsr()
    A = ((A + A.T) > 0).astype(np.float64)
    A = sp.diags(1.0 / np.asarray(A.sum(axis=1)).ravel()) @ A
    for _ in range(iterations):
        nrm = _vertex_normals(v, f)
        step = A @ v - v
        step -= (step * nrm).sum(axis=1, keepdims=True) * nrm
        v = _project(prims, v + 0.5 * step, steps=1)
    return _project(prims, v, steps=2)


def build_body_mesh(p: BodyParams, dress: bool, n_vertices: int,
                    relax_iterations: int = 6) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Closed, watertight, single-component mesh of the body, about ``n_vertices`` vertices.

    Returns vertices (N, 3) float64, faces (F, 3) int64 (outward, counter-clockwise) and the
    distances of every vertex to every primitive (N, P) (for labelling and skinning).
    """
    prims = body_primitives(p, dress)
    lo, hi = _grid_bounds(p)
    # a coarse pass measures vertices per unit area; then pick the voxel for the target count
    coarse = 0.025 * p.height_m / 1.75
    vc, fc = _marching_cubes(prims, lo, hi, coarse)
    area = trimesh.Trimesh(vc, fc, process=False).area
    per_area = len(vc) / area * coarse**2  # marching-cubes vertices per voxel face of area
    voxel = float(np.sqrt(per_area * area / (_MC_OVERSAMPLE * n_vertices)))
    v, f = _marching_cubes(prims, lo, hi, voxel)
    v, f = _largest_component(v, f)
    target_faces = 2 * n_vertices - 4  # closed genus-0 surface: F = 2 V - 4
    if len(f) > target_faces:
        v, f = fast_simplification.simplify(v, f.astype(np.int32), target_count=target_faces)
        v, f = _largest_component(v, f)
    v = _relax(prims, np.asarray(v, dtype=np.float64), f, relax_iterations)
    mesh = trimesh.Trimesh(v, f, process=False)
    if not mesh.is_watertight:
        raise StudioError("body mesh is not watertight; try another seed or n_vertices")
    if mesh.volume < 0:
        f = f[:, ::-1]
    f = np.ascontiguousarray(f, dtype=np.int64)
    _, parts = evaluate_sdf(prims, v)
    return v, f, parts


# ----------------------------------------------------------------------------------------------
# clothing labels
def clothing_labels(p: BodyParams, dress: bool, vertices: np.ndarray,
                    part_sdf: np.ndarray) -> np.ndarray:
    """Label index (N,) into :data:`LABEL_NAMES` for rest-pose ``vertices`` (N, 3).

    ``part_sdf`` (N, P) are the distances to :func:`body_primitives`; each vertex belongs to the
    part it lies closest to, and a few geometric rules split parts (sleeves, hairline, shoes).
    """
    prims = body_primitives(p, dress)
    names = [pr.name for pr in prims]
    owner = np.array(names, dtype=object)[np.argmin(part_sdf, axis=1)]
    f = _frame(p)
    P = joint_positions(p)
    x, y, z = vertices[:, 0], vertices[:, 1], vertices[:, 2]
    lab = np.full(len(vertices), LABEL_NAMES.index("skin"))

    def setl(mask: np.ndarray, name: str) -> None:
        lab[mask] = LABEL_NAMES.index(name)

    lower = LABEL_NAMES.index("skirt" if dress else "pants")
    torso = np.isin(owner, ["pelvis", "waist", "chest", "shoulders"])
    lab[torso] = LABEL_NAMES.index("shirt")
    lab[torso & (z < f.waist_z)] = lower
    setl(owner == "skirt", "skirt")
    # short sleeves: the upper half of the upper arm
    sleeve_x = np.abs(P[_J["r_shoulder"], 0]) + 0.5 * (
        np.abs(P[_J["r_elbow"], 0]) - np.abs(P[_J["r_shoulder"], 0]))
    arm = np.isin(owner, ["r_upper_arm", "l_upper_arm"])
    setl(arm & (np.abs(x) < sleeve_x), "shirt")
    # head: hair on the top and back, the hairline dropping towards the nape
    c, r = f.head_c, f.head_r
    head = np.isin(owner, ["head", "nose"])
    hair = (z - c[2]) / r[2] > 0.35 - 0.9 * np.maximum(0.0, (y - c[1]) / r[1])
    setl(head & hair & (owner != "nose"), "hair")
    setl(head & ~(hair & (owner != "nose")), "face")
    legs = np.isin(owner, ["r_thigh", "l_thigh", "r_shin", "l_shin"])
    if not dress:
        setl(legs, "pants")
    ankle_z = P[_J["r_ankle"], 2]
    setl(np.isin(owner, ["r_foot", "l_foot"]) | (legs & (z < ankle_z + 0.01)), "shoes")
    return lab
