"""Silhouette loss (Eq. 11): DT sampling convention, loop reference, gradients, rho."""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch

from deepcap.losses.silhouette import (
    crop_affine,
    directional_weights,
    project_to_dt,
    projected_normals,
    sample_dt,
    silhouette_loss,
)
from rig.errors import ShapeError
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
