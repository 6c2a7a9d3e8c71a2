"""Triangle-mesh utilities: edges, components, closedness, graph Laplacian, decimation, distances,
normals, stats.

Meshes are plain arrays: ``vertices (N, 3)`` float metres and ``faces (T, 3)`` int vertex indices,
counter-clockwise seen from outside. Nothing here reorders the vertices of its input unless it says
so and returns the index map.

Distances on the surface (:class:`DistanceSolver`):

- ``'geodesic'``: heat method (Crane et al. 2013) via potpourri3d with the intrinsic-Delaunay
  ("robust") Laplacian. On icospheres against exact great-circle distances: about 1 % median and
  2-3 % p95 relative error (642-10k vertices), worst near the source.
- ``'edges'``: Dijkstra along mesh edges (scipy.sparse.csgraph). Exact shortest paths in the edge
  graph, but paths zig-zag: on the same spheres about 6.5 % median and 13 % p95 too long.
- ``'hops'``: Dijkstra with every edge of length 1 (number of edges on the shortest path).

Vertices in another connected component than the source get ``inf`` in every mode.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from typing import Literal

import numpy as np
from scipy import sparse
from scipy.sparse import csgraph

from rig.errors import ConfigError, ShapeError, check_shape

DistanceMode = Literal["geodesic", "edges", "hops"]


def _mesh_arrays(vertices, faces) -> tuple[np.ndarray, np.ndarray]:
    vertices = np.asarray(vertices, dtype=np.float64)
    faces = np.asarray(faces)
    check_shape(vertices, (None, 3), "vertices")
    check_shape(faces, (None, 3), "faces")
    if faces.size and not np.issubdtype(faces.dtype, np.integer):
        raise ShapeError(f"faces must be integer indices, got dtype {faces.dtype}")
    faces = faces.astype(np.int64, copy=False)
    if faces.size and (faces.min() < 0 or faces.max() >= len(vertices)):
        raise ShapeError(f"faces index vertices 0..{len(vertices) - 1}, got range "
                         f"{faces.min()}..{faces.max()}")
    return vertices, faces


# ----------------------------------------------------------------------------------------------
# topology
def mesh_edges(faces: np.ndarray) -> np.ndarray:
    """Unique undirected edges ``(E, 2)`` int64 of a triangle mesh, each row ``i < j``, sorted."""
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])  # (3T, 2)
    e = np.sort(e, axis=1)
    e = e[e[:, 0] != e[:, 1]]
    return np.unique(e, axis=0).reshape(-1, 2)


def edge_lengths(vertices: np.ndarray, edges: np.ndarray) -> np.ndarray:
    """Euclidean lengths ``(E,)`` of ``edges (E, 2)`` over ``vertices (N, 3)``."""
    vertices = np.asarray(vertices, dtype=np.float64)
    edges = np.asarray(edges, dtype=np.int64).reshape(-1, 2)
    return np.linalg.norm(vertices[edges[:, 0]] - vertices[edges[:, 1]], axis=1)


def edge_graph(vertices: np.ndarray, faces: np.ndarray, *, hops: bool = False) -> sparse.csr_matrix:
    """Symmetric sparse ``(N, N)`` adjacency of the mesh edges, valued by length (or 1 for hops)."""
    vertices, faces = _mesh_arrays(vertices, faces)
    n = len(vertices)
    e = mesh_edges(faces)
    w = np.ones(len(e)) if hops else edge_lengths(vertices, e)
    # csgraph treats explicit zeros as missing edges; coincident vertices get a tiny length instead
    w = np.maximum(w, 1e-300)
    a = sparse.coo_matrix((w, (e[:, 0], e[:, 1])), shape=(n, n))
    return (a + a.T).tocsr()


def mesh_laplacian(n_vertices: int, faces: np.ndarray) -> sparse.csr_matrix:
    """Uniform graph Laplacian ``(N, N)`` of the mesh edges: degree minus adjacency (each edge
    once, whatever its length)."""
    e = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])
    a = sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_vertices,) * 2)
    a = ((a + a.T) > 0).astype(np.float64).tocsr()
    return (sparse.diags(np.asarray(a.sum(axis=1)).ravel()) - a).tocsr()


def connected_components(n_vertices: int, faces: np.ndarray) -> tuple[int, np.ndarray]:
    """Connected components through shared face vertices: ``(count, labels (N,))``.

    Vertices referenced by no face are components of their own.
    """
    e = mesh_edges(faces)
    a = sparse.coo_matrix((np.ones(len(e)), (e[:, 0], e[:, 1])), shape=(n_vertices, n_vertices))
    count, labels = csgraph.connected_components(a, directed=False)
    return int(count), labels.astype(np.int64)


def remove_unreferenced(vertices: np.ndarray, faces: np.ndarray
                        ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Drop vertices that no face uses, keeping the order of the rest.

    Returns ``(vertices (N', 3), faces (T, 3), kept (N',))`` with ``kept`` the original index of
    every remaining vertex.
    """
    vertices, faces = _mesh_arrays(vertices, faces)
    kept = np.unique(faces)
    remap = np.full(len(vertices), -1, dtype=np.int64)
    remap[kept] = np.arange(len(kept))
    return vertices[kept], remap[faces], kept


def largest_component(vertices: np.ndarray, faces: np.ndarray
                      ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Keep the connected piece with the most faces (decimators can split a mesh into pieces).

    Returns ``(vertices (N', 3), faces (T', 3), kept (N',))``; vertex and face order are kept.
    """
    vertices, faces = _mesh_arrays(vertices, faces)
    if len(faces) == 0:
        return vertices[:0], faces, np.zeros(0, dtype=np.int64)
    _, labels = connected_components(len(vertices), faces)
    face_label = labels[faces[:, 0]]
    best = np.argmax(np.bincount(face_label))
    return remove_unreferenced(vertices, faces[face_label == best])


@dataclass(frozen=True)
class Closedness:
    """Topology report of a triangle mesh (see :func:`closedness`)."""

    n_boundary_edges: int
    """Edges used by exactly one face (holes)."""
    n_nonmanifold_edges: int
    """Edges used by three or more faces."""
    n_misoriented_edges: int
    """Manifold edges whose two faces traverse them in the same direction."""
    n_components: int
    """Connected pieces (through shared vertices) among the referenced vertices."""
    euler_characteristic: int
    """V - E + F over the referenced vertices (2 per closed sphere-like piece)."""

    @property
    def is_closed(self) -> bool:
        """Watertight: no holes, every edge shared by exactly two consistently oriented faces."""
        return (self.n_boundary_edges == 0 and self.n_nonmanifold_edges == 0
                and self.n_misoriented_edges == 0)


def closedness(faces: np.ndarray) -> Closedness:
    """Boundary, non-manifold and orientation counts of ``faces (T, 3)``."""
    faces = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    directed = np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]])  # (3T, 2)
    undirected, inverse, counts = np.unique(np.sort(directed, axis=1), axis=0,
                                            return_inverse=True, return_counts=True)
    # a consistently oriented manifold edge is traversed once each way by its two faces
    forward = np.bincount(inverse.reshape(-1), weights=directed[:, 0] < directed[:, 1],
                          minlength=len(undirected))
    n_mis = int(np.sum((counts == 2) & (forward != 1)))
    used = np.unique(faces)
    remap = np.full(int(used.max()) + 1 if used.size else 0, -1, dtype=np.int64)
    remap[used] = np.arange(len(used))
    n_comp = connected_components(len(used), remap[faces])[0] if used.size else 0
    return Closedness(
        n_boundary_edges=int(np.sum(counts == 1)),
        n_nonmanifold_edges=int(np.sum(counts >= 3)),
        n_misoriented_edges=n_mis,
        n_components=n_comp,
        euler_characteristic=int(len(used) - len(undirected) + len(faces)),
    )


def is_closed(faces: np.ndarray) -> bool:
    """True when the mesh is watertight and consistently oriented (see :class:`Closedness`)."""
    return closedness(faces).is_closed


# ----------------------------------------------------------------------------------------------
# decimation
def decimate(vertices: np.ndarray, faces: np.ndarray, n_vertices: int, *,
             aggressiveness: float = 7.0, max_rounds: int = 4
             ) -> tuple[np.ndarray, np.ndarray]:
    """Quadric decimation (fast-simplification) to about ``n_vertices`` vertices.

    The face target is re-aimed from the vertex count each round actually reached (up to
    ``max_rounds``), and the round closest to ``n_vertices`` is kept. Unreferenced vertices are
    dropped. The output may have several pieces: see :func:`largest_component`.

    Args:
        vertices: ``(N, 3)`` positions.
        faces: ``(T, 3)`` triangles.
        n_vertices: target vertex count.
        aggressiveness: fast-simplification's ``agg`` (0 slow and careful .. 10 fast).
    Returns:
        ``(vertices (N', 3) float64, faces (T', 3) int64)``; the input itself when it already has
        at most ``n_vertices`` vertices.
    """
    import fast_simplification

    vertices, faces = _mesh_arrays(vertices, faces)
    if n_vertices < 4:
        raise ConfigError(f"decimation target must be at least 4 vertices, got {n_vertices}")
    v0, f0, _ = remove_unreferenced(vertices, faces)
    if len(v0) <= n_vertices:
        return v0, f0
    target_faces = n_vertices * len(f0) / len(v0)
    best: tuple[np.ndarray, np.ndarray] | None = None
    for _ in range(max_rounds):
        count = int(np.clip(round(target_faces), 4, len(f0) - 1))
        pv, pf = fast_simplification.simplify(v0, f0.astype(np.int32), target_count=count,
                                              agg=aggressiveness)
        pv, pf, _ = remove_unreferenced(pv, np.asarray(pf, dtype=np.int64))
        if best is None or abs(len(pv) - n_vertices) < abs(len(best[0]) - n_vertices):
            best = (pv, pf)
        if abs(len(pv) - n_vertices) <= max(1, 0.01 * n_vertices) or len(pv) == 0:
            break
        target_faces *= n_vertices / max(len(pv), 1)
    assert best is not None
    return best


# ----------------------------------------------------------------------------------------------
# distances
class DistanceSolver:
    """Distances on a mesh surface from chosen source vertices to every vertex.

    Build once per mesh (the heat method factorises two sparse matrices), then call
    :meth:`rows` for as many sources as needed. ``method`` names what is actually used:
    ``'geodesic-heat'``, ``'edges-dijkstra'`` or ``'hops-dijkstra'``. The geodesic mode falls back
    to ``'edges-dijkstra'`` with a warning when potpourri3d is missing or rejects the mesh.
    """

    def __init__(self, vertices: np.ndarray, faces: np.ndarray, *,
                 mode: DistanceMode = "geodesic", heat_t_coef: float = 1.0) -> None:
        if mode not in ("geodesic", "edges", "hops"):
            raise ConfigError(f"distance mode must be 'geodesic', 'edges' or 'hops', got {mode!r}")
        self.vertices, self.faces = _mesh_arrays(vertices, faces)
        n = len(self.vertices)
        _, self._labels = connected_components(n, self.faces)
        self._heat = None
        if mode == "geodesic":
            # the heat solver only knows referenced vertices (it also drops trailing stray ones)
            cv, cf, self._kept = remove_unreferenced(self.vertices, self.faces)
            self._compact = np.full(n, -1, dtype=np.int64)
            self._compact[self._kept] = np.arange(len(self._kept))
            self._heat = _heat_solver(cv, cf, heat_t_coef)
        if self._heat is not None:
            self.method = "geodesic-heat"
            self._graph = None
        else:
            self.method = "hops-dijkstra" if mode == "hops" else "edges-dijkstra"
            self._graph = edge_graph(self.vertices, self.faces, hops=mode == "hops")

    @property
    def n_vertices(self) -> int:
        return len(self.vertices)

    def rows(self, sources: np.ndarray) -> np.ndarray:
        """Distances ``(S, N)`` float64 from ``sources (S,)``; ``inf`` in other components."""
        src = np.asarray(sources, dtype=np.int64).reshape(-1)
        n = self.n_vertices
        if src.size and (src.min() < 0 or src.max() >= n):
            raise ShapeError(f"sources must index vertices 0..{n - 1}")
        if self._heat is None:
            rows = csgraph.dijkstra(self._graph, directed=False, indices=src)
            return np.asarray(rows, dtype=np.float64).reshape(len(src), n)
        rows = np.full((len(src), n), np.inf, dtype=np.float64)
        for r, s in enumerate(src):
            if self._compact[s] >= 0:
                rows[r, self._kept] = self._heat.compute_distance(int(self._compact[s]))
        # heat distances are only meaningful inside the source's own piece of the mesh
        rows[self._labels[None, :] != self._labels[src][:, None]] = np.inf
        rows[np.arange(len(src)), src] = 0.0
        return rows


def _heat_solver(vertices: np.ndarray, faces: np.ndarray, t_coef: float):
    try:
        import potpourri3d
    except ImportError:
        warnings.warn("potpourri3d is not installed: geodesic distances fall back to Dijkstra "
                      "along edges (about 6 % longer)", stacklevel=3)
        return None
    try:
        return potpourri3d.MeshHeatMethodDistanceSolver(vertices, faces, t_coef=t_coef,
                                                        use_robust=True)
    except (RuntimeError, ValueError) as err:
        warnings.warn(f"heat method rejected the mesh ({err}): geodesic distances fall back to "
                      "Dijkstra along edges", stacklevel=3)
        return None


def distance_matrix(vertices: np.ndarray, faces: np.ndarray, sources: np.ndarray, *,
                    mode: DistanceMode = "geodesic", heat_t_coef: float = 1.0) -> np.ndarray:
    """Dense ``(S, N)`` distances from ``sources (S,)`` to all vertices; see DistanceSolver."""
    return DistanceSolver(vertices, faces, mode=mode, heat_t_coef=heat_t_coef).rows(sources)


# ----------------------------------------------------------------------------------------------
# geometry
def face_areas(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Triangle areas ``(T,)`` in square metres."""
    vertices, faces = _mesh_arrays(vertices, faces)
    tri = vertices[faces]  # (T, 3, 3)
    return 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)


def vertex_normals(vertices: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """Area-weighted unit vertex normals ``(N, 3)``; zero vectors for vertices in no face.

    Outward for counter-clockwise faces.
    """
    vertices, faces = _mesh_arrays(vertices, faces)
    tri = vertices[faces]  # (T, 3, 3)
    fn = np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # (T, 3), length = 2 area
    vn = np.zeros_like(vertices)
    for c in range(3):
        np.add.at(vn, faces[:, c], fn)
    norm = np.linalg.norm(vn, axis=1, keepdims=True)
    return np.divide(vn, norm, out=np.zeros_like(vn), where=norm > 0)


@dataclass(frozen=True)
class UniformityStats:
    """How evenly a mesh is tessellated (the DeepCap template is remeshed to near-uniform)."""

    edge_length_mean_m: float
    """Mean edge length."""
    edge_length_std_m: float
    """Standard deviation of the edge lengths."""
    edge_length_cv: float
    """Coefficient of variation std / mean of the edge lengths (0 for a perfectly even mesh)."""
    edge_length_min_m: float
    """Shortest edge."""
    edge_length_max_m: float
    """Longest edge."""
    face_area_cv: float
    """Coefficient of variation of the triangle areas."""
    min_angle_deg_p5: float
    """5th percentile over faces of the smallest angle of each triangle (60 is equilateral)."""
    n_degenerate_faces: int
    """Faces with a repeated vertex or zero area."""


def uniformity_stats(vertices: np.ndarray, faces: np.ndarray) -> UniformityStats:
    """Edge-length, area and angle statistics of a triangle mesh."""
    vertices, faces = _mesh_arrays(vertices, faces)
    if len(faces) == 0:
        raise ShapeError("uniformity_stats needs at least one face")
    lengths = edge_lengths(vertices, mesh_edges(faces))
    areas = face_areas(vertices, faces)
    tri = vertices[faces]  # (T, 3, 3)
    angles = []
    for c in range(3):
        a = tri[:, (c + 1) % 3] - tri[:, c]
        b = tri[:, (c + 2) % 3] - tri[:, c]
        na, nb = np.linalg.norm(a, axis=1), np.linalg.norm(b, axis=1)
        cos = np.einsum("ij,ij->i", a, b) / np.maximum(na * nb, 1e-300)
        angles.append(np.degrees(np.arccos(np.clip(cos, -1.0, 1.0))))
    min_angle = np.min(np.stack(angles, axis=1), axis=1)  # (T,)
    repeated = ((faces[:, 0] == faces[:, 1]) | (faces[:, 1] == faces[:, 2])
                | (faces[:, 2] == faces[:, 0]))
    mean = float(lengths.mean()) if lengths.size else 0.0
    return UniformityStats(
        edge_length_mean_m=mean,
        edge_length_std_m=float(lengths.std()) if lengths.size else 0.0,
        edge_length_cv=float(lengths.std() / mean) if mean > 0 else 0.0,
        edge_length_min_m=float(lengths.min()) if lengths.size else 0.0,
        edge_length_max_m=float(lengths.max()) if lengths.size else 0.0,
        face_area_cv=float(areas.std() / areas.mean()) if areas.mean() > 0 else 0.0,
        min_angle_deg_p5=float(np.percentile(min_angle, 5)),
        n_degenerate_faces=int(np.sum(repeated | (areas <= 0))),
    )
