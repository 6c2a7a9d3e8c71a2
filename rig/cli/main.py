"""Entry point of the ``studio`` console command.

Sub-commands are registered under the ``studio.commands`` entry-point group (pyproject.toml):
a Typer app becomes a command group (``studio rig show``), a plain function a single command
(``studio track``). Library errors (:class:`rig.errors.StudioError`) become one line on stderr and
exit code 2; a traceback only appears for genuine bugs or with ``STUDIO_DEBUG=1``.
"""

from __future__ import annotations

import os
import sys
from importlib.metadata import entry_points

import typer

from rig.errors import DiskFullError, StudioError, is_disk_full

EXIT_USER_ERROR = 2


def build_app() -> typer.Typer:
    app = typer.Typer(
        name="studio",
        help="Studio suite: calibrate, record and key a multi-camera studio; "
             "build and run DeepCap.",
        no_args_is_help=True,
        pretty_exceptions_enable=False,
        add_completion=False,
        context_settings={"help_option_names": ["-h", "--help"]},
    )
    eps = sorted(entry_points(group="studio.commands"), key=lambda e: e.name)
    for ep in eps:
        try:
            sub = ep.load()
        except ModuleNotFoundError as err:
            # only a sub-command whose own module is missing is skipped; a missing dependency
            # inside an existing module is a real bug and propagates
            if err.name is None or not (ep.module + ".").startswith(err.name + "."):
                raise
            print(f"warning: sub-command {ep.name!r} unavailable: module {ep.module} not found",
                  file=sys.stderr)
            continue
        if isinstance(sub, typer.Typer):
            app.add_typer(sub, name=ep.name, short_help=short_help(sub.info.help))
        else:
            app.command(name=ep.name, short_help=short_help(sub.__doc__))(sub)
    return app


def short_help(text: object) -> str | None:
    """The first paragraph of a command's help as one line, for ``studio --help``'s list
    (the docstring's own line breaks would otherwise break that list's lines mid-sentence)."""
    if not isinstance(text, str) or not text.strip():
        return None
    return " ".join(text.strip().split("\n\n")[0].split())


def main(argv: list[str] | None = None) -> int:
    return run_app(build_app(), argv)


def run_app(app: typer.Typer, argv: list[str] | None = None) -> int:
    """Run a Typer app the suite's way: a ``StudioError`` (or an ``OSError`` of a full disk) is
    one ``error:`` line and exit code 2 (a traceback with ``STUDIO_DEBUG=1``), Ctrl-C exit code
    130."""
    try:
        app(args=argv, standalone_mode=True)
    except SystemExit as exit_:
        code = exit_.code
        return code if isinstance(code, int) else (0 if code is None else 1)
    except StudioError as err:
        if os.environ.get("STUDIO_DEBUG"):
            raise
        print(f"error: {err}", file=sys.stderr)
        return EXIT_USER_ERROR
    except OSError as err:
        # a full disk is the machine's state, not a bug: one line, wherever it was hit (the
        # atomic writers name their file themselves, as a DiskFullError)
        if not is_disk_full(err) or os.environ.get("STUDIO_DEBUG"):
            raise
        print(f"error: {DiskFullError(err.filename, err)}", file=sys.stderr)
        return EXIT_USER_ERROR
    except KeyboardInterrupt:
        print("interrupted", file=sys.stderr)
        return 130
    return 0


if __name__ == "__main__":  # pragma: no cover
    sys.exit(main())
