"""Atomic file output: write to a temporary sibling, fsync, rename, fsync the folder. Never
half-written files, and none lost by a power cut once the writer has returned.

The order is what makes a power cut safe (the kernel writes dirty pages and directory entries
back in any order): every byte of the temporary is fsynced before the rename, so the name
never points at data still in the page cache (after a cut: the old file or the new, complete);
then the folder holding the new name is fsynced, so a returned write is on the disk, name
included. Folders the writer creates are made durable the same way (each new folder's parent
fsynced). :func:`atomic_dir` fsyncs every file and folder inside the temporary folder before its
rename. ``tests/rig/test_fsync_order.py`` checks the order by recording the calls.
"""

from __future__ import annotations

import contextlib
import errno
import hashlib
import os
import re
import shutil
import tempfile
from collections.abc import Iterator
from pathlib import Path

from rig.errors import DiskFullError, is_disk_full


def fsync_dir(folder: str | Path) -> None:
    """fsync a folder: its entries (files created, renamed or removed in it) reach the disk.
    A file system that cannot fsync a folder (EINVAL, ENOTSUP: some network and FUSE ones)
    is let be: there is nothing more to ask of it."""
    try:
        fd = os.open(folder, os.O_RDONLY | getattr(os, "O_DIRECTORY", 0))
    except OSError:
        return  # no such folder (removed meanwhile) or not openable: nothing to sync
    try:
        os.fsync(fd)
    except OSError as err:
        if err.errno not in (errno.EINVAL, errno.ENOTSUP, errno.EBADF):
            raise
    finally:
        os.close(fd)


def make_dirs(folder: str | Path) -> Path:
    """``folder`` and any missing parents, each new one's entry fsynced into its parent (a
    power cut does not take a folder away whose files were reported written)."""
    folder = Path(folder)
    if folder.is_dir():
        return folder
    missing = []
    p = folder
    while not p.exists() and p != p.parent:
        missing.append(p)
        p = p.parent
    folder.mkdir(parents=True, exist_ok=True)
    for d in reversed(missing):
        fsync_dir(d.parent)
    return folder


def fsync_tree(folder: str | Path) -> None:
    """fsync every file and folder under ``folder`` (files first, then their folder)."""
    for root, _dirs, names in os.walk(folder, topdown=False):
        for name in names:
            fd = os.open(os.path.join(root, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        fsync_dir(root)


@contextlib.contextmanager
def atomic_path(path: str | Path, *, suffix: str | None = None) -> Iterator[Path]:
    """Yield a temporary path next to ``path``; rename it onto ``path`` if the block succeeds.

    The temporary keeps ``path``'s suffix (or ``suffix``) so that libraries that pick a format
    from the extension (OpenCV, trimesh) still work. On an exception the temporary is removed
    and ``path`` is left untouched.
    """
    path = Path(path)
    make_dirs(path.parent)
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
            os.fsync(fh.fileno())  # the data first: the name never points at unsynced pages
        os.replace(tmp_path, path)
        fsync_dir(path.parent)  # then the name: returned means on the disk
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
    make_dirs(path.parent)
    tmp = Path(tempfile.mkdtemp(prefix=f".{path.name}.", suffix=".tmp", dir=path.parent))
    try:
        yield tmp
        fsync_tree(tmp)  # every file and folder inside, before the name appears
        if path.exists():
            shutil.rmtree(path)
        os.replace(tmp, path)
        fsync_dir(path.parent)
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


def remove_temporaries_of(paths) -> int:
    """Remove the temporaries a killed writer of these files or folders left: beside each,
    those named for it (``.<name>.<random>.tmp[<suffix>]``, never another file's), and inside
    each that is a folder (a job's own export folder), all. Returns how many were removed."""
    removed = 0
    for path in map(Path, paths):
        if path.parent.is_dir():
            for entry in path.parent.iterdir():
                if entry.name.startswith(f".{path.name}.") and is_temporary(entry.name):
                    if entry.is_dir():
                        shutil.rmtree(entry, ignore_errors=True)
                    else:
                        entry.unlink(missing_ok=True)
                    removed += 1
        if path.is_dir():
            removed += remove_temporaries(path, recursive=True)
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
