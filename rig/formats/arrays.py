"""The suite's one reader of numpy files (``.npy`` and ``.npz``): never unpickles, checks the
header before any data is read, and turns every failure into :class:`FileFormatError` naming the
file, the array and what was expected.

Why not ``np.load`` directly: it raises ``ValueError``, ``OSError``, ``EOFError``,
``zipfile.BadZipFile``, ``zlib.error``, ``NotImplementedError`` ... depending on where a file is
broken, memory-maps a truncated ``.npy`` only to fail later ("mmap length is greater than file
size"), and allocates whatever shape a (corrupt) header claims before noticing the data is not
there. Here the header is read first and compared with the bytes the file (or the archive
member) actually holds:

- ``.npy``: the data must be exactly ``prod(shape) * itemsize`` bytes after the header; a
  shorter file is "truncated", a longer one "has N bytes after the array".
- ``.npz``: members are ``<name>.npy`` entries of a zip archive, stored or deflated (what
  ``np.savez`` and ``np.savez_compressed`` write); other compression methods are refused, a
  member's stated size must fit its compressed size (deflate expands at most ~1032 times), and
  the member's header must match the member's size, so a corrupt header cannot make the reader
  allocate more than about a thousand times the archive's size.
- Object (pickled) arrays are refused in both.

An :class:`ArraySpec` checks shape and dtype from the header (before reading) and, with
``finite=True``, NaN/infinity after.
"""

from __future__ import annotations

import os
import struct
import tokenize
import zipfile
import zlib
from collections.abc import Iterable, Mapping
from dataclasses import dataclass
from pathlib import Path
from typing import IO, Any, Literal

import numpy as np
import numpy.lib._format_impl as _format_impl

from rig.errors import FileFormatError

MAX_HEADER_BYTES = 10_000
"""numpy's own limit on a header (its ``literal_eval`` is safe below it)."""
MAX_DEFLATE_RATIO = 1100
"""zlib's deflate expands at most 1032:1; a member claiming more is corrupt."""

# what a broken file can make numpy or zipfile raise (zlib.error, struct.error and numpy's
# header tokenizer's TokenError are plain Exceptions; a deeply nested header gives
# RecursionError, a RuntimeError)
_READ_ERRORS = (OSError, EOFError, ValueError, TypeError, OverflowError, SyntaxError,
                tokenize.TokenError, zipfile.BadZipFile, zipfile.LargeZipFile,
                NotImplementedError, RuntimeError, zlib.error, struct.error, MemoryError)


@dataclass(frozen=True)
class ArraySpec:
    """What an array must look like.

    ``shape`` holds ints for fixed sizes and ``None`` for any size; a leading ``...`` allows any
    number of leading dimensions. ``kind`` is a string of accepted numpy dtype kinds (``"f"``
    floating, ``"iu"`` integers, ``"b"`` bool, ``"U"`` text); ``dtype`` an exact dtype.
    """

    shape: tuple | None = None
    kind: str | None = None
    dtype: Any = None
    finite: bool = False
    """Refuse NaN and infinity (floating arrays; checked after reading, not on memory maps)."""


_KIND_WORDS = {"f": "floating point", "i": "signed integer", "u": "unsigned integer",
               "b": "bool", "U": "text", "S": "bytes", "c": "complex"}


def _pretty_shape(shape: tuple) -> str:
    return "(" + ", ".join("..." if s is Ellipsis else ("?" if s is None else str(s))
                           for s in shape) + (",)" if len(shape) == 1 else ")")


def _shape_ok(want: tuple, got: tuple) -> bool:
    if want and want[0] is Ellipsis:
        tail = want[1:]
        return len(got) >= len(tail) and all(
            w is None or w == g for w, g in zip(tail, got[len(got) - len(tail):]))
    return len(got) == len(want) and all(w is None or w == g for w, g in zip(want, got))


def check_header(path: str | Path, name: str | None, shape: tuple, dtype: np.dtype,
                 spec: ArraySpec | None) -> None:
    """Raise :class:`FileFormatError` unless ``shape`` and ``dtype`` (from a header or an array)
    satisfy ``spec``; object dtypes are always refused."""
    if dtype.hasobject:
        raise FileFormatError(path, f"unreadable array: it holds Python objects (dtype {dtype}), "
                                    f"and the suite never unpickles files", field=name)
    if spec is None:
        return
    if spec.dtype is not None and dtype != np.dtype(spec.dtype):
        raise FileFormatError(path, f"expected dtype {np.dtype(spec.dtype)}, got {dtype}",
                              field=name)
    if spec.kind is not None and (dtype.kind not in spec.kind or dtype.fields is not None):
        want = ("integer" if set(spec.kind) == {"i", "u"}
                else " or ".join(_KIND_WORDS.get(k, k) for k in spec.kind))
        raise FileFormatError(path, f"expected a {want} array, got dtype {dtype}", field=name)
    if spec.shape is not None and not _shape_ok(spec.shape, tuple(shape)):
        raise FileFormatError(path, f"expected shape {_pretty_shape(spec.shape)}, got "
                                    f"{tuple(shape)}", field=name)


def check_array(path: str | Path, name: str | None, a: Any, spec: ArraySpec | None) -> np.ndarray:
    """``a`` if it is an array satisfying ``spec`` (header checks plus ``finite``); otherwise
    :class:`FileFormatError` naming ``path`` and the field ``name``."""
    if not isinstance(a, np.ndarray):
        raise FileFormatError(path, f"expected an array, got {type(a).__name__}", field=name)
    check_header(path, name, a.shape, a.dtype, spec)
    if (spec is not None and spec.finite and a.dtype.kind in "fc"
            and not isinstance(a, np.memmap) and not np.all(np.isfinite(a))):
        raise FileFormatError(path, "contains NaN or infinity", field=name)
    return a


def _read_header(fh: IO[bytes]) -> tuple[tuple[int, ...], bool, np.dtype, int]:
    """(shape, fortran_order, dtype, header bytes) of the ``.npy`` stream at its start."""
    version = np.lib.format.read_magic(fh)
    if version == (1, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_1_0(
            fh, max_header_size=MAX_HEADER_BYTES)
    elif version == (2, 0):
        shape, fortran, dtype = np.lib.format.read_array_header_2_0(
            fh, max_header_size=MAX_HEADER_BYTES)
    elif version == (3, 0) and hasattr(_format_impl, "_read_array_header"):
        # 3.0 is 2.0 with a UTF-8 header (numpy writes it for non-latin-1 field names)
        shape, fortran, dtype = _format_impl._read_array_header(
            fh, version, max_header_size=MAX_HEADER_BYTES)
    else:
        raise ValueError(f"unsupported .npy format version {version[0]}.{version[1]}")
    return tuple(int(s) for s in shape), bool(fortran), dtype, fh.tell()


def _data_bytes(shape: tuple[int, ...], dtype: np.dtype) -> int:
    count = 1
    for s in shape:
        count *= s
    return count * dtype.itemsize


def _size_problem(shape: tuple[int, ...], dtype: np.dtype, want: int, have: int) -> str | None:
    if have < want:
        return (f"truncated: the header says shape {shape} of {dtype} ({want} bytes of data), "
                f"the file holds {have}")
    if have > want:
        return (f"{have - want} bytes after the array's data (shape {shape} of {dtype} needs "
                f"{want}): not a file np.save wrote")
    return None


def _cannot(path: Path, what: str, expected: str | None, err: BaseException) -> FileFormatError:
    first = err.args[0] if err.args and isinstance(err.args[0], str) else str(err)
    detail = first.splitlines()[0] if first.strip() else type(err).__name__
    hint = f" (expected {expected})" if expected else ""
    return FileFormatError(path, f"not a readable {what}{hint}: {detail}")


def read_npy(path: str | Path, spec: ArraySpec | None = None, *,
             mmap_mode: Literal["r", "c"] | None = None, name: str | None = None,
             expected: str | None = None) -> np.ndarray:
    """Read a ``.npy`` file (memory-mapped with ``mmap_mode``), checked against ``spec``.

    Args:
        path: the file.
        spec: shape and dtype the array must have (checked from the header, before reading).
        mmap_mode: ``"r"`` (read-only) or ``"c"`` (copy-on-write) memory map; the file's length
            is checked first, so a truncated file fails here and not on first access.
        name: the field name errors carry.
        expected: what the file should be, for the message (e.g. ``"a studio dataset shard"``).
    Raises:
        FileFormatError: missing, unreadable, truncated, pickled, or not matching ``spec``.
    """
    path = Path(path)
    if mmap_mode not in (None, "r", "c"):
        raise ValueError(f"mmap_mode must be None, 'r' or 'c', got {mmap_mode!r}")
    try:
        with open(path, "rb") as fh:
            shape, fortran, dtype, offset = _read_header(fh)
            check_header(path, name, shape, dtype, spec)
            want = _data_bytes(shape, dtype)
            problem = _size_problem(shape, dtype, want, os.fstat(fh.fileno()).st_size - offset)
            if problem:
                raise FileFormatError(path, problem, field=name)
            if mmap_mode is not None and want > 0:
                a: np.ndarray = np.memmap(fh, dtype=dtype, mode=mmap_mode, offset=offset,
                                          shape=shape, order="F" if fortran else "C")
            else:
                fh.seek(0)
                a = np.lib.format.read_array(fh, allow_pickle=False,
                                             max_header_size=MAX_HEADER_BYTES)
    except FileNotFoundError:
        raise FileFormatError(path, "file not found", field=name) from None
    except FileFormatError:
        raise
    except _READ_ERRORS as err:
        raise _cannot(path, ".npy array", expected, err) from None
    return check_array(path, name, a, spec)


def _member_header(zf: zipfile.ZipFile, info: zipfile.ZipInfo
                   ) -> tuple[tuple[int, ...], np.dtype, int]:
    with zf.open(info) as fh:
        shape, _, dtype, offset = _read_header(fh)
    return shape, dtype, offset


def _check_member(path: Path, name: str, info: zipfile.ZipInfo, archive_bytes: int) -> None:
    if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):
        raise FileFormatError(path, f"compression method {info.compress_type} (np.savez writes "
                                    f"stored, np.savez_compressed deflated members)", field=name)
    if info.flag_bits & 0x1:
        raise FileFormatError(path, "encrypted member", field=name)
    if info.compress_size > archive_bytes:
        raise FileFormatError(path, f"member says {info.compress_size} compressed bytes, the "
                                    f"archive holds {archive_bytes}", field=name)
    limit = (info.compress_size if info.compress_type == zipfile.ZIP_STORED
             else MAX_DEFLATE_RATIO * info.compress_size + 1024)
    if info.file_size > limit:
        raise FileFormatError(path, f"member says {info.file_size} bytes from "
                                    f"{info.compress_size} compressed: corrupt", field=name)


def read_npz(path: str | Path, required: Iterable[str] | Mapping[str, ArraySpec | None] = (),
             optional: Iterable[str] | Mapping[str, ArraySpec | None] = (), *,
             expected: str | None = None) -> dict[str, np.ndarray]:
    """The named arrays of an ``.npz`` archive, each checked (never unpickling).

    Args:
        path: the archive.
        required: names that must be present; a mapping also gives each one's
            :class:`ArraySpec` (``None``: any array).
        optional: names read when present, likewise (a name in both is required; its
            required spec is checked, or its optional one where the required gives none).
        expected: what the file should be, for the message (e.g. ``"keypoints from `studio
            keypoints`"``).
    Returns:
        ``{name: array}``; every ``<name>.npy`` member when ``required`` and ``optional`` are
        both empty (members that are not ``.npy`` files are ignored).
    Raises:
        FileFormatError: naming the file, and the array (``field``) where one is at fault.
    """
    path = Path(path)
    must = dict(required) if isinstance(required, Mapping) else dict.fromkeys(required)
    opt = dict(optional) if isinstance(optional, Mapping) else dict.fromkeys(optional)
    # a name in both is required, checked against the required spec (else the optional one)
    specs = opt | {n: opt.get(n) if spec is None else spec for n, spec in must.items()}
    out: dict[str, np.ndarray] = {}
    name: str | None = None
    try:
        with open(path, "rb") as raw:
            archive_bytes = os.fstat(raw.fileno()).st_size
            with zipfile.ZipFile(raw) as zf:
                members = {i.filename[:-4]: i for i in zf.infolist()
                           if i.filename.endswith(".npy")}
                for name in specs or sorted(members):
                    info = members.get(name)
                    if info is None:
                        if name in must:
                            raise FileFormatError(path, "missing array", field=name)
                        continue
                    _check_member(path, name, info, archive_bytes)
                    shape, dtype, offset = _member_header(zf, info)
                    check_header(path, name, shape, dtype, specs.get(name))
                    problem = _size_problem(shape, dtype, _data_bytes(shape, dtype),
                                            info.file_size - offset)
                    if problem:
                        raise FileFormatError(path, problem, field=name)
                    with zf.open(info) as fh:
                        a = np.lib.format.read_array(fh, allow_pickle=False,
                                                     max_header_size=MAX_HEADER_BYTES)
                        fh.read()  # to the end, so that zipfile checks the CRC
                    out[name] = check_array(path, name, a, specs.get(name))
                    name = None
    except FileNotFoundError:
        raise FileFormatError(path, "file not found") from None
    except FileFormatError:
        raise
    except _READ_ERRORS as err:
        what = ".npz archive" if name is None else f".npz archive (array {name!r})"
        raise _cannot(path, what, expected, err) from None
    return out


def text_scalar(path: str | Path, arrays: Mapping[str, np.ndarray], name: str) -> str:
    """The text of a 0-d string array (how ``np.savez`` stores ``np.array("text")``)."""
    a = arrays[name]
    if a.shape != () or a.dtype.kind not in "US":
        raise FileFormatError(path, f"expected a text scalar, got shape {a.shape} of {a.dtype}",
                              field=name)
    return str(a)


__all__ = ["ArraySpec", "check_array", "check_header", "read_npy", "read_npz", "text_scalar"]
