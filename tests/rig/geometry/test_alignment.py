"""rig.geometry.alignment against independent references: scipy's Kabsch
(Rotation.align_vectors), a known similarity transform, scipy's least-squares fit of the
similarity (Umeyama's scale) and roma's torch registration."""

from __future__ import annotations

import numpy as np
import pytest
import roma
import torch
from scipy.optimize import least_squares
from scipy.spatial.transform import Rotation

from rig.errors import ShapeError
from rig.geometry.alignment import align_points

#: Closed forms against closed forms on well-spread points: float64 round-off (measured 1e-15).
EXACT_TOL = 1e-12
#: Against scipy's Levenberg-Marquardt run to xtol 1e-15: where it stops (measured 2e-9).
SCIPY_FIT_TOL = 1e-8


def _case(rng, shape=(), n=20, noise=0.01):
    src = rng.normal(size=shape + (n, 3))
    R = Rotation.random(random_state=rng).as_matrix()
    s, t = 1.7, np.array([0.3, -2.0, 1.1])
    dst = s * src @ R.T + t + rng.normal(0.0, noise, src.shape)
    return src, dst, rng.uniform(0.1, 2.0, shape + (n,))


def test_known_similarity_is_recovered_exactly():
    rng = np.random.default_rng(0)
    src = rng.normal(size=(10, 3))
    R = Rotation.from_rotvec([0.4, -2.2, 0.9]).as_matrix()
    dst = 0.8 * src @ R.T + [1.0, 2.0, -3.0]
    R_est, t_est, s_est = align_points(src, dst, scale=True)
    np.testing.assert_allclose(R_est, R, atol=EXACT_TOL)
    np.testing.assert_allclose(t_est, [1.0, 2.0, -3.0], atol=EXACT_TOL)
    assert abs(s_est - 0.8) < EXACT_TOL
    # without scale: the same rotation, s = 1, and t the best for it
    R_r, t_r, s_r = align_points(src, dst)
    np.testing.assert_allclose(R_r, R, atol=EXACT_TOL)
    assert s_r == 1.0
    np.testing.assert_allclose(t_r, dst.mean(0) - R @ src.mean(0), atol=EXACT_TOL)


def test_rotation_equals_scipy_kabsch_with_weights():
    rng = np.random.default_rng(1)
    src, dst, w = _case(rng, noise=0.2)
    R, t, _ = align_points(src, dst, w)
    m_src, m_dst = np.average(src, 0, w), np.average(dst, 0, w)
    expected, _ = Rotation.align_vectors(dst - m_dst, src - m_src, weights=w)
    np.testing.assert_allclose(R, expected.as_matrix(), atol=EXACT_TOL)
    np.testing.assert_allclose(t, m_dst - R @ m_src, atol=EXACT_TOL)


def test_scale_equals_a_least_squares_fit_of_the_similarity():
    rng = np.random.default_rng(2)
    src, dst, w = _case(rng, noise=0.3)
    R, t, s = align_points(src, dst, w, scale=True)

    def residual(p):
        Rp = Rotation.from_rotvec(p[:3]).as_matrix()
        return (np.sqrt(w)[:, None] * (np.exp(p[6]) * src @ Rp.T + p[3:6] - dst)).ravel()

    fit = least_squares(residual, np.zeros(7), method="lm", xtol=1e-15, ftol=1e-15, gtol=1e-15)
    np.testing.assert_allclose(R, Rotation.from_rotvec(fit.x[:3]).as_matrix(), atol=SCIPY_FIT_TOL)
    np.testing.assert_allclose(t, fit.x[3:6], atol=SCIPY_FIT_TOL)
    assert abs(s - np.exp(fit.x[6])) < SCIPY_FIT_TOL
    # Umeyama's formula, written out: s = tr(D S) / (weighted variance of src)
    m_src = np.average(src, 0, w)
    var = np.average(((src - m_src) ** 2).sum(-1), weights=w)
    cov = np.einsum("p,pi,pj->ij", w / w.sum(), dst - np.average(dst, 0, w), src - m_src)
    S = np.linalg.svd(cov, compute_uv=False)
    assert abs(s - (S[0] + S[1] + np.sign(np.linalg.det(cov)) * S[2]) / var) < EXACT_TOL


def test_a_mirror_image_gives_a_rotation_not_a_reflection():
    rng = np.random.default_rng(3)
    src = rng.normal(size=(15, 3))
    dst = src * [1.0, 1.0, -1.0]  # reflected: the best orthogonal map has det -1
    R, _, s = align_points(src, dst, scale=True)
    assert abs(np.linalg.det(R) - 1.0) < EXACT_TOL
    expected, _ = Rotation.align_vectors(dst - dst.mean(0), src - src.mean(0))
    np.testing.assert_allclose(R, expected.as_matrix(), atol=EXACT_TOL)
    assert 0 < s < 1  # a rotation fits a mirror image badly: the scale shrinks


def test_any_batch_shape():
    rng = np.random.default_rng(4)
    src, dst, w = _case(rng, shape=(2, 3), n=8)
    R, t, s = align_points(src, dst, w, scale=True)
    assert R.shape == (2, 3, 3, 3) and t.shape == (2, 3, 3) and s.shape == (2, 3)
    for i in range(2):
        for j in range(3):
            Ri, ti, si = align_points(src[i, j], dst[i, j], w[i, j], scale=True)
            np.testing.assert_allclose(R[i, j], Ri, atol=EXACT_TOL)
            np.testing.assert_allclose(t[i, j], ti, atol=EXACT_TOL)
            assert abs(s[i, j] - si) < EXACT_TOL


@pytest.mark.parametrize("scale", [False, True])
def test_roma_solves_the_same_problem_in_torch(scale):
    """The torch callers use roma.rigid_points_registration: same arguments, same result."""
    rng = np.random.default_rng(5)
    src, dst, w = _case(rng, shape=(4,), noise=0.1)
    R, t, s = align_points(src, dst, w, scale=scale)
    out = roma.rigid_points_registration(*(torch.from_numpy(a) for a in (src, dst, w)),
                                         compute_scaling=scale)
    np.testing.assert_allclose(out[0].numpy(), R, atol=EXACT_TOL)
    np.testing.assert_allclose(out[1].numpy(), t, atol=EXACT_TOL)
    if scale:
        np.testing.assert_allclose(out[2].numpy(), s, atol=EXACT_TOL)


def test_bad_input():
    with pytest.raises(ShapeError):
        align_points(np.zeros((5, 3)), np.zeros((6, 3)))
    with pytest.raises(ShapeError):
        align_points(np.zeros((5, 2)), np.zeros((5, 2)))
