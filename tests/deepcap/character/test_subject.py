"""deepcap's own subject reader against the suite's reference reader (rig.formats.subject)."""

from __future__ import annotations

import shutil

import numpy as np
import pytest
import torch
import yaml

from deepcap.character import Character, SkeletonTensors, load_character
from rig.errors import FileFormatError, ShapeError
from rig.formats.subject import read_subject, write_npz

RENORM_TOL = 1e-5
"""Stored weight rows sum to 1 within 1e-5 (float32 storage); deepcap renormalises them."""


@pytest.fixture(scope="module")
def reference(subject_fixture):
    return read_subject(subject_fixture.folder, skeleton_as="object")


def test_arrays_match_the_reference_reader(character64, reference):
    c, s, g = character64, reference, reference.graph
    np.testing.assert_array_equal(c.vertices.numpy(), s.vertices)
    np.testing.assert_array_equal(c.faces.numpy(), s.faces)
    np.testing.assert_array_equal(c.nodes.numpy(), g.nodes)
    np.testing.assert_array_equal(c.edges.numpy(), g.edges)
    np.testing.assert_array_equal(c.vertex_node_indices.numpy(), g.vertex_node_indices)
    np.testing.assert_array_equal(c.landmark_node.numpy(), s.landmark_node)
    np.testing.assert_allclose(c.vertex_node_weights.numpy(), g.vertex_node_weights,
                               atol=RENORM_TOL)
    np.testing.assert_allclose(c.vertex_skin_weights.numpy(), s.skin_weights, atol=RENORM_TOL)
    np.testing.assert_allclose(c.node_skin_weights.numpy(), s.node_skin_weights, atol=RENORM_TOL)
    np.testing.assert_allclose(c.vertex_node_weights.sum(1).numpy(), 1.0, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(c.edge_weights.numpy(), s.edge_weights)
    np.testing.assert_array_equal(c.node_rigidity.numpy(), s.node_rigidity)
    np.testing.assert_array_equal(c.vertex_rigidity.numpy(), s.vertex_rigidity)


def test_skeleton_arrays_match_rig_skeleton(character64, reference):
    sk, ref = character64.skeleton, reference.skeleton
    assert list(sk.joint_names) == ref.joint_names
    assert list(sk.dof_names) == ref.dof_names
    assert list(sk.landmark_names) == ref.landmark_names
    np.testing.assert_array_equal(sk.parents.numpy(), ref.parents)
    np.testing.assert_array_equal(sk.offsets.numpy(), ref.offsets_m)
    np.testing.assert_array_equal(sk.dof_joints.numpy(), ref.dof_joints)
    np.testing.assert_array_equal(sk.dof_axes.numpy(), ref.dof_axes)
    np.testing.assert_array_equal(sk.limits.numpy(), ref.limits_rad)
    np.testing.assert_allclose(sk.rest_landmarks().numpy(), ref.rest_landmarks(), atol=1e-15)
    np.testing.assert_allclose(sk.rest_joint_positions().numpy(), ref.rest_joint_positions(),
                               atol=1e-15)


def test_to_changes_float_dtype_and_keeps_indices(character64, device):
    c = character64.to(device=device, dtype=torch.float32)
    assert c.vertices.dtype == torch.float32 and c.vertices.device.type == device.type
    assert c.skeleton.offsets.dtype == torch.float32
    assert c.faces.dtype == torch.long and c.skeleton.parents.dtype == torch.long
    assert c.vertex_node_indices.device.type == device.type
    assert character64.vertices.dtype == torch.float64  # a copy, not in place


def test_float32_load(subject_fixture):
    c = load_character(subject_fixture.folder)
    assert c.dtype == torch.float32 and c.name == "S-deepcap-test"
    assert c.extra["source"] == "simulated"


def _copy(subject_fixture, tmp_path):
    return shutil.copytree(subject_fixture.folder, tmp_path / "S")


def test_missing_header(tmp_path):
    with pytest.raises(FileFormatError, match="subject.yaml"):
        load_character(tmp_path)


def _header_error(subject_fixture, tmp_path, edit) -> FileFormatError:
    """What :func:`load_character` raises on a copy of the subject whose ``subject.yaml`` went
    through ``edit(head)``."""
    folder = _copy(subject_fixture, tmp_path)
    head = yaml.safe_load((folder / "subject.yaml").read_text())
    edit(head)
    (folder / "subject.yaml").write_text(yaml.safe_dump(head))
    with pytest.raises(FileFormatError) as err:
        load_character(folder)
    return err.value


def test_wrong_format_tag(subject_fixture, tmp_path):
    err = _header_error(subject_fixture, tmp_path, lambda h: h.update(format="studio-subject/2"))
    assert err.field == "format"


def test_counts_must_match(subject_fixture, tmp_path):
    err = _header_error(subject_fixture, tmp_path,
                        lambda h: h["counts"].update(nodes=h["counts"]["nodes"] + 1))
    assert err.field == "counts.nodes"


def test_path_escape_is_refused(subject_fixture, tmp_path):
    err = _header_error(subject_fixture, tmp_path,
                        lambda h: h["files"].update(graph="../graph.npz"))
    assert err.field == "files.graph"


@pytest.mark.parametrize("name, value", [
    ("vertex_node_weights", lambda a: a[:, :-1]),
    ("landmark_node", lambda a: a + 10_000),
    ("nodes", lambda a: a.astype(np.int64)),
])
def test_bad_graph_array_names_the_field(subject_fixture, tmp_path, name, value):
    folder = _copy(subject_fixture, tmp_path)
    with np.load(folder / "graph.npz") as data:
        arrays = {k: data[k] for k in data.files}
    arrays[name] = value(arrays[name])
    write_npz(folder / "graph.npz", arrays)
    with pytest.raises(FileFormatError) as err:
        load_character(folder)
    assert err.value.field == name and "graph.npz" in str(err.value)


def test_missing_array(subject_fixture, tmp_path):
    folder = _copy(subject_fixture, tmp_path)
    with np.load(folder / "skinning.npz") as data:
        arrays = {"vertex_weights": data["vertex_weights"]}
    write_npz(folder / "skinning.npz", arrays)
    with pytest.raises(FileFormatError) as err:
        load_character(folder)
    assert err.value.field == "node_weights"


def test_weights_must_be_normalised(subject_fixture, tmp_path):
    folder = _copy(subject_fixture, tmp_path)
    with np.load(folder / "skinning.npz") as data:
        arrays = {k: data[k] for k in data.files}
    arrays["vertex_weights"] = arrays["vertex_weights"] * np.float32(1.01)
    write_npz(folder / "skinning.npz", arrays)
    with pytest.raises(FileFormatError, match="sum to 1"):
        load_character(folder)


def test_obj_face_out_of_range(subject_fixture, tmp_path):
    folder = _copy(subject_fixture, tmp_path)
    with open(folder / "template.obj", "a") as f:
        f.write("f 1/1 2/2 99999/3\n")
    with pytest.raises(FileFormatError) as err:
        load_character(folder)
    assert err.value.field == "f"


def test_skeleton_errors_name_the_field(reference):
    d = reference.skeleton.to_dict()
    d["dofs"][0]["joint"] = "no_such_joint"
    with pytest.raises(FileFormatError) as err:
        SkeletonTensors.from_dict(d)
    assert err.value.field == "dofs[0].joint"
    d = reference.skeleton.to_dict()
    d["dofs"][3]["axis"] = [1.0, 1.0, 0.0]
    with pytest.raises(FileFormatError) as err:
        SkeletonTensors.from_dict(d)
    assert err.value.field == "dofs[3].axis"


def test_character_validates_shapes(character64):
    c = character64
    with pytest.raises(ShapeError, match="edge_weights"):
        Character(**{**_fields(c), "edge_weights": c.edge_weights[:-1]})
    with pytest.raises(ShapeError, match="landmark_node"):
        Character(**{**_fields(c), "landmark_node": c.landmark_node + c.n_nodes})
    with pytest.raises(ShapeError, match="faces"):
        Character(**{**_fields(c), "faces": c.faces.double()})
    with pytest.raises(ShapeError, match="float32"):
        Character(**{**_fields(c), "nodes": c.nodes.float()})


def _fields(c: Character) -> dict:
    return {k: getattr(c, k) for k in c.__dataclass_fields__}
