"""Refinement pieces against closed-form geometry: curvature, hem height, limb prior, patches."""

from __future__ import annotations

import numpy as np
import pytest

from capture.template.hem_closing import rim_height
from capture.template.hull import UndistortedView
from capture.template.limb_prior import LimbAxis, limb_prior
from capture.template.photo_consistency import _project_patches, mean_curvature
from rig.mesh.triangle_mesh import vertex_normals

MAX_CURVATURE_ERROR = 0.03
"""Relative error of the umbrella estimate on a subdivided icosphere (its vertices lie on the
sphere, its facets 0.1 % inside)."""
MAX_RIM_ERROR_M = 2e-4
"""Half a height step of :func:`rim_height` (0.5 mm) interpolated linearly: exact for a field
that is linear across the wall's end."""
MAX_LIMB_ERROR_M = 5e-4
"""The prior's curve from at least 8 tangent sides of 12 mm slabs of a known ellipse."""


def _icosphere(subdivisions: int, radius: float):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=radius)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def test_mean_curvature_of_a_sphere():
    for radius in (0.05, 0.2):
        v, f = _icosphere(4, radius)
        H = mean_curvature(v, f, vertex_normals(v, f))
        np.testing.assert_allclose(H, 1.0 / radius, rtol=MAX_CURVATURE_ERROR)
        # inside out (normals flipped): concave, negative
        H_in = mean_curvature(v, f, -vertex_normals(v, f))
        np.testing.assert_allclose(H_in, -1.0 / radius, rtol=MAX_CURVATURE_ERROR)


def test_mean_curvature_is_clipped():
    v, f = _icosphere(3, 0.005)  # a 5 mm sphere: 200 1/m
    H = mean_curvature(v, f, vertex_normals(v, f), max_curvature=50.0)
    assert np.all(H <= 50.0 + 1e-9)


def test_rim_height_finds_the_end_of_the_wall():
    # the hull of a vertical cylinder (radius 0.3) whose wall ends at z = 0.5: a field that is
    # positive inside the wall above the end
    z_end = 0.5

    def field(p):
        return np.minimum(0.3 - np.linalg.norm(p[:, :2], axis=1), p[:, 2] - z_end)

    ang = np.linspace(0.0, 2.0 * np.pi, 60, endpoint=False)
    # marching cubes leaves the rim vertices a voxel-fraction too high
    rim = np.stack([0.3 * np.cos(ang), 0.3 * np.sin(ang), np.full_like(ang, z_end + 0.0063)], 1)
    z = rim_height(field, rim, np.zeros(2))
    assert abs(z - z_end) < MAX_RIM_ERROR_M
    # where nothing carves below the rim (a leg behind it in every camera) there is no crossing
    assert rim_height(lambda p: np.full(len(p), 1.0), rim, np.zeros(2)) is None


def _polygon_prism(centre_yz, semi, x_range, n_sides, rotation=0.0, step=0.002):
    """Points on the prism along x whose cross-section is the polygon of ``n_sides`` tangent
    lines of the ellipse ``semi = (a_y, a_z)`` (a hull that ``n_sides`` views carved)."""
    phi = rotation + np.linspace(0.0, 2.0 * np.pi, n_sides, endpoint=False)
    nrm = np.stack([np.cos(phi), np.sin(phi)], axis=1)
    h = np.sqrt((semi[0] * nrm[:, 0]) ** 2 + (semi[1] * nrm[:, 1]) ** 2)  # support function
    corners = []
    for k in range(n_sides):
        A = np.stack([nrm[k], nrm[(k + 1) % n_sides]])
        corners.append(np.linalg.solve(A, [h[k], h[(k + 1) % n_sides]]))
    corners = np.array(corners)
    ring = []
    for k in range(n_sides):
        a, b = corners[k], corners[(k + 1) % n_sides]
        n = max(2, int(np.linalg.norm(b - a) / 0.003))
        ring.append(a + np.linspace(0.0, 1.0, n, endpoint=False)[:, None] * (b - a))
    ring = np.concatenate(ring) + centre_yz
    xs = np.arange(x_range[0], x_range[1], step)
    pts = np.concatenate([np.column_stack([np.full(len(ring), x), ring]) for x in xs])
    return pts


def _ellipse_value(points, centre_yz, semi):
    q = (points[:, 1:] - centre_yz) / np.asarray(semi)
    return np.linalg.norm(q, axis=1)


@pytest.mark.parametrize("shape, semi", [("circle", (0.04, 0.04)), ("ellipse", (0.045, 0.02))])
def test_limb_prior_replaces_uncarved_corners(shape, semi):
    centre = np.array([0.0, 1.45])  # (y, z) of a horizontal limb along x
    pts = _polygon_prism(centre, semi, (0.0, 0.3), 9, rotation=0.2)
    axis = LimbAxis(np.array([0.0, 0.0, 1.45]), np.array([0.3, 0.0, 1.45]), shape, (0.0, 1.0))
    moved, n_moved = limb_prior(pts, pts, [axis], fade_m=0.001)
    assert n_moved > 0.3 * len(pts)
    inner = (pts[:, 0] > 0.03) & (pts[:, 0] < 0.27)
    before = _ellipse_value(pts[inner], centre, semi)
    after = _ellipse_value(moved[inner], centre, semi)
    assert before.max() > 1.05  # the polygon's corners stand out of the ellipse ...
    # ... and end on it (in metres: |value - 1| times the semi-axis)
    assert np.abs(after - 1.0).max() * max(semi) < MAX_LIMB_ERROR_M
    np.testing.assert_array_equal(moved[:, 0], pts[:, 0])  # moves stay in the slab's plane


def test_limb_prior_keeps_each_vertex_with_its_own_limb():
    # two vertical legs 0.18 m apart: the right leg's prior must not pull the left leg's
    # vertices (within its reach) onto the right leg
    semi = (0.065, 0.06)
    legs = [np.array([-0.09, 0.0]), np.array([0.09, 0.0])]
    pts, owner = [], []
    for k, c in enumerate(legs):
        p = _polygon_prism(np.zeros(2), semi, (0.1, 0.5), 10, rotation=0.1 * k)
        p = p[:, [1, 2, 0]] + [c[0], c[1], 0.0]  # the prism's axis along z
        pts.append(p)
        owner.append(np.full(len(p), k))
    pts, owner = np.concatenate(pts), np.concatenate(owner)
    axes = [LimbAxis(np.array([c[0], c[1], 0.9]), np.array([c[0], c[1], 0.08]), "ellipse",
                     (0.1, 0.9)) for c in legs]
    moved, _ = limb_prior(pts, pts, axes, fade_m=0.001)
    for k, c in enumerate(legs):
        sel = (owner == k) & (pts[:, 2] > 0.2) & (pts[:, 2] < 0.4)
        q = (moved[sel, :2] - c) / np.asarray(semi)
        assert np.abs(np.linalg.norm(q, axis=1) - 1.0).max() * max(semi) < MAX_LIMB_ERROR_M


def test_patch_projection_matches_the_camera_model(tpose_small):
    from rig.formats.studio import read_calibration

    cam = read_calibration(tpose_small / "ground_truth" / "calibration.yaml").cameras[0]
    view = UndistortedView(cam)
    rng = np.random.default_rng(0)
    centres = rng.normal(size=(50, 7, 3)) * 0.3 + [0.0, 0.0, 1.0]
    offsets = rng.normal(size=(50, 25, 3)) * 0.005
    uv = _project_patches(view, centres, offsets)
    ref, _ = view.project((centres[:, :, None] + offsets[:, None]).reshape(-1, 3))
    # float32 arithmetic: a thousandth of a pixel at 3.6 m
    np.testing.assert_allclose(uv.reshape(-1, 2), ref, atol=1e-3)
