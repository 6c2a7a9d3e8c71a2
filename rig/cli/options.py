"""What several ``studio`` commands share on their command line, defined once: the arguments and
options that mean the same in each (one help text), and the conversions behind them.

A command declares a shared option by its type, ``device: Device = "auto"``; the default stays
in the command's signature, where ``--help`` shows it. Options whose help differs from command
to command (``--force``, ``--frames``, ``--calibration``, ...) stay in the command: their text
says what they do there. The conversions raise :class:`rig.errors.ConfigError` naming the
option, which ``rig.cli.main.run_app`` prints as one line with exit code 2.
"""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer
from typer.models import OptionInfo

from rig.errors import ConfigError

Device = Annotated[str, typer.Option("--device", help="cpu, cuda or auto.")]
"""``--device``: a torch device, or ``auto`` (CUDA where there is one); see :func:`resolve_device`."""
Threads = Annotated[int, typer.Option("--threads", help="CPU threads of torch (0 = torch's "
                                      "default).")]
"""``--threads``: see :func:`set_torch_threads`."""
DatasetArgument = Annotated[Path, typer.Argument(help="A training set from `studio dataset` "
                                                 "(docs/dataset-format.md).",
                                                 show_default=False)]
"""A training set, the input of ``studio train`` and ``studio track``."""
DatasetSubject = Annotated[Path | None, typer.Option("--subject", help="Subject folder (default: "
                                                     "the dataset's copy).")]
"""``--subject`` of the commands that read a training set (which holds a copy)."""
FramesArgument = Annotated[Path, typer.Argument(help="A recorder session or an image folder "
                                                "CAPTURE/<camera>/<frame:06d>.png.",
                                                show_default=False)]
"""A recording: a session, or an image folder (``rig.formats.frames.open_frames``)."""
ModelArgument = Annotated[Path, typer.Argument(help="A model folder from `studio train`.",
                                               show_default=False)]
"""A model folder, the input of ``studio infer`` and ``studio finetune``."""
Camera = Annotated[str | None, typer.Option("--camera", help="The camera of a source with "
                                            "several.")]
"""``--camera`` of the monocular commands (``studio infer``, ``studio finetune``)."""
Masks = Annotated[Path | None, typer.Option("--masks", help="Person masks "
                                            "MASKS/<camera>/<frame>.png.")]
"""``--masks`` of the monocular commands."""
MonocularKeypoints = Annotated[Path | None, typer.Option("--keypoints", help="keypoints.npz "
                                                         "(default: MediaPipe, run here).")]
"""``--keypoints`` of the monocular commands (detected on the fly without)."""


def output_option(help: str) -> OptionInfo:
    """``-o/--output``, required, with the command's own ``help`` (what the folder or file
    holds): ``output: Annotated[Path, output_option("Model folder to write.")]``."""
    return typer.Option("-o", "--output", help=help, show_default=False)


def resolve_device(device: str) -> str:
    """The torch device of ``--device``: ``auto`` is ``cuda`` where a CUDA device is available,
    else ``cpu``; a ``cuda`` device without one is a :class:`ConfigError`."""
    import torch

    if device == "auto":
        return "cuda" if torch.cuda.is_available() else "cpu"
    if device.startswith("cuda") and not torch.cuda.is_available():
        raise ConfigError("--device cuda: no CUDA device is available (use --device cpu)")
    return device


def set_torch_threads(threads: int) -> None:
    """``--threads``: torch's CPU threads; 0 leaves torch's default."""
    if threads:
        import torch

        torch.set_num_threads(threads)


def camera_names(text: str | None) -> list[str] | None:
    """``--cameras a,b``: the comma-separated names, blanks dropped; ``None`` (every camera)
    without the option."""
    return [c.strip() for c in text.split(",") if c.strip()] if text else None


def frame_range(text: str | None) -> tuple[int | None, int | None]:
    """``--frames FIRST:STOP`` -> ``(first, stop)``, STOP excluded, either side may be empty
    (``None``: no bound); ``None`` or ``""``: every frame."""
    if not text:
        return None, None
    try:
        a, _, b = text.partition(":")
        return (int(a) if a else None), (int(b) if b else None)
    except ValueError:
        raise ConfigError(f"--frames must look like FIRST:STOP (trigger indices, STOP "
                          f"excluded; either may be empty), got {text!r}") from None


__all__ = ["Camera", "DatasetArgument", "DatasetSubject", "Device", "FramesArgument", "Masks",
           "ModelArgument", "MonocularKeypoints", "Threads", "camera_names", "frame_range",
           "output_option", "resolve_device", "set_torch_threads"]
