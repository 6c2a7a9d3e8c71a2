"""Sparse joint refinement of all intrinsics, extrinsics and board poses (bundle adjustment).

Levenberg-Marquardt on the reprojection error of every observed board corner, with the board
poses eliminated by the Schur complement (each board pose is a 6x6 block), so the reduced system
is only (cameras x parameters per camera) wide. The model is exactly OpenCV's lens model: the
projection and its derivatives with respect to the intrinsics and to the point in the camera
frame come from one ``cv2.projectPoints`` call per camera over all of that camera's corners; the
pose derivatives are chained in numpy. Everything is vectorised over observations (no Python
loop over views), so 14 cameras x 2,000 board poses solve in seconds.

Parameterisation
- camera c: intrinsics (fx, fy, cx, cy, dist[D]) and ``rt_cam_ref`` (Rodrigues + translation);
  the reference camera's extrinsics are fixed at identity (the gauge).
- frame f: ``rt_ref_board`` (board -> reference frame).
- observation (c, f, p): ``uv = project(K_c, d_c, rt_cam_ref_c o rt_ref_board_f, X_p)``.
- rotation steps are applied on the left (``R <- exp([w]_x) R``), which keeps the Jacobian
  simple and well conditioned at any angle; the state stays in Rodrigues vectors.

Each corner carries a weight (1 / its standard deviation in px, relative); outliers are found by
a robust scale (MAD) of the weighted residuals and removed, iteratively.

Optional Gaussian priors (a MAP estimate, off unless configured): distortion coefficients
around 0 and the principal point around the image centre, each with a standard deviation in
its own units. Their residuals are scaled by the corner noise found in the previous round, so a
prior means the same whatever the number of corners. They matter where the data say little:
lens distortion far from every board view, and the principal point, which trades against
the camera's rotation.

Lenses calibrated beforehand (:mod:`calibrate.lenses`: a camera's own intrinsic take, or a
previous calibration) are held (``fixed_intrinsics_cameras``) or enter as a full Gaussian prior
``sigma^2 (x - m)^T L (x - m)`` with the take's information matrix ``L``
(``intrinsics_prior``; :meth:`BundleAdjuster.intrinsics_information` computes it), scaled by
the corner noise like the priors above so that it is a MAP estimate with the take.
"""

from __future__ import annotations

import contextlib
from dataclasses import dataclass, field

import cv2
import numpy as np

from rig.errors import StudioError
from rig.geometry.projection import project_camera_points
from rig.geometry.rotations import matrix_to_rodrigues, rodrigues_to_matrix


@dataclass
class Observation:
    """Corners of one board seen by one camera in one frame."""

    camera: int
    frame: int
    point_ids: np.ndarray
    """(P,) indices into the board's object points."""
    uv: np.ndarray
    """(P, 2) pixels (OpenCV convention)."""
    weight: np.ndarray | None = None
    """(P,) relative weights (1 / sigma); ``None`` = all ones."""

    def __post_init__(self) -> None:
        self.point_ids = np.asarray(self.point_ids, dtype=np.int64).reshape(-1)
        self.uv = np.asarray(self.uv, dtype=np.float64).reshape(-1, 2)
        self.weight = (np.ones(len(self.point_ids)) if self.weight is None
                       else np.asarray(self.weight, dtype=np.float64).reshape(-1))


@dataclass
class BundleConfig:
    """Options of the joint refinement."""

    n_dist: int = 5
    """Distortion coefficients solved per camera: 4, 5 (default OpenCV), 8 (rational), 12, 14."""
    fix_dist: tuple[int, ...] = ()
    """Indices of distortion coefficients held at their seed (e.g. (4,) to fix k3)."""
    fix_intrinsics: bool = False
    """Hold every intrinsic parameter at its seed (extrinsics-only refinement)."""
    fix_aspect_ratio: float | None = None
    """Hold ``fy = ratio * fx`` (OpenCV's ``CALIB_FIX_ASPECT_RATIO`` is ratio 1): fx is solved
    and fy follows it; ``None`` solves both."""
    max_iterations: int = 60
    """LM iterations per outlier-rejection round."""
    outlier_rounds: int = 4
    """Rounds of (solve, reject outliers)."""
    outlier_threshold: float = 4.5
    """Reject corners whose weighted residual norm exceeds this many robust sigmas."""
    tolerance: float = 1e-10
    """Relative cost decrease that ends the LM loop."""
    prior_dist_sigma: tuple[float, ...] | None = (0.0, 0.0, 0.0, 0.0, 0.1)
    """Standard deviation of a zero-mean Gaussian prior per distortion coefficient, OpenCV
    order k1 k2 p1 p2 k3 k4 k5 k6 s1 s2 s3 s4 tx ty; the last value repeats for the rest and
    0 means no prior. The default holds only the high-order terms (k3 on): board views rarely
    reach the image corners, where r^6 lives, and without it k3 wandered to +-0.9 on a
    simulated ring (true |k3| < 0.02) and tripled the triangulation error far from the views.
    0.1 is about 1.4 px at the corner of a 1024 px image with a 40 degree lens. ``None``: none."""
    prior_principal_point_sigma_px: float | None = None
    """Standard deviation of a Gaussian prior of the principal point around the image centre,
    px (needs the image sizes); ``None`` = no prior."""
    fixed_intrinsics_cameras: tuple[int, ...] = ()
    """Cameras whose intrinsics are held at their seed (lenses calibrated beforehand, from
    their own takes or a previous calibration: :mod:`calibrate.intrinsics`)."""
    intrinsics_prior: tuple[tuple[int, np.ndarray, np.ndarray], ...] = ()
    """Per camera ``(camera, mean (4 + D,), information (4 + D, 4 + D))``: a Gaussian prior of
    its intrinsics with that inverse covariance (parameter units; an intrinsic take's
    :meth:`BundleAdjuster.intrinsics_information`). It replaces the distortion prior above
    for that camera (the take's own solve had it)."""


@dataclass
class BundleState:
    """The parameters being solved; all arrays float64."""

    intrinsics: np.ndarray
    """(C, 4 + D) fx, fy, cx, cy, dist."""
    rt_cam_ref: np.ndarray
    """(C, 6) camera poses; row ``ref_camera`` stays zero."""
    rt_ref_board: np.ndarray
    """(F, 6) board poses."""
    ref_camera: int = 0

    def copy(self) -> BundleState:
        return BundleState(self.intrinsics.copy(), self.rt_cam_ref.copy(),
                           self.rt_ref_board.copy(), self.ref_camera)


@dataclass
class BundleResult:
    state: BundleState
    inlier: list[np.ndarray]
    """Per observation (P,) bool: corner kept."""
    residuals: list[np.ndarray]
    """Per observation (P, 2) final residuals (projected - observed), px."""
    cost_history: list[float] = field(default_factory=list)
    iterations: int = 0
    sigma_px: float = float("nan")
    """Robust per-coordinate noise estimate of unit-weight corners."""


def _K(intr: np.ndarray) -> np.ndarray:
    return np.array([[intr[0], 0.0, intr[2]], [0.0, intr[1], intr[3]], [0.0, 0.0, 1.0]])


def project_observation(state: BundleState, obj: np.ndarray, obs: Observation,
                        with_jacobian: bool = False):
    """Project an observation's corners. Returns uv (P, 2) and, optionally, the Jacobians
    d uv / d (intrinsics, rt_cam_ref) as (2P, 4 + D + 6) and d uv / d rt_ref_board as (2P, 6)
    (Rodrigues parameters, as OpenCV's ``composeRT`` defines them)."""
    c, f = obs.camera, obs.frame
    rc, tc = state.rt_cam_ref[c, :3], state.rt_cam_ref[c, 3:]
    rb, tb = state.rt_ref_board[f, :3], state.rt_ref_board[f, 3:]
    intr = state.intrinsics[c]
    dist = intr[4:]
    r3, t3, dr3dr1, dr3dt1, dr3dr2, dr3dt2, dt3dr1, dt3dt1, dt3dr2, dt3dt2 = cv2.composeRT(rb, tb, rc, tc)
    X = obj[obs.point_ids]
    uv, J = cv2.projectPoints(X, r3, t3, _K(intr), dist)
    uv = uv.reshape(-1, 2)
    if not with_jacobian:
        return uv
    Jr, Jt = J[:, 0:3], J[:, 3:6]
    J_intr = J[:, 6:]  # fx fy cx cy dist...
    # chain rule through the composition (1 = board pose, 2 = camera pose)
    J_cam_pose = np.hstack([Jr @ dr3dr2 + Jt @ dt3dr2, Jr @ dr3dt2 + Jt @ dt3dt2])
    J_board = np.hstack([Jr @ dr3dr1 + Jt @ dt3dr1, Jr @ dr3dt1 + Jt @ dt3dt1])
    return uv, np.hstack([J_intr, J_cam_pose]), J_board


# ----------------------------------------------------------------------------------------------
# packed observations
class _Packed:
    """Observations padded to a common corner count: (O, Pmax) arrays, padding weight 0, plus
    per-camera copies (``cams[c]``) so that each LM iteration slices nothing."""

    def __init__(self, obj: np.ndarray, observations: list[Observation], n_cameras: int) -> None:
        O = len(observations)
        counts = np.array([len(o.point_ids) for o in observations], dtype=np.int64)
        Pm = max(1, int(counts.max()) if O else 1)
        self.cam = np.array([o.camera for o in observations], dtype=np.int64)
        self.frame = np.array([o.frame for o in observations], dtype=np.int64)
        self.ids = np.zeros((O, Pm), dtype=np.int64)
        self.uv = np.zeros((O, Pm, 2))
        self.w = np.zeros((O, Pm))
        self.valid = np.zeros((O, Pm), dtype=bool)
        for k, o in enumerate(observations):
            n = counts[k]
            self.ids[k, :n], self.uv[k, :n], self.w[k, :n] = o.point_ids, o.uv, o.weight
            self.valid[k, :n] = True
        self.X = obj[self.ids]  # (O, Pm, 3)
        self.counts = counts
        self.by_cam = [np.flatnonzero(self.cam == c) for c in range(n_cameras)]
        # per camera: (observation indices, frames, X (n, Pm, 3), uv (n, Pm, 2))
        self.cams = [(idx, self.frame[idx], self.X[idx], self.uv[idx]) for idx in self.by_cam]


def _rot(rvecs: np.ndarray) -> np.ndarray:
    return rodrigues_to_matrix(rvecs)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise ``a x b`` for a (..., 3) and b (..., 2, 3) (one cross product per pixel axis)."""
    a = a[..., None, :]
    return np.stack([a[..., 1] * b[..., 2] - a[..., 2] * b[..., 1],
                     a[..., 2] * b[..., 0] - a[..., 0] * b[..., 2],
                     a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]], axis=-1)


def single_threaded_blas():
    """A context with BLAS on one thread: the systems here are small (a few hundred unknowns),
    and a multi-threaded OpenBLAS on a busy machine runs them 10-80x slower than one thread."""
    try:
        from threadpoolctl import threadpool_limits
    except ImportError:  # optional at run time; only speed depends on it
        return contextlib.nullcontext()
    return threadpool_limits(limits=1, user_api="blas")


class BundleAdjuster:
    """Levenberg-Marquardt with a Schur complement over board poses."""

    def __init__(self, object_points: np.ndarray, observations: list[Observation],
                 config: BundleConfig | None = None,
                 image_sizes: list[tuple[int, int]] | None = None) -> None:
        """``image_sizes`` (per camera (width, height)) is needed only by the principal-point
        prior (its mean is the image centre)."""
        self.obj = np.asarray(object_points, dtype=np.float64)
        self.obs = observations
        self.cfg = config or BundleConfig()
        self.image_sizes = image_sizes

    # -- parameter masks ------------------------------------------------------------------------
    def _free_camera_params(self, state: BundleState) -> np.ndarray:
        """(C, 4 + D + 6) bool: which per-camera parameters are solved."""
        C, nI = state.intrinsics.shape
        free = np.ones((C, nI + 6), dtype=bool)
        if self.cfg.fix_intrinsics:
            free[:, :nI] = False
        if self.cfg.fix_aspect_ratio is not None:
            free[:, 1] = False  # fy follows fx (see _apply)
        for k in self.cfg.fix_dist:
            if 4 + k < nI:
                free[:, 4 + k] = False
        for c in self.cfg.fixed_intrinsics_cameras:
            free[c, :nI] = False
        free[state.ref_camera, nI:] = False
        return free

    def _prior(self, state: BundleState) -> tuple[np.ndarray, np.ndarray]:
        """(C, nI) prior means and inverse standard deviations (0 = no prior) of the
        intrinsics."""
        C, nI = state.intrinsics.shape
        mean = state.intrinsics.copy()
        inv_sigma = np.zeros((C, nI))
        cfg = self.cfg
        if cfg.prior_dist_sigma is not None and nI > 4:
            s = np.asarray(cfg.prior_dist_sigma, dtype=np.float64).reshape(-1)
            s = np.concatenate([s, np.full(max(0, nI - 4 - len(s)), s[-1])])[: nI - 4]
            mean[:, 4:] = 0.0
            with np.errstate(divide="ignore"):
                inv_sigma[:, 4:] = np.where((s > 0) & np.isfinite(s), 1.0 / s, 0.0)
        if cfg.prior_principal_point_sigma_px is not None:
            if self.image_sizes is None:
                raise StudioError("bundle adjustment: the principal-point prior needs the image "
                                  "sizes (BundleAdjuster(..., image_sizes=...))")
            wh = np.asarray(self.image_sizes, dtype=np.float64)
            mean[:, 2:4] = (wh - 1.0) / 2.0
            inv_sigma[:, 2:4] = 1.0 / cfg.prior_principal_point_sigma_px
        for c, _mean, _info in cfg.intrinsics_prior:
            inv_sigma[c] = 0.0  # the camera's full prior (_full_prior) takes over
        return mean, inv_sigma

    def _full_prior(self, state: BundleState) -> list[tuple[int, np.ndarray, np.ndarray]]:
        """``intrinsics_prior`` checked against the state: (camera, mean, information)."""
        C, nI = state.intrinsics.shape
        out = []
        for c, mean, info in self.cfg.intrinsics_prior:
            mean = np.asarray(mean, dtype=np.float64).reshape(-1)
            info = np.asarray(info, dtype=np.float64)
            if not 0 <= c < C or mean.shape != (nI,) or info.shape != (nI, nI):
                raise StudioError(f"bundle adjustment: the intrinsics prior of camera {c} needs "
                                  f"a mean ({nI},) and an information ({nI}, {nI}), got "
                                  f"{mean.shape} and {info.shape}")
            out.append((c, mean, 0.5 * (info + info.T)))
        return out

    # -- projection -----------------------------------------------------------------------------
    @staticmethod
    def _camera_points(state: BundleState, Rf_all: np.ndarray, Rc_all: np.ndarray,
                       frames: np.ndarray, X: np.ndarray, c: int):
        """Board corners of one camera's views: R_f X (n, Pm, 3), R_c Y, X_cam and R_c."""
        Q = X @ Rf_all[frames].transpose(0, 2, 1)  # R_f X  (n, Pm, 3)
        Y = Q + state.rt_ref_board[frames, None, 3:]
        Rc = Rc_all[c]
        Z = Y @ Rc.T  # R_c Y
        return Q, Z, Z + state.rt_cam_ref[c, 3:], Rc

    def _residuals(self, state: BundleState, pk: _Packed) -> np.ndarray:
        """(O, Pm, 2) projected - observed (unweighted)."""
        out = np.zeros_like(pk.uv)
        Rf_all, Rc_all = _rot(state.rt_ref_board[:, :3]), _rot(state.rt_cam_ref[:, :3])
        for c, (idx, frames, X, uv) in enumerate(pk.cams):
            if len(idx) == 0:
                continue
            _Q, _Z, Xc, _Rc = self._camera_points(state, Rf_all, Rc_all, frames, X, c)
            intr = state.intrinsics[c]
            out[idx] = project_camera_points(Xc, _K(intr), intr[4:]) - uv
        return out

    def _cost(self, state: BundleState, pk: _Packed, wm: np.ndarray, prior,
              full_prior=(), noise_px: float = 1.0) -> float:
        r = self._residuals(state, pk) * wm[..., None]
        total = float(np.sum(r * r))
        if prior is not None:
            mean, inv_sigma, noise = prior
            total += float(np.sum((noise * inv_sigma * (state.intrinsics - mean)) ** 2))
        for c, mean, info in full_prior:  # noise^2 (x - m)^T L (x - m): px^2, as the corners
            d = state.intrinsics[c] - mean
            total += float(noise_px**2 * d @ info @ d)
        return total if np.isfinite(total) else np.inf

    def _normal_equations(self, state: BundleState, pk: _Packed, wm: np.ndarray,
                          free: np.ndarray):
        """U (C, nc, nc), g_c (C, nc), V (F, 6, 6), g_f (F, 6), W (F, C, nc, 6)."""
        C, nI = state.intrinsics.shape
        nc = nI + 6
        F = state.rt_ref_board.shape[0]
        U = np.zeros((C, nc, nc))
        g_c = np.zeros((C, nc))
        V = np.zeros((F, 6, 6))
        g_f = np.zeros((F, 6))
        W = np.zeros((F, C, nc, 6))
        Rf_all, Rc_all = _rot(state.rt_ref_board[:, :3]), _rot(state.rt_cam_ref[:, :3])
        for c, (idx, f, X, uv_obs) in enumerate(pk.cams):
            if len(idx) == 0:
                continue
            n, Pm = len(idx), pk.ids.shape[1]
            Q, Z, Xc, Rc = self._camera_points(state, Rf_all, Rc_all, f, X, c)
            intr = state.intrinsics[c]
            uv, J = cv2.projectPoints(Xc.reshape(-1, 1, 3), np.zeros(3), np.zeros(3), _K(intr),
                                      intr[4:])
            J = J.reshape(n, Pm, 2, -1)
            dUdX = J[..., 3:6]  # d uv / d X_cam (the translation columns at identity pose)
            G = dUdX @ Rc  # d uv / d Y
            w = wm[idx][:, :, None, None]  # (n, Pm, 1, 1)
            # left rotation steps: d X_cam / d w_cam = -[Z]_x, d Y / d w_board = -[Q]_x
            Ji: np.ndarray = J[..., 6:6 + nI]
            if self.cfg.fix_aspect_ratio is not None:  # one focal: d/dfx + ratio d/dfy
                Ji = Ji.copy()
                Ji[..., 0] += Ji[..., 1] * self.cfg.fix_aspect_ratio
            A = np.concatenate([Ji, _cross(Z, dUdX), dUdX], axis=-1) * (w * free[c])
            B = np.concatenate([_cross(Q, G), G], axis=-1) * w
            A2 = A.reshape(n, Pm * 2, nc)
            B2 = B.reshape(n, Pm * 2, 6)
            r2 = ((uv.reshape(n, Pm, 2) - uv_obs) * wm[idx][..., None]).reshape(n, Pm * 2)
            Af = A2.reshape(-1, nc)
            U[c] = Af.T @ Af
            g_c[c] = Af.T @ r2.reshape(-1)
            B2t = B2.transpose(0, 2, 1)
            np.add.at(V, f, B2t @ B2)
            np.add.at(g_f, f, (B2t @ r2[..., None])[..., 0])
            np.add.at(W, (f, np.full(n, c)), A2.transpose(0, 2, 1) @ B2)
        return U, g_c, V, g_f, W

    def _step(self, U, g_c, V, g_f, W, lam: float, free: np.ndarray, frame_used: np.ndarray):
        """Solve the damped system by the Schur complement. Returns (dc (C, nc), df (F, 6))."""
        C, nc = g_c.shape
        F = V.shape[0]
        diag = np.arange(nc)
        Ud = U.copy()
        Ud[:, diag, diag] += lam * np.maximum(U[:, diag, diag], 1e-12)
        fixed = ~free
        Ud[:, diag, diag] = np.where(fixed, 1.0, Ud[:, diag, diag])
        d6 = np.arange(6)
        Vd = V.copy()
        Vd[:, d6, d6] += lam * np.maximum(V[:, d6, d6], 1e-12)
        Vd[~frame_used] = np.eye(6)
        Vinv = np.linalg.inv(Vd)
        Wf = W.reshape(F, C * nc, 6)
        Y = Wf @ Vinv  # (F, C nc, 6)
        S = np.zeros((C * nc, C * nc))
        for c in range(C):
            S[c * nc:(c + 1) * nc, c * nc:(c + 1) * nc] = Ud[c]
        Yt = Y.transpose(1, 0, 2).reshape(C * nc, 6 * F)
        Wt = Wf.transpose(1, 0, 2).reshape(C * nc, 6 * F)
        S -= Yt @ Wt.T
        rhs = -g_c.reshape(-1) + np.einsum("fai,fi->a", Y, g_f)
        rhs = np.where(fixed.reshape(-1), 0.0, rhs)
        dc = np.linalg.solve(S, rhs)
        b = -g_f - np.einsum("fai,a->fi", Wf, dc)
        df = np.einsum("fij,fj->fi", Vinv, b)
        df[~frame_used] = 0.0
        return dc.reshape(C, nc), df

    def _apply(self, state: BundleState, dc: np.ndarray, df: np.ndarray) -> BundleState:
        nI = state.intrinsics.shape[1]
        out = state.copy()
        out.intrinsics += dc[:, :nI]
        if self.cfg.fix_aspect_ratio is not None:
            out.intrinsics[:, 1] = out.intrinsics[:, 0] * self.cfg.fix_aspect_ratio
        Rc = rodrigues_to_matrix(dc[:, nI:nI + 3]) @ _rot(state.rt_cam_ref[:, :3])
        out.rt_cam_ref[:, :3] = matrix_to_rodrigues(Rc)
        out.rt_cam_ref[:, 3:] += dc[:, nI + 3:]
        out.rt_cam_ref[state.ref_camera] = state.rt_cam_ref[state.ref_camera]
        Rf = rodrigues_to_matrix(df[:, :3]) @ _rot(state.rt_ref_board[:, :3])
        out.rt_ref_board[:, :3] = matrix_to_rodrigues(Rf)
        out.rt_ref_board[:, 3:] += df[:, 3:]
        return out

    def _solve_masks(self, state: BundleState, pk: _Packed, mask: np.ndarray,
                     noise_px: float) -> tuple[BundleState, list[float], int]:
        cfg = self.cfg
        wm = pk.w * mask
        free = self._free_camera_params(state)
        F = state.rt_ref_board.shape[0]
        frame_used = np.zeros(F, dtype=bool)
        frame_used[pk.frame[mask.any(axis=1)]] = True
        mean, inv_sigma = self._prior(state)
        inv_sigma = inv_sigma * free[:, : state.intrinsics.shape[1]]
        prior = (mean, inv_sigma, noise_px) if np.any(inv_sigma > 0) else None
        full_prior = [(c, m, info) for c, m, info in self._full_prior(state)
                      if free[c, : state.intrinsics.shape[1]].any()]
        nI = state.intrinsics.shape[1]
        lam = 1e-5  # a good seed: start close to Gauss-Newton
        cost = self._cost(state, pk, wm, prior, full_prior, noise_px)
        history = [cost]
        it = 0
        while it < cfg.max_iterations:
            it += 1
            U, g_c, V, g_f, W = self._normal_equations(state, pk, wm, free)
            if prior is not None:
                p2 = (noise_px * inv_sigma) ** 2  # (C, nI)
                k = np.arange(nI)
                U[:, k, k] += p2
                g_c[:, :nI] += p2 * (state.intrinsics - mean)
            for c, m, info in full_prior:  # held terms (fix_dist, ...) stay out of it
                U[c, :nI, :nI] += noise_px**2 * info * np.outer(free[c, :nI], free[c, :nI])
                g_c[c, :nI] += noise_px**2 * info @ (state.intrinsics[c] - m)
            improved, rel = False, 0.0
            for _ in range(12):
                try:
                    dc, df = self._step(U, g_c, V, g_f, W, lam, free, frame_used)
                except np.linalg.LinAlgError:
                    lam *= 10.0
                    continue
                trial = self._apply(state, dc, df)
                new_cost = self._cost(trial, pk, wm, prior, full_prior, noise_px)
                if new_cost < cost:
                    rel = (cost - new_cost) / max(cost, 1e-300)
                    state, cost = trial, new_cost
                    lam = max(lam / 10.0, 1e-12)
                    improved = True
                    break
                lam *= 10.0
            history.append(cost)
            if not improved or rel < cfg.tolerance:
                break
        return state, history, it

    def intrinsics_information(self, result: BundleResult) -> np.ndarray:
        """(C, 4 + D, 4 + D) Fisher information (inverse covariance, parameter units) of each
        camera's intrinsics at ``result``: the board poses marginalised (Schur complement),
        every other camera parameter held, the inlier corners weighted as in the solve with
        noise ``result.sigma_px``, plus the priors. In a one-camera solve (a lens from its
        own take, the camera pose being the fixed gauge) its inverse is the covariance of the
        lens; held parameters have zero rows."""
        state = result.state
        C, nI = state.intrinsics.shape
        pk = _Packed(self.obj, self.obs, C)
        mask = np.zeros_like(pk.valid)
        for k, m in enumerate(result.inlier):
            mask[k, : len(m)] = m
        free = self._free_camera_params(state)
        with single_threaded_blas():
            U, _g, V, _gf, W = self._normal_equations(state, pk, pk.w * mask, free)
            used = np.zeros(V.shape[0], dtype=bool)
            used[pk.frame[mask.any(axis=1)]] = True
            V[~used] = np.eye(6)
            Vinv = np.linalg.inv(V)
            out = np.stack([U[c, :nI, :nI] - np.einsum("fij,fjk,flk->il", W[:, c, :nI], Vinv,
                                                       W[:, c, :nI]) for c in range(C)])
        out /= max(float(result.sigma_px), 1e-12) ** 2
        _mean, inv_sigma = self._prior(state)
        diag = np.arange(nI)
        out[:, diag, diag] += (inv_sigma * free[:, :nI]) ** 2
        for c, _m, info in self._full_prior(state):
            out[c] += info * np.outer(free[c, :nI], free[c, :nI])
        return 0.5 * (out + out.transpose(0, 2, 1))

    def solve(self, seed: BundleState) -> BundleResult:
        """Refine from ``seed``; alternate LM solves with outlier rejection."""
        if not self.obs:
            raise StudioError("bundle adjustment: no observations")
        with single_threaded_blas():
            return self._solve(seed)

    def _solve(self, seed: BundleState) -> BundleResult:
        C = seed.intrinsics.shape[0]
        pk = _Packed(self.obj, self.obs, C)
        mask = pk.valid.copy()
        state = seed.copy()
        if self.cfg.fix_aspect_ratio is not None:
            state.intrinsics[:, 1] = state.intrinsics[:, 0] * self.cfg.fix_aspect_ratio
        history: list[float] = []
        iterations = 0
        # the prior's noise scale: the seed's robust residual scale, then each round's estimate
        norms = np.linalg.norm(self._residuals(state, pk) * pk.w[..., None], axis=-1)
        sigma = float(np.median(norms[mask]) / np.sqrt(2 * np.log(2))) if mask.any() else 1.0
        for _round in range(max(1, self.cfg.outlier_rounds)):
            state, h, it = self._solve_masks(state, pk, mask, sigma)
            history += h
            iterations += it
            norms = np.linalg.norm(self._residuals(state, pk) * pk.w[..., None], axis=-1)
            # per-coordinate sigma from the median 2D norm (Rayleigh: median = sigma sqrt(2 ln 2))
            sigma = float(np.median(norms[mask]) / np.sqrt(2 * np.log(2)))
            new_mask = pk.valid & (norms <= self.cfg.outlier_threshold * sigma)
            changed = int(np.sum(new_mask != mask))
            mask = new_mask
            if changed == 0:
                break
        res = self._residuals(state, pk)
        n = pk.counts
        return BundleResult(state=state, inlier=[mask[k, :n[k]].copy() for k in range(len(n))],
                            residuals=[res[k, :n[k]].copy() for k in range(len(n))],
                            cost_history=history, iterations=iterations, sigma_px=sigma)
