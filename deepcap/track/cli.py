"""``studio track``: the multi-view baseline tracker on a training set (docs/tracking.md).

Thin entry point: library errors (:class:`rig.errors.StudioError`) reach ``rig.cli.main``, which
prints one line and exits with code 2.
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
    frame_range,
    output_option,
    resolve_device,
    set_torch_threads,
)
from rig.errors import ConfigError


def track(
    dataset: DatasetArgument,
    output: Annotated[Path, output_option("Result folder to write.")],
    subject: DatasetSubject = None,
    truth: Annotated[Path | None, typer.Option("--truth", help="motion.npz of true poses "
                                               "(the simulator's SESSION/ground_truth/"
                                               "motion.npz): write metrics.json (none "
                                               "without).")] = None,
    frames: Annotated[str | None, typer.Option("--frames", help="FIRST:STOP trigger indices "
                                               "to track (STOP excluded).")] = None,
    iterations: Annotated[int, typer.Option("--iterations", help="Adam iterations per frame.")]
    = 60,
    first_iterations: Annotated[int, typer.Option("--first-iterations", help="Adam iterations "
                                                  "of the first frame.")] = 300,
    deform: Annotated[bool, typer.Option("--deform", help="Also solve the embedded graph per "
                                         "frame (silhouettes, keypoint graph, ARAP).")] = False,
    no_silhouette: Annotated[bool, typer.Option("--no-silhouette", help="Pose from the "
                                                "keypoints only.")] = False,
    device: Device = "auto",
    float64: Annotated[bool, typer.Option("--float64", help="Compute in float64.")] = False,
    threads: Threads = 0,
    checkpoint_every: Annotated[int, typer.Option("--checkpoint-every", help="Frames between "
                                                  "saves of the partial result (what a rerun "
                                                  "continues from).")] = 10,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing result.")] = False,
) -> None:
    """Track the subject through a training set with the paper's multi-view baseline: per frame,
    Adam on the pose (and with --deform the embedded graph) against the multi-view keypoints and
    silhouettes, warm-started from the previous frame. Writes RESULT/track.npz (poses, joints,
    landmarks, vertices), track.yaml and, with a truth, metrics.json (GLE, MPJPE, 3DPCK, AUC,
    vertex error). An interrupted run resumes when run again with the same arguments."""
    import torch
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from deepcap.track.mvbl import TrackConfig
    from deepcap.track.run import TrackJob, run_tracking

    device = resolve_device(device)
    set_torch_threads(threads)
    if checkpoint_every < 1:
        raise ConfigError(f"--checkpoint-every must be 1 or more frames, got {checkpoint_every}")
    cfg = TrackConfig(iterations=iterations, first_iterations=first_iterations, deform=deform,
                      silhouette=not no_silhouette)
    job = TrackJob(dataset, output, subject=subject, truth=truth, frames=frame_range(frames),
                   device=device, dtype=torch.float64 if float64 else torch.float32,
                   checkpoint_every=checkpoint_every, overwrite=force)
    console = Console()
    with Progress(TextColumn("[progress.description]{task.description}"), BarColumn(),
                  MofNCompleteColumn(), TimeElapsedColumn(), TextColumn("{task.fields[info]}"),
                  console=console, transient=True) as bar:
        task = bar.add_task("tracking", total=None, info="")

        def progress(done: int, total: int, pose) -> None:
            info = "" if pose is None else (
                f"frame {pose.frame}: keypoints {pose.stats['keypoint_rms_px']:.2f} px rms")
            bar.update(task, completed=done, total=total, info=info)

        manifest = run_tracking(job, cfg, progress)
    r, m = manifest["residuals"], manifest["metrics"]
    console.print(f"{output}: {manifest['counts']['frames']} frames, keypoint residual median "
                  f"{r['keypoint_rms_px_median']:.2f} px, {r['seconds_per_frame']:.1f} s/frame")
    if m:
        extra = (f", vertex error {m['vertex_error_mm']:.1f} mm" if "vertex_error_mm" in m
                 else "")
        console.print(f"against {manifest['truth']}: GLE {m['GLE_mm']:.1f} mm, MPJPE "
                      f"{m['MPJPE_mm']:.1f} mm (Procrustes), 3DPCK {m['3DPCK']:.1f} %, AUC "
                      f"{m['AUC']:.1f} %{extra}")
