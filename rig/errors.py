"""Typed errors shared by the whole suite.

Library code raises these with the fix in the message (which file, which camera, what was
expected); only the CLI turns them into a one-line message and a non-zero exit code.
"""

from __future__ import annotations

import errno
from pathlib import Path
from typing import TypeGuard

DISK_FULL_ERRNOS = (errno.ENOSPC, errno.EDQUOT, errno.EFBIG)
"""A full disk, a full quota, a file-size limit (RLIMIT_FSIZE): the same to a writer."""


class StudioError(Exception):
    """Base class of every error the suite raises on purpose. The CLI prints ``str(err)``."""


class ShapeError(StudioError, ValueError):
    """An array or tensor argument has the wrong shape or dtype."""


class FileFormatError(StudioError):
    """A file is malformed, incomplete or inconsistent.

    The message always names the file, and the camera and field where they are known.
    """

    def __init__(
        self,
        path: str | Path | None,
        message: str,
        *,
        camera: str | None = None,
        field: str | None = None,
    ) -> None:
        self.path = None if path is None else Path(path)
        self.camera = camera
        self.field = field
        self.detail = message
        where = [] if path is None else [str(path)]
        if camera is not None:
            where.append(f"camera {camera!r}")
        if field is not None:
            where.append(f"field {field!r}")
        super().__init__(f"{': '.join(where) + ': ' if where else ''}{message}")


class ConfigError(StudioError):
    """A command-line argument or configuration value is invalid."""


class DiskFullError(StudioError):
    """A file could not be written: its disk (or quota, or file-size limit) is full. What was
    written before is intact (atomic writes); the half-written file was removed.

    ``err`` is the write's ``OSError``, or, for a writer that stopped itself (the recorder, on a
    full disk or its byte budget), the whole message, saying what was kept."""

    def __init__(self, path: str | Path | None, err: OSError | str) -> None:
        self.path = None if path is None else Path(path)
        if isinstance(err, str):
            super().__init__(err)
            return
        where = f"{path}: " if path is not None else ""
        super().__init__(f"{where}the disk is full ({err.strerror or err}); free some space "
                         f"or write elsewhere")


def is_disk_full(err: BaseException) -> TypeGuard[OSError]:
    """Is ``err`` an OSError of a full disk (:data:`DISK_FULL_ERRNOS`)?"""
    return isinstance(err, OSError) and err.errno in DISK_FULL_ERRNOS


def check_shape(array, shape: tuple, name: str) -> None:
    """Raise :class:`ShapeError` unless ``array.shape`` matches ``shape``.

    ``shape`` holds ints for fixed sizes, ``None`` for any size, and may start with ``...``
    for any number of leading batch dimensions. Works for numpy arrays and torch tensors.
    """
    actual = tuple(array.shape)
    if shape and shape[0] is Ellipsis:
        tail = shape[1:]
        ok = len(actual) >= len(tail) and all(
            want is None or want == got for want, got in zip(tail, actual[len(actual) - len(tail):])
        )
    else:
        ok = len(actual) == len(shape) and all(
            want is None or want == got for want, got in zip(shape, actual)
        )
    if not ok:
        pretty = "(" + ", ".join("*" if s is Ellipsis else ("?" if s is None else str(s))
                                 for s in shape) + ")"
        raise ShapeError(f"{name} must have shape {pretty}, got {actual}")
