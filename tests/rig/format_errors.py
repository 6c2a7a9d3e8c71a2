"""Checks the file-format tests share: a bad file is one FileFormatError that names the file
(and, where it can, the camera and the field), and a refused write leaves nothing behind."""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import pytest

from rig.errors import FileFormatError, StudioError


def assert_names(err: FileFormatError, path: Path, camera: str | None = None,
                 field: str | None = None) -> None:
    """``err`` names ``path``, ``camera`` and ``field``: in its attributes, and in its message
    (the camera and the field quoted) where they are not ``None``."""
    assert err.path == path and str(path) in str(err)
    assert (err.camera, err.field) == (camera, field)
    for named in (camera, field):
        if named is not None:
            assert repr(named) in str(err)


def read_refused(read: Callable[[Path], Any], path: Path, text: str,
                 match: str | None = None) -> FileFormatError:
    """``text`` written to ``path`` and ``read`` from it: a FileFormatError (matching
    ``match``) that names the file, returned for the test's own checks."""
    path.write_text(text)
    with pytest.raises(FileFormatError, match=match) as info:
        read(path)
    assert info.value.path == path and str(path) in str(info.value)
    return info.value


def write_refused(write: Callable[[Any, Path], Any], rig: Any, path: Path, match: str) -> None:
    """``write(rig, path)`` refused with a StudioError matching ``match``, and ``path``'s
    folder (empty before) still empty: atomic, no file and no temporary left behind."""
    with pytest.raises(StudioError, match=match):
        write(rig, path)
    assert list(path.parent.iterdir()) == []
