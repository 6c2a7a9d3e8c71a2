"""``studio sim``: simulated studio data with exact ground truth under ``OUT/ground_truth/``."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from rig.errors import ConfigError

app = typer.Typer(help="Simulated studio: rigs, calibration captures, sessions and T-pose photo sets "
                       "with exact ground truth (OUT/ground_truth/).", no_args_is_help=True)

CamerasOpt = Annotated[int, typer.Option("--cameras", help="Number of cameras on the ring (11-14 typical).")]
SeedOpt = Annotated[int, typer.Option("--seed", help="Random seed; the same seed gives the same bytes.")]
RigOpt = Annotated[Path | None, typer.Option("--rig", help="Render with this studio: a calibration.yaml, e.g. the ground truth of `studio sim rig` or `sim calibration` (overrides --cameras).")]


def _read_rig(path: Path | None):
    if path is None:
        return None
    from rig.formats.studio import read_calibration

    return read_calibration(path)


def _check_cameras(n: int) -> None:
    if n < 2:
        raise ConfigError(f"--cameras must be at least 2, got {n}")


def _check_new_output(path: Path, force: bool) -> None:
    if path.exists() and not force:
        raise ConfigError(f"{path} already exists; choose another output or pass --force")


@app.command("rig")
def sim_rig(
    out: Annotated[Path, typer.Argument(help="Studio configuration to write (STUDIO.yaml).")],
    cameras: CamerasOpt = 14,
    seed: SeedOpt = 0,
    rate_hz: Annotated[float, typer.Option("--rate", help="Trigger rate in Hz.")] = 50.0,
    force: Annotated[bool, typer.Option("--force", help="Overwrite existing files.")] = False,
) -> None:
    """Write a studio configuration whose cameras and trigger box are simulated.

    The true calibration goes to ground_truth/calibration.yaml beside OUT; ``studio record``
    accepts OUT.
    """
    from rig.drivers.simulated.studio_rig import StudioRigConfig, make_studio_rig
    from rig.formats.studio import write_calibration
    from rig.studio_config import CameraEntry, StudioConfig, TriggerBoxEntry, write_studio_config

    _check_cameras(cameras)
    if rate_hz <= 0:
        raise ConfigError(f"--rate must be positive, got {rate_hz}")
    _check_new_output(out, force)
    rig = make_studio_rig(StudioRigConfig(n_cameras=cameras, frame_rate_hz=rate_hz),
                          rng=np.random.default_rng(seed))
    gt = out.parent / "ground_truth" / "calibration.yaml"
    write_calibration(rig, gt)
    config = StudioConfig(
        cameras=[CameraEntry(name=c.name, driver="simulated", device=c.serial or c.name,
                             pixel_format=c.device.pixel_format, exposure_us=c.device.exposure_us,
                             gain_db=c.device.gain_db, trigger_line=c.device.trigger_line)
                 for c in rig.cameras],
        trigger_box=TriggerBoxEntry(driver="simulated", serial="SIMTB0001", rate_hz=rate_hz),
        calibration=str(Path("ground_truth") / "calibration.yaml"),
        simulation={"seed": seed, "n_cameras": cameras})
    write_studio_config(config, out)
    typer.echo(f"wrote {out} ({cameras} simulated cameras, trigger box at {rate_hz:g} Hz) and {gt}")


@app.command("calibration")
def sim_calibration(
    out: Annotated[Path, typer.Argument(help="Output folder: OUT/<camera>/<frame:06d>.png.")],
    cameras: CamerasOpt = 14,
    frames: Annotated[int, typer.Option("--frames", help="Number of board poses (synchronized frames).")] = 40,
    board: Annotated[Path | None, typer.Option("--board", help="board.yaml to render (default ChArUco 9x7, 0.11 m).")] = None,
    seed: SeedOpt = 0,
    floor_board: Annotated[bool, typer.Option("--floor-board/--no-floor-board", help="Add a pose lying on the floor that marks the world frame.")] = True,
    workers: Annotated[int, typer.Option("--workers", help="Parallel render processes (0 = all cores).")] = 0,
    force: Annotated[bool, typer.Option("--force", help="Overwrite an existing folder.")] = False,
) -> None:
    """Render a synchronized board capture for calibration, with the true calibration."""
    from rig.boards import read_board
    from rig.sim.calibration_capture import CalibrationCaptureConfig, simulate_calibration_capture

    _check_cameras(cameras)
    if frames < 1:
        raise ConfigError(f"--frames must be at least 1, got {frames}")
    _check_new_output(out, force)
    kwargs: dict[str, Any] = {"n_cameras": cameras, "n_frames": frames,
                              "floor_board": floor_board}
    if board is not None:
        kwargs["board"] = read_board(board)
    config = CalibrationCaptureConfig(**kwargs)
    summary = simulate_calibration_capture(out, config, rng=np.random.default_rng(seed),
                                           workers=workers or None, overwrite=force)
    typer.echo(f"wrote {out}: {summary}")


@app.command("intrinsics")
def sim_intrinsics(
    out: Annotated[Path, typer.Argument(help="Output folder: OUT/<camera>/<frame:06d>.png, one take per camera.")],
    rig: Annotated[Path, typer.Option("--rig", help="The studio whose lenses to render: a calibration.yaml, e.g. the ground truth of `studio sim calibration`.")],
    board: Annotated[Path | None, typer.Option("--board", help="board.yaml to render (default ChArUco 9x7, 0.11 m).")] = None,
    frames: Annotated[int, typer.Option("--frames", help="Board views per camera.")] = 20,
    seed: SeedOpt = 0,
    force: Annotated[bool, typer.Option("--force", help="Overwrite an existing folder.")] = False,
) -> None:
    """Render intrinsic takes: the board waved in front of each camera alone, into every part
    of its image (``studio calibrate --intrinsic-capture OUT``)."""
    from rig.boards import read_board
    from rig.sim.calibration_capture import default_calibration_board
    from rig.sim.intrinsic_takes import IntrinsicTakeConfig, simulate_intrinsic_takes

    if frames < 1:
        raise ConfigError(f"--frames must be at least 1, got {frames}")
    _check_new_output(out, force)
    studio = _read_rig(rig)
    b = read_board(board) if board is not None else default_calibration_board()
    views = simulate_intrinsic_takes(out, studio, b, IntrinsicTakeConfig(n_frames=frames),
                                     np.random.default_rng(seed), overwrite=force)
    typer.echo(f"wrote {out}: {sum(views.values())} images ({len(views)} cameras x {frames} "
               f"views) of {b.describe()}")


@app.command("session")
def sim_session(
    out: Annotated[Path, typer.Argument(help="Output folder.")],
    cameras: CamerasOpt = 14,
    frames: Annotated[int, typer.Option("--frames", help="Number of frames.")] = 100,
    motion: Annotated[str, typer.Option("--motion", help="Motion name (walk, turn, arm_swings, squat, reach, kick, dance, tpose) or 'random'.")] = "walk",
    seed: SeedOpt = 0,
    size: Annotated[int, typer.Option("--size", help="Image width = height in pixels.")] = 1024,
    bayer: Annotated[bool, typer.Option("--bayer", help="Also write Bayer RGGB raw frames.")] = False,
    depth: Annotated[bool, typer.Option("--depth", help="Also write depth maps (float16 npz per camera).")] = False,
    output_format: Annotated[str, typer.Option("--format", help="session (the recorder's format: raw Bayer frames, zstd) or images (PNG folders).")] = "session",
    workers: Annotated[int, typer.Option("--workers", help="Parallel render processes (0 = all cores).")] = 0,
    force: Annotated[bool, typer.Option("--force", help="Overwrite an existing folder.")] = False,
    rig: RigOpt = None,
    look: Annotated[str, typer.Option("--look", help="studio (the default green screen) or "
                                      "other (another paint, light and lens: a held-out "
                                      "take).")] = "studio",
) -> None:
    """Render a multi-view session of the synthetic clothed subject, with its full truth.

    The default output is a session in the recorder's format (``studio session info OUT``);
    ``--format images`` writes OUT/<camera>/<frame:06d>.png instead."""
    from rig.sim.synthetic_session import SimSessionConfig, simulate_session

    _check_cameras(cameras)
    if frames < 1:
        raise ConfigError(f"--frames must be at least 1, got {frames}")
    _check_new_output(out, force)
    if output_format not in ("session", "images"):
        raise ConfigError(f"--format must be session or images, got {output_format!r}")
    from rig.sim.studio_scene import LOOKS

    if look not in LOOKS:
        raise ConfigError(f"--look must be one of {', '.join(LOOKS)}, got {look!r}")
    studio = _read_rig(rig)
    config = SimSessionConfig(n_cameras=len(studio) if studio else cameras, n_frames=frames,
                              motion=motion, image_size=(size, size), bayer=bayer, depth=depth,
                              output_format=output_format, scene=LOOKS[look]())
    summary = simulate_session(out, config, seed=seed, workers=workers or None, overwrite=force,
                               rig=studio)
    typer.echo(f"wrote {out}: {summary}")


@app.command("tpose")
def sim_tpose(
    out: Annotated[Path, typer.Argument(help="Output folder.")],
    cameras: CamerasOpt = 14,
    seed: SeedOpt = 0,
    size: Annotated[int, typer.Option("--size", help="Image width = height in pixels.")] = 1024,
    workers: Annotated[int, typer.Option("--workers", help="Parallel render processes (0 = all cores).")] = 0,
    force: Annotated[bool, typer.Option("--force", help="Overwrite an existing folder.")] = False,
    rig: RigOpt = None,
) -> None:
    """Render the multi-view T-pose photo set for template reconstruction, with the true mesh."""
    from rig.sim.synthetic_session import SimSessionConfig, simulate_session

    _check_cameras(cameras)
    _check_new_output(out, force)
    studio = _read_rig(rig)
    config = SimSessionConfig(n_cameras=len(studio) if studio else cameras, n_frames=1,
                              motion="tpose", image_size=(size, size), background_frames=1,
                              tpose_set=True)
    summary = simulate_session(out, config, seed=seed, workers=workers or None, overwrite=force,
                               rig=studio)
    typer.echo(f"wrote {out}: {summary}")
