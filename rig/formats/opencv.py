"""OpenCV FileStorage (YAML or XML) rig files, written and read by ``cv2.FileStorage`` itself.

Layout (``format: studio-opencv/1``; the full reference is docs/formats.md)::

    %YAML 1.2                      # OpenCV 4 writes %YAML:1.0; both read
    ---
    format: studio-opencv/1
    units: metres
    world: {kind, description, up}
    trigger: {frame_rate_hz, source}
    camera_count: 14
    cameras:                       # a sequence: the rig's order
       - name: cam00
         image_width: 1024
         image_height: 1024
         camera_matrix: !!opencv-matrix        # 3x3, pixels
         distortion_coefficients: !!opencv-matrix  # Dx1, OpenCV order k1 k2 p1 p2 k3 ...
         R: !!opencv-matrix                    # 3x3 world -> camera
         T: !!opencv-matrix                    # 3x1 world -> camera, metres
         serial: "SIM0000"                     # optional

OpenCV writes doubles with 17 significant digits, so every value survives exactly. A file from
OpenCV's own calibration sample (top-level ``camera_matrix``, ``distortion_coefficients``,
``image_width``, ``image_height``) reads as a one-camera rig at the world origin.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any, Literal, overload

import cv2
import numpy as np

from rig.camera import Camera
from rig.errors import FileFormatError, StudioError
from rig.fileio import atomic_path
from rig.formats.fields import check_unique_names
from rig.formats.studio import camera_from_dict
from rig.rig import Rig, TriggerConfig, WorldFrame

FORMAT = "studio-opencv/1"
SUFFIXES = (".yml", ".yaml", ".xml")
#: calibration.yaml field -> this format's field, for error messages
_FIELDS: dict[str | None, str] = {
    "K": "camera_matrix", "dist": "distortion_coefficients", "R": "R", "t": "T",
    "image_size": "image_width/image_height", "name": "name"}
_CV_ERRORS = (cv2.error, SystemError)  # cv2 sometimes wraps cv2.error in a SystemError


# ----------------------------------------------------------------------------------------------
# writing
def write_opencv(rig: Rig, path: str | Path) -> None:
    """Write ``rig`` as an OpenCV FileStorage file (``.yml``/``.yaml`` YAML, ``.xml`` XML).

    Atomic: written to a temporary sibling, read back with OpenCV and compared, then renamed.
    Raises :class:`StudioError` for a non-OpenCV lens model or a camera name that OpenCV would
    read back differently (e.g. ``true``, which its YAML reads as a number).
    """
    path = Path(path)
    if path.suffix.lower() not in SUFFIXES:
        raise StudioError(f"{path}: OpenCV FileStorage files end in {', '.join(SUFFIXES)}")
    for cam in rig:
        cam.require_opencv("the OpenCV FileStorage format")
    with atomic_path(path) as tmp:
        fs = cv2.FileStorage(str(tmp), cv2.FILE_STORAGE_WRITE)
        try:
            _write_storage(fs, rig)
        finally:
            fs.release()
        try:
            back = read_opencv(tmp)
        except FileFormatError as err:
            index = int(err.camera[1:]) if err.camera and err.camera.startswith("#") else None
            who = f"camera {rig[index].name!r}" if index is not None else f"camera {err.camera!r}"
            raise StudioError(f"{path}: {who} does not read back from OpenCV FileStorage "
                              f"({err.field}: {err.detail}); rename or fix the camera") from None
        for want, got in zip(rig.names, back.names, strict=True):
            if want != got:
                raise StudioError(f"{path}: camera name {want!r} reads back from OpenCV "
                                  f"FileStorage as {got!r}; rename the camera")


def _write_storage(fs: cv2.FileStorage, rig: Rig) -> None:
    fs.write("format", FORMAT)
    fs.write("units", "metres")
    fs.startWriteStruct("world", cv2.FILE_NODE_MAP)
    fs.write("kind", rig.world.kind)
    fs.write("description", rig.world.description)
    fs.write("up", rig.world.up)
    fs.endWriteStruct()
    fs.startWriteStruct("trigger", cv2.FILE_NODE_MAP)
    fs.write("frame_rate_hz", float(rig.trigger.frame_rate_hz))
    fs.write("source", rig.trigger.source)
    fs.endWriteStruct()
    fs.write("camera_count", len(rig))
    fs.startWriteStruct("cameras", cv2.FILE_NODE_SEQ)
    for cam in rig:
        fs.startWriteStruct("", cv2.FILE_NODE_MAP)
        fs.write("name", cam.name)
        fs.write("image_width", int(cam.width))
        fs.write("image_height", int(cam.height))
        fs.write("camera_matrix", cam.K)
        fs.write("distortion_coefficients", cam.dist.reshape(-1, 1))
        fs.write("R", cam.R_cam_world)
        fs.write("T", cam.t_cam_world.reshape(3, 1))
        if cam.serial is not None:
            fs.write("serial", cam.serial)
        fs.endWriteStruct()
    fs.endWriteStruct()


# ----------------------------------------------------------------------------------------------
# reading
def read_opencv(path: str | Path) -> Rig:
    """Read an OpenCV FileStorage rig file (see the module docstring for the layout).

    Raises :class:`FileFormatError` naming the file, camera and field on any problem.
    """
    path = Path(path)
    if not path.is_file():
        raise FileFormatError(path, "file not found")
    if path.stat().st_size == 0:
        raise FileFormatError(path, "file is empty")
    try:
        fs = cv2.FileStorage(str(path), cv2.FILE_STORAGE_READ)
    except _CV_ERRORS as err:
        raise FileFormatError(path, f"OpenCV cannot parse it: {_cv_message(err)}") from None
    if not fs.isOpened():
        raise FileFormatError(path, "OpenCV cannot open it as a FileStorage file")
    try:
        return _read_storage(fs, path)
    finally:
        fs.release()


def _read_storage(fs: cv2.FileStorage, path: Path) -> Rig:
    fmt = _string(fs.getNode("format"), path, None, "format", required=False)
    if fmt is not None and fmt != FORMAT:
        raise FileFormatError(path, f"expected {FORMAT!r}, got {fmt!r}", field="format")
    units = _string(fs.getNode("units"), path, None, "units", required=False)
    if units not in (None, "metres", "meters", "m"):
        raise FileFormatError(path, f"expected 'metres', got {units!r}", field="units")
    cams_node = fs.getNode("cameras")
    if cams_node.empty():
        if not fs.getNode("camera_matrix").empty():
            return Rig([_read_camera(fs.root(), path, 0, default_name=path.stem)],
                       world=_external_world(path))
        raise FileFormatError(path, "missing required field (a sequence of cameras, or a "
                                    "single-camera 'camera_matrix')", field="cameras")
    if not cams_node.isSeq() or cams_node.size() == 0:
        raise FileFormatError(path, "expected a non-empty sequence of cameras", field="cameras")
    cameras = [_read_camera(cams_node.at(i), path, i) for i in range(cams_node.size())]
    count = fs.getNode("camera_count")
    if not count.empty() and (not count.isInt() or int(count.real()) != len(cameras)):
        raise FileFormatError(path, f"says {count.real():g} cameras but the file holds "
                                    f"{len(cameras)}", field="camera_count")
    check_unique_names(cameras, path)
    world_node, trig_node = fs.getNode("world"), fs.getNode("trigger")
    for node, field in ((world_node, "world"), (trig_node, "trigger")):
        if not node.empty() and not node.isMap():
            raise FileFormatError(path, "expected a mapping", field=field)
    world = _external_world(path) if world_node.empty() else WorldFrame(
        kind=_string(world_node.getNode("kind"), path, None, "world.kind"),
        description=_string(world_node.getNode("description"), path, None, "world.description"),
        up=_string(world_node.getNode("up"), path, None, "world.up"))
    trigger = TriggerConfig() if trig_node.empty() else TriggerConfig(
        frame_rate_hz=_number(trig_node.getNode("frame_rate_hz"), path, None,
                              "trigger.frame_rate_hz"),
        source=_string(trig_node.getNode("source"), path, None, "trigger.source"))
    return Rig(cameras, trigger, world)


def _read_camera(node: cv2.FileNode, path: Path, index: int, default_name: str | None = None
                 ) -> Camera:
    label = f"#{index}"
    if not node.isMap():
        raise FileFormatError(path, "camera entry must be a mapping", camera=label)
    name = (default_name if default_name is not None and node.getNode("name").empty()
            else _string(node.getNode("name"), path, label, "name"))
    width = _integer(node.getNode("image_width"), path, name, "image_width")
    height = _integer(node.getNode("image_height"), path, name, "image_height")
    K = _matrix(node.getNode("camera_matrix"), path, name, "camera_matrix", (3, 3))
    dist_node = node.getNode("distortion_coefficients")
    dist = (np.zeros(5) if dist_node.empty() and default_name is not None
            else _matrix(dist_node, path, name, "distortion_coefficients", None))
    R = (np.eye(3) if node.getNode("R").empty() and default_name is not None
         else _matrix(node.getNode("R"), path, name, "R", (3, 3)))
    T = (np.zeros(3) if node.getNode("T").empty() and default_name is not None
         else _matrix(node.getNode("T"), path, name, "T", (3,)))
    serial = _string(node.getNode("serial"), path, name, "serial", required=False)
    d: dict[str, Any] = {"name": name, "image_size": [width, height], "K": K.tolist(),
                         "dist": dist.tolist(), "R": R.tolist(), "t": T.tolist(), "serial": serial}
    try:
        return camera_from_dict(d, path, index)
    except FileFormatError as err:
        raise FileFormatError(err.path, err.detail, camera=err.camera,
                              field=_FIELDS.get(err.field, err.field)) from None


def _matrix(node: cv2.FileNode, path: Path, camera: str | None, field: str,
            shape: tuple[int, ...] | None) -> np.ndarray:
    """A matrix node (``!!opencv-matrix`` or a plain sequence of numbers) as float64.

    ``shape`` (3,) accepts 3x1 and 1x3; ``None`` means a vector of any length (Dx1 or 1xD).
    """
    if node.empty():
        raise FileFormatError(path, "missing required field", camera=camera, field=field)
    if node.isMap():
        try:
            arr = node.mat()
        except _CV_ERRORS as err:
            raise FileFormatError(path, f"not a valid !!opencv-matrix: {_cv_message(err)}",
                                  camera=camera, field=field) from None
        if arr is None:
            raise FileFormatError(path, "expected an !!opencv-matrix with rows, cols, dt, data",
                                  camera=camera, field=field)
        arr = np.asarray(arr, dtype=np.float64)
    elif node.isSeq():
        items = [node.at(i) for i in range(node.size())]
        if not all(it.isReal() or it.isInt() for it in items):
            raise FileFormatError(path, "expected a sequence of numbers", camera=camera,
                                  field=field)
        arr = np.array([it.real() for it in items], dtype=np.float64)
    else:
        raise FileFormatError(path, "expected a matrix (!!opencv-matrix)", camera=camera,
                              field=field)
    got = "x".join(map(str, arr.shape))
    if shape is None or shape == (3,):  # vectors: Dx1, 1xD or a plain sequence
        if arr.ndim == 2 and 1 in arr.shape:
            arr = arr.reshape(-1)
    if (shape is None and arr.ndim != 1) or (shape is not None and arr.shape != shape):
        want = "Dx1" if shape is None else "3x1" if shape == (3,) else "x".join(map(str, shape))
        raise FileFormatError(path, f"expected a {want} matrix, got {got}", camera=camera,
                              field=field)
    if not np.all(np.isfinite(arr)):
        raise FileFormatError(path, "contains NaN or infinity", camera=camera, field=field)
    return arr


@overload
def _string(node: cv2.FileNode, path: Path, camera: str | None, field: str,
            required: Literal[True] = True) -> str: ...
@overload
def _string(node: cv2.FileNode, path: Path, camera: str | None, field: str,
            required: bool) -> str | None: ...
def _string(node: cv2.FileNode, path: Path, camera: str | None, field: str,
            required: bool = True) -> str | None:
    if node.empty():
        if required:
            raise FileFormatError(path, "missing required field", camera=camera, field=field)
        return None
    if not node.isString():
        raise FileFormatError(path, "expected a string (quote it)", camera=camera, field=field)
    return node.string()


def _integer(node: cv2.FileNode, path: Path, camera: str | None, field: str) -> int:
    if node.empty():
        raise FileFormatError(path, "missing required field", camera=camera, field=field)
    if not node.isInt() or node.real() <= 0:
        raise FileFormatError(path, "expected a positive integer (pixels)", camera=camera,
                              field=field)
    return int(node.real())


def _number(node: cv2.FileNode, path: Path, camera: str | None, field: str) -> float:
    if node.empty():
        raise FileFormatError(path, "missing required field", camera=camera, field=field)
    if not (node.isReal() or node.isInt()) or not np.isfinite(node.real()):
        raise FileFormatError(path, "expected a finite number", camera=camera, field=field)
    return float(node.real())


def _external_world(path: Path) -> WorldFrame:
    return WorldFrame(kind="custom", up="unknown",
                      description=f"world frame of the OpenCV file {path.name}")


def _cv_message(err: BaseException) -> str:
    cause = err.__cause__ if isinstance(err, SystemError) and err.__cause__ else err
    text = str(cause).strip().splitlines()
    return text[-1] if text else type(cause).__name__
