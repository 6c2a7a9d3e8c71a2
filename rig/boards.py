"""Calibration boards: the ``board.yaml`` model (ChArUco, AprilGrid, chessboard).

``board.yaml`` (format ``studio-board/1``; lengths in metres)::

    type: charuco                  # charuco | aprilgrid | chessboard
    squares: [9, 7]                # charuco, chessboard: squares across (columns), down (rows)
    square_size: 0.11
    marker_size: 0.085             # charuco: ArUco marker edge, inside the white squares
    dictionary: DICT_5X5_250       # charuco: any cv2.aruco predefined dictionary
    # aprilgrid instead: tags: [6, 6], tag_size: 0.08, tag_spacing: 0.3, family: tag36h11
    margin: 0.11                   # optional white border around the pattern (default 1 square)
    double_sided: false            # optional; true needs thickness (plate thickness)
    thickness: 0.005
    inverted: false                # optional: white on black
    legacy_pattern: false          # optional, charuco: OpenCV < 4.6 layout (even row counts)

Board frame (docs/conventions.md): the printed face is the plane z = 0, origin at the top-left
corner of the pattern as OpenCV defines it (the outer corner of the top-left square or tag),
x along the columns, y along the rows (down the printed page), z = x cross y into the board, so
a camera that sees the printed face sits on the board's -z side.

Corner ids (what a detector reports, ``corner_points()[id]``):

- charuco: OpenCV's chessboard corners, ``id = r * (cols - 1) + c`` at
  ``((c + 1) s, (r + 1) s, 0)``; the same as ``cv2.aruco.CharucoBoard.getChessboardCorners()``.
- chessboard: the inner corners in the same order (``cv2.findChessboardCorners`` pattern size
  ``(cols - 1, rows - 1)``; a detector may return them reversed, a chessboard has no id).
- aprilgrid: tag ``t = r * cols + c`` (row 0 at the top) has its black square at
  ``[c p, c p + a] x [r p, r p + a]`` (``a`` = tag_size, ``p = a (1 + tag_spacing)``), the tag
  grid of ``cv2.aruco.GridBoard``. Its 4 corners are ``4 t + k`` in ArUco order k = 0 top-left,
  1 top-right, 2 bottom-right, 3 bottom-left, as seen on the printed face. The grid has no black
  squares between tags (Kalibr's squares defeat AprilTag-3 detectors, docs/implementation-notes.md Sec. 1).

Double-sided boards carry a second print of the same layout on the back face, at z = thickness.
Its marker/tag ids follow the front's (``n_markers_per_face + i``) so a detector can tell the
faces apart. The back face has its own frame (OpenCV's, as seen from behind); it maps to the
board frame by ``X_board = R_board_back @ X_back + t_board_back`` with
``R_board_back = diag(-1, 1, -1)``, ``t_board_back = (pattern width, 0, thickness)``. Back-face
corner ``i`` (its own id on a ``cv2_board(face=1)``) is corner ``corners_per_face + i`` of the
board.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal

import numpy as np

from rig.errors import ConfigError, FileFormatError
from rig.fileio import atomic_write_text
from rig.formats.yamlio import dump_yaml, flow, load_yaml

FORMAT = "studio-board/1"
BoardType = Literal["charuco", "aprilgrid", "chessboard"]
BOARD_TYPES: tuple[str, ...] = ("charuco", "aprilgrid", "chessboard")
#: AprilTag families and the cv2.aruco dictionaries holding the same codes.
APRILTAG_FAMILIES: dict[str, str] = {
    "tag36h11": "DICT_APRILTAG_36h11", "tag36h10": "DICT_APRILTAG_36h10",
    "tag25h9": "DICT_APRILTAG_25h9", "tag16h5": "DICT_APRILTAG_16h5",
}
#: A square or tag larger than this is almost surely millimetres written where metres belong.
MAX_FEATURE_SIZE_M = 1.0

_COMMON_KEYS = ("format", "type", "margin", "double_sided", "thickness", "inverted")
_TYPE_KEYS = {
    "charuco": ("squares", "square_size", "marker_size", "dictionary", "legacy_pattern"),
    "aprilgrid": ("tags", "tag_size", "tag_spacing", "family"),
    "chessboard": ("squares", "square_size"),
}


class _Invalid(ConfigError):
    """A board field is invalid; ``field`` is its board.yaml name."""

    def __init__(self, field: str, message: str) -> None:
        super().__init__(f"board {field}: {message}")
        self.field, self.message = field, message


@dataclass(frozen=True)
class Board:
    """A planar calibration board. Lengths in metres; see the module docstring for frames and ids.

    Build one with :meth:`Board.charuco`, :meth:`Board.aprilgrid`, :meth:`Board.chessboard` or
    :func:`read_board`. Invalid values raise :class:`ConfigError`.
    """

    kind: BoardType
    """``charuco``, ``aprilgrid`` or ``chessboard`` (``type`` in board.yaml)."""
    cols: int
    """Squares (charuco, chessboard) or tags (aprilgrid) along x."""
    rows: int
    """Squares or tags along y."""
    square_size_m: float | None = None
    """Chessboard square edge (charuco, chessboard)."""
    marker_size_m: float | None = None
    """ArUco marker edge including its black border (charuco)."""
    dictionary: str | None = None
    """cv2.aruco predefined dictionary name, e.g. ``DICT_5X5_250`` (charuco; aprilgrid: implied
    by ``family``)."""
    tag_size_m: float | None = None
    """AprilTag black-square edge (aprilgrid)."""
    tag_spacing: float | None = None
    """Gap between neighbouring tags as a fraction of ``tag_size_m`` (aprilgrid, Kalibr's
    ``tagSpacing``)."""
    family: str | None = None
    """AprilTag family (aprilgrid), one of APRILTAG_FAMILIES."""
    margin_m: float | None = None
    """White border around the pattern; ``None`` = one square (charuco, chessboard) or
    ``max(tag_spacing, 0.25)`` tag sizes (aprilgrid)."""
    double_sided: bool = False
    """A second print of the layout on the back face (ids continue after the front's)."""
    thickness_m: float = 0.0
    """Plate thickness: the back face lies at z = thickness (required when double-sided)."""
    inverted: bool = False
    """White on black: the whole print, margin included, is inverted."""
    legacy_pattern: bool = False
    """charuco: OpenCV's pre-4.6 layout (with an even number of rows the top-left square is
    white); ``CharucoBoard.setLegacyPattern``."""

    def __post_init__(self) -> None:
        _validate(self)  # raises ConfigError naming the board.yaml field

    # --- constructors -------------------------------------------------------------------------
    @classmethod
    def charuco(cls, squares: tuple[int, int], square_size_m: float, marker_size_m: float,
                dictionary: str = "DICT_5X5_250", **options: Any) -> Board:
        """A ChArUco board of ``squares = (cols, rows)``; options: margin_m, double_sided, ..."""
        return cls("charuco", int(squares[0]), int(squares[1]), square_size_m=square_size_m,
                   marker_size_m=marker_size_m, dictionary=dictionary, **options)

    @classmethod
    def aprilgrid(cls, tags: tuple[int, int], tag_size_m: float, tag_spacing: float = 0.3,
                  family: str = "tag36h11", **options: Any) -> Board:
        """An AprilTag grid of ``tags = (cols, rows)``."""
        return cls("aprilgrid", int(tags[0]), int(tags[1]), tag_size_m=tag_size_m,
                   tag_spacing=tag_spacing, family=family, **options)

    @classmethod
    def chessboard(cls, squares: tuple[int, int], square_size_m: float, **options: Any) -> Board:
        """A plain chessboard of ``squares = (cols, rows)`` squares (inner corners one fewer)."""
        return cls("chessboard", int(squares[0]), int(squares[1]), square_size_m=square_size_m,
                   **options)

    # --- geometry -----------------------------------------------------------------------------
    @property
    def grid(self) -> tuple[int, int]:
        """(cols, rows) of squares or tags."""
        return self.cols, self.rows

    @property
    def tag_pitch_m(self) -> float:
        """aprilgrid: distance between the top-left corners of neighbouring tags."""
        assert self.tag_size_m is not None and self.tag_spacing is not None
        return self.tag_size_m * (1.0 + self.tag_spacing)

    @property
    def pattern_size_m(self) -> tuple[float, float]:
        """(width, height) of the printed pattern, margin excluded."""
        if self.kind == "aprilgrid":
            a, p = self.tag_size_m, self.tag_pitch_m
            assert a is not None  # _validate: an aprilgrid has tag_size
            return (self.cols - 1) * p + a, (self.rows - 1) * p + a
        assert self.square_size_m is not None  # _validate: charuco and chessboard have squares
        return self.cols * self.square_size_m, self.rows * self.square_size_m

    @property
    def margin(self) -> float:
        """The white border actually used (``margin_m`` or its default), metres."""
        if self.margin_m is not None:
            return float(self.margin_m)
        if self.kind == "aprilgrid":
            assert self.tag_size_m is not None and self.tag_spacing is not None
            return self.tag_size_m * max(self.tag_spacing, 0.25)
        assert self.square_size_m is not None
        return float(self.square_size_m)

    @property
    def size_m(self) -> tuple[float, float]:
        """(width, height) of the whole plate: pattern plus margin on every side."""
        w, h = self.pattern_size_m
        return w + 2.0 * self.margin, h + 2.0 * self.margin

    @property
    def plate_bounds_m(self) -> tuple[float, float, float, float]:
        """(x_min, x_max, y_min, y_max) of the plate in the face frame."""
        w, h = self.pattern_size_m
        m = self.margin
        return -m, w + m, -m, h + m

    @property
    def center_board(self) -> np.ndarray:
        """(3,) centre of the printed face in the board frame."""
        w, h = self.pattern_size_m
        return np.array([w / 2.0, h / 2.0, 0.0])

    @property
    def n_faces(self) -> int:
        return 2 if self.double_sided else 1

    @property
    def chessboard_pattern_size(self) -> tuple[int, int]:
        """(cols - 1, rows - 1) inner corners: ``patternSize`` of cv2.findChessboardCorners."""
        if self.kind == "aprilgrid":
            raise ConfigError("an aprilgrid has no chessboard corners")
        return self.cols - 1, self.rows - 1

    @property
    def n_markers_per_face(self) -> int:
        """ArUco markers (charuco) or tags (aprilgrid) on one face; 0 for a chessboard."""
        if self.kind == "charuco":
            return int(np.count_nonzero(~self.charuco_black_squares()))
        if self.kind == "aprilgrid":
            return self.cols * self.rows
        return 0

    @property
    def corners_per_face(self) -> int:
        """P_face: corners of one face."""
        if self.kind == "aprilgrid":
            return 4 * self.cols * self.rows
        return (self.cols - 1) * (self.rows - 1)

    @property
    def n_corners(self) -> int:
        """P: corners of all faces."""
        return self.corners_per_face * self.n_faces

    @property
    def R_board_back(self) -> np.ndarray:
        """(3, 3) rotation of the back face's frame into the board frame (a half turn about y)."""
        return np.diag([-1.0, 1.0, -1.0])

    @property
    def t_board_back(self) -> np.ndarray:
        """(3,) origin of the back face's frame in the board frame: (width, 0, thickness)."""
        return np.array([self.pattern_size_m[0], 0.0, self.thickness_m])

    def charuco_black_squares(self) -> np.ndarray:
        """(rows, cols) bool: which squares are black (charuco and chessboard).

        The top-left square is black, except for OpenCV's legacy charuco layout with an even
        number of rows, where it is white.
        """
        j, i = np.mgrid[0: self.rows, 0: self.cols]
        flip = self.kind == "charuco" and self.legacy_pattern and self.rows % 2 == 0
        return (i + j + int(flip)) % 2 == 0

    def marker_ids(self, face: int = 0) -> np.ndarray:
        """(n_markers_per_face,) marker or tag ids printed on ``face`` (0 front, 1 back)."""
        self._check_face(face)
        n = self.n_markers_per_face
        return np.arange(face * n, (face + 1) * n)

    def face_corner_points(self) -> np.ndarray:
        """(P_face, 3) one face's corners in that face's own frame (z = 0), id order."""
        if self.kind == "aprilgrid":
            a, p = self.tag_size_m, self.tag_pitch_m
            r, c = np.divmod(np.arange(self.cols * self.rows), self.cols)
            x0, y0 = c * p, r * p
            square = np.array([[0.0, 0.0], [a, 0.0], [a, a], [0.0, a]])  # TL TR BR BL
            xy = np.stack([x0, y0], axis=-1)[:, None, :] + square[None]  # (T, 4, 2)
            xy = xy.reshape(-1, 2)
        else:
            s = self.square_size_m
            r, c = np.divmod(np.arange(self.corners_per_face), self.cols - 1)
            xy = np.stack([(c + 1) * s, (r + 1) * s], axis=-1)
        return np.concatenate([xy, np.zeros((xy.shape[0], 1))], axis=-1)

    def corner_points(self) -> np.ndarray:
        """(P, 3) every corner in the board frame; ids = row index (front face, then back)."""
        front = self.face_corner_points()
        if not self.double_sided:
            return front
        back = front @ self.R_board_back.T + self.t_board_back
        return np.concatenate([front, back], axis=0)

    def corner_faces(self) -> np.ndarray:
        """(P,) int: the face (0 front, 1 back) of each corner."""
        return np.repeat(np.arange(self.n_faces), self.corners_per_face)

    # --- OpenCV -------------------------------------------------------------------------------
    @property
    def dictionary_name(self) -> str | None:
        """The cv2.aruco dictionary of the markers or tags; None for a chessboard."""
        if self.kind == "aprilgrid":
            assert self.family is not None  # _validate: an aprilgrid has a family
            return APRILTAG_FAMILIES[self.family]
        return self.dictionary

    def cv2_dictionary(self):
        """The ``cv2.aruco.Dictionary`` of the markers or tags."""
        import cv2

        name = self.dictionary_name
        if self.kind == "chessboard" or name is None:
            raise ConfigError("a chessboard has no marker dictionary")
        return cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name))

    def cv2_board(self, face: int = 0):
        """The OpenCV board of one face, in that face's frame.

        charuco: ``cv2.aruco.CharucoBoard`` (legacy flag set as configured); aprilgrid:
        ``cv2.aruco.GridBoard`` with the same tag layout; both carry ``marker_ids(face)``.
        A chessboard has none (use ``cv2.findChessboardCorners`` with
        ``chessboard_pattern_size``).
        """
        import cv2

        self._check_face(face)
        ids = self.marker_ids(face).astype(np.int32)
        if self.kind == "charuco":
            assert self.square_size_m is not None and self.marker_size_m is not None
            board = cv2.aruco.CharucoBoard((self.cols, self.rows), self.square_size_m,
                                           self.marker_size_m, self.cv2_dictionary(), ids)
            board.setLegacyPattern(self.legacy_pattern)
            return board
        if self.kind == "aprilgrid":
            assert self.tag_size_m is not None and self.tag_spacing is not None
            return cv2.aruco.GridBoard((self.cols, self.rows), self.tag_size_m,
                                       self.tag_size_m * self.tag_spacing, self.cv2_dictionary(),
                                       ids)
        raise ConfigError("a chessboard has no cv2.aruco board; use cv2.findChessboardCorners "
                          f"with patternSize {self.chessboard_pattern_size}")

    def describe(self) -> str:
        """One line for people: type, layout, sizes in mm, plate size, corner count."""
        w, h = self.size_m
        if self.kind == "charuco":
            assert self.square_size_m is not None and self.marker_size_m is not None
            what = (f"ChArUco {self.cols}x{self.rows} squares of {self.square_size_m * 1e3:g} mm, "
                    f"markers {self.marker_size_m * 1e3:g} mm ({self.dictionary}"
                    f"{', legacy layout' if self.legacy_pattern else ''})")
        elif self.kind == "aprilgrid":
            assert self.tag_size_m is not None and self.tag_spacing is not None
            what = (f"AprilGrid {self.cols}x{self.rows} {self.family} tags of "
                    f"{self.tag_size_m * 1e3:g} mm, spacing {self.tag_spacing:g}")
        else:
            assert self.square_size_m is not None
            what = (f"chessboard {self.cols}x{self.rows} squares of "
                    f"{self.square_size_m * 1e3:g} mm ({self.cols - 1}x{self.rows - 1} inner "
                    "corners)")
        sides = (f", double-sided ({self.thickness_m * 1e3:g} mm plate)" if self.double_sided
                 else "")
        inv = ", inverted" if self.inverted else ""
        return (f"{what}; plate {w * 1e3:.0f} x {h * 1e3:.0f} mm{sides}{inv}; "
                f"{self.n_corners} corners")

    def _check_face(self, face: int) -> None:
        if face not in range(self.n_faces):
            raise ConfigError(f"face must be 0{' or 1' if self.double_sided else ''} for this "
                              f"{'double' if self.double_sided else 'one'}-sided board, got {face}")


# ----------------------------------------------------------------------------------------------
# validation (shared by the constructor and the file reader)
def _positive(value: Any, field: str, *, feature: bool = False) -> None:
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value):
        raise _Invalid(field, f"expected a number in metres, got {value!r}")
    if value <= 0:
        raise _Invalid(field, f"must be positive, got {value}")
    if feature and value > MAX_FEATURE_SIZE_M:
        raise _Invalid(field, f"{value} m is larger than {MAX_FEATURE_SIZE_M} m and looks like "
                              f"millimetres: board.yaml uses metres (write {value / 1000:g} for "
                              f"{value:g} mm)")


def _non_negative(value: Any, field: str) -> None:
    if (isinstance(value, bool) or not isinstance(value, (int, float)) or not np.isfinite(value)
            or value < 0):
        raise _Invalid(field, f"expected a non-negative length in metres, got {value!r}")


def _dictionary_size(name: str | None, field: str) -> int:
    import cv2

    if not isinstance(name, str) or not name.startswith("DICT_") or not hasattr(cv2.aruco, name):
        raise _Invalid(field, f"unknown dictionary {name!r}; expected a cv2.aruco predefined "
                              "dictionary name such as DICT_4X4_50, DICT_5X5_250, DICT_6X6_250 "
                              "or DICT_APRILTAG_36h11")
    return int(cv2.aruco.getPredefinedDictionary(getattr(cv2.aruco, name)).bytesList.shape[0])


def _validate(b: Board) -> None:
    grid_field = "tags" if b.kind == "aprilgrid" else "squares"
    if b.kind not in BOARD_TYPES:
        raise _Invalid("type", f"expected one of {', '.join(BOARD_TYPES)}, got {b.kind!r}")
    least = 1 if b.kind == "aprilgrid" else (2 if b.kind == "charuco" else 3)
    for v in (b.cols, b.rows):
        if isinstance(v, bool) or not isinstance(v, (int, np.integer)) or v < least:
            raise _Invalid(grid_field, f"expected [cols, rows], integers >= {least}, "
                                       f"got [{b.cols!r}, {b.rows!r}]")
    if b.kind == "aprilgrid":
        _positive(b.tag_size_m, "tag_size", feature=True)
        if (isinstance(b.tag_spacing, bool) or not isinstance(b.tag_spacing, (int, float))
                or not 0.0 < b.tag_spacing <= 2.0):
            raise _Invalid("tag_spacing", "expected the gap between tags as a fraction of "
                                          f"tag_size in (0, 2], e.g. 0.3; got {b.tag_spacing!r}")
        if b.family not in APRILTAG_FAMILIES:
            raise _Invalid("family", f"expected one of {', '.join(APRILTAG_FAMILIES)}, "
                                     f"got {b.family!r}")
        available = _dictionary_size(APRILTAG_FAMILIES[b.family], "family")
    else:
        _positive(b.square_size_m, "square_size", feature=True)
        available = None
    if b.kind == "charuco":
        _positive(b.marker_size_m, "marker_size", feature=True)
        assert b.marker_size_m is not None and b.square_size_m is not None  # _positive checked
        if b.marker_size_m >= b.square_size_m:
            raise _Invalid("marker_size", f"{b.marker_size_m} m must be smaller than square_size "
                                          f"{b.square_size_m} m")
        available = _dictionary_size(b.dictionary, "dictionary")
    if not isinstance(b.legacy_pattern, bool):
        raise _Invalid("legacy_pattern", f"expected true or false, got {b.legacy_pattern!r}")
    if b.legacy_pattern and b.kind != "charuco":
        raise _Invalid("legacy_pattern", "only charuco boards have a legacy layout")
    for name, value in (("double_sided", b.double_sided), ("inverted", b.inverted)):
        if not isinstance(value, bool):
            raise _Invalid(name, f"expected true or false, got {value!r}")
    if b.margin_m is not None:
        _non_negative(b.margin_m, "margin")
    if b.double_sided:
        _positive(b.thickness_m, "thickness")
    else:
        _non_negative(b.thickness_m, "thickness")
    if available is not None:
        n = b.n_markers_per_face * b.n_faces
        if n > available:
            field = "family" if b.kind == "aprilgrid" else "dictionary"
            raise _Invalid(field, f"the board needs {n} distinct markers"
                                  f"{' (both faces)' if b.double_sided else ''} but "
                                  f"{b.dictionary_name} has only {available}")


# ----------------------------------------------------------------------------------------------
# board.yaml
def _grid(value: Any, field: str) -> tuple[int, int]:
    if (not isinstance(value, (list, tuple)) or len(value) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) for v in value)):
        raise _Invalid(field, f"expected [cols, rows] as two integers, got {value!r}")
    return int(value[0]), int(value[1])


def board_from_dict(data: Any, path: str | Path | None = None) -> Board:
    """Parse the content of a board.yaml; errors are :class:`FileFormatError` naming the field."""
    try:
        return _board_from_dict(data)
    except _Invalid as err:
        raise FileFormatError(path, err.message, field=err.field) from None


def _board_from_dict(d: Any) -> Board:
    if not isinstance(d, dict):
        raise _Invalid("type", "expected a mapping with 'type' (charuco, aprilgrid, chessboard) "
                               "and the board's sizes")
    fmt = d.get("format", FORMAT)
    if fmt != FORMAT:
        raise _Invalid("format", f"expected {FORMAT!r}, got {fmt!r}")
    kind = d.get("type")
    if kind not in BOARD_TYPES:
        raise _Invalid("type", f"expected one of {', '.join(BOARD_TYPES)}, got {kind!r}")
    allowed = _COMMON_KEYS + _TYPE_KEYS[kind]
    unknown = [k for k in d if k not in allowed]
    if unknown:
        raise _Invalid(str(unknown[0]), f"unknown field for a {kind} board; expected "
                                        f"{', '.join(allowed)}")

    def need(key: str) -> Any:
        if d.get(key) is None:
            raise _Invalid(key, f"missing required field of a {kind} board")
        return d[key]

    common = {"margin_m": d.get("margin"), "double_sided": d.get("double_sided", False),
              "thickness_m": d.get("thickness", 0.0), "inverted": d.get("inverted", False)}
    if common["double_sided"] is True and d.get("thickness") is None:
        raise _Invalid("thickness", "a double-sided board needs the plate thickness in metres "
                                    "(the back face's corners lie at z = thickness)")
    if kind == "aprilgrid":
        cols, rows = _grid(need("tags"), "tags")
        fields_ = {"tag_size_m": need("tag_size"), "tag_spacing": need("tag_spacing"),
                   "family": d.get("family", "tag36h11")}
    else:
        cols, rows = _grid(need("squares"), "squares")
        fields_ = {"square_size_m": need("square_size")}
        if kind == "charuco":
            fields_ |= {"marker_size_m": need("marker_size"), "dictionary": need("dictionary"),
                        "legacy_pattern": d.get("legacy_pattern", False)}
    return Board(kind, cols, rows, **common, **fields_)


def read_board(path: str | Path) -> Board:
    """Read board.yaml (safe loader). Raises :class:`FileFormatError` naming file and field."""
    path = Path(path)
    return board_from_dict(load_yaml(path), path)


def board_to_dict(board: Board) -> dict[str, Any]:
    """The board.yaml mapping of ``board`` (inverse of :func:`board_from_dict`)."""
    d: dict[str, Any] = {"format": FORMAT, "type": board.kind}
    if board.kind == "aprilgrid":
        assert board.tag_size_m is not None and board.tag_spacing is not None
        d |= {"tags": flow([board.cols, board.rows]), "tag_size": float(board.tag_size_m),
              "tag_spacing": float(board.tag_spacing), "family": board.family}
    else:
        assert board.square_size_m is not None
        d |= {"squares": flow([board.cols, board.rows]), "square_size": float(board.square_size_m)}
    if board.kind == "charuco":
        assert board.marker_size_m is not None
        d |= {"marker_size": float(board.marker_size_m), "dictionary": board.dictionary}
        if board.legacy_pattern:
            d["legacy_pattern"] = True
    if board.margin_m is not None:
        d["margin"] = float(board.margin_m)
    if board.double_sided:
        d |= {"double_sided": True, "thickness": float(board.thickness_m)}
    if board.inverted:
        d["inverted"] = True
    return d


def dumps_board(board: Board) -> str:
    """board.yaml text, with a header comment saying what it is."""
    return (f"# {FORMAT}: {board.describe()}\n# lengths in metres; board frame and corner ids: "
            "rig/boards.py\n" + dump_yaml(board_to_dict(board)))


def write_board(board: Board, path: str | Path) -> None:
    """Write board.yaml atomically."""
    atomic_write_text(path, dumps_board(board))
