"""Crash-and-rerun equality (issue 17) for the long jobs other than recording: ``studio
dataset``, ``key``, ``track``, ``calibrate`` and ``train``, each on a small simulated input, are
killed with SIGKILL part-way and run again (``train`` with ``--resume``, the others as they
were); the result must equal an uninterrupted run's, bit for bit.

Every job here is deterministic on the CPU with one thread per library (``OMP_NUM_THREADS=1``,
``--threads 1``, ``--workers 1``): its outputs are compared array by array and byte by byte,
less the fields that hold a wall-clock time (``created_utc``, ``seconds``, ``steps_per_s``,
"took 1.9 s" in the calibration report) and the TensorBoard event files (one per process, by
design; the JSON-lines logs hold the same numbers and are compared).

The kills (tests/crashkill.py): just before a chosen file-system change under the output folder
(the reference run lists them: new folders, files opened for writing, renames, removals), or
at a wall-clock moment once the output folder exists. After each kill:

- no half-written file is visible: every file whose path has no hidden (dot) component is
  either the uninterrupted run's file, complete (a log being appended: a prefix of whole
  lines), or one the job reads back (a training checkpoint the finished run pruned);
- the rerun exits 0 (or, for a job killed after it had finished and that refuses to overwrite
  its result, 2 with its one-line message), leaves no temporary, and its output folder, hidden
  files included, equals the uninterrupted run's.

The default tier kills ``dataset``, ``key`` and ``calibrate`` once each, just before the middle
one of their commits (renames): some work is on disk, one complete file is not yet renamed;
the rerun must not redo the committed work. ``-m slow`` does the same for ``track`` and
``train`` (20-30 s a run here) and kills every job at 8 seeded changes and at 4 seeded
moments; ``-s`` prints the counts (docs/reliability.md).
"""

from __future__ import annotations

import fnmatch
import signal
from collections import Counter
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np
import pytest

from tests.crashkill import (
    LINGER_S,
    Run,
    canonical,
    compare_trees,
    differences,
    drops_for,
    files,
    hidden,
    matches,
    run,
    run_killed_after,
    run_parent_killed,
    temporaries,
)

SEED = 17
SLOW_EVENT_KILLS = 8
SLOW_TIMED_KILLS = 4
REDONE_COMMITS = 3
"""Commits a rerun may make again: its settings record (track, calibrate), the logs it trims
(train: two)."""


@dataclass
class Job:
    """A command, what of its output is volatile, and how it is rerun."""

    name: str
    argv: Callable[[Path], list]
    """The command line, writing into the folder given."""
    rerun: tuple[str, ...] = ()
    """Added to the command line when it is run again."""
    volatile: dict[str, tuple[str, ...]] = field(default_factory=dict)
    """Path pattern -> keys (tests/crashkill.canonical) that hold a time."""
    skip: tuple[str, ...] = ()
    """Path patterns not compared."""
    growing: tuple[str, ...] = ()
    """Logs appended while the job runs: a kill leaves a prefix of their lines."""
    extra_ok: Callable[[str, Path], str | None] | None = None
    """For a visible file the finished run does not have: None if it reads back as the job's
    own, else what is wrong."""
    done: str = ""
    """The file the job writes last."""
    refuses_when_done: str | None = None
    """The one-line message of a rerun of a finished job, if it refuses (exit 2)."""
    kill_commit: Callable[[list[tuple[int, str, str]]], int] | None = None
    """The change the default tier kills at (default: the middle commit)."""


@dataclass
class Outcome:
    """What one kill and rerun did."""

    killed_at: str
    kind: str
    """The change killed at (``open``, ``os.rename``, ...), or ``timed``."""
    visible: int
    """Visible files the kill left."""
    rerun: str
    redone: int | None
    """Renames (commits) of the rerun beyond those the killed run had not made: the work it did
    again (a few bookkeeping files; None for timed kills, whose changes are not listed)."""


# ----------------------------------------------------------------------------- inputs
@pytest.fixture(scope="module")
def inputs(tmp_path_factory) -> dict[str, Path]:
    """The small simulated session (4 cameras x 6 frames, 256 px) and its truth keypoints (1 px
    noise, seeded)."""
    from capture.keypoints.truth import TruthNoise, truth_detector
    from rig.formats.keypoints import write_keypoints
    from tests.capture.keypoints.simsession import small_session

    session = small_session(tmp_path_factory)
    root = tmp_path_factory.mktemp("rerun-inputs")
    kp = truth_detector(session, TruthNoise(noise_px=1.0, confidence_range=(0.8, 1.0)),
                        rng=np.random.default_rng(0))
    write_keypoints(root / "kp.npz", kp)
    return {"session": session, "keypoints": root / "kp.npz", "root": root}


@pytest.fixture(scope="module")
def training_set(inputs) -> dict[str, Path]:
    """The training set built from ``inputs`` and a tiny training config (every phase in a few
    steps)."""
    from capture.dataset.build import DatasetConfig, build_dataset
    from rig.formats.keypoints import read_keypoints
    from rig.formats.studio import read_calibration
    from rig.formats.yamlio import dump_yaml
    from tests.deepcap.train.conftest import tiny_config

    gt, root = inputs["session"] / "ground_truth", inputs["root"]
    build_dataset(inputs["session"], read_calibration(gt / "calibration.yaml"),
                  read_keypoints(inputs["keypoints"]), gt / "masks", gt / "subject",
                  root / "dataset", DatasetConfig(frames_per_shard=3), workers=1,
                  progress=False)
    (root / "train.yaml").write_text(dump_yaml(tiny_config().to_dict()), encoding="utf-8")
    return {**inputs, "dataset": root / "dataset", "train_config": root / "train.yaml"}


@pytest.fixture(scope="module")
def capture(tmp_path_factory) -> Path:
    from tests.calibrate.conftest import render_capture

    return render_capture(tmp_path_factory.mktemp("rerun-cal") / "capture", 512)


@pytest.fixture(scope="module")
def video_capture(capture, tmp_path_factory) -> Path:
    """``capture`` as videos CAPTURE/<camera>.mp4 (lossless luma, each frame once: every frame
    set has the board moved, all 20 are detected), with its board.yaml."""
    pytest.importorskip("av")
    from tests.calibrate.test_video_input import capture_frames, write_video

    root = tmp_path_factory.mktemp("rerun-video") / "capture"
    root.mkdir()
    for cam in sorted(p.name for p in capture.iterdir() if p.is_dir() and p.name != "ground_truth"):
        write_video(root / f"{cam}.mp4", capture_frames(capture, cam))
    (root.parent / "board.yaml").write_bytes((capture / "board.yaml").read_bytes())
    return root


@pytest.fixture(scope="module")
def takes(capture, tmp_path_factory) -> Path:
    """One intrinsic take per camera of ``capture`` (12 images each, seed 5)."""
    from rig.boards import read_board
    from rig.formats.studio import read_calibration
    from rig.sim.intrinsic_takes import IntrinsicTakeConfig, simulate_intrinsic_takes

    root = tmp_path_factory.mktemp("rerun-takes") / "takes"
    simulate_intrinsic_takes(root, read_calibration(capture / "ground_truth" / "calibration.yaml"),
                             read_board(capture / "board.yaml"), IntrinsicTakeConfig(n_frames=12),
                             np.random.default_rng(5))
    return root


def _checkpoint_reads(rel: str, path: Path) -> str | None:
    if not matches(rel, ("checkpoints/step_*.safetensors",)):
        return "not in an uninterrupted run's output"
    from safetensors.torch import load_file

    from deepcap.train.checkpoint import read_checkpoint_meta

    try:
        read_checkpoint_meta(path)
        load_file(str(path))
    except Exception as err:  # noqa: BLE001 - any failure is the finding
        return f"a checkpoint that does not read back: {err}"
    return None


def chunk_commits(events: list[tuple[int, str, str]]) -> list[int]:
    """The change indices of the commits of calibrate's saved detections."""
    return [k for k, event, path in events if event in ("os.rename", "os.replace")
            and fnmatch.fnmatch(Path(path).name, "detections-*.npz")]


def middle_chunk(events: list[tuple[int, str, str]]) -> int:
    """The middle commit of calibrate's saved detections (the video capture's 120 frames: 4
    chunks of at most 32): one chunk complete, not yet renamed, those before it saved."""
    chunks = chunk_commits(events)
    assert len(chunks) == 4, f"the video capture's detections in {len(chunks)} chunks, not 4"
    return chunks[len(chunks) // 2]


def third_take_chunk(events: list[tuple[int, str, str]]) -> int:
    """The third intrinsic take's chunk: each of the 6 takes (12 images) is saved as one
    chunk before the capture's 120 images (4 chunks) are detected."""
    chunks = chunk_commits(events)
    assert len(chunks) == 6 + 4, f"{len(chunks)} chunks of detections, not 6 takes + 4"
    return chunks[2]


def make_job(name: str, inputs: dict[str, Path], capture: Path | None = None,
             takes: Path | None = None) -> Job:
    s = inputs["session"]
    gt = s / "ground_truth"
    if name == "dataset":
        return Job(name, lambda out: [
            "dataset", s, "-o", out, "--calibration", gt / "calibration.yaml", "--subject",
            gt / "subject", "--masks", gt / "masks", "--keypoints", inputs["keypoints"],
            "--frames-per-shard", "1", "--workers", "1"],
            volatile={"dataset.yaml": ("created_utc",)}, done="dataset.yaml")
    if name == "key":
        return Job(name, lambda out: ["key", s, "-o", out, "--workers", "1", "--soft", "--dt"],
                   volatile={"key.json": ("keyed", "skipped")}, done="key.json")
    if name == "track":
        return Job(name, lambda out: [
            "track", inputs["dataset"], "-o", out, "--frames", "0:4", "--iterations", "5",
            "--first-iterations", "20", "--checkpoint-every", "1", "--device", "cpu",
            "--threads", "1"],
            volatile={"track.npz": ("seconds",), "track.yaml": ("residuals.seconds_per_frame",)},
            done="track.yaml", refuses_when_done="already holds a tracking result")
    if name == "calibrate":
        assert capture is not None
        return Job(name, lambda out: [
            "calibrate", capture, "--board", capture / "board.yaml", "-o",
            out / "calibration.yaml", "--report", out / "report.html", "--export", "opencv",
            "--workers", "1"],
            volatile={"report.html": (r"re:took [0-9.]+ s",)}, done="report.html",
            refuses_when_done="already exists; pass --force")
    if name in ("calibrate-video", "calibrate-takes"):
        # the video capture, or the image capture with per-camera intrinsic takes (detected
        # first: the kill falls among the takes' chunks)
        assert capture is not None
        board = capture.parent / "board.yaml" if name == "calibrate-video" else \
            capture / "board.yaml"
        extra = ["--intrinsic-capture", takes] if name == "calibrate-takes" else []
        return Job(name, lambda out: [
            "calibrate", capture, "--board", board, "-o", out / "calibration.yaml",
            "--report", out / "report.html", "--workers", "1", *extra],
            volatile={"report.html": (r"re:took [0-9.]+ s",)}, done="report.html",
            refuses_when_done="already exists; pass --force",
            kill_commit=middle_chunk if name == "calibrate-video" else third_take_chunk)
    if name.endswith("-workers"):  # the same job with 2 worker processes
        job = make_job(name.removesuffix("-workers"), inputs, capture, takes)
        base = job.argv
        job.name = name
        job.argv = lambda out: [*base(out)[:base(out).index("--workers")], "--workers", "2",
                                *base(out)[base(out).index("--workers") + 2:]]
        if name == "calibrate-workers":  # the second of 4 chunks: the workers still detect
            job.kill_commit = lambda events: chunk_commits(events)[1]
        return job
    if name == "train":
        return Job(name, lambda out: [
            "train", inputs["dataset"], "-o", out, "--config", inputs["train_config"],
            "--device", "cpu", "--threads", "1"], rerun=("--resume",),
            volatile={"model.yaml": ("created_utc", "training.seconds"),
                      "logs/train_log.jsonl": ("*.steps_per_s",)},
            skip=("logs/events.out.tfevents.*",), growing=("logs/*.jsonl",),
            extra_ok=_checkpoint_reads, done="model.yaml")
    raise ValueError(name)


_REFERENCES: dict[str, tuple[Run, Path]] = {}


def reference(job: Job, tmp_path_factory) -> tuple[Run, Path]:
    """The uninterrupted run (once per job), with the list of its changes."""
    if job.name not in _REFERENCES:
        out = tmp_path_factory.mktemp(f"rerun-{job.name}") / "ref"
        r = run(job.argv(out), root=out)
        assert r.returncode == 0, r.describe()
        assert r.events, f"studio {job.name} changed nothing under {out}"
        _REFERENCES[job.name] = (r, out)
    return _REFERENCES[job.name]


# ------------------------------------------------------------------------------ checks
def left_behind(job: Job, out: Path, ref_out: Path) -> list[str]:
    """Visible files of a killed run that are not complete files of the job's output."""
    want = files(ref_out)
    problems = []
    for rel, path in files(out).items():
        if hidden(rel) or matches(rel, job.skip):
            continue
        if rel not in want:
            why = job.extra_ok(rel, path) if job.extra_ok else "not in an uninterrupted run's output"
            if why:
                problems.append(f"{rel}: {why}")
            continue
        drop = drops_for(rel, job.volatile)
        try:
            got = canonical(path, drop)
        except Exception as err:  # noqa: BLE001 - a torn file is the finding
            problems.append(f"{rel}: does not read ({type(err).__name__}: {err})")
            continue
        ref = canonical(want[rel], drop)
        if matches(rel, job.growing):
            if not isinstance(got, list) or got != ref[:len(got)]:
                problems.append(f"{rel}: not a prefix of the finished log")
        else:
            problems += [f"{rel}{d} (half-written?)" for d in differences(got, ref)]
    return problems


def kill_and_rerun(job: Job, ref: tuple[Run, Path], case: Path, *, kill_at: int | None = None,
                   delay_s: float | None = None) -> Outcome:
    """Kill ``job`` (at change ``kill_at`` or after ``delay_s``), check what it left, rerun it
    and compare with the reference; returns what happened."""
    ref_run, ref_out = ref
    out = case / "out"
    # the folder above exists, as the reference's does: the command's first mkdir is then one
    # change, as there (a missing parent makes it two, and every kill one change early)
    case.mkdir(parents=True, exist_ok=True)
    committed = None
    if kill_at is not None:
        k = run(job.argv(out), root=out, kill_at=kill_at)
        committed = len(renames(k.events))
        assert k.returncode == -signal.SIGKILL and k.killed, k.describe()
        _, want_event, want_path = ref_run.events[kill_at]
        assert (k.killed[0], _shown(k.killed[1], out)) == (want_event, _shown(want_path, ref_out)), \
            f"killed at {k.killed}, not at the reference's change {kill_at}: {want_event} {want_path}"
        at = f"{k.killed[0]} {Path(k.killed[1]).relative_to(out.parent).as_posix()}"
    else:
        k = run_killed_after(job.argv(out), delay_s, started=out)
        assert k.returncode in (0, -signal.SIGKILL), k.describe()
        at = f"{delay_s:.2f} s" + (" (had finished)" if k.returncode == 0 else "")
    problems = left_behind(job, out, ref_out)
    assert not problems, f"studio {job.name} killed at {at} left: {problems}"
    visible = sum(not hidden(r) for r in files(out))
    finished = (out / job.done).is_file()
    again = run(job.argv(out) + list(job.rerun), root=out)
    refused = (again.returncode == 2 and job.refuses_when_done is not None and finished
               and job.refuses_when_done in again.stderr and "Traceback" not in again.stderr)
    assert again.returncode == 0 or refused, f"killed at {at}; rerun: {again.describe()}"
    assert not temporaries(out), f"killed at {at}: temporaries after the rerun: {temporaries(out)}"
    diffs = compare_trees(out, ref_out, volatile=job.volatile, skip=job.skip)
    assert not diffs, f"studio {job.name} killed at {at}, rerun: differs from the " \
                      f"uninterrupted run: {diffs[:12]}"
    redone = (None if committed is None else
              len(renames(again.events)) - (len(renames(ref_run.events)) - committed))
    return Outcome(at, k.killed[0] if k.killed else "timed", visible,
                   "refused (finished)" if refused else "resumed", redone)


def _shown(path: str, root: Path) -> str:
    """A changed path relative to its output folder, temporaries (random names) as
    ``<temporary>`` and TensorBoard's event files (named for the time, host and process) as
    ``<events>``."""
    from rig.fileio import is_temporary

    def name(c: str) -> str:
        if is_temporary(c) or ".tmp" in c:
            return "<temporary>"
        return "<events>" if c.startswith("events.out.tfevents.") else c

    rel = Path(path).relative_to(root).parts if Path(path) != root else (".",)
    return "/".join(name(c) for c in rel)


def renames(events: list[tuple[int, str, str]]) -> list[int]:
    """The indices of the renames (an atomic write's commit) among a run's changes."""
    return [k for k, event, _ in events if event in ("os.rename", "os.replace")]


def middle_commit(events: list[tuple[int, str, str]]) -> int:
    """The change index of the middle rename of a run."""
    commits = renames(events)
    assert commits, "the job renamed nothing: it does not write atomically"
    return commits[len(commits) // 2]


def report(job: Job, ref: Run, outcomes: list[Outcome]) -> None:
    kinds = Counter(o.kind for o in outcomes)
    print(f"\n{job.name}: reference {len(ref.events)} changes, {len(renames(ref.events))} "
          f"commits, {ref.seconds:.1f} s ({ref.active_s:.1f} s writing); {len(outcomes)} kills ({dict(kinds)}), reruns: "
          f"{dict(Counter(o.rerun for o in outcomes))}, all equal to the uninterrupted run")
    for o in outcomes:
        print(f"  killed at {o.killed_at}: {o.visible} visible files, {o.rerun}"
              + ("" if o.redone is None else f", {o.redone} commits redone"))


JOBS = ("dataset", "key", "track", "calibrate", "calibrate-video", "calibrate-takes", "train")


def _job(name: str, request) -> Job:
    inputs = request.getfixturevalue("training_set" if name in ("track", "train") else "inputs")
    cap = {"calibrate": "capture", "calibrate-takes": "capture", "calibrate-workers": "capture",
           "calibrate-video": "video_capture"}.get(name)
    takes = request.getfixturevalue("takes") if name == "calibrate-takes" else None
    return make_job(name, inputs, request.getfixturevalue(cap) if cap else None, takes)


# ------------------------------------------------------------------------------- tests
# track and train take 20-30 s a run on this 2-core machine: their single kill is slow-tier too
# (their in-process resume tests, tests/deepcap/track and tests/deepcap/train, are default-tier)
@pytest.mark.parametrize("name", [n if n not in ("track", "train") else
                                  pytest.param(n, marks=pytest.mark.slow) for n in JOBS])
def test_killed_before_its_middle_commit_a_rerun_equals_an_uninterrupted_run(
        name, request, tmp_path, tmp_path_factory):
    job = _job(name, request)
    ref = reference(job, tmp_path_factory)
    outcome = kill_and_rerun(job, ref, tmp_path,
                             kill_at=(job.kill_commit or middle_commit)(ref[0].events))
    assert outcome.rerun == "resumed"
    # it continued from the killed run's work: only bookkeeping files are written again
    assert outcome.redone is not None and outcome.redone <= REDONE_COMMITS, outcome


@pytest.mark.slow
@pytest.mark.parametrize("name", JOBS)
def test_killed_anywhere_a_rerun_equals_an_uninterrupted_run(name, request, tmp_path,
                                                              tmp_path_factory):
    job = _job(name, request)
    ref = reference(job, tmp_path_factory)
    rng = np.random.default_rng([SEED, JOBS.index(name)])
    n = len(ref[0].events)
    points = sorted(rng.choice(n, size=min(n, SLOW_EVENT_KILLS), replace=False).tolist())
    # after the output folder appeared, within the time the reference spent writing
    delays = np.sort(rng.uniform(0.0, 1.0, SLOW_TIMED_KILLS)) * ref[0].active_s
    outcomes = [kill_and_rerun(job, ref, tmp_path / f"at{k}", kill_at=k) for k in points]
    outcomes += [kill_and_rerun(job, ref, tmp_path / f"t{i}", delay_s=float(d))
                 for i, d in enumerate(delays)]
    report(job, ref[0], outcomes)


def after_the_last_file(job: Job, events: list[tuple[int, str, str]]) -> list[int]:
    """The changes after the commit of the job's last file (``job.done``): its clean-up (track
    removes its partial files, calibrate its saved detections), where a kill leaves a complete
    result beside the leftovers."""
    last = [k for k, event, path in events if event in ("os.rename", "os.replace")
            and Path(path).name == job.done]
    assert last, f"studio {job.name} never committed {job.done}"
    return [k for k, _, _ in events if k > last[-1]]


@pytest.mark.slow
@pytest.mark.parametrize("name", JOBS)
def test_killed_after_its_last_file_a_rerun_equals_an_uninterrupted_run(
        name, request, tmp_path, tmp_path_factory):
    """Every change after the last file (the milliseconds a seeded sample seldom hits): a
    kill there leaves a finished result and the job's leftovers; the rerun clears them.
    (``track``'s in-process variant is default-tier: tests/deepcap/track/test_cli.py.)"""
    job = _job(name, request)
    ref = reference(job, tmp_path_factory)
    points = after_the_last_file(job, ref[0].events)
    outcomes = [kill_and_rerun(job, ref, tmp_path / f"at{k}", kill_at=k) for k in points]
    report(job, ref[0], outcomes)


# ------------------------------------------------------------------ several processes
def _first_output(job: Job, out: Path) -> Callable[[], bool]:
    """The moment to kill the parent of a job with workers: its workers' first result is on
    disk (dataset: a shard the workers wrote; key: a PNG), while they work on the next."""
    pattern = {"dataset-workers": "shards/shard_*/shard.json",
               "key-workers": "*/*.png"}[job.name]
    return lambda: any(out.glob(pattern))


def kill_parent_and_rerun(job: Job, ref: tuple[Run, Path], case: Path) -> Outcome:
    """SIGKILL the parent of ``job`` alone while its workers run (at its middle commit, the
    hook told to spare the workers; for jobs whose workers write the files, once the first is
    there), then as :func:`kill_and_rerun`: no half-written visible file, the rerun equals
    the uninterrupted run. And the workers end with their parent (rig.workers): none is left
    writing into the folder while the rerun runs."""
    ref_run, ref_out = ref
    out = case / "out"
    case.mkdir(parents=True, exist_ok=True)
    if job.name in ("dataset-workers", "key-workers"):  # the workers write: timed
        k = run_parent_killed(job.argv(out), _first_output(job, out))
        at = "first output"
    else:
        at_k = (job.kill_commit or middle_commit)(ref_run.events)
        k = run(job.argv(out), root=out, kill_at=at_k, parent_only=True)
        at = f"{k.killed[0]} {Path(k.killed[1]).name}" if k.killed else "?"
    assert k.returncode == -signal.SIGKILL, k.describe()
    problems = left_behind(job, out, ref_out)
    assert not problems, f"studio {job.name}, parent killed at {at}, left: {problems}"
    visible = sum(not hidden(r) for r in files(out))
    again = run(job.argv(out) + list(job.rerun), root=out)
    assert again.returncode == 0, f"parent killed at {at}; rerun: {again.describe()}"
    assert not temporaries(out), temporaries(out)
    diffs = compare_trees(out, ref_out, volatile=job.volatile, skip=job.skip)
    assert not diffs, f"studio {job.name}, parent killed at {at}, rerun: differs from the " \
                      f"uninterrupted run: {diffs[:12]}"
    # checked last (reap_group killed them before the rerun): the folder is checked either way
    assert not k.orphans, f"studio {job.name}: {len(k.orphans)} processes outlived their " \
                          f"killed parent by {LINGER_S} s: {k.orphans}"
    return Outcome(at, "parent", visible, "resumed", None)


WORKER_JOBS = ("dataset-workers", "calibrate-workers", "key-workers")


@pytest.mark.parametrize("name", [
    "dataset-workers", pytest.param("calibrate-workers", marks=pytest.mark.slow),
    pytest.param("key-workers", marks=pytest.mark.slow)])
def test_parent_killed_while_workers_run_a_rerun_equals_an_uninterrupted_run(
        name, request, tmp_path, tmp_path_factory):
    job = _job(name, request)
    ref = reference(job, tmp_path_factory)
    report(job, ref[0], [kill_parent_and_rerun(job, ref, tmp_path)])


def test_the_kill_hook_kills_where_it_is_told(tmp_path):
    """The hook itself: the reference run lists its changes; a kill at change k leaves exactly
    the changes before it (a bad hook would make every test above pass vacuously)."""
    out = tmp_path / "out"
    argv = ["rig", "convert", "--help"]
    assert run(argv, root=out).returncode == 0  # no change under out: nothing listed
    from rig.drivers.simulated.studio_rig import StudioRigConfig, make_studio_rig
    from rig.formats.studio import write_calibration

    rig_file = tmp_path / "rig.yaml"
    write_calibration(make_studio_rig(StudioRigConfig(n_cameras=3),
                                      rng=np.random.default_rng(SEED)), rig_file)
    def argv(folder: Path) -> list:
        return ["rig", "convert", rig_file, "--to", "opencv", "-o", folder / "rig.opencv.yml"]

    ref = run(argv(out), root=out)
    assert ref.returncode == 0 and (out / "rig.opencv.yml").is_file(), ref.describe()
    renames = [k for k, e, p in ref.events if e in ("os.rename", "os.replace")
               and p.endswith("rig.opencv.yml")]
    assert renames, ref.events
    other = tmp_path / "killed"
    k = run(argv(other), root=other, kill_at=renames[-1])
    assert k.returncode == -signal.SIGKILL and k.killed[0] in ("os.rename", "os.replace")
    assert [e for _, e, _ in k.events] == [e for _, e, _ in ref.events[:renames[-1]]]
    assert not (other / "rig.opencv.yml").exists()
    assert temporaries(other)  # the complete temporary, not renamed
