"""Remeshing helpers: the remeshed template straddles the fine surface."""

from __future__ import annotations

import numpy as np

from capture.template.cleanup import fit_to_surface
from capture.template.report import sample_surface, signed_distance

RADIUS_M = 0.1


def _icosphere(subdivisions: int):
    import trimesh

    m = trimesh.creation.icosphere(subdivisions=subdivisions, radius=RADIUS_M)
    return np.asarray(m.vertices, dtype=np.float64), np.asarray(m.faces, dtype=np.int64)


def test_fit_to_surface_straddles_a_sphere():
    coarse_v, coarse_f = _icosphere(2)  # 162 vertices on the sphere, chords inside
    fine_v, fine_f = _icosphere(5)
    rng = np.random.default_rng(0)

    def radial_error(v):
        p = sample_surface(v, coarse_f, 20000, rng)
        return np.linalg.norm(p, axis=1) - RADIUS_M  # exact sphere, independent of the fit

    before = radial_error(coarse_v)
    fitted = fit_to_surface(coarse_v, coarse_f, fine_v, fine_f)
    after = radial_error(fitted)
    # chords of a 162-vertex sphere: about 1 mm inside on average; the fit centres them
    assert before.mean() < -0.0008
    assert abs(after.mean()) < 0.25 * abs(before.mean())
    assert np.abs(after).mean() < 0.6 * np.abs(before).mean()


def test_signed_distance_sign_and_size():
    v, f = _icosphere(4)
    rng = np.random.default_rng(1)
    d = rng.normal(size=(500, 3))
    d /= np.linalg.norm(d, axis=1, keepdims=True)
    r = rng.uniform(0.05, 0.15, 500)
    sd = signed_distance(d * r[:, None], v, f)
    # the icosphere's facets lie up to 0.1 mm inside the sphere
    np.testing.assert_allclose(sd, r - RADIUS_M, atol=2e-4)
