"""Cleaning 2D keypoints: confidence threshold, multi-view consistency (left/right swap fixing,
down-weighting contradicted detections, filling gaps by reprojection) and zero-phase temporal
filtering of each camera's tracks across gaps.

Order of the steps (docs/keypoints.md):

1. detections below ``threshold`` (0.4, paper Eq. 2) count as missing;
2. with a calibration, per frame: robust triangulation (the weighted DLT of
   :mod:`rig.geometry.triangulation`, iteratively reweighted by Cauchy weights of the pixel
   residuals); for each camera and limb group (arms, legs, face) the left/right swap is kept
   when the swapped labels agree with the point triangulated from the *other* views clearly
   better than the given ones (a ratio and a pixel margin); repeated until nothing changes;
3. each camera's constant offset (the median vector from the other views' points to its
   detections; a miscalibrated camera) is found greedily and reported, then a detection is
   missing when its distance r to the projection of the point triangulated from the other views,
   less that offset, exceeds ``residual_sigmas`` times the detector's noise (estimated per
   landmark from the same residuals); confidences are kept (``mismatch='residual'``). The older
   rule (``mismatch='cauchy'``) multiplies each confidence by ``1 / (1 + (r / s)^2)``, s =
   ``consistency_scale_frac`` of the image size, and drops what falls below the threshold;
4. missing detections whose landmark is triangulated from at least ``fill_min_views`` confident
   views are filled with its projection plus the camera's offset (``SOURCE_REPROJECTED``,
   confidence ``fill_confidence``);
5. per camera and landmark: gaps up to ``max_gap_frames`` are interpolated linearly
   (``SOURCE_INTERPOLATED``), then every run of consecutive samples is filtered with a zero-phase
   filter (Savitzky-Golay, or Butterworth forward-backward); longer gaps split runs.

Units: pixels of the images the detections came from; the calibration's cameras must describe
those images.
"""

from __future__ import annotations

import functools
import warnings
from dataclasses import asdict, dataclass, field
from typing import Literal

import numpy as np

from rig.camera import Camera
from rig.errors import ConfigError
from rig.formats.keypoints import (
    CONFIDENCE_THRESHOLD,
    LIMB_GROUPS,
    SOURCE_DETECTED,
    SOURCE_INTERPOLATED,
    SOURCE_MISSING,
    SOURCE_REPROJECTED,
    Keypoints,
)
from rig.geometry.projection import project
from rig.geometry.triangulation import dlt_terms, projection_matrices, solve_dlt, undistort_views
from rig.rig import Rig


@dataclass
class FilterConfig:
    """Settings of :func:`filter_keypoints`."""

    threshold: float = CONFIDENCE_THRESHOLD
    """Confidences below this count as missing (paper Eq. 2)."""
    temporal: Literal["savgol", "butterworth", "none"] = "savgol"
    """Zero-phase temporal filter of the 2D tracks."""
    savgol_window_frames: int = 11
    """Savitzky-Golay window (odd), frames. At 50 Hz, 11 frames (0.22 s) behaves like a 6 Hz
    Butterworth; 21 smeared fast wrists of the simulated dance (3.4 -> 6 px
    median) while 11 brought them to 1.7 px (docs/keypoints.md)."""
    savgol_order: int = 3
    """Savitzky-Golay polynomial order."""
    butterworth_cutoff_hz: float = 6.0
    """Butterworth cut-off frequency."""
    butterworth_order: int = 4
    """Butterworth order (forward-backward doubles the attenuation)."""
    frame_rate_hz: float | None = None
    """Frame rate of the trigger indices; needed by the Butterworth filter."""
    temporal_outlier_frac: float = 0.05
    """A sample further than this fraction of the person's size in that camera (median diagonal
    of the landmarks' bounding box) from the running median of its track is an outlier and
    becomes a gap before the filter (0: off)."""
    temporal_outlier_window_frames: int = 7
    """Window of that running median, frames (odd)."""
    max_gap_frames: int = 5
    """Gaps of a track up to this many frames are interpolated; longer ones split the track."""
    multiview: bool = True
    """Use the calibration (swap fixing, down-weighting, filling); needs a rig."""
    fix_swaps: bool = True
    """Try left/right swaps of the limb groups per camera and keep what the other views agree
    with."""
    downweight: bool = True
    """Judge each detection by its agreement with the other views (``mismatch``)."""
    mismatch: Literal["residual", "cauchy"] = "residual"
    """``residual``: a detection is missing when its distance to the other views' point, less
    its camera's constant offset, exceeds ``residual_sigmas`` times the detector's noise
    (estimated per landmark from the same residuals); confidences are kept. ``cauchy``: every
    confidence is multiplied by ``1 / (1 + (r / s)^2)`` and what falls below the threshold is
    missing (drops far more of a detector whose confidences sit near 0.65 than of one near 1)."""
    residual_sigmas: float = 5.0
    """Residual test: the bound in noise standard deviations (per coordinate). For Gaussian
    noise the residual's length exceeds 5 sigma with probability exp(-12.5) = 4e-6."""
    residual_floor_frac: float = 0.005
    """Residual test: the bound is at least this fraction of the image's larger side (5 px at
    1024 px), so that a near-noiseless detector does not reject sub-pixel disagreements."""
    camera_offset_rounds: int = 8
    """Rounds of (of the cameras with the largest median residual vectors, the one whose taking
    it as its constant offset lowers the median residual most does; triangulate again) at most. A miscalibrated camera shifts all its points
    alike; that is reported (``FilterReport.camera_offsets_px``), not taken for detection
    errors (0: off)."""
    camera_offset_min_px: float = 0.5
    """The offset rounds stop when no camera's median residual is this large."""
    fill_gaps: bool = True
    """Fill missing detections by reprojecting the triangulated landmark."""
    consistency_scale_frac: float = 0.03
    """Cauchy scale s of the multi-view residuals as a fraction of the image's larger side
    (31 px at 1024 px)."""
    swap_ratio: float = 0.5
    """A swap is kept when its mean residual is below this fraction of the unswapped one..."""
    swap_margin_frac: float = 0.01
    """...and lower by at least this fraction of the image's larger side (10 px at 1024 px)."""
    swap_min_views: int = 3
    """Other views a landmark needs before its left/right labels are judged (with two, one
    wrong view can outvote the right one)."""
    swap_temporal: bool = True
    """Also test each camera's left/right labels against the previous frames' triangulated
    landmarks, frame by frame (:func:`_temporal_swaps`): with views split two against two the
    other views have no majority, the subject's last pose has."""
    swap_rounds: int = 16
    """Rounds of (fix the most contradicted view's swap, triangulate again) at most."""
    irls_iterations: int = 6
    """Reweighting iterations of the robust triangulation."""
    fill_min_views: int = 3
    """Confident views a landmark needs to be filled into the others."""
    fill_confidence: float = 0.5
    """Confidence given to reprojected fills (above the threshold, below real detections)."""
    chunk_frames: int = 1024
    """Frames processed at once by the multi-view steps (memory)."""


@dataclass
class FilterReport:
    """What the filters did (counts of detections)."""

    below_threshold: int = 0
    swaps: dict[str, int] = field(default_factory=dict)
    """Swapped (frame, camera) groups per limb group."""
    swaps_per_camera: dict[str, int] = field(default_factory=dict)
    swaps_temporal: int = 0
    """(frame, camera) views swapped by the test against the previous frames."""
    downweighted_to_missing: int = 0
    """Detections the other views contradicted (made missing)."""
    downweighted_per_camera: dict[str, int] = field(default_factory=dict)
    camera_offsets_px: dict[str, list[float]] = field(default_factory=dict)
    """Per camera the constant (du, dv) by which its detections sit off the other views' points
    (the first chunk's estimate): a calibration error, which the refinement from the subject
    fixes; the residual test and the fills allow for it."""
    noise_px: list[float] = field(default_factory=list)
    """Per landmark the detector's estimated noise (standard deviation per coordinate) of the
    residual test (first chunk)."""
    temporal_outliers: int = 0
    reprojected: int = 0
    interpolated: int = 0
    smoothed_tracks: int = 0

    def to_dict(self) -> dict:
        return asdict(self)


# ---------------------------------------------------------------------------------- multi-view


def _image_scale(cam: Camera) -> float:
    return float(max(cam.image_size))


def _view_terms(uv: np.ndarray, ok: np.ndarray, cams: list[Camera]) -> np.ndarray:
    """Each view's unweighted DLT term (F, C, M, 4, 4) (:func:`rig.geometry.triangulation.
    dlt_terms`; zeros where not ok): weighted and summed over the cameras it triangulates, the
    sum less one view's term triangulates without that view."""
    uv_u = undistort_views(np.where(ok[..., None], uv, 0.0), cams)
    return np.where(ok[..., None, None], dlt_terms(uv_u, projection_matrices(cams)), 0.0)


def _solve(terms: np.ndarray, w: np.ndarray, views: np.ndarray) -> np.ndarray:
    """Points (F, M, 3) of the weighted sum over the cameras of the terms (F, C, M, 4, 4)."""
    return solve_dlt(np.einsum("fcm,fcmij->fmij", w, terms), views)


def _project_all(X: np.ndarray, cams: list[Camera]) -> np.ndarray:
    """(F, M, 3) or (F, C, M, 3) (a point per camera) -> (F, C, M, 2) pixels."""
    out = np.full(X.shape[:1] + (len(cams),) + X.shape[-2:-1] + (2,), np.nan)
    for c, cam in enumerate(cams):
        Xc = X if X.ndim == 3 else X[:, c]
        ok = np.all(np.isfinite(Xc), axis=-1)
        if ok.any():
            out[:, c][ok] = project(Xc[ok], cam)
    return out


def _robust_weights(w0: np.ndarray, r: np.ndarray, scale: np.ndarray) -> np.ndarray:
    wr = 1.0 / (1.0 + (r / scale[None, :, None]) ** 2)
    return np.where(np.isfinite(r), w0 * wr, w0)


def _triangulate_robust(terms, w0, uv, cams, scale, iterations):
    """IRLS triangulation. Returns X (F, M, 3), final weights (F, C, M) and the leave-one-out
    points X_loo (F, C, M, 3) (each view's landmark triangulated from the other views)."""
    w = w0.copy()
    views = (w0 > 0).sum(axis=1)
    for it in range(iterations + 1):
        X = _solve(terms, w, views)
        if it == iterations:
            break
        r = np.linalg.norm(_project_all(X, cams) - uv, axis=-1)
        # graduated scale: start wide so that a swapped minority does not capture the start
        w = _robust_weights(w0, r, scale * max(1.0, 4.0 / 2 ** it))
    A = w[..., None, None] * terms  # (F, C, M, 4, 4)
    loo_views = views[:, None] - (w0 > 0)
    X_loo = solve_dlt(A.sum(axis=1)[:, None] - A, loo_views)
    return X, w, X_loo


#: Swap hypotheses: every non-empty set of limb groups (a whole-body mirror is all three).
SWAP_HYPOTHESES: tuple[tuple[str, ...], ...] = tuple(
    tuple(g for k, g in enumerate(LIMB_GROUPS) if bits >> k & 1)
    for bits in range(1, 2 ** len(LIMB_GROUPS)))


def _swap_gains(uv, p_loo, ok, cfg: FilterConfig, scale: np.ndarray) -> np.ndarray:
    """(F, C, H) total pixels gained by each swap hypothesis (:data:`SWAP_HYPOTHESES`): how much
    closer the swapped left/right labels lie to the other views' points than the given ones;
    -inf where the swap is not clearly better (ratio and margin on its mean residuals)."""
    cap = 4.0 * cfg.consistency_scale_frac * scale[None, :]
    margin = cfg.swap_margin_frac * scale[None, :]
    per_group = {}
    for g, pairs in LIMB_GROUPS.items():
        cost_id = np.zeros(ok.shape[:2])
        cost_sw = np.zeros(ok.shape[:2])
        n = np.zeros(ok.shape[:2])
        for a, b in pairs:
            both_p = np.all(np.isfinite(p_loo[:, :, a]), -1) & np.all(np.isfinite(p_loo[:, :, b]), -1)
            for x, y in ((a, b), (b, a)):
                use = ok[:, :, x] & both_p
                e_id = np.minimum(np.linalg.norm(uv[:, :, x] - p_loo[:, :, x], axis=-1), cap)
                e_sw = np.minimum(np.linalg.norm(uv[:, :, x] - p_loo[:, :, y], axis=-1), cap)
                cost_id += np.where(use, e_id, 0.0)
                cost_sw += np.where(use, e_sw, 0.0)
                n += use
        per_group[g] = (cost_id, cost_sw, n)
    out = np.full(ok.shape[:2] + (len(SWAP_HYPOTHESES),), -np.inf)
    for h, groups in enumerate(SWAP_HYPOTHESES):
        total_id = sum(per_group[g][0] for g in groups)
        total_sw = sum(per_group[g][1] for g in groups)
        total_n = sum(per_group[g][2] for g in groups)
        with np.errstate(invalid="ignore", divide="ignore"):
            m_id, m_sw = total_id / total_n, total_sw / total_n
            clear = (total_n > 0) & (m_sw < cfg.swap_ratio * m_id) & (m_id - m_sw > margin)
        out[..., h] = np.where(clear, total_id - total_sw, -np.inf)
    return out


def _permute(arr: np.ndarray, mask: np.ndarray, pairs) -> None:
    """Swap landmarks ``pairs`` of ``arr`` (F, C, M, ...) in place where ``mask`` (F, C)."""
    for a, b in pairs:
        tmp = arr[:, :, a][mask].copy()
        arr[:, :, a][mask] = arr[:, :, b][mask]
        arr[:, :, b][mask] = tmp


def _frame_cost(uv_t, ok_t, X_t, cams, cap) -> float:
    """Mean capped pixel distance (C, M) of a frame's detections to its triangulation X_t."""
    r = np.linalg.norm(_project_all(X_t[None], cams)[0] - uv_t, axis=-1)
    use = ok_t & np.isfinite(r)
    return float(np.minimum(r, cap[:, None])[use].mean()) if use.any() else 0.0


def _swap_views(arrays, t: int, views, hyp: np.ndarray) -> None:
    """Swap (or swap back) the hypothesis ``hyp[c]`` of every camera c in ``views`` at frame
    ``t`` of every array (F, C, M, ...), in place."""
    for c in views:
        mask = np.zeros(arrays[0].shape[:2], dtype=bool)
        mask[t, c] = True
        for g in SWAP_HYPOTHESES[hyp[c]]:
            for arr in arrays:
                _permute(arr, mask, LIMB_GROUPS[g])


def _temporal_swaps(uv, conf, ok, terms, w0, source, X, w, X_loo, cams, cfg: FilterConfig,
                    report: FilterReport, names, scale, offset: np.ndarray) -> None:
    """Left/right labels against the previous frames, in place (after the multi-view pass and
    the cameras' constant offsets (C, 2), which are taken out of the detections here as in the
    triangulation ``terms``).

    Where the views split evenly (two cameras label the arms one way, two the other) both
    labellings triangulate to a consistent body and the other views give no majority; the
    previous frames do. Frame by frame in order, each camera's detections are compared with the
    projection of the subject's landmarks predicted from the two frames before (constant
    velocity, each landmark from its most recent frames at most ``max_gap_frames`` back, after
    their own fixes; the previous frame alone where there is one), and a swap hypothesis is a
    candidate under the same rule as the multi-view test (``swap_ratio``,
    ``swap_margin_frac``): the left and right sides of a limb lie tens of pixels apart, a
    frame's motion moves them a few. The prediction matters where limbs cross (legs passing
    each other move tens of pixels a frame relative to one another, and the previous frame's
    places alone then look swapped). A candidate is kept only if the frame's views still agree
    at least as well (mean capped residual to the triangulation not higher, up to rounding:
    1e-6 of the image): flipping one view of a set that agrees breaks its agreement, fixing one
    side of an even split makes it whole, and relabelling a whole frame the previous frames
    contradict (the multi-view pass can mirror all views of an even split) leaves it as it
    was. All the contradicted views are
    tried together first (an even split needs both of its wrong views fixed at once), then one
    at a time. The frame is then the next
    frame's reference. Counted in ``report.swaps_temporal`` (and in ``swaps``,
    ``swaps_per_camera``).
    """
    F, C, M = ok.shape
    s = cfg.consistency_scale_frac * scale
    cap = 4.0 * s
    tol = 1e-6 * float(np.min(scale))
    arrays = (uv, conf, ok, terms, w0, source)
    last = np.full((M, 3), np.nan)
    prev = np.full((M, 3), np.nan)
    age = np.full(M, np.inf)
    for t in range(F):
        if t > 0 and np.isfinite(last).any():
            ref = np.where((age <= cfg.max_gap_frames)[:, None], last, np.nan)
            vel = np.where((age == 0)[:, None], last - prev, 0.0)
            ref = ref + np.where(np.isfinite(vel), vel, 0.0)
            p_ref = _project_all(ref[None], cams)  # (1, C, M, 2)
            gains = _swap_gains(uv[t:t + 1] - offset[None, :, None], p_ref, ok[t:t + 1], cfg,
                                scale)[0]  # (C, H)
            best = np.argmax(gains, axis=1)
            done: set[int] = set()
            hits = [c for c in np.argsort(-gains[np.arange(C), best])
                    if np.isfinite(gains[c, best[c]])]
            # all the views the previous frames contradict at once (an even split, or a frame
            # the multi-view pass mirrored whole), else one at a time
            trials = [hits] + ([[c] for c in hits] if len(hits) > 1 else [])
            for trial in trials:
                if any(c in done for c in trial):
                    continue
                before = _frame_cost(uv[t] - offset[:, None], ok[t], X[t], cams, cap)
                _swap_views(arrays, t, trial, best)
                uv_t = uv[t:t + 1] - offset[None, :, None]
                tri = _triangulate_robust(terms[t:t + 1], w0[t:t + 1], uv_t, cams, s,
                                          cfg.irls_iterations)
                if _frame_cost(uv_t[0], ok[t], tri[0][0], cams, cap) <= before + tol:
                    X[t:t + 1], w[t:t + 1], X_loo[t:t + 1] = tri
                    done.update(trial)
                    for c in trial:
                        report.swaps_temporal += 1
                        for g in SWAP_HYPOTHESES[best[c]]:
                            report.swaps[g] = report.swaps.get(g, 0) + 1
                        report.swaps_per_camera[names[c]] = \
                            report.swaps_per_camera.get(names[c], 0) + 1
                else:
                    _swap_views(arrays, t, trial, best)  # undo
        fin = ((w0[t] > 0).sum(axis=0) >= 2) & np.all(np.isfinite(X[t]), axis=-1)
        prev = np.where((fin & (age == 0))[:, None], last, np.nan)
        last[fin] = X[t][fin]
        age = np.where(fin, 0.0, age + 1)


def _loo_residuals(uv, offset, X_loo, cams) -> np.ndarray:
    """(F, C, M, 2) detections less their camera's offset minus the other views' points."""
    return uv - offset[None, :, None] - _project_all(X_loo, cams)


def _camera_offsets(uv, ok, w0, cams, s, cfg: FilterConfig, terms, X, w, X_loo):
    """Each camera's constant pixel offset (C, 2), found greedily, and the robust triangulation
    (terms, X, w, X_loo) of the detections without it.

    An offset is only defined up to what a common motion of the points explains (with few
    cameras a miscalibrated camera's error also shows in the views opposite it), so per round
    the (at most 3) cameras with the largest median residual vectors each try taking it as their
    offset, and the one that lowers the median residual over all views most keeps it; the rounds
    stop when none lowers it.
    """
    C = len(cams)
    offset = np.zeros((C, 2))

    def cost(res):
        r = np.linalg.norm(res, axis=-1)
        use = ok & np.isfinite(r)
        return float(np.median(r[use])) if use.any() else 0.0

    res = _loo_residuals(uv, offset, X_loo, cams)
    best_cost = cost(res)
    for _ in range(cfg.camera_offset_rounds):
        med = np.zeros((C, 2))
        for c in range(C):
            use = ok[:, c] & np.all(np.isfinite(res[:, c]), axis=-1)
            if use.sum() >= 10:
                med[c] = np.median(res[:, c][use], axis=0)
        size = np.linalg.norm(med, axis=1)
        trial = None
        for c in np.argsort(-size)[:3]:
            if size[c] < cfg.camera_offset_min_px:
                break
            off = offset.copy()
            off[c] += med[c]
            uv_c = uv - off[None, :, None]
            t = _view_terms(uv_c, ok, cams)
            tri = _triangulate_robust(t, w0, uv_c, cams, s, cfg.irls_iterations)
            r = _loo_residuals(uv, off, tri[2], cams)
            e = cost(r)
            if e < best_cost and (trial is None or e < trial[0]):
                trial = (e, off, t, tri, r)
        if trial is None:
            break
        best_cost, offset, terms, (X, w, X_loo), res = trial
    return offset, terms, X, w, X_loo


def _multiview_chunk(uv, conf, cams, cfg: FilterConfig, report: FilterReport, names):
    """Steps 2-4 on a chunk of frames; modifies uv, conf and returns the source flags."""
    F, C, M = conf.shape
    scale = np.array([_image_scale(c) for c in cams])
    s = cfg.consistency_scale_frac * scale
    source = np.where(conf >= cfg.threshold, SOURCE_DETECTED, SOURCE_MISSING).astype(np.uint8)
    ok = conf >= cfg.threshold
    terms = _view_terms(uv, ok, cams)
    w0 = np.where(ok, conf, 0.0)
    X, w, X_loo = _triangulate_robust(terms, w0, uv, cams, s, cfg.irls_iterations)
    # greedy: per frame flip the limb groups of the one camera the other views contradict most,
    # re-triangulate, repeat (flipping all at once lets a swapped minority drag the others)
    active = np.arange(F) if cfg.fix_swaps else np.zeros(0, dtype=int)
    for _ in range(cfg.swap_rounds):
        if active.size == 0:
            break
        seen = w0[active] > 0
        loo_views = seen.sum(axis=1, keepdims=True) - seen  # (A, C, M)
        Xa = np.where((loo_views >= cfg.swap_min_views)[..., None], X_loo[active], np.nan)
        gains = _swap_gains(uv[active], _project_all(Xa, cams), ok[active], cfg,
                            scale)  # (A, C, H)
        flat = gains.reshape(active.size, -1)
        best = np.argmax(flat, axis=1)
        changed = np.isfinite(flat[np.arange(active.size), best])
        cam, hyp = np.divmod(best, len(SWAP_HYPOTHESES))
        for h, groups in enumerate(SWAP_HYPOTHESES):
            sel = changed & (hyp == h)
            if not sel.any():
                continue
            mask = np.zeros((F, C), dtype=bool)
            mask[active[sel], cam[sel]] = True
            for g in groups:
                report.swaps[g] = report.swaps.get(g, 0) + int(sel.sum())
                for arr in (uv, conf, ok, terms, w0, source):
                    _permute(arr, mask, LIMB_GROUPS[g])
            for c in cam[sel]:
                report.swaps_per_camera[names[c]] = report.swaps_per_camera.get(names[c], 0) + 1
        active = active[changed]
        if active.size:
            X[active], w[active], X_loo[active] = _triangulate_robust(
                terms[active], w0[active], uv[active], cams, s, cfg.irls_iterations)
    offset = np.zeros((C, 2))
    if cfg.downweight and cfg.mismatch == "residual" and cfg.camera_offset_rounds > 0:
        offset, terms, X, w, X_loo = _camera_offsets(uv, ok, w0, cams, s, cfg, terms, X, w,
                                                     X_loo)
        if not report.camera_offsets_px:
            report.camera_offsets_px = {n: [round(float(v), 2) for v in offset[c]]
                                        for c, n in enumerate(names)}
    if cfg.fix_swaps and cfg.swap_temporal and F > 1:
        # after the offsets: a camera 20 px off would otherwise make near sides look swapped
        _temporal_swaps(uv, conf, ok, terms, w0, source, X, w, X_loo, cams, cfg, report,
                        names, scale, offset)
    if cfg.downweight:
        p_loo = _project_all(X_loo, cams)
        r = np.linalg.norm(uv - offset[None, :, None] - p_loo, axis=-1)
        if cfg.mismatch == "residual":
            # |r| of 2D Gaussian noise (sigma per coordinate) is Rayleigh: median 1.1774 sigma
            judged = ok & np.isfinite(r)
            sigma = np.array([np.median(r[..., m][judged[..., m]]) / np.sqrt(2 * np.log(2))
                              if judged[..., m].sum() >= 10 else np.nan for m in range(M)])
            # landmarks with too few samples (a single frame, few cameras) take the pooled one
            pooled = (np.median(r[judged]) / np.sqrt(2 * np.log(2)) if judged.sum() >= 10
                      else np.nan)
            sigma = np.where(np.isfinite(sigma), sigma, pooled)
            if np.isfinite(sigma).any():
                sigma = np.where(np.isfinite(sigma), sigma, np.nanmedian(sigma))
                bound = np.maximum(cfg.residual_sigmas * sigma[None, None, :],
                                   cfg.residual_floor_frac * scale[None, :, None])
                dropped = judged & (r > bound)
                if not report.noise_px:
                    report.noise_px = [round(float(v), 3) for v in sigma]
            else:
                dropped = np.zeros_like(ok)
        else:
            factor = np.where(np.isfinite(r), 1.0 / (1.0 + (r / s[None, :, None]) ** 2), 1.0)
            new_conf = np.where(ok, conf * factor, conf)
            dropped = ok & (new_conf < cfg.threshold)
            conf[:] = new_conf
        report.downweighted_to_missing += int(dropped.sum())
        for c, n in enumerate(names):
            report.downweighted_per_camera[n] = (report.downweighted_per_camera.get(n, 0)
                                                 + int(dropped[:, c].sum()))
        ok = ok & ~dropped
        source[dropped] = SOURCE_MISSING
    if cfg.fill_gaps:
        views = ok.sum(axis=1)
        X = _solve(terms, np.where(ok, conf, 0.0), views)
        X[views < cfg.fill_min_views] = np.nan
        # a camera's constant offset is its calibration's: the detector would see it there too
        p = _project_all(X, cams) + offset[None, :, None]
        W = np.array([c.width for c in cams])[None, :, None]
        H = np.array([c.height for c in cams])[None, :, None]
        inside = (np.all(np.isfinite(p), axis=-1) & (p[..., 0] >= -0.5) & (p[..., 1] >= -0.5)
                  & (p[..., 0] <= W - 0.5) & (p[..., 1] <= H - 0.5))
        fill = ~ok & inside
        uv[fill] = p[fill]
        conf[fill] = cfg.fill_confidence
        source[fill] = SOURCE_REPROJECTED
        report.reprojected += int(fill.sum())
        ok = ok | fill
    uv[~ok] = np.nan
    conf[~ok] = 0.0
    return source


# ---------------------------------------------------------------------------------- temporal


def _runs(valid: np.ndarray) -> list[tuple[int, int]]:
    """[start, stop) of the runs of True in a 1D bool array."""
    v = np.concatenate([[False], valid, [False]]).astype(np.int8)
    edges = np.flatnonzero(np.diff(v))
    return list(zip(edges[::2], edges[1::2]))


def person_size_px(kp: Keypoints, threshold: float = CONFIDENCE_THRESHOLD) -> np.ndarray:
    """(C,) median over frames of the diagonal of the confident landmarks' bounding box."""
    ok = kp.confident(threshold)
    uv = np.where(ok[..., None], kp.uv, np.nan)
    with np.errstate(invalid="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        ext = np.nanmax(uv, axis=2) - np.nanmin(uv, axis=2)  # (F, C, 2)
        diag = np.linalg.norm(ext, axis=-1)
        diag[ok.sum(axis=2) < 2] = np.nan
        return np.nanmedian(diag, axis=0)


def _nan_median_last(x: np.ndarray) -> np.ndarray:
    """Median over the last axis ignoring NaN (NaN where all are NaN); vectorised."""
    srt = np.sort(x, axis=-1)  # NaN sort last
    n = np.isfinite(x).sum(axis=-1)
    lo = np.take_along_axis(srt, np.maximum((n - 1) // 2, 0)[..., None], axis=-1)[..., 0]
    hi = np.take_along_axis(srt, np.maximum(n // 2, 0)[..., None], axis=-1)[..., 0]
    return np.where(n > 0, 0.5 * (lo + hi), np.nan)


def _temporal_outliers(x: np.ndarray, valid: np.ndarray, window: int, limit_px: np.ndarray
                       ) -> np.ndarray:
    """(G, T) bool: valid samples of tracks x (G, T, 2) further than ``limit_px`` (T,) from
    the running median (NaN-aware, ``window`` samples centred) of their track."""
    h = window // 2
    G = x.shape[0]
    xs = np.where(valid[..., None], x, np.nan)
    pad = np.full((h,) + x.shape[1:], np.nan)
    win = np.lib.stride_tricks.sliding_window_view(np.concatenate([pad, xs, pad]), window,
                                                   axis=0)[:G]  # (G, T, 2, w)
    med = _nan_median_last(win)
    # a sample needs at least two neighbours to be judged
    support = np.isfinite(win[..., 0, :]).sum(axis=-1) >= 3
    with np.errstate(invalid="ignore"):
        dev = np.linalg.norm(x - med, axis=-1)
        return valid & support & (dev > limit_px[None])


def _interpolate_gaps(x: np.ndarray, conf: np.ndarray, valid: np.ndarray, max_gap: int
                      ) -> np.ndarray:
    """Fill interior gaps of at most ``max_gap`` samples of tracks x (G, T, 2) linearly, in
    place; filled samples get the lower confidence (G, T) of their ends. Returns the filled mask
    (G, T)."""
    G = x.shape[0]
    if max_gap <= 0 or G < 3:
        return np.zeros_like(valid)
    idx = np.arange(G)[:, None]
    prev = np.maximum.accumulate(np.where(valid, idx, -1), axis=0)
    nxt = np.minimum.accumulate(np.where(valid, idx, G)[::-1], axis=0)[::-1]
    fill = ~valid & (prev >= 0) & (nxt < G) & (nxt - prev - 1 <= max_gap)
    p, q = np.clip(prev, 0, G - 1), np.clip(nxt, 0, G - 1)
    t = np.where(fill, (idx - p) / np.maximum(q - p, 1), 0.0)
    cols = np.arange(x.shape[1])[None]
    xp, xq = x[p, cols], x[q, cols]
    x[fill] = (xp + t[..., None] * (xq - xp))[fill]
    conf[fill] = np.minimum(conf[p, cols], conf[q, cols])[fill]
    return fill


@functools.lru_cache(maxsize=64)
def savgol_matrix(window: int, order: int) -> np.ndarray:
    """(window, window) Savitzky-Golay smoothing matrix: row i gives the value at sample i of the
    least-squares polynomial of degree ``order`` through the window's samples."""
    t = np.arange(window, dtype=np.float64) - window // 2
    V = np.vander(t, order + 1, increasing=True)  # (w, p+1)
    return V @ np.linalg.pinv(V)


def savgol(x: np.ndarray, window: int, order: int) -> np.ndarray:
    """Savitzky-Golay filter of x (L, ...) along axis 0 (zero phase); the first and last half
    windows take the polynomial fitted to the first and last window (scipy's ``mode='interp'``).
    Needs L >= window."""
    L, h = len(x), window // 2
    S = savgol_matrix(window, order)
    flat = x.reshape(L, -1)
    y = np.empty_like(flat)
    win = np.lib.stride_tricks.sliding_window_view(flat, window, axis=0)  # (L-w+1, D, w)
    y[h:L - h] = win @ S[h]
    y[:h] = (S @ flat[:window])[:h]
    y[L - h:] = (S @ flat[L - window:])[window - h:]
    return y.reshape(x.shape)


def _smooth_run(x: np.ndarray, cfg: FilterConfig, sos) -> np.ndarray | None:
    """Zero-phase filter of runs x (L, ...) along axis 0; None when too short to filter."""
    L = len(x)
    if cfg.temporal == "savgol":
        w = min(cfg.savgol_window_frames, L if L % 2 else L - 1)
        if w <= cfg.savgol_order:
            return None
        return savgol(x, w, cfg.savgol_order)
    from scipy.signal import sosfiltfilt

    # sosfiltfilt needs padlen < L; very short runs are left as they are
    if L < 4 * cfg.butterworth_order:
        return None
    padlen = min(3 * (2 * len(sos) + 1), L - 1)
    return sosfiltfilt(sos, x, axis=0, padlen=padlen)


def temporal_filter(kp: Keypoints, cfg: FilterConfig, report: FilterReport | None = None
                    ) -> Keypoints:
    """Step 5 on every camera and landmark track of ``kp`` (frames on the trigger-index grid;
    missing trigger indices are gaps)."""
    report = report if report is not None else FilterReport()
    out = kp.copy()
    if out.source is None:
        out.source = np.where(kp.confident(cfg.threshold), SOURCE_DETECTED,
                              SOURCE_MISSING).astype(np.uint8)
    if cfg.temporal not in ("savgol", "butterworth", "none"):
        raise ConfigError(f"temporal filter must be savgol, butterworth or none, got "
                          f"{cfg.temporal!r}")
    if cfg.temporal == "savgol" and (cfg.savgol_window_frames % 2 == 0
                                     or cfg.savgol_window_frames <= cfg.savgol_order):
        raise ConfigError("savgol_window_frames must be odd and larger than savgol_order")
    sos = None
    if cfg.temporal == "butterworth":
        from scipy.signal import butter

        if not cfg.frame_rate_hz:
            raise ConfigError("the Butterworth filter needs the frame rate (frame_rate_hz); "
                              "pass --fps or a calibration with a trigger rate")
        if not 0 < cfg.butterworth_cutoff_hz < cfg.frame_rate_hz / 2:
            raise ConfigError(f"butterworth_cutoff_hz must be in (0, {cfg.frame_rate_hz / 2}) "
                              f"(the Nyquist frequency)")
        sos = butter(cfg.butterworth_order, cfg.butterworth_cutoff_hz, fs=cfg.frame_rate_hz,
                     output="sos")
    if len(kp.frames) == 0:
        return out
    size = person_size_px(kp, cfg.threshold)
    grid = kp.frames - kp.frames[0]
    G = int(grid[-1]) + 1
    F, C, M = kp.confidence.shape
    T = C * M
    # every (camera, landmark) track on the trigger-index grid: (G, T, ...)
    x = np.full((G, T, 2), np.nan)
    conf = np.zeros((G, T))
    src = np.full((G, T), SOURCE_MISSING, dtype=np.uint8)
    ok = out.confident(cfg.threshold).reshape(F, T)
    x[grid] = np.where(ok[..., None], out.uv.reshape(F, T, 2), np.nan)
    conf[grid] = np.where(ok, out.confidence.reshape(F, T), 0.0)
    src[grid] = np.where(ok, out.source.reshape(F, T), SOURCE_MISSING)
    valid = np.zeros((G, T), dtype=bool)
    valid[grid] = ok
    if cfg.temporal_outlier_frac > 0:
        limit = np.repeat(cfg.temporal_outlier_frac * size, M)  # NaN size: never an outlier
        bad = _temporal_outliers(x, valid, cfg.temporal_outlier_window_frames, limit)
        report.temporal_outliers += int(bad.sum())
        valid &= ~bad
        x[bad], conf[bad], src[bad] = np.nan, 0.0, SOURCE_MISSING
    filled = _interpolate_gaps(x, conf, valid, cfg.max_gap_frames)
    src[filled] = SOURCE_INTERPOLATED
    report.interpolated += int(filled[grid].sum())
    valid |= filled
    if cfg.temporal != "none":
        # runs with the same extent (usually whole tracks) are filtered together
        by_extent: dict[tuple[int, int], list[int]] = {}
        for t in range(T):
            for a, b in _runs(valid[:, t]):
                by_extent.setdefault((int(a), int(b)), []).append(t)
        for (a, b), ts in by_extent.items():
            y = _smooth_run(x[a:b, ts], cfg, sos)
            if y is not None:
                x[a:b, ts] = y
                report.smoothed_tracks += len(ts)
    keep = valid[grid]
    out.uv = np.where(keep[..., None], x[grid], np.nan).reshape(F, C, M, 2)
    out.confidence = np.where(keep, conf[grid], 0.0).reshape(F, C, M)
    out.source = np.where(keep, src[grid], SOURCE_MISSING).reshape(F, C, M).astype(np.uint8)
    return out


# ---------------------------------------------------------------------------------- pipeline


def match_rig(kp: Keypoints, rig: Rig) -> list[Camera]:
    """The rig's cameras in the keypoints' camera order (each keypoint camera must be in it)."""
    missing = [c for c in kp.cameras if c not in rig.names]
    if missing:
        raise ConfigError(f"camera(s) {', '.join(missing)} of the keypoints are not in the "
                          f"calibration (cameras: {', '.join(rig.names)})")
    return [rig[c] for c in kp.cameras]


def filter_keypoints(kp: Keypoints, rig: Rig | None = None,
                     config: FilterConfig | None = None) -> tuple[Keypoints, FilterReport]:
    """The whole cleaning pipeline (module docstring); multi-view steps need ``rig``.

    Returns:
        filtered keypoints (with ``source`` flags; ``info['filter']`` holds the settings and the
        report) and the :class:`FilterReport`.
    """
    cfg = config or FilterConfig()
    report = FilterReport()
    out = kp.copy()
    below = (out.confidence < cfg.threshold) & np.all(np.isfinite(out.uv), axis=-1) \
        & (out.confidence > 0)
    report.below_threshold = int(below.sum())
    ok = out.confident(cfg.threshold)
    out.uv[~ok] = np.nan
    out.confidence[~ok] = 0.0
    source = np.where(ok, SOURCE_DETECTED, SOURCE_MISSING).astype(np.uint8)
    if cfg.multiview and rig is not None and len(kp.cameras) >= 2:
        cams = match_rig(kp, rig)
        for a in range(0, len(out.frames), cfg.chunk_frames):
            sl = slice(a, a + cfg.chunk_frames)
            uv, conf = out.uv[sl].copy(), out.confidence[sl].copy()
            source[sl] = _multiview_chunk(uv, conf, cams, cfg, report, kp.cameras)
            out.uv[sl], out.confidence[sl] = uv, conf
    out.source = source
    out = temporal_filter(out, cfg, report)
    out.info = dict(kp.info)
    out.info["filter"] = {"config": asdict(cfg), "report": report.to_dict(),
                          "multiview": bool(cfg.multiview and rig is not None)}
    return out, report
