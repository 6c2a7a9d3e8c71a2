"""Skeletool ``.calibration`` files, the camera files of the DeepCap, DynaCap and MPI-INF-3DHP
datasets.

Standard form, as the datasets ship it and as their readers expect it (reference, the readers
and the exact conversions: docs/formats.md)::

    Skeletool Camera Calibration File V1.0
    name          0
      sensor      10 10                # sensor size in mm (not used for projection)
      size        1024 1024            # image width height, pixels
      animated    0
      intrinsic   fx s cx 0  0 fy cy 0  0 0 1 0  0 0 0 1       # 4x4, row-major
      extrinsic   r11 r12 r13 tx  r21 ... tz  0 0 0 1          # 4x4 world -> camera, mm
      radial      0                    # one radial coefficient

Every line ends in CRLF: Skeletool's C++ loader drops the last character of each line on
Linux, so an LF file fails at its header. Cameras are named ``0 .. N-1`` and hold exactly these
seven lines in this order (the Python readers of the datasets index lines ``7 i + 5`` and
``7 i + 6`` and cut columns ``[11:-2]``; the matrix lines end in a space before CRLF, as the
C++ writer's, so that cut keeps their last digit).

What the standard form cannot hold (the suite's camera names, distortion beyond one radial
term, serials, world frame, unknown lines) goes to a side file ``<file>.calibration.yaml``
beside it: the suite's own ``calibration.yaml`` (:mod:`rig.formats.studio`). The reader uses
the side file when it is there and agrees with the ``.calibration`` (to
:data:`SIDE_FILE_RTOL`), so a standard file and its side file read back exactly as the rig that
was written; a side file that disagrees is refused, naming the camera and field. ``extended=True``
writes the older single-file form instead: the suite's names, ``radial`` = k1 and one extra
``distortion k1 k2 p1 p2 k3 ...`` line (OpenCV order), which the C++ loader skips but the
Python readers do not accept.

``radial`` is read and written as OpenCV ``k1``. A radial-only lens writes its ``k1``
exactly; any other lens writes the k1 that best reproduces its pixels over the image
(:func:`fit_radial`, least squares on a grid), and the side file keeps the full lens. Pixel
centres are taken to be at integer coordinates (as OpenCV), so ``cx``, ``cy`` pass unchanged.
Conversions at this boundary only: translations millimetres <-> metres.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any, Literal, overload

import numpy as np

from rig.camera import Camera
from rig.errors import FileFormatError, StudioError
from rig.fileio import atomic_write_text, read_text
from rig.formats.fields import check_unique_names, parse_numbers
from rig.formats.studio import camera_from_dict, dumps_calibration, read_calibration
from rig.geometry.projection import (
    distort_normalized,
    normalized_to_pixels,
    pixels_to_normalized,
    undistort_normalized,
)
from rig.rig import Rig, WorldFrame

HEADER = "Skeletool Camera Calibration File V1.0"
SUFFIX = ".calibration"
#: the side file of ``cameras.calibration`` is ``cameras.calibration`` + this
SIDE_SUFFIX = ".yaml"
#: line ending of every line written (the datasets' files; the C++ loader drops one character)
EOL = "\r\n"
MM_PER_M = 1000.0
#: written when the sensor size is unknown (the MPI-INF-3DHP files hold ``10 10``)
DEFAULT_SENSOR_MM = (10.0, 10.0)
#: rotations in these files are float32 printed with ~7 digits: accepted to this tolerance and
#: re-orthonormalised when off by more than 1e-12
ROTATION_TOL = 1e-4
#: a side file describes its ``.calibration`` when K (px), R, t (m), radial and sensor agree to
#: this relative and absolute tolerance: a float32 re-save of the file (Skeletool's own writer,
#: 9 digits) stays within 1e-7; a recalibration or an edit moves them far more
SIDE_FILE_RTOL = 1e-6
#: pixel grid (per side) over which :func:`fit_radial` fits and measures the one radial term
RADIAL_FIT_GRID = 33
#: the keys of a camera block in the standard form, in their order
STANDARD_KEYS = ("sensor", "size", "animated", "intrinsic", "extrinsic", "radial")
_KNOWN = (*STANDARD_KEYS, "distortion")
#: Skeletool's fisheye lens fields: a different lens model, not supported
_FISHEYE = ("polynomial", "polynomialC2W", "polynomialW2C", "affine", "imageCircleRadius")
_FIELDS: dict[str | None, str] = {
    "K": "intrinsic", "R": "extrinsic", "t": "extrinsic", "dist": "distortion",
    "image_size": "size"}


def side_file_path(path: str | Path) -> Path:
    """The side file of a ``.calibration`` file: ``cameras.calibration.yaml`` beside it."""
    path = Path(path)
    return path.with_name(path.name + SIDE_SUFFIX)


# ----------------------------------------------------------------------------------------------
# the one radial coefficient
@dataclass(frozen=True)
class RadialFit:
    """The ``radial`` coefficient the standard form holds for a camera, and what it costs."""

    k1: float
    """OpenCV k1 written as ``radial``: the lens's own k1 when it is radial-only (``k1`` and
    zeros), else the least-squares fit of the pixels over the image."""
    rms_px: float
    """RMS over the :data:`RADIAL_FIT_GRID` pixel grid of the distance between the pixel of a
    ray through the full lens and through the one-term lens (0 for a radial-only lens)."""
    max_px: float
    """The largest of those distances (at the image corners, in practice)."""


def fit_radial(cam: Camera) -> RadialFit:
    """The k1-only lens closest to ``cam``'s lens in pixels over the whole image.

    On a grid of pixels (corners included) the full lens gives the rays ``xy`` (undistorted,
    normalised); the one-term pixel ``K (xy (1 + k1 r^2))`` is linear in ``k1``, so the k1
    minimising the squared pixel distances has a closed form. Pixels whose ray the full lens
    cannot reproduce to 1e-6 px (a lens that folds over near its corners) are left out.
    """
    cam.require_opencv("the Skeletool format")
    d = cam.dist
    if not np.any(d[1:]):
        return RadialFit(float(d[0]), 0.0, 0.0)
    u, v = np.meshgrid(np.linspace(0.0, cam.width - 1.0, RADIAL_FIT_GRID),
                       np.linspace(0.0, cam.height - 1.0, RADIAL_FIT_GRID))
    uv = np.stack([u.ravel(), v.ravel()], axis=-1)  # (P, 2) pixels
    xy = undistort_normalized(pixels_to_normalized(uv, cam.K), d)  # (P, 2) rays at z = 1
    full = normalized_to_pixels(distort_normalized(xy, d), cam.K)  # (P, 2)
    with np.errstate(invalid="ignore"):
        ok = np.abs(full - uv).max(axis=-1) < 1e-6  # (P,); False where NaN
    xy, full = xy[ok], full[ok]
    r2 = np.sum(xy * xy, axis=-1, keepdims=True)  # (P, 1)
    pinhole = normalized_to_pixels(xy, cam.K)  # (P, 2)
    per_k1 = normalized_to_pixels(xy * r2, cam.K) - cam.K[:2, 2]  # (P, 2) d pixel / d k1
    k1 = -float(np.sum(per_k1 * (pinhole - full)) / np.sum(per_k1 * per_k1))
    err = np.linalg.norm(pinhole + k1 * per_k1 - full, axis=-1)  # (P,) px
    return RadialFit(k1, float(np.sqrt(np.mean(err * err))), float(err.max()))


# ----------------------------------------------------------------------------------------------
# writing
def _num(v: float) -> str:
    """Shortest text that reads back as the same double (``repr``), without a trailing ``.0``."""
    text = repr(float(v))
    return text[:-2] if text.endswith(".0") else text


def _camera_block(cam: Camera, index: int, extended: bool) -> list[str]:
    cam.require_opencv("the Skeletool format")
    if not cam.name or any(ch.isspace() for ch in cam.name):
        raise StudioError(f"camera {cam.name!r}: Skeletool camera names cannot be empty or hold "
                          f"white space")
    sensor = cam.extra.get("sensor_size_mm", DEFAULT_SENSOR_MM)
    intrinsic = np.eye(4)
    intrinsic[:3, :3] = cam.K
    extrinsic = np.eye(4)
    extrinsic[:3, :3] = cam.R_cam_world
    extrinsic[:3, 3] = cam.t_cam_world * MM_PER_M
    d = cam.dist
    radial = d[0] if extended else fit_radial(cam).k1
    # the matrix lines end in a space, as Skeletool's writer (Eigen's format) and the datasets
    lines = [f"name          {cam.name if extended else index}",
             f"  sensor      {_num(sensor[0])} {_num(sensor[1])}",
             f"  size        {cam.width} {cam.height}",
             "  animated    0",
             "  intrinsic   " + " ".join(map(_num, intrinsic.ravel())) + " ",
             "  extrinsic   " + " ".join(map(_num, extrinsic.ravel())) + " ",
             f"  radial      {_num(radial)}"]
    if not extended:
        return lines
    if d.size != 5 or np.any(d[1:] != 0.0):
        lines.append("  distortion  " + " ".join(map(_num, d)))
    for key, value in cam.extra.get("skeletool_extra", {}).items():
        lines.append(f"  {key:<11} {value}")
    return lines


def dumps_skeletool(rig: Rig, *, extended: bool = False) -> str:
    """The text of a ``.calibration`` file (CRLF line endings).

    ``extended=False``: the standard form (names ``0 .. N-1``, exactly :data:`STANDARD_KEYS`,
    ``radial`` from :func:`fit_radial`). ``extended=True``: the suite's names, ``radial`` = k1,
    a ``distortion`` line for any other lens and the camera's unknown lines.
    """
    lines = [HEADER]
    for i, cam in enumerate(rig):
        lines += _camera_block(cam, i, extended)
    return EOL.join(lines) + EOL


def write_skeletool(rig: Rig, path: str | Path, *, extended: bool = False,
                    side_file: bool = True) -> None:
    """Write ``rig`` as a Skeletool ``.calibration`` file, atomically.

    Args:
        rig: OpenCV-lens cameras whose names hold no white space (else :class:`StudioError`,
            before anything is written).
        path: the ``.calibration`` file.
        extended: write the single-file extended form instead of the standard form.
        side_file: also write the rig as ``calibration.yaml`` to :func:`side_file_path`, so
            that :func:`read_skeletool` returns exactly ``rig`` (names, full distortion,
            serials, world frame). Without it a standard file alone is lossy.
    """
    text = dumps_skeletool(rig, extended=extended)
    if side_file:  # first: a failed write below leaves the old .calibration, which the
        # reader then checks against this side file
        atomic_write_text(side_file_path(path), dumps_calibration(rig))
    atomic_write_text(path, text)


# ----------------------------------------------------------------------------------------------
# reading
def read_skeletool(path: str | Path, *, side_file: bool = True) -> Rig:
    """Read a Skeletool ``.calibration`` file, standard or extended, LF or CRLF.

    With ``side_file`` (the default) and a side file beside it (:func:`side_file_path`), the
    rig of the side file is returned once every camera of the ``.calibration`` agrees with it;
    without one, cameras are named as in the file and hold its ``radial`` as k1. Raises
    :class:`FileFormatError` naming the file, the camera and the field (with the line number);
    for a side file that disagrees, the side file, its camera and the field that differs.
    """
    path = Path(path)
    rig = _read_file(path)
    side = side_file_path(path)
    if side_file and side.is_file():
        return _with_side_file(path, side, rig)
    return rig


def _read_file(path: Path) -> Rig:
    text = read_text(path)
    lines = [(n, line.split()) for n, line in enumerate(text.splitlines(), start=1)]
    lines = [(n, tok) for n, tok in lines if tok]
    if not lines or " ".join(lines[0][1]) != HEADER:
        raise FileFormatError(path, f"expected the first line {HEADER!r}", field="header")
    blocks: list[tuple[int, str, dict[str, tuple[int, list[str]]]]] = []
    for n, tok in lines[1:]:
        key = tok[0]
        if key == "name":
            if len(tok) != 2:
                raise FileFormatError(path, f"line {n}: expected 'name <camera>' (one word)",
                                      camera=f"#{len(blocks)}", field="name")
            blocks.append((n, tok[1], {}))
            continue
        if not blocks:
            raise FileFormatError(path, f"line {n}: {key!r} before the first 'name' line",
                                  field=key)
        _, name, fields = blocks[-1]
        if key in fields:
            raise FileFormatError(path, f"line {n}: field given twice", camera=name, field=key)
        fields[key] = (n, tok[1:])
    if not blocks:
        raise FileFormatError(path, "no cameras (no 'name' line)", field="name")
    cameras = [_read_camera(path, i, name, fields) for i, (_, name, fields) in enumerate(blocks)]
    check_unique_names(cameras, path)
    return Rig(cameras, world=WorldFrame(kind="custom", up="unknown",
                                         description=f"world frame of the Skeletool file "
                                                     f"{path.name}"))


def _with_side_file(path: Path, side: Path, rig: Rig) -> Rig:
    """The side file's rig, once each camera of ``rig`` (read from ``path``) agrees with it."""
    hint = f"export again, or delete {side.name} to read {path.name} alone"
    try:
        full = read_calibration(side)
    except FileFormatError as err:
        raise FileFormatError(side, f"{err.detail} (the side file of {path.name}: {hint})",
                              camera=err.camera, field=err.field) from None
    if len(full) != len(rig):
        raise FileFormatError(side, f"holds {len(full)} cameras, {path.name} {len(rig)}: it "
                                    f"is not this file's side file; {hint}", field="cameras")
    for i, (got, want) in enumerate(zip(rig, full, strict=True)):
        field = _first_difference(i, got, want)
        if field is not None:
            raise FileFormatError(side, f"camera #{i} differs from {path.name}'s camera "
                                        f"{got.name!r} in {field!r}: the side file is stale; "
                                        f"{hint}", camera=want.name, field=field)
    return full


def _first_difference(index: int, got: Camera, want: Camera) -> str | None:
    """The first Skeletool field in which ``got`` (from the file) and ``want`` (its side file)
    differ, or ``None``."""
    def close(a, b) -> bool:
        a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
        return a.shape == b.shape and np.allclose(a, b, rtol=SIDE_FILE_RTOL, atol=SIDE_FILE_RTOL)

    if got.name not in (str(index), want.name):
        return "name"
    if got.image_size != want.image_size:
        return "size"
    if not close(got.K, want.K):
        return "intrinsic"
    if not (close(got.R_cam_world, want.R_cam_world) and close(got.t_cam_world,
                                                               want.t_cam_world)):
        return "extrinsic"
    if not want.is_opencv:
        return "radial"
    radial_only = got.dist.size == 5 and not np.any(got.dist[1:])
    if not (close(got.dist, want.dist)
            or (radial_only and close(got.dist[0], fit_radial(want).k1))):
        return "radial"
    if not close(got.extra.get("sensor_size_mm", DEFAULT_SENSOR_MM),
                 want.extra.get("sensor_size_mm", DEFAULT_SENSOR_MM)):
        return "sensor"
    return None


@overload
def _numbers(path: Path, name: str, fields: dict, key: str, count: int | None,
             required: Literal[True] = True) -> list[float]: ...
@overload
def _numbers(path: Path, name: str, fields: dict, key: str, count: int | None,
             required: bool) -> list[float] | None: ...
def _numbers(path: Path, name: str, fields: dict, key: str, count: int | None,
             required: bool = True) -> list[float] | None:
    if key not in fields:
        if required:
            raise FileFormatError(path, "missing required field", camera=name, field=key)
        return None
    n, tok = fields[key]
    if count is not None and len(tok) != count:
        raise FileFormatError(path, f"line {n}: expected {count} number{'s' * (count != 1)}, "
                                    f"got {len(tok)}",
                              camera=name, field=key)
    return parse_numbers(tok, path, n, camera=name, field=key)


def _read_camera(path: Path, index: int, name: str, fields: dict) -> Camera:
    for key in _FISHEYE:
        if key in fields:
            raise FileFormatError(path, f"line {fields[key][0]}: Skeletool fisheye lenses are "
                                        f"not supported (only the pinhole + radial model)",
                                  camera=name, field=key)
    if "frame" in fields or fields.get("animated", (0, ["0"]))[1] != ["0"]:
        raise FileFormatError(path, "animated (per-frame) cameras are not supported; expected "
                                    "'animated 0'", camera=name, field="animated")
    size = _numbers(path, name, fields, "size", 2)
    if not all(v == int(v) and v > 0 for v in size):
        raise FileFormatError(path, f"line {fields['size'][0]}: expected two positive integers",
                              camera=name, field="size")
    intrinsic = np.array(_numbers(path, name, fields, "intrinsic", 16)).reshape(4, 4)
    extrinsic = np.array(_numbers(path, name, fields, "extrinsic", 16)).reshape(4, 4)
    if np.any(intrinsic[:3, 3] != 0) or np.any(intrinsic[3] != [0, 0, 0, 1]):
        raise FileFormatError(path, f"line {fields['intrinsic'][0]}: expected a 4x4 "
                                    f"[[K, 0], [0, 1]] (row-major)", camera=name,
                              field="intrinsic")
    if np.any(extrinsic[3] != [0, 0, 0, 1]):
        raise FileFormatError(path, f"line {fields['extrinsic'][0]}: expected the last row "
                                    f"0 0 0 1", camera=name, field="extrinsic")
    R = _rotation(extrinsic[:3, :3], path, name, fields["extrinsic"][0])
    radial = _numbers(path, name, fields, "radial", 1, required=False)
    dist = _numbers(path, name, fields, "distortion", None, required=False)
    k1 = 0.0 if radial is None else radial[0]
    if dist is None:
        dist = [k1, 0.0, 0.0, 0.0, 0.0]
    elif dist and dist[0] != k1 and radial is not None:
        raise FileFormatError(path, f"line {fields['distortion'][0]}: k1 = {dist[0]!r} "
                                    f"disagrees with 'radial {k1!r}'", camera=name,
                              field="distortion")
    extra: dict[str, Any] = {}
    sensor = _numbers(path, name, fields, "sensor", 2, required=False)
    if sensor is not None:
        extra["sensor_size_mm"] = sensor
    unknown = {k: " ".join(tok) for k, (_, tok) in fields.items() if k not in _KNOWN}
    if unknown:
        extra["skeletool_extra"] = unknown
    d = {"name": name, "image_size": [int(size[0]), int(size[1])],
         "K": intrinsic[:3, :3].tolist(), "dist": dist, "R": R.tolist(),
         "t": (extrinsic[:3, 3] / MM_PER_M).tolist()}
    try:
        cam = camera_from_dict(d, path, index)
    except FileFormatError as err:
        raise FileFormatError(err.path, err.detail, camera=err.camera,
                              field=_FIELDS.get(err.field, err.field)) from None
    cam.extra = extra
    return cam


def _rotation(R: np.ndarray, path: Path, name: str, line: int) -> np.ndarray:
    err = float(np.abs(R.T @ R - np.eye(3)).max())
    det = float(np.linalg.det(R))
    if err > ROTATION_TOL or abs(det - 1.0) > ROTATION_TOL:
        raise FileFormatError(path, f"line {line}: the 3x3 block is not a rotation "
                                    f"(|R^T R - I| = {err:.2e}, det = {det:.6f})",
                              camera=name, field="extrinsic")
    if err > 1e-12:
        u, _, vt = np.linalg.svd(R)
        R = u @ vt  # nearest rotation to the float32 matrix of the file
    return R
