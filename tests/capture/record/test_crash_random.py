"""Crash tests (issue 17): ``studio record`` on simulated cameras, killed with SIGKILL at seeded
random moments of its life, from the interpreter's start-up to the middle of the take. After
every kill the session must go through ``studio session verify --repair``, ``info`` and
``export``; every frame record that reached the disk is exported (and shows its own trigger
index); frames lost are bounded by the RAM ring: at least every frame the recorder had
reported written is on disk, and at most ``ring slots`` of those it had reported acquired are
not.

Kill moments ("stages"): ``spawn`` (a random time after the process started: imports, opening
the cameras, creating the session), ``manifest`` (just after the part's manifest appeared),
``camera-json`` (just after a random camera's ``camera.json`` appeared), ``first-chunk`` (the
first frames, anchoring) and ``mid-take`` (a random time after a random number of frames).
The default tier runs each stage once (~25 s); ``-m slow`` runs 40 seeded kills of a
14-camera recording and 12 of 640 x 480 frames (torn records). ``-s`` prints the counts
(docs/reliability.md).
"""

from __future__ import annotations

import contextlib
import queue
import signal
import subprocess
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture.session.verify import verify_session
from rig.cli.main import main
from rig.drivers.simulated.hardware import decode_test_pattern
from tests.capture.record.recording import start_recording, status_counts
from tests.capture.simstudio import IMAGE_SIZE, write_studio_yaml
from tests.one_line import one_line_error

STAGES = ("spawn", "manifest", "camera-json", "first-chunk", "mid-take")
RATE_HZ = 100.0
RING_SECONDS = 0.5
RING_SLOTS = max(4, int(np.ceil(RING_SECONDS * RATE_HZ)))  # Recorder._ring_slots
STAGE_TIMEOUT_S = 90.0


@dataclass
class CrashRun:
    """What one kill left and what the session commands made of it."""

    seed: int
    stage: str
    delay_s: float
    nothing_recorded: bool = False
    """Killed before the part's manifest existed: no camera folder, nothing to read."""
    not_started: int = 0
    """Cameras without a stream (killed before their camera.json)."""
    frames_on_disk: int = 0
    """Frame records with pixels the chunks held after the kill (verify's scan)."""
    exported: int = 0
    torn_tails: int = 0
    """Chunks that ended inside a record (the kill came during its writev)."""
    torn_bytes: int = 0
    """Bytes of torn tails ``verify --repair`` cut."""
    index_lag: int = 0
    """Records the chunks held beyond what the indices listed (rebuilt by the repair)."""
    unwritten_max: int = 0
    """Most frames a camera had acquired (last status line) that are not on disk."""
    failures: list[str] = field(default_factory=list)


def _wait(cond: Callable[[], bool], proc: subprocess.Popen, what: str) -> None:
    deadline = time.monotonic() + STAGE_TIMEOUT_S
    while not cond():
        if proc.poll() is not None:
            raise AssertionError(f"the recorder exited ({proc.returncode}) before {what}")
        if time.monotonic() > deadline:
            raise AssertionError(f"no {what} after {STAGE_TIMEOUT_S} s")
        time.sleep(0.001)


def _record_and_kill(folder: Path, seed: int, stage: str, n_cameras: int,
                     image_size: tuple[int, int], frames: tuple[int, int],
                     ) -> tuple[Path, float, dict[str, tuple[int, int]]]:
    """Start ``studio record``, kill it at the stage's random moment; the session folder, the
    random delay and the last status line's (acquired, written) per camera."""
    rng = np.random.default_rng(seed)
    studio = write_studio_yaml(folder / "STUDIO.yaml", n_cameras, rate_hz=RATE_HZ,
                               image_size=list(image_size))
    session = folder / "S"
    proc, lines = start_recording(studio, session, seconds="120", ring_seconds=RING_SECONDS,
                                  stderr=subprocess.DEVNULL)
    last: dict[str, tuple[int, int]] = {}

    def status() -> dict[str, tuple[int, int]]:
        with contextlib.suppress(queue.Empty):
            while True:
                stats = status_counts(lines.get_nowait())
                if len(stats) == n_cameras:
                    last.update(stats)
        return last

    try:
        if stage == "spawn":
            delay = float(rng.uniform(0.0, 3.0))
        elif stage == "manifest":
            _wait((session / "parts" / "h1" / "manifest.json").is_file, proc, "manifest")
            delay = float(rng.uniform(0.0, 0.02))
        elif stage == "camera-json":
            cam = f"cam{int(rng.integers(n_cameras)):02d}"
            _wait((session / "cameras" / cam / "camera.json").is_file, proc, f"{cam}/camera.json")
            delay = float(rng.uniform(0.0, 0.005))
        elif stage == "first-chunk":
            _wait(lambda: any(session.glob("cameras/*/chunk-*.sfr")), proc, "chunk file")
            delay = float(rng.uniform(0.0, 0.2))
        else:
            want = int(rng.integers(*frames))
            _wait(lambda: bool(status()) and min(w for _, w in status().values()) >= want,
                  proc, f"{want} frames written per camera")
            delay = float(rng.uniform(0.0, 1.0))
        time.sleep(delay)
        status()
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    time.sleep(0.05)  # the reader thread's last lines
    return session, delay, dict(status())


def crash_run(folder: Path, seed: int, stage: str, n_cameras: int, capsys, *,
              image_size: tuple[int, int] = IMAGE_SIZE, frames: tuple[int, int] = (20, 300),
              ) -> CrashRun:
    session, delay, last = _record_and_kill(folder, seed, stage, n_cameras, image_size, frames)
    run = CrashRun(seed, stage, round(delay, 4))
    capsys.readouterr()
    if not (session / "parts" / "h1" / "manifest.json").is_file():
        run.nothing_recorded = True
        assert not list(session.glob("cameras/*")), "camera folders without a manifest"
        one_line_error(capsys, main(["session", "verify", str(session)]), str(session))
        return run
    before = verify_session(session)
    assert not [p for p in before.problems if "checksum" in p or "corrupt" in p], before.problems
    on_disk = {}
    for c in before.cameras:
        if c.not_started:
            run.not_started += 1
            continue
        on_disk[c.camera] = c.frames
        assert c.trigger_ranges in ([], [[0, c.frames - 1]]), c  # nothing lost in the middle
        run.torn_tails += c.torn_bytes > 0
        run.torn_bytes += c.torn_bytes
        run.index_lag += max(0, c.records - c.index_records)
        acquired, written = last.get(c.camera, (0, 0))
        pixel_records = c.records - c.host_overflow
        assert pixel_records >= written, (c.camera, pixel_records, last)  # nothing written lost
        assert pixel_records >= acquired - RING_SLOTS, (c.camera, pixel_records, last)
        run.unwritten_max = max(run.unwritten_max, acquired - pixel_records)
    if stage == "mid-take":
        assert run.not_started == 0
    run.frames_on_disk = sum(on_disk.values())
    assert main(["session", "verify", "--repair", str(session)]) == 0, capsys.readouterr()
    assert main(["session", "verify", str(session)]) == 0, capsys.readouterr()
    assert main(["session", "info", str(session)]) == 0, capsys.readouterr()
    out = folder / "png"
    assert main(["session", "export", str(session), "--images", str(out)]) == 0, \
        capsys.readouterr()
    for cam, n in on_disk.items():
        pngs = sorted((out / cam).glob("*.png"))
        assert [p.name for p in pngs] == [f"{ti:06d}.png" for ti in range(n)], cam
        for p in pngs[::17] + pngs[-1:]:
            assert decode_test_pattern(cv2.imread(str(p), cv2.IMREAD_UNCHANGED)) == int(p.stem)
        run.exported += len(pngs)
    capsys.readouterr()
    return run


def crash_runs(tmp_path: Path, capsys, plan: list[tuple[int, str]], n_cameras: int,
               **kw) -> list[CrashRun]:
    runs = []
    for seed, stage in plan:
        folder = tmp_path / f"run{seed:03d}-{stage}"
        folder.mkdir()
        try:
            runs.append(crash_run(folder, seed, stage, n_cameras, capsys, **kw))
        except AssertionError as err:
            runs.append(CrashRun(seed, stage, -1.0, failures=[f"{type(err).__name__}: {err}"]))
    with capsys.disabled():
        print(f"\n{summary(runs, n_cameras, kw.get('image_size', IMAGE_SIZE))}")
    failed = [r for r in runs if r.failures]
    assert not failed, "\n".join(f"seed {r.seed} ({r.stage}): {r.failures}" for r in failed)
    return runs


def summary(runs: list[CrashRun], n_cameras: int, image_size: tuple[int, int]) -> str:
    lines = [f"crash runs: {len(runs)} ({n_cameras} cameras, {image_size[0]}x{image_size[1]} "
             f"Mono8 at {RATE_HZ:g} Hz, ring "
             f"{RING_SLOTS} slots), failures {sum(bool(r.failures) for r in runs)}",
             f"{'stage':<12} {'runs':>4} {'nothing':>7} {'not started':>11} {'on disk':>8} "
             f"{'exported':>8} {'torn tails (bytes)':>18} {'idx lag':>7} {'max unwritten':>13}"]
    for stage in STAGES:
        rs = [r for r in runs if r.stage == stage and not r.failures]
        if rs:
            lines.append(
                f"{stage:<12} {len(rs):>4} {sum(r.nothing_recorded for r in rs):>7} "
                f"{sum(r.not_started for r in rs):>11} {sum(r.frames_on_disk for r in rs):>8} "
                f"{sum(r.exported for r in rs):>8} "
                f"{f'{sum(r.torn_tails for r in rs)} ({sum(r.torn_bytes for r in rs)})':>18} "
                f"{sum(r.index_lag for r in rs):>7} {max(r.unwritten_max for r in rs):>13}")
    return "\n".join(lines)


def test_killed_at_every_stage_nothing_on_disk_is_lost(tmp_path, capsys):
    runs = crash_runs(tmp_path, capsys, list(enumerate(STAGES)), n_cameras=4)
    assert all(r.exported == r.frames_on_disk for r in runs)
    assert sum(r.frames_on_disk for r in runs) > 0


@pytest.mark.slow
def test_killed_at_random_moments_14_cameras(tmp_path, capsys):
    plan = [(100 + i, STAGES[i % len(STAGES)]) for i in range(40)]
    runs = crash_runs(tmp_path, capsys, plan, n_cameras=14)
    assert all(r.exported == r.frames_on_disk for r in runs)


@pytest.mark.slow
def test_killed_inside_large_writes(tmp_path, capsys):
    """640 x 480 frames (307 KB records, batches of several MB): kills land inside a record's
    writev and leave torn tails for the repair to cut."""
    plan = [(200 + i, ("first-chunk", "mid-take")[i % 2]) for i in range(12)]
    runs = crash_runs(tmp_path, capsys, plan, n_cameras=4, image_size=(640, 480),
                      frames=(20, 120))
    assert all(r.exported == r.frames_on_disk for r in runs)
