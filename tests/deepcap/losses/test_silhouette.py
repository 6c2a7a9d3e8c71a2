"""Silhouette loss (Eq. 11): DT sampling convention, loop reference, gradients, rho."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from deepcap.losses.silhouette import (
    _nearest_boundary_vertex,
    contour_pixels,
    crop_affine,
    data_to_model_loss,
    directional_weights,
    project_to_dt,
    projected_normals,
    sample_dt,
    silhouette_loss,
    silhouette_term,
)
from rig.errors import ShapeError
from rig.geometry.distance_crops import signed_distance
from rig.geometry.projection import project

RESIZE_TOL = 1e-3
"""cv2.resize (float32, INTER_LINEAR) reproduces a linear ramp to ~1e-5 of its ~300 range."""


def test_crop_affine_matches_cv2_resize():
    """A linear ramp cropped and resized by OpenCV, sampled through the affine map, gives the
    ramp's value at the original pixel: the crop map, grid_sample's align_corners=True and
    the pixel-centre convention agree."""
    ys, xs = np.mgrid[0:1024, 0:1024].astype(np.float64)
    ramp = (0.3 * xs - 0.2 * ys + 5.0).astype(np.float32)
    x0, y0, cw, ch = 100, 200, 400, 500
    dt = cv2.resize(ramp[y0:y0 + ch, x0:x0 + cw], (350, 350), interpolation=cv2.INTER_LINEAR)
    scale, offset = crop_affine(torch.tensor(float(x0)), torch.tensor(float(y0)),
                                torch.tensor(float(cw)), torch.tensor(float(ch)))
    rng = np.random.default_rng(0)
    p = np.stack([rng.uniform(x0 + 3, x0 + cw - 4, 50), rng.uniform(y0 + 3, y0 + ch - 4, 50)], 1)
    uv = torch.tensor(p, dtype=torch.float32) * scale + offset
    got = sample_dt(torch.tensor(dt)[None, None], uv[None, None])[0, 0].numpy()
    np.testing.assert_allclose(got, 0.3 * p[:, 0] - 0.2 * p[:, 1] + 5.0, atol=RESIZE_TOL)


def _bilinear(img, u, v):
    H, W = img.shape
    u, v = np.clip(u, 0, W - 1), np.clip(v, 0, H - 1)
    c0, r0 = min(int(np.floor(u)), W - 2), min(int(np.floor(v)), H - 2)
    a, b = u - c0, v - r0
    return ((1 - a) * (1 - b) * img[r0, c0] + a * (1 - b) * img[r0, c0 + 1]
            + (1 - a) * b * img[r0 + 1, c0] + a * b * img[r0 + 1, c0 + 1])


@pytest.fixture(scope="module")
def dts():
    rng = np.random.default_rng(1)
    return rng.uniform(0, 10, (2, 3, 20, 30))


def test_sampling_and_loss_match_loop(dts):
    rng = np.random.default_rng(2)
    B, C, N = 2, 3, 40
    uv = np.stack([rng.uniform(-2, 31, (B, C, N)), rng.uniform(-2, 21, (B, C, N))], -1)
    boundary = rng.random((B, C, N)) < 0.5
    rho = rng.choice([0.0, 1.0], (B, C, N))
    D = sample_dt(torch.tensor(dts), torch.tensor(uv)).numpy()
    want = np.zeros(B)
    for b in range(B):
        for c in range(C):
            for i in range(N):
                d = _bilinear(dts[b, c], *uv[b, c, i])
                assert abs(D[b, c, i] - d) < 1e-12
                want[b] += rho[b, c, i] * boundary[b, c, i] * d * d
    got = silhouette_loss(torch.tensor(dts), torch.tensor(uv), torch.tensor(boundary),
                          torch.tensor(rho))
    np.testing.assert_allclose(got.numpy(), want, rtol=1e-12)


def test_gradient_matches_finite_differences(cams64):
    """d L_sil / d V through projection, the crop map and bilinear sampling (float64)."""
    rng = np.random.default_rng(3)
    cams = cams64[torch.tensor([2, 7])]
    B, C, N = 1, 2, 6
    V = torch.tensor(np.array([0.0, 0.0, 1.0]) + rng.normal(0, 0.3, (B, N, 3)),
                     requires_grad=True)
    ys, xs = np.mgrid[0:350, 0:350]
    disc = np.maximum(np.hypot(xs - 175.3, ys - 160.8) - 60.0, 0.0)  # a smooth-ish DT
    dt = torch.tensor(np.broadcast_to(disc, (B, C, 350, 350)).copy())
    scale = torch.full((B, C, 2), 0.5, dtype=torch.float64)
    offset = torch.full((B, C, 2), -80.0, dtype=torch.float64)
    boundary = torch.ones(B, C, N, dtype=torch.bool)

    def f(V):
        return silhouette_loss(dt, project_to_dt(V, cams, scale, offset), boundary)
    assert f(V).item() > 0
    assert torch.autograd.gradcheck(f, (V,), eps=1e-7, atol=1e-5)


def test_directional_weights_on_a_disc():
    """Points 5 px outside a disc silhouette: an outward model normal agrees with the DT
    gradient (rho 1); an inward one (the model lies outside, beyond the silhouette) gets 0."""
    ys, xs = np.mgrid[0:100, 0:100]
    dt = torch.tensor(np.maximum(np.hypot(xs - 50.2, ys - 49.7) - 20.0, 0.0))[None, None]
    ang = np.linspace(0, 2 * np.pi, 16, endpoint=False)
    radial = np.stack([np.cos(ang), np.sin(ang)], -1)
    uv = torch.tensor(np.array([50.2, 49.7]) + 25.0 * radial)[None, None]
    out = directional_weights(dt, uv, torch.tensor(radial)[None, None])
    np.testing.assert_array_equal(out.numpy(), 1.0)
    inward = directional_weights(dt, uv, -torch.tensor(radial)[None, None], 0.25)
    np.testing.assert_array_equal(inward.numpy(), 0.25)
    inside = torch.tensor(np.array([50.2, 49.7]) + 10.0 * radial)[None, None]  # D = 0: g = 0
    np.testing.assert_array_equal(
        directional_weights(dt, inside, -torch.tensor(radial)[None, None]).numpy(), 1.0)


def test_projected_normals_point_where_projection_moves(rig14, cams64):
    """Against numpy projection of V + h n with the lens distortion removed."""
    rng = np.random.default_rng(4)
    V = np.array([0.0, 0.0, 1.0]) + rng.normal(0, 0.4, (1, 20, 3))
    n = rng.normal(size=(1, 20, 3))
    n /= np.linalg.norm(n, axis=-1, keepdims=True)
    scale = torch.tensor(rng.uniform(0.3, 0.6, (1, len(rig14), 2)))
    got = projected_normals(torch.tensor(V), torch.tensor(n), cams64, scale).numpy()
    h = 1e-6
    for c, cam in enumerate(rig14):
        pin = cam.copy()
        pin.dist = np.zeros(5)
        step = (project(V[0] + h * n[0], pin) - project(V[0], pin)) * scale[0, c].numpy()
        cos = (step * got[0, c]).sum(-1) / np.linalg.norm(step, axis=-1) / np.linalg.norm(
            got[0, c], axis=-1)
        assert cos.min() > 1 - 1e-6


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_boundary_weights_are_directional_weights_on_the_boundary(rig14, cams64, dtype):
    """rho from the boundary vertices alone equals the all-vertex rho there, bit for bit (the
    loss reads it nowhere else), and is 1 elsewhere; a view without boundary vertices too."""
    from deepcap.losses.silhouette import boundary_weights

    rng = np.random.default_rng(6)
    B, C, N = 2, len(rig14), 300
    cams = cams64.to(dtype=dtype)
    V = torch.tensor(np.array([0.0, 0.0, 1.0]) + rng.normal(0, 0.4, (B, N, 3)), dtype=dtype)
    n = torch.nn.functional.normalize(torch.tensor(rng.normal(size=(B, N, 3)), dtype=dtype), dim=-1)
    scale = torch.full((B, C, 2), 350 / 1024, dtype=dtype)
    offset = torch.zeros(B, C, 2, dtype=dtype)
    uv = project_to_dt(V, cams, scale, offset)
    ys, xs = np.mgrid[0:350, 0:350]
    dt = torch.tensor(np.maximum(np.hypot(xs - 170.3, ys - 180.1) - 60.0, 0.0)
                      * rng.uniform(0.5, 1.5, (B, C, 1, 1)), dtype=dtype)
    boundary = torch.tensor(rng.random((B, C, N)) < rng.uniform(0.05, 0.5, (B, C, 1)))
    boundary[1, 3] = False
    want = directional_weights(dt, uv, projected_normals(V, n, cams, scale), 0.25)
    got = boundary_weights(dt, uv, V, n, cams, scale, boundary, 0.25)
    assert ((want == 0.25) & boundary).any() and ((want == 1) & boundary).any()
    np.testing.assert_array_equal(got[boundary].numpy(), want[boundary].numpy())
    np.testing.assert_array_equal(got[~boundary].numpy(), 1.0)


def test_bad_shapes(dts):
    uv = torch.zeros(2, 3, 5, 2, dtype=torch.float64)
    with pytest.raises(ShapeError, match="uv"):
        sample_dt(torch.tensor(dts), uv[:, :2])
    with pytest.raises(ShapeError, match="boundary"):
        silhouette_loss(torch.tensor(dts), uv, torch.ones(2, 3, 4, dtype=torch.bool))
    with pytest.raises(ShapeError, match="dt"):
        sample_dt(torch.tensor(dts[0]), uv)


def test_device_agreement(dts, device):
    rng = np.random.default_rng(5)
    uv = np.stack([rng.uniform(0, 29, (2, 3, 30)), rng.uniform(0, 19, (2, 3, 30))], -1)
    b = rng.random((2, 3, 30)) < 0.5
    ref = silhouette_loss(torch.tensor(dts), torch.tensor(uv), torch.tensor(b))
    got = silhouette_loss(torch.tensor(dts, device=device), torch.tensor(uv, device=device),
                          torch.tensor(b, device=device))
    np.testing.assert_allclose(got.cpu().numpy(), ref.numpy(), rtol=1e-12)


def _d2m_loop(dt, uv, boundary, radius):
    """Data-to-model term by plain loops: each contour pixel, its nearest boundary vertex."""
    B, C, H, W = dt.shape
    out = np.zeros(B)
    for b in range(B):
        for c in range(C):
            idx = np.flatnonzero(boundary[b, c])
            if not len(idx):
                continue
            for y in range(H):
                for x in range(W):
                    a = abs(dt[b, c, y, x])
                    if not (0 < a <= 0.55):
                        continue
                    d = np.hypot(uv[b, c, idx, 0] - x, uv[b, c, idx, 1] - y)
                    j = int(np.argmin(d))
                    if d[j] <= radius:
                        out[b] += d[j] ** 2
    return out


def test_data_to_model_matches_loop():
    """Contour pixels of a signed DT of two discs, boundary vertices on one disc and scattered:
    the loss equals the loop reference, with the radius cutting off far pairs."""
    rng = np.random.default_rng(3)
    B, C, S, N = 2, 2, 40, 60
    yy, xx = np.mgrid[0:S, 0:S]
    dts = np.zeros((B, C, S, S), np.float32)
    for b in range(B):
        for c in range(C):
            m = ((xx - 12 - b) ** 2 + (yy - 14) ** 2 < 36) | ((xx - 28) ** 2 + (yy - 26 + c) ** 2 < 25)
            dts[b, c] = signed_distance(m)
    uv = np.stack([rng.uniform(0, S, (B, C, N)), rng.uniform(0, S, (B, C, N))], -1)
    boundary = rng.uniform(size=(B, C, N)) < 0.4
    boundary[1, 1] = False  # a view with no boundary vertex adds nothing
    got = data_to_model_loss(torch.tensor(dts), torch.tensor(uv), torch.tensor(boundary),
                             radius_px=8.0)
    np.testing.assert_allclose(got.numpy(), _d2m_loop(dts, uv, boundary, 8.0), rtol=1e-10)
    # the default radius is 30 px of a 350-px crop, scaled to this 40-px DT
    np.testing.assert_allclose(
        data_to_model_loss(torch.tensor(dts), torch.tensor(uv), torch.tensor(boundary)).numpy(),
        _d2m_loop(dts, uv, boundary, 30 * S / 350), rtol=1e-10)


def test_data_to_model_pulls_the_outline_onto_an_uncovered_limb():
    """A model outline on a body's contour while the mask also has a limb the model misses:
    Eq. 11 does not see the limb (the same value with and without it); the data-to-model term
    does, and the extra gradient the limb brings moves the boundary vertices beside it out
    toward the limb, and no others."""
    S = 60
    yy, xx = np.mgrid[0:S, 0:S]
    body = (np.abs(xx - 25) <= 8) & (np.abs(yy - 30) <= 15)
    limb = (xx > 33) & (xx <= 41) & (np.abs(yy - 30) <= 2)

    def dt_of(m):
        return torch.tensor(np.abs(signed_distance(m)), dtype=torch.float64)[None, None]

    ys = np.array([y for y in np.arange(16.0, 45.0) if abs(y - 30) > 4])  # not at the joint
    uv = np.concatenate([np.stack([np.full_like(ys, 16.5), ys], -1),  # the body's sides
                         np.stack([np.full_like(ys, 33.5), ys], -1)])
    boundary = torch.ones(1, 1, len(uv), dtype=torch.bool)
    out = {}
    for name, m in (("body", body), ("limb", body | limb)):
        uv_t = torch.tensor(uv)[None, None].requires_grad_(True)
        d2m = data_to_model_loss(dt_of(m), uv_t, boundary)
        d2m.sum().backward()
        out[name] = (float(silhouette_loss(dt_of(m), uv_t, boundary)[0]), float(d2m[0]),
                     uv_t.grad[0, 0].numpy())
    assert out["limb"][0] == pytest.approx(out["body"][0], abs=1e-9)
    assert out["limb"][1] > out["body"][1] + 20  # the limb's ~20 contour pixels, 1-8 px away
    g = out["limb"][2] - out["body"][2]
    moved = np.flatnonzero(np.abs(g).sum(-1) > 1e-9)
    assert len(moved) and np.all(uv[moved, 0] == 33.5)  # the side facing the limb
    assert np.all(np.abs(uv[moved, 1] - 30) <= 12)  # beside the limb
    assert g[moved, 0].sum() < 0  # descent moves them out (+x), toward the limb


def test_data_to_model_kdtree_and_distance_matrix_agree():
    """The CPU k-d tree over all views and the per-view distance matrices (the GPU path) pick
    the same vertex for every contour pixel, including vertices far outside the crop and
    non-finite projections, which never match."""
    rng = np.random.default_rng(4)
    B, C, S, N = 2, 3, 50, 200
    yy, xx = np.mgrid[0:S, 0:S]
    dts = np.stack([np.stack([np.abs(signed_distance((xx - rng.uniform(15, 35)) ** 2 + (yy - 25)
                                                     ** 2 < rng.uniform(40, 150)))
                              for _ in range(C)]) for _ in range(B)])
    uv = np.stack([rng.uniform(-40, S + 40, (B, C, N)), rng.uniform(-40, S + 40, (B, C, N))], -1)
    uv[0, 0, :5] = [1e7, -1e7]
    uv[1, 2, :3] = np.nan
    boundary = rng.uniform(size=(B, C, N)) < 0.5
    boundary[0, 1] = False
    args = (contour_pixels(torch.tensor(dts)), torch.tensor(uv), torch.tensor(boundary), 6.0)
    v1, p1 = _nearest_boundary_vertex(*args, method="kdtree")
    v2, p2 = _nearest_boundary_vertex(*args, method="cdist")
    a = sorted(zip(p1.tolist(), v1.tolist()))
    b = sorted(zip(p2.tolist(), v2.tolist()))
    assert len(a) > 100 and a == b


def _sphere_beside_disc(C: int, B: int, centre: tuple[float, float], radius_px: float):
    """A 0.3 m icosphere 1 m in front of the rig (sample 0; later samples squashed and jittered),
    and the distance image of a disc in every 350 px view: V (B, N, 3), faces, scale, offset,
    dt (B, C, 350, 350)."""
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=3, radius=0.3)
    rng = np.random.default_rng(9)
    base = np.asarray(m.vertices) + [0.05, 0.0, 1.0]
    V = np.stack([base] + [base * [1.1, 0.9, 1.0] + rng.normal(0, 0.01, base.shape)
                           for _ in range(B - 1)])
    scale = torch.full((B, C, 2), 350 / 1024, dtype=torch.float64)
    offset = torch.zeros(B, C, 2, dtype=torch.float64)
    ys, xs = np.mgrid[0:350, 0:350]
    disc = np.hypot(xs - centre[0], ys - centre[1]) < radius_px
    dt = torch.tensor(np.abs(signed_distance(disc)), dtype=torch.float64).expand(B, C, 350, 350)
    return (torch.tensor(V), torch.as_tensor(np.asarray(m.faces), dtype=torch.long), scale,
            offset, dt)


def test_silhouette_term_adds_the_data_to_model_half_on_its_boundary(rig14, cams64):
    """``silhouette_term(data_to_model=True)`` is Eq. 11 plus ``data_to_model_loss`` of the same
    boundary set, and the second half is not zero for a sphere beside its mask's disc."""
    V, F_, scale, offset, dt = _sphere_beside_disc(len(rig14), 1, (175.0, 175.0), 70.0)
    eq11, boundary = silhouette_term(V, F_, cams64, dt, scale, offset)
    both, boundary2 = silhouette_term(V, F_, cams64, dt, scale, offset, data_to_model=True)
    assert torch.equal(boundary, boundary2)
    d2m = data_to_model_loss(dt, project_to_dt(V, cams64, scale, offset), boundary)
    assert float(d2m[0]) > 0
    np.testing.assert_allclose(both.numpy(), (eq11 + d2m).numpy(), rtol=1e-12)


@pytest.mark.parametrize("directional", [True, False])
def test_the_boundary_only_gradient_path_is_the_full_one(rig14, cams64, directional):
    """``boundary_silhouette`` (what training runs: only the boundary vertices through the
    differentiable projection and the DT sampling) against the term assembled from the
    all-vertex pieces: the same loss and the same gradient on every vertex, a sample with a
    missing view too."""
    from deepcap.layers.tensor_geometry import vertex_normals
    from deepcap.layers.visibility import boundary_vertices, coverage_mask
    from deepcap.losses.silhouette import boundary_silhouette, boundary_weights

    B, C = 2, len(rig14)
    V0, F_, scale, offset, dt = _sphere_beside_disc(C, B, (170.0, 180.0), 75.0)
    views = torch.ones(B, C, dtype=torch.bool)
    views[1, 3] = False

    V = V0.clone().requires_grad_(True)
    got, boundary = boundary_silhouette(V, F_, cams64, dt, scale, offset, views=views,
                                        directional=directional, data_to_model=True)
    g_got, = torch.autograd.grad(got.sum(), V)

    W = V0.clone().requires_grad_(True)
    uv = project_to_dt(W, cams64, scale, offset)
    want_boundary = boundary_vertices(uv.detach(), coverage_mask(uv.detach(), F_, (350, 350),
                                                                 method="outline"))
    want_boundary &= views[..., None]
    rho = (boundary_weights(dt, uv.detach(), W.detach(), vertex_normals(W.detach(), F_), cams64,
                            scale, want_boundary) if directional else None)
    want = (silhouette_loss(dt, uv, want_boundary, rho)
            + data_to_model_loss(dt, uv, want_boundary))
    g_want, = torch.autograd.grad(want.sum(), W)

    assert torch.equal(boundary, want_boundary) and not boundary[1, 3].any()
    assert float(want.min()) > 0
    np.testing.assert_allclose(got.detach().numpy(), want.detach().numpy(), rtol=1e-12)
    np.testing.assert_allclose(g_got.numpy(), g_want.numpy(), rtol=1e-9, atol=1e-12)
    assert (g_got.abs().sum(-1) > 0).sum() > 50  # the boundary vertices get the gradient
