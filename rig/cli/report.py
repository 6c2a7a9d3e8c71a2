"""``studio report DEMO_DIR [--truth SESSION/ground_truth] [-o DEMO_DIR/report.html]``: one
self-contained HTML page of a ``studio demo`` output folder (docs/report.md).

The page is read in a browser: every picture is embedded as a base64 data URI (JPEG for frames
and overlays, PNG for plots, masks and error images), there is no script and no external
resource. Each section appears when its inputs exist; a stage that did not run gives a one-line
note, and a file a section cannot read gives that section's one-line note (the error names the
file) instead of stopping the page.

What it reads: only files, each through the suite's reader of its format (calibration.yaml:
:mod:`rig.formats.studio`; sessions and frames: :mod:`rig.formats.frames` /
:mod:`rig.formats.session`; masks and photos: ``ImageFolderSource``; ``.npz``:
:mod:`rig.formats.arrays`; YAML and JSON: the safe loaders; the subject:
:mod:`rig.formats.subject`). The stages' packages (``calibrate``, ``capture``, ``deepcap``) are
not imported: their outputs are files with documented formats. The simulator's truth is read only
where the user names it with ``--truth`` (the session's ``ground_truth/``), and only to score the
keying masks; the tracking and evaluation scores on the page are those the stages wrote with
their own ``--truth``. Nothing else under a ``ground_truth/`` folder is opened or listed.

The tracking and inference strips draw each result's mesh over its input frames, cropped
around the subject (:func:`rig.cli.report_html.draw_mesh`). Modules: this one (the command and the
page), :mod:`rig.cli.report_inputs` (the demo folder's files), :mod:`rig.cli.report_studio` and
:mod:`rig.cli.report_model` (the sections), :mod:`rig.cli.report_html` (the page's building
blocks: pictures, tables, Markdown, crops).
"""

from __future__ import annotations

import datetime as _dt
import re
from collections.abc import Callable
from pathlib import Path
from typing import Annotated

import typer

from rig.cli.report_html import CSS, Section, esc
from rig.cli.report_inputs import Demo, read_stages
from rig.cli.report_model import (
    section_evaluation,
    section_export,
    section_inference,
    section_tracking,
    section_training,
)
from rig.cli.report_studio import (
    section_calibration,
    section_keying,
    section_keypoints,
    section_recording,
    section_stages,
    section_template,
)
from rig.errors import ConfigError, StudioError

# a group with only a callback, as ``studio demo``; interspersed arguments so that options may
# follow DEMO_DIR (a group otherwise takes what follows its argument for a sub-command's)
app = typer.Typer(help="Write one self-contained HTML page of a `studio demo` folder.",
                  invoke_without_command=True, subcommand_metavar="",
                  context_settings={"allow_interspersed_args": True})

PAGE_BUDGET_BYTES = 15_000_000
"""The page must stay small enough to mail and open quickly (issue 14: under ~15 MB)."""

SECTIONS: tuple[tuple[str, Callable[[Demo], Section]], ...] = (
    ("Stages", section_stages), ("Calibration", section_calibration),
    ("Recording", section_recording), ("Keying", section_keying),
    ("Keypoints", section_keypoints), ("Template and character", section_template),
    ("Multi-view tracking", section_tracking), ("Training", section_training),
    ("Monocular inference (held-out take)", section_inference),
    ("Evaluation (the paper's tables)", section_evaluation), ("Export", section_export))
"""The page's sections in order: title and the function that makes the body."""


def build_page(demo: Demo) -> tuple[str, list[Section]]:
    """The page's HTML and its sections."""
    sections = []
    for title, make in SECTIONS:
        try:
            s = make(demo)
        except StudioError as err:  # one unreadable input costs its section, not the page
            demo.warnings.append(f"{title}: {err}")
            s = Section(f'<p class="bad">Could not be shown: {esc(err)}</p>')
        s.title = title
        sections.append(s)
    anchors = [re.sub(r"[^a-z0-9]+", "-", s.title.lower()).strip("-") for s in sections]
    nav = "<nav>" + "".join(f'<a href="#{a}">{esc(s.title)}</a>'
                            for a, s in zip(anchors, sections)) + "</nav>"
    truth = ("The simulator's ground truth (<code>--truth " + esc(demo.shown(demo.truth)) +
             "</code>) is read only to score the keying masks." if demo.truth is not None else
             "No ground truth was given (<code>--truth</code>): the keying masks are not "
             "scored.")
    head = (f"<h1>Studio demo report</h1><p>{esc(demo.path)}, written "
            f"{_dt.datetime.now(_dt.UTC).strftime('%Y-%m-%d %H:%M UTC')}. Every figure comes "
            f"from the stages' own output files. {truth} The tracking and evaluation scores are "
            "those the stages wrote, each against the truth given to it.</p>")
    body = "".join(f'<section id="{a}"><h2>{esc(s.title)}</h2>{s.body}</section>'
                   for a, s in zip(anchors, sections))
    page = (f'<!doctype html>\n<html lang="en"><head><meta charset="utf-8">'
            f'<meta name="viewport" content="width=device-width, initial-scale=1">'
            f"<title>Studio demo report</title><style>{CSS}</style></head>"
            f"<body>{head}{nav}{body}</body></html>\n")
    return page, sections


@app.callback()
def report(
    demo_dir: Annotated[Path, typer.Argument(help="The output folder of `studio demo`.",
                                             show_default=False)],
    truth: Annotated[Path | None, typer.Option(
        "--truth", help="The simulated session's ground_truth/ folder: scores the keying "
                        "masks (read for that only).")] = None,
    output: Annotated[Path | None, typer.Option(
        "-o", "--output", help="The page to write (default DEMO_DIR/report.html).")] = None,
) -> None:
    """Write one self-contained HTML page of a demo folder: the calibration verdict and plots,
    the recording's diagnostics, keying examples with their errors, the template, tracking and
    inference strips, the paper's tables, and each stage's time and settings."""
    stages = read_stages(demo_dir)
    if truth is not None and not truth.is_dir():
        raise ConfigError(f"--truth {truth}: not a folder (expected the simulated session's "
                          f"ground_truth/, with masks/<camera>/<frame>.png)")
    out = output if output is not None else demo_dir / "report.html"
    demo = Demo(demo_dir, truth, out.parent, stages)
    page, sections = build_page(demo)
    if len(page) > PAGE_BUDGET_BYTES:
        raise ConfigError(f"the page would be {len(page) / 1e6:.1f} MB, over the "
                          f"{PAGE_BUDGET_BYTES / 1e6:.0f} MB budget")
    from rig.fileio import atomic_write_text

    atomic_write_text(out, page)
    for w in demo.warnings:
        typer.echo(f"warning: {w}", err=True)
    skipped = [s.title for s in sections if not s.ran]
    typer.echo(f"wrote {out}: {len(page) / 1e6:.1f} MB, {demo.images.count} pictures, "
               f"{len(sections) - len(skipped)} of {len(sections)} sections"
               + (f" (not run: {', '.join(skipped)})" if skipped else ""))
