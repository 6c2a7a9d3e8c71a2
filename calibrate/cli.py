"""``studio calibrate CAPTURE --board board.yaml -o calibration.yaml`` (the board calibration)
and ``studio calibrate refine CALIBRATION --keypoints KEYPOINTS.npz -o refined.yaml`` (the
extrinsics refined from a subject's keypoints, :mod:`calibrate.subject_refine`)."""

from __future__ import annotations

import time
from pathlib import Path
from typing import Annotated

import typer
from typer.core import TyperGroup

from rig.errors import ConfigError, StudioError

#: the sub-commands of ``studio calibrate`` besides the board calibration itself
SUBCOMMANDS = ("refine",)


class _BoardByDefault(TyperGroup):
    """``studio calibrate ARGS`` is the board calibration unless ARGS start with a sub-command
    name (``refine``) that is not also a folder or file here: ``studio calibrate CAPTURE``
    keeps working as it always has."""

    def parse_args(self, ctx, args: list[str]) -> list[str]:
        if args and not (args[0] in SUBCOMMANDS and not Path(args[0]).exists()) and \
                args[0] not in ctx.help_option_names:
            args = ["board", *args]
        return super().parse_args(ctx, args)


calibrate = typer.Typer(
    cls=_BoardByDefault, no_args_is_help=True, pretty_exceptions_enable=False,
    context_settings={"help_option_names": ["-h", "--help"]},
    help="Calibrate the studio: `studio calibrate CAPTURE --board board.yaml -o calibration.yaml` "
         "(the board calibration; `studio calibrate CAPTURE --help` for its options), or refine "
         "a calibration's extrinsics from a subject's keypoints (`studio calibrate refine`).")


@calibrate.command("board", hidden=True)
def calibrate_board(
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
    from rig.fileio import remove_temporaries_of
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
    # what a run killed inside an atomic write of its outputs left beside them
    remove_temporaries_of([*outputs, *(_export_path(output, fmt) for fmt in exports)])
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
        cache = resume.DetectionCache(state)  # the takes' and the capture's detections
        lenses = lenses_for(capture, order, intrinsic_capture, intrinsics, b, cfg,
                            workers or None, cache=cache)
        result = calibrate_capture(capture, b, cfg, camera_order=order, workers=workers or None,
                                   cache=cache, lenses=lenses)
        t_solve = time.perf_counter() - t0
        _write_outputs(result, b, output, report, exports, model, refine, force or interrupted,
                       t_solve, truth, workers or None)
    except StudioError:
        resume.finish(state)  # a failed run ends here: nothing to continue
        raise
    resume.finish(state)
    typer.echo(f"wrote {output}")


@calibrate.command("refine")
def refine(
    calibration: Annotated[Path, typer.Argument(help="The board calibration: calibration.yaml or any format `studio rig` reads (a lab's .qca.txt, OpenCV, COLMAP, mrcal, Skeletool).")],
    keypoints: Annotated[Path, typer.Option("--keypoints", help="keypoints.npz of a take (`studio keypoints` output; the filtered output is fine: only the detector's own points are used).")],
    output: Annotated[Path, typer.Option("-o", "--output", help="refined calibration.yaml to write.")],
    report: Annotated[Path | None, typer.Option("--report", help="Write an HTML report here.")] = None,
    min_confidence: Annotated[float, typer.Option("--min-confidence", help="Keypoints below this confidence are not used.")] = 0.5,
    significance: Annotated[float, typer.Option("--significance", help="A camera's change is accepted when it exceeds this chi-square quantile (6 dof) of its covariance.")] = 0.999,
    prior_deg: Annotated[float, typer.Option("--prior-deg", help="Prior standard deviation of each camera's rotation change, degrees (how far a camera may have moved); 0 = no prior.")] = 1.0,
    prior_mm: Annotated[float, typer.Option("--prior-mm", help="Prior standard deviation of each camera's centre move, mm; 0 = no prior.")] = 50.0,
    min_observations: Annotated[int, typer.Option("--min-observations", help="Keypoints a camera needs in the fitted frames for a change to be accepted.")] = 100,
    block_frames: Annotated[int, typer.Option("--block-frames", help="Frames per block of the fit / held-out split.")] = 10,
    held_out_every: Annotated[int, typer.Option("--held-out-every", help="Every N-th block is held out to score the fit (0 = none; default 2: alternate blocks).")] = 2,
    truth: Annotated[Path | None, typer.Option("--truth", help="True calibration (simulated takes): print each camera's error before and after.")] = None,
    force: Annotated[bool, typer.Option("--force", help="Overwrite existing outputs.")] = False,
) -> None:
    """Refine the extrinsics of a studio whose cameras moved a little since the board session
    from a subject's 2D keypoints (a bundle adjustment over the joints; lenses held; the
    cameras that did not move, or the board calibration's mean pose, hold the world frame and
    scale). Prints each camera's rotation and centre change with its standard deviation and
    keeps the board pose of every camera whose change the keypoints do not support."""
    from calibrate.subject_refine import SubjectRefineConfig, refine_from_subject
    from calibrate.subject_report import print_summary, record, write_report
    from rig.formats.keypoints import read_keypoints
    from rig.formats.registry import read_rig
    from rig.formats.studio import write_calibration

    for name, v, lo, hi in (("--min-confidence", min_confidence, 0.0, 1.0),
                            ("--significance", significance, 0.5, 1.0 - 1e-12)):
        if not lo <= v <= hi:
            raise ConfigError(f"{name} must be in [{lo}, {hi}], got {v}")
    if prior_deg < 0 or prior_mm < 0 or (prior_deg == 0) != (prior_mm == 0):
        raise ConfigError(f"--prior-deg and --prior-mm must both be positive or both 0 (no "
                          f"prior), got {prior_deg} and {prior_mm}")
    if block_frames < 1 or held_out_every < 0 or held_out_every == 1 or min_observations < 1:
        raise ConfigError("--block-frames and --min-observations must be at least 1 and "
                          "--held-out-every 0 or at least 2")
    for p in [output] + ([report] if report else []):
        if p.exists() and not force:
            raise ConfigError(f"{p} already exists; pass --force to overwrite")
    rig = read_rig(calibration)
    kp = read_keypoints(keypoints)
    missing = [n for n in kp.cameras if n not in rig.names]
    if missing:
        raise ConfigError(f"{keypoints}: cameras {', '.join(missing)} are not in {calibration} "
                          f"(its cameras: {', '.join(rig.names)}); expected keypoints of this "
                          f"studio's cameras")
    cfg = SubjectRefineConfig(
        min_confidence=min_confidence, significance=significance,
        prior_rotation_deg=prior_deg or None, prior_centre_mm=prior_mm or None,
        min_observations=min_observations, block_frames=block_frames,
        held_out_every=held_out_every)
    t0 = time.perf_counter()
    result = refine_from_subject(rig, kp, cfg)
    elapsed = time.perf_counter() - t0
    record(result, calibration, keypoints, cfg)
    write_calibration(result.rig, output)
    true_rig = read_rig(truth) if truth is not None else None
    for line in print_summary(result, elapsed, rig, true_rig):
        typer.echo(line)
    if report:
        write_report(report, result, cfg, calibration, keypoints, true_rig, rig, elapsed)
        typer.echo(f"report: {report}")
    typer.echo(f"wrote {output}")


def _export_path(output: Path, fmt: str) -> Path:
    """Where ``--export FMT`` writes, beside ``output``."""
    return output.with_name(output.stem + {"opencv": ".opencv.yml", "colmap": "_colmap",
                                           "mrcal": "_mrcal", "skeletool": ".calibration"}[fmt])


def _write_outputs(result, b, output: Path, report: Path | None, exports: list[str], model: str,
                   refine: str, overwrite: bool, t_solve: float, truth: Path | None,
                   workers: int | None = None) -> None:
    from calibrate.quality import assess
    from rig.formats.registry import write_rig
    from rig.formats.studio import write_calibration

    quality = assess(result, workers=workers)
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
        dest = _export_path(output, fmt)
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
