"""``studio rig``: show, validate and convert rig calibration files.

Thin entry points over :mod:`rig.formats.registry`; library errors (:class:`StudioError`) reach
``rig.cli.main``, which prints ``error: ...`` and exits with code 2.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import numpy as np
import typer
from rich.console import Console, JustifyMethod
from rich.table import Table

from rig.cli.options import output_option
from rig.errors import ConfigError, StudioError
from rig.formats.registry import FORMATS, check_format, detect_format, read_rig, write_rig
from rig.rig import Rig

app = typer.Typer(help="Camera rigs: show, validate and convert calibration files "
                       f"({', '.join(FORMATS)}).", no_args_is_help=True)

_FMT_HELP = f"Input format ({', '.join(FORMATS)}); detected from the file when left out."
FromOption = Annotated[str | None, typer.Option("--from", help=_FMT_HELP, show_default=False)]
FileArgument = Annotated[Path, typer.Argument(
    help="Calibration file or folder (calibration.yaml, OpenCV .yml/.xml, COLMAP folder, "
         "mrcal folder or .cameramodel, Skeletool .calibration, Qualisys .qca.txt).",
    show_default=False)]
#: principal point may sit this far outside the image before validate calls it an error
_PP_MARGIN = 0.25


def _console() -> Console:
    console = Console()
    # not a terminal (pipes, tests): wide enough that no cell is cut
    return console if console.is_terminal else Console(width=200)


def _load(file: Path, fmt: str | None) -> tuple[Rig, str]:
    fmt = detect_format(file) if fmt is None else check_format(fmt, file)
    return read_rig(file, fmt), fmt


def _dist_text(dist: np.ndarray) -> str:
    shown = " ".join(f"{v:+.3g}" for v in dist[:5])
    return f"{dist.size}: {shown}{' ...' if dist.size > 5 else ''}"


@app.command()
def show(file: FileArgument, from_: FromOption = None) -> None:
    """Print a table of the cameras, the world frame and the trigger."""
    rig, fmt = _load(file, from_)
    centers = rig.centers_world()  # (C, 3)
    centroid = centers.mean(axis=0)
    table = Table(title=f"{file} ({fmt}, {len(rig)} cameras)")
    columns: tuple[tuple[str, JustifyMethod], ...] = (
        ("#", "right"), ("name", "left"), ("size", "right"), ("fx", "right"), ("fy", "right"),
        ("cx", "right"), ("cy", "right"), ("distortion", "left"), ("centre (m)", "right"),
        ("to centroid (m)", "right"), ("serial", "left"))
    for col, justify in columns:
        table.add_column(col, justify=justify, no_wrap=col in ("name", "centre (m)"))
    for i, (cam, c) in enumerate(zip(rig, centers, strict=True)):
        dist = _dist_text(cam.dist) if cam.is_opencv else cam.model
        table.add_row(str(i), cam.name, f"{cam.width}x{cam.height}", f"{cam.fx:.2f}",
                      f"{cam.fy:.2f}", f"{cam.cx:.2f}", f"{cam.cy:.2f}", dist,
                      f"({c[0]:+.3f}, {c[1]:+.3f}, {c[2]:+.3f})",
                      f"{np.linalg.norm(c - centroid):.3f}", cam.serial or "-")
    console = _console()
    console.print(table)
    console.print(f"world frame: {rig.world.kind} (up {rig.world.up}): {rig.world.description}",
                  markup=False)
    console.print(f"trigger: {rig.trigger.source} at {rig.trigger.frame_rate_hz:g} Hz",
                  markup=False)


def check_plausible(rig: Rig) -> None:
    """Raise :class:`StudioError` for a rig that reads but cannot be right: a principal point
    far outside its image, or two cameras at the same place."""
    for cam in rig:
        w, h = cam.image_size
        if not (-_PP_MARGIN * w <= cam.cx <= (1 + _PP_MARGIN) * w
                and -_PP_MARGIN * h <= cam.cy <= (1 + _PP_MARGIN) * h):
            raise StudioError(f"camera {cam.name!r}: principal point ({cam.cx:.1f}, {cam.cy:.1f})"
                              f" is far outside the {w}x{h} image; check K and image_size")
    centers = rig.centers_world()
    for i in range(len(rig)):
        for j in range(i + 1, len(rig)):
            if np.linalg.norm(centers[i] - centers[j]) < 1e-6:
                raise StudioError(f"cameras {rig[i].name!r} and {rig[j].name!r} are at the same "
                                  f"position; check their R and t")


@app.command()
def validate(file: FileArgument, from_: FromOption = None) -> None:
    """Check a calibration file: exit 0 with "ok: ..." or print one error and exit 2."""
    rig, fmt = _load(file, from_)
    check_plausible(rig)
    names = rig.names
    span = names[0] if len(names) == 1 else f"{names[0]} ... {names[-1]}"
    typer.echo(f"ok: {len(rig)} cameras ({span}), {fmt} format, world frame {rig.world.kind}")


@app.command()
def convert(
    input_: Annotated[Path, typer.Argument(metavar="IN", help="Input file or folder.",
                                           show_default=False)],
    output: Annotated[Path, output_option("Output file or folder.")],
    to: Annotated[str, typer.Option("--to", help=f"Output format ({', '.join(FORMATS)}).",
                                    show_default=False)],
    from_: FromOption = None,
    force: Annotated[bool, typer.Option("--force", help="Replace an existing output.")] = False,
) -> None:
    """Convert a rig file to another format, atomically (never a half-written output)."""
    check_format(to, output)
    rig, fmt = _load(input_, from_)
    if output.exists() and not force:
        raise ConfigError(f"{output} already exists; pass --force to replace it")
    try:
        write_rig(rig, output, to, overwrite=force)
    except OSError as err:
        raise StudioError(f"cannot write {output}: {err.strerror or err}") from None
    typer.echo(f"wrote {output} ({to}, {len(rig)} cameras, from {fmt})")
