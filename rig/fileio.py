"""Atomic file output: write to a temporary sibling, fsync, rename. Never half-written files."""

from __future__ import annotations

import contextlib
import hashlib
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from rig.errors import DiskFullError, is_disk_full


@contextlib.contextmanager
def atomic_path(path: str | Path, *, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it onto ``path`` if the block succeeds.

    The temporary keeps ``path``'s suffix (or ``suffix``) so that libraries that pick a format
    from the extension (OpenCV, trimesh) still work. On an exception the temporary is removed
    and ``path`` is left untouched.
    """
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    fd, tmp = tempfile.mkstemp(
        prefix=f".{path.name}.", suffix=".tmp" + (suffix if suffix is not None else path.suffix),
        dir=path.parent,
    )
    os.close(fd)
    tmp_path = Path(tmp)
    # mkstemp creates 0600; give the file the permissions a plain open() would (umask applies)
    umask = os.umask(0)
    os.umask(umask)
    os.chmod(tmp_path, 0o666 & ~umask)
    try:
        yield tmp_path
        with open(tmp_path, "rb") as fh:
            os.fsync(fh.fileno())
        os.replace(tmp_path, path)
    except BaseException as err:
        with contextlib.suppress(FileNotFoundError):
            tmp_path.unlink()
        if is_disk_full(err):
            raise DiskFullError(path, err) from err  # one line naming the file, not a traceback
        raise


def atomic_write_text(path: str | Path, text: str) -> None:
    """Write ``text`` (UTF-8) to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_text(text, encoding="utf-8")


def atomic_write_bytes(path: str | Path, data: bytes) -> None:
    """Write ``data`` to ``path`` atomically."""
    with atomic_path(path) as tmp:
        tmp.write_bytes(data)


@contextlib.contextmanager
def atomic_dir(path: str | Path, *, overwrite: bool = False) -> Iterator[Path]:
    """Yield a temporary directory beside ``path``; rename it onto ``path`` on success.

    Raises :class:`FileExistsError` when ``path`` exists and ``overwrite`` is false.
    """
    path = Path(path)
    if path.exists() and not overwrite:
        raise FileExistsError(f"{path} already exists")
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
    except BaseException as err:
        shutil.rmtree(tmp, ignore_errors=True)
        if is_disk_full(err):
            raise DiskFullError(path, err) from err
        raise


def atomic_write_image(path: str | Path, image, params: tuple[int, ...] = ()) -> None:
    """Encode ``image`` (OpenCV's channel order) in the format of ``path``'s extension and write
    it atomically. Encoded in memory and written by Python, never by ``cv2.imwrite``: that one
    ignores a failed flush, and on a full disk reported success for 584 of 600 PNGs it left
    torn."""
    import cv2

    from rig.errors import FileFormatError

    ok, buf = cv2.imencode(Path(path).suffix or ".png", image, list(params))
    if not ok:
        raise FileFormatError(path, "OpenCV could not encode the image")
    atomic_write_bytes(path, buf.tobytes())


#: what atomic_path and atomic_dir name their temporaries, ``.<name>.<random>.tmp[<suffix>]``,
#: and what safetensors' ``save_file`` (Rust's tempfile crate) writes before its own rename,
#: ``.tmp<6 random>``
_TEMPORARY = re.compile(r"^(\..+\.\w+\.tmp(\.[^.]+)?|\.tmp[A-Za-z0-9]{6})$")


def is_temporary(name: str) -> bool:
    """Is ``name`` that of a temporary of :func:`atomic_path` or :func:`atomic_dir` (or of
    safetensors' writer inside one)?"""
    return _TEMPORARY.match(name) is not None


def remove_temporaries(folder: str | Path, *, recursive: bool = False) -> int:
    """Remove the temporaries a killed process left in ``folder`` (and its subfolders with
    ``recursive``): files and folders written by :func:`atomic_path` or :func:`atomic_dir`
    that were never renamed. Call it on a job's own output folder when the job starts; returns
    how many were removed."""
    folder = Path(folder)
    if not folder.is_dir():
        return 0
    removed = 0
    for root, dirs, names in os.walk(folder):
        for name in [d for d in dirs if is_temporary(d)]:
            shutil.rmtree(Path(root) / name, ignore_errors=True)
            dirs.remove(name)
            removed += 1
        for name in names:
            if is_temporary(name):
                with contextlib.suppress(FileNotFoundError):
                    (Path(root) / name).unlink()
                removed += 1
        if not recursive:
            break
    return removed


def read_text(path: str | Path) -> str:
    """A UTF-8 text file's contents; FileFormatError naming the file when it is missing or
    unreadable."""
    from rig.errors import FileFormatError

    path = Path(path)
    try:
        return path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise FileFormatError(path, "file not found") from None
    except (OSError, UnicodeDecodeError) as err:
        raise FileFormatError(path, f"cannot read: {err}") from None


def sha256_file(path: str | Path) -> str:
    """The SHA-256 hex digest of a file's bytes, read in 1 MiB blocks (the fingerprints of
    calibrations, subjects and datasets in the suite's manifests)."""
    h = hashlib.sha256()
    with open(path, "rb") as fh:
        for block in iter(lambda: fh.read(1 << 20), b""):
            h.update(block)
    return h.hexdigest()
