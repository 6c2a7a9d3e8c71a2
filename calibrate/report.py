"""The calibration report: one self-contained HTML page with plots read at a glance."""

from __future__ import annotations

import base64
import html
import io
from pathlib import Path
from types import SimpleNamespace

import numpy as np

from calibrate.pipeline import CalibrationResult
from calibrate.quality import QualityReport
from rig.fileio import atomic_write_text


def _png(fig) -> str:
    buf = io.BytesIO()
    fig.savefig(buf, format="png", dpi=90, bbox_inches="tight")
    import matplotlib.pyplot as plt

    plt.close(fig)
    return "data:image/png;base64," + base64.b64encode(buf.getvalue()).decode("ascii")


def _layout_plot(result: CalibrationResult):
    import matplotlib.pyplot as plt

    rig = result.rig
    C = rig.centers_world()
    up_z = rig.world.up == "z"
    fig, axes = plt.subplots(1, 2, figsize=(11, 5))
    a, b = (0, 1), (0, 2) if up_z else (0, 1)
    views = [("top view", (0, 1)), ("side view", (0, 2) if up_z else (0, 1))]
    if not up_z:
        views = [("x-z plane", (0, 2)), ("x-y plane", (0, 1))]
    del a, b
    # board positions in world
    T_w_r = result.T_world_ref
    assert result.board is not None  # a board calibration
    centres = []
    for rt in result.state_ref.rt_ref_board:
        from rig.geometry.rotations import rodrigues_to_matrix

        Rb = rodrigues_to_matrix(rt[:3])
        p = Rb @ result.board.center_board + rt[3:]
        centres.append(T_w_r[:3, :3] @ p + T_w_r[:3, 3])
    centres_w = np.asarray(centres)
    for ax, (title, (i, j)) in zip(axes, views):
        ax.scatter(centres_w[:, i], centres_w[:, j], s=8, c="#999", label="board poses")
        for cam, c in zip(rig.cameras, C):
            d = cam.R_cam_world[2] * 0.4
            ax.plot([c[i], c[i] + d[i]], [c[j], c[j] + d[j]], "-", color="#d62728")
            ax.plot(c[i], c[j], "o", color="#1f77b4")
            ax.annotate(cam.name, (c[i], c[j]), fontsize=7, xytext=(3, 3), textcoords="offset points")
        ax.set_aspect("equal")
        ax.set_title(title)
        ax.set_xlabel("xyz"[i] + " (m)")
        ax.set_ylabel("xyz"[j] + " (m)")
        ax.grid(alpha=0.3)
    axes[0].legend(loc="best", fontsize=8)
    return fig


def _rms_plot(quality: QualityReport):
    import matplotlib.pyplot as plt

    names = [q.name for q in quality.cameras]
    rms = [q.rms_px for q in quality.cameras]
    p99 = [q.p99_px for q in quality.cameras]
    fig, ax = plt.subplots(figsize=(11, 3.2))
    x = np.arange(len(names))
    ax.bar(x - 0.2, rms, 0.4, label="RMS per coordinate (px)")
    ax.bar(x + 0.2, p99, 0.4, label="99th percentile |residual| (px)", alpha=0.7)
    ax.axhline(quality.sigma_px, color="k", ls="--", lw=1, label=f"rig corner noise {quality.sigma_px:.3f} px")
    ax.set_xticks(x, names, rotation=45, fontsize=8)
    ax.legend(fontsize=8)
    ax.set_ylabel("px")
    ax.grid(alpha=0.3, axis="y")
    return fig


def _residual_plot(result: CalibrationResult, quality: QualityReport):
    import matplotlib.pyplot as plt

    r_in = [r[m] for r, m in zip(result.bundle.residuals, result.bundle.inlier)]
    r_out = [r[~m] for r, m in zip(result.bundle.residuals, result.bundle.inlier)]
    ri = np.concatenate(r_in) if r_in else np.zeros((0, 2))
    ro = np.concatenate(r_out) if r_out else np.zeros((0, 2))
    fig, axes = plt.subplots(1, 2, figsize=(11, 4))
    lim = max(4 * quality.sigma_px, 0.2)
    axes[0].scatter(ri[:, 0], ri[:, 1], s=1, alpha=0.3, label="inliers")
    if len(ro):
        axes[0].scatter(ro[:, 0], ro[:, 1], s=3, c="r", label=f"outliers ({len(ro)})")
    axes[0].set_xlim(-lim * 2, lim * 2)
    axes[0].set_ylim(-lim * 2, lim * 2)
    axes[0].set_aspect("equal")
    axes[0].set_title("residuals (projected - observed), px")
    axes[0].legend(fontsize=8)
    axes[1].hist(ri.reshape(-1), bins=80, range=(-lim, lim), density=True, alpha=0.7, label="x and y")
    xs = np.linspace(-lim, lim, 200)
    s = quality.sigma_px
    axes[1].plot(xs, np.exp(-0.5 * (xs / s) ** 2) / (s * np.sqrt(2 * np.pi)), "k--",
                 label=f"normal, sigma {s:.3f} px")
    axes[1].set_title("residual distribution")
    axes[1].legend(fontsize=8)
    return fig


def _coverage_plot(quality: QualityReport | SimpleNamespace, title: str | None = None):
    import matplotlib.pyplot as plt

    n = len(quality.cameras)
    cols = min(7, n)
    rows = int(np.ceil(n / cols))
    fig, axes = plt.subplots(rows, cols, figsize=(1.6 * cols, 1.7 * rows), squeeze=False)
    vmax = max(1, max(int(q.coverage_grid.max()) for q in quality.cameras))
    for k, ax in enumerate(axes.flat):
        ax.set_xticks([])
        ax.set_yticks([])
        if k >= n:
            ax.axis("off")
            continue
        q = quality.cameras[k]
        ax.imshow(q.coverage_grid, cmap="viridis", vmin=0, vmax=vmax)
        ax.set_title(f"{q.name} {q.coverage:.0%}", fontsize=8)
    fig.suptitle(title or "corners per image cell (8 x 8); empty cells constrain the lens poorly",
                 fontsize=9)
    return fig


def _lens_section(result: CalibrationResult, quality: QualityReport) -> str:
    """Stage 1 of a two-stage calibration: each lens, from its own take or a file."""

    from calibrate.stages import lens_mode_of

    rows, takes = [], []
    for cam in result.rig.cameras:
        lens = result.lenses.get(cam.name)
        if lens is None:
            rows.append(f"<tr><td>{html.escape(cam.name)}</td><td>extrinsic take</td>"
                        + "<td></td>" * 12 + "</tr>")
            continue
        q, sd = lens.quality, lens.stddev()
        cells = ["", "", "", "", "", ""] if q is None else [
            str(q.views), str(q.corners), f"{q.outliers}", f"{q.rms_px:.3f}", f"{q.coverage:.0%}",
            "" if q.uncertainty_px != q.uncertainty_px
            else f"{q.uncertainty_px:.3f} / {q.uncertainty_corner_px:.3f}"]
        if q is not None:
            takes.append(q)
        rows.append(
            f"<tr><td>{html.escape(cam.name)}</td><td>{'take' if lens.kind == 'take' else 'file'}"
            f"</td><td style='text-align:left'>{html.escape(lens.source)}</td>"
            + "".join(f"<td>{c}</td>" for c in cells)
            + f"<td>{cam.fx:.2f}{'' if sd is None else f' &plusmn; {sd[0]:.2f}'}</td>"
            f"<td>{cam.fy:.2f}</td><td>{cam.cx:.2f}</td><td>{cam.cy:.2f}</td>"
            f"<td>{lens_mode_of(result, cam.name)}</td></tr>")
    title = "intrinsic takes: corners per image cell (8 x 8); a take should fill every cell"
    cover = "" if not takes else \
        f'<img src="{_png(_coverage_plot(SimpleNamespace(cameras=takes), title))}">'
    limit = "" if quality.stages is None else f"<p><b>{html.escape(quality.stages.text)}</b></p>"
    return f"""<h2>Stage 1: the lenses</h2>
<p>Each lens calibrated before the extrinsic solve, from its camera's own take (the board waved
in front of it alone) or read from a previous calibration, then held in (or a prior of) the
extrinsic solve. RMS per coordinate; uncertainty: mrcal's projection uncertainty of the take's
lens (1 sigma, at infinity) at the image centre / worst corner; fx &plusmn; its standard
deviation from the take.</p>
<table><tr><th>camera</th><th>from</th><th>source</th><th>views</th><th>corners</th>
<th>outliers</th><th>RMS/coord px</th><th>coverage</th><th>uncertainty px</th><th>fx</th>
<th>fy</th><th>cx</th><th>cy</th><th>in the solve</th></tr>{''.join(rows)}</table>
{cover}
<h2>Which stage limits</h2>{limit}
<h2>Stage 2: the extrinsic solve</h2>"""


def write_report(path: str | Path, result: CalibrationResult, quality: QualityReport,
                 elapsed_s: float | None = None) -> None:
    """Write the HTML report atomically."""
    import matplotlib

    matplotlib.use("Agg")
    colour = {"good": "#2ca02c", "check": "#ff7f0e", "bad": "#d62728"}.get(quality.verdict, "#777")
    rows = []
    for cam, q in zip(result.rig.cameras, quality.cameras):
        unc = "" if q.uncertainty_px != q.uncertainty_px else f"{q.uncertainty_px:.3f} / {q.uncertainty_corner_px:.3f}"
        rows.append(
            f"<tr><td>{html.escape(q.name)}</td><td>{q.views}</td><td>{q.corners}</td>"
            f"<td>{q.outliers} ({q.outliers / max(q.corners, 1):.1%})</td><td>{q.rms_px:.3f}</td>"
            f"<td>{q.rms_point_px:.3f}</td><td>{q.p99_px:.3f}</td><td>{q.coverage:.0%}</td>"
            f"<td>{unc}</td><td>{cam.fx:.2f}</td><td>{cam.fy:.2f}</td><td>{cam.cx:.2f}</td>"
            f"<td>{cam.cy:.2f}</td><td>{' '.join(f'{d:.4f}' for d in cam.dist)}</td></tr>")
    ho = quality.held_out
    ho_html = ("<p>Not enough frames for the held-out check.</p>" if ho is None else
               f"<p>Calibrated on half of the frames, the other half's corners triangulated from "
               f"every camera that saw them and fitted with the rigid board: RMS <b>{ho.rms_mm:.3f} mm</b>, "
               f"median {ho.median_mm:.3f} mm, 95th percentile {ho.p95_mm:.3f} mm over {ho.n_points} "
               f"points; board scale error {ho.scale_ppm:+.0f} ppm.</p>")
    reasons = "".join(f"<li>{html.escape(r)}</li>" for r in quality.reasons)
    warn = "".join(f"<li>{html.escape(w)}</li>" for w in result.warnings)
    assert result.board is not None  # a board calibration
    page = f"""<!doctype html><html><head><meta charset="utf-8"><title>Calibration report</title>
<style>body{{font-family:sans-serif;max-width:1200px;margin:2em auto;color:#222}}
table{{border-collapse:collapse;font-size:12px}}td,th{{border:1px solid #ccc;padding:3px 6px;text-align:right}}
th{{background:#f3f3f3}}.verdict{{font-size:28px;color:white;background:{colour};padding:8px 16px;display:inline-block;border-radius:6px}}</style>
</head><body><h1>Calibration report</h1>
<div class="verdict">{quality.verdict.upper()}</div>
<ul>{reasons}</ul>
<p>{len(result.rig)} cameras, {quality.n_observations} board views, {quality.n_corners} corners,
{quality.n_outliers} rejected as outliers. Board: {html.escape(result.board.describe())}.
World frame: {html.escape(result.rig.world.description)}.
Estimated corner noise (per coordinate, robust): {quality.sigma_px:.4f} px.
{'' if elapsed_s is None else f'Detection and solve took {elapsed_s:.1f} s.'}</p>
{_lens_section(result, quality) if result.lenses else ''}
<h2>Per camera</h2>
<p>RMS per coordinate is mrcal's convention; per point is OpenCV's (= sqrt(2) x per coordinate).
Uncertainty: mrcal's projection uncertainty (1 sigma, at infinity) at the image centre / worst corner.</p>
<table><tr><th>camera</th><th>views</th><th>corners</th><th>outliers</th><th>RMS/coord px</th>
<th>RMS/point px</th><th>p99 px</th><th>coverage</th><th>uncertainty px</th><th>fx</th><th>fy</th>
<th>cx</th><th>cy</th><th>distortion</th></tr>{''.join(rows)}</table>
<h2>Reprojection error</h2><img src="{_png(_rms_plot(quality))}">
<img src="{_png(_residual_plot(result, quality))}">
<h2>Corner coverage</h2><img src="{_png(_coverage_plot(quality))}">
<h2>Camera layout</h2><img src="{_png(_layout_plot(result))}">
<h2>Held-out triangulation check (extrinsics)</h2>{ho_html}
{'<h2>Warnings</h2><ul>' + warn + '</ul>' if warn else ''}
</body></html>"""
    atomic_write_text(path, page)
