"""``studio demo``: the main job on the simulated studio, stage by stage, through the same
``studio`` commands a user runs. Stages whose commands are not installed are skipped (the demo
grows with the suite); nothing here imports a later stage's package."""

from __future__ import annotations

import shlex
import time
from pathlib import Path
from typing import Annotated

import typer

app = typer.Typer(help="Run the main job on the simulated studio.", invoke_without_command=True)


def _available() -> set[str]:
    from importlib.metadata import entry_points

    return {e.name for e in entry_points(group="studio.commands")}


def _run(argv: list[str], log: list[tuple[str, float, int]]) -> int:
    """Run one ``studio`` command in its own process, as a user would: the stages load native
    libraries (EGL/llvmpipe, COLMAP, torch) that must not share one process."""
    import subprocess
    import sys

    typer.secho("\n$ studio " + " ".join(shlex.quote(a) for a in argv), bold=True)
    t0 = time.perf_counter()
    code = subprocess.run([sys.executable, "-m", "rig.cli.main", *argv], check=False).returncode
    words = argv[:2] if len(argv) > 1 and "/" not in argv[1] and not argv[1].startswith("-") else argv[:1]
    log.append((" ".join(words), time.perf_counter() - t0, code))
    if code != 0:
        typer.secho(f"stage failed with exit code {code}", fg="red", err=True)
    return code


def demo_steps(out: Path, cameras: int, quick: bool, seed: int, have: set[str]
               ) -> list[list[str]]:
    """The demo's ``studio`` command lines, in order, for the installed commands ``have``.

    Every stage takes its input from an earlier stage's output: the estimated calibration, the
    keyed masks, the detected keypoints and the template built from the T-pose photos. The
    simulator's truth (``ground_truth/``) is read by the ``sim`` commands, which write it, and
    otherwise only where a stage scores against it, through ``--truth``
    (tests/rig/test_demo_truth.py checks this)."""
    frames_cal = "30" if quick else "40"
    frames_ses = "10" if quick else "50"
    frames_track = "5" if quick else "20"
    size = "1024"  # the calibration capture's resolution: every later stage uses that calibration
    truth_rig = str(out / "calibration_capture" / "ground_truth" / "calibration.yaml")
    steps: list[list[str]] = [
        ["sim", "rig", str(out / "studio.yaml"), "--cameras", str(cameras), "--seed", str(seed),
         "--force"],
        ["sim", "calibration", str(out / "calibration_capture"), "--cameras", str(cameras),
         "--frames", frames_cal, "--seed", str(seed), "--force"],
    ]
    calibrated = "calibrate" in have
    if calibrated:
        steps.append(["calibrate", str(out / "calibration_capture"), "--board",
                      str(out / "calibration_capture" / "board.yaml"), "-o",
                      str(out / "calibration.yaml"), "--report", str(out / "calibration_report.html"),
                      "--floor-frame", "000000", "--truth", truth_rig,
                      "--export", "opencv", "--export", "colmap", "--export", "mrcal", "--force"])
        steps.append(["rig", "show", str(out / "calibration.yaml")])
    # every take is rendered with the calibration capture's studio: one calibration serves all
    steps.append(["sim", "session", str(out / "session"), "--rig", truth_rig, "--frames",
                  frames_ses, "--motion", "dance", "--size", size, "--seed", str(seed), "--force"])
    # training data and the character: the estimated calibration, keyed masks, detected
    # keypoints and the template built from the T-pose photos, as a user's studio would have
    calibration = out / "calibration.yaml"
    session = out / "session"
    if "key" in have:
        steps.append(["key", str(session), "-o", str(out / "masks")])
    if calibrated and "keypoints" in have:
        steps.append(["keypoints", str(session), "--calibration", str(calibration),
                      "--detector", "mediapipe", "--workers", "0", "--truth",
                      str(session / "ground_truth" / "landmarks2d.npz"), "-o",
                      str(out / "keypoints.npz"), "--force"])
    if calibrated and "template" in have:
        steps.append(["sim", "tpose", str(out / "tpose"), "--rig", truth_rig, "--size",
                      size, "--seed", str(seed), "--force"])
        # no --masks / --keypoints: the command keys the photos and detects their keypoints
        steps.append(["template", str(out / "tpose"), "--calibration", str(calibration), "-o",
                      str(out / "subject"), "--force"])
    if calibrated and {"key", "keypoints", "template", "dataset"} <= have:
        steps.append(["dataset", str(session), "--calibration", str(calibration), "--subject",
                      str(out / "subject"), "--masks", str(out / "masks"), "--keypoints",
                      str(out / "keypoints.npz"), "--workers", "0", "-o", str(out / "dataset"),
                      "--overwrite"])
        if "track" in have:
            steps.append(["track", str(out / "dataset"), "-o", str(out / "track"), "--frames",
                          "0:" + frames_track, "--truth",
                          str(session / "ground_truth" / "motion.npz"), "--force"])
    if "record" in have:
        # the simulated studio's configuration names its true calibration: the recording
        # stores the estimated one, as a studio would after `studio calibrate`
        steps.append(["record", str(out / "studio.yaml"), "--session", str(out / "recording"),
                      "--frames", "100"]
                     + (["--calibration", str(out / "calibration.yaml")] if calibrated else []))
    return steps


@app.callback()
def demo(
    out: Annotated[Path, typer.Option("--out", help="Output folder of the demo.")] = Path("out/demo"),
    cameras: Annotated[int, typer.Option("--cameras", help="Cameras of the simulated studio.")] = 14,
    quick: Annotated[bool, typer.Option("--quick", help="Fewer frames.")] = False,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the simulated studio.")] = 0,
) -> None:
    """Simulate a studio, calibrate it, render a session of the clothed subject, and run every
    later stage that is installed, printing what each produced."""
    import shutil

    have = _available()
    out.mkdir(parents=True, exist_ok=True)
    log: list[tuple[str, float, int]] = []
    steps = demo_steps(out, cameras, quick, seed, have)
    # the demo owns its outputs: a rerun replaces the previous recording and the masks (keying
    # resumes by skipping frames whose masks exist, which would keep those of an older session)
    for derived in ("recording", "masks"):
        shutil.rmtree(out / derived, ignore_errors=True)
    for argv in steps:
        if _run(argv, log) != 0:
            break
    typer.secho("\ndemo summary", bold=True)
    for name, secs, code in log:
        typer.echo(f"  {'ok ' if code == 0 else 'FAILED'} studio {name:<22} {secs:7.1f} s")
    missing = [c for c in ("calibrate", "record", "key", "keypoints", "dataset", "template",
                           "track", "train", "infer", "eval") if c not in have]
    if missing:
        typer.echo(f"  not yet part of the suite: {', '.join(missing)}")
    typer.echo(f"  outputs under {out}/")
    if any(code != 0 for _, _, code in log):
        raise typer.Exit(1)
