"""Per-vertex rigidity from clothing labels and the ARAP edge weights of the graph.

DeepCap (Sec. 3.1, Eq. 13) segments the template into non-rigidity classes with per-vertex
rigidity ``s_i`` and weights the ARAP term of graph edge (k, l) by ``u_kl``, "the average of all
per-vertex rigidity weights s_i for all vertices which are connected to node k or l". The default
class values are those of the original lab's public conventions (docs/implementation-notes.md Sec. 2):
loose cloth 10, pants 15, scarf and socks 50, skin, face and shoes 200 (larger is stiffer).

Which vertices are "connected" to a node (``mode``):

- ``'connected'`` (default, the paper's wording): every vertex with a non-zero weight ``w_ik``;
  node rigidity is their plain mean and ``u_kl`` the plain mean over the union of the vertices of
  k and l (a vertex attached to both counts once);
- ``'weighted'``: means weighted by ``w_ik`` (``u_kl`` sums the weights of both nodes);
- ``'strongest'``: only the vertices whose strongest node is k (disjoint cells, so ``u_kl`` is the
  mean over both cells). A node that is no vertex's strongest node uses its ``'connected'`` value.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy import sparse

from rig.errors import ConfigError, ShapeError, check_shape
from rig.mesh.graph import EmbeddedGraph

RigidityMode = Literal["connected", "weighted", "strongest"]

DEFAULT_RIGIDITY: dict[str, float] = {
    "skin": 200.0,
    "face": 200.0,
    "shoes": 200.0,
    "pants": 15.0,
    "loose_cloth": 10.0,
    "scarf": 50.0,
    "socks": 50.0,
}
"""Rigidity per clothing label (docs/implementation-notes.md Sec. 2); label index = position in this order."""


@dataclass(frozen=True)
class RigidityTable:
    """Ordered clothing labels and their rigidity; a vertex label is an index into ``names``."""

    names: tuple[str, ...]
    """Label names; ``vertex_labels`` hold indices into this tuple."""
    rigidity: tuple[float, ...]
    """Rigidity ``s`` of each label (positive; larger is stiffer)."""

    def __post_init__(self) -> None:
        if len(self.names) != len(self.rigidity) or not self.names:
            raise ConfigError("a rigidity table needs one rigidity per label and at least one "
                              "label")
        if len(set(self.names)) != len(self.names):
            raise ConfigError(f"rigidity table labels must be unique, got {list(self.names)}")
        if any(not isinstance(n, str) or not n for n in self.names):
            raise ConfigError("rigidity table labels must be non-empty strings")
        if not all(np.isfinite(r) and r > 0 for r in self.rigidity):
            raise ConfigError(f"rigidity values must be positive and finite, got {self.rigidity}")

    @classmethod
    def from_mapping(cls, table: Mapping[str, float]) -> RigidityTable:
        """A table from ``{label: rigidity}``, keeping the mapping's order."""
        return cls(tuple(table), tuple(float(v) for v in table.values()))

    @classmethod
    def default(cls) -> RigidityTable:
        """The default clothing classes (:data:`DEFAULT_RIGIDITY`)."""
        return cls.from_mapping(DEFAULT_RIGIDITY)

    def as_dict(self) -> dict[str, float]:
        return dict(zip(self.names, self.rigidity, strict=True))

    def index(self, name: str) -> int:
        """Label index of ``name``; :class:`ConfigError` naming the known labels otherwise."""
        try:
            return self.names.index(name)
        except ValueError:
            raise ConfigError(f"unknown clothing label {name!r}; "
                              f"known: {list(self.names)}") from None

    def labels(self, names: Sequence[str]) -> np.ndarray:
        """``(N,)`` int64 label indices of per-vertex label names."""
        lookup = {n: i for i, n in enumerate(self.names)}
        try:
            return np.array([lookup[n] for n in names], dtype=np.int64)
        except KeyError as err:
            raise ConfigError(f"unknown clothing label {err.args[0]!r}; "
                              f"known: {list(self.names)}") from None


def vertex_rigidity(labels: np.ndarray, table: RigidityTable | None = None) -> np.ndarray:
    """Per-vertex rigidity ``s_i`` ``(N,)`` float64 from label indices ``(N,)``."""
    table = table or RigidityTable.default()
    labels = np.asarray(labels)
    check_shape(labels, (None,), "labels")
    if labels.size and (not np.issubdtype(labels.dtype, np.integer) or labels.min() < 0
                        or labels.max() >= len(table.names)):
        raise ShapeError(f"labels must be integers in 0..{len(table.names) - 1}")
    return np.asarray(table.rigidity, dtype=np.float64)[labels.astype(np.int64)]


def _incidence(graph: EmbeddedGraph, mode: RigidityMode) -> sparse.csr_matrix:
    """``(K, N)`` node-to-vertex incidence used for averaging."""
    n, k = graph.n_vertices, graph.n_nodes
    idx, w = graph.vertex_node_indices, graph.vertex_node_weights
    valid = (idx >= 0) & (w > 0)
    if mode == "strongest":
        rows, cols, vals = idx[:, 0], np.arange(n), np.ones(n)
    elif mode in ("connected", "weighted"):
        cols = np.nonzero(valid)[0]
        rows = idx[valid]
        vals = np.ones(len(rows)) if mode == "connected" else w[valid]
    else:
        raise ConfigError(f"rigidity mode must be 'connected', 'weighted' or 'strongest', "
                          f"got {mode!r}")
    return sparse.csr_matrix((vals, (rows, cols)), shape=(k, n))


def _check(graph: EmbeddedGraph, s: np.ndarray) -> np.ndarray:
    s = np.asarray(s, dtype=np.float64)
    check_shape(s, (graph.n_vertices,), "vertex_rigidity")
    return s


def node_rigidity(graph: EmbeddedGraph, vertex_rigidity: np.ndarray,
                  mode: RigidityMode = "connected") -> np.ndarray:
    """Rigidity of each node ``(K,)``: the mean of ``s_i`` over its vertices (see module doc).

    A node no vertex is attached to (possible only after truncation to ``max_nodes_per_vertex``)
    takes the rigidity of its own template vertex.
    """
    s = _check(graph, vertex_rigidity)
    a = _incidence(graph, mode)
    total, count = a @ s, np.asarray(a.sum(axis=1)).ravel()
    if mode == "strongest":
        fb = _incidence(graph, "connected")
        total = np.where(count > 0, total, fb @ s)
        count = np.where(count > 0, count, np.asarray(fb.sum(axis=1)).ravel())
    own = s[graph.node_vertex_index]
    return np.divide(total, count, out=own.copy(), where=count > 0)


def edge_weights(graph: EmbeddedGraph, vertex_rigidity: np.ndarray,
                 mode: RigidityMode = "connected") -> np.ndarray:
    """ARAP weights ``u_kl`` ``(E,)`` of ``graph.edges``: mean ``s_i`` over the vertices of k or
    l (see the module doc for ``mode``)."""
    s = _check(graph, vertex_rigidity)
    a = _incidence(graph, mode)
    k, l = graph.edges[:, 0], graph.edges[:, 1]
    total_n, count_n = a @ s, np.asarray(a.sum(axis=1)).ravel()
    if mode == "strongest":
        fb = _incidence(graph, "connected")
        empty = count_n == 0
        total_n = np.where(empty, fb @ s, total_n)
        count_n = np.where(empty, np.asarray(fb.sum(axis=1)).ravel(), count_n)
    total = total_n[k] + total_n[l]
    count = count_n[k] + count_n[l]
    if mode == "connected":
        # union, not sum: vertices attached to both nodes count once
        both = a[k].multiply(a[l])  # (E, N) 1 where a vertex is attached to k and l
        total = total - both @ s
        count = count - np.asarray(both.sum(axis=1)).ravel()
    own = 0.5 * (s[graph.node_vertex_index[k]] + s[graph.node_vertex_index[l]])
    return np.divide(total, count, out=own, where=count > 0)
