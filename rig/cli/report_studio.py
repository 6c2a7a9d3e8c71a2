"""The studio side of the ``studio report`` page: the stages, the calibration verdict and plots,
the recording's diagnostics, keying examples with their errors (scored against ``--truth`` only),
the keypoints and the template."""

from __future__ import annotations

from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np

from rig.cli.report_html import (
    STRIP_HEIGHT_PX,
    Raw,
    Section,
    crop_box,
    draw_mesh,
    error_image,
    esc,
    evenly,
    figure_row,
    fmt,
    iou,
    not_run,
    resize_to_height,
    resize_to_width,
    table,
    worst_window,
)
from rig.cli.report_inputs import CONFIDENCE_THRESHOLD, Demo, read_mapping
from rig.errors import FileFormatError
from rig.formats.images import read_rgb

KEY_HEIGHT_PX = 320
"""Height of the keying examples: the errors are one or two pixels wide at the boundary."""
ZOOM_WINDOW_PX = 64
"""Side of the window of a keying example shown enlarged (frame pixels)."""
KEY_EXAMPLE_CAMERAS = 3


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
        fr = [int(f) for f in masks.frames() if masks.has(cam, int(f))]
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
                keyed, true = _mask_pair(masks, truth, cam, int(f))
                assert true is not None  # truth.has() said so
                scores.append(iou(keyed, true))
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
        img = resize_to_width(read_rgb(pic), 1100)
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
