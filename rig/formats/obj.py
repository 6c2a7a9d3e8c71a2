"""Wavefront OBJ meshes: triangles, with texture coordinates where the file has them.

The one OBJ reader and writer of the suite: the subject folder's ``template.obj``
(:mod:`rig.formats.subject`), the character the deepcap package loads
(:mod:`deepcap.character.subject`) and the Skeletool ``.character`` mesh
(:mod:`capture.template.skeletool_io`) all go through it.

What is read: ``v x y z`` (extra numbers, such as per-vertex colours, are ignored), ``vt u v``
(an optional ``w`` is ignored) and ``f`` lines of three corners, each ``a``, ``a/ta``,
``a/ta/na`` or ``a//na``. Indices are 1-based in the file, negative ones count back from the
last element defined so far; they are returned 0-based. Normals (``vn``), groups, objects,
materials, smoothing and comment lines are ignored. Polygons with more than three corners are
refused rather than triangulated, so that the faces returned are the faces in the file, in file
order.

Error policy: every problem raises :class:`rig.errors.FileFormatError` naming the file, the
line (``line L: ...``) and the tag as the field (``v``, ``vt`` or ``f``): a line that does not
parse, a non-finite coordinate, a polygon, an index of 0, an index outside the vertices (or,
where texture coordinates are required, outside the ``vt`` lines) and a corner without a
``vt`` index where they are required.

The writer is the exact inverse on what it writes: ``repr`` of each float64 (the shortest text
that reads back to the same number), so ``read_obj(write_obj(mesh))`` returns the same arrays.
"""

from __future__ import annotations

import math
from collections.abc import Iterable
from pathlib import Path
from typing import NamedTuple

import numpy as np

from rig.errors import FileFormatError
from rig.fileio import atomic_write_text, read_text


class ObjMesh(NamedTuple):
    """A triangle mesh read from an OBJ, in file order."""

    vertices: np.ndarray
    """(N, 3) float64, the ``v`` lines in the file's units."""
    faces: np.ndarray
    """(T, 3) int64, 0-based vertex indices of the ``f`` lines."""
    uv: np.ndarray
    """(U, 2) float64, the ``vt`` lines (OBJ convention: origin bottom-left, v up)."""
    face_uv: np.ndarray
    """(T, 3) int64, 0-based ``vt`` index of each face corner; -1 where a corner has none."""


def _index(token: str, count_so_far: int) -> int:
    """A 0-based index from an OBJ index (1-based; negative counts back from the last)."""
    i = int(token)
    if i == 0:
        raise ValueError("OBJ indices start at 1")
    if i < 0 and count_so_far + i < 0:
        raise ValueError(f"index {i} counts back past the first element ({count_so_far} "
                         f"defined so far)")
    return i - 1 if i > 0 else count_so_far + i


def _coordinates(parts: list[str], n: int, what: str) -> list[float]:
    if len(parts) < n + 1:
        raise ValueError(f"a {what} needs {n} numbers")
    values = [float(x) for x in parts[1:n + 1]]
    if not all(math.isfinite(x) for x in values):
        raise ValueError(f"{what} coordinates must be finite")
    return values


def _check_range(path: Path, lines: list[int], idx: list[list[int]], count: int,
                 what: str) -> None:
    """The first face (by line) whose index lies outside ``0..count-1`` is an error."""
    for lineno, corners in zip(lines, idx, strict=True):
        bad = [i for i in corners if not 0 <= i < count]
        if bad:
            raise FileFormatError(path, f"line {lineno}: indices must lie in 1..{count} "
                                        f"({count} {what}), got {bad[0] + 1}", field="f")


def read_obj(path: str | Path, *, require_uv: bool = False) -> ObjMesh:
    """The triangles of an OBJ file, with their texture coordinates where each corner has one.

    Args:
        path: the ``.obj`` file.
        require_uv: every face corner must carry a ``vt`` index (``a/ta`` or ``a/ta/na``);
            with it, ``face_uv`` holds no -1 and its indices are checked against the ``vt``
            lines.
    Returns:
        :class:`ObjMesh` ``(vertices (N, 3), faces (T, 3), uv (U, 2), face_uv (T, 3))``,
        0-based, in file order.
    Raises:
        FileFormatError: naming the file, the line and the tag of the first problem (see the
            module docstring); also for a missing or unreadable file.
    """
    path = Path(path)
    text = read_text(path)
    v: list[list[float]] = []
    vt: list[list[float]] = []
    fv: list[list[int]] = []
    ft: list[list[int]] = []
    face_lines: list[int] = []
    for lineno, line in enumerate(text.splitlines(), start=1):
        parts = line.split()
        if not parts or parts[0] not in ("v", "vt", "f"):
            continue
        tag = parts[0]
        try:
            if tag == "v":
                v.append(_coordinates(parts, 3, "vertex"))
            elif tag == "vt":
                vt.append(_coordinates(parts, 2, "texture coordinate"))
            else:
                if len(parts) != 4:
                    raise ValueError(f"only triangles are supported, got {len(parts) - 1} corners")
                corners = [c.split("/") for c in parts[1:]]
                if require_uv and not all(len(c) >= 2 and c[1] for c in corners):
                    raise ValueError("every face corner needs a texture coordinate (v/vt)")
                fv.append([_index(c[0], len(v)) for c in corners])
                ft.append([_index(c[1], len(vt)) if len(c) >= 2 and c[1] else -1
                           for c in corners])
                face_lines.append(lineno)
        except ValueError as err:
            raise FileFormatError(path, f"line {lineno}: {err}", field=tag) from None
    _check_range(path, face_lines, fv, len(v), "vertices")
    if require_uv:
        _check_range(path, face_lines, ft, len(vt), "texture coordinates")
    return ObjMesh(np.array(v, dtype=np.float64).reshape(-1, 3),
                   np.array(fv, dtype=np.int64).reshape(-1, 3),
                   np.array(vt, dtype=np.float64).reshape(-1, 2),
                   np.array(ft, dtype=np.int64).reshape(-1, 3))


def _num(x: float) -> str:
    return repr(float(x))  # shortest text that reads back to the same float64


class ObjSequence:
    """OBJ files of one topology whose vertices change (a mesh sequence, or a single mesh):
    the ``vt`` and ``f`` lines are formatted once, the ``v`` lines per :meth:`text`.

    Each file holds, in this order: ``# comments``, ``mtllib``, ``v``, ``vt``, ``usemtl``,
    ``f`` (1-based, ``a/ta`` corners where ``face_uv`` is given).

    Args:
        faces: (T, 3) 0-based vertex indices.
        uv: (U, 2) texture coordinates; needed with ``face_uv``.
        face_uv: (T, 3) 0-based texture-coordinate index of each corner.
        mtllib: the material library named by an ``mtllib`` line.
        material: the material of every face (a ``usemtl`` line before them).
        decimals: the vertices with this many decimals (e.g. 6: micrometres for metres);
            None: the shortest text that reads back to the same float64.
    """

    def __init__(self, faces: np.ndarray, *, uv: np.ndarray | None = None,
                 face_uv: np.ndarray | None = None, mtllib: str | None = None,
                 material: str | None = None, decimals: int | None = None) -> None:
        if (uv is None) != (face_uv is None):
            raise ValueError("uv and face_uv go together")
        self._mtllib = f"mtllib {mtllib}\n" if mtllib is not None else ""
        d = None if decimals is None else int(decimals)
        self._v = None if d is None else f"v {{:.{d}f}} {{:.{d}f}} {{:.{d}f}}\n"
        lines = []
        fv = (np.asarray(faces, dtype=np.int64) + 1).tolist()
        if uv is not None and face_uv is not None:
            lines += [f"vt {_num(u)} {_num(w)}"
                      for u, w in np.asarray(uv, dtype=np.float64).tolist()]
        if material is not None:
            lines.append(f"usemtl {material}")
        if face_uv is None:
            lines += [f"f {a} {b} {c}" for a, b, c in fv]
        else:
            ft = (np.asarray(face_uv, dtype=np.int64) + 1).tolist()
            lines += [f"f {a}/{ta} {b}/{tb} {c}/{tc}"
                      for (a, b, c), (ta, tb, tc) in zip(fv, ft, strict=True)]
        self._tail = "".join(ln + "\n" for ln in lines)

    def text(self, vertices: np.ndarray, comments: Iterable[str] = ()) -> str:
        """The file of (N, 3) ``vertices`` (written as given: the caller converts units)."""
        V = np.asarray(vertices, dtype=np.float64).tolist()
        if self._v is None:
            vs = "".join(f"v {_num(x)} {_num(y)} {_num(z)}\n" for x, y, z in V)
        else:
            vs = "".join(self._v.format(x, y, z) for x, y, z in V)
        head = "".join(f"# {c}\n" for c in comments)
        return head + self._mtllib + vs + self._tail

    def write(self, path: str | Path, vertices: np.ndarray, comments: Iterable[str] = ()
              ) -> Path:
        """Write :meth:`text` to ``path`` atomically; returns ``path`` as a Path."""
        path = Path(path)
        atomic_write_text(path, self.text(vertices, comments))
        return path


def obj_text(vertices: np.ndarray, faces: np.ndarray, *, uv: np.ndarray | None = None,
             face_uv: np.ndarray | None = None, comments: Iterable[str] = (),
             mtllib: str | None = None, material: str | None = None) -> str:
    """The text of one OBJ file (:class:`ObjSequence` with full float64 precision)."""
    return ObjSequence(faces, uv=uv, face_uv=face_uv, mtllib=mtllib,
                       material=material).text(vertices, comments)


def write_obj(path: str | Path, vertices: np.ndarray, faces: np.ndarray, *,
              uv: np.ndarray | None = None, face_uv: np.ndarray | None = None,
              comments: Iterable[str] = (), mtllib: str | None = None,
              material: str | None = None) -> Path:
    """Write :func:`obj_text` to ``path`` atomically; returns ``path`` as a Path."""
    path = Path(path)
    atomic_write_text(path, obj_text(vertices, faces, uv=uv, face_uv=face_uv, comments=comments,
                                     mtllib=mtllib, material=material))
    return path
