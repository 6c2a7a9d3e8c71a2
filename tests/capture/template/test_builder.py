"""The character builder end to end on a small simulated T-pose set, against the truth."""

from __future__ import annotations

import numpy as np
import pytest

from capture.template.report import chamfer
from rig.formats.subject import read_subject
from rig.mesh.triangle_mesh import closedness

# 8 cameras at 512 px (3.5 mm pixels at the subject, too few views for the photo step on most
# of the skirt), 2500 vertices: measured 4.1 mm mean / 16.6 mm p95 and joints 4.3 mm median,
# 30 mm worst (the finger tips); the bounds leave room for the drawn subject
MAX_CHAMFER_MEAN_MM = 5.0
MAX_CHAMFER_P95_MM = 20.0
MAX_JOINT_ERROR_MM = 10.0
"""Median over the joints; the finger tips sit farthest (docs/character-builder.md)."""
MAX_WORST_JOINT_MM = 45.0


@pytest.fixture(scope="module")
def subjects(built_small, tpose_small):
    _, out = built_small
    return read_subject(out), read_subject(tpose_small / "ground_truth" / "subject")


def test_subject_folder_validates(built_small, subjects):
    report, out = built_small
    built, _ = subjects
    assert built.source == "reconstructed"
    assert abs(built.n_vertices - 2500) < 0.1 * 2500
    assert (out / "report.png").is_file() and (out / "build.yaml").is_file()
    assert closedness(built.faces).is_closed
    assert report.n_nodes == built.graph.n_nodes


def test_template_close_to_truth(subjects):
    built, truth = subjects
    stats = chamfer(built.vertices, built.faces, truth.vertices, truth.faces, n_samples=20000,
                    rng=np.random.default_rng(0))
    assert stats.mean_mm < MAX_CHAMFER_MEAN_MM, stats
    assert stats.p95_mm < MAX_CHAMFER_P95_MM, stats


def test_joints_near_the_true_joints(subjects):
    built, truth = subjects
    assert built.skeleton.joint_names == truth.skeleton.joint_names
    err_mm = 1000 * np.linalg.norm(built.skeleton.rest_joint_positions()
                                   - truth.skeleton.rest_joint_positions(), axis=1)
    assert np.median(err_mm) < MAX_JOINT_ERROR_MM, err_mm
    assert err_mm.max() < MAX_WORST_JOINT_MM, dict(zip(built.skeleton.joint_names, err_mm))


def test_skinning_weights_valid(subjects):
    built, _ = subjects
    W = built.skin_weights
    assert np.all(W >= 0)
    np.testing.assert_allclose(W.sum(axis=1), 1.0, atol=1e-5)
    assert np.max(np.count_nonzero(W, axis=1)) <= 4
    # every vertex of the left forearm follows the left elbow or wrist the most
    sk = built.skeleton
    P = sk.rest_joint_positions()
    e, w = P[sk.joint_index("l_elbow")], P[sk.joint_index("l_wrist")]
    near = np.linalg.norm(built.vertices - 0.5 * (e + w), axis=1) < 0.06
    assert near.sum() >= 3
    top = np.argmax(W[near], axis=1)
    assert set(top) <= {sk.joint_index("l_elbow"), sk.joint_index("l_wrist")}


def test_loose_skirt_weights_are_smooth(subjects):
    built, _ = subjects
    names = built.rigidity_table.names
    skirt = built.vertex_labels == names.index("skirt")
    assert skirt.sum() > 50
    sk = built.skeleton
    hips = [sk.joint_index(n) for n in ("pelvis", "spine_lower", "l_hip", "r_hip")]
    # the skirt moves with the pelvis, the lower spine and the hips only ...
    assert np.all(built.skin_weights[skirt][:, hips].sum(axis=1) > 0.99)
    # ... never with a knee (it would tear between the legs)
    knees = [sk.joint_index("l_knee"), sk.joint_index("r_knee")]
    assert built.skin_weights[skirt][:, knees].max() < 1e-6


def test_rigidity_from_transferred_labels(subjects):
    built, truth = subjects
    assert built.rigidity_table == truth.rigidity_table
    assert built.vertex_rigidity.shape == (built.n_vertices,)
    assert len(built.edge_weights) == len(built.graph.edges)
    # the head is face/hair/skin, the skirt loose cloth
    head = built.vertices[:, 2] > built.vertices[:, 2].max() - 0.1
    assert np.mean(np.isin(built.vertex_labels[head],
                           [built.rigidity_table.index(n) for n in ("face", "hair", "skin")])) > 0.9


def test_painted_label_points(tmp_path):
    """``--labels points.npz``: every vertex takes the label of the nearest painted point; a
    file without an array names the file and the array, through the suite's npz reader."""
    from capture.template.cli import _labels
    from rig.errors import FileFormatError

    vertices = np.array([[0.0, 0.0, 0.0], [0.0, 0.0, 1.0], [0.0, 0.0, 1.9]])
    faces = np.array([[0, 1, 2]])
    good = tmp_path / "points.npz"
    np.savez(good, points=np.array([[0.0, 0.0, 0.1], [0.0, 0.0, 2.0]]),
             labels=np.array([0, 1]), names=np.array(["skin", "skirt"]),
             rigidity=np.array([1.0, 0.2]))
    lab, table, source = _labels(good, vertices, faces, None, 0)
    assert lab.tolist() == [0, 0, 1] and table.names == ("skin", "skirt")
    assert "painted points" in source
    bad = tmp_path / "bad.npz"
    np.savez(bad, points=np.zeros((2, 3)), labels=np.array([0, 1]))
    with pytest.raises(FileFormatError) as err:
        _labels(bad, vertices, faces, None, 0)
    assert "bad.npz" in str(err.value) and "names" in str(err.value)
