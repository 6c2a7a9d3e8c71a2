"""``studio train``: PoseNet and DefNet from a training set (docs/training.md).

The same command runs under torchrun, one process per GPU (or CPU process with gloo):
``torchrun --nproc-per-node N -m deepcap.train DATASET -o MODEL ...``. Thin entry point:
library errors (:class:`rig.errors.StudioError`) reach ``rig.cli.main`` (or
``deepcap.train.__main__``), which prints one line and exits with code 2.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from rig.cli.options import (
    DatasetArgument,
    DatasetSubject,
    Device,
    Threads,
    output_option,
    resolve_device,
    set_torch_threads,
)
from rig.errors import ConfigError


def train(
    dataset: DatasetArgument,
    output: Annotated[Path, output_option("Model folder to write.")],
    config: Annotated[Path | None, typer.Option("--config", help="YAML file overriding the "
                                                "profile's settings (docs/training.md).")] = None,
    profile: Annotated[str | None, typer.Option("--profile", help="paper (the paper's schedule; "
                                                "default on a GPU) or small (minutes on a CPU; "
                                                "default without a GPU).")] = None,
    stage: Annotated[str, typer.Option("--stage", help="posenet, defnet or all.")] = "all",
    device: Device = "auto",
    resume: Annotated[bool, typer.Option("--resume", help="Continue from the newest "
                                         "checkpoint in MODEL/checkpoints.")] = False,
    force: Annotated[bool, typer.Option("--force", help="Start over, deleting the folder's "
                                        "checkpoints, logs and weights.")] = False,
    subject: DatasetSubject = None,
    truth: Annotated[Path | None, typer.Option("--truth", help="motion.npz of true poses, for "
                                               "the validation metrics only.")] = None,
    workers: Annotated[int | None, typer.Option("--workers", help="DataLoader workers per "
                                                "process (default: the config's).")] = None,
    threads: Threads = 0,
    stop_after: Annotated[int | None, typer.Option("--stop-after", help="Stop after this many "
                                                   "steps in all (resume later).")] = None,
) -> None:
    """Train the subject's PoseNet (three stages) and DefNet (PoseNet frozen) with the paper's
    weak multi-view supervision: keypoints of every camera, silhouettes as distance images.
    Writes MODEL/model.yaml, posenet.safetensors, defnet.safetensors, config.yaml, subject/,
    checkpoints/ and logs/ (TensorBoard). An interrupted run continues with --resume."""
    import dataclasses
    import os

    from rich.console import Console
    from rich.progress import (
        BarColumn,
        MofNCompleteColumn,
        Progress,
        TextColumn,
        TimeElapsedColumn,
        TimeRemainingColumn,
    )

    from deepcap.train.config import load_config
    from deepcap.train.trainer import TrainJob
    from deepcap.train.trainer import train as run_training

    if stage not in ("posenet", "defnet", "all"):
        raise ConfigError(f"--stage must be posenet, defnet or all, got {stage!r}")
    device = resolve_device(device)
    if profile is None and config is None:
        profile = "paper" if device.startswith("cuda") else "small"
    set_torch_threads(threads)
    cfg = load_config(config, profile)
    if workers is not None:
        cfg = dataclasses.replace(cfg, workers=workers)
    job = TrainJob(dataset, output, cfg, stage=stage, device=device, resume=resume,  # type: ignore[arg-type]
                   force=force, subject=subject, truth=truth, stop_after=stop_after)
    rank0 = int(os.environ.get("RANK", "0")) == 0
    if rank0:  # what a killed run left half-written: a checkpoint, a log, the weights
        from rig.fileio import remove_temporaries

        remove_temporaries(output, recursive=True)
    console = Console(soft_wrap=True)
    if rank0:
        note = (" (the small CPU profile: a smoke-sized model, not the paper's)"
                if cfg.profile == "small" else "")
        console.print(f"training {dataset} -> {output}: profile {cfg.profile}{note}, "
                      f"{cfg.posenet_network.backbone} at {cfg.posenet_network.input_size_px} px, "
                      f"device {device}, world {os.environ.get('WORLD_SIZE', '1')}")
    with Progress(TextColumn("[progress.description]{task.description}"), BarColumn(),
                  MofNCompleteColumn(), TextColumn("{task.fields[rate]}"), TimeElapsedColumn(),
                  TimeRemainingColumn(), TextColumn("{task.fields[info]}"), console=console,
                  transient=True, disable=not rank0) as bar:
        task = bar.add_task("training", total=None, rate="", info="")

        def on_step(done: int, total: int, phase, rec: dict) -> None:
            info = " ".join(f"{k} {v:.3g}" for k, v in rec["losses"].items())
            bar.update(task, completed=done, total=total, description=phase.name,
                       rate=f"{rec['steps_per_s']:.2f} it/s", info=info)

        manifest = run_training(job, on_step)
    if rank0:
        _print_result(console, output, manifest)


def _print_result(console, output: Path, manifest: dict) -> None:
    """What ``studio train`` says at the end: where it stopped, or the steps, the time and the
    validation metrics of each network."""
    if "stopped_at" in manifest:
        console.print(f"{output}: stopped after step {manifest['stopped_at']}; continue with "
                      f"--resume")
        return
    tr = manifest["training"]
    console.print(f"{output}: trained {tr['steps']} steps in {tr['seconds']:.0f} s "
                  f"({'PoseNet + DefNet' if manifest['networks']['defnet'] else 'PoseNet'})")
    for net, m in (tr["validation"] or {}).items():
        parts = [f"{k} {v:.1f}" for k, v in m.items() if k != "samples"]
        console.print(f"  validation {net} ({int(m['samples'])} held-out samples): "
                      + ", ".join(parts))
