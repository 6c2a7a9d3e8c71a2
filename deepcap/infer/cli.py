"""``studio infer``: monocular capture with a trained subject model (docs/inference.md)."""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated

import typer

from rig.cli.options import (
    Camera,
    Device,
    Masks,
    ModelArgument,
    MonocularKeypoints,
    frame_range,
    output_option,
    resolve_device,
)
from rig.errors import ConfigError


def infer(
    model: ModelArgument,
    source: Annotated[Path, typer.Argument(help="A video file, an image folder, or a "
                                           "(recorded or simulated) session with --camera.",
                                           show_default=False)],
    output: Annotated[Path, output_option("Result folder to write.")],
    camera: Camera = None,
    calibration: Annotated[Path | None, typer.Option("--calibration", help="calibration.yaml "
                                                     "with the camera (default: the source's "
                                                     "copy).")] = None,
    fov: Annotated[float | None, typer.Option("--fov", help="Horizontal field of view in "
                                              "degrees of an uncalibrated camera (default "
                                              "60).")] = None,
    masks: Masks = None,
    key: Annotated[bool, typer.Option("--key", help="Green-screen footage: key it with "
                                      "`studio key` for the masks.")] = False,
    keypoints: MonocularKeypoints = None,
    frames: Annotated[str | None, typer.Option("--frames", help="FIRST:STOP frame indices "
                                               "(STOP excluded).")] = None,
    batch: Annotated[int, typer.Option("--batch", help="Frames per network batch.")] = 16,
    no_smooth: Annotated[bool, typer.Option("--no-smooth", help="No 5-frame Gaussian "
                                            "smoothing.")] = False,
    posenet_only: Annotated[bool, typer.Option("--posenet-only", help="Skip DefNet (the "
                                               "skinned template).")] = False,
    device: Device = "auto",
    force: Annotated[bool, typer.Option("--force", help="Replace an existing result.")] = False,
) -> None:
    """Capture the subject's dense surface from one camera: per frame the person's crop,
    PoseNet and DefNet, the deformed template placed by the single-view global alignment, then
    5-frame Gaussian smoothing. Writes RESULT/result.npz and result.yaml; an interrupted run
    continues when run again."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from deepcap.infer.run import InferJob, run_inference

    job = InferJob(model, source, output, camera=camera, calibration=calibration, fov_deg=fov,
                   masks=masks, key=key, keypoints=keypoints, frames=frame_range(frames),
                   device=resolve_device(device), batch_size=batch, smooth=not no_smooth,
                   use_defnet=not posenet_only, force=force)
    console = Console(soft_wrap=True)
    with Progress(TextColumn("inferring"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), console=console, transient=True) as bar:
        task = bar.add_task("infer", total=None)
        m = run_inference(job, lambda done, total: bar.update(task, completed=done,
                                                                total=total))
    f = m["frames"]
    console.print(f"{output}: {f['processed']} frames ({m['networks']}), {f['skipped']} "
                  f"skipped" + ("" if m["camera"]["calibrated"] else
                                f"; {m['camera']['note']}"))


def export(
    result: Annotated[Path, typer.Argument(help="A result of `studio infer` (or, for onnx, a "
                                           "model folder).", show_default=False)],
    to: Annotated[str, typer.Option("--to", help="obj, ply, gltf, usd, video or onnx.",
                                    show_default=False)],
    output: Annotated[Path, output_option("Folder to write.")],
    fps: Annotated[float | None, typer.Option("--fps", help="Frame rate of animations and "
                                              "videos (default: the source's, else 25).")]
    = None,
) -> None:
    """Write a result as files other tools open: an OBJ or PLY sequence, an animated glTF
    (.glb, morph targets), USD with time-sampled points, an overlay video of the mesh over the
    input, or the networks as ONNX checked against PyTorch."""
    from deepcap.infer.export import export as run_export

    written = run_export(result, to, output, fps)
    typer.echo(f"wrote {len(written)} file(s) to {output}" + (
        f": {written[0].name}" if len(written) == 1 else ""))


def finetune(
    model: ModelArgument,
    source: Annotated[Path, typer.Argument(help="The target video, image folder or session "
                                           "camera.", show_default=False)],
    output: Annotated[Path, output_option("New model folder.")],
    camera: Camera = None,
    calibration: Annotated[Path | None, typer.Option("--calibration", help="calibration.yaml "
                                                     "with the camera.")] = None,
    fov: Annotated[float | None, typer.Option("--fov", help="Horizontal field of view of an "
                                              "uncalibrated camera, degrees.")] = None,
    masks: Masks = None,
    key: Annotated[bool, typer.Option("--key", help="Key a green screen for the masks.")]
    = False,
    keypoints: MonocularKeypoints = None,
    frames: Annotated[str | None, typer.Option("--frames", help="FIRST:STOP frame indices.")]
    = None,
    profile: Annotated[str | None, typer.Option("--profile", help="paper (250 iterations each "
                                                "at batch 90 / 50) or small (a CPU-sized run; "
                                                "default without a GPU).")] = None,
    depth_prior: Annotated[float | None, typer.Option(
        "--depth-prior", help="Weight of the depth prior that keeps each frame's root depth "
        "near the model's own prediction before adaptation (metres^2; 0: the paper's "
        "adaptation; default 1).")] = None,
    device: Device = "auto",
    force: Annotated[bool, typer.Option("--force", help="Replace an existing model in "
                                        "OUTPUT.")] = False,
) -> None:
    """Adapt a subject model to an in-the-wild video (paper Sec. 3.4): PoseNet, then DefNet,
    fine-tuned on its frames with the single-view keypoint and silhouette losses. Writes a new
    model folder; the original is unchanged."""
    from rich.console import Console
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    from deepcap.infer.finetune import FinetuneJob, FinetuneSettings
    from deepcap.infer.finetune import finetune as run_finetune

    dev = resolve_device(device)
    profile = profile or ("paper" if dev.startswith("cuda") else "small")
    if profile not in ("paper", "small"):
        raise ConfigError(f"--profile must be paper or small, got {profile!r}")
    settings = FinetuneSettings() if profile == "paper" else FinetuneSettings.small()
    if depth_prior is not None:
        if not depth_prior >= 0:
            raise ConfigError(f"--depth-prior must be >= 0, got {depth_prior}")
        settings = dataclasses.replace(settings, w_depth=float(depth_prior))
    job = FinetuneJob(model, source, output, settings, camera=camera, calibration=calibration,
                      fov_deg=fov, masks=masks, key=key, keypoints=keypoints,
                      frames=frame_range(frames), device=dev, force=force)
    console = Console(soft_wrap=True)
    if profile == "small":
        console.print("fine-tuning with the small CPU profile (not the paper's 250 x 90 / 50)")
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), TextColumn("{task.fields[loss]}"), console=console,
                  transient=True) as bar:
        task = bar.add_task("fine-tuning", total=None, loss="")

        def progress(name: str, done: int, total: int, loss: float) -> None:
            bar.update(task, description=name, completed=done, total=total,
                       loss=f"loss {loss:.4g}")

        m = run_finetune(job, progress)
    ft = m["finetuned"]
    console.print(f"{output}: {', '.join(ft['networks'])} adapted on {ft['frames']} frames in "
                  f"{ft['seconds']:.0f} s" + (f" ({ft['note']})" if ft["note"] else ""))
