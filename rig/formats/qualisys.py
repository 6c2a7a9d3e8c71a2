"""Qualisys (QTM) calibration exports, ``*.qca.txt``: the XML file a Qualisys lab ships with its
video recordings (Pose2Sim's demos among them).

Layout (one ``<camera>`` per camera, in the file's order; attributes not listed are kept)::

    <calibration source=... type=...>
      <results .../>
      <cameras>
        <camera active="1" avg-residual="0.402" model="none" serial="cam01" viewrotation="0">
          <fov_video left="0" top="0" right="1087" bottom="1919"/>   # pixels, inclusive
          <transform x= y= z=  r11= ... r33=/>                        # mm; rotation, below
          <intrinsic focalLengthU= focalLengthV= centerPointU= centerPointV=   # 1/64 pixel
                     radialDistortion1..3= tangentalDistortion1..2= skew= .../>
        </camera>
      </cameras>
    </calibration>

Conversions, at this boundary only (docs/formats.md, "Qualisys"):

- **Pixels**: QTM's sensor coordinates are in 1/64 pixel (``sensorMaxU`` = 64 (width - 1));
  ``fx = focalLengthU / 64``, ``cx = centerPointU / 64 - fov_video.left`` (the video's first
  column is pixel 0, at integer pixel centres as in OpenCV); the image is the ``fov_video`` box,
  ``right - left + 1`` by ``bottom - top + 1``.
- **Pose**: ``(x, y, z)`` is the camera centre in the lab frame, in millimetres; the 3x3 matrix
  ``M = [[r11, r12, r13], [r21, ...], ...]`` maps the lab frame to QTM's camera frame, whose
  y and z axes point the other way from OpenCV's (y up, looking along -z). So
  ``R_cam_world = diag(1, -1, -1) M`` and ``t_cam_world = -R_cam_world c`` with ``c`` the centre
  in metres. These are the steps of Pose2Sim's ``read_qca`` (transpose, invert, turn 180
  degrees about x), as the data set's README lists them; the result matches Pose2Sim's
  published conversion of the same file (tests/rig/test_formats_qualisys.py).
- **Lens**: OpenCV ``(k1, k2, p1, p2, k3) = (radialDistortion1, radialDistortion2,
  tangentalDistortion1, tangentalDistortion2, radialDistortion3)``, coefficients of the
  normalised image coordinates, which the sub-pixel unit does not touch, so **not** divided by
  64. Pose2Sim divides them by 64 as it does the pixel values; on the real clip of
  ``../shared/data/real/pose2sim_multiperson_4cam/`` the two cannot be told apart (the lens
  moves the people's points by 0.4-2 px; docs/formats.md gives the figures).
  A non-zero ``skew`` or ``viewrotation`` is refused (their conventions are not documented).
- **Names**: a camera is named by its ``serial`` attribute (``cam01``), which is also its
  ``serial``; the file's order is the rig's order (Pose2Sim sorts them; the suite never does).
- **World frame**: the lab's, z up (QTM's default); the trigger gets the defaults.

:func:`write_qualisys` writes the same layout, the exact inverse of :func:`read_qualisys` up to
the millimetre conversion of the centre (:data:`T_ATOL_M`); the attributes a file had that the
suite does not use (``avg-residual``, ``fov_marker``, ...) are kept in ``camera.extra
["qualisys"]`` and ``rig.extra["qualisys"]`` and written back.

The XML is parsed with the standard library after refusing any document type declaration
(``<!DOCTYPE``, ``<!ENTITY``): a calibration never needs one, and entity expansion is how XML
files attack their readers.
"""

from __future__ import annotations

import re
import xml.etree.ElementTree as ET
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt

from rig.camera import Camera
from rig.errors import FileFormatError, StudioError
from rig.fileio import atomic_write_text, read_text
from rig.formats.fields import check_unique_names
from rig.formats.studio import camera_from_dict
from rig.rig import Rig, WorldFrame

SUFFIX = ".qca.txt"
#: QTM's sensor coordinates per pixel
SUBPIXELS = 64.0
MM_PER_M = 1000.0
#: QTM's camera frame -> OpenCV's: y and z turned round (180 degrees about x)
FLIP_YZ = np.diag([1.0, -1.0, -1.0])
#: rotations in these files are printed with 16-17 digits; anything further from orthonormal is
#: not a rotation (a typing error, a scaled matrix)
ROTATION_TOL = 1e-6
#: t_cam_world = -R c with c in metres from millimetres: the round trip through the file's centre
#: costs a few roundings of the largest coordinate (a few ulps of |c| < 10 m, 1.8e-15 m each)
T_ATOL_M = 1e-14
#: no image is wider or taller than this (a bound on the fov_video box, against junk)
MAX_PIXELS = 1 << 20
#: OpenCV coefficients the format holds, in OpenCV's order, and their attributes
_LENS_ATTRS = ("radialDistortion1", "radialDistortion2", "tangentalDistortion1",
               "tangentalDistortion2", "radialDistortion3")
_INTRINSIC_USED = ("focalLengthU", "focalLengthV", "centerPointU", "centerPointV", "skew",
                   *_LENS_ATTRS)
_TRANSFORM_USED = ("x", "y", "z", *(f"r{i}{j}" for i in (1, 2, 3) for j in (1, 2, 3)))
_FOV = ("left", "top", "right", "bottom")
#: the elements of a <camera> the suite reads (the others are kept as they were)
_OWN_CHILDREN = ("fov_video", "transform", "intrinsic")
_DOCTYPE = re.compile(r"<!\s*(DOCTYPE|ENTITY)", re.IGNORECASE)
_HEAD = re.compile(r"^\s*(<\?xml[^>]*\?>\s*)?<calibration[\s>]")


def looks_like_qualisys(head: str) -> bool:
    """True when ``head`` (a file's first characters) starts a QTM ``<calibration>`` document."""
    return bool(_HEAD.match(head.lstrip("\ufeff")))


# ----------------------------------------------------------------------------------------------
# the conventions, an exact-inverse pair
def pose_from_qualisys(M: np.ndarray, center_mm: npt.ArrayLike) -> tuple[np.ndarray, np.ndarray]:
    """QTM's ``transform`` -> ``(R_cam_world (3, 3), t_cam_world (3,) metres)``.

    Args:
        M: (3, 3) ``[[r11, r12, r13], [r21, r22, r23], [r31, r32, r33]]`` (lab -> QTM camera).
        center_mm: (3,) ``(x, y, z)``, the camera centre in the lab frame, millimetres.
    """
    R = FLIP_YZ @ np.asarray(M, dtype=np.float64)
    return R, -R @ (np.asarray(center_mm, dtype=np.float64) / MM_PER_M)


def pose_to_qualisys(R_cam_world: np.ndarray, t_cam_world: np.ndarray
                     ) -> tuple[np.ndarray, np.ndarray]:
    """The inverse of :func:`pose_from_qualisys`: ``(M (3, 3), center_mm (3,))``."""
    R = np.asarray(R_cam_world, dtype=np.float64)
    center = -R.T @ np.asarray(t_cam_world, dtype=np.float64)
    return FLIP_YZ @ R, center * MM_PER_M


# ----------------------------------------------------------------------------------------------
# writing
def _num(v: float) -> str:
    """Shortest text that reads back as the same double."""
    return repr(float(v))


def _camera_element(cam: Camera) -> ET.Element:
    cam.require_opencv("the Qualisys format")
    if cam.K[0, 1] != 0.0:
        raise StudioError(f"camera {cam.name!r}: the Qualisys writer does not write skew "
                          f"(K[0, 1] = {cam.K[0, 1]!r}); calibrate without skew")
    d = cam.dist14
    if np.any(d[5:] != 0.0):
        raise StudioError(f"camera {cam.name!r}: the Qualisys format holds k1 k2 p1 p2 k3 only; "
                          f"this lens has {cam.dist.size} coefficients with k4 .. ty not zero")
    kept = cam.extra.get("qualisys", {})
    attrs = dict(kept.get("camera", {}))
    attrs.update(serial=cam.name, viewrotation="0")
    attrs.setdefault("active", "1")
    el = ET.Element("camera", attrs)
    w, h = cam.image_size
    fov = dict(kept.get("fov_video", {}))
    left, top = (float(fov.get(k, 0)) for k in ("left", "top"))
    left_i, top_i = int(left), int(top)
    fov.update(left=str(left_i), top=str(top_i), right=str(left_i + w - 1),
               bottom=str(top_i + h - 1))
    boxes = kept.get("boxes", {})  # fov_marker, fov_video_max, ...: as they were
    order = kept.get("order") or [*boxes, *_OWN_CHILDREN]
    children = {tag: ET.Element(tag, boxes[tag]) for tag in boxes}
    children["fov_video"] = ET.Element("fov_video", fov)
    M, c = pose_to_qualisys(cam.R_cam_world, cam.t_cam_world)
    transform = {f"r{i + 1}{j + 1}": _num(M[i, j]) for i in range(3) for j in range(3)}
    transform.update(x=_num(c[0]), y=_num(c[1]), z=_num(c[2]))
    transform.update({k: v for k, v in kept.get("transform", {}).items()
                      if k not in _TRANSFORM_USED})
    children["transform"] = ET.Element("transform", transform)
    intrinsic = {k: v for k, v in kept.get("intrinsic", {}).items() if k not in _INTRINSIC_USED}
    intrinsic.setdefault("sensorMinU", "0")
    intrinsic.setdefault("sensorMinV", "0")
    intrinsic.setdefault("sensorMaxU", _num(SUBPIXELS * (left_i + w - 1)))
    intrinsic.setdefault("sensorMaxV", _num(SUBPIXELS * (top_i + h - 1)))
    intrinsic.update(focalLengthU=_num(SUBPIXELS * cam.fx), focalLengthV=_num(SUBPIXELS * cam.fy),
                     centerPointU=_num(SUBPIXELS * (cam.cx + left_i)),
                     centerPointV=_num(SUBPIXELS * (cam.cy + top_i)), skew="0")
    intrinsic.update({a: _num(v) for a, v in zip(_LENS_ATTRS, d[:5], strict=True)})
    children["intrinsic"] = ET.Element("intrinsic", intrinsic)
    el.extend(children[tag] for tag in order if tag in children)
    el.extend(children[tag] for tag in _OWN_CHILDREN if tag not in order)
    return el


def dumps_qualisys(rig: Rig) -> str:
    """The text of a ``.qca.txt`` file for ``rig`` (raises :class:`StudioError` for what the
    format cannot hold: skew, lens terms beyond k3, non-OpenCV lenses)."""
    kept = rig.extra.get("qualisys", {})
    root = ET.Element("calibration", dict(kept.get("calibration", {"type": "regular"})))
    if "results" in kept:
        ET.SubElement(root, "results", kept["results"])
    cameras = ET.SubElement(root, "cameras")
    for cam in rig:
        cameras.append(_camera_element(cam))
    ET.indent(root)
    return "<?xml version='1.0' encoding='UTF-8'?>\n" + ET.tostring(root, "unicode") + "\n"


def write_qualisys(rig: Rig, path: str | Path) -> None:
    """Write ``rig`` as a Qualisys ``.qca.txt`` file, atomically."""
    atomic_write_text(path, dumps_qualisys(rig))


# ----------------------------------------------------------------------------------------------
# reading
def read_qualisys(path: str | Path) -> Rig:
    """Read a Qualisys ``.qca.txt`` calibration (module doc for the conversions).

    Raises :class:`FileFormatError` naming the file, the camera and the field.
    """
    path = Path(path)
    text = read_text(path)
    if _DOCTYPE.search(text):
        raise FileFormatError(path, "holds a document type declaration (<!DOCTYPE or <!ENTITY); "
                                    "a Qualisys calibration has none: refused", field="xml")
    try:
        root = ET.fromstring(text.lstrip("\ufeff"))
    except ET.ParseError as err:
        raise FileFormatError(path, f"not well-formed XML ({err})", field="xml") from None
    if root.tag != "calibration":
        raise FileFormatError(path, f"expected a <calibration> document, got <{root.tag}>",
                              field="calibration")
    elements = root.findall("cameras/camera")
    if not elements:
        raise FileFormatError(path, "no <cameras><camera> elements", field="cameras")
    cameras = [_read_camera(path, i, el) for i, el in enumerate(elements)]
    check_unique_names(cameras, path, field="serial", what="camera serial")
    extra: dict[str, Any] = {"calibration": dict(root.attrib)}
    results = root.find("results")
    if results is not None:
        extra["results"] = dict(results.attrib)
    return Rig(cameras, world=WorldFrame(
        kind="custom", up="z", description=f"the Qualisys lab frame of {path.name} (z up)"),
        extra={"qualisys": extra})


def _number(path: Path, name: str, el: ET.Element, attr: str, default: float | None = None
            ) -> float:
    text = el.get(attr)
    if text is None:
        if default is not None:
            return default
        raise FileFormatError(path, f"<{el.tag}> has no {attr!r} attribute", camera=name,
                              field=f"{el.tag}.{attr}")
    try:
        value = float(text)
    except ValueError:
        raise FileFormatError(path, f"expected a number, got {text!r}", camera=name,
                              field=f"{el.tag}.{attr}") from None
    if not np.isfinite(value):
        raise FileFormatError(path, "NaN or infinity", camera=name, field=f"{el.tag}.{attr}")
    return value


def _child(path: Path, name: str, el: ET.Element, tag: str) -> ET.Element:
    child = el.find(tag)
    if child is None:
        raise FileFormatError(path, f"no <{tag}> element", camera=name, field=tag)
    return child


def _read_camera(path: Path, index: int, el: ET.Element) -> Camera:
    name = el.get("serial")
    if not name or not name.strip():
        raise FileFormatError(path, "no serial attribute (the camera's name)",
                              camera=f"#{index}", field="serial")
    if el.get("viewrotation", "0") not in ("0", "0.0"):
        raise FileFormatError(path, f"viewrotation {el.get('viewrotation')!r}: rotated views "
                                    f"are not supported; export the calibration unrotated",
                              camera=name, field="viewrotation")
    fov_el = _child(path, name, el, "fov_video")
    left, top, right, bottom = (_number(path, name, fov_el, k) for k in _FOV)
    if (not all(abs(v) <= MAX_PIXELS and v == int(v) for v in (left, top, right, bottom))
            or right < left or bottom < top):
        raise FileFormatError(path, f"expected integer pixels with left <= right and top <= "
                                    f"bottom, got {left:g} {top:g} {right:g} {bottom:g}",
                              camera=name, field="fov_video")
    size = [int(right - left) + 1, int(bottom - top) + 1]
    intr = _child(path, name, el, "intrinsic")
    fu, fv, cu, cv = (_number(path, name, intr, k) for k in _INTRINSIC_USED[:4])
    if _number(path, name, intr, "skew", 0.0) != 0.0:
        raise FileFormatError(path, "a non-zero skew is not supported", camera=name,
                              field="intrinsic.skew")
    dist = [_number(path, name, intr, a, 0.0) for a in _LENS_ATTRS]
    tr = _child(path, name, el, "transform")
    M = np.array([[_number(path, name, tr, f"r{i}{j}") for j in (1, 2, 3)] for i in (1, 2, 3)])
    err = float(np.abs(M.T @ M - np.eye(3)).max())
    if err > ROTATION_TOL or abs(np.linalg.det(M) - 1.0) > ROTATION_TOL:
        raise FileFormatError(path, f"r11 .. r33 is not a rotation (|M^T M - I| = {err:.2e}, "
                                    f"det = {np.linalg.det(M):.6f})", camera=name,
                              field="transform")
    R, t = pose_from_qualisys(M, [_number(path, name, tr, k) for k in "xyz"])
    K = [[fu / SUBPIXELS, 0.0, cu / SUBPIXELS - left], [0.0, fv / SUBPIXELS, cv / SUBPIXELS - top],
         [0.0, 0.0, 1.0]]
    d = {"name": name, "image_size": size, "K": K, "dist": dist, "R": R.tolist(),
         "t": t.tolist(), "serial": name}
    try:
        cam = camera_from_dict(d, path, index)
    except FileFormatError as err:
        renamed: dict[str | None, str] = {"K": "intrinsic", "R": "transform", "t": "transform"}
        field = renamed.get(err.field, err.field)
        raise FileFormatError(err.path, err.detail, camera=err.camera, field=field) from None
    kept = {"camera": {k: v for k, v in el.attrib.items() if k not in ("serial", "viewrotation")},
            "fov_video": dict(fov_el.attrib),
            "boxes": {c.tag: dict(c.attrib) for c in el if c.tag not in _OWN_CHILDREN},
            "order": [c.tag for c in el],
            "transform": {k: v for k, v in tr.attrib.items() if k not in _TRANSFORM_USED},
            "intrinsic": {k: v for k, v in intr.attrib.items() if k not in _INTRINSIC_USED}}
    cam.extra = {"qualisys": kept}
    return cam
