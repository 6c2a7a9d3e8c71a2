"""What ``studio calibrate refine`` prints, records in the refined calibration and writes as
an HTML report (:mod:`calibrate.subject_refine` computes it)."""

from __future__ import annotations

import html
from pathlib import Path

import numpy as np

from calibrate.subject_refine import ReprojectionScore, SubjectRefineConfig, SubjectRefineResult
from rig.fileio import atomic_write_text, sha256_file
from rig.rig import Rig


def pose_error(estimated: Rig, truth: Rig) -> list[tuple[str, float, float]]:
    """Per camera of ``truth``: (name, rotation error deg, centre error mm) of ``estimated``'s
    camera of that name, in the shared world frame (no alignment: the board calibration and
    the truth share it)."""
    out = []
    for g in truth.cameras:
        e = estimated[g.name]
        dR = e.R_cam_world @ g.R_cam_world.T
        ang = np.degrees(np.arccos(np.clip((np.trace(dR) - 1) / 2, -1, 1)))
        out.append((g.name, float(ang), float(1000 * np.linalg.norm(e.center_world
                                                                       - g.center_world))))
    return out


def record(result: SubjectRefineResult, calibration: Path, keypoints: Path,
           cfg: SubjectRefineConfig) -> None:
    """Write the refinement into the refined rig: ``extra["refined_from_subject"]`` per camera
    and at the top (``rig.extra["subject_refinement"]``)."""
    rig = result.rig
    held_out = None
    if result.held_out_before is not None:
        assert result.held_out_after is not None  # both or neither (SubjectRefineResult)
        held_out = {"before": _r(result.held_out_before.loo_median_px, 3),
                    "after": _r(result.held_out_after.loo_median_px, 3)}
    for cam, ch in zip(rig.cameras, result.changes):
        cam.extra["refined_from_subject"] = {
            "accepted": ch.accepted, "rotation_deg": _r(ch.rotation_deg, 5),
            "rotation_sigma_deg": _r(ch.rotation_sigma_deg, 5), "centre_mm": _r(ch.centre_mm, 3),
            "centre_sigma_mm": _r(ch.centre_sigma_mm, 3), "sigmas": _r(ch.mahalanobis, 2),
            "keypoints": ch.observations, "reason": ch.reason}
    rig.extra["subject_refinement"] = {
        "board_calibration": str(calibration),
        # a folder format (COLMAP, mrcal) has no one file to fingerprint
        "board_calibration_sha256": sha256_file(calibration) if calibration.is_file() else None,
        "keypoints": str(keypoints), "keypoints_sha256": sha256_file(keypoints),
        "accepted": result.accepted, "gauge": result.gauge, "sigma_px": _r(result.sigma_px, 4),
        "sigma_inflation": _r(result.sigma_inflation, 3),
        "prior": (None if cfg.prior_rotation_deg is None else
                  {"rotation_deg": cfg.prior_rotation_deg, "centre_mm": cfg.prior_centre_mm}),
        "significance": cfg.significance,
        "fit_frames": int(len(result.fit_frames)), "held_out_frames": int(len(result.held_out_frames)),
        "held_out_loo_median_px": held_out}


def _r(v: float, n: int) -> float | None:
    return None if not np.isfinite(v) else round(float(v), n)


def _score_line(label: str, b: ReprojectionScore, a: ReprojectionScore) -> str:
    return (f"{label}: reprojection RMS {b.rms_px:.2f} -> {a.rms_px:.2f} px, median "
            f"{b.median_px:.2f} -> {a.median_px:.2f} px, leave-one-camera-out median "
            f"{b.loo_median_px:.2f} -> {a.loo_median_px:.2f} px ({a.observations} keypoints)")


def print_summary(result: SubjectRefineResult, elapsed_s: float, board: Rig,
                  truth: Rig | None = None) -> list[str]:
    """The lines ``studio calibrate refine`` prints."""
    lines = [f"refined from {result.n_observations} keypoints of {result.n_points} joint "
             f"positions in {len(result.fit_frames)} frames ({result.n_outliers} outliers) in "
             f"{elapsed_s:.1f} s; residual sigma {result.sigma_px:.2f} px (standard deviations "
             f"widened {result.sigma_inflation:.2f} x for frame-to-frame correlation); world "
             f"frame and scale "
             f"held by {result.gauge}"]
    for ch in result.changes:
        lines.append(f"  {ch.name}: rotation {ch.rotation_deg:.3f} +- {ch.rotation_sigma_deg:.3f}"
                     f" deg, centre {ch.centre_mm:.1f} +- {ch.centre_sigma_mm:.1f} mm, "
                     f"{ch.observations} keypoints: "
                     + ("ACCEPTED, " if ch.accepted else "refused, ") + ch.reason)
    lines.append(_score_line("fitted frames", result.fit_before, result.fit_after))
    if result.held_out_before is not None:
        assert result.held_out_after is not None  # both or neither (SubjectRefineResult)
        lines.append(_score_line(f"held-out frames ({len(result.held_out_frames)})",
                                 result.held_out_before, result.held_out_after))
    lines += [f"note: {n}" for n in result.notes]
    if truth is not None:
        from calibrate.evaluate import compare_to_truth

        b, a = pose_error(board, truth), pose_error(result.rig, truth)
        tb, ta = compare_to_truth(board, truth), compare_to_truth(result.rig, truth)
        lines.append(f"against the truth: triangulation RMS {tb.triangulation_rms_mm:.3f} -> "
                     f"{ta.triangulation_rms_mm:.3f} mm")
        for (n, rb, cb), (_, ra, ca) in zip(b, a):
            lines.append(f"  {n}: rotation error {rb:.3f} -> {ra:.3f} deg, centre error "
                         f"{cb:.1f} -> {ca:.1f} mm")
    return lines


def write_report(path: Path, result: SubjectRefineResult, cfg: SubjectRefineConfig,
                 calibration: Path, keypoints: Path, truth: Rig | None, board: Rig,
                 elapsed_s: float = 0.0) -> None:
    """One self-contained HTML page: the summary, the per-camera table, the scores."""
    e = html.escape
    rows = []
    for ch in result.changes:
        hb = result.held_out_before.per_camera.get(ch.name, {}) if result.held_out_before else {}
        ha = result.held_out_after.per_camera.get(ch.name, {}) if result.held_out_after else {}
        rows.append(
            f"<tr class='{'ok' if ch.accepted else 'kept'}'><td>{e(ch.name)}</td>"
            f"<td>{ch.rotation_deg:.3f} &plusmn; {ch.rotation_sigma_deg:.3f}</td>"
            f"<td>{ch.centre_mm:.1f} &plusmn; {ch.centre_sigma_mm:.1f}</td>"
            f"<td>{ch.mahalanobis:.1f}</td><td>{ch.observations} / {ch.frames}</td>"
            f"<td>{hb.get('loo_median_px', float('nan')):.2f} &rarr; "
            f"{ha.get('loo_median_px', float('nan')):.2f}</td>"
            f"<td>{'accepted' if ch.accepted else 'refused'}: {e(ch.reason)}</td></tr>")
    summary = print_summary(result, elapsed_s, board, truth)
    prior = ("none" if cfg.prior_rotation_deg is None else
             f"{cfg.prior_rotation_deg} deg, {cfg.prior_centre_mm} mm (1 sigma a camera)")
    page = f"""<!doctype html><html><head><meta charset="utf-8">
<title>Extrinsics refined from the subject</title>
<style>body{{font-family:sans-serif;margin:2em;max-width:70em}}
table{{border-collapse:collapse}}td,th{{border:1px solid #ccc;padding:3px 8px;text-align:right}}
td:first-child,td:last-child{{text-align:left}}tr.ok{{background:#e8f5e9}}
tr.kept{{background:#f5f5f5}}pre{{background:#f8f8f8;padding:1em;white-space:pre-wrap}}</style>
</head><body><h1>Extrinsics refined from the subject</h1>
<p>Board calibration <code>{e(str(calibration))}</code>, keypoints <code>{e(str(keypoints))}</code>.
Lenses held. World frame and scale held by {e(result.gauge)}. Prior on each camera's change:
{e(prior)}. A change is accepted above the chi-square {cfg.significance} quantile of 6 degrees
of freedom of its covariance (the Jacobian's, widened {result.sigma_inflation:.2f} times for
the keypoints' frame-to-frame correlation), with enough keypoints, and when the held-out frames
agree.</p>
<table><tr><th>camera</th><th>rotation deg</th><th>centre mm</th><th>sigmas</th>
<th>keypoints / frames</th><th>held-out leave-one-out median px</th><th>verdict</th></tr>
{''.join(rows)}</table>
<pre>{e(chr(10).join(summary))}</pre></body></html>
"""
    atomic_write_text(path, page)
