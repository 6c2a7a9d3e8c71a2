"""``studio keypoints``: 2D landmarks of every camera and frame, cleaned, into keypoints.npz.

Thin entry point: library errors (:class:`rig.errors.StudioError`) reach ``rig.cli.main``, which
prints one line and exits with code 2.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any, cast

import numpy as np
import typer

from rig.cli.options import FramesArgument, camera_names, output_option
from rig.errors import ConfigError

DETECTORS = ("mediapipe", "openpose-json", "truth")


def _console():
    from rich.console import Console

    console = Console(stderr=False)
    return console if console.is_terminal else Console(width=160)


def _summary(console, raw, filtered, report, truth: Path | None,
             image_px: dict[str, int] | None = None) -> None:
    from rich.table import Table

    from rig.formats.keypoints import SOURCE_INTERPOLATED, SOURCE_REPROJECTED

    table = Table(title=f"keypoints: {len(filtered.cameras)} cameras x {filtered.n_frames} "
                        f"frames ({filtered.detector})")
    for col in ("camera", "detected", "after filters", "swaps fixed", "reprojected",
                "interpolated"):
        table.add_column(col, justify="right" if col != "camera" else "left")
    raw_ok, ok = raw.confident(), filtered.confident()
    src = filtered.source
    for c, name in enumerate(filtered.cameras):
        table.add_row(name, f"{100 * raw_ok[:, c].mean():.0f}%", f"{100 * ok[:, c].mean():.0f}%",
                      str(report.swaps_per_camera.get(name, 0)),
                      str(int((src[:, c] == SOURCE_REPROJECTED).sum())) if src is not None else "-",
                      str(int((src[:, c] == SOURCE_INTERPOLATED).sum())) if src is not None else "-")
    console.print(table)
    # below 1 % of the image an offset may be the detector's own (its landmarks sit off the
    # joints by a view-dependent amount: up to 5 px for BlazePose at 1024 px, docs/keypoints.md)
    sizes = image_px or {}
    offsets = {n: o for n, o in report.camera_offsets_px.items()
               if np.hypot(*o) >= 0.01 * sizes.get(n, 0)}
    if offsets:
        console.print("cameras whose detections sit off the other views' points by a constant "
                      "(a calibration error; refine the calibration from the subject): "
                      + ", ".join(f"{n} ({o[0]:+.1f}, {o[1]:+.1f}) px"
                                  for n, o in offsets.items()))
    if truth is not None:
        from capture.keypoints.truth import compare_to_truth

        before, after = compare_to_truth(raw, truth), compare_to_truth(filtered, truth)
        console.print(f"against the simulator's truth {truth} (visible landmarks): median "
                      f"{before.median_all_px:.2f} px -> {after.median_all_px:.2f} px, p90 "
                      f"{before.p90_px:.2f} -> {after.p90_px:.2f} px, detected "
                      f"{100 * before.overall_detection_rate:.1f}% -> "
                      f"{100 * after.overall_detection_rate:.1f}%")


def keypoints(
    source: FramesArgument,
    output: Annotated[Path, output_option("keypoints.npz to write.")],
    detector: Annotated[str, typer.Option("--detector", help="mediapipe, openpose-json (with "
                                          "--json DIR) or truth (simulated sessions).")]
    = "mediapipe",
    json_dir: Annotated[Path | None, typer.Option("--json", help="OpenPose --write_json output: "
                                                  "DIR/<camera>/*.json.")] = None,
    openpose_model: Annotated[str, typer.Option("--openpose-model", help="BODY_25 or BODY_25B "
                                                "(the JSON does not say).")] = "BODY_25",
    person: Annotated[str, typer.Option("--person", help="openpose-json, mediapipe with "
                                        "--people > 1: the subject among several people: auto "
                                        "(associate with a calibration), associate (agreement "
                                        "across views and in time) or most-confident.")]
    = "auto",
    people: Annotated[int, typer.Option("--people", help="mediapipe: people to look for in "
                                        "each image (1: one person, tracked; more: up to N "
                                        "people an image, those of the previous frame first, "
                                        "the subject chosen among them by --person).")] = 1,
    calibration: Annotated[Path | None, typer.Option("--calibration", help="The calibration "
                                                     "for the multi-view filters, in any format "
                                                     "studio rig reads (calibration.yaml, "
                                                     "Qualisys .qca.txt, ...; default: the "
                                                     "session's copy).")] = None,
    temporal: Annotated[str, typer.Option("--filter", help="Temporal filter: savgol, "
                                          "butterworth or none.")] = "savgol",
    no_multiview: Annotated[bool, typer.Option("--no-multiview", help="Skip the multi-view "
                                               "filters even with a calibration.")] = False,
    fps: Annotated[float | None, typer.Option("--fps", help="Frame rate (Butterworth; default: "
                                              "the calibration's trigger rate).")] = None,
    workers: Annotated[int, typer.Option("--workers", help="Detector processes (0 = all "
                                         "cores).")] = 1,
    static: Annotated[bool, typer.Option("--static", help="mediapipe: detect in every frame "
                                         "instead of tracking.")] = False,
    noise_px: Annotated[float, typer.Option("--noise-px", help="truth: pixel noise std.")] = 0.0,
    swap_rate: Annotated[float, typer.Option("--swap-rate", help="truth: left/right mirrored "
                                             "views, per frame and camera.")] = 0.0,
    dropout_rate: Annotated[float, typer.Option("--dropout-rate", help="truth: low-confidence "
                                                "detections.")] = 0.0,
    outlier_rate: Annotated[float, typer.Option("--outlier-rate", help="truth: gross errors.")]
    = 0.0,
    seed: Annotated[int, typer.Option("--seed", help="truth: seed of the injected errors.")] = 0,
    truth: Annotated[Path | None, typer.Option("--truth", help="The simulator's true "
                                               "landmarks (SESSION/ground_truth/"
                                               "landmarks2d.npz): print the error against "
                                               "them.")] = None,
    raw_output: Annotated[Path | None, typer.Option("--raw", help="Also write the unfiltered "
                                                    "detections here.")] = None,
    candidates: Annotated[Path | None, typer.Option("--candidates", help="mediapipe with "
                                                    "--people > 1: every person found, written "
                                                    "here; read instead of detecting when it "
                                                    "exists and was made from the same "
                                                    "cameras, frames and settings.")] = None,
    force: Annotated[bool, typer.Option("--force", help="Overwrite existing outputs.")] = False,
    cameras_opt: Annotated[str | None, typer.Option("--cameras", help="Comma-separated camera "
                                                    "names to detect in (default: all).")]
    = None,
) -> None:
    """Detect the 21 studio landmarks in every camera and frame, fix left/right swaps and
    outliers across views, fill gaps and filter the tracks in time (docs/keypoints.md)."""
    from capture.keypoints.filtering import FilterConfig, filter_keypoints
    from rig.formats.keypoints import write_keypoints

    _check_options(detector, json_dir, temporal, [output] + ([raw_output] if raw_output else []),
                   force, source, truth)
    if people < 1:
        raise ConfigError(f"--people must be at least 1, got {people}")
    console = _console()
    only = camera_names(cameras_opt)
    frames_src, rig = _open_inputs(source, only, calibration, detector)
    if rig is None and not no_multiview:
        console.print("note: no calibration (pass --calibration): multi-view filters skipped")
    if detector == "truth":
        raw = _truth_keypoints(truth, seed, noise_px=noise_px, swap_rate=swap_rate,
                               dropout_rate=dropout_rate, outlier_rate=outlier_rate)
    else:
        raw = _detect(detector, source, frames_src, rig, json_dir=json_dir,
                      openpose_model=openpose_model, person=person, static=static,
                      workers=workers, people=people, candidates=candidates)
    if rig is not None:
        order = [c for c in rig.names if c in raw.cameras]
        raw = raw.subset_cameras(order)
    # the recording's own rate first: a calibration read from a format without one (Qualisys,
    # COLMAP, ...) holds the default trigger rate, not the video's
    rate = fps or (frames_src.frame_rate_hz if frames_src is not None else None) or (
        rig.trigger.frame_rate_hz if rig is not None else None)
    cfg = FilterConfig(temporal=temporal,  # type: ignore[arg-type]  # _check_options checked it
                       frame_rate_hz=rate, multiview=not no_multiview)
    filtered, report = filter_keypoints(raw, rig, cfg)
    if raw_output is not None:
        write_keypoints(raw_output, raw)
    write_keypoints(output, filtered)
    image_px = ({n: max(c.image_size) for n, c in zip(rig.names, rig.cameras)}
                if rig is not None else None)
    _summary(console, raw, filtered, report, truth, image_px)
    console.print(f"wrote {output}")


def _check_options(detector: str, json_dir: Path | None, temporal: str, outputs: list[Path],
                   force: bool, source: Path, truth: Path | None) -> None:
    """ConfigError, in one line with the fix, for options that cannot work together."""
    if detector not in DETECTORS:
        raise ConfigError(f"--detector must be one of {', '.join(DETECTORS)}, got {detector!r}")
    if detector == "openpose-json" and json_dir is None:
        raise ConfigError("--detector openpose-json needs --json DIR (OpenPose's --write_json "
                          "output, one sub-folder per camera)")
    if temporal not in ("savgol", "butterworth", "none"):
        raise ConfigError(f"--filter must be savgol, butterworth or none, got {temporal!r}")
    for p in outputs:
        if p.exists() and not force:
            raise ConfigError(f"{p} already exists; pass --force to overwrite")
    if not source.exists():
        raise ConfigError(f"{source} not found (expected a session or an image folder)")
    if truth is not None and not truth.is_file():
        raise ConfigError(f"--truth {truth} not found (expected the simulator's "
                          f"ground_truth/landmarks2d.npz)")


def _open_inputs(source: Path, only: list[str] | None, calibration: Path | None, detector: str):
    """``(frames, rig)``: the frames of ``source`` (``None`` for the truth detector, which reads
    no image) and the calibration (``--calibration``, else the session's copy; ``None`` without
    one), its image sizes checked against the frames'."""
    from rig.formats.frames import check_image_sizes, open_frames
    from rig.formats.registry import read_rig

    frames_src = None if detector == "truth" else open_frames(source, only)
    cal_path = calibration or (frames_src.calibration_path if frames_src is not None else None)
    rig = read_rig(cal_path) if cal_path is not None else None
    if rig is not None and cal_path is not None:
        src = frames_src or open_frames(source)
        try:
            check_image_sizes(src, rig, cal_path)
        finally:
            if src is not frames_src:
                src.close()
    return frames_src, rig


def _truth_keypoints(truth: Path | None, seed: int, **noise: Any):
    """The simulator's true landmarks with injected errors (:class:`capture.keypoints.truth.
    TruthNoise` fields in ``noise``, drawn from ``seed``); read only where the user names them."""
    from capture.keypoints.truth import TruthNoise, truth_detector

    if truth is None:
        raise ConfigError("--detector truth needs --truth SESSION/ground_truth/"
                          "landmarks2d.npz (the simulated session's true landmarks)")
    return truth_detector(truth, TruthNoise(**noise), rng=np.random.default_rng(seed))


def _detect(detector: str, source: Path, frames_src, rig, *, json_dir: Path | None,
            openpose_model: str, person: str, static: bool, workers: int, people: int = 1,
            candidates: Path | None = None):
    """Raw 2-D keypoints of every camera (in rig order where there is a calibration) from
    OpenPose JSON or MediaPipe."""
    import os

    cameras = frames_src.cameras
    if rig is not None:
        cameras = [c for c in rig.names if c in frames_src.cameras] or cameras
    if detector == "openpose-json":
        from capture.keypoints.openpose_json import PersonRule, read_openpose_folder

        # with a calibration, several people in a file: the subject is the one the views
        # agree on (capture.keypoints.association)
        assert json_dir is not None  # _check_options: openpose-json needs --json
        return read_openpose_folder(json_dir, model=openpose_model, cameras=cameras, rig=rig,
                                    person=cast(PersonRule, person))  # checked by the reader
    from capture.keypoints.mediapipe_detector import MediapipeConfig, mediapipe_keypoints

    # several people an image: the subject is the one the views agree on, as for OpenPose
    return mediapipe_keypoints(source, cameras, frames_src.frames(),
                               MediapipeConfig(static_image_mode=static, max_people=people),
                               workers=workers or os.cpu_count() or 1, rig=rig, person=person,
                               candidates=candidates)
