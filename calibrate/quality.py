"""How good is a calibration: residual statistics, coverage, a held-out triangulation check of
the extrinsics, and mrcal's projection uncertainty of the intrinsics.

RMS conventions (both are reported, named): ``rms_px`` is per coordinate (mrcal's convention,
sqrt(mean(dx^2 and dy^2))); ``rms_point_px`` is per point (OpenCV's ``calibrateCamera`` value,
sqrt(mean(dx^2 + dy^2)) = sqrt(2) x per coordinate).
"""

from __future__ import annotations

import os
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

from calibrate.bundle import BundleAdjuster, BundleConfig, BundleState
from calibrate.pipeline import LENS_MODELS, CalibrationResult
from rig.camera import Camera
from rig.errors import StudioError
from rig.geometry.alignment import align_points
from rig.geometry.rotations import rodrigues_to_matrix
from rig.geometry.triangulation import triangulate

if TYPE_CHECKING:
    from calibrate.stages import StageSummary  # calibrate.stages imports this module


@dataclass
class CameraQuality:
    name: str
    views: int
    corners: int
    outliers: int
    rms_px: float
    """Per-coordinate RMS of inlier residuals (mrcal convention)."""
    rms_point_px: float
    """Per-point RMS (OpenCV convention)."""
    p99_px: float
    """99th percentile of inlier residual norms."""
    coverage: float
    """Fraction of the image (8 x 8 cells) that holds at least one inlier corner."""
    coverage_grid: np.ndarray
    """(8, 8) corner counts per cell."""
    uncertainty_px: float = float("nan")
    """mrcal projection uncertainty (1 sigma) at the image centre, px, at infinity."""
    uncertainty_corner_px: float = float("nan")
    """... at the worst image corner."""


@dataclass
class HeldOutCheck:
    """Extrinsics check: calibrate on half of the frames, triangulate the other half's corners
    from two or more cameras, fit the known board rigidly, report the 3D residuals."""

    rms_mm: float
    median_mm: float
    p95_mm: float
    n_points: int
    scale_ppm: float
    """Board scale error of the triangulation (square size), parts per million."""


@dataclass
class QualityReport:
    cameras: list[CameraQuality]
    sigma_px: float
    n_observations: int
    n_corners: int
    n_outliers: int
    held_out: HeldOutCheck | None
    residuals: list[np.ndarray] = field(repr=False, default_factory=list)
    verdict: str = "unknown"
    reasons: list[str] = field(default_factory=list)
    stages: StageSummary | None = None
    """With lenses calibrated beforehand (``result.lenses``): the
    :class:`calibrate.stages.StageSummary` of the two stages, and which one limits."""


def camera_quality(result: CalibrationResult, grid: int = 8) -> list[CameraQuality]:
    out = []
    names = result.rig.names
    for c, name in enumerate(names):
        res, inl, views = [], [], 0
        counts = np.zeros((grid, grid), dtype=np.int64)
        w, h = result.rig[c].image_size
        for o, r, m in zip(result.observations, result.bundle.residuals, result.bundle.inlier):
            if o.camera != c:
                continue
            views += 1
            res.append(r)
            inl.append(m)
            gx = np.clip((o.uv[m, 0] / w * grid).astype(int), 0, grid - 1)
            gy = np.clip((o.uv[m, 1] / h * grid).astype(int), 0, grid - 1)
            np.add.at(counts, (gy, gx), 1)
        if not res:
            out.append(CameraQuality(name, 0, 0, 0, np.nan, np.nan, np.nan, 0.0, counts))
            continue
        r = np.concatenate(res)
        m = np.concatenate(inl)
        ri = r[m]
        rms = float(np.sqrt(np.mean(ri**2))) if len(ri) else np.nan
        norms = np.linalg.norm(ri, axis=1)
        out.append(CameraQuality(
            name=name, views=views, corners=int(len(r)), outliers=int(np.sum(~m)), rms_px=rms,
            rms_point_px=rms * np.sqrt(2.0), p99_px=float(np.percentile(norms, 99)) if len(norms) else np.nan,
            coverage=float(np.mean(counts > 0)), coverage_grid=counts))
    return out


def _state_cameras(state: BundleState, result: CalibrationResult) -> list[Camera]:
    """The cameras of a bundle state, in its reference camera's frame."""
    out = []
    for cam, intr, rt in zip(result.rig, state.intrinsics, state.rt_cam_ref, strict=True):
        K = np.array([[intr[0], 0.0, intr[2]], [0.0, intr[1], intr[3]], [0.0, 0.0, 1.0]])
        out.append(Camera(cam.name, cam.image_size, K, intr[4:],
                          rodrigues_to_matrix(rt[:3]), rt[3:]))
    return out


def _triangulate_frame(cams: list[Camera], obs_list, n_points: int, f: int
                       ) -> tuple[np.ndarray, np.ndarray]:
    """Board corner ids (P,) of frame ``f`` seen by two or more cameras, and their points
    (P, 3) triangulated (:func:`rig.geometry.triangulation.triangulate`)."""
    uv = np.full((len(cams), n_points, 2), np.nan)
    for o in obs_list:
        if o.frame == f:
            uv[o.camera, o.point_ids] = o.uv
    X = triangulate(uv, cams)
    ids = np.flatnonzero(np.all(np.isfinite(X), axis=1))
    return ids, X[ids]


def held_out_check(result: CalibrationResult) -> HeldOutCheck | None:
    """Two-fold check: solve on even frames, test on odd ones, and vice versa."""
    assert result.board is not None  # a board calibration
    obj = result.board.corner_points()
    obs = result.observations
    errs, scales = [], []
    n_dist = result.state_ref.intrinsics.shape[1] - 4
    for parity in (0, 1):
        train = [o for o in obs if o.frame % 2 == parity]
        test = [o for o in obs if o.frame % 2 != parity]
        if not train or not test:
            return None
        cams_train = {o.camera for o in train}
        if len(cams_train) < len(result.rig):
            continue
        lens = {k: getattr(result.bundle_config, k) for k in ("fixed_intrinsics_cameras",
                                                              "intrinsics_prior")
                if result.bundle_config is not None}  # lenses held or priors, as in the solve
        cfg = BundleConfig(n_dist=n_dist, outlier_rounds=2, max_iterations=30, **lens)
        try:
            sol = BundleAdjuster(obj, train, cfg).solve(result.state_ref).state
        except StudioError:
            continue
        cams = _state_cameras(sol, result)
        for f in sorted({o.frame for o in test}):
            ids, X = _triangulate_frame(cams, test, len(obj), f)
            if len(ids) < 6:
                continue
            R, t, _ = align_points(obj[ids], X)
            e = np.linalg.norm(obj[ids] @ R.T + t - X, axis=1)
            keep = e < max(10 * np.median(e), 1e-3)
            errs.append(e[keep])
            # scale: the best similarity between the kept board corners and their triangulation
            scales.append(align_points(obj[ids][keep], X[keep], scale=True)[2])
    if not errs:
        return None
    e = np.concatenate(errs) * 1000.0
    return HeldOutCheck(rms_mm=float(np.sqrt(np.mean(e**2))), median_mm=float(np.median(e)),
                        p95_mm=float(np.percentile(e, 95)), n_points=int(e.size),
                        scale_ppm=float((np.median(scales) - 1.0) * 1e6))


class _SolvedCamera:
    """One camera of a solved mrcal problem, as ``mrcal.projection_uncertainty`` reads a
    camera model: its calibration-time index and the optimisation inputs, held as they are. A
    ``mrcal.cameramodel`` would serialise the inputs to text and each uncertainty call parse
    them back: 92 of the 137 CPU s of the uncertainty on 14 cameras x 11,478 views
    (docs/calibration.md section 6), for the same numbers (tested)."""

    def __init__(self, inputs: dict, icam_intrinsics: int) -> None:
        self._inputs, self._icam = inputs, int(icam_intrinsics)

    def icam_intrinsics(self) -> int:
        return self._icam

    def optimization_inputs(self) -> dict:
        return self._inputs


def _solved_camera(inputs: dict, icam_intrinsics: int) -> _SolvedCamera:
    return _SolvedCamera(inputs, icam_intrinsics)


#: The solved problem in an uncertainty worker process (set once by its initializer).
_WORKER_INPUTS: dict = {}

#: Observed board views from which the per-camera uncertainty is worth worker processes: each
#: camera's call factorises the whole problem (about 3.5 CPU s a camera at 14 cameras x 11,478
#: views, docs/calibration.md section 6), against about a second to start a worker.
PARALLEL_MIN_VIEWS = 2000


def _set_worker_inputs(inputs: dict) -> None:
    _WORKER_INPUTS["inputs"] = inputs


def _camera_uncertainty(icam: int, image_size: tuple[int, int],
                        inputs: dict | None = None) -> tuple[float, float]:
    """mrcal's projection uncertainty (px, at infinity) of intrinsics index ``icam`` of the
    solved problem ``inputs`` (a worker's own when None): at the image centre and the worst of
    the four corners."""
    import mrcal

    inputs = _WORKER_INPUTS["inputs"] if inputs is None else inputs
    w, h = image_size
    q = np.array([[(w - 1) / 2, (h - 1) / 2], [0, 0], [w - 1, 0], [0, h - 1], [w - 1, h - 1]],
                 dtype=np.float64)
    v = mrcal.unproject(q, inputs["lensmodel"], inputs["intrinsics"][icam])
    cov = mrcal.projection_uncertainty(v, model=_solved_camera(inputs, icam), atinfinity=True,
                                       what="covariance")
    sig = np.sqrt(np.trace(cov, axis1=-2, axis2=-1) / 2.0)
    return float(sig[0]), float(np.max(sig[1:]))


def mrcal_uncertainty(result: CalibrationResult, quality: list[CameraQuality],
                      workers: int | None = None) -> None:
    """Fill ``uncertainty_px`` from mrcal's projection uncertainty (grid boards only).

    The solved state seeds an mrcal problem over the same inlier observations, which mrcal
    re-optimises (it barely moves) so that its covariance is evaluated at its own optimum.
    The cameras' uncertainties are independent calls: on problems of at least
    ``PARALLEL_MIN_VIEWS`` views they run in ``workers`` processes (None: one a core).
    """
    board = result.board
    if board is None or board.kind == "aprilgrid" or board.double_sided:
        return
    import mrcal

    n_dist = result.state_ref.intrinsics.shape[1] - 4
    lensmodel = {4: "LENSMODEL_OPENCV4", 5: "LENSMODEL_OPENCV5", 8: "LENSMODEL_OPENCV8",
                 12: "LENSMODEL_OPENCV12"}.get(n_dist)
    if lensmodel is None:
        return
    cols, rows = board.chessboard_pattern_size
    s = board.square_size_m
    st = result.state_ref
    ref = st.ref_camera
    C = st.intrinsics.shape[0]
    ext_index = {c: (i - 1 if i > 0 else -1) for i, c in enumerate([ref] + [c for c in range(C) if c != ref])}
    order = [ref] + [c for c in range(C) if c != ref]
    intr_index = {c: i for i, c in enumerate(order)}
    shift = np.eye(4)
    shift[:3, 3] = [s, s, 0.0]
    obs_b, idx = [], []
    frames_used = sorted({o.frame for o in result.observations})
    fmap = {f: i for i, f in enumerate(frames_used)}
    pairs = sorted(zip(result.observations, result.bundle.inlier),
                   key=lambda om: (om[0].frame, intr_index[om[0].camera]))
    for o, m in pairs:
        g = np.zeros((rows, cols, 3))
        g[..., 2] = -1.0
        row, col = np.divmod(o.point_ids, cols)
        g[row, col, :2] = o.uv
        assert o.weight is not None  # the solve weighted every observation
        g[row, col, 2] = np.where(m, o.weight, -1.0)
        obs_b.append(g)
        idx.append((fmap[o.frame], intr_index[o.camera], ext_index[o.camera]))
    rt_ref_frame = np.zeros((len(frames_used), 6))
    for f, i in fmap.items():
        T = np.eye(4)
        T[:3, :3] = rodrigues_to_matrix(st.rt_ref_board[f, :3])
        T[:3, 3] = st.rt_ref_board[f, 3:]
        T = T @ shift
        rt_ref_frame[i] = mrcal.rt_from_Rt(np.vstack([T[:3, :3], T[:3, 3]]))
    intrinsics = np.ascontiguousarray(st.intrinsics[order])  # mrcal.optimize updates it
    inputs = dict(
        intrinsics=intrinsics,
        rt_cam_ref=np.ascontiguousarray(st.rt_cam_ref[order[1:]]),
        rt_ref_frame=rt_ref_frame, points=None,
        observations_board=np.ascontiguousarray(np.stack(obs_b)),
        indices_frame_camintrinsics_camextrinsics=np.asarray(idx, dtype=np.int32),
        observations_point=None, indices_point_camintrinsics_camextrinsics=None,
        lensmodel=lensmodel,
        imagersizes=np.asarray([result.rig[c].image_size for c in order], dtype=np.int32),
        calobject_warp=None, do_optimize_calobject_warp=False,
        calibration_object_spacing=s, do_apply_outlier_rejection=False,
        do_apply_regularization=False, do_optimize_intrinsics_core=True,
        do_optimize_intrinsics_distortions=True, do_optimize_extrinsics=True,
        do_optimize_frames=True)
    try:
        mrcal.optimize(**inputs)
    except Exception as err:  # mrcal raises plain exceptions on degenerate problems
        raise StudioError(f"mrcal uncertainty: the solve failed ({err})") from None
    sizes = [(int(result.rig[c].image_size[0]), int(result.rig[c].image_size[1])) for c in range(C)]
    n = min(C, workers if workers is not None else (os.cpu_count() or 1))
    if n > 1 and len(obs_b) >= PARALLEL_MIN_VIEWS:
        import multiprocessing

        from rig.workers import process_pool

        with process_pool(n, multiprocessing.get_context(), _set_worker_inputs,
                          (inputs,)) as pool:
            sig = list(pool.map(_camera_uncertainty, [intr_index[c] for c in range(C)], sizes))
    else:
        sig = [_camera_uncertainty(intr_index[c], sizes[c], inputs) for c in range(C)]
    for c in range(C):
        quality[c].uncertainty_px, quality[c].uncertainty_corner_px = sig[c]


def assess(result: CalibrationResult, *, uncertainty: bool = True, held_out: bool = True,
           workers: int | None = None) -> QualityReport:
    """Compute every quality figure and a verdict with its reasons (``workers``: processes for
    the uncertainty of large problems, :func:`mrcal_uncertainty`)."""
    cams = camera_quality(result)
    lensed = result.lenses  # lenses from their own takes or a file: judged by calibrate.stages
    if uncertainty and len(lensed) < len(cams):
        try:
            mrcal_uncertainty(result, cams, workers)
        except StudioError as err:
            result.warnings.append(str(err))
    for q in cams:
        if q.name in lensed:  # the lens's uncertainty is its take's (none known for a file's)
            lq = lensed[q.name].quality
            q.uncertainty_px = lq.uncertainty_px if lq is not None else float("nan")
            q.uncertainty_corner_px = lq.uncertainty_corner_px if lq is not None else float("nan")
    ho = held_out_check(result) if held_out else None
    n_corners = sum(len(o.point_ids) for o in result.observations)
    n_out = sum(int(np.sum(~m)) for m in result.bundle.inlier)
    rep = QualityReport(cameras=cams, sigma_px=result.bundle.sigma_px,
                        n_observations=len(result.observations), n_corners=n_corners,
                        n_outliers=n_out, held_out=ho)
    reasons, bad, check = [], False, False
    for q in cams:
        if q.views < 8:
            check = True
            reasons.append(f"{q.name}: only {q.views} board views (>= 15 recommended)")
        if q.coverage < 0.35 and q.name not in lensed:
            check = True
            reasons.append(f"{q.name}: corners cover {q.coverage:.0%} of the image; move the "
                           f"board into the empty regions (see the coverage map)")
        if np.isfinite(q.rms_px) and q.rms_px > 1.0:
            bad = True
            reasons.append(f"{q.name}: reprojection RMS {q.rms_px:.2f} px per coordinate")
        elif np.isfinite(q.rms_px) and q.rms_px > 3 * result.bundle.sigma_px + 0.05:
            check = True
            reasons.append(f"{q.name}: RMS {q.rms_px:.3f} px is well above the rig's "
                           f"{result.bundle.sigma_px:.3f} px: a lens model too simple, or a bad "
                           f"detection")
        if np.isfinite(q.uncertainty_corner_px) and q.uncertainty_corner_px > 0.5 \
                and q.name not in lensed:
            check = True
            reasons.append(f"{q.name}: projection uncertainty {q.uncertainty_corner_px:.2f} px "
                           f"at the image corners (board views near the corners reduce it)")
    if n_corners and n_out / n_corners > 0.1:
        check = True
        reasons.append(f"{n_out / n_corners:.0%} of corners rejected as outliers")
    if ho is not None and ho.rms_mm > 2.0:
        bad = ho.rms_mm > 5.0 or bad
        check = True
        reasons.append(f"held-out triangulation RMS {ho.rms_mm:.2f} mm")
    if lensed:
        from calibrate.stages import stage_summary

        rep.stages = stage_summary(result, rep)
        reasons += rep.stages.reasons
        bad = bad or rep.stages.bad
        check = check or rep.stages.check
    rep.verdict = "bad" if bad else ("check" if check else "good")
    if not reasons:
        reasons.append("every camera is well covered, residuals match the corner noise and the "
                       "held-out triangulation agrees")
    rep.reasons = reasons
    rep.residuals = result.bundle.residuals
    return rep


__all__ = ["CameraQuality", "HeldOutCheck", "QualityReport", "assess", "camera_quality",
           "held_out_check", "mrcal_uncertainty", "LENS_MODELS"]
