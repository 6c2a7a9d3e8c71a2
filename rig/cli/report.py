"""``studio report DEMO_DIR [--truth SESSION/ground_truth] [-o DEMO_DIR/report.html]``: one
self-contained HTML page of a ``studio demo`` output folder (docs/report.md).

The page is read in a browser: every picture is embedded as a base64 data URI (JPEG for frames
and overlays, PNG for plots, masks and error images), there is no script and no external
resource. Each section appears when its inputs exist; a stage that did not run gives a one-line
note, and a file a section cannot read gives that section's one-line note (the error names the
file) instead of stopping the page.

What it reads: only files, each through the suite's reader of its format (calibration.yaml:
:mod:`rig.formats.studio`; sessions and frames: :mod:`rig.formats.frames` /
:mod:`rig.formats.session`; masks and photos: ``ImageFolderSource``; ``.npz``:
:mod:`rig.formats.arrays`; YAML and JSON: the safe loaders; the subject:
:mod:`rig.formats.subject`). The stages' packages (``calibrate``, ``capture``, ``deepcap``) are
not imported: their outputs are files with documented formats. The simulator's truth is read only
where the user names it with ``--truth`` (the session's ``ground_truth/``), and only to score the
keying masks; the tracking and evaluation scores on the page are those the stages wrote with
their own ``--truth``. Nothing else under a ``ground_truth/`` folder is opened or listed.

The tracking and inference strips draw each result's mesh over its input frames, cropped
around the subject (:func:`rig.cli.report_html.draw_mesh`). The page's building blocks (pictures,
tables, Markdown, crops) are in :mod:`rig.cli.report_html`.
"""

from __future__ import annotations

import datetime as _dt
import html
import json
import os
import re
from collections.abc import Callable, Sequence
from dataclasses import dataclass, field
from html.parser import HTMLParser
from pathlib import Path
from typing import Annotated, Any

import cv2
import numpy as np
import typer

from rig.cli.report_html import (
    CSS,
    STRIP_HEIGHT_PX,
    Images,
    Raw,
    Section,
    crop_box,
    draw_mesh,
    error_image,
    esc,
    evenly,
    figure_row,
    fmt,
    fmt_g,
    iou,
    markdown_html,
    mesh_box,
    mesh_strip,
    not_run,
    resize_to_height,
    resize_to_width,
    table,
    worst_window,
)
from rig.errors import ConfigError, FileFormatError, StudioError
from rig.formats.arrays import ArraySpec

# a group with only a callback, as ``studio demo``; interspersed arguments so that options may
# follow DEMO_DIR (a group otherwise takes what follows its argument for a sub-command's)
app = typer.Typer(help="Write one self-contained HTML page of a `studio demo` folder.",
                  invoke_without_command=True, subcommand_metavar="",
                  context_settings={"allow_interspersed_args": True})

PAGE_BUDGET_BYTES = 15_000_000
"""The page must stay small enough to mail and open quickly (issue 14: under ~15 MB)."""
KEY_HEIGHT_PX = 320
"""Height of the keying examples: the errors are one or two pixels wide at the boundary."""
ZOOM_WINDOW_PX = 64
"""Side of the window of a keying example shown enlarged (frame pixels)."""
STRIP_FRAMES = 4
"""Frames shown per tracking or inference result."""
KEY_EXAMPLE_CAMERAS = 3
CONFIDENCE_THRESHOLD = 0.4
"""Keypoints below this confidence count as missing (paper Eq. 2, docs/keypoints.md)."""
RESULTS = (("result_posenet", "PoseNet"), ("result", "PoseNet + DefNet"),
           ("result_finetuned", "PoseNet + DefNet, fine-tuned"))
"""The demo's ``studio infer`` folders, in the order of its evaluation table."""
MESH_COLOURS = {"track": (255, 110, 200), "result_posenet": (255, 170, 60),
                "result": (170, 140, 255), "result_finetuned": (90, 170, 255)}
"""RGB of each result's mesh in the strips (none of them green: the studio is a green screen)."""


@dataclass
class Demo:
    """The demo folder and what the sections share."""

    path: Path
    truth: Path | None
    page_dir: Path
    """The folder the page is written to (links are relative to it)."""
    stages: dict = field(default_factory=dict)
    """``stages.json``."""
    images: Images = field(default_factory=Images)
    warnings: list[str] = field(default_factory=list)
    heldout_box: tuple | None = None
    """``(image size, crop box)`` of the inference strips, for the export's video frames."""
    _rig: Any = None

    def p(self, *parts: str) -> Path:
        return self.path.joinpath(*parts)

    def shown(self, path: Path) -> str:
        """``path`` as the text shows it: relative to the demo folder where it is inside."""
        try:
            return str(Path(path).resolve().relative_to(self.path.resolve()))
        except ValueError:
            return str(path)

    def href(self, path: Path) -> str:
        """A link to ``path`` from the page (relative, so the two can move together)."""
        return html.escape(Path(os.path.relpath(Path(path).resolve(),
                                                self.page_dir.resolve())).as_posix())

    def rig(self):
        """The estimated calibration (``calibration.yaml``), or None when there is none."""
        if self._rig is None and self.p("calibration.yaml").is_file():
            from rig.formats.studio import read_calibration

            self._rig = read_calibration(self.p("calibration.yaml"))
        return self._rig


def read_mapping(path: Path) -> dict:
    """A JSON (``.json``) or YAML file (safe loaders) that must hold a mapping: the manifests
    and summaries the stages write. FileFormatError naming the file otherwise."""
    if path.suffix == ".json":
        from rig.formats.session import read_json

        data = read_json(path)
    else:
        from rig.formats.yamlio import load_yaml

        data = load_yaml(path)
    if not isinstance(data, dict):
        raise FileFormatError(path, f"expected a mapping, got {type(data).__name__}")
    return data


def read_jsonl(path: Path) -> list[dict]:
    """Records of a JSON-lines log (``train_log.jsonl``); a torn last line is left out."""
    from rig.fileio import read_text

    out = []
    lines = read_text(path).splitlines()
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                break  # the run was stopped while writing it
            raise FileFormatError(path, f"line {i + 1} is not JSON") from None
        if isinstance(rec, dict):
            out.append(rec)
    return out


MESH_ARRAYS = {"frames": ArraySpec((None,), kind="iu"),
               "vertices": ArraySpec((None, None, 3), kind="f")}
"""The arrays of a track or result file the strips draw."""


def read_meshes(path: Path, faces: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """``frames`` (F,), ``vertices`` (F, N, 3) and ``faces`` (T, 3) of a ``track.npz`` or
    ``result.npz`` (``faces`` given for a track, whose topology is the subject's)."""
    from rig.formats.arrays import read_npz

    a = read_npz(path, MESH_ARRAYS | ({} if faces is not None else
                                      {"faces": ArraySpec((None, 3), kind="iu")}))
    f = a["faces"] if faces is None else np.asarray(faces)
    n = a["vertices"].shape[1]
    if len(a["frames"]) != len(a["vertices"]) or (f.size and (f.min() < 0 or f.max() >= n)):
        raise FileFormatError(path, f"{len(a['frames'])} frames, {len(a['vertices'])} meshes of "
                                    f"{n} vertices: they do not match each other or the faces",
                              field="vertices")
    a["faces"] = f
    return a


def camera_from_result(path: Path, manifest: dict):
    """The ``camera`` entry of a ``studio-result/1`` manifest (``path``) as a
    :class:`rig.camera.Camera`."""
    from rig.camera import Camera

    cam = manifest.get("camera")
    try:
        return Camera(str(cam["name"]), tuple(cam["image_size"]), np.array(cam["K"], float),
                      np.array(cam.get("dist") or [0.0] * 5, float),
                      np.array(cam["R_cam_world"], float), np.array(cam["t_cam_world"], float))
    except (KeyError, TypeError, ValueError) as err:
        raise FileFormatError(path, f"expected name, image_size, K, dist, R_cam_world and "
                                    f"t_cam_world ({type(err).__name__}: {err})",
                              field="camera") from None


# ------------------------------------------------------------------------ the sections
def section_stages(demo: Demo) -> Section:
    """Each stage's time, exit code and command; the demo's training settings."""
    st = demo.stages
    rows = []
    for s in st.get("stages", []):
        code = s.get("exit_code")
        mark = Raw(f'<span class="{"ok" if code == 0 else "bad"}">{esc(code)}</span>')
        argv = " ".join(str(a) for a in s.get("argv", []))
        rows.append([s.get("stage", "?"), fmt(s.get("seconds"), 1), mark,
                     Raw(f"<code>{esc(argv)}</code>")])
    total = sum(float(s.get("seconds") or 0) for s in st.get("stages", []))
    body = (f"<p>{len(rows)} stages, {total:.0f} s in all; demo settings: quick "
            f"{fmt(st.get('quick'))}, {esc(st.get('cameras', '?'))} cameras, seed "
            f"{esc(st.get('seed', '?'))}.</p>"
            + table(["stage", "seconds", "exit code", "command"], rows, "stages"))
    settings = demo.p("train.yaml")
    if settings.is_file():
        from rig.fileio import read_text

        body += ("<h3>Training settings (train.yaml)</h3><p>The demo's overrides of the "
                 "<code>small</code> training profile.</p>"
                 f"<pre>{esc(read_text(settings).strip())}</pre>")
    return Section(body)


class _CalibrationReportParser(HTMLParser):
    """The verdict's reasons (the first list after the verdict) and the plots of the report
    ``studio calibrate --report`` writes."""

    def __init__(self) -> None:
        super().__init__()
        self.images: list[tuple[str, str]] = []
        self.reasons: list[str] = []
        self._heading = ""
        self._in_h2 = False
        self._in_li = False
        self._lists = 0
        self._li: list[str] = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "h2":
            self._in_h2, self._heading = True, ""
        elif tag == "img" and a.get("src"):
            self.images.append((a["src"], self._heading))
        elif tag == "ul":
            self._lists += 1
        elif tag == "li" and self._lists == 1:
            self._in_li, self._li = True, []

    def handle_endtag(self, tag):
        if tag == "h2":
            self._in_h2 = False
        elif tag == "li" and self._in_li:
            self._in_li = False
            self.reasons.append("".join(self._li).strip())

    def handle_data(self, data):
        if self._in_h2:
            self._heading += data
        if self._in_li:
            self._li.append(data)


def section_calibration(demo: Demo) -> Section:
    rig = demo.rig()
    if rig is None:
        return Section(not_run("calibration.yaml", "studio calibrate"), False)
    info = rig.extra.get("calibration") or {}
    verdict = str(info.get("verdict", "unknown"))
    body = (f'<p><span class="verdict v-{esc(verdict)}">{esc(verdict.upper())}</span> '
            f"{len(rig)} cameras; corner noise {fmt(info.get('sigma_px'), 3)} px; held-out "
            f"triangulation RMS {fmt(info.get('held_out_rms_mm'), 3)} mm; lens model "
            f"{esc(info.get('model', '-'))}; board: {esc(info.get('board', '-'))}.</p>")
    rep = demo.p("calibration_report.html")
    parser = None
    if rep.is_file():
        from rig.fileio import read_text

        parser = _CalibrationReportParser()
        parser.feed(read_text(rep))
        if parser.reasons:
            body += "<ul>" + "".join(f"<li>{esc(r)}</li>" for r in parser.reasons) + "</ul>"
    rows = [[c.name, f"{c.width}x{c.height}", fmt(c.extra.get("views")),
             fmt(c.extra.get("rms_px"), 3), fmt(c.extra.get("uncertainty_px"), 3),
             f"{c.fx:.1f}", f"{c.cx:.1f}, {c.cy:.1f}"] for c in rig]
    body += table(["camera", "size", "board views", "RMS px (per coordinate)",
                   "uncertainty px (worst corner)", "fx", "cx, cy"], rows)
    if parser is not None:
        for uri, heading in parser.images:
            tag = demo.images.data_uri(uri, f"calibration report: {heading}")
            if tag:
                body += f"<figure>{tag}<figcaption>{esc(heading)}</figcaption></figure>"
        body += (f'<p>The calibration\'s own report: <a href="{demo.href(rep)}">'
                 f"{esc(demo.shown(rep))}</a>.</p>")
    else:
        body += '<p class="note">No calibration_report.html (studio calibrate --report).</p>'
    return Section(body)


def section_recording(demo: Demo) -> Section:
    path = demo.p("recording")
    if not path.is_dir():
        return Section(not_run("recording/ session", "studio record"), False)
    from rig.formats.session import open_session

    with open_session(path) as s:
        diag = s.diagnostics()
        parts = s.parts
        counts = {c: int(s.trigger_indices(c).size) for c in s.cameras}
        cameras = list(s.cameras)
        thumbs = []
        for cam in evenly(cameras, 3):
            tis = s.trigger_indices(cam)
            if tis.size:
                from rig.formats.frames import SessionSource

                src = SessionSource(path, [cam])
                img = resize_to_width(src.read_rgb(cam, int(tis[-1])), 320)
                src.close()
                thumbs.append((demo.images.jpeg(img, f"recording, {cam}, frame {int(tis[-1])}"),
                               f"{esc(cam)}, trigger {int(tis[-1])}"))
    body = ""
    for host, m in parts.items():
        trig = m.get("trigger") or {}
        facts = [f"trigger {fmt(trig.get('rate_hz'), 1)} Hz"
                 + (f" from {esc(trig['box'])}" if trig.get("box") else "")]
        for key, what in (("pulses", "pulses"), ("frames_expected", "frames expected per "
                                                  "camera"), ("frames_written", "frames written")):
            if m.get(key) is not None:
                facts.append(f"{esc(m[key])} {what}")
        body += (f"<p>Host <b>{esc(host)}</b>: {esc(m.get('status'))}"
                 + (f" ({esc(m['stop_reason'])})" if m.get("stop_reason") else "")
                 + ", " + ", ".join(facts) + ".</p>")
    if diag:
        for host, d in diag.items():
            tot = d.get("totals") or {}
            sync = d.get("synchronization") or {}
            body += (f"<p>Diagnostics of {esc(host)} (parts/{esc(host)}/diagnostics.json): "
                     f"{esc(d.get('state'))}; synchronization "
                     f"{esc(sync.get('summary', '-'))}; {esc(tot.get('frames'))} of "
                     f"{esc(tot.get('expected'))} frames, {esc(tot.get('missing'))} missing, "
                     f"{fmt((tot.get('bytes_written') or 0) / 1e6, 1)} MB written "
                     f"({fmt(tot.get('write_mb_s'))} MB/s).</p>")
            rows = []
            for c in d.get("cameras", []):
                miss = c.get("missing_by_cause") or {}
                lat = c.get("latency_ms") or {}
                jit = c.get("timestamp_jitter_us") or {}
                acq = c.get("acquisition") or {}
                rows.append([c.get("camera"), c.get("frames"), c.get("expected"),
                             c.get("missing"), miss.get("dropped", 0), miss.get("missed", 0),
                             miss.get("disconnect", 0), miss.get("host-overflow", 0),
                             f"{fmt(lat.get('p50'))} / {fmt(lat.get('p95'))}",
                             fmt(jit.get("std"), 3), fmt(c.get("clock_drift_ppm")),
                             fmt(acq.get("reconnects"))])
            body += table(["camera", "frames written", "expected", "missing", "dropped",
                           "missed", "disconnect", "host overflow", "latency p50 / p95 ms",
                           "jitter us", "drift ppm", "reconnects"], rows)
    else:
        body += ('<p class="note">The session has no diagnostics.json (a session the recorder '
                 "did not write); frames per camera from its index:</p>"
                 + table(["camera", "frames"], [[c, counts[c]] for c in cameras]))
    if thumbs:
        body += figure_row(thumbs)
    return Section(body)


def _mask_pair(masks, truth, camera: str, frame: int) -> tuple[np.ndarray, np.ndarray | None]:
    """(H, W) bool keyed mask and true mask (None where the truth has none) of one frame."""
    m = masks.read_rgb(camera, frame)[..., 0] > 127
    if truth is None or camera not in truth.cameras or not truth.has(camera, frame):
        return m, None
    t = truth.read_rgb(camera, frame)[..., 0] > 127
    if t.shape != m.shape:
        raise FileFormatError(truth.path / camera, f"the true mask of frame {frame} is "
                              f"{t.shape[1]}x{t.shape[0]} px, the keyed one {m.shape[1]}x"
                              f"{m.shape[0]}: not the same session", camera=camera)
    return m, t


def _key_cameras(names: list[str]) -> list[str]:
    n = len(names)
    picks = sorted({round(i * n / KEY_EXAMPLE_CAMERAS) for i in range(KEY_EXAMPLE_CAMERAS)})
    return [names[i] for i in picks if i < n]


def section_keying(demo: Demo) -> Section:
    masks_dir, session = demo.p("masks"), demo.p("session")
    if not masks_dir.is_dir():
        return Section(not_run("masks/", "studio key"), False)
    from rig.formats.frames import ImageFolderSource, open_frames

    masks = ImageFolderSource(masks_dir)
    truth = None
    body = ""
    if demo.truth is not None and (demo.truth / "masks").is_dir():
        truth = ImageFolderSource(demo.truth / "masks",
                                  [c for c in masks.cameras
                                   if (demo.truth / "masks" / c).is_dir()])
        body += (f"<p>Errors against the simulator's true masks ({esc(demo.shown(demo.truth))}"
                 "/masks, given with --truth): the truth is read for this scoring only.</p>")
    elif demo.truth is not None:
        body += (f'<p class="note">{esc(demo.truth)} has no masks/ folder: the masks are '
                 "shown without their errors.</p>")
    else:
        body += ('<p class="note">No --truth: the masks are shown without their errors.</p>')
    frames = open_frames(session) if session.exists() else None
    legend = ('<p class="legend"><span class="sw" style="background:#d7d7d7"></span> keyed and '
              'true foreground <span class="sw" style="background:#eb2828"></span> false '
              'positive (keyed, not in the truth) <span class="sw" style="background:#2878ff">'
              "</span> false negative (missed)</p>")
    examples = ""
    for cam in _key_cameras(masks.cameras):
        fr = masks.frames()
        fr = [int(f) for f in fr if masks.has(cam, int(f))]
        if not fr:
            continue
        f = fr[len(fr) // 2]
        m, t = _mask_pair(masks, truth, cam, f)
        box = crop_box(m | t if t is not None else m, (m.shape[1], m.shape[0]))
        sl = (slice(box[1], box[3]), slice(box[0], box[2]))
        cells = []
        if frames is not None and cam in frames.cameras and frames.has(cam, f):
            img = resize_to_height(frames.read_rgb(cam, f)[sl], KEY_HEIGHT_PX)
            cells.append((demo.images.jpeg(img, f"{cam} frame {f}"), "frame"))
        cells.append((demo.images.png(resize_to_height(m[sl].astype(np.uint8) * 255,
                                                       KEY_HEIGHT_PX), f"{cam} mask {f}"),
                      "mask (studio key)"))
        if t is not None:
            x0, y0, x1, y1 = worst_window(m, t, ZOOM_WINDOW_PX)
            err = error_image(m[sl], t[sl])
            cv2.rectangle(err, (x0 - box[0] - 1, y0 - box[1] - 1), (x1 - box[0], y1 - box[1]),
                          (255, 220, 0), max(1, round(err.shape[0] / KEY_HEIGHT_PX)))
            # area averaging keeps a one-pixel error visible as a tint when the crop shrinks
            err = resize_to_height(err, KEY_HEIGHT_PX)
            cells.append((demo.images.png(err, f"{cam} mask error {f}"),
                          f"error: IoU {iou(m, t):.4f}, {int((m & ~t).sum())} false positive, "
                          f"{int((~m & t).sum())} false negative px"))
            zoom = cv2.resize(error_image(m[y0:y1, x0:x1], t[y0:y1, x0:x1]),
                              (KEY_HEIGHT_PX, KEY_HEIGHT_PX), interpolation=cv2.INTER_NEAREST)
            cells.append((demo.images.png(zoom, f"{cam} mask error zoom {f}"),
                          f"the {x1 - x0} x {y1 - y0} px window with the most errors (yellow "
                          "box), enlarged"))
        examples += f"<h3>{esc(cam)}, frame {f}</h3>" + figure_row(cells)
    if truth is not None:
        body += legend + examples + _keying_table(masks, truth)
    else:
        body += examples
    key_json = masks_dir / "key.json"
    if key_json.is_file():
        k = read_mapping(key_json)
        body += (f"<p>key.json: {esc(k.get('keyed', '-'))} masks keyed, "
                 f"{esc(k.get('skipped', '-'))} skipped, {len(k.get('corrupt') or [])} corrupt "
                 "images.</p>")
    if frames is not None:
        frames.close()
    return Section(body)


def _keying_table(masks, truth) -> str:
    """Per camera: the IoU of every keyed frame against the true mask."""
    rows, every = [], []
    for cam in truth.cameras:
        scores = []
        for f in masks.frames():
            if masks.has(cam, int(f)) and truth.has(cam, int(f)):
                scores.append(iou(*_mask_pair(masks, truth, cam, int(f))))
        if scores:
            every += scores
            rows.append([cam, len(scores), f"{np.mean(scores):.4f}", f"{np.min(scores):.4f}"])
    if not rows:
        return '<p class="note">No keyed frame has a true mask.</p>'
    return (f"<p>IoU of every keyed frame against the truth: mean {np.mean(every):.4f} over "
            f"{len(every)} masks.</p>"
            + table(["camera", "frames", "mean IoU", "worst IoU"], rows))


def section_keypoints(demo: Demo) -> Section:
    path = demo.p("keypoints.npz")
    if not path.is_file():
        return Section(not_run("keypoints.npz", "studio keypoints"), False)
    from rig.formats.keypoints import read_keypoints

    kp = read_keypoints(path)
    conf = kp.confident(CONFIDENCE_THRESHOLD)  # (F, C, M)
    rows = [[c, f"{100 * conf[:, i].mean():.1f}"] for i, c in enumerate(kp.cameras)]
    body = (f"<p>Detector <code>{esc(kp.detector)}</code>: {kp.n_frames} frames x "
            f"{len(kp.cameras)} cameras x {conf.shape[2]} landmarks; "
            f"{100 * conf.mean():.1f} % confident (>= {CONFIDENCE_THRESHOLD}).</p>")
    session = demo.p("session")
    if session.exists() and kp.n_frames:
        from rig.formats.frames import open_frames

        src = open_frames(session)
        f = int(kp.frames[kp.n_frames // 2])
        cells = []
        for cam in _key_cameras([c for c in kp.cameras if c in src.cameras]):
            if not src.has(cam, f):
                continue
            img = src.read_rgb(cam, f).copy()
            ci = kp.camera_index(cam)
            uv, ok = kp.uv[kp.frame_index(f), ci], conf[kp.frame_index(f), ci]
            r = max(3, img.shape[0] // 200)
            for (u, v), good in zip(uv, ok):
                if good:
                    cv2.circle(img, (round(u), round(v)), r, (255, 220, 0), -1, cv2.LINE_AA)
            box = crop_box(uv[ok], (img.shape[1], img.shape[0]), margin=0.25)
            img = resize_to_height(img[box[1]:box[3], box[0]:box[2]], STRIP_HEIGHT_PX)
            cells.append((demo.images.jpeg(img, f"keypoints {cam} frame {f}"),
                          f"{esc(cam)}, frame {f}: {int(ok.sum())} confident"))
        src.close()
        body += figure_row(cells)
    body += table(["camera", "confident %"], rows, "narrow")
    return Section(body)


def section_template(demo: Demo) -> Section:
    sub = demo.p("subject")
    if not (sub / "subject.yaml").is_file():
        return Section(not_run("subject/", "studio template"), False)
    y = read_mapping(sub / "subject.yaml")
    counts = y.get("counts") or {}
    body = (f"<p>Subject <b>{esc(y.get('name'))}</b> ({esc(y.get('source'))}): "
            + ", ".join(f"{esc('x'.join(map(str, v)) if isinstance(v, list) else v)} "
                        f"{esc(str(k).replace('_', ' '))}" for k, v in counts.items()) + ".</p>")
    pic = sub / "report.png"
    if pic.is_file():
        img = cv2.imread(str(pic), cv2.IMREAD_COLOR)
        if img is None:
            raise FileFormatError(pic, "cannot decode the image")
        img = resize_to_width(cv2.cvtColor(img, cv2.COLOR_BGR2RGB), 1100)
        body += ("<figure>" + demo.images.jpeg(img, "template and character") +
                 "<figcaption>The built template with its photo colours and skeleton, the "
                 "skinning weights and the embedded graph, front and back (subject/report.png, "
                 "written by studio template).</figcaption></figure>")
    else:
        body += _render_template(demo, sub)
    tpose = demo.p("tpose")
    if tpose.is_dir():
        from rig.formats.frames import ImageFolderSource

        photos = ImageFolderSource(tpose)
        cells = []
        for cam in evenly(photos.cameras, 4):
            f = int(photos.frames()[0])
            if photos.has(cam, f):
                img = resize_to_height(photos.read_rgb(cam, f), STRIP_HEIGHT_PX)
                cells.append((demo.images.jpeg(img, f"T-pose photo {cam}"), esc(cam)))
        body += "<h3>T-pose photos (tpose/)</h3>" + figure_row(cells)
    build = sub / "build.yaml"
    if build.is_file():
        b = read_mapping(build)
        rows = [[k, fmt(v, 4)] for k, v in b.items()
                if isinstance(v, (int, float, str)) and k != "subject_dir"]
        for key, what, reduce in (("silhouette_iou", "silhouette IoU (mean over cameras)",
                                   np.mean), ("timings_s", "build time s", np.sum)):
            values = b.get(key)
            values = [v for v in values.values() if isinstance(v, (int, float))] \
                if isinstance(values, dict) else []
            if values:
                rows.append([what, f"{float(reduce(values)):.4g}"])
        body += "<h3>Build (subject/build.yaml)</h3>" + table(["field", "value"], rows,
                                                                  "narrow")
    return Section(body)


def _render_template(demo: Demo, sub: Path) -> str:
    """No report picture: the rest-pose template flat-shaded in a calibrated camera."""
    rig = demo.rig()
    if rig is None:
        return '<p class="note">No subject/report.png and no calibration to render it in.</p>'
    from rig.formats.subject import read_subject

    s = read_subject(sub, skeleton_as="dict")
    cam = rig.cameras[0]
    img = np.full((cam.height, cam.width, 3), 60, np.uint8)
    draw_mesh(img, cam, s.vertices, s.faces, (220, 200, 170), alpha=1.0)
    from rig.geometry.projection import project

    box = crop_box(project(s.vertices, cam), cam.image_size)
    img = resize_to_height(img[box[1]:box[3], box[0]:box[2]], 2 * STRIP_HEIGHT_PX)
    return figure_row([(demo.images.jpeg(img, "template"),
                        f"the rest-pose template in {esc(cam.name)} (flat shading)")])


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
    if rig is not None and cam_name in rig.names and session.exists():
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


SECTIONS: tuple[tuple[str, Callable[[Demo], Section]], ...] = (
    ("Stages", section_stages), ("Calibration", section_calibration),
    ("Recording", section_recording), ("Keying", section_keying),
    ("Keypoints", section_keypoints), ("Template and character", section_template),
    ("Multi-view tracking", section_tracking), ("Training", section_training),
    ("Monocular inference (held-out take)", section_inference),
    ("Evaluation (the paper's tables)", section_evaluation), ("Export", section_export))
"""The page's sections in order: title and the function that makes the body."""

def build_page(demo: Demo) -> tuple[str, list[Section]]:
    """The page's HTML and its sections."""
    sections = []
    for title, make in SECTIONS:
        try:
            s = make(demo)
        except StudioError as err:  # one unreadable input costs its section, not the page
            demo.warnings.append(f"{title}: {err}")
            s = Section(f'<p class="bad">Could not be shown: {esc(err)}</p>')
        s.title = title
        sections.append(s)
    anchors = [re.sub(r"[^a-z0-9]+", "-", s.title.lower()).strip("-") for s in sections]
    nav = "<nav>" + "".join(f'<a href="#{a}">{esc(s.title)}</a>'
                            for a, s in zip(anchors, sections)) + "</nav>"
    truth = ("The simulator's ground truth (<code>--truth " + esc(demo.shown(demo.truth)) +
             "</code>) is read only to score the keying masks." if demo.truth is not None else
             "No ground truth was given (<code>--truth</code>): the keying masks are not "
             "scored.")
    head = (f"<h1>Studio demo report</h1><p>{esc(demo.path)}, written "
            f"{_dt.datetime.now(_dt.UTC).strftime('%Y-%m-%d %H:%M UTC')}. Every figure comes "
            f"from the stages' own output files. {truth} The tracking and evaluation scores are "
            "those the stages wrote, each against the truth given to it.</p>")
    body = "".join(f'<section id="{a}"><h2>{esc(s.title)}</h2>{s.body}</section>'
                   for a, s in zip(anchors, sections))
    page = (f'<!doctype html>\n<html lang="en"><head><meta charset="utf-8">'
            f'<meta name="viewport" content="width=device-width, initial-scale=1">'
            f"<title>Studio demo report</title><style>{CSS}</style></head>"
            f"<body>{head}{nav}{body}</body></html>\n")
    return page, sections


def read_stages(demo_dir: Path) -> dict:
    """``DEMO_DIR/stages.json``; what makes a folder a demo folder."""
    if not demo_dir.is_dir():
        raise FileFormatError(demo_dir, "demo folder not found (the --out folder of `studio "
                                        "demo`)")
    path = demo_dir / "stages.json"
    if not path.is_file():
        raise FileFormatError(demo_dir, "not a `studio demo` output folder: no stages.json "
                                        "(run `studio demo --out DIR` first)")
    st = read_mapping(path)
    if not isinstance(st.get("stages"), list) or not all(isinstance(s, dict)
                                                         for s in st["stages"]):
        raise FileFormatError(path, "expected a list of {stage, argv, seconds, exit_code}",
                              field="stages")
    return st


@app.callback()
def report(
    demo_dir: Annotated[Path, typer.Argument(help="The output folder of `studio demo`.",
                                             show_default=False)],
    truth: Annotated[Path | None, typer.Option(
        "--truth", help="The simulated session's ground_truth/ folder: scores the keying "
                        "masks (read for that only).")] = None,
    output: Annotated[Path | None, typer.Option(
        "-o", "--output", help="The page to write (default DEMO_DIR/report.html).")] = None,
) -> None:
    """Write one self-contained HTML page of a demo folder: the calibration verdict and plots,
    the recording's diagnostics, keying examples with their errors, the template, tracking and
    inference strips, the paper's tables, and each stage's time and settings."""
    stages = read_stages(demo_dir)
    if truth is not None and not truth.is_dir():
        raise ConfigError(f"--truth {truth}: not a folder (expected the simulated session's "
                          f"ground_truth/, with masks/<camera>/<frame>.png)")
    out = output if output is not None else demo_dir / "report.html"
    demo = Demo(demo_dir, truth, out.parent, stages)
    page, sections = build_page(demo)
    if len(page) > PAGE_BUDGET_BYTES:
        raise ConfigError(f"the page would be {len(page) / 1e6:.1f} MB, over the "
                          f"{PAGE_BUDGET_BYTES / 1e6:.0f} MB budget")
    from rig.fileio import atomic_write_text

    atomic_write_text(out, page)
    for w in demo.warnings:
        typer.echo(f"warning: {w}", err=True)
    skipped = [s.title for s in sections if not s.ran]
    typer.echo(f"wrote {out}: {len(page) / 1e6:.1f} MB, {demo.images.count} pictures, "
               f"{len(sections) - len(skipped)} of {len(sections)} sections"
               + (f" (not run: {', '.join(skipped)})" if skipped else ""))
