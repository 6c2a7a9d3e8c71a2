"""``python -m deepcap.train`` (and ``torchrun ... -m deepcap.train``): ``studio train``."""

from __future__ import annotations

import sys

import typer

from deepcap.train.cli import train


def main(argv: list[str] | None = None) -> int:
    from rig.cli.main import run_app

    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    app.command()(train)
    return run_app(app, argv)


if __name__ == "__main__":
    sys.exit(main())
