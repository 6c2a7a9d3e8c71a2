"""The synthetic clothed subject: mesh, labels, skinning, DQS, garment, texture, determinism."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import trimesh
from scipy.spatial.transform import Rotation

from rig.errors import ConfigError
from rig.sim.subject import (
    LABEL_NAMES,
    Motion,
    SimSubjectConfig,
    dqs,
    lbs,
    make_motion,
    make_subject,
    simulate_garment,
)
from rig.sim.subject.skinning import MAX_INFLUENCES, skinning_transforms

SEED = 11
N_VERTICES = 2000
TEXTURE_PX = 256
DQS_TOL_M = 1e-10
"""Two float64 implementations of the same blend and normalisation agree to rounding."""


@pytest.fixture(scope="module")
def subject():
    return make_subject(SimSubjectConfig(n_vertices=N_VERTICES, texture_size_px=TEXTURE_PX),
                        rng=np.random.default_rng(SEED))


@pytest.fixture(scope="module")
def pants_subject():
    return make_subject(SimSubjectConfig(n_vertices=N_VERTICES, texture_size_px=TEXTURE_PX,
                                         dress=False), rng=np.random.default_rng(SEED + 1))


def _label(subject, name: str) -> np.ndarray:
    return subject.labels == subject.label_names.index(name)


# ----------------------------------------------------------------------------------------------
# mesh and labels
@pytest.mark.parametrize("which", ["subject", "pants_subject"])
def test_mesh_closed_single_component(which, request):
    s = request.getfixturevalue(which)
    mesh = trimesh.Trimesh(s.vertices_rest, s.faces, process=False)
    assert mesh.is_watertight
    assert mesh.body_count == 1
    assert mesh.volume > 0.03  # outward faces; a body is 0.05-0.1 m^3, with a solid skirt more
    assert abs(len(s.vertices_rest) - N_VERTICES) <= 0.1 * N_VERTICES
    assert s.faces.dtype == np.int64 and s.faces.shape[1] == 3
    # roughly uniform triangles: marching cubes + relaxation keeps edge lengths within ~30 %
    edges = mesh.edges_unique_length
    assert edges.std() / edges.mean() < 0.45
    # T-pose on the floor, the height drawn from the configured range
    z = s.vertices_rest[:, 2]
    assert -1e-9 <= z.min() < 0.005
    assert abs(z.max() - s.params.height_m) < 0.01
    assert 1.62 <= s.params.height_m <= 1.88
    span = np.ptp(s.vertices_rest[:, 0])
    assert 0.9 * s.params.height_m < span < 1.15 * s.params.height_m  # arm span ~ height


def test_labels_and_rigidity(subject, pants_subject):
    rigidity = dict(zip(LABEL_NAMES, subject.label_rigidity, strict=True))
    # docs/implementation-notes.md Sec. 2: loose cloth 10, pants 15, skin/face/shoes 200
    assert rigidity["skirt"] == 10 and rigidity["shirt"] == 10 and rigidity["pants"] == 15
    assert rigidity["skin"] == rigidity["face"] == rigidity["shoes"] == 200
    np.testing.assert_array_equal(subject.vertex_rigidity, subject.label_rigidity[subject.labels])
    for name in ("skin", "face", "hair", "shirt", "skirt", "shoes"):
        assert _label(subject, name).sum() > 10, name
    assert _label(subject, "pants").sum() == 0
    assert _label(pants_subject, "skirt").sum() == 0 and _label(pants_subject, "pants").sum() > 100
    v, p = subject.vertices_rest, subject.params
    face = v[_label(subject, "face")]
    assert face[:, 2].min() > 0.8 * p.height_m and np.median(face[:, 1]) < 0.0  # front of head
    assert v[_label(subject, "hair"), 2].min() > 0.8 * p.height_m
    assert v[_label(subject, "shoes"), 2].max() < 0.15
    skirt = v[_label(subject, "skirt")]
    assert skirt[:, 2].min() > p.skirt_hem_height_m - 0.02
    assert skirt[:, 2].max() < subject.garment.top_z + 0.02


# ----------------------------------------------------------------------------------------------
# skinning weights
def test_skin_weights(subject):
    W = subject.skin_weights
    assert W.shape == (subject.n_vertices, 23)
    assert np.all(W >= 0)
    np.testing.assert_allclose(W.sum(axis=1), 1.0, atol=1e-12)
    assert (W > 0).sum(axis=1).max() <= MAX_INFLUENCES
    # smooth: across an edge the weights change by less than one-hot weights do (L1 = 2), and
    # by less than 35 per metre (a 0 -> 1 blend over at least 6 cm) on 99 % of the edges
    e = np.concatenate([subject.faces[:, [0, 1]], subject.faces[:, [1, 2]]])
    diff = np.abs(W[e[:, 0]] - W[e[:, 1]]).sum(axis=1)
    length = np.linalg.norm(subject.vertices_rest[e[:, 0]] - subject.vertices_rest[e[:, 1]], axis=1)
    assert diff.max() < 1.5
    assert np.percentile(diff / length, 99) < 35.0
    sk = subject.skeleton
    # hands follow the wrists/hands, the skirt only the pelvis, lower spine and hips
    # (5 cm past the wrist joint: the blend with the forearm is over)
    hand = (subject.vertices_rest[:, 0]
            < sk.rest_joint_positions()[sk.joint_index("r_wrist"), 0] - 0.05)
    assert np.all(W[hand][:, [sk.joint_index("r_wrist"), sk.joint_index("r_hand")]].sum(1) > 0.8)
    skirt_joints = [sk.joint_index(n) for n in ("pelvis", "spine_lower", "r_hip", "l_hip")]
    inner = subject.garment.mask > 0.99
    assert np.all(W[inner][:, skirt_joints].sum(axis=1) > 0.99)


def test_rest_pose_is_identity(subject):
    sk = subject.skeleton
    S = subject.skinning_transforms(np.zeros(27), np.zeros(3), sk.rest_root_translation_m)
    np.testing.assert_allclose(S, np.broadcast_to(np.eye(4), S.shape), atol=1e-12)
    V = subject.pose_vertices(np.zeros(27), np.zeros(3), sk.rest_root_translation_m)
    np.testing.assert_allclose(V, subject.vertices_rest, atol=1e-12)


# ----------------------------------------------------------------------------------------------
# dual-quaternion skinning
def _quat_wxyz(R: np.ndarray) -> np.ndarray:
    x, y, z, w = Rotation.from_matrix(R).as_quat()
    return np.array([w, x, y, z])


def _qmul(a, b):
    aw, av, bw, bv = a[0], a[1:], b[0], b[1:]
    return np.concatenate([[aw * bw - av @ bv], aw * bv + bw * av + np.cross(av, bv)])


def _dqs_loop(vertices, weights, transforms):
    """Per-vertex DQS (Kavan 2008) with scipy quaternions: the reference implementation."""
    out = np.empty_like(vertices)
    for i, p in enumerate(vertices):
        ref = _quat_wxyz(transforms[np.argmax(weights[i]), :3, :3])
        real, dual = np.zeros(4), np.zeros(4)
        for j in np.flatnonzero(weights[i]):
            q = _quat_wxyz(transforms[j, :3, :3])
            qd = 0.5 * _qmul(np.concatenate([[0.0], transforms[j, :3, 3]]), q)
            if q @ ref < 0:
                q, qd = -q, -qd
            real += weights[i, j] * q
            dual += weights[i, j] * qd
        n = np.linalg.norm(real)
        real, dual = real / n, dual / n
        R = Rotation.from_quat([real[1], real[2], real[3], real[0]]).as_matrix()
        t = 2.0 * _qmul(dual, real * (1, -1, -1, -1))[1:]
        out[i] = R @ p + t
    return out


def _random_transforms(rng, n, max_angle=np.pi):
    T = np.tile(np.eye(4), (n, 1, 1))
    T[:, :3, :3] = Rotation.from_rotvec(
        rng.normal(size=(n, 3)) * rng.uniform(0, max_angle, (n, 1))).as_matrix()
    T[:, :3, 3] = rng.normal(0.0, 0.5, (n, 3))
    return T


def test_dqs_matches_loop(subject):
    rng = np.random.default_rng(5)
    sk = subject.skeleton
    lo, hi = sk.limits_rad.T
    theta = rng.uniform(lo, hi)
    S = subject.skinning_transforms(theta, rng.uniform(-1, 1, 3), rng.uniform(-1, 1, 3))
    sel = rng.choice(subject.n_vertices, 150, replace=False)
    fast = dqs(subject.vertices_rest, subject.skin_weights, S)[sel]
    ref = _dqs_loop(subject.vertices_rest[sel], subject.skin_weights[sel], S)
    np.testing.assert_allclose(fast, ref, atol=DQS_TOL_M, rtol=0)
    # arbitrary rigid transforms (large rotations, flips needed) and dense random weights
    V = rng.normal(size=(40, 3))
    W = rng.dirichlet(np.ones(6), 40)
    T = _random_transforms(rng, 6)
    np.testing.assert_allclose(dqs(V, W, T), _dqs_loop(V, W, T), atol=DQS_TOL_M, rtol=0)
    # batch dimensions
    Tb = np.stack([T, _random_transforms(rng, 6)])
    out = dqs(V, W, Tb)
    assert out.shape == (2, 40, 3)
    np.testing.assert_allclose(out[1], _dqs_loop(V, W, Tb[1]), atol=DQS_TOL_M, rtol=0)


def test_dqs_equals_lbs_where_they_must(subject):
    rng = np.random.default_rng(6)
    V, W = subject.vertices_rest, subject.skin_weights
    # pure translations: both blend translations linearly
    T = np.tile(np.eye(4), (23, 1, 1))
    T[:, :3, 3] = rng.normal(0.0, 0.3, (23, 3))
    np.testing.assert_allclose(dqs(V, W, T), lbs(V, W, T), atol=1e-12)
    # one rigid motion for every joint: both reproduce it exactly
    T = np.broadcast_to(_random_transforms(rng, 1)[0], (23, 4, 4))
    rigid = V @ T[0, :3, :3].T + T[0, :3, 3]
    np.testing.assert_allclose(dqs(V, W, T), rigid, atol=1e-12)
    np.testing.assert_allclose(lbs(V, W, T), rigid, atol=1e-12)
    # a single joint rotated: vertices weighted to that joint alone move rigidly in both
    j = int(np.argmax((W == 1.0).sum(axis=0)))
    T = np.tile(np.eye(4), (23, 1, 1))
    T[j] = _random_transforms(rng, 1)[0]
    only = W[:, j] == 1.0
    assert only.sum() > 10
    np.testing.assert_allclose(dqs(V, W, T)[only], lbs(V, W, T)[only], atol=1e-12)
    np.testing.assert_allclose(dqs(V, W, T)[only], V[only] @ T[j, :3, :3].T + T[j, :3, 3],
                               atol=1e-12)


def test_dqs_handles_antipodal_quaternions():
    """+170 and -170 degrees about z, blended half-half, is a half turn (the short way), not the
    identity that blending the raw quaternions would give; LBS shrinks the point instead."""
    T = np.tile(np.eye(4), (2, 1, 1))
    T[0, :3, :3] = Rotation.from_euler("z", 170, degrees=True).as_matrix()
    T[1, :3, :3] = Rotation.from_euler("z", -170, degrees=True).as_matrix()
    p = np.array([[1.0, 0.0, 0.5]])
    w = np.array([[0.5, 0.5]])
    np.testing.assert_allclose(dqs(p, w, T), [[-1.0, 0.0, 0.5]], atol=1e-12)
    assert abs(np.linalg.norm(lbs(p, w, T)[0, :2]) - np.cos(np.radians(10))) < 1e-12


# ----------------------------------------------------------------------------------------------
# pose sequences and the garment
def _static_motion(theta, n=60, fps=50.0) -> Motion:
    rest = np.array([0.0, 0.0, 0.95])
    return Motion("static", fps, np.tile(theta, (n, 1)), np.zeros((n, 3)), np.tile(rest, (n, 1)))


def test_pose_sequence(subject):
    m = make_motion("walk", subject.skeleton, n_frames=30)
    seq = subject.pose_sequence(m)
    assert seq.vertices_world.shape == (30, subject.n_vertices, 3)
    assert seq.joints_world.shape == (30, 23, 3) and seq.landmarks_world.shape == (30, 21, 3)
    sk = subject.skeleton
    np.testing.assert_allclose(seq.landmarks_world,
                               sk.landmarks(m.theta, m.root_rotation, m.root_translation),
                               atol=1e-12)
    skinned = subject.pose_vertices(m.theta, m.root_rotation, m.root_translation)
    np.testing.assert_allclose(seq.vertices_world - seq.garment_offsets_m, skinned, atol=1e-12)
    # soles on the floor: the motion grounds the sole points, the mesh's feet follow within
    # the rounding of the sole (a few mm)
    assert np.abs(seq.vertices_world[..., 2].min(axis=1)).max() < 0.015
    # the mesh follows the skeleton: the nose vertex stays near the nose landmark
    nose = np.argmin(np.linalg.norm(subject.vertices_rest - sk.rest_landmarks()[0], axis=1))
    assert np.linalg.norm(seq.vertices_world[:, nose] - seq.landmarks_world[:, 0], axis=1).max() \
        < 0.03


def test_garment_zero_at_rest(subject):
    sk = subject.skeleton
    assert np.all(simulate_garment(subject, make_motion("tpose", sk)) == 0.0)
    # any pose held still: no secondary motion either
    rng = np.random.default_rng(8)
    held = _static_motion(rng.uniform(*sk.limits_rad.T))
    assert np.abs(simulate_garment(subject, held)).max() < 1e-12


def test_garment_moves_bounded_and_smooth(subject):
    g = subject.garment
    r_max = np.linalg.norm(subject.vertices_rest[g.mask > 0, :2], axis=1).max()
    bound = g.max_lag_m + (g.max_twist_rad + 1.5 * g.max_flare) * r_max  # all saturations
    for name in ("turn", "walk", "dance"):
        off = simulate_garment(subject, make_motion(name, subject.skeleton))
        size = np.linalg.norm(off, axis=-1)
        assert 0.02 < size.max() <= bound, name
        assert np.all(size[:, g.mask == 0] == 0.0)  # legs, torso and arms untouched
        # smooth: a hem point moves less than 2 m/s (4 cm per frame at 50 fps), and its
        # velocity changes by less than 1.5 m/s per frame
        assert np.linalg.norm(np.diff(off, axis=0), axis=-1).max() < 0.04, name
        assert np.linalg.norm(np.diff(off, 2, axis=0), axis=-1).max() < 0.03, name
    # a violent spin (20 rad/s) and shaking still stays within the saturation bound
    n = 100
    t = np.arange(n) / 50.0
    rot = np.zeros((n, 3))
    rot[:, 2] = 20.0 * t
    trans = np.tile([0.0, 0.0, 0.95], (n, 1))
    trans[:, 0] = 0.3 * np.sin(2 * np.pi * 4.0 * t)
    off = simulate_garment(subject, Motion("spin", 50.0, np.zeros((n, 27)), rot, trans))
    assert np.all(np.isfinite(off)) and np.linalg.norm(off, axis=-1).max() <= bound


def test_garment_deterministic(subject):
    m = make_motion("dance", subject.skeleton, n_frames=80)
    np.testing.assert_array_equal(simulate_garment(subject, m), simulate_garment(subject, m))


def test_garment_depends_on_history(subject):
    """Skinning is a function of the current pose; the skirt is not: the rest pose held still
    and the rest pose passed through in a turn give two different shapes."""
    n, fps = 101, 50.0
    t = np.arange(n) / fps
    rot = np.zeros((n, 3))
    rot[:, 2] = np.where(t > 1.0, np.sin(np.pi * (t - 1.0)), 0.0)  # still for 1 s, then sway
    trans = np.tile(subject.skeleton.rest_root_translation_m, (n, 1))
    seq = subject.pose_sequence(Motion("sway", fps, np.zeros((n, 27)), rot, trans))
    a, b = 40, 100  # heading 0 at both; at rest at 40, turning at pi rad/s at 100
    skinned = seq.vertices_world - seq.garment_offsets_m
    np.testing.assert_allclose(skinned[a], skinned[b], atol=1e-9)
    hem = subject.garment.height_fraction(subject.vertices_rest[:, 2]) > 0.9
    gap = np.linalg.norm(seq.vertices_world[a, hem] - seq.vertices_world[b, hem], axis=1)
    assert gap.max() > 0.02


def test_garment_not_explained_by_any_skinning(subject):
    """Fit the best per-vertex linear blend of the skeleton's own joint motions (any weights,
    all frames): skinned hem vertices fit to millimetres, the simulated skirt does not."""
    sk = subject.skeleton
    m = make_motion("turn", sk)
    seq = subject.pose_sequence(m)
    S = skinning_transforms(sk, seq.joint_transforms)[:, :, :3, :]  # (F, J, 3, 4)
    v = subject.vertices_rest
    r = np.linalg.norm(v[:, :2], axis=1)
    low = _label(subject, "skirt") & (subject.garment.height_fraction(v[:, 2]) > 0.9)
    hem = np.flatnonzero(low & (r > 0.85 * r[low].max()))  # the outer wall, not the inner cap
    res_skin, res_cloth = [], []
    for i in hem[:: max(1, len(hem) // 30)]:
        A = np.einsum("fjab,b->faj", S, np.append(subject.vertices_rest[i], 1.0)).reshape(-1, 23)
        for y, res in ((seq.vertices_world[:, i] - seq.garment_offsets_m[:, i], res_skin),
                       (seq.vertices_world[:, i], res_cloth)):
            w, *_ = np.linalg.lstsq(A, y.reshape(-1), rcond=None)
            res.append(np.sqrt(np.mean((A @ w - y.reshape(-1)) ** 2) * 3))
    assert max(res_skin) < 0.005  # DQS vs the best linear blend: millimetres
    assert min(res_cloth) > 0.01 and np.median(res_cloth) > 0.015


def test_skirt_stays_off_the_legs_while_walking(subject):
    """The outer skirt wall near the hem keeps clear of the leg bones (minus the leg radius) in
    all but a small fraction of vertex-frames."""
    sk = subject.skeleton
    seq = subject.pose_sequence(make_motion("walk", sk, n_frames=200))
    g = subject.garment
    v = subject.vertices_rest
    r = np.linalg.norm(v[:, :2], axis=1)
    wall = (_label(subject, "skirt") & (g.height_fraction(v[:, 2]) > 0.6)
            & (r > 0.9 * r[_label(subject, "skirt")].max() * 0.8))
    V, J = seq.vertices_world[:, wall], seq.joints_world
    clearance = np.full(V.shape[:2], np.inf)
    for side in "rl":
        hip, knee, ankle = (sk.joint_index(f"{side}_{n}") for n in ("hip", "knee", "ankle"))
        for a, b, radius in ((hip, knee, 0.085), (knee, ankle, 0.06)):
            A, B = J[:, a, None], J[:, b, None]
            u = np.clip(((V - A) * (B - A)).sum(-1) / ((B - A) ** 2).sum(-1), 0, 1)[..., None]
            d = np.linalg.norm(V - (A + u * (B - A)), axis=-1) - radius * subject.params.girth
            clearance = np.minimum(clearance, d)
    assert (clearance < 0).mean() < 0.02


def test_no_garment_without_dress(pants_subject):
    assert pants_subject.garment is None
    m = make_motion("turn", pants_subject.skeleton, n_frames=40)
    assert np.all(pants_subject.pose_sequence(m).garment_offsets_m == 0.0)


# ----------------------------------------------------------------------------------------------
# texture
def test_uv_atlas(subject):
    assert subject.uv.shape[1] == 2 and np.all((subject.uv >= 0) & (subject.uv <= 1))
    assert subject.faces_uv.shape == subject.faces.shape
    np.testing.assert_array_equal(subject.uv_vertex[subject.faces_uv], subject.faces)


def test_texture_has_detail_and_no_green(subject):
    tex = subject.texture
    assert tex.shape == (TEXTURE_PX, TEXTURE_PX, 3) and tex.dtype == np.uint8
    rgb = tex.astype(int)
    assert np.all(rgb[..., 1] <= np.maximum(rgb[..., 0], rgb[..., 2]))  # never green-dominant
    vc = subject.vertex_colors.astype(int)
    assert vc.shape == (subject.n_vertices, 3)
    assert np.all(vc[:, 1] <= np.maximum(vc[:, 0], vc[:, 2]))
    # enough corners and blobs for SIFT (a flat-coloured atlas gives a handful at chart edges)
    kp = cv2.SIFT_create().detect(cv2.cvtColor(tex, cv2.COLOR_RGB2GRAY), None)
    assert len(kp) > 150
    # garments have distinct colours
    mean = {n: vc[_label(subject, n)].mean(axis=0) for n in ("skin", "shirt", "skirt")}
    assert np.linalg.norm(mean["skin"] - mean["shirt"]) > 15
    assert np.linalg.norm(mean["shirt"] - mean["skirt"]) > 15


# ----------------------------------------------------------------------------------------------
# determinism and configuration
def test_same_seed_same_bytes_other_seed_other_body(subject):
    cfg = SimSubjectConfig(n_vertices=N_VERTICES, texture_size_px=TEXTURE_PX)
    again = make_subject(cfg, rng=np.random.default_rng(SEED))
    for field in ("vertices_rest", "faces", "uv", "faces_uv", "texture", "vertex_colors",
                  "labels", "skin_weights"):
        assert getattr(again, field).tobytes() == getattr(subject, field).tobytes(), field
    assert again.skeleton.to_dict() == subject.skeleton.to_dict()
    other = make_subject(cfg, rng=np.random.default_rng(SEED + 100))
    assert other.params != subject.params
    assert not np.array_equal(other.skeleton.rest_joint_positions(),
                              subject.skeleton.rest_joint_positions())


def test_config_errors():
    rng = np.random.default_rng(0)
    with pytest.raises(ConfigError):
        make_subject(SimSubjectConfig(n_vertices=10), rng=rng)
    with pytest.raises(ConfigError):
        make_subject(SimSubjectConfig(height_range_m=(1.9, 1.6)), rng=rng)
