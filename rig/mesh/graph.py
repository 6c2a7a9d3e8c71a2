"""The embedded deformation graph of a template mesh (DeepCap Sec. 3.1, 3.3 and 4).

Construction (paper Sec. 4 plus docs/implementation-notes.md Sec. 2):

1. decimate the template to about ``K = n_nodes`` vertices (quadric decimation);
2. each decimated vertex snaps to the closest template vertex (Euclidean); that vertex is the node,
   ``nodes = vertices[node_vertex_index]``. Decimated vertices that snap to the same template
   vertex are merged; nodes are ordered by template vertex index;
3. node adjacency = the edges of the decimated mesh (undirected, stored once with ``k < l``). If
   the decimated mesh falls apart, its pieces are joined by the shortest node-to-node segment
   (``connect_components``) so that the ARAP term couples the whole graph;
4. ``r_k = radius_scale * max_{l in N(k)} d(k, l)`` with ``radius_scale = 1/2``, never below
   ``min_radius_edges`` mean template edge lengths (or hops);
5. ``w_ik = exp(-0.5 (d_ik / r_k)^2)`` for ``d_ik <= r_k``, else 0, normalised per vertex;
   ``d`` is the surface distance from node ``k`` to vertex ``i`` (see
   :class:`rig.mesh.triangle_mesh.DistanceSolver`: heat-method geodesics, about 1 % median error, by
   default). A vertex that no node reaches takes
   its nearest node (by the same distance, else Euclidean) with weight 1;
6. each vertex keeps at most ``max_nodes_per_vertex`` nodes (the largest weights, renormalised).

Per-vertex weights are stored sparse: ``vertex_node_indices (N, Kmax)`` int64 and
``vertex_node_weights (N, Kmax)`` float64, each row sorted by decreasing weight, padded with
index -1 and weight 0; ``Kmax`` is the largest number of nodes any vertex keeps.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Literal

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph
from scipy.spatial import cKDTree

from rig.errors import ConfigError, ShapeError, check_shape
from rig.mesh.triangle_mesh import DistanceSolver, decimate, edge_lengths, mesh_edges


@dataclass
class EmbeddedGraphConfig:
    """How :func:`build_embedded_graph` builds the graph."""

    n_nodes: int = 500
    """Target node count K: the template is decimated to about this many vertices."""
    weight_mode: Literal["geodesic", "edges", "hops"] = "geodesic"
    """Distance used for radii and weights: heat-method geodesics (falls back to ``'edges'``
    without potpourri3d), Dijkstra along template edges in metres, or edge hops."""
    max_nodes_per_vertex: int = 8
    """Most nodes one vertex keeps (the largest weights, renormalised)."""
    radius_scale: float = 0.5
    """Node radius ``r_k`` as a fraction of the largest distance from node k to its neighbours."""
    min_radius_edges: float = 3.0
    """Lower bound of every node radius in mean template edge lengths (in hops for ``'hops'``)."""
    heat_t_coef: float = 1.0
    """Heat-method time step in multiples of the squared mean edge length (potpourri3d's t_coef)."""
    decimation_aggressiveness: float = 7.0
    """fast-simplification ``agg``: 0 slow and careful .. 10 fast."""
    connect_components: bool = True
    """Join pieces of a split decimated mesh with the shortest node-to-node edge."""

    def validate(self) -> None:
        """Raise :class:`ConfigError` for values the builder cannot use."""
        if self.n_nodes < 4:
            raise ConfigError(f"n_nodes must be at least 4, got {self.n_nodes}")
        if self.weight_mode not in ("geodesic", "edges", "hops"):
            raise ConfigError(f"weight_mode must be 'geodesic', 'edges' or 'hops', "
                              f"got {self.weight_mode!r}")
        if self.max_nodes_per_vertex < 1:
            raise ConfigError("max_nodes_per_vertex must be at least 1")
        if not self.radius_scale > 0 or self.min_radius_edges < 0:
            raise ConfigError("radius_scale must be positive and min_radius_edges non-negative")


@dataclass
class EmbeddedGraph:
    """Embedded deformation graph of a template with N vertices and K nodes."""

    nodes: np.ndarray
    """``(K, 3)`` float64 node positions G (metres), ``= vertices[node_vertex_index]``."""
    node_vertex_index: np.ndarray
    """``(K,)`` int64 template vertex of each node."""
    edges: np.ndarray
    """``(E, 2)`` int64 undirected node adjacency, each edge once with ``k < l``."""
    vertex_node_indices: np.ndarray
    """``(N, Kmax)`` int64 nodes influencing each vertex, by decreasing weight; -1 pads."""
    vertex_node_weights: np.ndarray
    """``(N, Kmax)`` float64 weights w_ik matching ``vertex_node_indices``; rows sum to 1;
    0 pads."""
    node_radius: np.ndarray | None = None
    """``(K,)`` float64 influence radius r_k (metres, or hops for ``'hops-dijkstra'``)."""
    distance_method: str = ""
    """``'geodesic-heat'``, ``'edges-dijkstra'``, ``'hops-dijkstra'`` or ``''`` when unknown."""
    extra: dict = field(default_factory=dict)
    """Construction facts worth keeping (e.g. how many vertices needed the nearest-node
    fallback)."""

    @property
    def n_nodes(self) -> int:
        return len(self.nodes)

    @property
    def n_vertices(self) -> int:
        return len(self.vertex_node_indices)

    @property
    def n_edges(self) -> int:
        return len(self.edges)

    def strongest_node(self) -> np.ndarray:
        """``(N,)`` the node with the largest weight for each vertex."""
        return self.vertex_node_indices[:, 0].copy()

    def weight_matrix(self) -> sparse.csr_matrix:
        """Sparse ``(N, K)`` matrix of the weights w_ik."""
        valid = self.vertex_node_indices >= 0
        rows = np.nonzero(valid)[0]
        return sparse.csr_matrix(
            (self.vertex_node_weights[valid], (rows, self.vertex_node_indices[valid])),
            shape=(self.n_vertices, self.n_nodes))

    def adjacency(self) -> sparse.csr_matrix:
        """Symmetric sparse ``(K, K)`` 0/1 node adjacency (both directions of every edge)."""
        k, e = self.n_nodes, self.edges
        a = sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(k, k))
        return (a + a.T).tocsr()

    def neighbours(self) -> list[np.ndarray]:
        """``N_n(k)`` for every node: sorted neighbour indices."""
        a = self.adjacency()
        return [a.indices[a.indptr[k]:a.indptr[k + 1]].copy() for k in range(self.n_nodes)]


# ----------------------------------------------------------------------------------------------
def build_embedded_graph(vertices: np.ndarray, faces: np.ndarray,
                         config: EmbeddedGraphConfig | None = None) -> EmbeddedGraph:
    """Build the embedded deformation graph of a template mesh.

    Args:
        vertices: ``(N, 3)`` template vertices (metres), in the canonical vertex order.
        faces: ``(T, 3)`` template triangles.
        config: see :class:`EmbeddedGraphConfig`.
    Returns:
        the graph; ``extra`` holds ``n_fallback_vertices`` (vertices no node reached),
        ``n_truncated_vertices`` (vertices that had more than ``max_nodes_per_vertex`` nodes) and
        ``n_repair_edges`` (edges added to join pieces).
    """
    config = config or EmbeddedGraphConfig()
    config.validate()
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    check_shape(vertices, (None, 3), "vertices")
    check_shape(faces, (None, 3), "faces")
    if len(faces) == 0:
        raise ShapeError("the template has no faces")
    faces = faces.astype(np.int64)

    dec_v, dec_f = decimate(vertices, faces, config.n_nodes,
                            aggressiveness=config.decimation_aggressiveness)
    referenced = np.unique(faces)
    _, snap = cKDTree(vertices[referenced]).query(dec_v)
    node_vertex_index, inverse = np.unique(referenced[snap], return_inverse=True)
    nodes = vertices[node_vertex_index]
    edges = mesh_edges(inverse.reshape(-1)[dec_f])
    n_repair = 0
    if config.connect_components:
        edges, n_repair = _connect_pieces(nodes, edges)

    solver = DistanceSolver(vertices, faces, mode=config.weight_mode,
                            heat_t_coef=config.heat_t_coef)
    hops = solver.method == "hops-dijkstra"
    unit = 1.0 if hops else float(edge_lengths(vertices, mesh_edges(faces)).mean())
    rows_k, cols_i, vals_w, radius, best_d, best_k = _node_weights(
        solver, nodes, node_vertex_index, edges, config, r_min=config.min_radius_edges * unit)

    idx, w, n_fallback, n_trunc = _pack_weights(
        rows_k, cols_i, vals_w, best_d, best_k, vertices, nodes, config.max_nodes_per_vertex)
    return EmbeddedGraph(
        nodes=nodes, node_vertex_index=node_vertex_index.astype(np.int64), edges=edges,
        vertex_node_indices=idx, vertex_node_weights=w, node_radius=radius,
        distance_method=solver.method,
        extra={"n_fallback_vertices": n_fallback, "n_truncated_vertices": n_trunc,
               "n_repair_edges": n_repair},
    )


def _connect_pieces(nodes: np.ndarray, edges: np.ndarray) -> tuple[np.ndarray, int]:
    """Join the pieces of the node graph by shortest segments until it is connected."""
    k = len(nodes)
    added = 0
    while True:
        a = sparse.coo_matrix((np.ones(len(edges)), (edges[:, 0], edges[:, 1])), shape=(k, k))
        count, labels = csgraph.connected_components(a, directed=False)
        if count <= 1:
            return edges, added
        inside = np.nonzero(labels == labels[0])[0]
        outside = np.nonzero(labels != labels[0])[0]
        d, j = cKDTree(nodes[outside]).query(nodes[inside])
        best = int(np.argmin(d))
        pair = np.sort([inside[best], outside[j[best]]])
        edges = np.unique(np.vstack([edges, pair[None, :]]), axis=0)
        added += 1


def _node_weights(solver: DistanceSolver, nodes, node_vertex_index, edges, config, r_min):
    """Stream distance rows per node: radii, (node, vertex, weight) entries, nearest node."""
    n, k = solver.n_vertices, len(nodes)
    nbrs: list[list[int]] = [[] for _ in range(k)]
    for a, b in edges:
        nbrs[a].append(b)
        nbrs[b].append(a)
    radius = np.empty(k, dtype=np.float64)
    best_d = np.full(n, np.inf)
    best_k = np.full(n, -1, dtype=np.int64)
    rows_k, cols_i, vals_w = [], [], []
    batch = 64
    for start in range(0, k, batch):
        block = solver.rows(node_vertex_index[start:start + batch])  # (b, N)
        for r, row in enumerate(block):
            kk = start + r
            nb = np.asarray(nbrs[kk], dtype=np.int64)
            if nb.size:
                d_nb = row[node_vertex_index[nb]]
                # repair edges join pieces with no surface path: use the straight segment
                eu = np.linalg.norm(nodes[nb] - nodes[kk], axis=1)
                d_nb = np.where(np.isfinite(d_nb), d_nb, eu)
                r_k = config.radius_scale * float(d_nb.max())
            else:
                finite = row[np.isfinite(row)]
                r_k = float(finite.max()) if finite.size else 0.0
            r_k = max(r_k, r_min, 1e-12)
            radius[kk] = r_k
            inside = np.nonzero(row <= r_k)[0]
            rows_k.append(np.full(len(inside), kk, dtype=np.int64))
            cols_i.append(inside)
            vals_w.append(np.exp(-0.5 * (row[inside] / r_k) ** 2))
            closer = row < best_d  # strict: ties keep the lower node index
            best_d[closer] = row[closer]
            best_k[closer] = kk
    return (np.concatenate(rows_k), np.concatenate(cols_i), np.concatenate(vals_w), radius,
            best_d, best_k)


def _pack_weights(rows_k, cols_i, vals_w, best_d, best_k, vertices, nodes, max_per_vertex):
    """Sparse entries -> padded (N, Kmax) index/weight arrays sorted by decreasing weight."""
    n = len(vertices)
    covered = np.zeros(n, dtype=bool)
    covered[cols_i] = True
    missing = np.nonzero(~covered)[0]
    if missing.size:
        fb_k = best_k[missing].copy()
        far = ~np.isfinite(best_d[missing])
        if np.any(far):
            _, fb_k[far] = cKDTree(nodes).query(vertices[missing[far]])
        rows_k = np.concatenate([rows_k, fb_k])
        cols_i = np.concatenate([cols_i, missing])
        vals_w = np.concatenate([vals_w, np.ones(len(missing))])
    order = np.lexsort((rows_k, -vals_w, cols_i))
    rows_k, cols_i, vals_w = rows_k[order], cols_i[order], vals_w[order]
    counts = np.bincount(cols_i, minlength=n)
    first = np.concatenate([[0], np.cumsum(counts)[:-1]])
    rank = np.arange(len(cols_i)) - first[cols_i]
    keep = rank < max_per_vertex
    width = int(min(max_per_vertex, counts.max()))
    idx = np.full((n, width), -1, dtype=np.int64)
    w = np.zeros((n, width), dtype=np.float64)
    idx[cols_i[keep], rank[keep]] = rows_k[keep]
    w[cols_i[keep], rank[keep]] = vals_w[keep]
    w /= w.sum(axis=1, keepdims=True)
    return idx, w, int(missing.size), int(np.sum(counts > max_per_vertex))


# ----------------------------------------------------------------------------------------------
def attach_landmarks(graph: EmbeddedGraph, landmarks: np.ndarray) -> np.ndarray:
    """The closest graph node (Euclidean, canonical pose) of each landmark (paper Eq. 12).

    Args:
        graph: the embedded graph.
        landmarks: ``(M, 3)`` canonical landmark positions (metres).
    Returns:
        ``(M,)`` int64 node index g of each landmark; its weight ``w_mg`` is 1.
    """
    landmarks = np.asarray(landmarks, dtype=np.float64)
    check_shape(landmarks, (None, 3), "landmarks")
    if len(landmarks) == 0:
        return np.zeros(0, dtype=np.int64)
    _, idx = cKDTree(graph.nodes).query(landmarks)
    return np.asarray(idx, dtype=np.int64)


def node_skin_weights(graph: EmbeddedGraph, vertex_skin_weights: np.ndarray) -> np.ndarray:
    """Skinning weights of the nodes ``(K, J)``: those of each node's template vertex.

    Args:
        vertex_skin_weights: ``(N, J)`` per-vertex skinning weights.
    """
    vertex_skin_weights = np.asarray(vertex_skin_weights)
    check_shape(vertex_skin_weights, (graph.n_vertices, None), "vertex_skin_weights")
    return vertex_skin_weights[graph.node_vertex_index].copy()
