"""The character of one actor as tensors, read from a subject folder (``studio-subject/1``).

The deepcap package reads subject folders with its own reader, following docs/subject-format.md:
the template's geometry through the suite's one OBJ reader (``rig.formats.obj``, texture
coordinates not needed), the arrays through ``rig.formats.arrays``; it never imports the suite's
subject writer. Dimensions:
N vertices, T triangles, J joints, D joint angles (DOFs), M landmarks, K graph nodes, E graph
edges, Kmax nodes per vertex (padded columns).
"""

from __future__ import annotations

import re
from collections.abc import Callable, Mapping
from dataclasses import dataclass, field, fields, replace
from pathlib import Path
from typing import Any

import numpy as np
import torch
from torch import Tensor

from rig.errors import FileFormatError, ShapeError
from rig.formats.arrays import read_npz
from rig.formats.obj import read_obj
from rig.formats.yamlio import load_yaml

FORMAT = "studio-subject/1"
SKELETON_FORMAT = "studio-skeleton/1"
AXIS_NORM_TOL = 1e-6
"""A DOF axis must have unit length within this (skeleton.yaml stores 17 digits)."""
WEIGHT_SUM_TOL = 1e-5
"""Rows of the skinning and graph weights must sum to 1 within this (docs/subject-format.md);
the reader then renormalises them exactly."""
_PLAIN_NAME = re.compile(r"^[A-Za-z0-9_][A-Za-z0-9_.\-]*$")
_FILE_KEYS = ("template", "skeleton", "skinning", "graph", "rigidity")


# ----------------------------------------------------------------------------------------------
@dataclass(eq=False)
class SkeletonTensors:
    """The skeleton as tensors (docs/skeleton.md, rig/skeleton.py): joints parents first, every
    joint frame aligned with the subject frame in the rest pose."""

    joint_names: tuple[str, ...]
    dof_names: tuple[str, ...]
    landmark_names: tuple[str, ...]
    parents: Tensor
    """(J,) long, parent joint index, -1 for the root (joint 0)."""
    offsets: Tensor
    """(J, 3) rest translation from the parent joint (root: its rest position), metres."""
    dof_joints: Tensor
    """(D,) long, the joint each angle of theta rotates."""
    dof_axes: Tensor
    """(D, 3) unit rotation axes in the joint frame."""
    limits: Tensor
    """(D, 2) [min, max] of each angle, radians (Eqs. 7-8)."""
    landmark_joints: Tensor
    """(M,) long, the joint each landmark is attached to."""
    landmark_offsets: Tensor
    """(M, 3) landmark offset in its joint's frame, metres."""

    @property
    def n_joints(self) -> int:
        return len(self.joint_names)

    @property
    def n_dofs(self) -> int:
        return len(self.dof_names)

    @property
    def n_landmarks(self) -> int:
        return len(self.landmark_names)

    def rest_joint_positions(self) -> Tensor:
        """(J, 3) joint positions of the rest pose (offsets summed along the chain)."""
        parents = self.parents.tolist()
        pos: list[Tensor] = []
        for j, p in enumerate(parents):
            pos.append(self.offsets[j] if p < 0 else pos[p] + self.offsets[j])
        return torch.stack(pos)

    def rest_landmarks(self) -> Tensor:
        """(M, 3) canonical (rest-pose) landmark positions in the subject frame."""
        return self.rest_joint_positions()[self.landmark_joints] + self.landmark_offsets

    def apply(self, fn: Callable[[Tensor], Tensor]) -> SkeletonTensors:
        """A copy with ``fn`` applied to every tensor field (see :meth:`Character.to`)."""
        values: dict[str, Any] = {f.name: fn(getattr(self, f.name)) for f in fields(self)
                                  if isinstance(getattr(self, f.name), Tensor)}
        return replace(self, **values)

    @classmethod
    def from_dict(cls, d: Any, path: str | Path | None = None, *,
                  dtype: torch.dtype = torch.float64,
                  device: torch.device | str | None = None) -> SkeletonTensors:
        """Parse the content of a ``skeleton.yaml`` (format ``studio-skeleton/1``).

        Raises:
            FileFormatError: naming ``path`` and the field of the first problem.
        """
        def fail(f: str | None, message: str) -> FileFormatError:
            return FileFormatError(path, message, field=f)

        if not isinstance(d, Mapping):
            raise fail(None, "expected a mapping with 'format', 'joints', 'dofs', 'landmarks'")
        if d.get("format") != SKELETON_FORMAT:
            raise fail("format", f"expected {SKELETON_FORMAT!r}, got {d.get('format')!r}")
        for key in ("joints", "dofs", "landmarks"):
            if not isinstance(d.get(key), list) or not all(isinstance(e, Mapping) for e in d[key]):
                raise fail(key, "expected a list of mappings")
        if not d["joints"]:
            raise fail("joints", "a skeleton needs at least one joint")

        def name_of(e: Mapping, f: str) -> str:
            v = e.get("name")
            if not isinstance(v, str) or not v:
                raise fail(f, f"expected a non-empty string, got {v!r}")
            return v

        def vec(e: Mapping, key: str, f: str) -> list[float]:
            v = e.get(key)
            if (not isinstance(v, list) or len(v) != 3
                    or any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in v)
                    or not np.all(np.isfinite(v))):
                raise fail(f, f"expected 3 finite numbers, got {v!r}")
            return [float(x) for x in v]

        def joint_of(e: Mapping, key: str, f: str) -> int:
            v = e.get(key)
            if v not in index:
                raise fail(f, f"unknown joint {v!r} (joints are listed parents first)")
            return index[v]

        index: dict[str, int] = {}
        joint_names, parents, offsets = [], [], []
        for i, e in enumerate(d["joints"]):
            nm = name_of(e, f"joints[{i}].name")
            if nm in index:
                raise fail(f"joints[{i}].name", f"joint name {nm!r} used twice")
            if i == 0 and e.get("parent") is not None:
                raise fail("joints[0].parent", "the first joint must be the root (no parent)")
            parents.append(-1 if i == 0 else joint_of(e, "parent", f"joints[{i}].parent"))
            offsets.append(vec(e, "offset_m", f"joints[{i}].offset_m"))
            joint_names.append(nm)
            index[nm] = i
        dof_names, dof_joints, axes, limits = [], [], [], []
        for i, e in enumerate(d["dofs"]):
            dof_names.append(name_of(e, f"dofs[{i}].name"))
            j = joint_of(e, "joint", f"dofs[{i}].joint")
            if j == 0:
                raise fail(f"dofs[{i}].joint", "the root has no DOFs (its rotation is alpha)")
            axis = vec(e, "axis", f"dofs[{i}].axis")
            if not abs(float(np.linalg.norm(axis)) - 1.0) <= AXIS_NORM_TOL:
                raise fail(f"dofs[{i}].axis", f"expected a unit vector, got {axis}")
            lo, hi = e.get("min_rad"), e.get("max_rad")
            if (any(isinstance(x, bool) or not isinstance(x, (int, float)) for x in (lo, hi))
                    or not (np.isfinite(lo) and np.isfinite(hi) and lo <= hi)):
                raise fail(f"dofs[{i}].min_rad", f"need finite min_rad <= max_rad, got {lo}, {hi}")
            dof_joints.append(j)
            axes.append(axis)
            limits.append([float(lo), float(hi)])
        lm_names, lm_joints, lm_offsets = [], [], []
        for i, e in enumerate(d["landmarks"]):
            lm_names.append(name_of(e, f"landmarks[{i}].name"))
            lm_joints.append(joint_of(e, "joint", f"landmarks[{i}].joint"))
            lm_offsets.append(vec(e, "offset_m", f"landmarks[{i}].offset_m"))

        def f(a: list, shape: tuple) -> Tensor:
            return torch.tensor(np.asarray(a, dtype=np.float64).reshape(shape), dtype=dtype,
                                device=device)

        def i64(a: list) -> Tensor:
            return torch.tensor(np.asarray(a, dtype=np.int64).reshape(-1), device=device)

        return cls(tuple(joint_names), tuple(dof_names), tuple(lm_names), i64(parents),
                   f(offsets, (-1, 3)), i64(dof_joints), f(axes, (-1, 3)), f(limits, (-1, 2)),
                   i64(lm_joints), f(lm_offsets, (-1, 3)))


# ----------------------------------------------------------------------------------------------
@dataclass(eq=False)
class Character:
    """Template, skeleton, skinning, embedded graph and rigidity of one actor, as tensors.

    Float fields share one dtype and device (:meth:`to`); index fields are long. Positions are in
    the subject frame (rest pose, metres, z up).
    """

    name: str
    vertices: Tensor
    """(N, 3) rest-pose template vertices V^ (paper Eq. 9)."""
    faces: Tensor
    """(T, 3) long triangles, counter-clockwise seen from outside."""
    skeleton: SkeletonTensors
    vertex_skin_weights: Tensor
    """(N, J) per-vertex skinning weights, rows sum to 1."""
    node_skin_weights: Tensor
    """(K, J) skinning weights of the graph nodes: they give R_sk,k and t_sk,k of Eq. 10."""
    nodes: Tensor
    """(K, 3) graph node positions G."""
    edges: Tensor
    """(E, 2) long undirected node adjacency, k < l; the ARAP term uses both directions."""
    vertex_node_indices: Tensor
    """(N, Kmax) long nodes N_vn(i) of each vertex; -1 pads."""
    vertex_node_weights: Tensor
    """(N, Kmax) weights w_ik, 0 where padded, rows sum to 1."""
    landmark_node: Tensor
    """(M,) long graph node of each landmark (Eq. 12, weight 1)."""
    vertex_rigidity: Tensor
    """(N,) per-vertex rigidity s_i."""
    node_rigidity: Tensor
    """(K,) per-node rigidity."""
    edge_weights: Tensor
    """(E,) ARAP weights u_kl of ``edges`` (Eq. 13)."""
    extra: dict = field(default_factory=dict)
    """Header fields of subject.yaml that the layers do not use (kept for the caller)."""

    def __post_init__(self) -> None:
        self.validate()

    # --- sizes ------------------------------------------------------------------------------
    @property
    def n_vertices(self) -> int:
        return int(self.vertices.shape[0])

    @property
    def n_faces(self) -> int:
        return int(self.faces.shape[0])

    @property
    def n_nodes(self) -> int:
        return int(self.nodes.shape[0])

    @property
    def n_joints(self) -> int:
        return self.skeleton.n_joints

    @property
    def n_dofs(self) -> int:
        return self.skeleton.n_dofs

    @property
    def n_landmarks(self) -> int:
        return self.skeleton.n_landmarks

    @property
    def dtype(self) -> torch.dtype:
        return self.vertices.dtype

    @property
    def device(self) -> torch.device:
        return self.vertices.device

    def rest_landmarks(self) -> Tensor:
        """(M, 3) canonical landmark positions (the skeleton's rest pose)."""
        return self.skeleton.rest_landmarks()

    # --- conversion -------------------------------------------------------------------------
    def apply(self, fn: Callable[[Tensor], Tensor]) -> Character:
        """A copy with ``fn`` applied to every tensor (also those of the skeleton)."""
        values: dict[str, Any] = {f.name: fn(getattr(self, f.name)) for f in fields(self)
                                  if isinstance(getattr(self, f.name), Tensor)}
        return replace(self, skeleton=self.skeleton.apply(fn), **values)

    def to(self, device: torch.device | str | None = None,
           dtype: torch.dtype | None = None) -> Character:
        """A copy on ``device`` with the float fields cast to ``dtype`` (indices stay long)."""
        def fn(x: Tensor) -> Tensor:
            return x.to(device=device, dtype=dtype if x.is_floating_point() else None)
        return self.apply(fn)

    # --- checks -----------------------------------------------------------------------------
    def validate(self) -> None:
        """Raise :class:`ShapeError` for inconsistent shapes, dtypes or index ranges."""
        n, k, j = self.n_vertices, self.n_nodes, self.n_joints
        sk = self.skeleton
        d, m = sk.n_dofs, sk.n_landmarks
        kmax = self.vertex_node_indices.shape[-1] if self.vertex_node_indices.dim() == 2 else -1
        floats = {"vertices": (n, 3), "vertex_skin_weights": (n, j), "node_skin_weights": (k, j),
                  "nodes": (k, 3), "vertex_node_weights": (n, kmax), "vertex_rigidity": (n,),
                  "node_rigidity": (k,), "edge_weights": (self.edges.shape[0],),
                  "skeleton.offsets": (j, 3), "skeleton.dof_axes": (d, 3),
                  "skeleton.limits": (d, 2), "skeleton.landmark_offsets": (m, 3)}
        longs = {"faces": (self.faces.shape[0], 3), "edges": (self.edges.shape[0], 2),
                 "vertex_node_indices": (n, kmax), "landmark_node": (m,),
                 "skeleton.parents": (j,), "skeleton.dof_joints": (d,),
                 "skeleton.landmark_joints": (m,)}

        def get(name: str) -> Any:
            obj = self
            for part in name.split("."):
                obj = getattr(obj, part)
            return obj

        for name, shape in floats.items():
            x = get(name)
            if not isinstance(x, Tensor) or tuple(x.shape) != shape:
                raise ShapeError(f"Character.{name} must have shape {shape}, got "
                                 f"{tuple(x.shape) if isinstance(x, Tensor) else type(x)}")
            if x.dtype != self.dtype or x.device != self.device:
                raise ShapeError(f"Character.{name} is {x.dtype} on {x.device}; every float "
                                 f"field must be {self.dtype} on {self.device}")
        for name, shape in longs.items():
            x = get(name)
            if not isinstance(x, Tensor) or tuple(x.shape) != shape or x.dtype != torch.long:
                raise ShapeError(f"Character.{name} must be a long tensor of shape {shape}")
            if x.device != self.device:
                raise ShapeError(f"Character.{name} is on {x.device}, expected {self.device}")
        ranges = {"faces": (0, n), "edges": (0, k), "vertex_node_indices": (-1, k),
                  "landmark_node": (0, k), "skeleton.dof_joints": (0, j),
                  "skeleton.landmark_joints": (0, j), "skeleton.parents": (-1, j)}
        for name, (lo, hi) in ranges.items():
            x = get(name)
            if x.numel() and (int(x.min()) < lo or int(x.max()) >= hi):
                raise ShapeError(f"Character.{name} must hold indices in [{lo}, {hi - 1}]")
        parents = sk.parents.tolist()
        if parents[0] != -1 or any(not 0 <= p < i for i, p in enumerate(parents) if i > 0):
            raise ShapeError("Character.skeleton.parents: joints must be listed parents first, "
                             "joint 0 the root")
        if kmax < 1 or bool((self.vertex_node_indices[:, 0] < 0).any()):
            raise ShapeError("Character.vertex_node_indices: every vertex needs a node in "
                             "column 0")

    # --- construction -----------------------------------------------------------------------
    @classmethod
    def from_arrays(cls, *, vertices, faces, skeleton: SkeletonTensors | Mapping,
                    vertex_skin_weights, node_skin_weights, nodes, edges, vertex_node_indices,
                    vertex_node_weights, landmark_node, vertex_rigidity=None, node_rigidity=None,
                    edge_weights=None, name: str = "character",
                    dtype: torch.dtype = torch.float32,
                    device: torch.device | str | None = None) -> Character:
        """A character from numpy arrays (or tensors) of the shapes listed on the class.

        ``skeleton`` is a :class:`SkeletonTensors` or a ``skeleton.yaml`` mapping; rigidity
        defaults to ones. Weight rows are renormalised to sum to 1 (in float64, then cast).
        """
        def f64(a) -> np.ndarray:
            return np.asarray(a.detach().cpu() if isinstance(a, Tensor) else a, dtype=np.float64)

        def flt(a) -> Tensor:
            return torch.tensor(f64(a), dtype=dtype, device=device)

        def lng(a) -> Tensor:
            arr = a.detach().cpu().numpy() if isinstance(a, Tensor) else np.asarray(a)
            return torch.tensor(arr.astype(np.int64), device=device)

        if isinstance(skeleton, Mapping):
            skeleton = SkeletonTensors.from_dict(skeleton, dtype=dtype, device=device)
        else:
            skeleton = skeleton.apply(
                lambda x: x.to(device=device, dtype=dtype if x.is_floating_point() else None))
        n, k = len(f64(vertices)), len(f64(nodes))
        e = lng(edges).reshape(-1, 2)
        ones = np.ones
        return cls(
            name=name, vertices=flt(vertices), faces=lng(faces).reshape(-1, 3), skeleton=skeleton,
            vertex_skin_weights=flt(_normalise_rows(f64(vertex_skin_weights))),
            node_skin_weights=flt(_normalise_rows(f64(node_skin_weights))), nodes=flt(nodes),
            edges=e, vertex_node_indices=lng(vertex_node_indices),
            vertex_node_weights=flt(_normalise_rows(f64(vertex_node_weights))),
            landmark_node=lng(landmark_node).reshape(-1),
            vertex_rigidity=flt(ones(n) if vertex_rigidity is None else vertex_rigidity),
            node_rigidity=flt(ones(k) if node_rigidity is None else node_rigidity),
            edge_weights=flt(ones(len(e)) if edge_weights is None else edge_weights))


def _normalise_rows(w: np.ndarray) -> np.ndarray:
    s = w.sum(axis=1, keepdims=True)
    return w / np.where(s > 0, s, 1.0)


# ----------------------------------------------------------------------------------------------
# reading a subject folder
def _expect(path: Path, name: str, a: np.ndarray, shape: tuple, kind: str) -> np.ndarray:
    """Shape (None = any) and dtype kind ('f' float, 'i' integer) of one array."""
    ok_kind = a.dtype.kind == "f" if kind == "f" else a.dtype.kind in "iu"
    if not ok_kind:
        raise FileFormatError(path, f"expected a {'float' if kind == 'f' else 'integer'} array, "
                                    f"got {a.dtype}", field=name)
    if a.ndim != len(shape) or any(s is not None and s != g for s, g in zip(shape, a.shape)):
        want = "(" + ", ".join("?" if s is None else str(s) for s in shape) + ")"
        raise FileFormatError(path, f"expected shape {want}, got {a.shape}", field=name)
    if kind == "f" and not np.all(np.isfinite(a)):
        raise FileFormatError(path, "values must be finite", field=name)
    return a


def _check_rows(path: Path, name: str, w: np.ndarray) -> None:
    if np.any(w < 0):
        raise FileFormatError(path, "weights must be non-negative", field=name)
    err = np.abs(w.sum(axis=1, dtype=np.float64) - 1.0)
    if err.size and err.max() > WEIGHT_SUM_TOL:
        raise FileFormatError(path, f"rows must sum to 1 within {WEIGHT_SUM_TOL}; row "
                                    f"{int(err.argmax())} is off by {err.max():.3g}", field=name)


def load_character(folder: str | Path, dtype: torch.dtype = torch.float32,
                   device: torch.device | str | None = None) -> Character:
    """Read a subject folder (``studio-subject/1``, docs/subject-format.md) into a Character.

    Reads ``subject.yaml``, the template's ``v``/``f`` lines, ``skeleton.yaml`` and the three
    ``.npz`` files; texture files are not needed. Checks shapes, dtypes, index ranges and row
    normalisation; weight rows are then renormalised exactly.

    Raises:
        FileFormatError: naming the file and the field of the first problem found.
    """
    folder = Path(folder)
    ypath = folder / "subject.yaml"
    head = load_yaml(ypath)
    if not isinstance(head, Mapping):
        raise FileFormatError(ypath, "expected a mapping")
    if head.get("format") != FORMAT:
        raise FileFormatError(ypath, f"expected {FORMAT!r}, got {head.get('format')!r}",
                              field="format")
    if head.get("units") != "metres":
        raise FileFormatError(ypath, f"expected 'metres', got {head.get('units')!r}",
                              field="units")
    files = head.get("files")
    if not isinstance(files, Mapping):
        raise FileFormatError(ypath, "expected a mapping", field="files")
    paths = {}
    for key in _FILE_KEYS:
        nm = files.get(key)
        if not isinstance(nm, str) or not _PLAIN_NAME.match(nm) or ".." in nm:
            raise FileFormatError(ypath, f"expected a plain file name inside the folder, got "
                                         f"{nm!r}", field=f"files.{key}")
        paths[key] = folder / nm

    vertices, faces = read_obj(paths["template"])[:2]
    n = len(vertices)
    if n == 0 or len(faces) == 0:
        raise FileFormatError(paths["template"], "the template needs vertices and faces",
                              field="f")
    skeleton = SkeletonTensors.from_dict(load_yaml(paths["skeleton"]), paths["skeleton"],
                                         dtype=dtype, device=device)
    j, m = skeleton.n_joints, skeleton.n_landmarks
    sp, gp, rp = paths["skinning"], paths["graph"], paths["rigidity"]
    skin = read_npz(sp, ("vertex_weights", "node_weights"))
    graph = read_npz(gp, ("nodes", "edges", "vertex_node_indices", "vertex_node_weights",
                           "landmark_node"))
    rig = read_npz(rp, ("vertex_rigidity", "node_rigidity", "edge_weights"))
    nodes = _expect(gp, "nodes", graph["nodes"], (None, 3), "f")
    k = len(nodes)
    edges = _expect(gp, "edges", graph["edges"], (None, 2), "i")
    idx = _expect(gp, "vertex_node_indices", graph["vertex_node_indices"], (n, None), "i")
    w = _expect(gp, "vertex_node_weights", graph["vertex_node_weights"], idx.shape, "f")
    lm = _expect(gp, "landmark_node", graph["landmark_node"], (m,), "i")
    vsw = _expect(sp, "vertex_weights", skin["vertex_weights"], (n, j), "f")
    nsw = _expect(sp, "node_weights", skin["node_weights"], (k, j), "f")
    vr = _expect(rp, "vertex_rigidity", rig["vertex_rigidity"], (n,), "f")
    nr = _expect(rp, "node_rigidity", rig["node_rigidity"], (k,), "f")
    ew = _expect(rp, "edge_weights", rig["edge_weights"], (len(edges),), "f")
    for path, name, a, hi in ((gp, "edges", edges, k), (gp, "landmark_node", lm, k),
                              (gp, "vertex_node_indices", idx, k)):
        lo = -1 if name == "vertex_node_indices" else 0
        if a.size and (a.min() < lo or a.max() >= hi):
            raise FileFormatError(path, f"indices must lie in [{lo}, {hi - 1}]", field=name)
    if idx.shape[1] == 0 or np.any(idx[:, 0] < 0):
        raise FileFormatError(gp, "every vertex needs a node in column 0",
                              field="vertex_node_indices")
    if np.any((idx < 0) != (w == 0)):
        raise FileFormatError(gp, "weights must be 0 exactly where the index is -1",
                              field="vertex_node_weights")
    _check_rows(gp, "vertex_node_weights", w)
    _check_rows(sp, "vertex_weights", vsw)
    _check_rows(sp, "node_weights", nsw)
    counts = head.get("counts")
    if not isinstance(counts, Mapping):
        counts = {}
    for key, value in (("vertices", n), ("faces", len(faces)), ("nodes", k),
                       ("edges", len(edges)), ("joints", j), ("landmarks", m)):
        if key in counts and counts[key] != value:
            raise FileFormatError(ypath, f"says {counts[key]!r}, the files hold {value}",
                                  field=f"counts.{key}")
    character = Character.from_arrays(
        vertices=vertices, faces=faces, skeleton=skeleton, vertex_skin_weights=vsw,
        node_skin_weights=nsw, nodes=nodes, edges=edges, vertex_node_indices=idx,
        vertex_node_weights=w, landmark_node=lm, vertex_rigidity=vr, node_rigidity=nr,
        edge_weights=ew, name=str(head.get("name", folder.name)), dtype=dtype, device=device)
    character.extra = {key: head[key] for key in ("source", "frame", "labels", "graph")
                       if key in head}
    return character
