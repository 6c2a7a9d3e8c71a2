"""The model side of the ``studio report`` page: multi-view tracking, training, monocular
inference on the held-out take, the evaluation tables and the export, each result's mesh drawn
over its input frames (:func:`rig.cli.report_html.draw_mesh`)."""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from rig.cli.report_html import (
    STRIP_HEIGHT_PX,
    Raw,
    Section,
    esc,
    evenly,
    figure_row,
    fmt,
    fmt_g,
    markdown_html,
    mesh_box,
    mesh_strip,
    not_run,
    resize_to_height,
    table,
)
from rig.cli.report_inputs import (
    CONFIDENCE_THRESHOLD,
    Demo,
    camera_from_result,
    read_jsonl,
    read_mapping,
    read_meshes,
)

STRIP_FRAMES = 4
"""Frames shown per tracking or inference result."""
RESULTS = (("result_posenet", "PoseNet"), ("result", "PoseNet + DefNet"),
           ("result_finetuned", "PoseNet + DefNet, fine-tuned"))
"""The demo's ``studio infer`` folders, in the order of its evaluation table."""
MESH_COLOURS = {"track": (255, 110, 200), "result_posenet": (255, 170, 60),
                "result": (170, 140, 255), "result_finetuned": (90, 170, 255)}
"""RGB of each result's mesh in the strips (none of them green: the studio is a green screen)."""


def _strip_camera(demo: Demo) -> str | None:
    """The camera of the strips: the held-out camera of the inference, else the first."""
    for folder, _ in RESULTS:
        y = demo.p(folder, "result.yaml")
        if y.is_file():
            name = (read_mapping(y).get("camera") or {}).get("name")
            if name:
                return str(name)
    rig = demo.rig()
    return rig.names[0] if rig is not None else None


def section_tracking(demo: Demo) -> Section:
    out = demo.p("track")
    if not (out / "track.yaml").is_file():
        return Section(not_run("track/track.yaml", "studio track"), False)
    y = read_mapping(out / "track.yaml")
    res = y.get("residuals") or {}
    body = (f"<p>The multi-view baseline ({esc(y.get('method', 'mvbl'))}) on the training "
            f"session: {esc((y.get('counts') or {}).get('frames', '?'))} frames "
            f"{esc(y.get('frames'))}, {len(y.get('cameras') or [])} cameras; keypoint RMS "
            f"median {fmt(res.get('keypoint_rms_px_median'))} px, silhouette IoU over the "
            f"cameras {fmt(res.get('AMVIoU'), 4)}, {fmt(res.get('seconds_per_frame'), 1)} s "
            "per frame.</p>")
    metrics = {}
    if (out / "metrics.json").is_file():
        metrics = read_mapping(out / "metrics.json")
    elif y.get("metrics"):
        metrics = y["metrics"]
    if metrics:
        keys = [k for k in ("GLE_mm", "MPJPE_mm", "MPJPE_root_mm", "MPJPE_raw_mm", "3DPCK",
                            "AUC", "vertex_error_mm", "frames") if k in metrics]
        body += ("<p>Against the truth the tracker was given (" + esc(y.get("truth") or
                                                                      "--truth") + "):</p>"
                 + table(keys, [[fmt(metrics[k]) for k in keys]]))
    else:
        body += '<p class="note">No metrics.json: studio track ran without --truth.</p>'
    rig, cam_name = demo.rig(), _strip_camera(demo)
    session = demo.p("session")
    if rig is not None and cam_name is not None and cam_name in rig.names and session.exists():
        from rig.formats.frames import open_frames
        from rig.formats.subject import read_subject

        subject = Path(str(y.get("subject") or ""))
        subject = subject if (subject / "subject.yaml").is_file() else demo.p("subject")
        a = read_meshes(out / "track.npz", read_subject(subject, skeleton_as="dict").faces)
        faces = a["faces"]
        pick = evenly(list(range(len(a["frames"]))), STRIP_FRAMES)
        verts = [a["vertices"][i] for i in pick]
        src = open_frames(session, [cam_name])
        body += (f"<p>The tracked template over {esc(cam_name)} of the session (estimated "
                 "calibration):</p>"
                 + mesh_strip(demo.images, src, rig[cam_name], [a["frames"][i] for i in pick],
                              verts, faces, MESH_COLOURS["track"], "tracking",
                              mesh_box(rig[cam_name], verts)))
        src.close()
    return Section(body)


def section_training(demo: Demo) -> Section:
    logs = demo.p("model", "logs")
    if not (logs / "train_log.jsonl").is_file():
        return Section(not_run("model/logs/train_log.jsonl", "studio train"), False)
    recs = read_jsonl(logs / "train_log.jsonl")
    val = read_jsonl(logs / "validation.jsonl") if (logs / "validation.jsonl").is_file() else []
    body = ""
    if (demo.p("model", "model.yaml")).is_file():
        m = read_mapping(demo.p("model", "model.yaml"))
        nets = ", ".join(str(k) for k in (m.get("networks") or {}))
        body += (f"<p>Model folder model/: networks {esc(nets or '-')}; subject "
                 f"{esc((m.get('subject') or {}).get('name', '-'))}.</p>")
    if recs:
        body += demo.images.figure(_loss_figure(recs), "training losses")
        body += (f"<p>{len(recs)} steps logged (model/logs/train_log.jsonl); the last: "
                 + ", ".join(f"{esc(k)} {fmt_g(v)}" for k, v in
                             (recs[-1].get("losses") or {}).items()) + ".</p>")
    if val:
        keys = sorted({k for r in val for k in r if k not in ("step", "phase")})
        cols = [f"step {r.get('step')} ({r.get('phase')})" for r in val]
        rows = [[k, *[fmt_g(r.get(k)) for r in val]] for k in keys]
        body += "<h3>Validation (model/logs/validation.jsonl)</h3>" + table(["metric", *cols],
                                                                             rows)
    return Section(body)


def _number(v: Any) -> float:
    return float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else np.nan


def _loss_figure(recs: list[dict]):
    """Each network's losses against the step, log scale."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    nets = list(dict.fromkeys(str(r.get("network", "model")) for r in recs))
    fig, axes = plt.subplots(1, len(nets), figsize=(5.2 * len(nets), 3.2), squeeze=False)
    for ax, net in zip(axes[0], nets):
        rs = [r for r in recs if str(r.get("network", "model")) == net]
        steps = np.array([_number(r.get("step", i)) for i, r in enumerate(rs)])
        names = list(dict.fromkeys(k for r in rs for k in (r.get("losses") or {})))
        for name in names:
            y = np.array([_number((r.get("losses") or {}).get(name)) for r in rs])
            good = np.isfinite(y) & np.isfinite(steps) & (y > 0)
            if good.any():
                ax.plot(steps[good], y[good], lw=2 if name == "total" else 1, label=name)
        ax.set_yscale("log")
        ax.set_xlabel("step")
        ax.set_title(net)
        ax.grid(alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    return fig


@dataclass
class _Result:
    folder: str
    label: str
    manifest: dict
    camera: Any
    arrays: dict[str, np.ndarray]


def _read_results(demo: Demo) -> list[_Result]:
    """The demo's ``studio infer`` folders that exist (``studio-result/1``, docs/inference.md)."""
    out = []
    for folder, label in RESULTS:
        if demo.p(folder, "result.yaml").is_file():
            m = read_mapping(demo.p(folder, "result.yaml"))
            a = read_meshes(demo.p(folder, "result.npz"))
            out.append(_Result(folder, label, m,
                               camera_from_result(demo.p(folder, "result.yaml"), m), a))
    return out


def section_inference(demo: Demo) -> Section:
    results = _read_results(demo)
    if not results:
        return Section(not_run("result/result.yaml", "studio infer"), False)
    from rig.formats.frames import open_frames

    rows = []
    for r in results:
        fr = r.manifest.get("frames") or {}
        rows.append([r.label, r.folder, r.manifest.get("networks"), r.camera.name,
                     "calibrated" if r.manifest["camera"].get("calibrated") else "assumed",
                     fr.get("processed"), fr.get("skipped")])
    body = ("<p>The model on a held-out monocular take (another motion and look, a camera "
            "never used as a network input), each result's mesh drawn over its input frames "
            "(one crop for every row):</p>"
            + table(["result", "folder", "networks", "camera", "camera model", "frames",
                     "skipped"], rows))
    missing = [f"{label} ({f}/)" for f, label in RESULTS if f not in {r.folder for r in results}]
    if missing:
        body += f'<p class="note">Not run: {esc(", ".join(missing))}.</p>'
    first = results[0]
    cam = first.camera
    source = Path(str(first.manifest.get("source", "")))
    source = source if source.exists() else demo.p("heldout")
    if not source.exists():
        return Section(body + '<p class="note">The input frames are gone.</p>')
    frames = [int(f) for f in evenly(list(first.arrays["frames"]), STRIP_FRAMES)]
    same = [r for r in results if r.camera.name == cam.name]
    per = {r.folder: {int(f): i for i, f in enumerate(r.arrays["frames"])} for r in same}
    kp = _input_keypoints(demo, first.folder, cam.name, frames)
    box = mesh_box(cam, [r.arrays["vertices"][per[r.folder][f]] for r in same for f in frames
                         if f in per[r.folder]],
                   np.concatenate([k for k in kp if k is not None]) if any(
                       k is not None for k in kp) else None)
    demo.heldout_box = (cam.image_size, box)
    src = open_frames(source, [cam.name])
    body += ("<h3>Input frames</h3><p>The held-out camera's frames with the keypoints the "
             f"inference detected ({esc(first.folder)}/inputs/keypoints.npz).</p>"
             + mesh_strip(demo.images, src, cam, frames, [None] * len(frames), None, (0, 0, 0),
                          "input", box, kp))
    for r in same:
        verts = [r.arrays["vertices"][per[r.folder][f]] if f in per[r.folder] else None
                 for f in frames]
        body += (f"<h3>{esc(r.label)} ({esc(r.folder)}/)</h3>"
                 + mesh_strip(demo.images, src, cam, frames, verts, r.arrays["faces"],
                              MESH_COLOURS.get(r.folder, (200, 170, 255)), r.label, box))
    src.close()
    return Section(body)


def _input_keypoints(demo: Demo, folder: str, camera: str, frames: Sequence[int]
                     ) -> list[np.ndarray | None]:
    """Per frame the confident keypoints (P, 2) the inference detected, None where none."""
    path = demo.p(folder, "inputs", "keypoints.npz")
    if not path.is_file():
        return [None] * len(frames)
    from rig.formats.keypoints import read_keypoints

    kp = read_keypoints(path)
    if camera not in kp.cameras:
        return [None] * len(frames)
    ci, good = kp.camera_index(camera), kp.confident(CONFIDENCE_THRESHOLD)
    out: list[np.ndarray | None] = []
    for f in frames:
        k = kp.frame_index(f)
        out.append(None if k is None else kp.uv[k, ci][good[k, ci]])
    return out


def section_evaluation(demo: Demo) -> Section:
    md = demo.p("eval", "tables.md")
    if not md.is_file():
        return Section(not_run("eval/tables.md", "studio eval"),
                       False)
    from rig.fileio import read_text

    body = ("<p>Tab. 1 (pose: GLE, 3DPCK, AUC, MPJPE) and Tab. 2 (silhouette IoU over all "
            "views, the other views and the input view) of the held-out take, as studio eval "
            "wrote them (eval/tables.md) against the held-out take's truth.</p>"
            + markdown_html(read_text(md)))
    mj = demo.p("eval", "metrics.json")
    if mj.is_file():
        m = read_mapping(mj)
        rows = m.get("results") if isinstance(m, dict) else None
        if rows:
            body += ("<p>Frames scored (eval/metrics.json, pose / IoU): "
                     + ", ".join(f"{esc(r.get('label'))} {esc(r.get('frames_pose', '-'))} / "
                                 f"{esc(r.get('frames_iou', '-'))}"
                                 for r in rows if isinstance(r, dict)) + ".</p>")
    return Section(body)


def section_export(demo: Demo) -> Section:
    out = demo.p("export")
    if not out.is_dir():
        return Section(not_run("export/", "studio export"), False)
    files = sorted(p for p in out.iterdir() if p.is_file() and not p.name.startswith("."))
    rows = [[Raw(f'<a href="{demo.href(p)}">{esc(p.name)}</a>'),
             f"{p.stat().st_size / 1e6:.2f}"] for p in files]
    body = ("<p>Files beside this page (links open them):</p>"
            + table(["file", "MB"], rows, "narrow"))
    video = out / "overlay.mp4"
    if video.is_file():
        from rig.formats.frames import VideoSource

        src = VideoSource(video)
        cam = src.cameras[0]
        n = len(src.frames())
        cells = []
        box = None
        for f in evenly(list(range(n)), 3):
            img = src.read_rgb(cam, f)
            if demo.heldout_box is not None:  # the video is of the inference's camera
                (w, h), b = demo.heldout_box
                box = b if abs(img.shape[1] - w) <= 1 and abs(img.shape[0] - h) <= 1 else None
            if box is not None:
                img = img[box[1]:box[3], box[0]:box[2]]
            img = resize_to_height(img, STRIP_HEIGHT_PX)
            cells.append((demo.images.jpeg(img, f"overlay.mp4 frame {f}"),
                          f"overlay.mp4, frame {f} of {n}"))
        src.close()
        body += figure_row(cells)
    return Section(body)
