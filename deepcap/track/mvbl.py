"""The multi-view baseline (MVBL, paper Sec. 5): per-frame optimisation of the skeletal pose, and
optionally of the embedded graph, against multi-view keypoints and silhouettes with Adam.

Per frame f the unknowns are the joint angles theta (D,), the world root rotation alpha (3,)
(Euler, R = Rz Ry Rx) and the root position t (3,) - the world path of
:class:`deepcap.layers.character_model.CharacterModel` - and with ``deform`` the node Euler
angles A (K, 3) and translations T (K, 3). The energy of the pose stage is

    E_pose = w_kp  L_kp / sum(lambda sigma)  +  w_limit L_limit  +  w_sil  L_sil / |B|

with the paper's losses: L_kp (Eq. 6, hierarchical weights lambda on the first frame), L_limit
(Eqs. 7-8), L_sil (Eq. 11 on the boundary vertices B of every camera, with the directional
weights). Dividing by the total keypoint weight and by the number of boundary vertices makes the
two data terms mean squared pixels (image pixels for L_kp, DT pixels for L_sil), so that the
weights do not depend on the number of cameras or vertices. The deformation stage (``deform``)
adds A and T and minimises

    E_def = w_sil L_sil / |B|  +  w_kpg L_kpg / sum(sigma)  +  w_arap L_arap / sum(u)
            +  w_anchor mean_k |T_k|^2

(Eqs. 11-13, plus an anchor: ARAP leaves a rigid motion of the whole graph free, and with a
weaker ARAP single nodes were dragged 10-25 cm by silhouette points) with the pose held. The boundary set and the directional weights are computed
without gradient (as in the paper) and refreshed every ``boundary_every`` iterations.

Initialisation: the first frame (and any frame after a failure) starts from a closed form - the
landmarks triangulated from the confident detections, the rest skeleton's torso aligned to them
by a weighted Kabsch fit - followed by a 3D landmark fit; every later frame starts from the
previous one, extrapolated with its velocity (``extrapolate``).
"""

from __future__ import annotations

import time
from collections.abc import Callable, Iterable, Iterator
from dataclasses import dataclass, field
from typing import Literal, overload

import roma
import torch
from torch import Tensor

from deepcap.character.subject import Character
from deepcap.layers.alignment import MIN_CONFIDENCE
from deepcap.layers.character_model import CharacterModel
from deepcap.layers.tensor_geometry import vertex_normals
from deepcap.layers.visibility import boundary_vertices, coverage_mask
from deepcap.losses.arap import arap_loss
from deepcap.losses.keypoints import TORSO_LANDMARKS, hierarchical_weights, keypoint_loss
from deepcap.losses.kpgraph import keypoint_graph_loss
from deepcap.losses.limits import limit_loss
from deepcap.losses.silhouette import (
    directional_weights,
    project_to_dt,
    projected_normals,
    silhouette_loss,
)
from rig.errors import ConfigError, ShapeError
from rig.geometry.torch_ops import CameraTensors, matrix_to_euler_xyz
from rig.geometry.torch_triangulation import triangulate


@dataclass
class TrackConfig:
    """Options of the multi-view tracker (:class:`MultiViewTracker`)."""

    iterations: int = 60
    """Adam iterations of the pose stage per frame (warm-started frames)."""
    first_iterations: int = 150
    """Adam iterations of the pose stage on a frame started from the closed form."""
    init_3d_iterations: int = 500
    """L-BFGS iterations of the 3D landmark fit before the pose stage (about 1 ms each: the
    skeleton alone; 100 left the landmarks up to 7 mm from exact triangulated ones, 500 within
    0.1 mm)."""
    refit_3d_iterations: int = 100
    """L-BFGS iterations of the 3D landmark fit on warm-started frames (0: none; Adam alone then
    moves the pose from the previous frame)."""
    lr_angles_rad: float = 0.003
    """Adam step of theta and alpha (radians)."""
    lr_translation_m: float = 0.001
    """Adam step of t (metres)."""
    lr_final_fraction: float = 0.1
    """The steps decay exponentially over each stage to this fraction of their start (Adam
    moves every parameter by about its step: a constant step would leave it jittering by that
    much around the optimum)."""
    w_keypoints: float = 1.0
    """Weight of L_kp as a mean squared image pixel."""
    w_limits: float = 100.0
    """Weight of L_limit (squared radians)."""
    silhouette: bool = True
    """Use the silhouette term in the pose stage (needs distance images)."""
    w_silhouette: float = 1.0
    """Weight of L_sil as a mean squared DT pixel."""
    boundary_every: int = 10
    """Iterations between recomputations of the boundary set and rho."""
    raster: Literal["torch", "cv2"] = "torch"
    """Coverage rasteriser: ``torch`` or ``cv2`` (``deepcap.layers.visibility``)."""
    front_only: bool | None = None
    """Rasterise front faces only (exact for a closed template, 30 % faster); None: when the
    template is closed (every edge shared by two faces)."""
    deform: bool = False
    """Also solve the embedded graph (A, T) per frame, after the pose."""
    deform_iterations: int = 60
    """Adam iterations of the deformation stage."""
    lr_deform: float = 0.005
    """Adam step of A (radians) and T (metres)."""
    w_kpg: float = 0.05
    """Weight of L_kpg (mean squared image pixels) in the deformation stage."""
    w_arap: float = 1.0e4
    """Weight of L_arap (normalised by the total edge weight, metres) in the deformation stage."""
    w_anchor: float = 1.0e4
    """Weight of the mean squared node translation (m^2) in the deformation stage: ARAP leaves
    a rigid motion of the whole graph free, which the pose stage has already fixed."""
    extrapolate: bool = True
    """Warm start from the previous frame plus its velocity (else the previous frame)."""
    min_confidence: float = MIN_CONFIDENCE
    """Detections below it are ignored (paper Eq. 2)."""
    min_views: int = 2
    """A landmark needs this many confident views to be triangulated for the initialisation."""

    def __post_init__(self) -> None:
        for name in ("iterations", "first_iterations", "init_3d_iterations", "boundary_every",
                     "deform_iterations", "refit_3d_iterations"):
            if getattr(self, name) < (1 if name == "boundary_every" else 0):
                raise ConfigError(f"TrackConfig.{name} must be >= 0 (>= 1 for boundary_every)")
        if self.raster not in ("torch", "cv2"):
            raise ConfigError(f"TrackConfig.raster must be 'torch' or 'cv2', got {self.raster!r}")
        if self.min_views < 2:
            raise ConfigError("TrackConfig.min_views must be >= 2")


@dataclass
class FrameObservation:
    """The multi-view evidence of one frame (C cameras, M landmarks, D x D distance images)."""

    frame: int
    keypoints: Tensor
    """(C, M, 2) detections, full-image pixels."""
    confidence: Tensor
    """(C, M) detector confidences (0: missing)."""
    dt: Tensor | None = None
    """(C, D, D) distance images (0 where a camera has no view), or None: no silhouettes."""
    dt_scale: Tensor | None = None
    """(C, 2) image -> DT pixel scale."""
    dt_offset: Tensor | None = None
    """(C, 2) image -> DT pixel offset."""


@dataclass
class FramePose:
    """The tracker's state and result for one frame."""

    frame: int
    theta: Tensor
    """(D,) joint angles."""
    alpha: Tensor
    """(3,) world root rotation, Euler (R = Rz Ry Rx)."""
    t: Tensor
    """(3,) root position, metres."""
    A: Tensor | None = None
    """(K, 3) node Euler angles (``deform``)."""
    T: Tensor | None = None
    """(K, 3) node translations (``deform``)."""
    stats: dict = field(default_factory=dict)
    """keypoint_rms_px, silhouette_rms_dt_px, iterations, seconds, initialised."""


def triangulate_landmarks(keypoints: Tensor, confidence: Tensor, cams: CameraTensors,
                          min_confidence: float = MIN_CONFIDENCE, min_views: int = 2
                          ) -> tuple[Tensor, Tensor]:
    """Every landmark triangulated from its confident detections, confidences as weights (the
    weighted DLT, :func:`rig.geometry.torch_triangulation.triangulate`).

    Args:
        keypoints: (C, M, 2) pixels; confidence: (C, M).
    Returns:
        points (M, 3) world (NaN where fewer than ``min_views`` confident views) and the
        number of views used (M,).
    """
    C, M = confidence.shape
    if keypoints.shape != (C, M, 2) or len(cams) != C:
        raise ShapeError(f"keypoints {tuple(keypoints.shape)}, confidence "
                         f"{tuple(confidence.shape)} and {len(cams)} cameras do not match")
    w = torch.where((confidence >= min_confidence) & torch.isfinite(keypoints).all(-1),
                    confidence, torch.zeros_like(confidence))  # (C, M)
    return triangulate(keypoints, cams, w, min_views=min_views), (w > 0).sum(0)


def is_closed(faces: Tensor) -> bool:
    """Every edge of the (T, 3) triangles is shared by exactly two of them."""
    e = torch.cat([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]).sort(dim=1).values
    _, counts = torch.unique(e.cpu(), dim=0, return_counts=True)
    return bool((counts == 2).all())


class MultiViewTracker:
    """The MVBL of one character in one calibrated studio.

    Args:
        character: the actor (:func:`deepcap.character.load_character`).
        cams: (C,) cameras of the observations, same dtype and device as the character.
        config: options.
    """

    def __init__(self, character: Character, cams: CameraTensors,
                 config: TrackConfig | None = None) -> None:
        self.cfg = config or TrackConfig()
        self.model = CharacterModel(character, cams, self.cfg.min_confidence)
        self.character, self.cams = character, cams
        sk = character.skeleton
        self.torso = torch.tensor([n in TORSO_LANDMARKS for n in sk.landmark_names])
        self.dtype, self.device = character.dtype, character.device
        self.front_only = (self.cfg.front_only if self.cfg.front_only is not None
                           else is_closed(character.faces))

    # ------------------------------------------------------------------------------------------
    @overload
    def _tensor(self, x: Tensor) -> Tensor: ...

    @overload
    def _tensor(self, x: None) -> None: ...

    def _tensor(self, x: Tensor | None) -> Tensor | None:
        return None if x is None else x.to(self.device, self.dtype)

    def initial_pose(self, obs: FrameObservation) -> FramePose:
        """The closed-form start: triangulated landmarks, the rest torso Kabsch-aligned to them.

        Raises:
            ConfigError: fewer than 3 torso landmarks could be triangulated (the frame does not
                show the subject in enough views).
        """
        kp, conf = self._tensor(obs.keypoints), self._tensor(obs.confidence)
        X, _ = triangulate_landmarks(kp, conf, self.cams, self.cfg.min_confidence,
                                     self.cfg.min_views)
        D = self.character.n_dofs
        zero = torch.zeros(1, 3, dtype=self.dtype, device=self.device)
        rest = self.model.kinematics(torch.zeros(1, D, dtype=self.dtype, device=self.device),
                                     zero).landmarks[0]  # (M, 3), root at the origin
        ok = torch.isfinite(X).all(-1)
        use = ok & self.torso.to(ok.device)
        if int(use.sum()) < 3:
            use = ok
        if int(use.sum()) < 3:
            raise ConfigError(f"frame {obs.frame}: only {int(ok.sum())} landmarks are seen "
                              f"confidently in {self.cfg.min_views} or more cameras; the tracker "
                              f"needs at least 3 to start")
        R, t = roma.rigid_points_registration(rest[use], X[use])  # Kabsch, R proper
        return FramePose(obs.frame, torch.zeros(D, dtype=self.dtype, device=self.device),
                         matrix_to_euler_xyz(R), t, stats={"initialised": True})

    def fit_landmarks_3d(self, pose: FramePose, obs: FrameObservation,
                         iterations: int | None = None) -> FramePose:
        """Fit theta, alpha, t to the triangulated landmarks (L-BFGS on a smooth least-squares
        problem in 33 unknowns: it converges in tens of steps from the rest pose, where Adam's
        bounded steps would need hundreds); a well-conditioned start for the image terms."""
        kp, conf = self._tensor(obs.keypoints), self._tensor(obs.confidence)
        X, _ = triangulate_landmarks(kp, conf, self.cams, self.cfg.min_confidence,
                                     self.cfg.min_views)
        ok = torch.isfinite(X).all(-1)
        Xs = torch.where(ok[:, None], X, torch.zeros_like(X))
        theta, alpha, t = (p.detach().clone().requires_grad_(True)
                           for p in (pose.theta, pose.alpha, pose.t))
        limits = self.character.skeleton.limits
        w = ok.to(self.dtype) / ok.sum().clamp_min(1)
        iterations = self.cfg.init_3d_iterations if iterations is None else iterations
        opt = torch.optim.LBFGS([theta, alpha, t], lr=1.0, max_iter=max(iterations, 1),
                                tolerance_grad=1e-10, tolerance_change=1e-14,
                                history_size=20, line_search_fn="strong_wolfe")

        def closure() -> Tensor:
            opt.zero_grad(set_to_none=True)
            P = self.model.kinematics(theta[None], alpha[None], t[None]).landmarks[0]
            loss = (w * ((P - Xs) ** 2).sum(-1)).sum() * 1e4 + self.cfg.w_limits * limit_loss(
                theta[None], limits)[0]  # cm^2
            loss.backward()
            return loss

        if iterations:
            opt.step(closure)
        return FramePose(pose.frame, theta.detach(), alpha.detach(), t.detach(),
                         stats=dict(pose.stats))

    def _adam(self, angles: list[Tensor], translations: list[Tensor]) -> torch.optim.Adam:
        return torch.optim.Adam([{"params": angles, "lr": self.cfg.lr_angles_rad},
                                 {"params": translations, "lr": self.cfg.lr_translation_m}])

    def _decay(self, opt: torch.optim.Optimizer, iterations: int
               ) -> torch.optim.lr_scheduler.LRScheduler:
        gamma = self.cfg.lr_final_fraction ** (1.0 / max(iterations, 1))
        return torch.optim.lr_scheduler.ExponentialLR(opt, gamma)

    # ------------------------------------------------------------------------------------------
    def _silhouette_setup(self, obs: FrameObservation):
        if not self.cfg.silhouette or obs.dt is None:
            return None
        if obs.dt_scale is None or obs.dt_offset is None:
            raise ShapeError(f"frame {obs.frame}: distance images need dt_scale and dt_offset")
        dt = self._tensor(obs.dt)[None]  # (1, C, D, D)
        scale = self._tensor(obs.dt_scale)[None]
        offset = self._tensor(obs.dt_offset)[None]
        return dt, scale, offset

    @torch.no_grad()
    def _boundary(self, vertices: Tensor, sil) -> tuple[Tensor, Tensor]:
        """Boundary weights (1, C, N): the boundary set B times rho; and their count."""
        dt, scale, offset = sil
        uv = project_to_dt(vertices, self.cams, scale, offset)
        H, W = dt.shape[-2:]
        cov = coverage_mask(uv, self.character.faces, (W, H), method=self.cfg.raster,
                            front_only=self.front_only)
        B = boundary_vertices(uv, cov)
        n2d = projected_normals(vertices, vertex_normals(vertices, self.character.faces),
                                self.cams, scale)
        w = B.to(vertices.dtype) * directional_weights(dt, uv, n2d)
        return w, w.sum().clamp_min(1.0)

    def _boundary_subset(self, vertices: Tensor, sil) -> tuple[Tensor, Tensor, Tensor]:
        """:meth:`_boundary` restricted to the vertices on the boundary of some camera: weights
        (1, C, P), their count, and the vertex indices (P,) to evaluate the mesh at."""
        bw, count = self._boundary(vertices, sil)
        idx = torch.nonzero(bw.sum(dim=(0, 1)) > 0)[:, 0]
        return bw[..., idx], count, idx

    def _sil_term(self, vertices: Tensor, sil, weights: Tensor | None, count: Tensor | None
                  ) -> Tensor:
        assert weights is not None and count is not None  # set whenever sil is
        dt, scale, offset = sil
        uv = project_to_dt(vertices, self.cams, scale, offset)
        return silhouette_loss(dt, uv, weights > 0, weights)[0] / count

    def fit_pose(self, pose: FramePose, obs: FrameObservation, iterations: int,
                 hierarchical: bool = False) -> FramePose:
        """The pose stage: Adam on theta, alpha, t from ``pose`` (module doc for the energy)."""
        cfg = self.cfg
        kp, conf = self._tensor(obs.keypoints)[None], self._tensor(obs.confidence)[None]
        sigma = torch.where(conf >= cfg.min_confidence, conf, torch.zeros_like(conf))
        sil = self._silhouette_setup(obs)
        names = self.character.skeleton.landmark_names
        theta, alpha, t = (p.detach().clone().requires_grad_(True)
                           for p in (pose.theta, pose.alpha, pose.t))
        opt = self._adam([theta, alpha], [t])
        sched = self._decay(opt, iterations)
        limits = self.character.skeleton.limits
        A = None if pose.A is None else pose.A[None]
        T = None if pose.T is None else pose.T[None]
        bw = count = idx = None
        t0 = time.perf_counter()
        for it in range(iterations):
            opt.zero_grad(set_to_none=True)
            lam = (hierarchical_weights(names, it, iterations, dtype=self.dtype,
                                        device=self.device) if hierarchical else None)
            if sil is not None:
                if it % cfg.boundary_every == 0:
                    with torch.no_grad():
                        full = self.model.pose_world(theta[None], alpha[None], t[None], A, T)
                    bw, count, idx = self._boundary_subset(full.vertices, sil)
                out = self.model.pose_world(theta[None], alpha[None], t[None], A, T,
                                            vertex_index=idx)
                landmarks = out.landmarks
            else:  # the keypoints need the skeleton only
                landmarks = self.model.kinematics(theta[None], alpha[None]).landmarks + t
            norm = (sigma * (1.0 if lam is None else lam)).sum().clamp_min(1e-9)
            loss = cfg.w_keypoints * keypoint_loss(landmarks, self.cams, kp, conf, lam,
                                                   cfg.min_confidence)[0] / norm
            loss = loss + cfg.w_limits * limit_loss(theta[None], limits)[0]
            if sil is not None:
                loss = loss + cfg.w_silhouette * self._sil_term(out.vertices, sil, bw, count)
            loss.backward()
            opt.step()
            sched.step()
        result = FramePose(pose.frame, theta.detach(), alpha.detach(), t.detach(), pose.A,
                           pose.T, stats=dict(pose.stats))
        result.stats["pose_seconds"] = time.perf_counter() - t0
        result.stats["pose_iterations"] = iterations
        return result

    def fit_deformation(self, pose: FramePose, obs: FrameObservation) -> FramePose:
        """The deformation stage: Adam on A, T with the pose held (module doc)."""
        cfg, c = self.cfg, self.character
        sil = self._silhouette_setup(obs)
        if sil is None:
            raise ConfigError("the deformation stage needs distance images (silhouettes)")
        kp, conf = self._tensor(obs.keypoints)[None], self._tensor(obs.confidence)[None]
        sigma = torch.where(conf >= cfg.min_confidence, conf, torch.zeros_like(conf))
        K = c.n_nodes
        A0 = pose.A if pose.A is not None else torch.zeros(K, 3, dtype=self.dtype,
                                                           device=self.device)
        T0 = pose.T if pose.T is not None else torch.zeros_like(A0)
        A, T = (p.detach().clone().requires_grad_(True) for p in (A0, T0))
        opt = torch.optim.Adam([A, T], lr=cfg.lr_deform)
        sched = self._decay(opt, cfg.deform_iterations)
        th, al, tr = pose.theta[None], pose.alpha[None], pose.t[None]
        with torch.no_grad():
            kin = self.model.kinematics(th, al)  # root at the origin, as in pose_world
            skin = self.model.kinematics.skinning_transforms(kin.joint_transforms)
        u_sum = c.edge_weights.sum().clamp_min(1e-12)
        norm = sigma.sum().clamp_min(1e-9)
        t0 = time.perf_counter()
        bw = count = idx = None
        for it in range(cfg.deform_iterations):
            opt.zero_grad(set_to_none=True)
            if it % cfg.boundary_every == 0:
                with torch.no_grad():
                    full = self.model.deformation(skin, A[None], T[None]).vertices + tr[:, None]
                bw, count, idx = self._boundary_subset(full, sil)
            d = self.model.deformation(skin, A[None], T[None], vertex_index=idx)
            V = d.vertices + tr[:, None]  # world: the world path's R = I
            loss = cfg.w_silhouette * self._sil_term(V, sil, bw, count)
            loss = loss + cfg.w_kpg * keypoint_graph_loss(d.landmarks + tr[:, None], self.cams,
                                                          kp, conf, cfg.min_confidence)[0] / norm
            loss = loss + cfg.w_arap * arap_loss(A[None], T[None], c.nodes, c.edges,
                                                 c.edge_weights)[0] / u_sum
            if cfg.w_anchor:
                loss = loss + cfg.w_anchor * (T * T).sum(-1).mean()
            loss.backward()
            opt.step()
            sched.step()
        result = FramePose(pose.frame, pose.theta, pose.alpha, pose.t, A.detach(), T.detach(),
                           stats=dict(pose.stats))
        result.stats["deform_seconds"] = time.perf_counter() - t0
        return result

    # ------------------------------------------------------------------------------------------
    @torch.no_grad()
    def residuals(self, pose: FramePose, obs: FrameObservation) -> dict[str, float]:
        """RMS keypoint reprojection error (px, confident detections) and RMS DT value at the
        boundary vertices (DT px) of ``pose``."""
        cfg = self.cfg
        A = None if pose.A is None else pose.A[None]
        T = None if pose.T is None else pose.T[None]
        out = self.model.pose_world(pose.theta[None], pose.alpha[None], pose.t[None], A, T)
        kp, conf = self._tensor(obs.keypoints)[None], self._tensor(obs.confidence)[None]
        ones = torch.where(conf >= cfg.min_confidence, torch.ones_like(conf), conf * 0)
        n = ones.sum().clamp_min(1)
        stats = {"keypoint_rms_px": float(torch.sqrt(
            keypoint_loss(out.landmarks, self.cams, kp, ones, None, cfg.min_confidence)[0] / n))}
        sil = self._silhouette_setup(obs)
        if sil is not None:
            bw, count = self._boundary(out.vertices, sil)
            b = (bw > 0).to(bw.dtype)
            stats["silhouette_rms_dt_px"] = float(torch.sqrt(
                self._sil_term(out.vertices, sil, b, b.sum().clamp_min(1))))
        return stats

    def track_frame(self, obs: FrameObservation, previous: FramePose | None = None,
                    before: FramePose | None = None) -> FramePose:
        """One frame: from the closed form when ``previous`` is None, else warm-started from it
        (extrapolated with ``before``, the frame before it)."""
        t0 = time.perf_counter()
        if previous is None:
            pose = self.fit_landmarks_3d(self.initial_pose(obs), obs)
            pose = self.fit_pose(pose, obs, self.cfg.first_iterations, hierarchical=True)
        else:
            pose = FramePose(obs.frame, previous.theta, previous.alpha, previous.t, previous.A,
                             previous.T, stats={"initialised": False})
            if self.cfg.extrapolate and before is not None:
                pose.theta = 2 * previous.theta - before.theta
                pose.alpha = 2 * previous.alpha - before.alpha
                pose.t = 2 * previous.t - before.t
            if self.cfg.refit_3d_iterations:
                pose = self.fit_landmarks_3d(pose, obs, self.cfg.refit_3d_iterations)
            pose = self.fit_pose(pose, obs, self.cfg.iterations)
        if self.cfg.deform:
            pose = self.fit_deformation(pose, obs)
        pose.stats.update(self.residuals(pose, obs))
        pose.stats["seconds"] = time.perf_counter() - t0
        return pose

    def track(self, observations: Iterable[FrameObservation],
              progress: Callable[[FramePose], None] | None = None,
              start: list[FramePose] | None = None) -> Iterator[FramePose]:
        """Track a sequence frame by frame, yielding each frame's pose. ``start``: the last two
        poses of an earlier run to continue from (resume)."""
        history = list(start or [])[-2:]
        for obs in observations:
            prev = history[-1] if history else None
            before = history[-2] if len(history) > 1 else None
            pose = self.track_frame(obs, prev, before)
            history = (history + [pose])[-2:]
            if progress is not None:
                progress(pose)
            yield pose
