"""Checks shared by the calibration file formats: the numbers of a line of a text format
(COLMAP's ``cameras.txt`` / ``images.txt``, the Skeletool ``.calibration``), and the rule
that no two cameras of a file share a name (calibration files and ``STUDIO.yaml``). Every
failure is a :class:`~rig.errors.FileFormatError` naming the file, the camera and the field.
"""

from __future__ import annotations

from collections.abc import Sequence
from pathlib import Path
from typing import Protocol

import numpy as np

from rig.errors import FileFormatError


class Named(Protocol):
    """Anything with a ``name`` (a :class:`rig.camera.Camera`, a ``STUDIO.yaml`` camera entry)."""

    @property
    def name(self) -> str: ...


def parse_numbers(tokens: Sequence[str], path: Path, line: int, *, camera: str | None,
                  field: str) -> list[float]:
    """The finite numbers ``tokens`` of line ``line`` of ``path`` (FileFormatError otherwise:
    a token that is not a number, NaN or infinity)."""
    try:
        values = [float(t) for t in tokens]
    except ValueError:
        raise FileFormatError(path, f"line {line}: expected numbers, got {' '.join(tokens)!r}",
                              camera=camera, field=field) from None
    if not all(np.isfinite(values)):
        raise FileFormatError(path, f"line {line}: contains NaN or infinity", camera=camera,
                              field=field)
    return values


def check_unique_names(cameras: Sequence[Named], path: Path | Sequence[Path] | None, *,
                       field: str = "name", what: str = "camera name") -> None:
    """FileFormatError at the first camera whose name an earlier one has: in ``path``, in
    ``path[i]`` where each camera ``i`` has its own file (a list), or in no file (None);
    ``what`` is the name as the format calls it ("camera serial"), ``field`` where the format
    keeps it."""
    seen: set[str] = set()
    for i, cam in enumerate(cameras):
        if cam.name in seen:
            where = path if path is None or isinstance(path, Path) else path[i]
            raise FileFormatError(where,
                                  f"{what} used more than once", camera=cam.name, field=field)
        seen.add(cam.name)
