"""The subject folder (studio-subject/1): exact round trip, other readers, validation, atomicity."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest
import trimesh

from rig.errors import ConfigError, FileFormatError
from rig.formats import subject as subject_io
from rig.formats.subject import FORMAT, Subject, read_subject, write_subject
from rig.formats.yamlio import dump_yaml, load_yaml
from rig.mesh.graph import (
    EmbeddedGraphConfig,
    attach_landmarks,
    build_embedded_graph,
    node_skin_weights,
)
from rig.mesh.rigidity import RigidityTable, edge_weights, node_rigidity, vertex_rigidity

SKELETON = {
    "format": "studio-skeleton/1",
    "units": {"length": "metres", "angle": "radians"},
    "joints": [{"name": "root", "parent": None, "offset_m": [0.0, 0.0, 0.0]},
               {"name": "top", "parent": "root", "offset_m": [0.0, 0.0, 0.5]}],
    "dofs": [{"name": "top_rx", "joint": "top", "axis": [1.0, 0.0, 0.0],
              "min_rad": -1.0, "max_rad": 1.0}],
    "landmarks": [{"name": "a", "joint": "root", "offset_m": [0.1, 0.0, 0.0]},
                  {"name": "b", "joint": "top", "offset_m": [0.0, 0.1, 0.0]},
                  {"name": "c", "joint": "top", "offset_m": [0.0, 0.0, 0.1]}],
}


def make_subject(seed: int = 0) -> Subject:
    """A 162-vertex textured sphere subject with a 2-joint skeleton and a ~30-node graph."""
    rng = np.random.default_rng(seed)
    sphere = trimesh.creation.icosphere(subdivisions=2, radius=0.3)
    v = np.asarray(sphere.vertices) + [0.0, 0.0, 0.3]
    f = np.asarray(sphere.faces, dtype=np.int64)
    # per-corner texture coordinates (T = 3F != N) so that seams exist, as in real atlases
    uv = rng.random((3 * len(f), 2))
    face_uv = np.arange(3 * len(f), dtype=np.int64).reshape(-1, 3)
    graph = build_embedded_graph(v, f, EmbeddedGraphConfig(n_nodes=30, weight_mode="edges"))
    t = np.clip((v[:, 2] - 0.05) / 0.5, 0.0, 1.0)
    skin = np.stack([1.0 - t, t], axis=1).astype(np.float32)
    skin /= skin.sum(axis=1, keepdims=True)
    table = RigidityTable.default()
    labels = np.where(v[:, 2] > 0.3, table.index("skin"), table.index("loose_cloth"))
    s_i = vertex_rigidity(labels, table)
    landmarks = v[rng.choice(len(v), 3, replace=False)]
    return Subject(
        name="S-test", vertices=v, faces=f, uv=uv, face_uv=face_uv,
        texture=rng.integers(0, 256, (16, 24, 3), dtype=np.uint8), skeleton=SKELETON,
        skin_weights=skin, node_skin_weights=node_skin_weights(graph, skin), graph=graph,
        landmark_node=attach_landmarks(graph, landmarks), rigidity_table=table,
        vertex_labels=labels.astype(np.int64), vertex_rigidity=s_i,
        node_rigidity=node_rigidity(graph, s_i), edge_weights=edge_weights(graph, s_i),
        source="simulated", extra={"notes": "kept on round trips"})


@pytest.fixture(scope="module")
def subject() -> Subject:
    return make_subject()


@pytest.fixture
def folder(tmp_path, subject) -> Path:
    return write_subject(subject, tmp_path / "S1")


def arrays_of(s: Subject) -> dict[str, np.ndarray]:
    g = s.graph
    return {"vertices": s.vertices, "faces": s.faces, "uv": s.uv, "face_uv": s.face_uv,
            "texture": s.texture, "skin_weights": s.skin_weights,
            "node_skin_weights": s.node_skin_weights, "nodes": g.nodes,
            "node_vertex_index": g.node_vertex_index, "edges": g.edges,
            "vertex_node_indices": g.vertex_node_indices,
            "vertex_node_weights": g.vertex_node_weights, "node_radius": g.node_radius,
            "landmark_node": s.landmark_node, "vertex_labels": s.vertex_labels,
            "vertex_rigidity": s.vertex_rigidity, "node_rigidity": s.node_rigidity,
            "edge_weights": s.edge_weights}


# ----------------------------------------------------------------------------------------------
def test_round_trip_is_exact(folder, subject):
    back = read_subject(folder, skeleton_as="dict")
    for name, want in arrays_of(subject).items():
        got = arrays_of(back)[name]
        assert got.dtype == want.dtype, name
        assert got.shape == want.shape, name
        assert np.array_equal(got, want), name  # bit-identical, float64 text included
    assert back.name == subject.name and back.source == subject.source
    assert back.rigidity_table == subject.rigidity_table
    assert back.skeleton == SKELETON
    assert back.frame_description == subject.frame_description and back.up == subject.up
    assert back.graph.distance_method == subject.graph.distance_method == "edges-dijkstra"
    assert back.graph.extra == subject.graph.extra
    assert back.extra == {"notes": "kept on round trips"}


def test_header_lists_counts_and_files(folder, subject):
    d = load_yaml(folder / "subject.yaml")
    assert d["format"] == FORMAT and d["units"] == "metres"
    assert d["counts"]["vertices"] == 162 and d["counts"]["faces"] == 320
    assert d["counts"]["nodes"] == subject.graph.n_nodes
    assert d["counts"]["joints"] == 2 and d["counts"]["landmarks"] == 3
    assert d["files"] == subject_io.DEFAULT_FILES
    assert [e["name"] for e in d["labels"]] == list(RigidityTable.default().names)
    assert sorted(p.name for p in folder.iterdir()) == sorted(
        ["subject.yaml", *subject_io.DEFAULT_FILES.values()])


def test_same_subject_gives_same_bytes(tmp_path, subject):
    a = write_subject(subject, tmp_path / "a")
    b = write_subject(make_subject(), tmp_path / "b")
    for p in a.iterdir():
        assert p.read_bytes() == (b / p.name).read_bytes(), p.name


def test_obj_keeps_vertex_order_and_trimesh_opens_it(folder, subject):
    text = (folder / "template.obj").read_text()
    v_lines = [ln for ln in text.splitlines() if ln.startswith("v ")]
    assert len(v_lines) == subject.n_vertices
    assert np.array_equal(np.array([[float(x) for x in ln.split()[1:]] for ln in v_lines]),
                          subject.vertices)
    # trimesh's default load splits vertices at UV seams but keeps the geometry and the texture
    m = trimesh.load(folder / "template.obj", process=False)
    assert len(m.faces) == len(subject.faces)
    assert np.array_equal(m.vertices[m.faces], subject.vertices[subject.faces])
    assert m.visual.material.image.size == (24, 16)
    assert np.array_equal(np.asarray(m.visual.material.image.convert("RGB")), subject.texture)
    # maintain_order keeps the canonical vertex order exactly
    m2 = trimesh.load(folder / "template.obj", process=False, maintain_order=True)
    assert np.array_equal(m2.vertices, subject.vertices)
    assert np.array_equal(m2.faces, subject.faces)


def test_npz_files_open_with_plain_numpy(folder, subject):
    with np.load(folder / "graph.npz", allow_pickle=False) as g:
        assert g["vertex_node_indices"].dtype == np.int64
        assert np.array_equal(g["edges"], subject.graph.edges)
    with np.load(folder / "skinning.npz", allow_pickle=False) as s:
        assert s["vertex_weights"].dtype == np.float32


def test_accepts_plain_np_savez_and_other_int_dtypes(folder, subject):
    with np.load(folder / "graph.npz") as g:
        arrays = {k: g[k] for k in g.files}
    arrays["edges"] = arrays["edges"].astype(np.int32)
    np.savez(folder / "graph.npz", **arrays)
    back = read_subject(folder, skeleton_as="dict")
    assert back.graph.edges.dtype == np.int64
    assert np.array_equal(back.graph.edges, subject.graph.edges)


def test_skeleton_object(folder):
    """The test skeleton is a valid ``studio-skeleton/1`` (a schema change that rejects it fails
    here), and ``skeleton_as="object"`` reads it as that :class:`rig.skeleton.Skeleton`."""
    from rig.skeleton import Skeleton

    expected = Skeleton.from_dict(SKELETON, None)
    back = read_subject(folder, skeleton_as="object")
    assert isinstance(back.skeleton, Skeleton)
    assert back.skeleton.to_dict() == expected.to_dict()


# ----------------------------------------------------------------------------------------------
# bad folders: the error names the file and the field
def _rewrite_npz(path: Path, **changes) -> None:
    with np.load(path) as data:
        arrays = {k: data[k] for k in data.files}
    for k, v in changes.items():
        if v is None:
            del arrays[k]
        else:
            arrays[k] = v(arrays[k]) if callable(v) else v
    np.savez(path, **arrays)


def _expect(folder: Path, file: str, field: str | None, match: str) -> FileFormatError:
    with pytest.raises(FileFormatError, match=match) as info:
        read_subject(folder, skeleton_as="dict")
    assert info.value.path is not None and info.value.path.name == file, str(info.value)
    assert info.value.field == field, str(info.value)
    assert file in str(info.value)
    return info.value


def test_missing_file(folder):
    (folder / "graph.npz").unlink()
    _expect(folder, "graph.npz", None, "file not found")


def test_missing_array(folder):
    _rewrite_npz(folder / "rigidity.npz", node_rigidity=None)
    _expect(folder, "rigidity.npz", "node_rigidity", "missing array")


def test_wrong_shape(folder):
    _rewrite_npz(folder / "rigidity.npz", vertex_rigidity=lambda a: a[:-1])
    _expect(folder, "rigidity.npz", "vertex_rigidity", "shape")


def test_wrong_dtype_kind(folder):
    _rewrite_npz(folder / "graph.npz", edges=lambda a: a.astype(np.float64))
    _expect(folder, "graph.npz", "edges", "integer")


def test_edge_index_out_of_range(folder, subject):
    k = subject.graph.n_nodes
    _rewrite_npz(folder / "graph.npz", edges=lambda a: np.vstack([a, [[0, k]]]))
    _expect(folder, "graph.npz", "edges", "indices must lie in")


def test_vertex_node_index_out_of_range(folder, subject):
    def bad(a):
        a = a.copy()
        a[5, 0] = subject.graph.n_nodes + 3
        return a
    _rewrite_npz(folder / "graph.npz", vertex_node_indices=bad)
    _expect(folder, "graph.npz", "vertex_node_indices", "indices must lie in")


def test_unnormalised_skin_weights(folder):
    def bad(w):
        w = w.copy()
        w[7] *= 1.1
        return w
    _rewrite_npz(folder / "skinning.npz", vertex_weights=bad)
    _expect(folder, "skinning.npz", "vertex_weights", "row 7")


def test_unnormalised_graph_weights(folder):
    _rewrite_npz(folder / "graph.npz", vertex_node_weights=lambda w: w * 0.9)
    _expect(folder, "graph.npz", "vertex_node_weights", "sum to 1")


def test_face_referencing_missing_vertex(folder, subject):
    path = folder / "template.obj"
    text = path.read_text()
    last = [ln for ln in text.splitlines() if ln.startswith("f ")][-1]
    path.write_text(text.replace(last, f"f 1/1 2/2 {subject.n_vertices + 1}/3"))
    _expect(folder, "template.obj", "f", "indices must lie in")


def test_non_triangle_face(folder):
    path = folder / "template.obj"
    path.write_text(path.read_text() + "f 1/1 2/2 3/3 4/4\n")
    _expect(folder, "template.obj", "f", "only triangles")


def test_node_not_on_its_vertex(folder):
    _rewrite_npz(folder / "graph.npz", nodes=lambda a: a + 1e-4)
    _expect(folder, "graph.npz", "nodes", "vertices\\[node_vertex_index\\]")


def test_landmark_count_must_match_skeleton(folder):
    _rewrite_npz(folder / "graph.npz", landmark_node=lambda a: a[:2])
    _expect(folder, "graph.npz", "landmark_node", "3 landmarks")


def test_label_out_of_range(folder):
    _rewrite_npz(folder / "rigidity.npz", vertex_labels=lambda a: a + 100)
    _expect(folder, "rigidity.npz", "vertex_labels", "7 labels")


def test_pickled_array_refused(folder):
    _rewrite_npz(folder / "rigidity.npz",
                 edge_weights=lambda a: np.array([object()] * len(a), dtype=object))
    _expect(folder, "rigidity.npz", "edge_weights", "unreadable")


def test_header_problems(folder):
    path = folder / "subject.yaml"
    good = load_yaml(path)
    for mutate, field, match in [
        (lambda d: d.update(format="studio-subject/2"), "format", "studio-subject/1"),
        (lambda d: d.update(units="millimetres"), "units", "metres"),
        (lambda d: d["files"].update(graph="../elsewhere.npz"), "files.graph", "plain file"),
        (lambda d: d["counts"].update(vertices=5), "counts.vertices", "162"),
        (lambda d: d.update(source="scanned"), "source", "simulated"),
    ]:
        d = load_yaml(path)
        mutate(d)
        path.write_text(dump_yaml(d))
        _expect(folder, "subject.yaml", field, match)
        path.write_text(dump_yaml(good))
    read_subject(folder, skeleton_as="dict")  # restored


def test_skeleton_format_tag(folder):
    (folder / "skeleton.yaml").write_text(dump_yaml({**SKELETON, "format": "bvh"}))
    _expect(folder, "skeleton.yaml", "format", "studio-skeleton/")


def test_texture_must_be_rgb(folder):
    import cv2
    cv2.imwrite(str(folder / "texture.png"), np.zeros((4, 4), np.uint8))
    _expect(folder, "texture.png", None, "RGB")


# ----------------------------------------------------------------------------------------------
# writing: validated first, atomic, never clobbers
def _leftovers(parent: Path) -> list[str]:
    return sorted(p.name for p in parent.iterdir())


def test_invalid_subject_writes_nothing(tmp_path, subject):
    bad_graph = dataclasses.replace(subject.graph,
                                    vertex_node_weights=subject.graph.vertex_node_weights * 2)
    bad = dataclasses.replace(subject, graph=bad_graph)
    with pytest.raises(FileFormatError) as info:
        write_subject(bad, tmp_path / "S1")
    assert info.value.field == "vertex_node_weights" and info.value.path.name == "graph.npz"
    assert _leftovers(tmp_path) == []


def test_failure_while_writing_leaves_nothing(tmp_path, subject, monkeypatch):
    def boom(path, arrays):
        raise OSError("disk full")
    monkeypatch.setattr(subject_io, "write_npz", boom)
    with pytest.raises(OSError, match="disk full"):
        write_subject(subject, tmp_path / "S1")
    assert _leftovers(tmp_path) == []


def test_existing_folder_needs_overwrite(folder, subject):
    with pytest.raises(ConfigError, match="overwrite"):
        write_subject(subject, folder)
    other = dataclasses.replace(subject, name="S-renamed")
    write_subject(other, folder, overwrite=True)
    assert read_subject(folder, skeleton_as="dict").name == "S-renamed"
    assert _leftovers(folder.parent) == [folder.name]


def test_never_replaces_a_foreign_folder(tmp_path, subject):
    foreign = tmp_path / "photos"
    foreign.mkdir()
    (foreign / "holiday.jpg").write_bytes(b"\xff\xd8")
    with pytest.raises(ConfigError, match="not a subject folder"):
        write_subject(subject, foreign, overwrite=True)
    assert (foreign / "holiday.jpg").exists()
