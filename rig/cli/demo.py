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
    if calibrated and {"dataset", "train"} <= have:
        steps += _model_steps(out, quick, seed, have, truth_rig)
    if "record" in have:
        # the simulated studio's configuration names its true calibration: the recording
        # stores the estimated one, as a studio would after `studio calibrate`
        steps.append(["record", str(out / "studio.yaml"), "--session", str(out / "recording"),
                      "--frames", "100"]
                     + (["--calibration", str(out / "calibration.yaml")] if calibrated else []))
    return steps


HELD_OUT_CAMERA = "cam05"
"""The camera of the held-out monocular take: never a network input in training."""


def train_settings(quick: bool) -> dict:
    """The demo's training overrides of the ``small`` profile (docs/training.md): the held-out
    camera, and for ``--quick`` a shorter schedule."""
    cfg: dict = {"profile": "small", "validation_camera": HELD_OUT_CAMERA}
    if quick:
        cfg["posenet"] = {"batch_size": 8, "stages": [
            {"iterations": 120, "learning_rate": 1e-3, "w_keypoints": 0.01,
             "limit_schedule": [[0.0, 1.0], [1.0 / 3.0, 0.1], [0.5, 0.0]]},
            {"iterations": 40, "learning_rate": 2e-4, "w_keypoints": 1e-4},
            {"iterations": 40, "learning_rate": 1e-4, "w_keypoints": 1e-5}]}
        # DefNet keeps the profile's (the paper's) learning rate: at 1e-4 it learned one
        # large deformation for every frame (docs/training.md "DefNet, diagnosed")
        cfg["defnet"] = {"iterations": 60, "batch_size": 4}
        cfg.update(validation_every=100, checkpoint_every=50)
    return cfg


def _model_steps(out: Path, quick: bool, seed: int, have: set[str], truth_rig: str
                 ) -> list[list[str]]:
    """Train on the session, then deploy on a held-out monocular take: another motion, another
    look (paint, light, lens) and a camera whose views were never a training input."""
    frames = "8" if quick else "24"
    heldout, cam = out / "heldout", HELD_OUT_CAMERA
    cal = str(out / "calibration.yaml")
    steps = [["train", str(out / "dataset"), "-o", str(out / "model"), "--config",
              str(out / "train.yaml"), "--device", "cpu", "--force", "--truth",
              str(out / "session" / "ground_truth" / "motion.npz")],
             # the same seed draws the same subject; the motion and the look differ
             ["sim", "session", str(heldout), "--rig", truth_rig, "--frames", frames, "--motion",
              "kick", "--look", "other", "--size", "1024", "--seed", str(seed), "--force"]]
    if "infer" not in have:
        return steps
    mono = [str(heldout), "--camera", cam, "--calibration", cal, "--key"]
    steps += [["infer", str(out / "model"), *mono, "-o", str(out / "result_posenet"),
               "--posenet-only", "--device", "cpu", "--force"],
              ["infer", str(out / "model"), *mono, "-o", str(out / "result"), "--device", "cpu",
               "--force"]]
    rows = [str(out / "result_posenet"), str(out / "result")]
    labels = ["PoseNet", "PoseNet + DefNet"]
    if "finetune" in have:
        steps += [["finetune", str(out / "model"), *mono, "-o", str(out / "model_finetuned"),
                   "--profile", "small", "--device", "cpu", "--force"],
                  ["infer", str(out / "model_finetuned"), *mono, "-o",
                   str(out / "result_finetuned"), "--device", "cpu", "--force"]]
        rows.append(str(out / "result_finetuned"))
        labels.append("PoseNet + DefNet, fine-tuned")
    if "export" in have:
        best = rows[-1]
        steps += [["export", best, "--to", "gltf", "-o", str(out / "export")],
                  ["export", best, "--to", "video", "-o", str(out / "export")]]
    if "eval" in have:
        steps.append(["eval", *rows, "--truth", str(heldout / "ground_truth"), "-o",
                      str(out / "eval"), *[a for lab in labels for a in ("--label", lab)],
                      "--pose-every", "1", "--iou-every", "1"])
    return steps


def stage_name(argv: list[str]) -> str:
    """The stage a command line belongs to: ``sim session``, ``rig show``, or the command."""
    return " ".join(argv[:2]) if argv[0] in ("sim", "rig") and len(argv) > 1 else argv[0]


def write_train_settings(out: Path, quick: bool) -> Path:
    """``OUT/train.yaml``: the demo's overrides of the small training profile."""
    import yaml

    from rig.fileio import atomic_write_text

    path = out / "train.yaml"
    atomic_write_text(path, "# studio demo's overrides of the small training profile "
                      "(docs/training.md)\n" + yaml.safe_dump(train_settings(quick),
                                                             sort_keys=False))
    return path


@app.callback()
def demo(
    out: Annotated[Path, typer.Option("--out", help="Output folder of the demo.")] = Path("out/demo"),
    cameras: Annotated[int, typer.Option("--cameras", help="Cameras of the simulated studio.")] = 14,
    quick: Annotated[bool, typer.Option("--quick", help="Fewer frames and training steps.")]
    = False,
    seed: Annotated[int, typer.Option("--seed", help="Seed of the simulated studio.")] = 0,
    until: Annotated[str | None, typer.Option("--until", help="Stop after the first stage of "
                                              "this name (e.g. dataset, train, 'sim session')."
                                              )] = None,
    start: Annotated[str | None, typer.Option("--from", help="Start at the first stage of this "
                                              "name, on the outputs earlier runs left in OUT."
                                              )] = None,
) -> None:
    """Simulate a studio, calibrate it, render a session of the clothed subject, build the
    training data and the character, train the model, deploy it on a held-out monocular take,
    evaluate it, and write OUT/report.html; every stage runs through the same ``studio``
    command a user types."""
    import json
    import shutil

    from rig.errors import ConfigError
    from rig.fileio import atomic_write_text

    have = _available()
    steps = demo_steps(out, cameras, quick, seed, have)
    names = [stage_name(a) for a in steps]
    for opt, name in (("--until", until), ("--from", start)):
        if name is not None and name not in names:
            raise ConfigError(f"{opt} {name!r} is not a stage of the demo (stages: "
                              f"{', '.join(dict.fromkeys(names))})")
    first = names.index(start) if start is not None else 0
    steps = steps[first:names.index(until) + 1 if until is not None else len(steps)]
    if not steps:
        raise ConfigError(f"--from {start!r} comes after --until {until!r}")
    out.mkdir(parents=True, exist_ok=True)
    if any(a[0] == "train" for a in steps):
        write_train_settings(out, quick)
    log: list[tuple[str, float, int]] = []
    # the demo owns its outputs: a rerun replaces the previous recording and the masks (keying
    # resumes by skipping frames whose masks exist, which would keep those of an older session)
    running = {a[0] for a in steps}
    for derived, stage in (("recording", "record"), ("masks", "key")):
        if stage in running:
            shutil.rmtree(out / derived, ignore_errors=True)
    record = []
    for argv in steps:
        code = _run(argv, log)
        record.append({"stage": stage_name(argv), "argv": ["studio", *argv],
                       "seconds": round(log[-1][1], 1), "exit_code": code})
        atomic_write_text(out / "stages.json", json.dumps(
            {"quick": quick, "cameras": cameras, "seed": seed, "stages": record}, indent=1)
            + "\n")
        if code != 0:
            break
    if "report" in have and until is None and all(r["exit_code"] == 0 for r in record):
        _run(["report", str(out), "--truth", str(out / "session" / "ground_truth"), "-o",
              str(out / "report.html")], log)
    typer.secho("\ndemo summary", bold=True)
    for name, secs, code in log:
        typer.echo(f"  {'ok ' if code == 0 else 'FAILED'} studio {name:<22} {secs:7.1f} s")
    typer.echo(f"  {sum(s for _, s, _ in log):.0f} s in all")
    missing = [c for c in ("calibrate", "record", "key", "keypoints", "dataset", "template",
                           "track", "train", "infer", "finetune", "export", "eval", "report")
               if c not in have]
    if missing:
        typer.echo(f"  not yet part of the suite: {', '.join(missing)}")
    typer.echo(f"  outputs under {out}/" + ("  (report: report.html)"
                                            if (out / "report.html").exists() else ""))
    if any(code != 0 for _, _, code in log):
        raise typer.Exit(1)
