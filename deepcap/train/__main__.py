"""``python -m deepcap.train`` (and ``torchrun ... -m deepcap.train``): ``studio train``."""

from __future__ import annotations

import sys

import typer

from deepcap.train.cli import train


def main(argv: list[str] | None = None) -> int:
    from rig.cli.main import EXIT_USER_ERROR
    from rig.errors import StudioError

    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    app.command()(train)
    try:
        app(args=argv, standalone_mode=True)
    except SystemExit as exit_:
        code = exit_.code
        return code if isinstance(code, int) else (0 if code is None else 1)
    except StudioError as err:
        import os

        if os.environ.get("STUDIO_DEBUG"):
            raise
        print(f"error: {err}", file=sys.stderr)
        return EXIT_USER_ERROR
    return 0


if __name__ == "__main__":
    sys.exit(main())
