"""``studio report``: one self-contained HTML page of a demo folder (docs/report.md).

Default tier: a tiny demo folder in the real formats, written with the suite's own writers
(calibration, sessions, keypoints, subject, the recorder's diagnostics), 3 cameras of 96 x 96
pixels; the page's sections, the "not run" notes, a broken input, a bad folder (one line, exit
2) and the truth audit (only the --truth folder is read). Then headless Chromium (Debian's
``chromium`` driven by Playwright): no console error, every picture decodes, the tables are there.
"""

from __future__ import annotations

import json
import shutil
from html.parser import HTMLParser
from pathlib import Path

import cv2
import numpy as np
import pytest

from rig.camera import Camera
from rig.cli.main import main
from rig.cli.report_html import markdown_html
from rig.formats.keypoints import N_LANDMARKS, Keypoints, write_keypoints
from rig.formats.session import SessionWriter, part_dir
from rig.formats.studio import write_calibration
from rig.formats.subject import write_subject
from rig.formats.yamlio import dump_yaml
from rig.geometry.projection import project
from rig.geometry.rotations import look_at
from rig.rig import Rig
from tests.one_line import one_line_error
from tests.rig.test_subject_format import make_subject

SIZE = 96
CAMERAS = ["cam00", "cam01", "cam02"]
FRAMES = [0, 1, 2]
HELD_OUT = "cam01"
TABLES_MD = ("| Method | GLE (mm) | 3DPCK (%) | AUC (%) | MPJPE (mm) |\n|---|---|---|---|---|\n"
             "| PoseNet | 120.5 | 40.0 | 10.1 | 90.2 |\n| PoseNet + DefNet | 118.0 | 41.0 | 10.5 "
             "| 88.8 |\n\n| Method | AMVIoU (%) | RVIoU (%) | SVIoU (%) |\n|---|---|---|---|\n"
             "| PoseNet | 60.1 | 58.2 | 70.3 |\n| PoseNet + DefNet | 61.0 | 59.0 | 71.0 |\n")
SECTIONS = ("Stages", "Calibration", "Recording", "Keying", "Keypoints", "Template and character",
            "Multi-view tracking", "Training", "Monocular inference", "Evaluation", "Export")


def make_rig() -> Rig:
    """3 cameras on a 3 m ring at 1 m height, looking at the subject's centre."""
    cams = []
    for i, name in enumerate(CAMERAS):
        a = 2 * np.pi * i / len(CAMERAS)
        eye = np.array([3.0 * np.cos(a), 3.0 * np.sin(a), 1.0])
        R = look_at(eye, np.array([0.0, 0.0, 0.3]))
        K = np.array([[150.0, 0.0, (SIZE - 1) / 2], [0.0, 150.0, (SIZE - 1) / 2], [0, 0, 1]])
        cams.append(Camera(name, (SIZE, SIZE), K, np.zeros(5), R, -R @ eye,
                           extra={"rms_px": 0.02, "views": 10}))
    rig = Rig(cams)
    rig.extra["calibration"] = {"verdict": "good", "sigma_px": 0.015, "held_out_rms_mm": 0.05,
                                "model": "opencv5", "board": "a test board"}
    return rig


def disc(cam: Camera, vertices: np.ndarray, grow_px: int = 0) -> np.ndarray:
    """(H, W) bool: the filled circle around the projected sphere (the subject's picture)."""
    uv = project(vertices, cam)
    centre = np.round(uv.mean(axis=0)).astype(int)
    r = int(np.ceil(np.linalg.norm(uv - uv.mean(axis=0), axis=1).max())) + grow_px
    m = np.zeros((SIZE, SIZE), np.uint8)
    cv2.circle(m, (int(centre[0]), int(centre[1])), r, 1, -1)
    return m.astype(bool)


def write_session(path: Path, rig: Rig, vertices: np.ndarray, cameras: list[str],
                  host: str = "sim") -> None:
    with SessionWriter(path, cameras, host=host, frame_rate_hz=25.0) as w:
        for cam in cameras:
            m = disc(rig[cam], vertices)
            for f in FRAMES:
                img = np.zeros((SIZE, SIZE, 3), np.uint8)
                img[:] = (40, 180, 60)
                img[m] = (200, 60 + 40 * f, 60)
                w.write(cam, f, img)


def write_png(path: Path, image: np.ndarray) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    assert cv2.imwrite(str(path), image)


def build_demo(root: Path) -> Path:
    """A demo folder with every stage's output (and decoy truth folders the report must not
    open: the held-out take's, the calibration capture's and the demo's own)."""
    demo = root / "demo"
    demo.mkdir()
    rig, subject = make_rig(), make_subject()
    V = subject.vertices
    stages = [{"stage": s, "argv": ["studio", *s.split()], "seconds": 1.5, "exit_code": 0}
              for s in ("sim rig", "calibrate", "sim session", "key", "keypoints", "template",
                        "track", "train", "infer", "eval", "export", "record")]
    (demo / "stages.json").write_text(json.dumps({"quick": True, "cameras": 3, "seed": 0,
                                                  "stages": stages}))
    (demo / "train.yaml").write_text("profile: small\nvalidation_camera: cam01\n")
    write_calibration(rig, demo / "calibration.yaml")
    ok, png = cv2.imencode(".png", np.full((8, 12, 3), 128, np.uint8))
    uri = "data:image/png;base64," + __import__("base64").b64encode(png.tobytes()).decode()
    (demo / "calibration_report.html").write_text(
        "<!doctype html><html><body><div class='verdict'>GOOD</div><ul><li>every camera is "
        f"fine</li></ul><h2>Reprojection error</h2><img src='{uri}'></body></html>")
    for decoy in (demo / "ground_truth", demo / "calibration_capture" / "ground_truth"):
        write_calibration(rig, decoy / "calibration.yaml")
    # the session, its truth, the keyed masks (one camera's mask a little too large)
    write_session(demo / "session", rig, V, CAMERAS)
    for cam in CAMERAS:
        for f in FRAMES:
            truth = disc(rig[cam], V)
            keyed = disc(rig[cam], V, grow_px=2 if cam == "cam00" else 0)
            write_png(demo / "session" / "ground_truth" / "masks" / cam / f"{f:06d}.png",
                      truth.astype(np.uint8) * 255)
            write_png(demo / "masks" / cam / f"{f:06d}.png", keyed.astype(np.uint8) * 255)
    (demo / "masks" / "key.json").write_text(json.dumps({"keyed": 9, "skipped": 0,
                                                         "corrupt": []}))
    uv = np.stack([np.stack([np.tile(project(V, rig[c]).mean(0), (N_LANDMARKS, 1))
                             for c in CAMERAS]) for _ in FRAMES])
    write_keypoints(demo / "keypoints.npz", Keypoints(
        CAMERAS, FRAMES, uv, np.full(uv.shape[:3], 0.9), "test"))
    # the template and its T-pose photos
    write_subject(subject, demo / "subject")
    write_png(demo / "subject" / "report.png", np.full((40, 60, 3), 200, np.uint8))
    (demo / "subject" / "build.yaml").write_text(dump_yaml({
        "n_vertices": len(V), "silhouette_iou": {c: 0.99 for c in CAMERAS},
        "timings_s": {"hull": 1.0}}))
    for cam in CAMERAS:
        write_png(demo / "tpose" / cam / "000000.png", np.full((SIZE, SIZE, 3), 90, np.uint8))
    # tracking, training
    moving = np.stack([V + [0.01 * f, 0.0, 0.0] for f in FRAMES]).astype(np.float32)
    (demo / "track").mkdir()
    np.savez(demo / "track" / "track.npz", frames=np.array(FRAMES), vertices=moving)
    (demo / "track" / "track.yaml").write_text(dump_yaml({
        "format": "studio-track/1", "method": "mvbl", "subject": str(demo / "subject"),
        "cameras": CAMERAS, "counts": {"frames": 3}, "frames": [0, 2],
        "residuals": {"keypoint_rms_px_median": 2.0, "AMVIoU": 0.9, "seconds_per_frame": 1.0},
        "truth": "session/ground_truth/motion.npz"}))
    (demo / "track" / "metrics.json").write_text(json.dumps({"GLE_mm": 12.5, "MPJPE_mm": 14.0,
                                                             "3DPCK": 100.0, "frames": 3}))
    logs = demo / "model" / "logs"
    logs.mkdir(parents=True)
    (logs / "train_log.jsonl").write_text("".join(
        json.dumps({"step": s, "network": net, "losses": {"total": 10.0 / (s + 1),
                                                          "keypoints": 5.0 / (s + 1)}}) + "\n"
        for s, net in [(0, "posenet"), (1, "posenet"), (2, "defnet"), (3, "defnet")])
        + '{"step": 4, "torn')
    (logs / "validation.jsonl").write_text(json.dumps({"step": 1, "phase": "posenet-1",
                                                       "GLE_mm": 100.0}) + "\n")
    (demo / "model" / "model.yaml").write_text(dump_yaml({"networks": {"posenet": {},
                                                                        "defnet": {}},
                                                          "subject": {"name": "S-test"}}))
    # the held-out take and the inference results on its camera
    write_session(demo / "heldout", rig, V, [HELD_OUT])
    write_png(demo / "heldout" / "ground_truth" / "masks" / HELD_OUT / "000000.png",
              np.zeros((SIZE, SIZE), np.uint8))
    cam = rig[HELD_OUT]
    for folder in ("result_posenet", "result"):
        (demo / folder).mkdir()
        np.savez(demo / folder / "result.npz", frames=np.array(FRAMES), vertices=moving,
                 faces=subject.faces)
        (demo / folder / "result.yaml").write_text(dump_yaml({
            "format": "studio-result/1", "source": str((demo / "heldout").resolve()),
            "networks": "posenet" if folder == "result_posenet" else "posenet + defnet",
            "camera": {"name": cam.name, "calibrated": True, "image_size": list(cam.image_size),
                       "K": cam.K.tolist(), "dist": cam.dist.tolist(),
                       "R_cam_world": cam.R_cam_world.tolist(),
                       "t_cam_world": cam.t_cam_world.tolist()},
            "frames": {"processed": 3, "skipped": 0, "first": 0, "last": 2}}))
    (demo / "eval").mkdir()
    (demo / "eval" / "tables.md").write_text(TABLES_MD)
    (demo / "eval" / "metrics.json").write_text(json.dumps({"results": [
        {"label": "PoseNet", "frames": 3}, {"label": "PoseNet + DefNet", "frames": 3}]}))
    write_export(demo / "export")
    write_recording(demo / "recording", rig, V)
    return demo


def write_export(out: Path) -> None:
    import av

    out.mkdir()
    (out / "result.glb").write_bytes(b"glTF" + bytes(60))
    with av.open(str(out / "overlay.mp4"), mode="w") as container:
        stream = container.add_stream("libx264", rate=25)
        stream.codec_context.width = stream.codec_context.height = SIZE
        stream.codec_context.pix_fmt = "yuv420p"
        for f in FRAMES:
            img = np.full((SIZE, SIZE, 3), 60 * f, np.uint8)
            for packet in stream.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
                container.mux(packet)
        for packet in stream.encode():
            container.mux(packet)


def write_recording(path: Path, rig: Rig, vertices: np.ndarray) -> None:
    """A session with the recorder's diagnostics report (capture.record.diagnostics)."""
    from capture.record.diagnostics import build_report, report_text, write_report

    write_session(path, rig, vertices, CAMERAS, host="rec")
    report = build_report(path, host="rec", cameras=CAMERAS, n_expected=4, rate_hz=25.0,
                          box_offset_ns=None, runtime=None, state="complete", reason=None,
                          started_utc=None, stopped_utc=None, duration_s=1.0, box=None)
    write_report(part_dir(path, "rec"), report, report_text(report))


@pytest.fixture(scope="module")
def demo(tmp_path_factory) -> Path:
    return build_demo(tmp_path_factory.mktemp("report"))


@pytest.fixture
def demo_copy(demo, tmp_path) -> Path:
    out = tmp_path / "demo"
    shutil.copytree(demo, out)
    return out


def run_report(capsys, *args) -> tuple[int, str, str]:
    code = main(["report", *map(str, args)])
    out, err = capsys.readouterr()
    return code, out, err


class _Tags(HTMLParser):
    """The page's tags: every <img> src, every <a> href, the scripts, the tables, and
    whether the open and close tags nest."""

    VOID = {"img", "meta", "br", "hr", "link", "input"}

    def __init__(self) -> None:
        super().__init__()
        self.imgs, self.links, self.tables, self.scripts = [], [], 0, 0
        self.stack: list[str] = []
        self.mismatched: list[str] = []

    def handle_starttag(self, tag, attrs):
        a = dict(attrs)
        if tag == "img":
            self.imgs.append(a)
        elif tag == "a":
            self.links.append(a.get("href", ""))
        elif tag == "table":
            self.tables += 1
        elif tag == "script":
            self.scripts += 1
        if tag not in self.VOID:
            self.stack.append(tag)

    def handle_endtag(self, tag):
        if not self.stack or self.stack.pop() != tag:
            self.mismatched.append(tag)


def tags_of(page: str) -> _Tags:
    t = _Tags()
    t.feed(page)
    return t


# ------------------------------------------------------------------------------- the page
def test_every_section_from_a_full_demo_folder(demo, tmp_path, capsys):
    out = tmp_path / "page" / "report.html"
    code, stdout, err = run_report(capsys, demo, "--truth", demo / "session" / "ground_truth",
                                   "-o", out)
    assert code == 0, err
    assert "wrote" in stdout and not err.strip(), err
    page = out.read_text()
    for title in SECTIONS:
        assert f"<h2>{title}" in page, title
    assert "Could not be shown" not in page
    # the only stage missing: the fine-tuned result
    assert page.count("Not run") == 1 and "fine-tuned" in page
    t = tags_of(page)
    assert not t.mismatched and not t.stack and t.scripts == 0
    assert t.imgs and all(i["src"].startswith(("data:image/jpeg;base64,",
                                               "data:image/png;base64,")) for i in t.imgs)
    assert all(i.get("alt") for i in t.imgs)
    # no external resource; links to the files beside the page, relative to the page
    assert "http://" not in page and "https://" not in page
    local = [h for h in t.links if not h.startswith("#")]
    assert local and all((out.parent / h).resolve().is_file() for h in local), local
    # the keying errors: cam00's mask is 2 px too large, the others exact
    assert "IoU 1.0000" in page and "false positive" in page
    assert "GOOD" in page and "every camera is fine" in page
    assert "GLE (mm)" in page and "<td>118.0</td>" in page
    assert "rec" in page and "diagnostics.json" in page
    assert "read only to score the keying masks" in page


def test_default_output_beside_the_demo(demo_copy, capsys):
    code, stdout, _ = run_report(capsys, demo_copy)
    assert code == 0
    page = (demo_copy / "report.html").read_text()
    assert "No --truth" in page and "mask error" not in page
    assert str(demo_copy / "report.html") in stdout


def test_missing_stages_give_notes_not_errors(tmp_path, capsys):
    demo = tmp_path / "demo"
    demo.mkdir()
    (demo / "stages.json").write_text(json.dumps({"quick": True, "cameras": 3, "seed": 0,
                                                  "stages": []}))
    code, stdout, err = run_report(capsys, demo, "-o", tmp_path / "r.html")
    assert code == 0, err
    page = (tmp_path / "r.html").read_text()
    assert page.count("Not run") == len(SECTIONS) - 1  # all but the stage table
    assert "not run:" in stdout
    assert not tags_of(page).mismatched


def test_without_the_template_picture_the_template_is_drawn(demo_copy, tmp_path, capsys):
    (demo_copy / "subject" / "report.png").unlink()
    code, _, err = run_report(capsys, demo_copy, "-o", tmp_path / "r.html")
    assert code == 0, err
    page = (tmp_path / "r.html").read_text()
    assert "the rest-pose template in cam00 (flat shading)" in page


BROKEN = {
    "keypoints.npz": ("Keypoints", b"not a zip archive"),
    "result/result.yaml": ("Monocular inference", b"- a list, not a manifest\n"),
    "track/track.npz": ("Multi-view tracking", None),  # vertices of the wrong shape
    "recording/parts/rec/diagnostics.json": ("Recording", b"{torn"),
    "calibration_report.html": ("Calibration", bytes([0xFF, 0xFE, 0x00])),  # not UTF-8
}


@pytest.mark.parametrize("name", list(BROKEN))
def test_an_unreadable_input_costs_its_section_only(demo_copy, tmp_path, capsys, name):
    section, data = BROKEN[name]
    if data is None:
        np.savez(demo_copy / name, frames=np.array(FRAMES), vertices=np.zeros((3, 5)))
    else:
        (demo_copy / name).write_bytes(data)
    code, _, err = run_report(capsys, demo_copy, "-o", tmp_path / "r.html")
    assert code == 0
    page = (tmp_path / "r.html").read_text()
    assert page.count("Could not be shown") == 1
    i = page.index("Could not be shown")
    assert page.rindex("<h2>", 0, i) == page.index(f"<h2>{section}"), name
    assert Path(name).name in page[i:i + 500]
    assert "<h2>Export" in page  # the sections after it are there
    lines = err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith(f"warning: {section}") and \
        Path(name).name in lines[0], err


@pytest.mark.parametrize("case", ["missing", "not-a-demo", "bad-json"])
def test_bad_demo_dir_is_one_line(tmp_path, capsys, case):
    demo = tmp_path / "demo"
    if case != "missing":
        demo.mkdir()
    if case == "bad-json":
        (demo / "stages.json").write_text("{not json")
    code = main(["report", str(demo), "-o", str(tmp_path / "r.html")])
    one_line_error(capsys, code, str(demo))
    assert not (tmp_path / "r.html").exists()


def test_truth_that_is_not_a_folder_is_one_line(demo, tmp_path, capsys):
    code = main(["report", str(demo), "--truth", str(tmp_path / "nope"), "-o",
                 str(tmp_path / "r.html")])
    one_line_error(capsys, code, "--truth")


def test_reads_no_truth_but_the_given_one(demo, tmp_path):
    """Under the audit hook of tests/rig/test_demo_truth.py: the held-out take's, the
    calibration capture's and the demo's own ground_truth/ folders are never opened or listed."""
    from tests.rig.truth_audit import run_studio

    truth = demo / "session" / "ground_truth"
    r = run_studio(["report", str(demo), "--truth", str(truth), "-o", str(tmp_path / "r.html")],
                   timeout_s=300)
    assert r.returncode == 0, r.stderr[-2000:]
    assert not r.truth_reads(), r.describe()
    assert any(str(truth / "masks") in p for _, _, p in r.accesses)  # it did score the masks


def test_imports_no_later_stage_and_no_simulator(demo, tmp_path):
    """The layering rule: rig never imports calibrate, capture or deepcap, and product code
    never imports rig.sim; checked on a whole run of the command, in a fresh process (this one
    has imported capture to write the fixture)."""
    import subprocess
    import sys

    code = f"""
import sys, typer
from rig.cli.report import app
typer.main.get_command(app)([{str(demo)!r}, "--truth", {str(demo / "session" / "ground_truth")!r},
                             "-o", {str(tmp_path / "r.html")!r}], standalone_mode=False)
bad = sorted(m for m in sys.modules if m.split(".")[0] in ("calibrate", "capture", "deepcap")
             or m == "rig.sim" or m.startswith("rig.sim."))
print("BAD", bad)
"""
    r = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                       timeout=300, check=False)
    assert r.returncode == 0, r.stderr[-2000:]
    assert "BAD []" in r.stdout, r.stdout
    assert (tmp_path / "r.html").is_file()


def test_markdown_tables_become_html_tables():
    html = markdown_html("# Tab. 1\n\n" + TABLES_MD + "\nA note <b>.\n")
    t = tags_of(html)
    assert t.tables == 2 and not t.mismatched
    assert "<h3>Tab. 1</h3>" in html
    assert "<th>GLE (mm)</th>" in html and "<td>PoseNet + DefNet</td>" in html
    assert "<p>A note &lt;b&gt;.</p>" in html


# ------------------------------------------------------------------------- in a browser
def _browser():
    """(sync_playwright, chromium path), or skip with the reason."""
    try:
        from playwright.sync_api import sync_playwright
    except ModuleNotFoundError:
        pytest.skip("playwright is not installed (pip install -e '.[dev]')")
    chromium = shutil.which("chromium") or shutil.which("chromium-browser")
    if chromium is None:
        pytest.skip("no chromium on PATH (scripts/install_system_deps.sh installs Debian's "
                    "chromium; Playwright's own browsers are not used)")
    return sync_playwright, chromium


def test_the_page_in_headless_chromium(demo, tmp_path, capsys):
    sync_playwright, chromium = _browser()
    out = tmp_path / "report.html"
    code, _, err = run_report(capsys, demo, "--truth", demo / "session" / "ground_truth", "-o",
                              out)
    assert code == 0, err
    errors: list[str] = []
    with sync_playwright() as p:
        browser = p.chromium.launch(executable_path=chromium)
        try:
            page = browser.new_page()
            page.on("console", lambda m: errors.append(m.text) if m.type == "error" else None)
            page.on("pageerror", lambda e: errors.append(str(e)))
            page.on("requestfailed", lambda r: errors.append(f"request failed: {r.url}"))
            page.goto(out.as_uri(), wait_until="load")
            images = page.evaluate("Array.from(document.images, i => [i.alt, i.complete, "
                                   "i.naturalWidth])")
            tables = page.evaluate("document.querySelectorAll('table').length")
            paper = page.evaluate("Array.from(document.querySelectorAll('table.paper th'), "
                                  "t => t.textContent)")
            sections = page.evaluate("Array.from(document.querySelectorAll('h2'), "
                                     "h => h.textContent)")
        finally:
            browser.close()
    assert not errors, errors
    assert len(images) >= 10
    assert all(done and width > 0 for _, done, width in images), images
    assert tables >= 8
    assert "GLE (mm)" in paper and "AMVIoU (%)" in paper
    assert [s for s in sections] == [s for s in sections if any(s.startswith(t)
                                                                for t in SECTIONS)]
    assert len(sections) == len(SECTIONS)
