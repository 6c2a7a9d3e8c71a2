"""``studio dataset``: a recording, its masks and keypoints -> a DeepCap training set.

Thin entry point: library errors (:class:`rig.errors.StudioError`) reach ``rig.cli.main``, which
prints one line and exits with code 2.
"""

from __future__ import annotations

from collections import Counter
from pathlib import Path
from typing import Annotated

import typer

from rig.cli.options import FramesArgument, output_option
from rig.errors import ConfigError


def _missing_inputs_message(session: Path, masks: Path | None, keypoints: Path | None,
                            calibration: str) -> str:
    lines = []
    if masks is None:
        lines.append(f"--masks MASKS is required: make them with `studio key {session} -o "
                     f"MASKS`")
    if keypoints is None:
        lines.append(f"--keypoints KP.npz is required: make it with `studio keypoints {session} "
                     f"--calibration {calibration} -o KP.npz`")
    return "; ".join(lines)


def dataset(
    session: FramesArgument,
    output: Annotated[Path, output_option("Dataset folder to write.")],
    calibration: Annotated[Path | None, typer.Option("--calibration", help="calibration.yaml "
                                                     "(default: the session's copy).")] = None,
    subject: Annotated[Path | None, typer.Option("--subject", help="Subject folder "
                                                 "(docs/subject-format.md) from `studio "
                                                 "template`; required.",
                                                 show_default=False)] = None,
    masks: Annotated[Path | None, typer.Option("--masks", help="Masks MASKS/<camera>/<frame>"
                                               ".png from `studio key`.")] = None,
    keypoints: Annotated[Path | None, typer.Option("--keypoints", help="keypoints.npz from "
                                                   "`studio keypoints`.")] = None,
    workers: Annotated[int, typer.Option("--workers", help="Processes (0 = all cores).")] = 1,
    frames_per_shard: Annotated[int, typer.Option("--frames-per-shard", help="Frames per shard "
                                                  "folder (the unit of work and resuming).")]
    = 64,
    input_size: Annotated[int, typer.Option("--input-size", help="Input crop size, pixels.")]
    = 256,
    dt_size: Annotated[int, typer.Option("--dt-size", help="Distance-transform crop size, "
                                         "pixels.")] = 350,
    overwrite: Annotated[bool, typer.Option("--overwrite", help="Replace a dataset built from "
                                            "other inputs.")] = False,
) -> None:
    """Build the DeepCap training set: per camera and frame the 256 x 256 input crop without
    background, its mask, the 350 x 350 distance-transform crop, the keypoints and the crop
    cameras, in memory-mappable shards (docs/dataset-format.md). An interrupted build resumes
    when run again with the same arguments."""
    import os

    from rich.console import Console

    from capture.dataset.build import DatasetConfig, build_dataset
    from rig.fileio import sha256_file
    from rig.formats.frames import open_frames
    from rig.formats.keypoints import read_keypoints
    from rig.formats.studio import read_calibration

    if subject is None:
        raise ConfigError("--subject SUBJECT is required: build the subject from T-pose photos "
                          "with `studio template TPOSE --calibration CALIBRATION -o SUBJECT` "
                          "(docs/subject-format.md)")
    if not session.exists():
        raise ConfigError(f"{session} not found (expected a session or an image folder)")
    if frames_per_shard < 1 or input_size < 8 or dt_size < 8:
        raise ConfigError("--frames-per-shard must be >= 1 and the crop sizes >= 8 pixels")
    src = open_frames(session)
    try:
        cal = calibration or src.calibration_path
        if cal is None:
            raise ConfigError(f"{session} has no calibration; pass --calibration "
                              f"calibration.yaml (from `studio calibrate`)")
        from rig.formats.frames import check_image_sizes

        check_image_sizes(src, read_calibration(cal), cal)
    finally:
        src.close()
    if masks is None or keypoints is None:
        raise ConfigError(_missing_inputs_message(session, masks, keypoints, str(cal)))
    rig = read_calibration(cal)
    kp = read_keypoints(keypoints)
    cfg = DatasetConfig(input_size_px=input_size, dt_size_px=dt_size,
                        frames_per_shard=frames_per_shard)
    console = Console()
    result = build_dataset(
        session, rig, kp, masks, subject, output, cfg, workers=workers or os.cpu_count() or 1,
        overwrite=overwrite, provenance={
            "calibration": str(cal), "calibration_sha256": sha256_file(Path(cal)),
            "keypoints": str(keypoints), "keypoints_sha256": sha256_file(keypoints),
            "keypoints_detector": kp.detector, "masks": str(masks)})
    reasons = Counter(r for _, _, r in result.manifest["skipped"])
    skipped = ", ".join(f"{n} {r}" for r, n in reasons.most_common()) or "none"
    rate = result.samples / result.elapsed_s if result.elapsed_s > 0 else float("nan")
    console.print(f"{output}: {result.samples} samples ({len(result.manifest['cameras'])} "
                  f"cameras x {result.manifest['counts']['frames']} frames), skipped: {skipped}; "
                  f"{result.shards} shards ({result.shards_reused} reused) in "
                  f"{result.elapsed_s:.1f} s ({rate:.1f} samples/s)")
