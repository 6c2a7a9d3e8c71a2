"""Rig fixtures: the simulated 14-camera studio and variants for the file-format tests; the GL
renderer of the render and studio-scene tests."""

from __future__ import annotations

import numpy as np
import pytest

from rig.drivers.simulated.studio_rig import make_studio_rig
from rig.rig import Rig


@pytest.fixture
def rig14() -> Rig:
    """The simulated 14-camera ring rig (cam00..cam13, 5-coefficient distortion), seed 1."""
    return make_studio_rig(rng=np.random.default_rng(1))


def with_distortion(rig: Rig, n_coefficients: int, rng: np.random.Generator) -> Rig:
    """``rig`` with ``n_coefficients`` OpenCV coefficients per camera (4, 5, 8, 12 or 14): the
    rig's own k1 k2 p1 p2 k3, then small random k4 k5 k6, s1..s4, tx ty of realistic size."""
    out = rig.copy()
    scale = np.array([0, 0, 0, 0, 0, 1e-2, 1e-3, 1e-4, 1e-4, 1e-5, 1e-4, 1e-5, 1e-3, 1e-3])
    for cam in out:
        d = np.concatenate([cam.dist, np.zeros(14 - cam.dist.size)])
        d[5:] = rng.normal(0.0, 1.0, 9) * scale[5:]
        cam.dist = d[:n_coefficients].copy()
    return out


@pytest.fixture(params=[4, 5, 8, 12, 14], ids=lambda n: f"dist{n}")
def rig14_dist(request, rig14) -> Rig:
    """rig14 with 4, 5, 8, 12 and 14 distortion coefficients (one test per length)."""
    return with_distortion(rig14, request.param, np.random.default_rng(request.param))


@pytest.fixture
def rig14_underscore(rig14) -> Rig:
    """rig14 renamed cam_0 .. cam_13: sorting names as strings would put cam_10 before cam_2."""
    out = rig14.copy()
    for i, cam in enumerate(out):
        cam.name = f"cam_{i}"
    return out


def _assert_rigs_match(got: Rig, want: Rig, *, rtol: float = 0.0, R_atol: float = 0.0,
                       check_serial: bool = False) -> None:
    """Same names in the same order, same image sizes and lens models; K, dist and t equal to
    ``rtol`` (relative, elementwise), R to ``R_atol`` (absolute: entries are at most 1)."""
    assert got.names == want.names
    for g, w in zip(got, want, strict=True):
        assert g.image_size == w.image_size, g.name
        assert g.model == w.model, g.name
        assert g.dist.shape == w.dist.shape, g.name
        np.testing.assert_allclose(g.K, w.K, rtol=rtol, atol=0, err_msg=g.name)
        np.testing.assert_allclose(g.dist, w.dist, rtol=rtol, atol=0, err_msg=g.name)
        np.testing.assert_allclose(g.t_cam_world, w.t_cam_world, rtol=rtol, atol=0,
                                   err_msg=g.name)
        np.testing.assert_allclose(g.R_cam_world, w.R_cam_world, rtol=0, atol=R_atol,
                                   err_msg=g.name)
        if check_serial:
            assert g.serial == w.serial


@pytest.fixture
def assert_rigs_match():
    """The comparison ``assert_rigs_match(got, want, *, rtol=0, R_atol=0, check_serial=False)``
    (a fixture, so test modules need not import from conftest)."""
    return _assert_rigs_match


@pytest.fixture
def distorted():
    """``distorted(rig, n_coefficients, rng)``: :func:`with_distortion` as a fixture."""
    return with_distortion


@pytest.fixture(scope="module")
def renderer1():
    """A :class:`rig.render.Renderer` of SIZE x SIZE px (tests/rig/render/references.py), one
    sample per pixel, for the tests of a module."""
    from rig.render import Renderer
    from tests.rig.render.references import SIZE

    with Renderer(SIZE, SIZE, supersample=1) as r:
        yield r
