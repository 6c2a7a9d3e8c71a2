"""``studio calibrate CAPTURE --board board.yaml -o calibration.yaml``."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer

from rig.errors import ConfigError, StudioError


def calibrate(
    capture: Annotated[Path, typer.Argument(help="Capture folder CAPTURE/<camera>/<frame>.png|jpg, a recorded session, or videos CAPTURE/<camera>.mp4 (with an optional timestamps.csv).")],
    board: Annotated[Path, typer.Option("--board", help="board.yaml describing the board.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="calibration.yaml to write.")],
    report: Annotated[Path | None, typer.Option("--report", help="Write an HTML report here.")] = None,
    export: Annotated[list[str] | None, typer.Option("--export", help="Also export: opencv, colmap, mrcal, skeletool (repeatable).")] = None,
    model: Annotated[str, typer.Option("--model", help="Lens model: opencv5 (default), opencv4, rational, thin-prism.")] = "opencv5",
    floor_frame: Annotated[str | None, typer.Option("--floor-frame", help="Frame name in which the board lies on the floor: world = that board, z up.")] = None,
    refine: Annotated[str, typer.Option("--refine", help="Corner refinement: symmetry (default), opencv, subpix.")] = "symmetry",
    cameras: Annotated[Path | None, typer.Option("--cameras", help="A calibration or studio file whose camera order to use.")] = None,
    bayer: Annotated[str, typer.Option("--bayer", help="Session Bayer frames: white-balance (default: each site scaled to neutral, no interpolation) or demosaic.")] = "white-balance",
    workers: Annotated[int, typer.Option("--workers", help="Detection processes (0 = all cores).")] = 0,
    min_motion: Annotated[float, typer.Option("--min-motion", help="Videos: skip frame sets where no camera's image changed by this many grey levels (32 px block mean); 0 = every frame.")] = 4.0,
    intrinsic_capture: Annotated[Path | None, typer.Option("--intrinsic-capture", help="Per-camera intrinsic takes, DIR/<camera>.mp4 or DIR/<camera>/<frame>.png (the board waved in front of each camera alone): each lens is calibrated from its own take, then the extrinsics with it.")] = None,
    intrinsics: Annotated[Path | None, typer.Option("--intrinsics", help="Reuse the lenses of a previous calibration.yaml (held as they are).")] = None,
    intrinsics_as: Annotated[str, typer.Option("--intrinsics-as", help="How the intrinsic takes' lenses enter the extrinsic solve: prior (default: a Gaussian prior with each take's covariance) or held (fixed).")] = "prior",
    truth: Annotated[Path | None, typer.Option("--truth", help="True calibration (simulated captures): print the accuracy against it.")] = None,
    force: Annotated[bool, typer.Option("--force", help="Overwrite existing outputs.")] = False,
) -> None:
    """Calibrate 11-14 (or any number of) cameras from synchronized board images or a recorded
    session: intrinsics and extrinsics, a quality verdict, and exports for OpenCV, COLMAP,
    mrcal and Skeletool. An interrupted run continues when run again with the same arguments
    (the board detections made so far are kept)."""
    import hashlib

    from calibrate import resume
    from calibrate.detect import DetectionConfig
    from calibrate.intrinsics import lens_settings, lenses_for
    from calibrate.pipeline import LENS_MODELS, CalibrationConfig, calibrate_capture
    from calibrate.video import FrameSampling
    from rig.boards import read_board
    from rig.formats.registry import FORMATS, read_rig

    if model not in LENS_MODELS:
        raise ConfigError(f"--model must be one of {', '.join(LENS_MODELS)}, got {model!r}")
    if refine not in ("symmetry", "opencv", "subpix"):
        raise ConfigError(f"--refine must be symmetry, opencv or subpix, got {refine!r}")
    if bayer not in ("white-balance", "demosaic"):
        raise ConfigError(f"--bayer must be white-balance or demosaic, got {bayer!r}")
    exports = list(export or [])
    for fmt in exports:
        if fmt not in FORMATS or fmt == "studio":
            raise ConfigError(f"--export {fmt!r}: expected one of opencv, colmap, mrcal, skeletool")
    b = read_board(board)
    state = resume.state_folder(output)
    resume.remove_finished(state)
    settings = {"capture": str(capture.resolve()), "board": hashlib.sha256(
                    board.read_bytes()).hexdigest(), "model": model, "floor_frame": floor_frame,
                "refine": refine, "cameras": str(cameras.resolve()) if cameras else None,
                "bayer": bayer, "min_motion": min_motion, "export": exports,
                "report": str(report.resolve()) if report else None,
                **lens_settings(intrinsic_capture, intrinsics, intrinsics_as)}
    # outputs a killed run with the same settings left are its own: they are replaced
    interrupted = resume.same_run(state, settings)
    outputs = [output] + ([report] if report else [])
    for p in outputs:
        if p.exists() and not (force or interrupted):
            raise ConfigError(f"{p} already exists; pass --force to overwrite")
    order = read_rig(cameras).names if cameras else None
    if not min_motion >= 0:
        raise ConfigError(f"--min-motion must be 0 or more grey levels, got {min_motion}")
    cfg = CalibrationConfig(model=model, floor_frame=floor_frame,
                            detection=DetectionConfig(refine=refine, bayer=bayer),
                            sampling=FrameSampling(min_motion=min_motion),
                            lens_mode=intrinsics_as)
    resume.begin(state, settings)
    try:
        t0 = time.perf_counter()
        lenses = lenses_for(capture, order, intrinsic_capture, intrinsics, b, cfg,
                            workers or None)
        result = calibrate_capture(capture, b, cfg, camera_order=order, workers=workers or None,
                                   cache=resume.DetectionCache(state), lenses=lenses)
        t_solve = time.perf_counter() - t0
        _write_outputs(result, b, output, report, exports, model, refine, force or interrupted,
                       t_solve, truth)
    except StudioError:
        resume.finish(state)  # a failed run ends here: nothing to continue
        raise
    resume.finish(state)
    typer.echo(f"wrote {output}")


def _write_outputs(result, b, output: Path, report: Path | None, exports: list[str], model: str,
                   refine: str, overwrite: bool, t_solve: float, truth: Path | None) -> None:
    from calibrate.quality import assess
    from rig.formats.registry import write_rig
    from rig.formats.studio import write_calibration

    quality = assess(result)
    rig = result.rig
    for cam, q in zip(rig.cameras, quality.cameras):
        cam.extra["rms_px"] = round(q.rms_px, 6)
        cam.extra["views"] = q.views
        if q.uncertainty_px == q.uncertainty_px:
            cam.extra["uncertainty_px"] = round(q.uncertainty_corner_px, 6)
    rig.extra["calibration"] = {
        "board": b.describe(), "model": model, "refine": refine, "verdict": quality.verdict,
        "sigma_px": round(float(quality.sigma_px), 6),
        "held_out_rms_mm": None if quality.held_out is None else round(quality.held_out.rms_mm, 4)}
    if result.lenses:
        from calibrate.stages import record_lenses

        record_lenses(result, quality)
    write_calibration(rig, output)
    for fmt in exports:
        dest = output.with_name(output.stem + {"opencv": ".opencv.yml", "colmap": "_colmap",
                                               "mrcal": "_mrcal", "skeletool": ".calibration"}[fmt])
        write_rig(rig, dest, fmt, overwrite=overwrite)
        typer.echo(f"exported {fmt}: {dest}")
    if report:
        from calibrate.report import write_report

        write_report(report, result, quality, elapsed_s=t_solve)
        typer.echo(f"report: {report}")
    for w in result.warnings:
        typer.echo(f"warning: {w}", err=True)
    for note in result.notes:
        typer.echo(note)
    if quality.stages is not None:
        from calibrate.stages import lens_lines

        for line in lens_lines(result, quality):
            typer.echo(line)
    ho = quality.held_out
    typer.echo(
        f"calibrated {len(rig)} cameras in {t_solve:.1f} s: verdict {quality.verdict.upper()}; "
        f"corner noise {quality.sigma_px:.3f} px; RMS per coordinate "
        f"{min(q.rms_px for q in quality.cameras):.3f}-{max(q.rms_px for q in quality.cameras):.3f} px; "
        f"outliers {quality.n_outliers}/{quality.n_corners}"
        + (f"; held-out triangulation {ho.rms_mm:.3f} mm RMS" if ho else ""))
    for r in quality.reasons:
        typer.echo(f"  - {r}")
    if truth is not None:
        from calibrate.evaluate import compare_to_truth
        from rig.formats.studio import read_calibration

        acc = compare_to_truth(rig, read_calibration(truth))
        typer.echo(f"against the truth ({truth}): triangulation RMS {acc.triangulation_rms_mm:.3f} mm, "
                   f"worst camera centre {acc.center_error_max_mm:.2f} mm, worst rotation "
                   f"{acc.rotation_error_max_deg:.3f} deg, worst focal {acc.focal_error_max_pct:.3f} %, "
                   f"worst principal point {acc.principal_point_error_max_px:.2f} px")
