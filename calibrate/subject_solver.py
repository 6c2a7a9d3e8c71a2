"""The robust bundle adjustment of :mod:`calibrate.subject_refine` (its module doc states the
problem): the cameras' changes ``(phi, dC)`` and the points, the residuals and their analytic
Jacobian, the gauge and prior rows, Levenberg-Marquardt on the iteratively reweighted normal
equations with the points eliminated by the Schur complement of their 3 x 3 blocks, and the
free cameras' covariance.

Shapes: C cameras, Cf free cameras, N points, O observations.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal, overload

import cv2
import numpy as np

from calibrate.subject_observations import Observations
from rig.geometry.rotations import _skew, rodrigues_to_matrix
from rig.rig import Rig

#: stiffness of the gauge rows (radians and metres, against pixels): 1e6 holds them to about
#: 1e-9 rad and 1 nm against the pixel residuals of thousands of keypoints, while the reduced
#: camera system (at most 84 x 84) stays well within float64
GAUGE_WEIGHT = 1e6


def left_jacobian(phi: np.ndarray) -> np.ndarray:
    """(..., 3, 3) SO(3) left Jacobian ``J_l(phi)``: ``exp([phi + d]) = exp([J_l d]) exp([phi])``
    to first order in d (series near 0)."""
    phi = np.asarray(phi, dtype=np.float64)
    t2 = np.sum(phi * phi, axis=-1)[..., None, None]
    small = t2 < 1e-8
    t = np.sqrt(np.where(small, 1.0, t2))
    a = np.where(small, 0.5 - t2 / 24.0, (1.0 - np.cos(t)) / np.where(small, 1.0, t2))
    b = np.where(small, 1.0 / 6.0 - t2 / 120.0, (t - np.sin(t)) / (np.where(small, 1.0, t2) * t))
    S = _skew(phi)
    return np.eye(3) + a * S + b * (S @ S)


def changed_pose(R0_cam_world: np.ndarray, centre0_world: np.ndarray, phi: np.ndarray,
                 dC: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``R_cam_world`` (3, 3) and ``t_cam_world`` (3,) of a board pose changed by the world-frame
    rotation ``phi`` (3,) and centre move ``dC`` (3,) (module doc)."""
    R = R0_cam_world @ rodrigues_to_matrix(phi).T
    return R, -R @ (centre0_world + dC)


class Problem:
    """One solve's unknowns: the free cameras' (phi, dC) (Cf, 6) and the points (N, 3);
    residuals 2 per observation (px times sqrt(weight)) and the gauge rows ``G p`` on the
    stacked camera parameters p (6 Cf,)."""

    def __init__(self, rig: Rig, obs: Observations, free: np.ndarray, gauge_rows: str,
                 prior_weights: np.ndarray | None = None) -> None:
        self.rig, self.obs = rig, obs
        self.free = np.asarray(free, dtype=np.int64)  # (Cf,) camera indices
        self.slot = np.full(len(rig), -1, dtype=np.int64)
        self.slot[self.free] = np.arange(len(self.free))
        self.R0 = np.stack([c.R_cam_world for c in rig.cameras])  # (C, 3, 3)
        self.o0 = rig.centers_world()  # (C, 3)
        self.sqw = np.sqrt(obs.w)
        self.by_cam = [np.flatnonzero(obs.cam == c) for c in range(len(rig))]
        spread = self.o0 - self.o0.mean(axis=0)
        spread /= max(float(np.linalg.norm(spread, axis=1).sum()), 1e-12)
        # gauge rows: "mean" (mean phi, mean dC, spread: 7), "scale" (spread: 1), "none"
        n = 6 * len(self.free)
        G = np.zeros((7 if gauge_rows == "mean" else 1 if gauge_rows == "scale" else 0, n))
        for k, c in enumerate(self.free):
            if gauge_rows == "mean":
                G[0:3, 6 * k: 6 * k + 3] = np.eye(3) / len(rig)
                G[3:6, 6 * k + 3: 6 * k + 6] = np.eye(3) / len(rig)
            if len(G):
                G[-1, 6 * k + 3: 6 * k + 6] = spread[c]
        self.G = GAUGE_WEIGHT * G
        if prior_weights is not None:  # (6,) per camera: sigma_px / prior sigma (phi, dC)
            self.G = np.vstack([self.G, np.diag(np.tile(prior_weights, len(self.free)))])

    def full(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """phi (C, 3) and dC (C, 3) of stacked free-camera parameters p (Cf, 6); zero for the
        held cameras."""
        phi = np.zeros((len(self.rig), 3))
        dC = np.zeros((len(self.rig), 3))
        phi[self.free], dC[self.free] = p[:, :3], p[:, 3:]
        return phi, dC

    def poses(self, p: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """R_cam_world (C, 3, 3) and centres (C, 3)."""
        phi, dC = self.full(p)
        return np.einsum("cij,ckj->cik", self.R0, rodrigues_to_matrix(phi)), self.o0 + dC

    @overload
    def evaluate(self, p: np.ndarray, X: np.ndarray, jacobian: Literal[True] = ...
                 ) -> tuple[np.ndarray, np.ndarray, np.ndarray]: ...

    @overload
    def evaluate(self, p: np.ndarray, X: np.ndarray, jacobian: Literal[False]
                 ) -> tuple[np.ndarray, None, None]: ...

    @overload
    def evaluate(self, p: np.ndarray, X: np.ndarray, jacobian: bool
                 ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]: ...

    def evaluate(self, p: np.ndarray, X: np.ndarray, jacobian: bool = True
                 ) -> tuple[np.ndarray, np.ndarray | None, np.ndarray | None]:
        """Weighted residuals r (O, 2) and, with ``jacobian``, d r / d X (O, 2, 3) and
        d r / d (phi, dC) of the observation's camera (O, 2, 6) (zero for held cameras);
        without, ``None`` for both."""
        R, o = self.poses(p)
        obs = self.obs
        O = len(obs.cam)
        r = np.empty((O, 2))
        JX = np.empty((O, 2, 3)) if jacobian else None
        Jc = np.zeros((O, 2, 6)) if jacobian else None
        Jl = left_jacobian(self.full(p)[0]) if jacobian else None
        for c, idx in enumerate(self.by_cam):
            if len(idx) == 0:
                continue
            d = X[obs.point[idx]] - o[c]  # (n, 3)
            uv, A = _project_cam(d @ R[c].T, self.rig[c])
            r[idx] = (uv - obs.uv[idx]) * self.sqw[idx, None]
            if JX is None or Jc is None or Jl is None:  # not jacobian
                continue
            Jx = (A * self.sqw[idx, None, None]) @ R[c]  # X_cam = R (X - o)
            JX[idx] = Jx
            if self.slot[c] >= 0:
                # d X_cam / d phi = R [X - o]_x J_l(phi), d X_cam / d o = -R
                Jc[idx, :, :3] = Jx @ _skew(d) @ Jl[c]
                Jc[idx, :, 3:] = -Jx
        return r, JX, Jc


def _project_cam(X_cam: np.ndarray, cam) -> tuple[np.ndarray, np.ndarray]:
    """(P, 3) camera-frame points -> (P, 2) pixels and (P, 2, 3) d uv / d X_cam (OpenCV's lens
    model: ``cv2.projectPoints`` at the identity pose, whose d/d tvec is d/d X_cam)."""
    if len(X_cam) == 0:
        return np.zeros((0, 2)), np.zeros((0, 2, 3))
    uv, J = cv2.projectPoints(X_cam.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), cam.K, cam.dist)
    return uv.reshape(-1, 2), J[:, 3:6].reshape(-1, 2, 3)


def robust_sigma(r: np.ndarray) -> float:
    """Per-coordinate scale of (O, 2) residuals from their norms' median (Rayleigh)."""
    n = np.linalg.norm(r, axis=-1)
    return float(np.median(n) / 1.1774) if n.size else float("nan")


def soft_l1(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``rho(z) = 2 (sqrt(1 + z) - 1)`` and ``rho'(z)`` of squared scaled residuals z."""
    s = np.sqrt(1.0 + z)
    return 2.0 * (s - 1.0), 1.0 / s


@dataclass
class Solve:
    p: np.ndarray
    """(Cf, 6) free cameras' (phi, dC)."""
    X: np.ndarray
    """(N, 3) points."""
    problem: Problem
    residual_px: np.ndarray
    """(O, 2) unweighted residuals."""
    reduced: np.ndarray
    """(6 Cf, 6 Cf) the camera block of J^T W J with the points eliminated (robust weights
    W = rho', gauge rows included)."""
    iterations: int


@dataclass
class _Normal:
    """The robust Gauss-Newton normal equations at one estimate: cost, point blocks Hpp
    (N, 3, 3) and gradients gp (N, 3), camera block Hcc (6Cf, 6Cf) and gradient gc (6Cf,)
    (gauge rows included), the coupling Wcp (N, 6Cf, 3), residuals r (O, 2)."""

    cost: float
    Hpp: np.ndarray
    gp: np.ndarray
    Hcc: np.ndarray
    gc: np.ndarray
    Wcp: np.ndarray
    r: np.ndarray

    def reduced(self, mu: float = 0.0) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """The Schur-reduced system ``S dp = b`` with LM damping ``mu`` (diagonal scaling) on
        every block, and the damped point blocks' inverses (N, 3, 3)."""
        Hpp = self.Hpp + mu * self.Hpp * np.eye(3) + 1e-12 * np.eye(3)
        inv = np.linalg.inv(Hpp)
        Y = self.Wcp @ inv  # (N, 6Cf, 3)
        nc = self.Hcc.shape[0]
        Yf = Y.transpose(1, 0, 2).reshape(nc, -1)  # (6Cf, 3N): one BLAS product below
        S = (self.Hcc + mu * np.diag(np.diag(self.Hcc))
             - Yf @ self.Wcp.transpose(1, 0, 2).reshape(nc, -1).T)
        b = -self.gc + Yf @ self.gp.reshape(-1)
        return S, b, inv


def _normal_equations(prob: Problem, p: np.ndarray, X: np.ndarray, loss_scale: float
                      ) -> _Normal:
    r, JX, Jc = prob.evaluate(p, X)
    rho, w = soft_l1(np.sum(r * r, axis=1) / loss_scale**2)
    obs = prob.obs
    N, nf = len(X), len(prob.free)
    Hpp = np.zeros((N, 3, 3))
    np.add.at(Hpp, obs.point, w[:, None, None] * np.einsum("oki,okj->oij", JX, JX))
    gp = np.zeros((N, 3))
    np.add.at(gp, obs.point, w[:, None] * np.einsum("oki,ok->oi", JX, r))
    g = prob.G @ p.reshape(-1)
    Hcc = prob.G.T @ prob.G
    gc = prob.G.T @ g
    Wcp = np.zeros((N, nf, 6, 3))
    slot = prob.slot[obs.cam]
    fr = np.flatnonzero(slot >= 0)
    if nf:
        Jf, wf = Jc[fr], w[fr]
        Hd = np.zeros((nf, 6, 6))
        np.add.at(Hd, slot[fr], np.einsum("o,oki,okj->oij", wf, Jf, Jf))
        gcam = np.zeros((nf, 6))
        np.add.at(gcam, slot[fr], wf[:, None] * np.einsum("oki,ok->oi", Jf, r[fr]))
        for k in range(nf):
            Hcc[6 * k: 6 * k + 6, 6 * k: 6 * k + 6] += Hd[k]
        gc = gc + gcam.reshape(-1)
        # one observation per (camera, point): its coupling block sits at (point, slot)
        Wcp[obs.point[fr], slot[fr]] = np.einsum("o,oki,okj->oij", wf, Jf, JX[fr])
    cost = 0.5 * loss_scale**2 * float(rho.sum()) + 0.5 * float(g @ g)
    return _Normal(cost, Hpp, gp, Hcc, gc, Wcp.reshape(N, 6 * nf, 3), r)


def solve(rig: Rig, obs: Observations, free: np.ndarray, gauge_rows: str, loss_scale: float,
          X0: np.ndarray, *, prior_scale_px: float, prior_rotation_deg: float | None,
          prior_centre_mm: float | None, max_iterations: int, tolerance: float) -> Solve:
    """Levenberg-Marquardt on the robust cost (iteratively reweighted: soft-L1 weights
    ``rho'``) with the points eliminated by the Schur complement of their 3 x 3 blocks, as
    :mod:`calibrate.bundle` eliminates board poses.

    Args:
        free: (Cf,) the cameras solved; gauge_rows: "mean", "scale" or "none" (:class:`Problem`);
            loss_scale: the soft-L1 scale, px; X0: (N, 3) the points' start.
        prior_scale_px: the residual scale that weighs the prior rows against the pixels;
            prior_rotation_deg, prior_centre_mm: the prior's standard deviations (no prior when
            either is ``None``); max_iterations, tolerance: when a solve ends
            (:class:`calibrate.subject_refine.SubjectRefineConfig`).
    """
    prior = None
    if prior_rotation_deg is not None and prior_centre_mm is not None:
        prior = prior_scale_px / np.repeat([np.radians(prior_rotation_deg),
                                            prior_centre_mm / 1000.0], 3)
    prob = Problem(rig, obs, free, gauge_rows, prior)
    p = np.zeros((len(prob.free), 6))
    X = X0.copy()
    ne = _normal_equations(prob, p, X, loss_scale)
    mu, it = 1e-4, 0
    for it in range(1, max_iterations + 1):  # noqa: B007 - reported
        S, b, inv = ne.reduced(mu)
        dp = np.linalg.solve(S, b) if len(b) else np.zeros(0)
        dX = -np.einsum("nij,nj->ni", inv, ne.gp + np.einsum("naj,a->nj", ne.Wcp, dp))
        new = _normal_equations(prob, p + dp.reshape(-1, 6), X + dX, loss_scale)
        if new.cost <= ne.cost:
            decrease = (ne.cost - new.cost) / max(ne.cost, 1e-300)
            p, X, ne = p + dp.reshape(-1, 6), X + dX, new
            mu = max(mu / 3.0, 1e-10)
            if decrease < tolerance:
                break
        else:
            mu *= 8.0
            if mu > 1e6:
                break
    return Solve(p, X, prob, ne.r / prob.sqw[:, None], ne.reduced(0.0)[0], it)


def camera_covariance(sol: Solve, sigma_px: float) -> np.ndarray:
    """(Cf, 6, 6) covariance of the free cameras' (phi, dC), points eliminated (module doc)."""
    n = len(sol.problem.free)
    if n == 0:
        return np.zeros((0, 6, 6))
    cov = sigma_px**2 * np.linalg.pinv(sol.reduced, rcond=1e-15, hermitian=True)
    k = np.arange(n)
    return cov.reshape(n, 6, n, 6)[k, :, k, :]


def apply_changes(rig0: Rig, phi: np.ndarray, dC: np.ndarray, which: list[int]) -> Rig:
    """A copy of ``rig0`` with the cameras ``which`` changed by phi (C, 3) and dC (C, 3)."""
    out = rig0.copy()
    for c in which:
        cam = rig0[c]
        R, t = changed_pose(cam.R_cam_world, cam.center_world, phi[c], dC[c])
        out.cameras[c] = cam.with_pose(R, t)
    return out

