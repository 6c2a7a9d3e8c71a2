"""Whether a camera's change is accepted by :mod:`calibrate.subject_refine` (its module doc,
"Gauge" and "Uncertainty and refusal"): the change in the gauge of the board cameras (the
least-median similarity onto the board poses), its Mahalanobis distance against the chi-square
quantile of 6 degrees of freedom, and the widening of the Jacobian's standard deviations for
correlated keypoint errors.

Shapes: C cameras, O observations.
"""

from __future__ import annotations

import numpy as np

from calibrate.subject_observations import Observations
from calibrate.subject_scores import loo_median
from calibrate.subject_solver import Solve, apply_changes
from rig.geometry.alignment import align_points
from rig.geometry.rotations import matrix_to_rodrigues
from rig.rig import Rig

#: lags summed at most (frames), and the correlation below which the sum stops
MAX_LAG, MIN_CORRELATION = 50, 0.05
#: the widening is capped here
MAX_INFLATION = 10.0


def correlation_inflation(obs: Observations, residual_px: np.ndarray, frames: np.ndarray,
                          sigma_px: float) -> float:
    """How much correlated keypoint errors widen the Jacobian's standard deviations:
    ``sqrt(1 + 2 sum_k rho_k)``, the variance factor of the mean of a correlated series, with
    ``rho_k`` the correlation of each (camera, landmark) residual with the one k frames later
    (pooled over tracks and both coordinates; residuals over 5 sigma left out), summed from
    k = 1 while it stays above :data:`MIN_CORRELATION` (Geyer's initial positive sequence,
    at most :data:`MAX_LAG` lags), capped at :data:`MAX_INFLATION`. For an AR(1) series this is
    ``sqrt((1 + rho) / (1 - rho))``; for white noise smoothed by an n-tap moving average,
    sqrt(n).

    Args:
        obs: the observations; residual_px: (O, 2); frames: (F,) trigger index of each row of
            ``obs.point_frame``; sigma_px: the residual scale.
    """
    f = frames[obs.point_frame[obs.point]]
    ok = np.linalg.norm(residual_px, axis=1) <= 5.0 * 1.1774 * sigma_px
    n_lm = int(obs.point_landmark.max(initial=0)) + 1
    key = (obs.cam * n_lm + obs.point_landmark[obs.point])[ok]
    if not ok.any():
        return 1.0
    f = f[ok] - f[ok].min()
    tracks = np.full((int(key.max()) + 1, int(f.max()) + 1 + MAX_LAG, 2), np.nan)
    tracks[key, f] = residual_px[ok]  # (tracks, frames + MAX_LAG, 2), NaN where none
    total = 0.0
    for k in range(1, MAX_LAG + 1):
        a, b = tracks[:, :-MAX_LAG], tracks[:, k: tracks.shape[1] - MAX_LAG + k]
        both = np.isfinite(a[..., 0]) & np.isfinite(b[..., 0])
        if both.sum() < 10:
            break
        a, b = a[both], b[both]
        rho = float(np.sum(a * b) / max(np.sqrt(np.sum(a * a) * np.sum(b * b)), 1e-300))
        if rho < MIN_CORRELATION:
            break
        total += rho
    return float(min(np.sqrt(1.0 + 2.0 * total), MAX_INFLATION))

def similarity_to_board(rig0: Rig, R: np.ndarray, o: np.ndarray, arm_m: float
                         ) -> tuple[np.ndarray, np.ndarray, float, np.ndarray]:
    """Least-median similarity ``X_board = s R_b X + t`` mapping solved poses (R_cam_world
    (C, 3, 3), centres (C, 3)) onto the board calibration's: the rotation from the cameras'
    axes (Kabsch on each camera's 3 axis directions and their negatives, so no translation),
    then scale and translation from the centres by least squares. Every pair of cameras
    proposes one; the one with the smallest median camera error (centre error plus ``arm_m``
    times the rotation error) wins and is refitted on the cameras within 3 x that median.
    Returns R_b (3, 3), t (3,), s and the per-camera errors (C,) after it (m)."""
    axes = np.concatenate([R, -R], axis=1)  # (C, 6, 3): rows of R_cam_world = camera axes
    R0 = np.stack([c.R_cam_world for c in rig0.cameras])
    axes0 = np.concatenate([R0, -R0], axis=1)
    o0 = rig0.centers_world()
    C = len(rig0)

    def fit(idx):
        Rb = align_points(axes[idx].reshape(-1, 3), axes0[idx].reshape(-1, 3))[0]
        a = o[idx] @ Rb.T
        da, d0 = a - a.mean(0), o0[idx] - o0[idx].mean(0)
        den = float(np.sum(da * da))
        sc = float(np.sum(da * d0) / den) if len(idx) >= 2 and den > 0 else 1.0
        t = o0[idx].mean(0) - sc * a.mean(0)
        dR = np.einsum("ij,cjk,ckl->cil", Rb, np.swapaxes(R, 1, 2), R0)  # R_b R_wc R0_cw
        ang = np.arccos(np.clip((np.trace(dR, axis1=1, axis2=2) - 1) / 2, -1.0, 1.0))
        err = np.linalg.norm(sc * o @ Rb.T + t - o0, axis=1) + arm_m * ang
        return Rb, t, sc, err

    best = fit(np.arange(C))
    if C >= 3:
        for i in range(C):
            for j in range(i + 1, C):
                cand = fit(np.array([i, j]))
                if np.median(cand[3]) < np.median(best[3]):
                    best = cand
        inl = best[3] <= 3.0 * max(np.median(best[3]), 1e-9)
        if inl.sum() >= 2:
            best = fit(np.flatnonzero(inl))
    return best


def significance(phi: np.ndarray, dC: np.ndarray, cov: np.ndarray, inflation: float
                  ) -> tuple[float, float, float]:
    """Mahalanobis distance of (phi, dC) (6,) under cov (6, 6) x inflation^2, and the standard
    deviations (rad, m) along the rotation's and the move's own directions."""
    x = np.concatenate([phi, dC])
    c = cov * inflation**2
    d2 = float(x @ np.linalg.pinv(c, rcond=1e-12, hermitian=True) @ x)

    def along(v, block):
        n = np.linalg.norm(v)
        u = v / n if n > 0 else np.ones(3) / np.sqrt(3.0)
        return float(np.sqrt(max(u @ block @ u, 0.0)))

    return np.sqrt(max(d2, 0.0)), along(phi, c[:3, :3]), along(dC, c[3:, 3:])

def chi2_6(q: float) -> float:
    from scipy.stats import chi2

    return float(chi2.ppf(q, 6))


def change_in_board_gauge(rig: Rig, sol: Solve) -> tuple[np.ndarray, np.ndarray]:
    """phi (C, 3) and dC (C, 3) of a solve held by the mean pose of all cameras, tested in the
    gauge of the board cameras that did not move: the solution aligned to the board poses
    ``rig`` by a least-median similarity (:func:`similarity_to_board`; a moved camera drags no
    one)."""
    R_s, o_s = sol.problem.poses(sol.p)
    arm = float(np.median(np.linalg.norm(rig.centers_world() - np.median(sol.X, 0), axis=1)))
    Rb, tb, sb, _ = similarity_to_board(rig, R_s, o_s, arm)
    # R_world_cam' = Rb R_world_cam, o' = sb Rb o + tb, against the board's
    phi = matrix_to_rodrigues(np.einsum("ij,cjk,ckl->cil", Rb, np.swapaxes(R_s, 1, 2),
                                        np.stack([c.R_cam_world for c in rig.cameras])))
    return phi, sb * o_s @ Rb.T + tb - rig.centers_world()


def held_out_refusals(rig: Rig, phi: np.ndarray, dC: np.ndarray, candidates: list[int],
                      uv: np.ndarray, w: np.ndarray) -> set[int]:
    """The cameras of ``candidates`` whose change phi (C, 3), dC (C, 3) the held-out keypoints
    (F, C, M, 2) / weights (F, C, M) do not support: the camera's leave-one-out error there
    with every candidate's change is not lower than with its own board pose back."""
    trial = apply_changes(rig, phi, dC, candidates)
    worse = set()
    for c in candidates:
        back = trial.copy()
        back.cameras[c] = rig[c].copy()
        if not loo_median(trial, uv, w, c) < loo_median(back, uv, w, c):
            worse.add(c)
    return worse
