"""The one OBJ reader and writer (rig.formats.obj): round trip, what is ignored, what is refused."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import trimesh

from rig.errors import FileFormatError
from rig.formats.obj import obj_text, read_obj, write_obj


def _write(tmp_path: Path, text: str) -> Path:
    path = tmp_path / "mesh.obj"
    path.write_text(text)
    return path


def _refused(tmp_path: Path, text: str, line: int, field: str, match: str,
             require_uv: bool = False) -> FileFormatError:
    path = _write(tmp_path, text)
    with pytest.raises(FileFormatError, match=match) as err:
        read_obj(path, require_uv=require_uv)
    assert err.value.path == path
    assert err.value.field == field
    assert err.value.detail.startswith(f"line {line}: ")
    return err.value


TRIANGLE = "v 0 0 0\nv 1 0 0\nv 0 1 0\n"


def test_round_trip_is_exact_and_trimesh_reads_the_same(tmp_path):
    rng = np.random.default_rng(3)
    sphere = trimesh.creation.icosphere(subdivisions=1)
    v = np.asarray(sphere.vertices) + rng.normal(scale=1e-3, size=sphere.vertices.shape)
    f = np.asarray(sphere.faces, dtype=np.int64)
    uv = rng.random((3 * len(f), 2))
    face_uv = rng.permutation(3 * len(f)).reshape(-1, 3)
    path = write_obj(tmp_path / "m.obj", v, f, uv=uv, face_uv=face_uv, comments=["a mesh"],
                     mtllib="m.mtl", material="skin")
    back = read_obj(path, require_uv=True)
    assert back.vertices.dtype == np.float64 and back.faces.dtype == np.int64
    np.testing.assert_array_equal(back.vertices, v)  # repr of float64: bit for bit
    np.testing.assert_array_equal(back.faces, f)
    np.testing.assert_array_equal(back.uv, uv)
    np.testing.assert_array_equal(back.face_uv, face_uv)
    lines = path.read_text().splitlines()
    assert lines[:2] == ["# a mesh", "mtllib m.mtl"]
    assert lines[2 + len(v) + len(uv)] == "usemtl skin"
    other = trimesh.load(path, process=False, maintain_order=True)
    np.testing.assert_allclose(other.vertices, v, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(other.faces, f)


def test_plain_mesh_text_and_no_uv(tmp_path):
    v = np.array([[0.0, 0.0, 0.0], [1.5, 0.0, 0.0], [0.0, 0.25, 0.0]])
    assert obj_text(v, np.array([[0, 1, 2]])) == "v 0.0 0.0 0.0\nv 1.5 0.0 0.0\nv 0.0 0.25 0.0\nf 1 2 3\n"
    back = read_obj(_write(tmp_path, obj_text(v, np.array([[0, 1, 2]]))))
    assert back.uv.shape == (0, 2)
    np.testing.assert_array_equal(back.face_uv, [[-1, -1, -1]])
    with pytest.raises(ValueError, match="go together"):
        obj_text(v, np.array([[0, 1, 2]]), uv=np.zeros((3, 2)))


def test_corner_forms_negative_indices_and_ignored_lines(tmp_path):
    text = ("# comment\nmtllib x.mtl\no thing\ng group\ns 1\nusemtl m\n"
            "v 0 0 0 1.0 0.5 0.25\n"  # per-vertex colour: ignored
            "v 1 0 0\nv 0 1 0\nv 0 0 1\n"
            "vn 0 0 1\nvt 0 0\nvt 1 0 0\nvt 0 1\n"  # vt with w: w ignored
            "f 1/1/1 2/2/1 3/3/1\n"
            "f -4/-3 -3/-2 -1/-1\n"
            "f 1//1 2//1 4//1\n"
            "f 2 3 4\n")
    mesh = read_obj(_write(tmp_path, text))
    np.testing.assert_array_equal(mesh.vertices, [[0, 0, 0], [1, 0, 0], [0, 1, 0], [0, 0, 1]])
    np.testing.assert_array_equal(mesh.faces, [[0, 1, 2], [0, 1, 3], [0, 1, 3], [1, 2, 3]])
    np.testing.assert_array_equal(mesh.uv, [[0, 0], [1, 0], [0, 1]])
    np.testing.assert_array_equal(mesh.face_uv, [[0, 1, 2], [0, 1, 2], [-1] * 3, [-1] * 3])
    assert mesh.face_uv.dtype == np.int64


def test_empty_file_gives_empty_arrays(tmp_path):
    mesh = read_obj(_write(tmp_path, "# nothing\n"))
    assert mesh.vertices.shape == (0, 3) and mesh.faces.shape == (0, 3)
    assert mesh.face_uv.shape == (0, 3) and mesh.uv.shape == (0, 2)


@pytest.mark.parametrize(("text", "line", "field", "match"), [
    ("v 0 0\n", 1, "v", "a vertex needs 3 numbers"),
    ("v 0 0 zero\n", 1, "v", "could not convert"),
    ("v 0 0 0\nv nan 0 0\n", 2, "v", "must be finite"),
    ("v 0 0 0\nv inf 0 0\n", 2, "v", "must be finite"),
    ("vt 0.5\n", 1, "vt", "a texture coordinate needs 2 numbers"),
    ("vt 0.5 nan\n", 1, "vt", "must be finite"),
    (TRIANGLE + "v 1 1 0\nf 1 2 3 4\n", 5, "f", "only triangles are supported, got 4 corners"),
    (TRIANGLE + "f 1 2\n", 4, "f", "only triangles are supported, got 2 corners"),
    (TRIANGLE + "f 0 1 2\n", 4, "f", "OBJ indices start at 1"),
    (TRIANGLE + "f 1 2 x\n", 4, "f", "invalid literal"),
    (TRIANGLE + "f 1 2 3\nf 1 2 4\n", 5, "f", r"indices must lie in 1\.\.3 \(3 vertices\), got 4"),
    (TRIANGLE + "f -4 1 2\n", 4, "f", r"index -4 counts back past the first element \(3 defined"),
    (TRIANGLE + "vt 0 0\nf 1/-2 2/1 3/1\n", 5, "f", "index -2 counts back"),
])
def test_malformed_lines_name_file_line_and_tag(tmp_path, text, line, field, match):
    _refused(tmp_path, text, line, field, match)


def test_required_texture_coordinates(tmp_path):
    _refused(tmp_path, TRIANGLE + "vt 0 0\nf 1/1 2/1 3/1\nf 1/1 2 3/1\n", 6, "f",
             "every face corner needs a texture coordinate", require_uv=True)
    _refused(tmp_path, TRIANGLE + "vt 0 0\nf 1//1 2//1 3//1\n", 5, "f",
             "every face corner needs a texture coordinate", require_uv=True)
    _refused(tmp_path, TRIANGLE + "vt 0 0\nf 1/1 2/1 3/2\n", 5, "f",
             r"indices must lie in 1\.\.1 \(1 texture coordinates\), got 2", require_uv=True)


def test_missing_file_is_a_file_format_error(tmp_path):
    with pytest.raises(FileFormatError, match="file not found"):
        read_obj(tmp_path / "absent.obj")


def test_a_sequence_writes_each_frame_and_reads_back(tmp_path):
    """ObjSequence (mesh sequences: studio export): the shared vt/f lines once, the vertices
    per frame, at full precision or rounded to the given decimals."""
    from rig.formats.obj import ObjSequence

    rng = np.random.default_rng(0)
    faces = np.array([[0, 1, 2], [0, 2, 3]])
    uv, face_uv = rng.random((4, 2)), np.array([[0, 1, 2], [0, 2, 3]])
    frames = rng.normal(size=(3, 4, 3))
    full = ObjSequence(faces, uv=uv, face_uv=face_uv, mtllib="t.mtl", material="t")
    micro = ObjSequence(faces, uv=uv, face_uv=face_uv, decimals=6)
    for k, V in enumerate(frames):
        text = full.text(V)
        assert text == obj_text(V, faces, uv=uv, face_uv=face_uv, mtllib="t.mtl", material="t")
        assert text.splitlines()[0] == "mtllib t.mtl" and "usemtl t" in text
        m = read_obj(full.write(tmp_path / f"full_{k}.obj", V), require_uv=True)
        np.testing.assert_array_equal(m.vertices, V)  # exact round trip
        np.testing.assert_array_equal(m.faces, faces)
        np.testing.assert_array_equal(m.face_uv, face_uv)
        r = read_obj(micro.write(tmp_path / f"micro_{k}.obj", V))
        np.testing.assert_allclose(r.vertices, V, rtol=0, atol=5e-7)
        assert not np.array_equal(r.vertices, V)
