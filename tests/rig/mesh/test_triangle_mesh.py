"""Mesh utilities against closed-form facts (Euler characteristic, great-circle distances)."""

from __future__ import annotations

import heapq
import sys

import numpy as np
import pytest
import trimesh

from rig.errors import ConfigError, ShapeError
from rig.mesh.triangle_mesh import (
    DistanceSolver,
    closedness,
    connected_components,
    decimate,
    distance_matrix,
    edge_graph,
    is_closed,
    largest_component,
    mesh_edges,
    remove_unreferenced,
    uniformity_stats,
    vertex_normals,
)

HEAT_MEDIAN_REL_TOL = 0.02
"""Heat-method geodesics on a 2,562-vertex icosphere: measured 0.9 % median relative error."""
HEAT_P95_REL_TOL = 0.05
"""... and 1.9 % at the 95th percentile (worst close to the source)."""


def sphere(subdivisions: int = 3, radius: float = 1.0):
    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(m.vertices), np.asarray(m.faces, dtype=np.int64)


def dijkstra_reference(vertices, faces, source, hops=False):
    """Textbook heap Dijkstra over the triangle edges (independent of scipy)."""
    nbrs = [set() for _ in range(len(vertices))]
    for a, b, c in faces:
        for i, j in ((a, b), (b, c), (c, a)):
            nbrs[i].add(j)
            nbrs[j].add(i)
    dist = np.full(len(vertices), np.inf)
    dist[source] = 0.0
    heap = [(0.0, source)]
    while heap:
        d, i = heapq.heappop(heap)
        if d > dist[i]:
            continue
        for j in nbrs[i]:
            nd = d + (1.0 if hops else float(np.linalg.norm(vertices[i] - vertices[j])))
            if nd < dist[j]:
                dist[j] = nd
                heapq.heappush(heap, (nd, j))
    return dist


# ----------------------------------------------------------------------------------------------
def test_edges_and_euler_characteristic():
    v, f = sphere(2)
    e = mesh_edges(f)
    assert len(e) == 3 * len(f) // 2
    assert np.all(e[:, 0] < e[:, 1])
    assert len(np.unique(e, axis=0)) == len(e)
    report = closedness(f)
    assert report.is_closed and is_closed(f)
    assert report.euler_characteristic == 2 and report.n_components == 1


def test_torus_has_euler_characteristic_zero():
    m = trimesh.creation.torus(major_radius=1.0, minor_radius=0.3)
    report = closedness(np.asarray(m.faces))
    assert report.is_closed and report.euler_characteristic == 0


def test_holes_flips_and_nonmanifold_edges_are_counted():
    v, f = sphere(1)
    holed = closedness(f[1:])
    assert holed.n_boundary_edges == 3 and not holed.is_closed
    flipped = f.copy()
    flipped[0] = flipped[0, ::-1]
    report = closedness(flipped)
    assert report.n_misoriented_edges == 3 and report.n_boundary_edges == 0
    assert not report.is_closed
    a, b = f[0, 0], f[0, 1]
    fin = np.vstack([f, [[a, b, len(v)]]])  # a third face on one edge
    report = closedness(fin)
    assert report.n_nonmanifold_edges == 1 and not report.is_closed


def test_largest_component_and_unreferenced():
    v1, f1 = sphere(2, radius=1.0)
    v2, f2 = sphere(1, radius=0.2)
    v = np.vstack([v2 + 5.0, v1, [[9.0, 9.0, 9.0]]])  # small sphere first, then a stray point
    f = np.vstack([f2, f1 + len(v2)])
    count, labels = connected_components(len(v), f)
    assert count == 3 and len(np.unique(labels[:len(v2)])) == 1
    big_v, big_f, kept = largest_component(v, f)
    assert np.array_equal(big_v, v1) and np.array_equal(big_f, f1)
    assert np.array_equal(kept, np.arange(len(v2), len(v2) + len(v1)))
    rv, rf, kept = remove_unreferenced(v, f)
    assert len(rv) == len(v) - 1 and np.array_equal(rv[rf], v[f])


@pytest.mark.parametrize("target", [100, 500])
def test_decimate_hits_target_and_stays_closed(target):
    v, f = sphere(4)  # 2,562 vertices
    dv, df = decimate(v, f, target)
    assert abs(len(dv) - target) <= max(2, 0.02 * target)
    assert is_closed(df)
    # decimated vertices stay near the unit sphere (quadric placement)
    assert np.max(np.abs(np.linalg.norm(dv, axis=1) - 1.0)) < 0.05


def test_decimate_returns_small_meshes_unchanged():
    v, f = sphere(1)
    dv, df = decimate(v, f, 1000)
    assert np.array_equal(dv, v) and np.array_equal(df, f)
    with pytest.raises(ConfigError):
        decimate(v, f, 2)


# ----------------------------------------------------------------------------------------------
def test_heat_geodesics_match_great_circles():
    v, f = sphere(4)
    src = np.array([0, 17, 400, 1500, 2500])
    d = distance_matrix(v, f, src, mode="geodesic")
    exact = np.arccos(np.clip(v[src] @ v.T, -1.0, 1.0))  # unit sphere: angle = arc length
    assert np.all(d[np.arange(len(src)), src] == 0.0)
    mask = exact > 0.1
    rel = np.abs(d - exact)[mask] / exact[mask]
    assert np.median(rel) < HEAT_MEDIAN_REL_TOL
    assert np.percentile(rel, 95) < HEAT_P95_REL_TOL


@pytest.mark.parametrize("mode", ["edges", "hops"])
def test_dijkstra_modes_match_reference(mode):
    v, f = sphere(2)
    src = np.array([3, 50, 161])
    d = distance_matrix(v, f, src, mode=mode)
    for row, s in zip(d, src, strict=True):
        ref = dijkstra_reference(v, f, s, hops=mode == "hops")
        np.testing.assert_allclose(row, ref, rtol=1e-12, atol=0)
    if mode == "edges":
        # paths along edges are never shorter than the great circle nor than the chord
        exact = np.arccos(np.clip(v[src] @ v.T, -1.0, 1.0))
        assert np.all(d >= np.linalg.norm(v[src][:, None] - v[None], axis=2) - 1e-12)
        assert np.median(d[exact > 0.1] / exact[exact > 0.1]) > 1.0


@pytest.mark.parametrize("mode", ["geodesic", "edges", "hops"])
def test_other_components_are_unreachable(mode):
    v1, f1 = sphere(2)
    v = np.vstack([v1, v1 + 3.0, [[10.0, 0.0, 0.0]]])
    f = np.vstack([f1, f1 + len(v1)])
    d = distance_matrix(v, f, [0], mode=mode)[0]
    assert np.all(np.isfinite(d[:len(v1)])) and np.all(np.isinf(d[len(v1):]))


def test_geodesic_falls_back_without_potpourri3d(monkeypatch):
    monkeypatch.setitem(sys.modules, "potpourri3d", None)  # import raises ImportError
    v, f = sphere(1)
    with pytest.warns(UserWarning, match="potpourri3d"):
        solver = DistanceSolver(v, f, mode="geodesic")
    assert solver.method == "edges-dijkstra"
    np.testing.assert_allclose(solver.rows([0])[0], dijkstra_reference(v, f, 0), rtol=1e-12)


def test_distance_input_checks():
    v, f = sphere(1)
    with pytest.raises(ConfigError):
        DistanceSolver(v, f, mode="euclid")
    with pytest.raises(ShapeError):
        DistanceSolver(v, f, mode="edges").rows([len(v)])
    with pytest.raises(ShapeError):
        edge_graph(v, f + len(v))


# ----------------------------------------------------------------------------------------------
def test_vertex_normals_of_a_sphere_are_radial():
    v, f = sphere(3)
    n = vertex_normals(v, f)
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    assert np.min(np.einsum("ij,ij->i", n, v)) > 0.999  # outward, within 2.6 deg of radial
    stray = vertex_normals(np.vstack([v, [[5.0, 5.0, 5.0]]]), f)
    assert np.all(stray[-1] == 0.0)


def test_uniformity_of_known_triangles():
    s3 = np.sqrt(3.0)
    eq = uniformity_stats(np.array([[0, 0, 0], [1, 0, 0], [0.5, s3 / 2, 0]]), np.array([[0, 1, 2]]))
    assert eq.edge_length_cv == pytest.approx(0.0, abs=1e-12)
    assert eq.min_angle_deg_p5 == pytest.approx(60.0, abs=1e-9)
    assert eq.edge_length_mean_m == pytest.approx(1.0)
    right = uniformity_stats(np.array([[0, 0, 0], [1, 0, 0], [0, 1, 0]]), np.array([[0, 1, 2]]))
    assert right.min_angle_deg_p5 == pytest.approx(45.0)
    assert right.edge_length_max_m == pytest.approx(np.sqrt(2.0))
    assert right.n_degenerate_faces == 0
    ico = uniformity_stats(*sphere(3))
    assert ico.edge_length_cv < 0.1 and ico.min_angle_deg_p5 > 50.0
