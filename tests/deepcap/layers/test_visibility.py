"""Coverage mask, z-buffer, boundary and visible vertices against brute-force references."""

from __future__ import annotations

import numpy as np
import pytest
import torch

import deepcap.layers.visibility as vis
from deepcap.layers import boundary_vertices, coverage_mask, depth_buffer, visible_vertices
from rig.errors import ShapeError
from tests.deepcap.synthetic import cylinder_arrays

W, H = 72, 56


def _projected_cylinder(rng, n_images=3):
    """A closed cylinder seen by a pinhole camera from random directions: uv (I, N, 2), z (I, N)."""
    a = cylinder_arrays(radius=0.15, sections=12, rings=9)
    V, F = a["vertices"] - [0.0, 0.0, 0.5], a["faces"]
    uv, z = [], []
    for _ in range(n_images):
        axis = rng.normal(size=3)
        axis /= np.linalg.norm(axis)
        ang = rng.uniform(0, np.pi)
        K_ = np.array([[0, -axis[2], axis[1]], [axis[2], 0, -axis[0]], [-axis[1], axis[0], 0]])
        R = np.eye(3) + np.sin(ang) * K_ + (1 - np.cos(ang)) * K_ @ K_
        X = V @ R.T + [0.0, 0.0, 2.5]
        f = 110.0
        uv.append(np.stack([f * X[:, 0] / X[:, 2] + W / 2 - 0.3,
                            f * X[:, 1] / X[:, 2] + H / 2 + 0.2], axis=1))
        z.append(X[:, 2])
    return np.stack(uv), np.stack(z), F


def _brute_coverage_and_depth(uv, z, F):
    """Per triangle and pixel centre: barycentrics by a 2x2 solve; nearest 1/z-correct depth."""
    ys, xs = np.mgrid[0:H, 0:W]
    P = np.stack([xs.ravel(), ys.ravel()], axis=1).astype(np.float64)  # (HW, 2)
    cover = np.zeros(H * W, dtype=bool)
    depth = np.full(H * W, np.inf)
    for f in F:
        a, b, c = uv[f]
        M = np.column_stack([b - a, c - a])
        if abs(np.linalg.det(M)) < 1e-12:
            continue
        l12 = np.linalg.solve(M, (P - a).T).T  # (HW, 2): weights of b, c
        lam = np.column_stack([1 - l12.sum(1), l12])
        inside = (lam >= -1e-12).all(axis=1)
        cover |= inside
        zi = 1.0 / (lam[inside] @ (1.0 / z[f]))
        depth[inside] = np.minimum(depth[inside], zi)
    return cover.reshape(H, W), depth.reshape(H, W)


@pytest.fixture(scope="module")
def scene():
    return _projected_cylinder(np.random.default_rng(0))


def test_torch_coverage_and_depth_match_brute_force(scene):
    uv, z, F = scene
    cov = coverage_mask(torch.tensor(uv), torch.tensor(F), (W, H), method="torch").numpy()
    zb = depth_buffer(torch.tensor(uv), torch.tensor(z), torch.tensor(F), (W, H)).numpy()
    for i in range(len(uv)):
        ref_cov, ref_depth = _brute_coverage_and_depth(uv[i], z[i], F)
        assert ref_cov.sum() > 200  # the view sees a real silhouette
        np.testing.assert_array_equal(cov[i], ref_cov)
        np.testing.assert_array_equal(np.isinf(zb[i]), ~ref_cov)
        np.testing.assert_allclose(zb[i][ref_cov], ref_depth[ref_cov], rtol=1e-12)


def test_cv2_coverage_is_the_torch_mask_within_one_pixel(scene):
    """fillConvexPoly also fills pixels its edges touch: a superset within one pixel. One
    polygon call per triangle: no even-odd holes where front and back overlap."""
    import cv2

    uv, _, F = scene
    t = coverage_mask(torch.tensor(uv), torch.tensor(F), (W, H), method="torch").numpy()
    c = coverage_mask(torch.tensor(uv), torch.tensor(F), (W, H), method="cv2").numpy()
    for i in range(len(uv)):
        assert np.all(c[i] >= t[i])
        grown = cv2.dilate(t[i].astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
        assert np.all(grown >= c[i])


@pytest.mark.parametrize("method", ["torch", "outline", "cv2"])
def test_front_faces_cover_a_closed_mesh(scene, method):
    uv, _, F = scene
    full = coverage_mask(torch.tensor(uv), torch.tensor(F), (W, H), method=method)
    front = coverage_mask(torch.tensor(uv), torch.tensor(F), (W, H), method=method,
                          front_only=True)
    if method != "cv2":
        np.testing.assert_array_equal(front.numpy(), full.numpy())
    else:  # OpenCV's edge pixels of the culled back faces may be missing: within one pixel
        import cv2

        for f, a in zip(front.numpy(), full.numpy(), strict=True):
            grown = cv2.dilate(f.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
            assert np.all(f <= a) and np.all(grown >= a)


@pytest.mark.parametrize("front_only", [False, True])
def test_outline_coverage_matches_brute_force(scene, front_only):
    uv, z, F = scene
    got = coverage_mask(torch.tensor(uv), torch.tensor(F), (W, H), method="outline",
                        front_only=front_only).numpy()
    for i in range(len(uv)):
        np.testing.assert_array_equal(got[i], _brute_coverage_and_depth(uv[i], z[i], F)[0])


def _grid_faces(nx, ny):
    a = np.arange((ny - 1) * nx).reshape(ny - 1, nx)[:, :-1].ravel()
    return np.concatenate([np.stack([a, a + nx, a + 1], 1),
                           np.stack([a + 1, a + nx, a + nx + 1], 1)])


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_outline_is_inclusive_like_torch_on_integer_vertices(dtype):
    """Pixel centres exactly on edges and vertices (integer and half-integer corners), where
    the half-open scanline alone would drop bottom edges and vertices: folded grids with both
    orientations, overlaps, a corner behind the camera (NaN) and parts outside the image give
    the 'torch' mask exactly (edge functions of small integers are exact in both)."""
    rng = np.random.default_rng(3)
    seen = 0
    for trial in range(60):
        nx, ny = rng.integers(2, 8, 2)
        F = _grid_faces(nx, ny)
        gx, gy = np.meshgrid(np.arange(nx), np.arange(ny))
        P = np.stack([gx.ravel(), gy.ravel()], 1) * rng.integers(1, 8) + rng.integers(-10, 35, 2)
        P = P + rng.integers(-4, 5, P.shape) * rng.choice([0.5, 1.0, 3.0]) * (trial % 3 > 0)
        if trial % 5 == 0:
            P[rng.integers(len(P))] = np.nan
        uv, f = torch.tensor(P[None], dtype=dtype), torch.tensor(F)
        for front_only in (False, True):
            want = coverage_mask(uv, f, (W, H), front_only=front_only)
            got = coverage_mask(uv, f, (W, H), method="outline", front_only=front_only)
            seen += int(want.any())
            np.testing.assert_array_equal(got.numpy(), want.numpy(), err_msg=f"trial {trial}")
    assert seen > 100  # of 120: most draws put something into the image


def test_outline_chunks_and_empty_input(scene, monkeypatch):
    uv, _, F = scene
    ref = coverage_mask(torch.tensor(uv), torch.tensor(F), (W, H), method="outline")
    monkeypatch.setattr(vis, "OUTLINE_CHUNK_PIXELS", {"cpu": W * H})  # one image per chunk
    got = coverage_mask(torch.tensor(uv), torch.tensor(F), (W, H), method="outline")
    np.testing.assert_array_equal(got.numpy(), ref.numpy())
    empty = coverage_mask(torch.zeros(0, 5, 2), torch.tensor(F), (W, H), method="outline")
    assert empty.shape == (0, H, W)


def test_chunking_gives_the_same_mask(scene, monkeypatch):
    uv, z, F = scene
    ref = depth_buffer(torch.tensor(uv), torch.tensor(z), torch.tensor(F), (W, H))
    monkeypatch.setattr(vis, "MAX_CANDIDATES", 500)
    got = depth_buffer(torch.tensor(uv), torch.tensor(z), torch.tensor(F), (W, H))
    np.testing.assert_array_equal(got.numpy(), ref.numpy())


def _brute_boundary(uv, cover):
    out = np.zeros(len(uv), dtype=bool)
    for i, (u, v) in enumerate(uv):
        if not np.isfinite([u, v]).all():
            continue
        c, r = int(np.round(u)), int(np.round(v))
        if not (0 <= c < W and 0 <= r < H):
            continue
        for dr in (-1, 0, 1):
            for dc in (-1, 0, 1):
                rr, cc = r + dr, c + dc
                if not (0 <= rr < H and 0 <= cc < W) or not cover[rr, cc]:
                    out[i] = True
    return out


def test_boundary_vertices_match_brute_force(scene):
    uv, _, F = scene
    uv = uv.copy()
    uv[0, 0] = [W + 3.0, 10.0]  # outside the image: never a boundary vertex
    uv[1, 0] = [np.nan, np.nan]
    uv[2, :3] += [[-30.0, 0.0], [0.0, -25.0], [29.0, 0.0]]  # near / at the image border
    cov = coverage_mask(torch.tensor(uv), torch.tensor(F), (W, H))
    got = boundary_vertices(torch.tensor(uv), cov).numpy()
    for i in range(len(uv)):
        want = _brute_boundary(uv[i], cov[i].numpy())
        np.testing.assert_array_equal(got[i], want)
        assert 0 < want.sum() < len(want)


OUTLINE_TIE_PX = 1e-3
"""'outline' and 'torch' may disagree only at pixel centres this close to a projected triangle
edge: float32 edge functions and float64 row crossings round differently (~1e-5 px at 350 px
coordinates); 100 times that."""


@pytest.fixture(scope="module")
def studio_views(rig14):
    """The simulator's full-size template (6,000 vertices, dressed, closed) in 3 random poses
    seen by the 14 studio cameras, as the training's DT crops: a square 1.2 times the mesh's
    extent resized to 350 x 350 (``crop_affine``), float32 like a training step."""
    from deepcap.losses.silhouette import crop_affine
    from rig.geometry.projection import project
    from rig.sim.subject.subject import SimSubjectConfig, make_subject
    from tests.deepcap.synthetic import random_pose

    rng = np.random.default_rng(5)
    sim = make_subject(SimSubjectConfig(n_vertices=6000, texture_size_px=64), rng=rng)
    theta = random_pose(rng, sim.skeleton.limits_rad, 3, fraction=0.8)
    alpha = np.column_stack([rng.uniform(-0.3, 0.3, (3, 2)), rng.uniform(-np.pi, np.pi, 3)])
    V = sim.pose_vertices(theta, alpha, np.zeros((3, 3)))  # (B, N, 3)
    uv = torch.tensor(np.stack([np.stack([project(v, cam) for cam in rig14]) for v in V]))
    lo, hi = uv.amin(-2), uv.amax(-2)
    side = (hi - lo).amax(-1) * 1.2
    scale, offset = crop_affine((lo + hi)[..., 0] / 2 - side / 2,
                                (lo + hi)[..., 1] / 2 - side / 2, side, side, (350, 350))
    uv_dt = uv * scale.unsqueeze(-2) + offset.unsqueeze(-2)
    return uv_dt.to(torch.float32), torch.tensor(sim.faces)


def _distance_to_edges(p, tri):
    """Distance (px) from pixel centre p (2,) to the nearest edge of triangles (T, 3, 2)."""
    a, b = tri, np.roll(tri, -1, axis=1)
    d = b - a
    t = np.clip(((p - a) * d).sum(-1) / np.maximum((d * d).sum(-1), 1e-30), 0, 1)
    return np.nanmin(np.linalg.norm(a + t[..., None] * d - p, axis=-1))


@pytest.mark.parametrize("front_only", [True, False])
def test_outline_boundary_set_matches_torch_on_a_studio_mesh(studio_views, front_only):
    """The silhouette loss's boundary set B_c from the 'outline' mask against the exact
    reference ('torch' at the DT's full 350 x 350): the same vertices in all 42 views; masks
    differ at most at pixel centres within OUTLINE_TIE_PX of a triangle edge."""
    uv, F = studio_views
    want = coverage_mask(uv, F, (350, 350), method="torch", front_only=front_only)
    got = coverage_mask(uv, F, (350, 350), method="outline", front_only=front_only)
    b_want, b_got = boundary_vertices(uv, want), boundary_vertices(uv, got)
    assert (b_want.sum(-1) > 100).all()  # every view has a real outline
    assert want.sum() > 42 * 5000
    flat_uv = uv.reshape(-1, *uv.shape[-2:]).double().numpy()
    differ = torch.nonzero((got != want).reshape(-1, 350, 350)).numpy()
    for i, r, c in differ:
        tri = flat_uv[i][F.numpy()]
        assert _distance_to_edges(np.array([c, r], float), tri) < OUTLINE_TIE_PX
    near = torch.zeros_like(b_want).reshape(-1, uv.shape[-2])  # vertices seeing a difference
    for i, r, c in differ:
        px = torch.round(uv.reshape(-1, *uv.shape[-2:])[i])
        near[i] |= ((px[:, 0] - c).abs() <= 1) & ((px[:, 1] - r).abs() <= 1)
    mismatch = (b_got != b_want).reshape(near.shape)
    assert not (mismatch & ~near).any()
    assert len(differ) <= 5 and mismatch.sum() <= 5  # measured: 0 and 0


def test_visible_vertices_two_planes():
    """A small square 1 m in front of a big one: the big square's centre vertex is hidden."""
    big = np.array([[-1, -1, 3], [1, -1, 3], [1, 1, 3], [-1, 1, 3], [0, 0, 3]], dtype=float)
    small = np.array([[-0.3, -0.3, 2], [0.3, -0.3, 2], [0.3, 0.3, 2], [-0.3, 0.3, 2]])
    V = np.concatenate([big, small])
    F = np.array([[0, 1, 4], [1, 2, 4], [2, 3, 4], [3, 0, 4], [5, 6, 7], [5, 7, 8]])
    f = 40.0
    uv = np.stack([f * V[:, 0] / V[:, 2] + W / 2, f * V[:, 1] / V[:, 2] + H / 2], axis=1)
    zb = depth_buffer(torch.tensor(uv[None]), torch.tensor(V[None, :, 2]), torch.tensor(F), (W, H))
    vis_ = visible_vertices(torch.tensor(uv[None]), torch.tensor(V[None, :, 2]), zb)[0].numpy()
    np.testing.assert_array_equal(vis_, [True] * 4 + [False] + [True] * 4)


def test_bad_arguments(scene):
    uv, z, F = scene
    with pytest.raises(ShapeError, match="uv"):
        coverage_mask(torch.tensor(uv[..., :1]), torch.tensor(F), (W, H))
    with pytest.raises(ShapeError, match="faces"):
        coverage_mask(torch.tensor(uv), torch.tensor(F, dtype=torch.float64), (W, H))
    with pytest.raises(ShapeError, match="image_size"):
        coverage_mask(torch.tensor(uv), torch.tensor(F), (W, 0))
    with pytest.raises(ValueError, match="method"):
        coverage_mask(torch.tensor(uv), torch.tensor(F), (W, H), method="fillPoly")
    with pytest.raises(ShapeError, match="batch"):
        boundary_vertices(torch.tensor(uv), torch.zeros(2, H, W, dtype=torch.bool))
    with pytest.raises(ShapeError, match="depth"):
        depth_buffer(torch.tensor(uv), torch.tensor(z[:, :-1]), torch.tensor(F), (W, H))


def test_device_agreement(scene, device):
    uv, z, F = scene
    ref = depth_buffer(torch.tensor(uv), torch.tensor(z), torch.tensor(F), (W, H))
    got = depth_buffer(torch.tensor(uv, device=device), torch.tensor(z, device=device),
                       torch.tensor(F, device=device), (W, H))
    np.testing.assert_array_equal(got.cpu().numpy(), ref.numpy())
    cov = coverage_mask(torch.tensor(uv, device=device), torch.tensor(F), (W, H), method="torch")
    np.testing.assert_array_equal(cov.cpu().numpy(), np.isfinite(ref.numpy()))
    out = coverage_mask(torch.tensor(uv, device=device), torch.tensor(F), (W, H),
                        method="outline")
    np.testing.assert_array_equal(out.cpu().numpy(), np.isfinite(ref.numpy()))
    b = boundary_vertices(torch.tensor(uv, device=device), cov)
    np.testing.assert_array_equal(b.cpu().numpy(),
                                  boundary_vertices(torch.tensor(uv), cov.cpu()).numpy())
