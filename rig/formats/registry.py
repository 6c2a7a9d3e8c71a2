"""One entry point for every rig file format: detect, read, write.

========== =========================================== ==========================
format     what                                        path
========== =========================================== ==========================
studio     the suite's ``calibration.yaml``            a ``.yaml`` file
opencv     OpenCV FileStorage                          a ``.yml``/``.yaml``/``.xml`` file
colmap     COLMAP sparse model (text or binary)        a folder
mrcal      mrcal ``.cameramodel``, one per camera      a folder (or one file)
skeletool  Skeletool ``.calibration`` (DeepCap data)   a ``.calibration`` file
qualisys   Qualisys (QTM) calibration export (XML)     a ``.qca.txt`` file
========== =========================================== ==========================
"""

from __future__ import annotations

import importlib
import re
from pathlib import Path

from rig.errors import FileFormatError, StudioError
from rig.formats.qualisys import looks_like_qualisys
from rig.rig import Rig

FORMATS: tuple[str, ...] = ("studio", "opencv", "colmap", "mrcal", "skeletool", "qualisys")
#: formats whose output is a folder
FOLDER_FORMATS = frozenset({"colmap", "mrcal"})
#: format -> (module, reader, writer); modules are imported on first use (mrcal and pycolmap
#: load large extensions)
_BACKENDS = {
    "studio": ("rig.formats.studio", "read_calibration", "write_calibration"),
    "opencv": ("rig.formats.opencv", "read_opencv", "write_opencv"),
    "colmap": ("rig.formats.colmap", "read_colmap", "write_colmap"),
    "mrcal": ("rig.formats.mrcal_model", "read_mrcal", "write_mrcal"),
    "skeletool": ("rig.formats.skeletool", "read_skeletool", "write_skeletool"),
    "qualisys": ("rig.formats.qualisys", "read_qualisys", "write_qualisys"),
}
# any version, so that the studio reader names a wrong version instead of "unknown format"
_STUDIO_RE = re.compile(r"^format:\s*['\"]?studio-calibration/", re.MULTILINE)


def check_format(fmt: str, path: str | Path | None = None) -> str:
    """Return ``fmt`` if it is one of :data:`FORMATS`, else raise :class:`FileFormatError`."""
    if fmt not in FORMATS:
        raise FileFormatError(path, f"unknown format {fmt!r}; expected one of "
                                    f"{', '.join(FORMATS)}", field="format")
    return fmt


def detect_format(path: str | Path) -> str:
    """The format of ``path`` from its kind (file or folder), suffix and first lines.

    Raises :class:`FileFormatError` when the path does not exist or matches no format.
    """
    path = Path(path)
    if path.is_dir():
        if (path / "cameras.txt").is_file() or (path / "cameras.bin").is_file():
            return "colmap"
        if any(p.suffix == ".cameramodel" for p in path.iterdir()):
            return "mrcal"
        raise FileFormatError(path, "cannot tell the format of this folder: no COLMAP model "
                                    "(cameras.txt / cameras.bin) and no .cameramodel files")
    if not path.is_file():
        raise FileFormatError(path, "file not found")
    suffix = path.suffix.lower()
    if suffix == ".cameramodel":
        return "mrcal"
    if suffix == ".calibration":
        return "skeletool"
    try:
        with open(path, encoding="utf-8", errors="replace") as fh:
            head = fh.read(65536)
    except OSError as err:
        raise FileFormatError(path, f"cannot read: {err}") from None
    if looks_like_qualisys(head):  # a QTM export: <calibration>, whatever the suffix
        return "qualisys"
    if suffix == ".xml":
        return "opencv"
    if _STUDIO_RE.search(head):
        return "studio"
    if head.startswith("%YAML"):  # OpenCV writes %YAML:1.0 (OpenCV 4) or %YAML 1.2 (OpenCV 5)
        return "opencv"
    if head.startswith("Skeletool Camera Calibration File"):
        return "skeletool"
    if re.search(r"^format:\s*['\"]?studio-opencv/1", head, re.MULTILINE):
        return "opencv"
    raise FileFormatError(path, f"cannot tell the format; give it explicitly (one of "
                                f"{', '.join(FORMATS)})")


def _backend(fmt: str, which: int):
    module, reader, writer = _BACKENDS[fmt]
    return getattr(importlib.import_module(module), (reader, writer)[which])


def read_rig(path: str | Path, fmt: str | None = None) -> Rig:
    """Read a rig in format ``fmt`` (detected from the file when ``None``).

    Raises :class:`FileFormatError` naming the file, camera and field on bad input.
    """
    path = Path(path)
    if not path.exists():
        raise FileFormatError(path, "file not found")
    fmt = detect_format(path) if fmt is None else check_format(fmt, path)
    return _backend(fmt, 0)(path)


def write_rig(rig: Rig, path: str | Path, fmt: str, *, overwrite: bool = True) -> None:
    """Write ``rig`` to ``path`` in format ``fmt``, atomically (never a half-written output).

    With ``overwrite=False`` an existing ``path`` raises :class:`StudioError`. Folder formats
    replace an existing folder only if it holds nothing but that format's files.
    """
    path = Path(path)
    check_format(fmt, path)
    if path.exists() and not overwrite:
        raise StudioError(f"{path} already exists; choose another path or allow overwriting "
                          f"(--force)")
    if fmt not in FOLDER_FORMATS and path.is_dir():
        raise StudioError(f"{path} is a folder; the {fmt} format writes a file")
    writer = _backend(fmt, 1)
    if fmt in FOLDER_FORMATS:
        writer(rig, path, overwrite=overwrite)
    else:
        writer(rig, path)
