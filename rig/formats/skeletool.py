"""Skeletool ``.calibration`` files, the camera files of the DeepCap and DynaCap datasets.

Layout (facts of the public format; reference and exact conversions: docs/formats.md)::

    Skeletool Camera Calibration File V1.0
    name          0
      sensor      10 10                # sensor size in mm (not used for projection)
      size        1024 1024            # image width height, pixels
      animated    0
      intrinsic   fx s cx 0  0 fy cy 0  0 0 1 0  0 0 0 1       # 4x4, row-major
      extrinsic   r11 r12 r13 tx  r21 ... tz  0 0 0 1          # 4x4 world -> camera, mm
      radial      0                    # one radial coefficient

Conversions at this boundary only: translations millimetres <-> metres; ``radial`` is read and
written as OpenCV ``k1``. The format has no other distortion field, so a camera with more
distortion gets one extra line ``distortion k1 k2 p1 p2 k3 ...`` (OpenCV order) after
``radial``; Skeletool's own loader skips lines it does not know. Unknown per-camera lines are
kept in ``camera.extra['skeletool_extra']``. Pixel centres are taken to be at integer
coordinates (as OpenCV), so ``cx``, ``cy`` pass unchanged.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from rig.camera import Camera
from rig.errors import FileFormatError, StudioError
from rig.fileio import atomic_write_text, read_text
from rig.formats.studio import camera_from_dict
from rig.rig import Rig, WorldFrame

HEADER = "Skeletool Camera Calibration File V1.0"
SUFFIX = ".calibration"
MM_PER_M = 1000.0
#: written when the sensor size is unknown (the MPI-INF-3DHP files hold ``10 10``)
DEFAULT_SENSOR_MM = (10.0, 10.0)
#: rotations in these files are float32 printed with ~7 digits: accepted to this tolerance and
#: re-orthonormalised when off by more than 1e-12
ROTATION_TOL = 1e-4
_KNOWN = ("sensor", "size", "animated", "intrinsic", "extrinsic", "radial", "distortion")
#: Skeletool's fisheye lens fields: a different lens model, not supported
_FISHEYE = ("polynomial", "polynomialC2W", "polynomialW2C", "affine", "imageCircleRadius")
_FIELDS = {"K": "intrinsic", "R": "extrinsic", "t": "extrinsic", "dist": "distortion",
           "image_size": "size"}


# ----------------------------------------------------------------------------------------------
# writing
def _num(v: float) -> str:
    """Shortest text that reads back as the same double (``repr``), without a trailing ``.0``."""
    text = repr(float(v))
    return text[:-2] if text.endswith(".0") else text


def _camera_block(cam: Camera) -> list[str]:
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
    lines = [f"name          {cam.name}",
             f"  sensor      {_num(sensor[0])} {_num(sensor[1])}",
             f"  size        {cam.width} {cam.height}",
             "  animated    0",
             "  intrinsic   " + " ".join(map(_num, intrinsic.ravel())),
             "  extrinsic   " + " ".join(map(_num, extrinsic.ravel())),
             f"  radial      {_num(d[0])}"]
    if d.size != 5 or np.any(d[1:] != 0.0):
        lines.append("  distortion  " + " ".join(map(_num, d)))
    for key, value in cam.extra.get("skeletool_extra", {}).items():
        lines.append(f"  {key:<11} {value}")
    return lines


def dumps_skeletool(rig: Rig) -> str:
    lines = [HEADER]
    for cam in rig:
        lines += _camera_block(cam)
    return "\n".join(lines) + "\n"


def write_skeletool(rig: Rig, path: str | Path) -> None:
    """Write ``rig`` as a Skeletool ``.calibration`` file, atomically."""
    atomic_write_text(path, dumps_skeletool(rig))


# ----------------------------------------------------------------------------------------------
# reading
def read_skeletool(path: str | Path) -> Rig:
    """Read a Skeletool ``.calibration`` file. Raises :class:`FileFormatError` naming the file,
    the camera and the field (with the line number)."""
    path = Path(path)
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
    seen: set[str] = set()
    for cam in cameras:
        if cam.name in seen:
            raise FileFormatError(path, "camera name used more than once", camera=cam.name,
                                  field="name")
        seen.add(cam.name)
    return Rig(cameras, world=WorldFrame(kind="custom", up="unknown",
                                         description=f"world frame of the Skeletool file "
                                                     f"{path.name}"))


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
    try:
        values = [float(t) for t in tok]
    except ValueError:
        raise FileFormatError(path, f"line {n}: expected numbers, got {' '.join(tok)!r}",
                              camera=name, field=key) from None
    if not all(np.isfinite(values)):
        raise FileFormatError(path, f"line {n}: contains NaN or infinity", camera=name,
                              field=key)
    return values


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
