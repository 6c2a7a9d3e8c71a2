"""Refining the extrinsics from the subject: a bundle adjustment over a person's 2D keypoints
(``studio keypoints`` output) for cameras that moved a little since the board session, the
board calibration holding scale and world frame (issue 15; anipose refines its calibration from
an animal's keypoints the same way).

**Problem.** Keypoint ``(f, m)`` of frame f and landmark m, seen in camera c at pixel
``u_fcm`` with confidence ``w_fcm``, is a world point ``X_fm`` (3,). Camera c keeps its lens
(K, dist held) and has the pose of the board calibration changed by a rotation ``phi_c`` (3,)
and a move of its centre ``dC_c`` (3,), both in the world frame::

    R_world_cam = exp([phi_c]_x) R0_world_cam,   o_c = o0_c + dC_c,
    R_cam_world = R_world_cam^T,   t_cam_world = -R_cam_world o_c,

so ``|phi_c|`` is the camera's rotation change and ``|dC_c|`` its centre's move. Minimised over
every ``X_fm`` and the free cameras' ``(phi_c, dC_c)``::

    sum rho(w_fcm |pi_c(X_fm) - u_fcm|^2)

with ``pi_c`` OpenCV's projection (``cv2.projectPoints``, as :mod:`calibrate.bundle`), a
robust ``rho`` (soft-L1, ``rho(z) = 2 (sqrt(1 + z) - 1)`` of ``z = r^2 / s^2``, scale
:attr:`SubjectRefineConfig.loss_scale_px`) and, by default, a Gaussian prior on each camera's
change (``prior_rotation_deg``, ``prior_centre_mm``: how far a camera may have moved; a MAP
estimate). Solved by Levenberg-Marquardt on the iteratively reweighted normal equations with
the points eliminated by the Schur complement of their 3 x 3 blocks (:func:`_solve`; the
analytic Jacobian: ``X_cam = R_cam_world (X - o)``, ``d X_cam / d phi = R_cam_world
[X - o]_x J_l(phi)`` with the SO(3) left Jacobian, ``d X_cam / d o = -R_cam_world``).
``scipy.optimize.least_squares`` (TRF, the same analytic Jacobian as a sparse matrix, LSMR)
reached the same changes (within 0.003 degrees and 0.2 mm) but took about 150 Jacobian
evaluations a solve where this takes 6-10 (14 cameras x 80 frames of the simulated figure: 611
against 30 for the 4 solves of a run; 87 against 3 s in them, under cProfile). Observations
left beyond ``outlier_sigmas`` times the median residual are dropped and the problem solved
again.

**Gauge.** Keypoints fix the cameras only up to a similarity of the whole scene (7 degrees of
freedom); the board calibration fixes them. The cameras that did not move define it: round 1
holds the mean pose of all cameras (mean ``phi``, mean ``dC`` and the cameras' spread about
their mean centre held by stiff linear rows, :data:`GAUGE_WEIGHT`); each camera's change is
then tested in the gauge of the board cameras, the solution aligned to them by the similarity
a least-median fit over camera pairs finds (so a camera that moved does not drag the others),
and the cameras whose change is not significant are held at their board pose. From round 2
on, those *held* cameras are fixed (two or more fix all 7 degrees; one fixes 6, a stiff row
holds the spread for scale), the others are solved and tested again, until the held set no
longer grows. With no held camera the mean-pose gauge of round 1 stands.

**Uncertainty and refusal.** The 6 x 6 covariance of each free camera is
``sigma^2 S^-1`` with ``S`` the camera block of ``J^T W J`` with the points eliminated (robust
weights ``W = rho'``; prior and gauge rows included) and ``sigma`` the robust per-coordinate
residual scale. A camera's change is refused (the board pose kept) unless its Mahalanobis
distance ``sqrt(x^T Sigma^-1 x)`` exceeds the square root of the chi-square quantile
``significance`` of 6 degrees of freedom (4.7 at 0.999), and unless it has
``min_observations`` keypoints in ``min_frames`` frames of the fit; and the held-out frames
must agree: the camera's leave-one-out error there (its keypoints against the points
triangulated from the other cameras) must be lower with its change than with its board pose
back (the other cameras as refined); a camera they contradict is held and the rest solved
again. The Jacobian's sigma treats every keypoint as independent; a detector's errors are
correlated from frame to frame and from view to view (the same pose, the same bias), so it is
optimistic: on the real clip of docs/calibration.md, cam03's change fitted on two different
splits of the take into fitted and held-out frames came out 1.3 and 3.0 degrees, each with a
sigma of 0.08 (a prior of 0.5 degree and 20 mm, before the widening). So the standard
deviations are widened by ``sqrt(1 + 2 sum_k rho_k)`` (:func:`correlation_inflation`, the
variance factor of the mean of a correlated series) with ``rho_k`` the residuals' correlation
with those k frames later in each camera and landmark; ``sigma_inflation`` sets the factor
instead.

**Held out.** Frames fall in blocks of ``block_frames``; every ``held_out_every``-th block is
not used in the fit and scores it: per camera, the reprojection error of points triangulated
from all views (:func:`rig.geometry.triangulation.triangulate`, weighted DLT then
:data:`SCORE_REFINE_ITERATIONS` Gauss-Newton steps) and the leave-one-out error (the point from
the other views, projected into the camera).

Shapes: C cameras, F frames, M landmarks, N points (frame, landmark), O observations.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Literal, overload

import cv2
import numpy as np

from rig.errors import ConfigError
from rig.formats.keypoints import SOURCE_DETECTED, Keypoints
from rig.geometry.alignment import align_points
from rig.geometry.projection import project
from rig.geometry.rotations import _skew, matrix_to_rodrigues, rodrigues_to_matrix
from rig.geometry.triangulation import triangulate
from rig.rig import Rig

#: stiffness of the gauge rows (radians and metres, against pixels): 1e6 holds them to about
#: 1e-9 rad and 1 nm against the pixel residuals of thousands of keypoints, while the reduced
#: camera system (at most 84 x 84) stays well within float64
GAUGE_WEIGHT = 1e6


#: Gauss-Newton steps after the DLT when scoring: the reprojection error of the DLT's point
#: mixes in its algebraic weighting (rig.geometry.triangulation); 2 steps reach the
#: maximum-likelihood point to well under 0.01 px at keypoint noise
SCORE_REFINE_ITERATIONS = 2


@dataclass
class SubjectRefineConfig:
    """Settings of :func:`refine_from_subject`."""

    min_confidence: float = 0.5
    """Keypoints below this confidence are not used (the file's own threshold is 0.4)."""
    detected_only: bool = True
    """Use only the detector's own points (``source`` detected): points the keypoint filters
    filled in by reprojection were made with the calibration being refined."""
    block_frames: int = 10
    """Frames per block of the fit / held-out split."""
    held_out_every: int = 2
    """Every this-many-th block is held out (not fitted; it scores the fit); 0: none. The
    default alternates blocks: half the take scores the other half."""
    loss_scale_px: float | None = None
    """Soft-L1 scale, px; ``None``: twice the robust residual scale with the board poses."""
    outlier_sigmas: float = 5.0
    """Observations whose residual (the 2-vector's length) exceeds this many times the median
    residual length are dropped (5: 5.9 per-coordinate sigmas of Gaussian noise), then solved
    again."""
    outlier_rounds: int = 2
    """Solves after the first one with outliers dropped."""
    significance: float = 0.999
    """A camera's change must exceed this chi-square quantile (6 dof) of its covariance."""
    sigma_inflation: float | None = None
    """Factor on the Jacobian's standard deviations for correlated keypoint errors; ``None``:
    measured from the residuals (:func:`correlation_inflation`)."""
    min_observations: int = 100
    """Keypoints a camera needs in the fit for its change to be accepted."""
    min_frames: int = 10
    """Frames a camera needs in the fit for its change to be accepted."""
    prior_rotation_deg: float | None = 1.0
    """Standard deviation of a Gaussian prior on each camera's rotation change, degrees
    (with ``prior_centre_mm``): how far a camera may have moved since the board session;
    ``None``: no prior (the data alone). A subject in a small volume leaves two motions of
    each camera nearly free (orbiting the subject while turning to keep it in view); the prior
    keeps them near the board pose where the keypoints say little (docs/calibration.md,
    section 8, measures what it changes)."""
    prior_centre_mm: float | None = 50.0
    """Standard deviation of the prior on each camera's centre move, mm."""
    max_gauge_rounds: int = 5
    """Rounds of (solve, test, hold the insignificant cameras)."""
    max_iterations: int = 50
    """Levenberg-Marquardt iterations per solve."""
    tolerance: float = 1e-9
    """Relative cost decrease that ends a solve."""


@dataclass
class CameraChange:
    """One camera's refinement (angles in degrees and lengths in millimetres, for the report)."""

    name: str
    rotation_deg: float
    rotation_sigma_deg: float
    """Standard deviation along the change's own axis (nan for a camera never solved)."""
    centre_mm: float
    centre_sigma_mm: float
    centre_change_world_mm: tuple[float, float, float]
    mahalanobis: float
    """``sqrt(x^T Sigma^-1 x)`` of the 6-vector (phi, dC)."""
    observations: int
    frames: int
    accepted: bool
    reason: str
    """Why it was accepted or refused."""
    rotation_world_rad: tuple[float, float, float] = (0.0, 0.0, 0.0)
    """``phi``: the change as a world-frame rotation vector (module doc)."""
    covariance: np.ndarray = field(default_factory=lambda: np.full((6, 6), np.nan))
    """(6, 6) covariance of (phi rad, dC m) as tested (``sigma_inflation`` included); NaN for a
    camera never solved."""

    def as_dict(self) -> dict[str, Any]:
        d = dict(self.__dict__)
        d["centre_change_world_mm"] = list(self.centre_change_world_mm)
        d["rotation_world_rad"] = list(self.rotation_world_rad)
        d["covariance"] = self.covariance.tolist()
        return d


@dataclass
class ReprojectionScore:
    """Per camera and overall: ``rms_px`` and ``median_px`` of the reprojection error with
    points triangulated from all views, ``loo_median_px`` of the leave-one-out error."""

    per_camera: dict[str, dict[str, float]]
    rms_px: float
    median_px: float
    loo_median_px: float
    observations: int


@dataclass
class SubjectRefineResult:
    rig: Rig
    """The board calibration with the accepted cameras' poses replaced."""
    changes: list[CameraChange]
    sigma_px: float
    """Robust per-coordinate residual scale of the final solve."""
    gauge: str
    """What held the world frame and scale."""
    fit_before: ReprojectionScore
    fit_after: ReprojectionScore
    held_out_before: ReprojectionScore | None
    held_out_after: ReprojectionScore | None
    """Both ``None`` when no frame is held out or none has a keypoint seen by 2 cameras."""
    fit_frames: np.ndarray
    """(F_fit,) trigger indices fitted."""
    held_out_frames: np.ndarray
    """(F_held,) trigger indices held out."""
    n_points: int
    n_observations: int
    n_outliers: int
    notes: list[str] = field(default_factory=list)
    sigma_inflation: float = 1.0
    """The factor on the Jacobian's standard deviations used in the tests (module doc)."""

    @property
    def accepted(self) -> list[str]:
        return [c.name for c in self.changes if c.accepted]


# ----------------------------------------------------------------------------------------------
# observations
@dataclass
class _Observations:
    """O observations of N points: camera (O,), point (O,), uv (O, 2), weight (O,)."""

    cam: np.ndarray
    point: np.ndarray
    uv: np.ndarray
    w: np.ndarray
    n_points: int
    point_frame: np.ndarray
    """(N,) row of the keypoints' frame of each point."""
    point_landmark: np.ndarray
    """(N,) landmark of each point."""


def _select(kp: Keypoints, rig: Rig, frame_rows: np.ndarray, cfg: SubjectRefineConfig
            ) -> tuple[np.ndarray, np.ndarray]:
    """(F', C, M, 2) pixels and (F', C, M) weights of the usable keypoints of ``frame_rows``
    (cameras in rig order; NaN / 0 where unused): confident, detected, inside the image, and
    of a (frame, landmark) seen by 2 or more cameras."""
    F, M = len(frame_rows), kp.uv.shape[2]
    uv = np.full((F, len(rig), M, 2), np.nan)
    w = np.zeros((F, len(rig), M))
    for c, cam in enumerate(rig.cameras):
        if cam.name not in kp.cameras:
            continue
        k = kp.cameras.index(cam.name)
        u = kp.uv[frame_rows, k]
        ok = kp.confident(cfg.min_confidence)[frame_rows, k]
        if cfg.detected_only and kp.source is not None:
            ok &= kp.source[frame_rows, k] == SOURCE_DETECTED
        W, H = cam.image_size
        with np.errstate(invalid="ignore"):
            ok &= (u[..., 0] >= -0.5) & (u[..., 0] <= W - 0.5) & (u[..., 1] >= -0.5) & (
                u[..., 1] <= H - 0.5)
        uv[:, c][ok] = u[ok]
        w[:, c][ok] = kp.confidence[frame_rows, k][ok]
    seen = (w > 0).sum(axis=1) >= 2  # (F', M)
    w = np.where(seen[:, None], w, 0.0)
    uv = np.where((w > 0)[..., None], uv, np.nan)
    return uv, w


def _observations(uv: np.ndarray, w: np.ndarray) -> _Observations:
    """Flatten (F, C, M, 2) pixels / (F, C, M) weights into observations of (frame, landmark)
    points (those with 2+ views)."""
    F, C, M = w.shape
    used = (w > 0).sum(axis=1) >= 2  # (F, M)
    pid = np.full((F, M), -1, dtype=np.int64)
    pid[used] = np.arange(int(used.sum()))
    f, c, m = np.nonzero((w > 0) & used[:, None, :])
    pf, pm = np.nonzero(used)
    return _Observations(c.astype(np.int64), pid[f, m], uv[f, c, m], w[f, c, m],
                         int(used.sum()), pf, pm)


def _to_views(obs: _Observations, n_cameras: int) -> tuple[np.ndarray, np.ndarray]:
    """Observations -> (C, N, 2) pixels (NaN where unseen) and (C, N) weights."""
    uv = np.full((n_cameras, obs.n_points, 2), np.nan)
    w = np.zeros((n_cameras, obs.n_points))
    uv[obs.cam, obs.point] = obs.uv
    w[obs.cam, obs.point] = obs.w
    return uv, w


# ----------------------------------------------------------------------------------------------
# the model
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


class _Problem:
    """One solve's unknowns: the free cameras' (phi, dC) (Cf, 6) and the points (N, 3);
    residuals 2 per observation (px times sqrt(weight)) and the gauge rows ``G p`` on the
    stacked camera parameters p (6 Cf,)."""

    def __init__(self, rig: Rig, obs: _Observations, free: np.ndarray, gauge_rows: str,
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


# ----------------------------------------------------------------------------------------------
# solving
def _robust_sigma(r: np.ndarray) -> float:
    """Per-coordinate scale of (O, 2) residuals from their norms' median (Rayleigh)."""
    n = np.linalg.norm(r, axis=-1)
    return float(np.median(n) / 1.1774) if n.size else float("nan")


def _points(rig: Rig, obs: _Observations) -> np.ndarray:
    uv, w = _to_views(obs, len(rig))
    return triangulate(uv, rig.cameras, w, refine_iterations=5)


def soft_l1(z: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``rho(z) = 2 (sqrt(1 + z) - 1)`` and ``rho'(z)`` of squared scaled residuals z."""
    s = np.sqrt(1.0 + z)
    return 2.0 * (s - 1.0), 1.0 / s


@dataclass
class _Solve:
    p: np.ndarray
    """(Cf, 6) free cameras' (phi, dC)."""
    X: np.ndarray
    """(N, 3) points."""
    problem: _Problem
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


def _normal_equations(prob: _Problem, p: np.ndarray, X: np.ndarray, loss_scale: float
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


def _solve(rig: Rig, obs: _Observations, free: np.ndarray, gauge_rows: str, loss_scale: float,
           cfg: SubjectRefineConfig, X0: np.ndarray, prior_scale_px: float) -> _Solve:
    """Levenberg-Marquardt on the robust cost (iteratively reweighted: soft-L1 weights
    ``rho'``) with the points eliminated by the Schur complement of their 3 x 3 blocks, as
    :mod:`calibrate.bundle` eliminates board poses."""
    prior = None
    if cfg.prior_rotation_deg is not None and cfg.prior_centre_mm is not None:
        prior = prior_scale_px / np.repeat([np.radians(cfg.prior_rotation_deg),
                                            cfg.prior_centre_mm / 1000.0], 3)
    prob = _Problem(rig, obs, free, gauge_rows, prior)
    p = np.zeros((len(prob.free), 6))
    X = X0.copy()
    ne = _normal_equations(prob, p, X, loss_scale)
    mu, it = 1e-4, 0
    for it in range(1, cfg.max_iterations + 1):  # noqa: B007 - reported
        S, b, inv = ne.reduced(mu)
        dp = np.linalg.solve(S, b) if len(b) else np.zeros(0)
        dX = -np.einsum("nij,nj->ni", inv, ne.gp + np.einsum("naj,a->nj", ne.Wcp, dp))
        new = _normal_equations(prob, p + dp.reshape(-1, 6), X + dX, loss_scale)
        if new.cost <= ne.cost:
            decrease = (ne.cost - new.cost) / max(ne.cost, 1e-300)
            p, X, ne = p + dp.reshape(-1, 6), X + dX, new
            mu = max(mu / 3.0, 1e-10)
            if decrease < cfg.tolerance:
                break
        else:
            mu *= 8.0
            if mu > 1e6:
                break
    return _Solve(p, X, prob, ne.r / prob.sqw[:, None], ne.reduced(0.0)[0], it)


def _xyz(v: np.ndarray) -> tuple[float, float, float]:
    """A (3,) vector as a tuple of floats."""
    x, y, z = (float(c) for c in v)
    return x, y, z


def _camera_covariance(sol: _Solve, sigma_px: float) -> np.ndarray:
    """(Cf, 6, 6) covariance of the free cameras' (phi, dC), points eliminated (module doc)."""
    n = len(sol.problem.free)
    if n == 0:
        return np.zeros((0, 6, 6))
    cov = sigma_px**2 * np.linalg.pinv(sol.reduced, rcond=1e-15, hermitian=True)
    k = np.arange(n)
    return cov.reshape(n, 6, n, 6)[k, :, k, :]


def _similarity_to_board(rig0: Rig, R: np.ndarray, o: np.ndarray, arm_m: float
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


def _significance(phi: np.ndarray, dC: np.ndarray, cov: np.ndarray, inflation: float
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


def _apply(rig0: Rig, phi: np.ndarray, dC: np.ndarray, which: list[int]) -> Rig:
    out = rig0.copy()
    for c in which:
        cam = rig0[c]
        R, t = changed_pose(cam.R_cam_world, cam.center_world, phi[c], dC[c])
        out.cameras[c] = cam.with_pose(R, t)
    return out


# ----------------------------------------------------------------------------------------------
# scoring
def _views(uv: np.ndarray, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(F, C, M, 2) / (F, C, M) -> (C, F M, 2) / (C, F M)."""
    C = uv.shape[1]
    return np.moveaxis(uv, 1, 0).reshape(C, -1, 2), np.moveaxis(w, 1, 0).reshape(C, -1)


def _loo_errors(rig: Rig, uvv: np.ndarray, ww: np.ndarray, c: int) -> np.ndarray:
    """Leave-one-out errors (n,) of camera c: its keypoints against the projection of the
    point triangulated from the other cameras (2 or more), px; views (C, P, 2) / (C, P)."""
    others = ww.copy()
    others[c] = 0.0
    ok = (ww[c] > 0) & ((others > 0).sum(axis=0) >= 2)
    X = triangulate(uvv[:, ok], rig.cameras, others[:, ok],
                    refine_iterations=SCORE_REFINE_ITERATIONS)
    e = np.linalg.norm(project(X, rig[c]) - uvv[c, ok], axis=-1)
    return e[np.isfinite(e)]


def _loo_median(rig: Rig, uv: np.ndarray, w: np.ndarray, c: int) -> float:
    e = _loo_errors(rig, *_views(uv, w), c)
    return float(np.median(e)) if e.size else float("nan")


def reprojection_score(rig: Rig, uv: np.ndarray, w: np.ndarray) -> ReprojectionScore:
    """Reprojection errors of keypoints (F, C, M, 2) / weights (F, C, M) (cameras in rig
    order) with points triangulated through ``rig`` (module doc, "Held out")."""
    uvv, ww = _views(uv, w)  # (C, F M, 2), (C, F M)
    X = triangulate(uvv, rig.cameras, ww, refine_iterations=SCORE_REFINE_ITERATIONS)
    per, all_e, all_loo = {}, [], []
    for c, cam in enumerate(rig.cameras):
        seen = ww[c] > 0
        e = np.linalg.norm(project(X[seen], cam) - uvv[c, seen], axis=-1)
        e, eo = e[np.isfinite(e)], _loo_errors(rig, uvv, ww, c)
        per[cam.name] = {"observations": int(e.size),
                         "rms_px": float(np.sqrt(np.mean(e**2))) if e.size else float("nan"),
                         "median_px": float(np.median(e)) if e.size else float("nan"),
                         "loo_median_px": float(np.median(eo)) if eo.size else float("nan")}
        all_e.append(e)
        all_loo.append(eo)
    e, eo = np.concatenate(all_e), np.concatenate(all_loo)
    nan = float("nan")
    return ReprojectionScore(per, float(np.sqrt(np.mean(e**2))) if e.size else nan,
                             float(np.median(e)) if e.size else nan,
                             float(np.median(eo)) if eo.size else nan, int(e.size))


# ----------------------------------------------------------------------------------------------
def split_frames(n_frames: int, block_frames: int, held_out_every: int) -> np.ndarray:
    """(F,) bool: the rows held out (every ``held_out_every``-th block of ``block_frames``)."""
    if held_out_every <= 0:
        return np.zeros(n_frames, dtype=bool)
    block = np.arange(n_frames) // max(block_frames, 1)
    return block % held_out_every == held_out_every - 1


def refine_from_subject(rig: Rig, kp: Keypoints, config: SubjectRefineConfig | None = None
                        ) -> SubjectRefineResult:
    """Refine the board calibration ``rig``'s extrinsics from the subject's keypoints ``kp``
    (module doc). Cameras are matched by name; a rig camera without keypoints keeps its pose.

    Raises:
        ConfigError: fewer than 2 cameras in common, a lens model other than OpenCV's, or too few
            keypoints seen by 2+ cameras to solve anything.
    """
    cfg = config or SubjectRefineConfig()
    common = [c.name for c in rig.cameras if c.name in kp.cameras]
    if len(common) < 2:
        raise ConfigError(f"the keypoints' cameras ({', '.join(kp.cameras)}) and the "
                          f"calibration's ({', '.join(rig.names)}) have fewer than 2 in common")
    for cam in rig.cameras:
        cam.require_opencv("refining the extrinsics from keypoints")
    held_rows = split_frames(kp.n_frames, cfg.block_frames, cfg.held_out_every)
    fit_rows = np.flatnonzero(~held_rows)
    uv_fit, w_fit = _select(kp, rig, fit_rows, cfg)
    obs_all = _observations(uv_fit, w_fit)
    if obs_all.n_points < 10:
        raise ConfigError(f"only {obs_all.n_points} keypoints of the fitted frames are seen "
                          f"with confidence >= {cfg.min_confidence} by 2 or more cameras; "
                          f"need at least 10 (more frames, or a lower --min-confidence)")
    C = len(rig)
    X0 = _points(rig, obs_all)
    obs_all, X0 = _compact(obs_all, X0, np.ones(len(obs_all.cam), dtype=bool))
    sigma0 = _robust_sigma(_residuals(rig, obs_all, X0))
    loss_scale = cfg.loss_scale_px or max(2.0 * sigma0, 0.5)
    # evidence per camera (fit frames)
    n_obs = np.bincount(obs_all.cam, minlength=C)
    n_frames = np.array([len(np.unique(obs_all.point_frame[obs_all.point[obs_all.cam == c]]))
                         for c in range(C)])
    enough = (n_obs >= cfg.min_observations) & (n_frames >= cfg.min_frames)
    notes: list[str] = []

    frame_numbers = kp.frames[fit_rows]
    inflation = [cfg.sigma_inflation or 1.0]

    def run(free: np.ndarray, gauge_rows: str) -> tuple[_Solve, float, int, _Observations]:
        obs, X = obs_all, X0
        n_out = 0
        sol: _Solve | None = None
        for k in range(cfg.outlier_rounds + 1):
            sol = _solve(rig, obs, free, gauge_rows, loss_scale, cfg, X, sigma0)
            sig = _robust_sigma(sol.residual_px)
            if k == cfg.outlier_rounds:
                break
            bad = np.linalg.norm(sol.residual_px, axis=-1) > cfg.outlier_sigmas * sig * 1.1774
            if not bad.any():
                break
            obs, X = _compact(obs, sol.X, ~bad)
            n_out += int(bad.sum())
        assert sol is not None  # outlier_rounds >= 0: one solve at least
        sig = _robust_sigma(sol.residual_px)
        if cfg.sigma_inflation is None:
            inflation[0] = correlation_inflation(obs, sol.residual_px, frame_numbers, sig)
        return sol, sig, n_out, obs

    # rounds of (solve, test, hold the cameras that did not move): module doc, "Gauge"
    held = {int(c) for c in np.flatnonzero(~enough)}
    if len(held) == C:
        raise ConfigError(f"no camera has {cfg.min_observations} keypoints in "
                          f"{cfg.min_frames} frames seen by another camera: nothing to refine")
    chi2 = _chi2_6(cfg.significance)
    tested: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = {}  # last (phi, dC, cov)
    uv_h, w_h = _select(kp, rig, np.flatnonzero(held_rows), cfg)
    no_gain: set[int] = set()  # refused by the held-out frames
    sol: _Solve | None  # the last solve; None when every board pose is kept
    for _check in range(2):
        for _round in range(cfg.max_gauge_rounds):
            free = np.array(sorted(set(range(C)) - held), dtype=np.int64)
            gauge_rows = "mean" if not held else "scale" if len(held) == 1 else "none"
            sol, sig, n_out, obs = run(free, gauge_rows)
            cov = _camera_covariance(sol, sig)
            phi, dC = sol.problem.full(sol.p)
            if gauge_rows == "mean":
                # tested in the gauge of the board cameras that did not move: the solution aligned
                # to the board poses by a least-median similarity (a moved camera drags no one)
                R_s, o_s = sol.problem.poses(sol.p)
                arm = float(np.median(np.linalg.norm(rig.centers_world() - np.median(sol.X, 0),
                                                     axis=1)))
                Rb, tb, sb, _ = _similarity_to_board(rig, R_s, o_s, arm)
                # R_world_cam' = Rb R_world_cam, o' = sb Rb o + tb, against the board's
                test_phi = matrix_to_rodrigues(np.einsum(
                    "ij,cjk,ckl->cil", Rb, np.swapaxes(R_s, 1, 2),
                    np.stack([c.R_cam_world for c in rig.cameras])))
                test_dC = sb * o_s @ Rb.T + tb - rig.centers_world()
            else:
                test_phi, test_dC = phi, dC
            new = set()
            for k, c in enumerate(free):
                tested[int(c)] = (test_phi[c], test_dC[c], cov[k])
                if _significance(test_phi[c], test_dC[c], cov[k], inflation[0])[0] ** 2 \
                        <= chi2:
                    new.add(int(c))
            if not new or len(new) == len(free):
                held |= new
                if len(new) == len(free):  # nothing moved: every board pose kept
                    sol = None
                break
            held |= new
        # the held-out frames must agree: each camera's leave-one-out error there with its
        # change, against the same rig with its board pose back
        if sol is None or not (w_h > 0).any():
            break
        candidates = [int(c) for c in sol.problem.free if int(c) not in held]
        trial = _apply(rig, phi, dC, candidates)
        worse = set()
        for c in candidates:
            back = trial.copy()
            back.cameras[c] = rig[c].copy()
            if not _loo_median(trial, uv_h, w_h, c) < _loo_median(back, uv_h, w_h, c):
                worse.add(c)
        if not worse:
            break
        no_gain |= worse
        held |= worse
        if len(held) == C:
            sol = None
            break
    held_names = [rig[c].name for c in sorted(held)]
    if not held:
        gauge_text = ("the mean pose and spread of all cameras' board poses (every camera's "
                      "change is significant)")
    elif len(held) >= 2:
        gauge_text = f"the board poses of the cameras kept: {', '.join(held_names)}"
    else:
        gauge_text = (f"the board pose of {held_names[0]} and the spread of all cameras' "
                      f"board centres (scale)")
    # the report: accepted cameras from the last solve, refused ones with their last test
    changes, accepted = [], []
    chi = np.sqrt(chi2)
    final = {} if sol is None else {int(c): k for k, c in enumerate(sol.problem.free)}
    for c, cam in enumerate(rig.cameras):
        if c in final and c not in held:
            p, m, cv = phi[c], dC[c], cov[final[c]]
        elif c in tested:
            p, m, cv = tested[c]
        else:
            p, m, cv = np.zeros(3), np.zeros(3), np.full((6, 6), np.nan)
        d, s_r, s_c = (_significance(p, m, cv, inflation[0]) if np.isfinite(cv).all()
                       else (float("nan"),) * 3)
        ok = c not in held
        if cam.name not in kp.cameras:
            reason = "no keypoints in this camera: board pose kept"
        elif not enough[c]:
            reason = (f"too little evidence ({n_obs[c]} keypoints in {n_frames[c]} frames; needs "
                      f"{cfg.min_observations} in {cfg.min_frames}): board pose kept")
        elif c in no_gain:
            reason = (f"the held-out frames do not support the change (its leave-one-out "
                      f"error there does not fall; {d:.1f} sigma in the fit): board pose kept")
        elif not ok:
            reason = (f"change not significant ({d:.1f} sigma, below {chi:.1f}: chi-square "
                      f"6 dof at {cfg.significance}): board pose kept")
        else:
            reason = f"significant: {d:.1f} sigma (threshold {chi:.1f})"
            accepted.append(c)
        changes.append(CameraChange(
            cam.name, float(np.degrees(np.linalg.norm(p))), float(np.degrees(s_r)),
            float(1000 * np.linalg.norm(m)), float(1000 * s_c),
            _xyz(1000 * m), float(d), int(n_obs[c]), int(n_frames[c]), ok, reason, _xyz(p),
            cv * inflation[0] ** 2))
    refined = _apply(rig, phi, dC, accepted)
    fit_before = reprojection_score(rig, uv_fit, w_fit)
    fit_after = reprojection_score(refined, uv_fit, w_fit)
    ho_b = ho_a = None
    hrows = np.flatnonzero(held_rows)
    if len(hrows):
        if (w_h > 0).any():
            ho_b, ho_a = reprojection_score(rig, uv_h, w_h), reprojection_score(refined, uv_h, w_h)
        else:
            notes.append("the held-out frames have no keypoint seen by 2 cameras")
    return SubjectRefineResult(refined, changes, sig, gauge_text, fit_before, fit_after, ho_b,
                               ho_a, kp.frames[fit_rows], kp.frames[hrows], obs_all.n_points,
                               len(obs_all.cam), n_out, notes, inflation[0])


#: lags summed at most (frames), and the correlation below which the sum stops
MAX_LAG, MIN_CORRELATION = 50, 0.05
#: the widening is capped here
MAX_INFLATION = 10.0


def correlation_inflation(obs: _Observations, residual_px: np.ndarray, frames: np.ndarray,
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


def _compact(obs: _Observations, X: np.ndarray, keep: np.ndarray
             ) -> tuple[_Observations, np.ndarray]:
    """The observations ``keep`` (O,) of points with a finite position and 2+ kept views,
    points renumbered; and those points (N', 3)."""
    keep = keep & np.all(np.isfinite(X[obs.point]), axis=1)
    views = np.bincount(obs.point[keep], minlength=obs.n_points)
    keep &= views[obs.point] >= 2
    used = np.zeros(obs.n_points, dtype=bool)
    used[obs.point[keep]] = True
    new_id = np.cumsum(used) - 1
    return (_Observations(obs.cam[keep], new_id[obs.point[keep]], obs.uv[keep], obs.w[keep],
                          int(used.sum()), obs.point_frame[used], obs.point_landmark[used]),
            X[used])


def _residuals(rig: Rig, obs: _Observations, X: np.ndarray) -> np.ndarray:
    """(O, 2) projected - observed pixels."""
    r = np.full((len(obs.cam), 2), np.nan)
    for c, cam in enumerate(rig.cameras):
        sel = obs.cam == c
        r[sel] = project(X[obs.point[sel]], cam) - obs.uv[sel]
    return r[np.all(np.isfinite(r), axis=1)]


def _chi2_6(q: float) -> float:
    from scipy.stats import chi2

    return float(chi2.ppf(q, 6))
