"""The subject folder (format ``studio-subject/1``): template, skeleton, skinning, graph, rigidity.

A subject folder is what the simulated studio and the character builder write and what the
deepcap package reads. Files (names as listed under ``files:`` in ``subject.yaml``)::

    SUBJECT/subject.yaml     format, name, units, counts, file names, labels, source, frame
            template.obj     rest-pose mesh with UVs; vertex order = the canonical vertex order
            template.mtl     one material whose map_Kd is the texture
            texture.png      8-bit RGB texture
            skeleton.yaml    rig.skeleton.Skeleton.to_dict() (format studio-skeleton/1)
            skinning.npz     vertex_weights (N, J) float32, node_weights (K, J) float32
            graph.npz        nodes, node_vertex_index, edges, vertex_node_indices,
                             vertex_node_weights, node_radius, landmark_node
            rigidity.npz     vertex_labels, vertex_rigidity, node_rigidity, edge_weights

Every array, dtype, shape, unit and frame is documented in docs/subject-format.md. Writing is
atomic (the whole folder appears at once or not at all) and byte-reproducible; reading validates
every file and raises :class:`FileFormatError` naming the file and the field.
"""

from __future__ import annotations

import io
import re
import zipfile
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

import cv2
import numpy as np

from rig.errors import ConfigError, FileFormatError
from rig.fileio import atomic_dir, read_text
from rig.formats.arrays import read_npz
from rig.formats.obj import obj_text, read_obj
from rig.formats.yamlio import dump_yaml, flow, load_yaml
from rig.mesh.graph import EmbeddedGraph
from rig.mesh.rigidity import RigidityTable
from rig.names import name_problem

FORMAT = "studio-subject/1"
SKELETON_FORMAT_PREFIX = "studio-skeleton/"
SOURCES = ("simulated", "reconstructed")
DEFAULT_FILES = {
    "template": "template.obj", "material": "template.mtl", "texture": "texture.png",
    "skeleton": "skeleton.yaml", "skinning": "skinning.npz", "graph": "graph.npz",
    "rigidity": "rigidity.npz",
}
DEFAULT_FRAME = ("subject frame: the template's rest pose (T-pose) as built; metres, z up, "
                 "feet on z = 0 (docs/conventions.md)")
MATERIAL_NAME = "material_0"

WEIGHT_SUM_TOL = 1e-5
"""Allowed |row sum - 1| of skinning and graph weights: float32 rounding of a 100-term sum is
below 100 * 6e-8 = 6e-6, real normalisation errors are far larger."""
NODE_POSITION_TOL_M = 1e-9
"""Allowed |nodes - vertices[node_vertex_index]|: the same float64 numbers in two files."""

_TOP_KEYS = ("format", "name", "source", "units", "frame", "counts", "files", "labels", "graph")


@dataclass
class Subject:
    """Everything in a subject folder (numpy arrays; N vertices, T triangles, U texture coordinates,
    K nodes, E graph edges, J joints, M landmarks, L clothing labels)."""

    name: str
    """Subject name (free text, e.g. ``'S1'``)."""
    vertices: np.ndarray
    """``(N, 3)`` float64 rest-pose template vertices, metres, subject frame, canonical order."""
    faces: np.ndarray
    """``(T, 3)`` int64 triangles, counter-clockwise seen from outside."""
    uv: np.ndarray
    """``(U, 2)`` float64 texture coordinates, OBJ convention (origin bottom-left, v up)."""
    face_uv: np.ndarray
    """``(T, 3)`` int64 texture-coordinate index of each face corner."""
    texture: np.ndarray
    """``(H, W, 3)`` uint8 RGB texture image (row 0 at the top)."""
    skeleton: Any
    """A ``rig.skeleton.Skeleton`` or its ``to_dict()`` mapping (format ``studio-skeleton/1``)."""
    skin_weights: np.ndarray
    """``(N, J)`` float32 per-vertex skinning weights, rows sum to 1, columns = skeleton joints."""
    node_skin_weights: np.ndarray
    """``(K, J)`` float32 skinning weights of the graph nodes (for the node transforms, Eq. 10)."""
    graph: EmbeddedGraph
    """The embedded deformation graph (rig.mesh.graph)."""
    landmark_node: np.ndarray
    """``(M,)`` int64 graph node each skeleton landmark is attached to (Eq. 12)."""
    rigidity_table: RigidityTable
    """Clothing labels (index order) and their rigidity."""
    vertex_labels: np.ndarray
    """``(N,)`` int64 clothing label index of each vertex."""
    vertex_rigidity: np.ndarray
    """``(N,)`` float64 per-vertex rigidity s_i."""
    node_rigidity: np.ndarray
    """``(K,)`` float64 per-node rigidity."""
    edge_weights: np.ndarray
    """``(E,)`` float64 ARAP weight u_kl of each ``graph.edges`` row."""
    source: Literal["simulated", "reconstructed"] = "simulated"
    """Where the template came from."""
    frame_description: str = DEFAULT_FRAME
    """Free-text description of the subject (canonical) frame."""
    up: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """Up direction of the subject frame."""
    extra: dict = field(default_factory=dict)
    """Unknown top-level fields of ``subject.yaml``, kept on round trips."""

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    @property
    def n_joints(self) -> int:
        return int(self.skin_weights.shape[1])


# ----------------------------------------------------------------------------------------------
# validation shared by the writer (before anything is written) and the reader
class _Fail:
    def __init__(self, paths: Mapping[str, Path]) -> None:
        self.paths = paths

    def __call__(self, key: str, field_: str | None, message: str) -> FileFormatError:
        return FileFormatError(self.paths[key], message, field=field_)


def _skeleton_dict(skeleton: Any) -> Any:
    return skeleton if isinstance(skeleton, Mapping) else skeleton.to_dict()


def _check_array(fail: _Fail, key: str, name: str | None, a: Any, shape: tuple, kind: str
                 ) -> np.ndarray:
    """Shape (None = any) and dtype kind ('f' float, 'i' integer, 'u8' uint8) of one array."""
    if not isinstance(a, np.ndarray):
        raise fail(key, name, f"expected an array, got {type(a).__name__}")
    ok_kind = {"f": a.dtype.kind == "f", "i": a.dtype.kind in "iu",
               "u8": a.dtype == np.uint8}[kind]
    if not ok_kind:
        want = {"f": "floating point", "i": "integer", "u8": "uint8"}[kind]
        raise fail(key, name, f"expected a {want} array, got dtype {a.dtype}")
    if a.ndim != len(shape) or any(w is not None and w != g
                                   for w, g in zip(shape, a.shape, strict=True)):
        pretty = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
        raise fail(key, name, f"expected shape {pretty}, got {a.shape}")
    if kind == "f" and not np.all(np.isfinite(a)):
        raise fail(key, name, "contains NaN or infinity")
    return a


def _check_range(fail: _Fail, key: str, name: str, a: np.ndarray, lo: int, hi: int,
                 what: str) -> None:
    if a.size and (a.min() < lo or a.max() >= hi):
        raise fail(key, name, f"indices must lie in {lo}..{hi - 1} ({what}), got "
                              f"{a.min()}..{a.max()}")


def _check_rows_normalised(fail: _Fail, key: str, name: str, w: np.ndarray) -> None:
    if np.any(w < 0):
        raise fail(key, name, "weights must be non-negative")
    err = np.abs(w.sum(axis=1, dtype=np.float64) - 1.0)
    if err.size and err.max() > WEIGHT_SUM_TOL:
        row = int(np.argmax(err))
        raise fail(key, name, f"rows must sum to 1 (within {WEIGHT_SUM_TOL}); row {row} sums to "
                              f"{w[row].sum(dtype=np.float64):.9g}")


def validate_subject(subject: Subject, paths: Mapping[str, Path] | None = None) -> None:
    """Check shapes, dtypes, index ranges and normalisation of every array of a subject.

    Raises :class:`FileFormatError` naming the file (from ``paths``, keyed like
    :data:`DEFAULT_FILES` plus ``'subject'``) and the field.
    """
    paths = paths or {k: Path(v) for k, v in {**DEFAULT_FILES, "subject": "subject.yaml"}.items()}
    fail = _Fail(paths)
    s, g = subject, subject.graph
    if (problem := name_problem(s.name)) is not None:  # shown in one-line messages, and
        raise fail("subject", "name", f"got {s.name!r}: {problem}")  # folders are named by it
    if s.source not in SOURCES:
        raise fail("subject", "source", f"expected one of {list(SOURCES)}, got {s.source!r}")
    # template
    v = _check_array(fail, "template", "v", s.vertices, (None, 3), "f")
    n = len(v)
    f = _check_array(fail, "template", "f", s.faces, (None, 3), "i")
    if n == 0 or len(f) == 0:
        raise fail("template", "f", "the template needs at least one vertex and one face")
    _check_range(fail, "template", "f", f, 0, n, f"{n} vertices")
    if np.any((f[:, 0] == f[:, 1]) | (f[:, 1] == f[:, 2]) | (f[:, 2] == f[:, 0])):
        raise fail("template", "f", "faces must use three different vertices")
    uv = _check_array(fail, "template", "vt", s.uv, (None, 2), "f")
    fuv = _check_array(fail, "template", "f", s.face_uv, (len(f), 3), "i")
    _check_range(fail, "template", "f", fuv, 0, len(uv), f"{len(uv)} texture coordinates")
    tex = _check_array(fail, "texture", None, s.texture, (None, None, 3), "u8")
    if tex.shape[0] == 0 or tex.shape[1] == 0:
        raise fail("texture", None, "empty image")
    # skeleton
    sk = _skeleton_dict(s.skeleton)
    if not isinstance(sk, Mapping):
        raise fail("skeleton", None, "expected a mapping")
    tag = sk.get("format")
    if not isinstance(tag, str) or not tag.startswith(SKELETON_FORMAT_PREFIX):
        raise fail("skeleton", "format", f"expected '{SKELETON_FORMAT_PREFIX}<version>', "
                                         f"got {tag!r}")
    # skinning
    sw = _check_array(fail, "skinning", "vertex_weights", s.skin_weights, (n, None), "f")
    j = sw.shape[1]
    if j == 0:
        raise fail("skinning", "vertex_weights", "needs at least one joint column")
    if isinstance(sk.get("joints"), list) and len(sk["joints"]) != j:
        raise fail("skinning", "vertex_weights", f"has {j} joint columns, the skeleton has "
                                                 f"{len(sk['joints'])} joints")
    _check_rows_normalised(fail, "skinning", "vertex_weights", sw)
    # graph
    nodes = _check_array(fail, "graph", "nodes", g.nodes, (None, 3), "f")
    k = len(nodes)
    if k == 0:
        raise fail("graph", "nodes", "the graph needs at least one node")
    nw = _check_array(fail, "skinning", "node_weights", s.node_skin_weights, (k, j), "f")
    _check_rows_normalised(fail, "skinning", "node_weights", nw)
    nvi = _check_array(fail, "graph", "node_vertex_index", g.node_vertex_index, (k,), "i")
    _check_range(fail, "graph", "node_vertex_index", nvi, 0, n, f"{n} template vertices")
    if len(np.unique(nvi)) != k:
        raise fail("graph", "node_vertex_index", "two nodes share a template vertex")
    if np.max(np.abs(nodes - v[nvi])) > NODE_POSITION_TOL_M:
        raise fail("graph", "nodes", "node positions must equal vertices[node_vertex_index]")
    e = _check_array(fail, "graph", "edges", g.edges, (None, 2), "i")
    _check_range(fail, "graph", "edges", e, 0, k, f"{k} nodes")
    if np.any(e[:, 0] >= e[:, 1]):
        raise fail("graph", "edges", "each edge must be stored once as (k, l) with k < l")
    if len(np.unique(e, axis=0)) != len(e):
        raise fail("graph", "edges", "duplicate edges")
    idx = _check_array(fail, "graph", "vertex_node_indices", g.vertex_node_indices, (n, None), "i")
    w = _check_array(fail, "graph", "vertex_node_weights", g.vertex_node_weights, idx.shape, "f")
    if idx.shape[1] == 0:
        raise fail("graph", "vertex_node_indices", "needs at least one column")
    _check_range(fail, "graph", "vertex_node_indices", idx, -1, k, f"{k} nodes, -1 pads")
    if np.any(idx[:, 0] < 0):
        raise fail("graph", "vertex_node_indices",
                   f"vertex {int(np.argmax(idx[:, 0] < 0))} has no node")
    if np.any((idx < 0) != (w == 0)):
        raise fail("graph", "vertex_node_weights", "weights must be 0 exactly where the index is "
                                                   "-1 (padding) and positive elsewhere")
    srt = np.sort(idx, axis=1)
    if np.any((srt[:, 1:] == srt[:, :-1]) & (srt[:, 1:] >= 0)):
        raise fail("graph", "vertex_node_indices", "a node appears twice in one row")
    _check_rows_normalised(fail, "graph", "vertex_node_weights", w)
    if g.node_radius is not None:
        r = _check_array(fail, "graph", "node_radius", g.node_radius, (k,), "f")
        if np.any(r <= 0):
            raise fail("graph", "node_radius", "radii must be positive")
    lm = _check_array(fail, "graph", "landmark_node", s.landmark_node, (None,), "i")
    _check_range(fail, "graph", "landmark_node", lm, 0, k, f"{k} nodes")
    if isinstance(sk.get("landmarks"), list) and len(sk["landmarks"]) != len(lm):
        raise fail("graph", "landmark_node", f"has {len(lm)} entries, the skeleton has "
                                             f"{len(sk['landmarks'])} landmarks")
    # rigidity
    lab = _check_array(fail, "rigidity", "vertex_labels", s.vertex_labels, (n,), "i")
    n_labels = len(s.rigidity_table.names)
    _check_range(fail, "rigidity", "vertex_labels", lab, 0, n_labels, f"{n_labels} labels")
    for name, arr, count in (("vertex_rigidity", s.vertex_rigidity, n),
                             ("node_rigidity", s.node_rigidity, k),
                             ("edge_weights", s.edge_weights, len(e))):
        a = _check_array(fail, "rigidity", name, arr, (count,), "f")
        if np.any(a <= 0):
            raise fail("rigidity", name, "rigidity values must be positive")


# ----------------------------------------------------------------------------------------------
# writing
def template_obj_text(subject: Subject, material_file: str) -> str:
    """The ``template.obj`` text: ``v``, ``vt`` and ``f v/vt`` lines, 1-based, order kept."""
    return obj_text(
        subject.vertices, subject.faces, uv=subject.uv, face_uv=subject.face_uv,
        comments=(f"{FORMAT} template of {subject.name!r}: {subject.n_vertices} vertices, "
                  f"{len(subject.uv)} texture coordinates, {len(subject.faces)} triangles",
                  "vertex order is the canonical vertex order; units: metres"),
        mtllib=material_file, material=MATERIAL_NAME)


def mtl_text(texture_file: str) -> str:
    """The ``template.mtl`` text: one diffuse material textured by ``texture_file``."""
    return (f"# {FORMAT} material\nnewmtl {MATERIAL_NAME}\nKa 1.0 1.0 1.0\nKd 1.0 1.0 1.0\n"
            f"Ks 0.0 0.0 0.0\nd 1.0\nillum 1\nmap_Kd {texture_file}\n")


def write_npz(path: Path, arrays: Mapping[str, np.ndarray]) -> None:
    """An ``np.savez``-compatible archive with fixed timestamps (same arrays, same bytes)."""
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_STORED) as zf:
        for name, arr in arrays.items():
            buf = io.BytesIO()
            np.lib.format.write_array(buf, np.ascontiguousarray(arr), allow_pickle=False)
            info = zipfile.ZipInfo(f"{name}.npy", date_time=(1980, 1, 1, 0, 0, 0))
            info.external_attr = 0o644 << 16
            zf.writestr(info, buf.getvalue())


def _canonical_arrays(s: Subject) -> dict[str, dict[str, np.ndarray]]:
    g = s.graph
    graph = {
        "nodes": np.asarray(g.nodes, dtype=np.float64),
        "node_vertex_index": np.asarray(g.node_vertex_index, dtype=np.int64),
        "edges": np.asarray(g.edges, dtype=np.int64).reshape(-1, 2),
        "vertex_node_indices": np.asarray(g.vertex_node_indices, dtype=np.int64),
        "vertex_node_weights": np.asarray(g.vertex_node_weights, dtype=np.float64),
    }
    if g.node_radius is not None:
        graph["node_radius"] = np.asarray(g.node_radius, dtype=np.float64)
    graph["landmark_node"] = np.asarray(s.landmark_node, dtype=np.int64).reshape(-1)
    return {
        "skinning": {"vertex_weights": np.asarray(s.skin_weights, dtype=np.float32),
                     "node_weights": np.asarray(s.node_skin_weights, dtype=np.float32)},
        "graph": graph,
        "rigidity": {"vertex_labels": np.asarray(s.vertex_labels, dtype=np.int64),
                     "vertex_rigidity": np.asarray(s.vertex_rigidity, dtype=np.float64),
                     "node_rigidity": np.asarray(s.node_rigidity, dtype=np.float64),
                     "edge_weights": np.asarray(s.edge_weights, dtype=np.float64)},
    }


def subject_yaml_dict(s: Subject) -> dict[str, Any]:
    """The content of ``subject.yaml``."""
    return {
        "format": FORMAT,
        "name": s.name,
        "source": s.source,
        "units": "metres",
        "frame": {"description": s.frame_description, "up": flow([float(x) for x in s.up])},
        "counts": {"vertices": int(len(s.vertices)), "faces": int(len(s.faces)),
                   "uvs": int(len(s.uv)), "nodes": int(len(s.graph.nodes)),
                   "edges": int(len(s.graph.edges)),
                   "max_nodes_per_vertex": int(s.graph.vertex_node_indices.shape[1]),
                   "joints": int(s.skin_weights.shape[1]),
                   "landmarks": int(len(s.landmark_node)),
                   "labels": len(s.rigidity_table.names),
                   "texture_size": flow([int(s.texture.shape[1]), int(s.texture.shape[0])])},
        "files": dict(DEFAULT_FILES),
        "labels": [{"name": nm, "rigidity": float(r)}
                   for nm, r in zip(s.rigidity_table.names, s.rigidity_table.rigidity,
                                    strict=True)],
        "graph": {"distance_method": s.graph.distance_method,
                  "construction": dict(s.graph.extra)},
        **{k: v for k, v in s.extra.items() if k not in _TOP_KEYS},
    }


def write_subject(subject: Subject, folder: str | Path, *, overwrite: bool = False) -> Path:
    """Write a subject folder atomically (temporary folder + rename); nothing on failure.

    Args:
        subject: the subject; validated first (:func:`validate_subject`).
        folder: the subject folder to create.
        overwrite: replace an existing subject folder (one holding ``subject.yaml``, or empty).
    Returns:
        ``folder`` as a Path.
    Raises:
        FileFormatError: the subject is inconsistent (names the file and field it would be in).
        ConfigError: ``folder`` exists and ``overwrite`` is false, or it is not a subject folder.
    """
    folder = Path(folder)
    paths = {k: folder / v for k, v in DEFAULT_FILES.items()} | {"subject": folder / "subject.yaml"}
    validate_subject(subject, paths)
    if folder.exists():
        if not overwrite:
            raise ConfigError(f"{folder} already exists; pass overwrite=True to replace it")
        is_subject = (folder / "subject.yaml").exists() or not any(folder.iterdir()) \
            if folder.is_dir() else False
        if not is_subject:
            raise ConfigError(f"{folder} exists and is not a subject folder: not replacing it")
    arrays = _canonical_arrays(subject)
    ok, png = cv2.imencode(".png", np.ascontiguousarray(subject.texture[..., ::-1]))
    if not ok:
        raise FileFormatError(paths["texture"], "PNG encoding failed")
    with atomic_dir(folder, overwrite=True) as tmp:
        (tmp / "subject.yaml").write_text(dump_yaml(subject_yaml_dict(subject)), encoding="utf-8")
        (tmp / DEFAULT_FILES["template"]).write_text(
            template_obj_text(subject, DEFAULT_FILES["material"]), encoding="utf-8")
        (tmp / DEFAULT_FILES["material"]).write_text(mtl_text(DEFAULT_FILES["texture"]),
                                                     encoding="utf-8")
        (tmp / DEFAULT_FILES["texture"]).write_bytes(png.tobytes())
        (tmp / DEFAULT_FILES["skeleton"]).write_text(dump_yaml(_skeleton_dict(subject.skeleton)),
                                                     encoding="utf-8")
        for key in ("skinning", "graph", "rigidity"):
            write_npz(tmp / DEFAULT_FILES[key], arrays[key])
    return folder


# ----------------------------------------------------------------------------------------------
# reading
def _read_texture(path: Path) -> np.ndarray:
    if not path.is_file():
        raise FileFormatError(path, "file not found")
    img = cv2.imdecode(np.fromfile(path, dtype=np.uint8), cv2.IMREAD_UNCHANGED)
    if img is None:
        raise FileFormatError(path, "not a readable image")
    if img.dtype != np.uint8 or img.ndim != 3 or img.shape[2] != 3:
        raise FileFormatError(path, f"expected an 8-bit RGB image, got dtype {img.dtype} and "
                                    f"shape {img.shape}")
    return np.ascontiguousarray(img[..., ::-1])


def _read_mtl(path: Path, texture_file: str) -> None:
    text = read_text(path)
    maps = [ln.split(None, 1)[1].strip() for ln in text.splitlines()
            if ln.strip().startswith("map_Kd") and len(ln.split(None, 1)) == 2]
    if texture_file not in maps:
        raise FileFormatError(path, f"expected 'map_Kd {texture_file}', got {maps}", field="map_Kd")


_PLAIN_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]*$")


def _header(path: Path) -> dict[str, Any]:
    d = load_yaml(path)
    if not isinstance(d, dict):
        raise FileFormatError(path, "expected a mapping")
    tag = d.get("format")
    if tag != FORMAT:
        raise FileFormatError(path, f"expected {FORMAT!r}, got {tag!r}", field="format")
    if d.get("units") != "metres":
        raise FileFormatError(path, f"expected 'metres', got {d.get('units')!r}", field="units")
    for key in ("counts", "files", "frame", "graph"):
        if not isinstance(d.get(key), dict):
            raise FileFormatError(path, "expected a mapping", field=key)
    for key in DEFAULT_FILES:
        name = d["files"].get(key)
        if not isinstance(name, str) or not _PLAIN_NAME.match(name) or ".." in name:
            raise FileFormatError(path, f"expected a plain file name inside the folder, got "
                                        f"{name!r}", field=f"files.{key}")
    if not isinstance(d.get("labels"), list) or not d["labels"]:
        raise FileFormatError(path, "expected a list of {name, rigidity}", field="labels")
    return d


def _labels(path: Path, entries: list) -> RigidityTable:
    names, values = [], []
    for i, e in enumerate(entries):
        ok = (isinstance(e, dict) and isinstance(e.get("name"), str)
              and isinstance(e.get("rigidity"), (int, float))
              and not isinstance(e["rigidity"], bool))
        if not ok:
            raise FileFormatError(path, f"expected {{name: str, rigidity: number}}, got {e!r}",
                                  field=f"labels[{i}]")
        names.append(e["name"])
        values.append(float(e["rigidity"]))
    try:
        return RigidityTable(tuple(names), tuple(values))
    except ConfigError as err:
        raise FileFormatError(path, str(err), field="labels") from None


def _frame(path: Path, frame: dict) -> tuple[str, tuple[float, float, float]]:
    desc, up = frame.get("description"), frame.get("up")
    if not isinstance(desc, str):
        raise FileFormatError(path, "expected a string", field="frame.description")
    if (not isinstance(up, list) or len(up) != 3
            or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in up)):
        raise FileFormatError(path, f"expected 3 numbers, got {up!r}", field="frame.up")
    return desc, (float(up[0]), float(up[1]), float(up[2]))


def read_subject(folder: str | Path, *, skeleton_as: Literal["auto", "object", "dict"] = "auto"
                 ) -> Subject:
    """Read and validate a subject folder.

    Args:
        folder: the folder holding ``subject.yaml``.
        skeleton_as: ``'object'`` parses ``skeleton.yaml`` into a ``rig.skeleton.Skeleton``,
            ``'dict'`` keeps the mapping (only its format tag is checked here), ``'auto'`` gives
            the object when ``rig.skeleton`` is importable.
    Raises:
        FileFormatError: naming the file and the field of the first problem found.
    """
    if skeleton_as not in ("auto", "object", "dict"):
        raise ConfigError(f"skeleton_as must be 'auto', 'object' or 'dict', got {skeleton_as!r}")
    folder = Path(folder)
    ypath = folder / "subject.yaml"
    d = _header(ypath)
    paths = {k: folder / d["files"][k] for k in DEFAULT_FILES} | {"subject": ypath}
    name = d.get("name")
    if not isinstance(name, str) or not name:
        raise FileFormatError(ypath, "expected a non-empty string", field="name")
    table = _labels(ypath, d["labels"])
    frame_desc, up = _frame(ypath, d["frame"])
    method = d["graph"].get("distance_method", "")
    construction = d["graph"].get("construction") or {}
    if not isinstance(method, str) or not isinstance(construction, dict):
        raise FileFormatError(ypath, "expected distance_method: str and construction: mapping",
                              field="graph")

    vertices, faces, uv, face_uv = read_obj(paths["template"], require_uv=True)
    _read_mtl(paths["material"], d["files"]["texture"])
    texture = _read_texture(paths["texture"])
    sk_dict = load_yaml(paths["skeleton"])
    skin = read_npz(paths["skinning"], ("vertex_weights", "node_weights"))
    gr = read_npz(paths["graph"], ("nodes", "node_vertex_index", "edges", "vertex_node_indices",
                                   "vertex_node_weights", "landmark_node"), ("node_radius",))
    rg = read_npz(paths["rigidity"], ("vertex_labels", "vertex_rigidity", "node_rigidity",
                                      "edge_weights"))
    graph = EmbeddedGraph(
        nodes=gr["nodes"], node_vertex_index=gr["node_vertex_index"], edges=gr["edges"],
        vertex_node_indices=gr["vertex_node_indices"],
        vertex_node_weights=gr["vertex_node_weights"], node_radius=gr.get("node_radius"),
        distance_method=method, extra=dict(construction))
    subject = Subject(
        name=name, vertices=vertices, faces=faces, uv=uv, face_uv=face_uv, texture=texture,
        skeleton=sk_dict, skin_weights=skin["vertex_weights"],
        node_skin_weights=skin["node_weights"], graph=graph, landmark_node=gr["landmark_node"],
        rigidity_table=table, vertex_labels=rg["vertex_labels"],
        vertex_rigidity=rg["vertex_rigidity"], node_rigidity=rg["node_rigidity"],
        edge_weights=rg["edge_weights"],
        source=d.get("source"),  # type: ignore[arg-type]  # validate_subject checks it
        frame_description=frame_desc,
        up=up, extra={k: v for k, v in d.items() if k not in _TOP_KEYS})
    validate_subject(subject, paths)
    _check_counts(ypath, d["counts"], subject_yaml_dict(subject)["counts"])
    _cast_canonical(subject)
    if skeleton_as == "object" or skeleton_as == "auto" and _skeleton_module() is not None:
        module = _skeleton_module()
        if module is None:
            raise ConfigError("skeleton_as='object' needs rig.skeleton")
        subject.skeleton = module.Skeleton.from_dict(sk_dict, paths["skeleton"])
    return subject


def _check_counts(path: Path, stated: dict, actual: dict) -> None:
    for key, value in actual.items():
        if key in stated and stated[key] != value:
            raise FileFormatError(path, f"says {stated[key]!r}, the files hold {value!r}",
                                  field=f"counts.{key}")


def _cast_canonical(s: Subject) -> None:
    arrays = _canonical_arrays(s)
    g = s.graph
    s.faces, s.face_uv = s.faces.astype(np.int64), s.face_uv.astype(np.int64)
    s.skin_weights = arrays["skinning"]["vertex_weights"]
    s.node_skin_weights = arrays["skinning"]["node_weights"]
    for key in ("nodes", "node_vertex_index", "edges", "vertex_node_indices",
                "vertex_node_weights"):
        setattr(g, key, arrays["graph"][key])
    g.node_radius = arrays["graph"].get("node_radius")
    s.landmark_node = arrays["graph"]["landmark_node"]
    for key in ("vertex_labels", "vertex_rigidity", "node_rigidity", "edge_weights"):
        setattr(s, key, arrays["rigidity"][key])


def _skeleton_module():
    try:
        import rig.skeleton as module
    except ImportError:
        return None
    return module
