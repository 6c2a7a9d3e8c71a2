"""Embedded deformation graph and rigidity against independent reference implementations."""

from __future__ import annotations

import heapq

import numpy as np
import pytest
import trimesh
from scipy.sparse import csgraph

from rig.errors import ConfigError
from rig.mesh.graph import (
    EmbeddedGraphConfig,
    attach_landmarks,
    build_embedded_graph,
    node_skin_weights,
)
from rig.mesh.rigidity import (
    DEFAULT_RIGIDITY,
    RigidityTable,
    edge_weights,
    node_rigidity,
    vertex_rigidity,
)
from rig.mesh.triangle_mesh import closedness, edge_lengths, mesh_edges

EXACT_TOL = 1e-12
"""Same formula, same distances, different code: only float rounding differs."""
GEODESIC_L1_MEDIAN_TOL = 0.01
"""Median per-vertex L1 distance between heat-method weights and weights from exact sphere
geodesics: measured 0.001 (heat distances are ~1 % off; rows differ only near radius cut-offs)."""
GEODESIC_L1_P95_TOL = 0.05
"""... measured 0.015 at the 95th percentile."""


def capsule(radius=0.2, height=1.4, n_theta=32, n_s=56):
    """A closed, evenly tessellated capsule along z (rings of equal arc-length spacing)."""
    length = np.pi * radius + height
    s = np.linspace(0.0, length, n_s + 1)[1:-1]
    q = np.pi * radius / 2
    rho = np.where(s < q, radius * np.sin(s / radius),
                   np.where(s > length - q, radius * np.sin((length - s) / radius), radius))
    z = np.where(s < q, -height / 2 - radius * np.cos(s / radius),
                 np.where(s > length - q, height / 2 + radius * np.cos((length - s) / radius),
                          -height / 2 + (s - q)))
    th = np.linspace(0.0, 2 * np.pi, n_theta, endpoint=False)
    ring = np.stack([rho[:, None] * np.cos(th), rho[:, None] * np.sin(th),
                     np.broadcast_to(z[:, None], (len(s), n_theta))], axis=-1).reshape(-1, 3)
    v = np.vstack([[0.0, 0.0, -height / 2 - radius], ring, [0.0, 0.0, height / 2 + radius]])
    n_rings, top = len(s), len(v) - 1

    def idx(r, t):
        return 1 + r * n_theta + t % n_theta
    f = []
    for t in range(n_theta):
        f += [[0, idx(0, t + 1), idx(0, t)], [top, idx(n_rings - 1, t), idx(n_rings - 1, t + 1)]]
        for r in range(n_rings - 1):
            a, b, c, d = idx(r, t), idx(r, t + 1), idx(r + 1, t), idx(r + 1, t + 1)
            f += [[a, b, d], [a, d, c]]
    return v, np.array(f, dtype=np.int64)


def sphere(subdivisions=3):
    m = trimesh.creation.icosphere(subdivisions=subdivisions)
    return np.asarray(m.vertices), np.asarray(m.faces, dtype=np.int64)


def heap_dijkstra(vertices, faces, sources):
    """Textbook Dijkstra along triangle edges, independent of scipy: ``(S, N)``."""
    nbrs = [dict() for _ in range(len(vertices))]
    for a, b, c in faces.tolist():
        for i, j in ((a, b), (b, c), (c, a)):
            length = float(np.linalg.norm(vertices[i] - vertices[j]))
            nbrs[i][j] = nbrs[j][i] = length
    out = np.full((len(sources), len(vertices)), np.inf)
    for row, source in zip(out, sources, strict=True):
        dist = [np.inf] * len(vertices)
        dist[source] = 0.0
        heap = [(0.0, int(source))]
        while heap:
            d, i = heapq.heappop(heap)
            if d > dist[i]:
                continue
            for j, length in nbrs[i].items():
                if d + length < dist[j]:
                    dist[j] = d + length
                    heapq.heappush(heap, (d + length, j))
        row[:] = dist
    return out


def reference_weights(dist, node_vertex_index, edges, r_min, kmax, scale=0.5):
    """Dense (N, K) weights written straight from the paper / docs/implementation-notes.md definition."""
    k_count, n = dist.shape
    nbrs = [[] for _ in range(k_count)]
    for a, b in edges:
        nbrs[a].append(b)
        nbrs[b].append(a)
    r = np.array([max(scale * max(dist[k, node_vertex_index[l]] for l in nbrs[k]), r_min)
                  for k in range(k_count)])
    w = np.zeros((n, k_count))
    for i in range(n):
        cand = [(np.exp(-0.5 * (dist[k, i] / r[k]) ** 2), k) for k in range(k_count)
                if dist[k, i] <= r[k]]
        if not cand:
            cand = [(1.0, int(np.argmin(dist[:, i])))]
        cand = sorted(cand, key=lambda t: (-t[0], t[1]))[:kmax]
        total = sum(c[0] for c in cand)
        for wk, k in cand:
            w[i, k] = wk / total
    return w, r


def mean_edge(v, f):
    return float(edge_lengths(v, mesh_edges(f)).mean())


def check_structure(g, n_vertices, kmax):
    """Invariants every graph must satisfy."""
    idx, w = g.vertex_node_indices, g.vertex_node_weights
    assert idx.shape == w.shape and idx.shape[0] == n_vertices and idx.shape[1] <= kmax
    assert np.all(idx[:, 0] >= 0)  # every vertex has a node
    assert np.all((idx < 0) == (w == 0))  # padding is -1 / 0, real entries positive
    np.testing.assert_allclose(w.sum(axis=1), 1.0, atol=1e-12)
    assert np.all(np.diff(w, axis=1) <= 0)  # rows sorted by decreasing weight
    assert np.all(g.edges[:, 0] < g.edges[:, 1])
    assert len(np.unique(g.edges, axis=0)) == len(g.edges)
    a = g.adjacency()
    assert (a != a.T).nnz == 0
    assert csgraph.connected_components(a, directed=False)[0] == 1
    assert len(np.unique(g.node_vertex_index)) == g.n_nodes


# ----------------------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def sphere_graph():
    v, f = sphere(3)  # 642 vertices
    return v, f, build_embedded_graph(v, f, EmbeddedGraphConfig(n_nodes=80, weight_mode="edges"))


def test_graph_structure_on_icosphere(sphere_graph):
    v, f, g = sphere_graph
    assert abs(g.n_nodes - 80) <= 4
    assert np.array_equal(g.nodes, v[g.node_vertex_index])
    check_structure(g, len(v), 8)
    assert g.distance_method == "edges-dijkstra"


def test_edges_mode_matches_reference(sphere_graph):
    v, f, g = sphere_graph
    dist = heap_dijkstra(v, f, g.node_vertex_index)
    want, r = reference_weights(dist, g.node_vertex_index, g.edges, 3.0 * mean_edge(v, f), 8)
    np.testing.assert_allclose(g.node_radius, r, rtol=EXACT_TOL)
    np.testing.assert_allclose(g.weight_matrix().toarray(), want, atol=EXACT_TOL)


def test_weights_decrease_with_relative_distance(sphere_graph):
    v, f, g = sphere_graph
    dist = heap_dijkstra(v, f, g.node_vertex_index)
    rel = dist / g.node_radius[:, None]  # (K, N)
    idx = g.vertex_node_indices
    for i in range(len(v)):
        ks = idx[i][idx[i] >= 0]
        assert np.all(np.diff(rel[ks, i]) >= -1e-12)  # larger weight <=> smaller d / r
        assert np.all(rel[ks, i] <= 1.0 + 1e-12) or len(ks) == 1  # inside the radius
    # and each node's own vertex is dominated by that node
    assert np.all(idx[g.node_vertex_index, 0] == np.arange(g.n_nodes))


def test_geodesic_weights_against_exact_sphere_geodesics():
    v, f = sphere(4)  # unit sphere, 2,562 vertices: geodesic distance = angle
    rmin = 3.0 * mean_edge(v, f)
    errors = {}
    for mode in ("geodesic", "edges"):
        g = build_embedded_graph(v, f, EmbeddedGraphConfig(n_nodes=100, weight_mode=mode))
        exact = np.arccos(np.clip(g.nodes @ v.T, -1.0, 1.0))
        want, _ = reference_weights(exact, g.node_vertex_index, g.edges, rmin, 8)
        errors[mode] = np.abs(g.weight_matrix().toarray() - want).sum(axis=1)
        check_structure(g, len(v), 8)
    assert np.median(errors["geodesic"]) < GEODESIC_L1_MEDIAN_TOL
    assert np.percentile(errors["geodesic"], 95) < GEODESIC_L1_P95_TOL
    # the heat method is the better approximation of the paper's geodesic weights
    assert np.percentile(errors["geodesic"], 95) < np.percentile(errors["edges"], 95)


def test_capsule_graph_geodesic():
    v, f = capsule()  # 1,730 vertices
    g = build_embedded_graph(v, f, EmbeddedGraphConfig(n_nodes=150, max_nodes_per_vertex=6))
    assert g.distance_method == "geodesic-heat"
    assert abs(g.n_nodes - 150) <= 0.03 * 150
    check_structure(g, len(v), 6)
    # radii: at least three mean edges, and on the order of the node spacing
    assert np.all(g.node_radius >= 3.0 * mean_edge(v, f) - 1e-12)
    assert np.median(g.node_radius) < 0.25
    # the decimated graph is a closed sphere-like surface: E = 3K - 6
    assert g.n_edges == 3 * g.n_nodes - 6 and g.extra["n_repair_edges"] == 0


def test_hops_mode_radius_in_hops():
    v, f = sphere(3)
    g = build_embedded_graph(v, f, EmbeddedGraphConfig(n_nodes=60, weight_mode="hops"))
    assert g.distance_method == "hops-dijkstra"
    assert np.all(g.node_radius >= 3.0) and np.all(g.node_radius == np.round(g.node_radius * 2) / 2)
    check_structure(g, len(v), 8)


def test_truncation_keeps_strongest_nodes(sphere_graph):
    v, f, g8 = sphere_graph
    g2 = build_embedded_graph(v, f, EmbeddedGraphConfig(n_nodes=80, weight_mode="edges",
                                                        max_nodes_per_vertex=2))
    check_structure(g2, len(v), 2)
    assert np.array_equal(g2.vertex_node_indices, g8.vertex_node_indices[:, :2])
    top2 = g8.vertex_node_weights[:, :2]
    np.testing.assert_allclose(g2.vertex_node_weights, top2 / top2.sum(1, keepdims=True),
                               atol=EXACT_TOL)


def test_two_pieces_are_joined_and_keep_their_own_nodes():
    v1, f1 = sphere(2)
    v = np.vstack([v1, v1 + [2.5, 0.0, 0.0]])
    f = np.vstack([f1, f1 + len(v1)])
    g = build_embedded_graph(v, f, EmbeddedGraphConfig(n_nodes=40))
    check_structure(g, len(v), 8)
    assert g.extra["n_repair_edges"] == 1
    piece_of_node = (g.node_vertex_index >= len(v1)).astype(int)
    piece_of_vertex = (np.arange(len(v)) >= len(v1)).astype(int)
    idx = g.vertex_node_indices
    valid = idx >= 0
    assert np.all(piece_of_node[idx[valid]] == np.broadcast_to(piece_of_vertex[:, None],
                                                               idx.shape)[valid])


def test_build_is_deterministic(sphere_graph):
    v, f, g = sphere_graph
    again = build_embedded_graph(v, f, EmbeddedGraphConfig(n_nodes=80, weight_mode="edges"))
    for name in ("nodes", "node_vertex_index", "edges", "vertex_node_indices",
                 "vertex_node_weights", "node_radius"):
        assert np.array_equal(getattr(g, name), getattr(again, name)), name


def test_config_is_validated():
    v, f = sphere(1)
    for bad in (dict(n_nodes=2), dict(weight_mode="euclid"), dict(max_nodes_per_vertex=0),
                dict(radius_scale=0.0)):
        with pytest.raises(ConfigError):
            build_embedded_graph(v, f, EmbeddedGraphConfig(**bad))


def test_decimated_graph_of_capsule_is_closed():
    # the node adjacency is the decimated mesh: check that mesh itself on the capsule
    from rig.mesh.triangle_mesh import decimate
    v, f = capsule()
    dv, df = decimate(v, f, 150)
    assert closedness(df).is_closed


def test_landmarks_attach_to_closest_node(sphere_graph):
    v, f, g = sphere_graph
    rng = np.random.default_rng(3)
    landmarks = v[rng.choice(len(v), 21, replace=False)] + rng.normal(0, 0.01, (21, 3))
    got = attach_landmarks(g, landmarks)
    brute = np.argmin(np.linalg.norm(landmarks[:, None] - g.nodes[None], axis=2), axis=1)
    assert np.array_equal(got, brute) and got.dtype == np.int64
    assert attach_landmarks(g, np.zeros((0, 3))).shape == (0,)


def test_node_skin_weights_are_those_of_the_node_vertex(sphere_graph):
    v, f, g = sphere_graph
    sw = np.random.default_rng(0).dirichlet(np.ones(5), size=len(v))
    assert np.array_equal(node_skin_weights(g, sw), sw[g.node_vertex_index])


# ----------------------------------------------------------------------------------------------
# rigidity
def test_default_table_follows_implementation_notes():
    t = RigidityTable.default()
    assert t.as_dict() == {"skin": 200.0, "face": 200.0, "shoes": 200.0, "pants": 15.0,
                           "loose_cloth": 10.0, "scarf": 50.0, "socks": 50.0}
    assert list(t.names) == list(DEFAULT_RIGIDITY)
    labels = t.labels(["pants", "skin", "socks"])
    np.testing.assert_array_equal(vertex_rigidity(labels, t), [15.0, 200.0, 50.0])
    with pytest.raises(ConfigError, match="unknown clothing label"):
        t.labels(["cape"])


def test_user_table():
    t = RigidityTable.from_mapping({"body": 100.0, "dress": 5.0})
    np.testing.assert_array_equal(vertex_rigidity(np.array([1, 0, 1]), t), [5.0, 100.0, 5.0])
    with pytest.raises(ConfigError):
        RigidityTable(("a", "a"), (1.0, 2.0))
    with pytest.raises(ConfigError):
        RigidityTable(("a",), (0.0,))


def _brute_force_rigidity(g, s, mode):
    """Loops over vertex sets, straight from the definitions in rig.mesh.rigidity."""
    idx, w = g.vertex_node_indices, g.vertex_node_weights
    sets = [dict() for _ in range(g.n_nodes)]  # node -> {vertex: weight}
    for i in range(g.n_vertices):
        for kk, ww in zip(idx[i], w[i], strict=True):
            if kk < 0:
                continue
            if mode == "strongest" and kk != idx[i, 0]:
                continue
            sets[kk][i] = ww if mode == "weighted" else 1.0
    node = np.array([sum(s[i] * a for i, a in d.items()) / sum(d.values()) for d in sets])
    edge = []
    for k, l in g.edges:
        if mode == "connected":
            union = set(sets[k]) | set(sets[l])
            edge.append(np.mean([s[i] for i in union]))
        else:
            num = sum(s[i] * a for d in (sets[k], sets[l]) for i, a in d.items())
            edge.append(num / (sum(sets[k].values()) + sum(sets[l].values())))
    return node, np.array(edge)


@pytest.mark.parametrize("mode", ["connected", "weighted", "strongest"])
def test_node_and_edge_rigidity_match_brute_force(sphere_graph, mode):
    v, f, g = sphere_graph
    t = RigidityTable.default()
    labels = np.where(v[:, 2] > 0.0, t.index("skin"), t.index("loose_cloth"))
    s = vertex_rigidity(labels, t)
    want_node, want_edge = _brute_force_rigidity(g, s, mode)
    np.testing.assert_allclose(node_rigidity(g, s, mode), want_node, rtol=EXACT_TOL)
    np.testing.assert_allclose(edge_weights(g, s, mode), want_edge, rtol=EXACT_TOL)


def test_rigidity_follows_the_clothing(sphere_graph):
    v, f, g = sphere_graph
    t = RigidityTable.default()
    s = vertex_rigidity(np.where(v[:, 2] > 0.0, t.index("skin"), t.index("loose_cloth")), t)
    nr, ew = node_rigidity(g, s), edge_weights(g, s)
    assert np.all((nr >= 10.0) & (nr <= 200.0)) and np.all((ew >= 10.0) & (ew <= 200.0))
    z = g.nodes[:, 2]
    assert np.all(nr[z > 0.5] == 200.0) and np.all(nr[z < -0.5] == 10.0)
    all_skin = np.all(nr[g.edges] == 200.0, axis=1)
    all_cloth = np.all(nr[g.edges] == 10.0, axis=1)
    assert all_skin.sum() > 20 and all_cloth.sum() > 20
    assert np.all(ew[all_skin] == 200.0) and np.all(ew[all_cloth] == 10.0)
    crossing = np.sign(z[g.edges[:, 0]]) != np.sign(z[g.edges[:, 1]])
    assert np.all((ew[crossing] > 10.0) & (ew[crossing] < 200.0))
