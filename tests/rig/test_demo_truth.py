"""No stage reads the simulator's ``ground_truth/`` unless the user passes it with ``--truth``
(issue 14): each ``studio`` command runs in its own process under an audit hook
(tests/rig/truth_audit.py) that reports every path under a ``ground_truth`` folder the command or
its workers open, list or decode. The ``sim`` commands write the truth and are exempt.

Default tier: the hook itself (it must catch a deliberate read, or these tests could not fail),
the demo's command lines, and the cheap stages on a tiny simulated session and T-pose set.
Slow tier: every command of ``studio demo --quick``.
"""

from __future__ import annotations

import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from capture.keypoints.mediapipe_detector import mediapipe_available
from rig.cli.demo import _available, demo_steps, write_train_settings
from tests.capture.keypoints.simsession import small_session
from tests.rig.truth_audit import AuditedRun, run_audited, run_python, run_studio

needs_mediapipe = pytest.mark.skipif(not mediapipe_available(),
                                     reason="mediapipe is not installed (extra: keypoints)")
EVERY_STAGE = {"calibrate", "key", "keypoints", "template", "dataset", "track", "record", "train",
               "infer", "finetune", "export", "eval"}


# ------------------------------------------------------------------------------- the hook
def test_the_hook_catches_a_deliberate_truth_read(tmp_path):
    """open, numpy, OpenCV, a folder listing and a spawned worker's read are all reported; a
    stat and a path outside ``ground_truth`` are not."""
    import cv2

    gt = tmp_path / "session" / "ground_truth"
    (gt / "masks").mkdir(parents=True)
    (gt / "README.md").write_text("truth\n")
    np.save(gt / "joints.npy", np.zeros(3))
    cv2.imwrite(str(gt / "masks" / "000000.png"), np.zeros((4, 4), np.uint8))
    (tmp_path / "session" / "frame.txt").write_text("not truth\n")
    r = run_python(f"""
import multiprocessing as mp, os, cv2, numpy as np
from concurrent.futures import ProcessPoolExecutor
gt = {str(gt)!r}
open(os.path.join(gt, "README.md")).read()
cv2.imread(os.path.join(gt, "masks", "000000.png"))
os.listdir(os.path.join(gt, "masks"))
os.path.exists(os.path.join(gt, "motion.npz"))
open(os.path.join(gt, "..", "frame.txt")).read()
with ProcessPoolExecutor(1, mp_context=mp.get_context("spawn")) as pool:
    pool.submit(np.load, os.path.join(gt, "joints.npy")).result()
""")
    assert r.returncode == 0, r.stderr
    events = {(event, Path(path).name) for event, _, path in r.accesses}
    assert events == {("open", "README.md"), ("cv2.imread", "000000.png"),
                      ("os.listdir", "masks"), ("open", "joints.npy")}, r.accesses
    assert len(r.truth_reads()) == 4


def test_truth_option_allows_only_its_own_path(tmp_path):
    truth = tmp_path / "s" / "ground_truth" / "motion.npz"
    other = tmp_path / "s" / "ground_truth" / "masks" / "cam00" / "000000.png"
    run = AuditedRun(["track", "D", "--truth", str(truth)], 0, "", "",
                     [("open", "rb", str(truth)), ("cv2.imread", "None", str(other))])
    assert run.truth_reads() == [str(other)]
    run.argv = ["track", "D", f"--truth={truth.parent}"]
    assert run.truth_reads() == []


def test_a_stage_that_reads_the_truth_is_caught(tmp_path_factory, tmp_path):
    """The library's truth detector, called on a session, reads its true landmarks: the audit
    reports it (real code reading the truth, so the checks below can fail; the command itself
    now takes the truth only through --truth)."""
    session = small_session(tmp_path_factory)
    r = run_python("from capture.keypoints.truth import truth_detector; "
                   f"truth_detector({str(session)!r})")
    assert r.returncode == 0, r.stderr
    assert str(session / "ground_truth" / "landmarks2d.npz") in r.truth_reads()


# ------------------------------------------------------------------------- the demo's steps
def test_the_demo_names_the_truth_only_after_truth(tmp_path):
    steps = demo_steps(tmp_path / "demo", 14, True, 0, EVERY_STAGE)
    commands = [argv[0] for argv in steps]
    assert set(commands) >= EVERY_STAGE | {"sim"}
    for argv in steps:
        if argv[0] == "sim":
            continue
        for i, a in enumerate(argv):
            if "ground_truth" in a:
                assert argv[i - 1] == "--truth", argv
    track = steps[commands.index("track")]
    assert track[track.index("--truth") + 1].endswith("session/ground_truth/motion.npz")
    template = steps[commands.index("template")]
    assert "--masks" not in template and "--keypoints" not in template


def test_the_demo_deploys_on_a_held_out_take_and_camera(tmp_path):
    """Inference, fine-tuning and evaluation run on another motion in another look, through the
    camera the training never took as input, on the estimated calibration."""
    from rig.cli.demo import HELD_OUT_CAMERA, stage_name, train_settings

    out = tmp_path / "demo"
    steps = demo_steps(out, 14, True, 0, EVERY_STAGE)
    names = [stage_name(a) for a in steps]
    assert names.index("dataset") < names.index("train") < names.index("infer") \
        < names.index("finetune") < names.index("export") < names.index("eval")
    assert train_settings(True)["validation_camera"] == HELD_OUT_CAMERA
    heldout = [a for a in steps if a[:2] == ["sim", "session"]][-1]
    assert heldout[heldout.index("--look") + 1] == "other"
    assert heldout[heldout.index("--motion") + 1] != "dance"
    session = [a for a in steps if a[:2] == ["sim", "session"]][0]
    assert heldout[heldout.index("--seed") + 1] == session[session.index("--seed") + 1]  # subject
    for argv in steps:
        if argv[0] in ("infer", "finetune"):
            assert argv[2] == str(heldout[2])
            assert argv[argv.index("--camera") + 1] == HELD_OUT_CAMERA
            assert argv[argv.index("--calibration") + 1] == str(out / "calibration.yaml")
    ev = steps[names.index("eval")]
    assert ev[ev.index("--truth") + 1] == str(out / "heldout" / "ground_truth")


def test_until_names_a_stage_or_is_one_line(tmp_path):
    r = run_studio(["demo", "--out", str(tmp_path / "d"), "--until", "nope"])
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "--until" in lines[0] and "dataset" in lines[0], lines
    assert not (tmp_path / "d").exists()


def test_the_demo_skips_what_is_not_installed(tmp_path):
    steps = demo_steps(tmp_path, 8, True, 0, set())
    assert [argv[:2] for argv in steps] == [["sim", "rig"], ["sim", "calibration"],
                                            ["sim", "session"]]
    no_calibrate = demo_steps(tmp_path, 8, True, 0, EVERY_STAGE - {"calibrate"})
    assert not {"keypoints", "template", "dataset", "track"} & {a[0] for a in no_calibrate}


# --------------------------------------------------------------------- the cheap stages
@pytest.fixture(scope="module")
def small(tmp_path_factory):
    """``(session, work folder, calibration copy, subject copy)``: the tiny simulated session
    and copies of its calibration and subject outside ``ground_truth/`` (the inputs a user's
    studio would have from `studio calibrate` and `studio template`)."""
    session = small_session(tmp_path_factory)
    work = tmp_path_factory.mktemp("truth-audit")
    shutil.copyfile(session / "ground_truth" / "calibration.yaml", work / "calibration.yaml")
    shutil.copytree(session / "ground_truth" / "subject", work / "subject")
    return session, work, work / "calibration.yaml", work / "subject"


def _clean(r: AuditedRun) -> None:
    assert r.returncode == 0, r.stderr[-3000:]
    assert not r.truth_reads(), r.describe()


def test_dataset_without_subject_is_one_line_naming_the_option(small):
    session, work, cal, _ = small
    r = run_studio(["dataset", str(session), "--calibration", str(cal), "--masks",
                    str(work / "masks"), "--keypoints", str(work / "kp.npz"), "-o",
                    str(work / "no-subject")])
    assert r.returncode == 2
    lines = r.stderr.strip().splitlines()
    assert len(lines) == 1 and "--subject" in lines[0] and "studio template" in lines[0], lines
    assert not r.truth_reads(), r.describe()
    assert not (work / "no-subject").exists()


@needs_mediapipe
def test_key_keypoints_dataset_track_read_no_truth(small):
    """The chain of the demo on the tiny session, every stage on the previous one's output;
    track without --truth writes no metrics, with it the truth file is the only one read."""
    session, work, cal, subject = small
    _clean(run_studio(["key", str(session), "-o", str(work / "masks"), "--workers", "1"]))
    _clean(run_studio(["keypoints", str(session), "--calibration", str(cal), "-o",
                       str(work / "kp.npz"), "--force"]))
    _clean(run_studio(["dataset", str(session), "--calibration", str(cal), "--subject",
                       str(subject), "--masks", str(work / "masks"), "--keypoints",
                       str(work / "kp.npz"), "-o", str(work / "dataset"), "--overwrite"]))
    fast = ["--frames", "0:2", "--iterations", "5", "--first-iterations", "20", "--device",
            "cpu", "--force"]
    r = run_studio(["track", str(work / "dataset"), "-o", str(work / "track"), *fast])
    _clean(r)
    assert r.accesses == [] and not (work / "track" / "metrics.json").exists()
    truth = session / "ground_truth" / "motion.npz"
    r = run_studio(["track", str(work / "dataset"), "-o", str(work / "scored"), "--truth",
                    str(truth), *fast])
    _clean(r)
    assert {p for _, _, p in r.accesses} == {str(truth)}
    assert (work / "scored" / "metrics.json").is_file()


@needs_mediapipe
def test_template_makes_its_inputs_and_reads_no_truth(tmp_path):
    """A T-pose set of 8 cameras at 512 px (the template tests' size): the photos keyed, their
    keypoints detected, the subject built, and nothing read from ``ground_truth/``."""
    tpose = tmp_path / "tpose"
    sim = run_audited([sys.executable, "-m", "rig.cli.main", "sim", "tpose", str(tpose),
                       "--cameras", "8", "--size", "512", "--workers", "1"])
    assert sim.returncode == 0, sim.stderr
    shutil.copyfile(tpose / "ground_truth" / "calibration.yaml", tmp_path / "calibration.yaml")
    r = run_studio(["template", str(tpose), "--calibration", str(tmp_path / "calibration.yaml"),
                    "-o", str(tmp_path / "S"), "--vertices", "1500", "--graph-nodes", "100",
                    "--no-colmap"])
    _clean(r)
    assert "no --masks: keyed" in r.stdout and "no --keypoints: detected" in r.stdout
    assert (tmp_path / "S" / "subject.yaml").is_file()
    assert (tmp_path / "S_inputs" / "keypoints.npz").is_file()


# ---------------------------------------------------------------------- the whole demo
@pytest.mark.slow
def test_demo_quick_reads_no_truth(tmp_path):
    """Every command of ``studio demo --quick`` (about 5 minutes on 2 cores), in order, each on
    the previous ones' outputs: none but the ``sim`` commands touches ``ground_truth/`` except
    through ``--truth``."""
    steps = demo_steps(tmp_path / "demo", 14, True, 0, _available())
    (tmp_path / "demo").mkdir()
    write_train_settings(tmp_path / "demo", True)  # as `studio demo` does before its steps
    bad = []
    for argv in steps:
        r = run_studio(argv)
        assert r.returncode == 0, f"studio {' '.join(argv)}: {r.stderr[-3000:]}"
        if argv[0] != "sim" and r.truth_reads():
            bad.append(r.describe())
    assert not bad, "\n".join(bad)
