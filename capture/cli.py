"""``studio record`` and ``studio session info | verify | export``.

Thin entry points: library errors (:class:`rig.errors.StudioError`) reach ``rig.cli.main``,
which prints one line and exits with code 2. ``studio session verify`` exits 1 when it finds
problems; ``studio record`` exits 130 after a clean stop on Ctrl-C or SIGTERM.
"""

from __future__ import annotations

import signal
import threading
from pathlib import Path
from typing import Annotated

import typer
from rich.console import Console
from rich.table import Table

from rig.errors import ConfigError, DiskFullError, FileFormatError, StudioError

EXIT_PROBLEMS = 1
EXIT_INTERRUPTED = 130


def _console() -> Console:
    console = Console()
    return console if console.is_terminal else Console(width=200)


# --------------------------------------------------------------------------------- record


def record(
    studio: Annotated[Path, typer.Argument(help="Studio configuration (STUDIO.yaml).",
                                           show_default=False)],
    session: Annotated[Path, typer.Option("--session", help="Session folder to create.",
                                          show_default=False)],
    frames: Annotated[int | None, typer.Option("--frames", help="Stop after N trigger pulses "
                                               "(trigger indices 0..N-1).")] = None,
    seconds: Annotated[float | None, typer.Option("--seconds", help="Stop after S seconds.")]
    = None,
    take: Annotated[str | None, typer.Option("--take", help="Take name for the manifest.")]
    = None,
    subject: Annotated[str | None, typer.Option("--subject", help="Subject name.")] = None,
    compress: Annotated[str, typer.Option("--compress", help="none or zstd (lossless; Bayer "
                                          "planes split first).")] = "none",
    host: Annotated[str | None, typer.Option("--host", help="Name of this capture host in the "
                                             "session (default: the host name).")] = None,
    ring_seconds: Annotated[float, typer.Option("--ring-seconds", help="RAM buffer per camera, "
                                                "seconds.")] = 4.0,
    calibration: Annotated[Path | None, typer.Option("--calibration", help="calibration.yaml "
                                                     "to store in the session (default: the "
                                                     "studio configuration's).")] = None,
) -> None:
    """Record the studio's cameras, synchronized by the trigger box, into a session folder.

    Cameras are armed first and the trigger box started last; without --frames or --seconds
    the recording runs until Ctrl-C. Prints live status, then the diagnostics summary.
    """
    from capture.record.drivers import build_studio_hardware
    from capture.record.recorder import RecordConfig, Recorder
    from capture.record.status import StatusDisplay
    from rig.studio_config import read_studio_config

    if compress not in ("none", "zstd"):
        raise ConfigError(f"--compress must be 'none' or 'zstd', got {compress!r}")
    if session.exists() and not session.is_dir():
        raise ConfigError(f"--session {session} exists and is not a folder")
    config = read_studio_config(studio)
    if calibration is not None:
        if not calibration.is_file():
            raise ConfigError(f"--calibration {calibration} not found")
    else:
        calibration = config.calibration_path()
        if calibration is not None and not calibration.is_file():
            raise FileFormatError(studio, f"calibration file {calibration} not found",
                                  field="calibration")
    cfg = RecordConfig(compress=compress,  # type: ignore[arg-type]  # RecordConfig checks it
                       host=host, ring_seconds=ring_seconds)
    hw = build_studio_hardware(config)
    loose = sorted(n for n, s in hw.settings.items() if s.trigger_source != "line")
    if loose:
        how = ("software trigger, no trigger box" if config.trigger_box.driver == "none"
               else "free-run")
        typer.echo(f"warning: not hardware-synchronized: cameras {', '.join(loose)} ({how}); "
                   f"see docs/recording.md#synchronization", err=True)
    stop = threading.Event()
    old_term = signal.signal(signal.SIGTERM, lambda *_: stop.set())
    try:
        recorder = Recorder(session, hw.cameras, hw.trigger_box, rate_hz=hw.rate_hz,
                            settings=hw.settings, config=cfg,
                            rig_cameras=[c.name for c in config.cameras], take=take,
                            subject=subject, studio_config=studio, calibration=calibration,
                            drivers=hw.drivers)
        with StatusDisplay() as show:
            result = recorder.run(frames=frames, seconds=seconds, stop=stop, on_status=show)
    finally:
        signal.signal(signal.SIGTERM, old_term)
        hw.close()
    typer.echo(result.text, nl=False)
    for p in result.problems:
        typer.echo(f"warning: {p}", err=True)
    kept = result.report["totals"]["frames"]
    if result.state == "disk-full":
        raise DiskFullError(session, f"{result.reason}; the session keeps the {kept} frames "
                                     f"written before ({session})")
    if result.state == "interrupted":
        typer.echo(f"interrupted ({result.reason}); {kept} frames kept in {session}", err=True)
        raise typer.Exit(EXIT_INTERRUPTED)
    if result.state != "complete":
        raise StudioError(f"recording stopped: {result.state}: {result.reason}; {kept} frames "
                          f"kept in {session}")
    typer.echo(f"recorded {kept} frames into {session}")


# -------------------------------------------------------------------------------- session

session_app = typer.Typer(help="Recorded sessions: summary, verification, image export.",
                          no_args_is_help=True)
DirArg = Annotated[Path, typer.Argument(help="Session folder.", show_default=False)]


def _or_dash(value) -> str:
    return "-" if value is None else str(value)


@session_app.command("info")
def info(directory: DirArg) -> None:
    """Print the session's manifest summary and a table of its cameras."""
    from capture.record.diagnostics import analyze_camera, ranges_text
    from rig.formats.session import open_session

    with open_session(directory) as s:
        m = s.manifest
        console = _console()
        console.print(f"session {directory}: take {m['take'] or '-'}, subject "
                      f"{m['subject'] or '-'}, started {m['start_time_utc']}")
        for host, part in s.parts.items():
            trig = part.get("trigger") or {}
            console.print(f"  host {host}: {part.get('status')}, cameras "
                          f"{', '.join(part.get('cameras', []))}, trigger "
                          f"{trig.get('rate_hz') or '-'} Hz, software "
                          f"{(part.get('software') or {}).get('version')}")
        console.print(f"  calibration: {s.calibration_path or '-'}")
        pulses = s.pulses()
        union = s.frames()
        expected = int(pulses[-1, 0]) + 1 if pulses is not None and len(pulses) else (
            int(union[-1]) + 1 if union.size else 0)
        for part in s.parts.values():
            if part.get("frames_expected") is not None:
                expected = min(expected, int(part["frames_expected"]))
        console.print(f"  trigger indices: {union.size} with at least one image; "
                      f"{expected} expected")
        table = Table()
        for col in ("camera", "host", "size", "format", "codec", "frames", "first", "last",
                    "missing", "incomplete", "MB", "gaps"):
            table.add_column(col, justify="left" if col in ("camera", "host", "format",
                                                            "codec", "gaps") else "right")
        rate = next((p.get("trigger", {}).get("rate_hz") for p in s.parts.values()
                     if (p.get("trigger") or {}).get("rate_hz")), None) or 1.0
        for cam in s.cameras:
            ci = s.camera_info(cam)
            a = analyze_camera(cam, s.index(cam), expected, None, 1e9 / rate, None)
            size = sum(p.stat().st_size for p in (s.path / "cameras" / cam).glob("chunk-*"))
            table.add_row(cam, ci.host, f"{ci.image_size[0]}x{ci.image_size[1]}",
                          ci.pixel_format, ci.codec, str(a["frames"]),
                          _or_dash(a["first_trigger_index"]), _or_dash(a["last_trigger_index"]),
                          str(a["missing"]), str(a["status_counts"].get("incomplete", 0)),
                          f"{size / 1e6:.1f}", ranges_text(a["missing_ranges"], 4) or "-")
        console.print(table)
        for cam, why in s.not_started.items():
            console.print(f"  {cam}: never started ({why}): the recorder stopped before it "
                          f"opened the camera's stream; no frames")


@session_app.command("verify")
def verify(
    directory: DirArg,
    repair: Annotated[bool, typer.Option("--repair", help="Cut torn tails, rebuild indices "
                                         "from the chunks, mark crashed parts recovered.")]
    = False,
    quick: Annotated[bool, typer.Option("--quick", help="Check headers only, not payload "
                                        "checksums.")] = False,
) -> None:
    """Rebuild every index from the chunks and report what exists per camera; exit 0 when
    consistent, 1 with the list of problems otherwise."""
    from capture.session.verify import verify_session

    report = verify_session(directory, repair=repair, check_payloads=not quick)
    typer.echo(report.text(), nl=False)
    if not report.ok:
        raise typer.Exit(EXIT_PROBLEMS)


@session_app.command("export")
def export(
    directory: DirArg,
    images: Annotated[Path, typer.Option("--images", help="Output folder: "
                                         "OUT/<camera>/<frame:06d>.png.", show_default=False)],
    cameras: Annotated[list[str] | None, typer.Option("--cameras", help="Cameras to export "
                                                      "(repeat or comma-separate; default "
                                                      "all).")] = None,
    frames: Annotated[str | None, typer.Option("--frames", help="Trigger indices A:B (B "
                                               "excluded), A:, :B or N.")] = None,
    raw: Annotated[bool, typer.Option("--raw", help="Keep Bayer mosaics (no demosaicing; "
                                                     "YUV422_8 is written as RGB).")]
    = False,
    force: Annotated[bool, typer.Option("--force", help="Write into a non-empty folder.")]
    = False,
) -> None:
    """Write frames as PNG images named by trigger index."""
    from capture.session.export import export_images, parse_frame_range
    from rig.formats.session import open_session

    names = [n.strip() for c in (cameras or []) for n in c.split(",") if n.strip()]
    with open_session(directory) as s:
        crashed = [h for h, m in s.parts.items() if m.get("status") == "recording"]
        if crashed:
            typer.echo(f"warning: part {crashed[0]!r} is still marked 'recording' (its recorder "
                       f"was killed): the indices may lag the chunks; `studio session verify "
                       f"--repair {directory}` first exports every frame on disk", err=True)
        counts = export_images(s, images, cameras=names or None,
                               frames=parse_frame_range(frames), raw=raw, overwrite=force)
        not_started = list(s.not_started)
    typer.echo(f"wrote {sum(counts.values())} images to {images} ("
               + ", ".join(f"{c}: {n}" for c, n in counts.items()) + ")")
    if not_started and not names:
        typer.echo(f"cameras that never started (no frames): {', '.join(not_started)}")
