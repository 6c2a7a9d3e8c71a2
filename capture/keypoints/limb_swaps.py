"""Left/right swaps of the limb groups (step 2 of :mod:`capture.keypoints.filtering`): per
camera and frame, the swap of a set of limb groups (:data:`SWAP_HYPOTHESES`) is kept when the
swapped labels agree clearly better with the point the other views triangulate
(:func:`fix_swaps_multiview`), or, where the views split evenly, with the subject's landmarks
predicted from the previous frames (:func:`temporal_swaps`). Dimensions: F frames, C cameras,
M landmarks, H hypotheses."""

from __future__ import annotations

import numpy as np

from capture.keypoints.filter_config import FilterConfig, FilterReport
from capture.keypoints.robust_triangulation import project_all, triangulate_robust
from rig.formats.keypoints import LIMB_GROUPS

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


def permute_landmarks(arr: np.ndarray, mask: np.ndarray, pairs) -> None:
    """Swap landmarks ``pairs`` of ``arr`` (F, C, M, ...) in place where ``mask`` (F, C)."""
    for a, b in pairs:
        tmp = arr[:, :, a][mask].copy()
        arr[:, :, a][mask] = arr[:, :, b][mask]
        arr[:, :, b][mask] = tmp


def _frame_cost(uv_t, ok_t, X_t, cams, cap) -> float:
    """Mean capped pixel distance (C, M) of a frame's detections to its triangulation X_t."""
    r = np.linalg.norm(project_all(X_t[None], cams)[0] - uv_t, axis=-1)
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
                permute_landmarks(arr, mask, LIMB_GROUPS[g])


def fix_swaps_multiview(uv, conf, ok, terms, w0, source, X, w, X_loo, cams, cfg: FilterConfig,
                        report: FilterReport, names, scale: np.ndarray) -> None:
    """The swaps the other views agree with, in place on every array (F, C, M, ...) and on the
    triangulation X, w, X_loo: greedily, per frame flip the limb groups of the one camera the
    other views contradict most, re-triangulate, repeat (flipping all at once lets a swapped
    minority drag the others), at most ``swap_rounds`` times. Counted in ``report.swaps`` and
    ``swaps_per_camera``."""
    F, C = ok.shape[:2]
    s = cfg.consistency_scale_frac * scale
    active = np.arange(F)
    for _ in range(cfg.swap_rounds):
        if active.size == 0:
            break
        seen = w0[active] > 0
        loo_views = seen.sum(axis=1, keepdims=True) - seen  # (A, C, M)
        Xa = np.where((loo_views >= cfg.swap_min_views)[..., None], X_loo[active], np.nan)
        gains = _swap_gains(uv[active], project_all(Xa, cams), ok[active], cfg,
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
                    permute_landmarks(arr, mask, LIMB_GROUPS[g])
            for c in cam[sel]:
                report.swaps_per_camera[names[c]] = report.swaps_per_camera.get(names[c], 0) + 1
        active = active[changed]
        if active.size:
            X[active], w[active], X_loo[active] = triangulate_robust(
                terms[active], w0[active], uv[active], cams, s, cfg.irls_iterations)


def temporal_swaps(uv, conf, ok, terms, w0, source, X, w, X_loo, cams, cfg: FilterConfig,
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
            p_ref = project_all(ref[None], cams)  # (1, C, M, 2)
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
                tri = triangulate_robust(terms[t:t + 1], w0[t:t + 1], uv_t, cams, s,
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
