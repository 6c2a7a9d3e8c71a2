"""Skeletool .character/.skeleton/.skin/.motion: exact round trips, and the files' forward
kinematics (an independent chain-of-joints evaluation) against the studio skeleton's."""

from __future__ import annotations

import numpy as np
import pytest

from capture.template import skeletool_io as io
from rig.errors import FileFormatError
from rig.skeleton import STUDIO_JOINTS, make_studio_skeleton

RESIDUAL_M = 1e-12
"""Millimetre conversion and repr-printed floats: a few ulp of metres."""


@pytest.fixture(scope="module")
def skeleton():
    from rig.sim.subject.body import joint_positions, landmark_positions, reference_body_params

    p = reference_body_params(1.75)
    return make_studio_skeleton(joint_positions(p), landmark_positions(p))


def _skeletool_fk(sk: io.SkeletoolSkeleton, params: np.ndarray) -> np.ndarray:
    """World transforms of the file's joints: T_j = T_parent Translate(offset) Joint(param)."""
    value = np.zeros(len(sk.joints))
    for d, j in enumerate(sk.dof_joint):
        value[j] += params[d]
    T = []
    for j, joint in enumerate(sk.joints):
        local = np.eye(4)
        local[:3, 3] = joint.offset / sk.units_per_m
        move = np.eye(4)
        if joint.kind == "prismatic":
            move[:3, 3] = joint.axis * value[j] / sk.units_per_m
        else:
            a, th = joint.axis, value[j]
            K = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
            move[:3, :3] = np.eye(3) + np.sin(th) * K + (1 - np.cos(th)) * K @ K
        T.append((T[joint.parent] if joint.parent >= 0 else np.eye(4)) @ local @ move)
    return np.stack(T)


def test_character_round_trip(skeleton, tmp_path):
    rng = np.random.default_rng(0)
    v = rng.normal(size=(50, 3))
    f = rng.integers(0, 50, size=(80, 3))
    W = rng.random((50, skeleton.n_joints)) * (rng.random((50, skeleton.n_joints)) < 0.15)
    W[:, 0] += 0.01
    W /= W.sum(axis=1, keepdims=True)
    path = io.write_character(tmp_path, "actor", skeleton, v, f, W)
    sk, v2, f2, W2 = io.read_character(path)
    assert sk.skeleton.joint_names == skeleton.joint_names
    assert sk.skeleton.dof_names == skeleton.dof_names
    assert np.abs(sk.skeleton.offsets_m - skeleton.offsets_m).max() < RESIDUAL_M
    assert np.abs(sk.skeleton.dof_axes - skeleton.dof_axes).max() == 0.0
    assert np.abs(sk.skeleton.limits_rad - skeleton.limits_rad).max() == 0.0
    assert sk.skeleton.landmark_names == skeleton.landmark_names
    assert np.abs(v2 - v).max() < RESIDUAL_M
    assert np.array_equal(f2, f)
    assert np.abs(W2 - W).max() < 1e-15


def test_motion_round_trip_and_forward_kinematics(skeleton, tmp_path):
    rng = np.random.default_rng(1)
    theta = rng.uniform(-0.6, 0.6, (4, skeleton.n_dofs))
    alpha = rng.uniform(-1, 1, (4, 3))
    t = rng.uniform(-1, 1, (4, 3))
    io.write_skeleton(tmp_path / "a.skeleton", skeleton)
    io.write_motion(tmp_path / "a.motion", skeleton, theta, alpha, t, frames=np.arange(10, 14))
    sk = io.read_skeleton(tmp_path / "a.skeleton")
    frames, theta2, alpha2, t2 = io.read_motion(tmp_path / "a.motion", sk)
    assert frames.tolist() == [10, 11, 12, 13]
    assert np.abs(theta2 - theta).max() == 0.0 and np.abs(alpha2 - alpha).max() == 0.0
    assert np.abs(t2 - t).max() < RESIDUAL_M
    # the file's own joint chain agrees with the studio forward kinematics
    T_studio = skeleton.forward_kinematics(theta, alpha, t)
    last = {}
    for j, g in enumerate(sk.group):
        last[g] = j  # the last Skeletool joint of each studio joint
    for f in range(len(theta)):
        params = np.zeros(len(sk.dof_names))
        params[sk.root_dofs[:3]] = (t[f] - skeleton.rest_root_translation_m) * sk.units_per_m
        params[sk.root_dofs[3:]] = alpha[f]
        params[sk.theta_dofs] = theta[f]
        T_file = _skeletool_fk(sk, params)
        for g in range(len(STUDIO_JOINTS)):
            np.testing.assert_allclose(T_file[last[g]], T_studio[f, g], atol=1e-9)


def test_character_mesh_errors_name_the_obj_and_line(skeleton, tmp_path):
    """The mesh goes through rig.formats.obj: a polygon is refused (not cut to its first
    triangle), naming the OBJ file and the line."""
    v = np.eye(3)
    W = np.zeros((4, skeleton.n_joints))
    W[:, 0] = 1.0
    path = io.write_character(tmp_path, "actor", skeleton, np.vstack([v, [1, 1, 0]]),
                              np.array([[0, 1, 2]]), W)
    obj = tmp_path / "actor.obj"
    obj.write_text(obj.read_text() + "f 1 2 3 4\n")
    with pytest.raises(FileFormatError, match="line 6: only triangles") as err:
        io.read_character(path)
    assert err.value.path == obj and err.value.field == "f"


def test_bad_files(tmp_path):
    p = tmp_path / "x.skeleton"
    p.write_text("Skeleton v0.3\n")
    with pytest.raises(FileFormatError, match="Skeletool Skeleton Definition V1.0"):
        io.read_skeleton(p)
    p.write_text(io.SKELETON_HEADER + "\njoints: 1\n  root revolute none 0 0 0 1 0 0 1.0\n"
                 "markers: 0\nscaling joints: 0\ndofs: 0\n")
    with pytest.raises(FileFormatError, match="root must be the chain"):
        io.read_skeleton(p)


@pytest.mark.parametrize("token, message", [("abc", "expected numbers"),
                                            ("nan", "contains NaN or infinity")])
def test_a_joint_line_that_is_not_finite_numbers_is_refused(tmp_path, skeleton, token, message):
    """One number reader for the text formats (rig.formats.fields.parse_numbers): a joint's
    offset that is not a finite number names the file, its line and the section."""
    path = tmp_path / "s.skeleton"
    io.write_skeleton(path, skeleton)
    lines = path.read_text().splitlines()
    k = lines.index(next(ln for ln in lines if ln.startswith("joints:"))) + 2  # the 2nd joint
    tok = lines[k].split()
    tok[3] = token
    lines[k] = " ".join(tok)
    path.write_text("\n".join(lines) + "\n")
    with pytest.raises(FileFormatError, match=f"line {k + 1}: {message}") as info:
        io.read_skeleton(path)
    assert info.value.path == path and info.value.field == "joints"
