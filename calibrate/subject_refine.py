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
the points eliminated by the Schur complement of their 3 x 3 blocks (:func:`calibrate.subject_solver.solve`; the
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
their mean centre held by stiff linear rows, :data:`calibrate.subject_solver.GAUGE_WEIGHT`); each camera's change is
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
deviations are widened by ``sqrt(1 + 2 sum_k rho_k)`` (:func:`calibrate.subject_acceptance.correlation_inflation`, the
variance factor of the mean of a correlated series) with ``rho_k`` the residuals' correlation
with those k frames later in each camera and landmark; ``sigma_inflation`` sets the factor
instead.

**Held out.** Frames fall in blocks of ``block_frames``; every ``held_out_every``-th block is
not used in the fit and scores it: per camera, the reprojection error of points triangulated
from all views (:func:`rig.geometry.triangulation.triangulate`, weighted DLT then
:data:`calibrate.subject_scores.SCORE_REFINE_ITERATIONS` Gauss-Newton steps) and the
leave-one-out error (the point from the other views, projected into the camera).

**Modules.** This one holds the settings, the result and the steps of
:func:`refine_from_subject`; the keypoints become observations in
:mod:`calibrate.subject_observations`, the bundle adjustment is :mod:`calibrate.subject_solver`,
the acceptance test of a change :mod:`calibrate.subject_acceptance`, the reprojection scores
:mod:`calibrate.subject_scores`, and the report :mod:`calibrate.subject_report`.

Shapes: C cameras, F frames, M landmarks, N points (frame, landmark), O observations.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

import numpy as np

from calibrate.subject_acceptance import (
    change_in_board_gauge,
    chi2_6,
    correlation_inflation,
    held_out_refusals,
    significance,
)
from calibrate.subject_observations import (
    Observations,
    compact_observations,
    initial_points,
    observations_of,
    residuals_px,
    select_keypoints,
)
from calibrate.subject_scores import ReprojectionScore, reprojection_score
from calibrate.subject_solver import (
    Solve,
    apply_changes,
    camera_covariance,
    robust_sigma,
    solve,
)
from rig.errors import ConfigError
from rig.formats.keypoints import Keypoints
from rig.rig import Rig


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


def split_frames(n_frames: int, block_frames: int, held_out_every: int) -> np.ndarray:
    """(F,) bool: the rows held out (every ``held_out_every``-th block of ``block_frames``)."""
    if held_out_every <= 0:
        return np.zeros(n_frames, dtype=bool)
    block = np.arange(n_frames) // max(block_frames, 1)
    return block % held_out_every == held_out_every - 1



def _xyz(v: np.ndarray) -> tuple[float, float, float]:
    """A (3,) vector as a tuple of floats."""
    x, y, z = (float(c) for c in v)
    return x, y, z


def refine_from_subject(rig: Rig, kp: Keypoints, config: SubjectRefineConfig | None = None
                        ) -> SubjectRefineResult:
    """Refine the board calibration ``rig``'s extrinsics from the subject's keypoints ``kp``
    (module doc). Cameras are matched by name; a rig camera without keypoints keeps its pose.

    Raises:
        ConfigError: fewer than 2 cameras in common, a lens model other than OpenCV's, too few
            keypoints seen by 2+ cameras to solve anything, or no gauge round
            (``max_gauge_rounds`` below 1).
    """
    cfg = config or SubjectRefineConfig()
    _check_cameras(rig, kp)
    held_rows = split_frames(kp.n_frames, cfg.block_frames, cfg.held_out_every)
    fit = _fit_data(rig, kp, np.flatnonzero(~held_rows), cfg)
    hrows = np.flatnonzero(held_rows)
    uv_h, w_h = select_keypoints(kp, rig, hrows, cfg.min_confidence, cfg.detected_only)
    state = _solve_and_test(rig, fit, uv_h, w_h, cfg)
    last = state.last
    if last is None:
        raise ConfigError(f"max_gauge_rounds is {cfg.max_gauge_rounds}; at least 1 round of "
                          f"(solve, test) is needed")
    changes, accepted = _camera_changes(rig, kp, fit, state, cfg)
    refined = apply_changes(rig, state.phi, state.dC, accepted)
    ho_b = ho_a = None
    notes: list[str] = []
    if len(hrows):
        if (w_h > 0).any():
            ho_b, ho_a = reprojection_score(rig, uv_h, w_h), reprojection_score(refined, uv_h, w_h)
        else:
            notes.append("the held-out frames have no keypoint seen by 2 cameras")
    return SubjectRefineResult(refined, changes, last.sigma_px, _gauge_text(rig, state.held),
                               reprojection_score(rig, fit.uv, fit.w),
                               reprojection_score(refined, fit.uv, fit.w), ho_b, ho_a,
                               kp.frames[fit.rows], kp.frames[hrows], fit.obs.n_points,
                               len(fit.obs.cam), last.n_outliers, notes, state.inflation)


def _check_cameras(rig: Rig, kp: Keypoints) -> None:
    """2 or more cameras in common, every rig camera of OpenCV's lens model (ConfigError)."""
    common = [c.name for c in rig.cameras if c.name in kp.cameras]
    if len(common) < 2:
        raise ConfigError(f"the keypoints' cameras ({', '.join(kp.cameras)}) and the "
                          f"calibration's ({', '.join(rig.names)}) have fewer than 2 in common")
    for cam in rig.cameras:
        cam.require_opencv("refining the extrinsics from keypoints")


@dataclass
class _Fit:
    """The fitted frames: their keypoints, the observations of the solve with the points'
    start, and each camera's evidence."""

    rows: np.ndarray
    """(F_fit,) rows of the keypoints fitted."""
    uv: np.ndarray
    """(F_fit, C, M, 2) the usable keypoints (:func:`select_keypoints`)."""
    w: np.ndarray
    """(F_fit, C, M) their weights."""
    obs: Observations
    """The observations of the points triangulated to a finite position."""
    X0: np.ndarray
    """(N, 3) the points triangulated through the board poses."""
    sigma0: float
    """Robust per-coordinate residual scale with the board poses, px."""
    loss_scale: float
    """The soft-L1 scale, px."""
    n_obs: np.ndarray
    """(C,) keypoints of each camera."""
    n_frames: np.ndarray
    """(C,) frames with a keypoint of each camera."""
    enough: np.ndarray
    """(C,) bool: the camera has the evidence its change needs to be accepted."""
    frames: np.ndarray
    """(F_fit,) trigger indices of ``rows``."""


def _fit_data(rig: Rig, kp: Keypoints, fit_rows: np.ndarray, cfg: SubjectRefineConfig) -> _Fit:
    """The observations of the fitted rows ``fit_rows`` (F_fit,) and the evidence per camera
    (ConfigError with fewer than 10 points seen by 2 cameras)."""
    uv_fit, w_fit = select_keypoints(kp, rig, fit_rows, cfg.min_confidence, cfg.detected_only)
    obs_all = observations_of(uv_fit, w_fit)
    if obs_all.n_points < 10:
        raise ConfigError(f"only {obs_all.n_points} keypoints of the fitted frames are seen "
                          f"with confidence >= {cfg.min_confidence} by 2 or more cameras; "
                          f"need at least 10 (more frames, or a lower --min-confidence)")
    C = len(rig)
    X0 = initial_points(rig, obs_all)
    obs_all, X0 = compact_observations(obs_all, X0, np.ones(len(obs_all.cam), dtype=bool))
    sigma0 = robust_sigma(residuals_px(rig, obs_all, X0))
    n_obs = np.bincount(obs_all.cam, minlength=C)
    n_frames = np.array([len(np.unique(obs_all.point_frame[obs_all.point[obs_all.cam == c]]))
                         for c in range(C)])
    enough = (n_obs >= cfg.min_observations) & (n_frames >= cfg.min_frames)
    return _Fit(fit_rows, uv_fit, w_fit, obs_all, X0, sigma0,
                cfg.loss_scale_px or max(2.0 * sigma0, 0.5), n_obs, n_frames, enough,
                kp.frames[fit_rows])


@dataclass
class _RobustSolve:
    """One solve with its outliers dropped."""

    sol: Solve
    sigma_px: float
    """Robust per-coordinate scale of its residuals."""
    n_outliers: int
    obs: Observations
    """The observations kept."""


def _solve_robust(rig: Rig, fit: _Fit, free: np.ndarray, gauge_rows: str,
                  cfg: SubjectRefineConfig) -> _RobustSolve:
    """Solve the cameras ``free`` (Cf,), then drop the observations beyond
    ``outlier_sigmas`` and solve again, ``outlier_rounds`` times at most."""
    obs, X = fit.obs, fit.X0
    n_out = 0
    sol: Solve | None = None
    for k in range(cfg.outlier_rounds + 1):
        sol = solve(rig, obs, free, gauge_rows, fit.loss_scale, X, prior_scale_px=fit.sigma0,
                    prior_rotation_deg=cfg.prior_rotation_deg,
                    prior_centre_mm=cfg.prior_centre_mm, max_iterations=cfg.max_iterations,
                    tolerance=cfg.tolerance)
        sig = robust_sigma(sol.residual_px)
        if k == cfg.outlier_rounds:
            break
        bad = np.linalg.norm(sol.residual_px, axis=-1) > cfg.outlier_sigmas * sig * 1.1774
        if not bad.any():
            break
        obs, X = compact_observations(obs, sol.X, ~bad)
        n_out += int(bad.sum())
    assert sol is not None  # outlier_rounds >= 0: one solve at least
    return _RobustSolve(sol, robust_sigma(sol.residual_px), n_out, obs)


@dataclass
class _Rounds:
    """Where the rounds of (solve, test, hold) stand (module doc, "Gauge")."""

    held: set[int]
    """Cameras held at their board pose."""
    inflation: float
    """The factor on the Jacobian's standard deviations (of the last solve, when measured)."""
    tested: dict[int, tuple[np.ndarray, np.ndarray, np.ndarray]] = field(default_factory=dict)
    """Each camera's last test: phi (3,), dC (3,) in the gauge tested, covariance (6, 6)."""
    no_gain: set[int] = field(default_factory=set)
    """Cameras refused by the held-out frames."""
    last: _RobustSolve | None = None
    """The last solve (``None`` before the first)."""
    sol: Solve | None = None
    """The last solve's; ``None`` when every board pose is kept."""
    phi: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """(C, 3) the last solve's rotation changes (zero for held cameras)."""
    dC: np.ndarray = field(default_factory=lambda: np.zeros((0, 3)))
    """(C, 3) its centre moves."""
    cov: np.ndarray = field(default_factory=lambda: np.zeros((0, 6, 6)))
    """(Cf, 6, 6) its free cameras' covariance."""


def _solve_and_test(rig: Rig, fit: _Fit, uv_h: np.ndarray, w_h: np.ndarray,
                    cfg: SubjectRefineConfig) -> _Rounds:
    """Rounds of (solve, test, hold the cameras that did not move), then the held-out frames'
    check (``uv_h`` (F_held, C, M, 2), ``w_h`` (F_held, C, M)); a camera they refuse is held
    and the rounds run once more."""
    C = len(rig)
    state = _Rounds(held={int(c) for c in np.flatnonzero(~fit.enough)},
                    inflation=cfg.sigma_inflation or 1.0)
    if len(state.held) == C:
        raise ConfigError(f"no camera has {cfg.min_observations} keypoints in "
                          f"{cfg.min_frames} frames seen by another camera: nothing to refine")
    chi2 = chi2_6(cfg.significance)
    for _check in range(2):
        _gauge_rounds(rig, fit, cfg, state, chi2)
        # the held-out frames must agree: each camera's leave-one-out error there with its
        # change, against the same rig with its board pose back
        if state.sol is None or not (w_h > 0).any():
            break
        candidates = [int(c) for c in state.sol.problem.free if int(c) not in state.held]
        worse = held_out_refusals(rig, state.phi, state.dC, candidates, uv_h, w_h)
        if not worse:
            break
        state.no_gain |= worse
        state.held |= worse
        if len(state.held) == C:
            state.sol = None
            break
    return state


def _gauge_rounds(rig: Rig, fit: _Fit, cfg: SubjectRefineConfig, state: _Rounds, chi2: float
                  ) -> None:
    """Solve the cameras not held, test each change against ``chi2`` and hold the ones not
    significant, until no more are held (at most ``max_gauge_rounds``); ``state.sol`` is
    ``None`` after it when no change was significant."""
    C = len(rig)
    for _round in range(cfg.max_gauge_rounds):
        free = np.array(sorted(set(range(C)) - state.held), dtype=np.int64)
        gauge_rows = "mean" if not state.held else "scale" if len(state.held) == 1 else "none"
        run = _solve_robust(rig, fit, free, gauge_rows, cfg)
        if cfg.sigma_inflation is None:
            state.inflation = correlation_inflation(run.obs, run.sol.residual_px, fit.frames,
                                                    run.sigma_px)
        state.last, state.sol = run, run.sol
        state.cov = camera_covariance(run.sol, run.sigma_px)
        state.phi, state.dC = run.sol.problem.full(run.sol.p)
        test_phi, test_dC = (change_in_board_gauge(rig, run.sol) if gauge_rows == "mean"
                             else (state.phi, state.dC))
        new = set()
        for k, c in enumerate(free):
            state.tested[int(c)] = (test_phi[c], test_dC[c], state.cov[k])
            if significance(test_phi[c], test_dC[c], state.cov[k], state.inflation)[0] ** 2 \
                    <= chi2:
                new.add(int(c))
        state.held |= new
        if len(new) == len(free):  # nothing moved: every board pose kept
            state.sol = None
        if not new or len(new) == len(free):
            return


def _gauge_text(rig: Rig, held: set[int]) -> str:
    """What held the world frame and scale, for the report."""
    held_names = [rig[c].name for c in sorted(held)]
    if not held:
        return ("the mean pose and spread of all cameras' board poses (every camera's "
                "change is significant)")
    if len(held) >= 2:
        return f"the board poses of the cameras kept: {', '.join(held_names)}"
    return (f"the board pose of {held_names[0]} and the spread of all cameras' "
            f"board centres (scale)")


def _camera_changes(rig: Rig, kp: Keypoints, fit: _Fit, state: _Rounds,
                    cfg: SubjectRefineConfig) -> tuple[list[CameraChange], list[int]]:
    """Each camera's line of the report, and the cameras accepted: the accepted ones from the
    last solve, the refused ones with their last test."""
    changes, accepted = [], []
    chi = np.sqrt(chi2_6(cfg.significance))
    final = {} if state.sol is None else {int(c): k for k, c in enumerate(state.sol.problem.free)}
    for c, cam in enumerate(rig.cameras):
        if c in final and c not in state.held:
            p, m, cv = state.phi[c], state.dC[c], state.cov[final[c]]
        elif c in state.tested:
            p, m, cv = state.tested[c]
        else:
            p, m, cv = np.zeros(3), np.zeros(3), np.full((6, 6), np.nan)
        d, s_r, s_c = (significance(p, m, cv, state.inflation) if np.isfinite(cv).all()
                       else (float("nan"),) * 3)
        ok = c not in state.held
        if cam.name not in kp.cameras:
            reason = "no keypoints in this camera: board pose kept"
        elif not fit.enough[c]:
            reason = (f"too little evidence ({fit.n_obs[c]} keypoints in {fit.n_frames[c]} "
                      f"frames; needs {cfg.min_observations} in {cfg.min_frames}): board pose "
                      f"kept")
        elif c in state.no_gain:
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
            _xyz(1000 * m), float(d), int(fit.n_obs[c]), int(fit.n_frames[c]), ok, reason,
            _xyz(p), cv * state.inflation ** 2))
    return changes, accepted
