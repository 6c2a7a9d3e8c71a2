"""The suite's calibration file ``calibration.yaml`` (format ``studio-calibration/1``).

Units: metres. ``R``/``t`` map world to camera (``R_cam_world``, ``t_cam_world``). Cameras are a
list in the rig's order. Unknown fields at the top level and per camera are kept on round trips.
The full field reference is docs/formats.md.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from rig.camera import OPENCV_DIST_LENGTHS, Camera, DeviceSettings
from rig.errors import FileFormatError
from rig.fileio import atomic_write_text
from rig.formats.fields import check_unique_names
from rig.formats.yamlio import dump_yaml, flow, load_yaml
from rig.geometry.rotations import is_rotation
from rig.names import name_problem
from rig.rig import Rig, TriggerConfig, WorldFrame

FORMAT = "studio-calibration/1"
_CAMERA_KEYS = ("name", "image_size", "model", "K", "dist", "R", "t", "serial", "device",
                "mrcal_intrinsics")
_TOP_KEYS = ("format", "units", "world", "trigger", "cameras")
_DEVICE_KEYS = ("exposure_us", "gain_db", "pixel_format", "trigger_line")


# ----------------------------------------------------------------------------------------------
# reading
def _is_number(value: Any) -> bool:
    return isinstance(value, (int, float)) and not isinstance(value, bool)


def _all_numbers(value: Any) -> bool:
    """True for a number or (nested) lists of numbers; False for strings, booleans, None."""
    if isinstance(value, (list, tuple)):
        return all(_all_numbers(v) for v in value)
    return _is_number(value)


class _Checker:
    """Field access that raises FileFormatError naming the file, camera and field."""

    def __init__(self, path: Path | None, camera: str | None = None) -> None:
        self.path, self.camera = path, camera

    def fail(self, field: str | None, message: str) -> FileFormatError:
        return FileFormatError(self.path, message, camera=self.camera, field=field)

    def require(self, d: dict, key: str, prefix: str = "") -> Any:
        if key not in d or d[key] is None:
            raise self.fail(prefix + key, "missing required field")
        return d[key]

    def matrix(self, value: Any, shape: tuple[int, ...], field: str) -> np.ndarray:
        # numpy would turn "1.5" and True into numbers: only real numbers are accepted
        if not _all_numbers(value):
            raise self.fail(field, f"expected a {'x'.join(map(str, shape))} array of numbers, "
                                   f"got {value!r}")
        try:
            arr = np.array(value, dtype=np.float64)
        except (TypeError, ValueError):
            raise self.fail(field, f"expected a {'x'.join(map(str, shape))} array of numbers, "
                                   f"got {value!r}") from None
        if arr.shape != shape:
            raise self.fail(field, f"expected shape {list(shape)}, got {list(arr.shape)}")
        if not np.all(np.isfinite(arr)):
            raise self.fail(field, "contains NaN or infinity")
        return arr

    def vector(self, value: Any, field: str) -> np.ndarray:
        if not isinstance(value, (list, tuple)) or any(
            isinstance(v, (list, dict, bool)) for v in value
        ):
            raise self.fail(field, f"expected a list of numbers, got {value!r}")
        return self.matrix(value, (len(value),), field)


def camera_from_dict(d: Any, path: Path | None, index: int) -> Camera:
    """Parse one camera entry of a calibration file, validating every field."""
    chk = _Checker(path, camera=f"#{index}")
    if not isinstance(d, dict):
        raise chk.fail(None, f"camera entry must be a mapping, got {type(d).__name__}")
    name = chk.require(d, "name")
    if not isinstance(name, (str, int)) or isinstance(name, bool):
        raise chk.fail("name", f"expected a string, got {name!r}")
    name = str(name)
    chk.camera = name
    size = chk.require(d, "image_size")
    if (not isinstance(size, (list, tuple)) or len(size) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) and v > 0 for v in size)):
        raise chk.fail("image_size",
                       f"expected [width, height] as two positive integers, got {size!r}")
    model = d.get("model", "opencv")
    if not isinstance(model, str) or not (model == "opencv"
                                          or model.startswith("mrcal:LENSMODEL_")):
        raise chk.fail("model", f"expected 'opencv' or 'mrcal:LENSMODEL_...', got {model!r}")
    K = chk.matrix(chk.require(d, "K"), (3, 3), "K")
    if K[0, 0] <= 0 or K[1, 1] <= 0:
        raise chk.fail("K", f"focal lengths must be positive, got fx={K[0, 0]}, fy={K[1, 1]}")
    if not np.allclose(K[1, 0], 0) or not np.allclose(K[2], [0, 0, 1]):
        raise chk.fail("K", "expected [[fx, s, cx], [0, fy, cy], [0, 0, 1]]")
    dist = chk.vector(d.get("dist", [0.0] * 5), "dist")
    if dist.size not in OPENCV_DIST_LENGTHS:
        raise chk.fail("dist", f"expected {', '.join(map(str, OPENCV_DIST_LENGTHS))} OpenCV "
                               f"coefficients (k1 k2 p1 p2 k3 ...), got {dist.size}")
    R = chk.matrix(chk.require(d, "R"), (3, 3), "R")
    if not is_rotation(R, tol=1e-6):
        err = np.abs(R.T @ R - np.eye(3)).max()
        raise chk.fail("R", f"not a rotation matrix (|R^T R - I| = {err:.2e}, det = "
                            f"{np.linalg.det(R):.6f}; expected orthonormal with det +1)")
    t = chk.matrix(chk.require(d, "t"), (3,), "t")
    mrcal_intr = None
    if model != "opencv":
        mrcal_intr = chk.vector(chk.require(d, "mrcal_intrinsics"), "mrcal_intrinsics")
    serial = d.get("serial")
    device_d = d.get("device") or {}
    if not isinstance(device_d, dict):
        raise chk.fail("device", "expected a mapping")
    for key in ("exposure_us", "gain_db"):
        value = device_d.get(key)
        if value is not None and (not _is_number(value) or not np.isfinite(value)):
            raise chk.fail(f"device.{key}", f"expected a finite number, got {value!r}")
    for key in ("pixel_format", "trigger_line"):
        value = device_d.get(key)
        if value is not None and not isinstance(value, str):
            raise chk.fail(f"device.{key}", f"expected a string, got {value!r}")
    device = DeviceSettings(**{k: device_d.get(k) for k in _DEVICE_KEYS},
                            extra={k: v for k, v in device_d.items() if k not in _DEVICE_KEYS})
    extra = {k: v for k, v in d.items() if k not in _CAMERA_KEYS}
    return Camera(name=name, image_size=(size[0], size[1]), K=K, dist=dist, R_cam_world=R,
                  t_cam_world=t, model=model, mrcal_intrinsics=mrcal_intr,
                  serial=None if serial is None else str(serial), device=device, extra=extra)


def rig_from_dict(data: Any, path: Path | None = None) -> Rig:
    """Parse and validate the content of a calibration file."""
    chk = _Checker(path)
    if not isinstance(data, dict):
        raise chk.fail(None, "expected a mapping with 'format', 'units' and 'cameras'")
    fmt = data.get("format")
    if fmt != FORMAT:
        raise chk.fail("format", f"expected {FORMAT!r}, got {fmt!r}")
    units = data.get("units", "metres")
    if units not in ("metres", "meters", "m"):
        raise chk.fail("units", f"expected 'metres', got {units!r}")
    cams = chk.require(data, "cameras")
    if not isinstance(cams, list) or not cams:
        raise chk.fail("cameras", "expected a non-empty list of cameras (in the rig's order)")
    cameras = [camera_from_dict(c, path, i) for i, c in enumerate(cams)]
    for i, cam in enumerate(cameras):  # the commands write OUT/<camera>/: it stays inside OUT
        if (problem := name_problem(cam.name)) is not None:
            raise FileFormatError(path, f"camera name {cam.name!r} cannot be used as a folder "
                                        f"name: {problem}", camera=f"#{i}", field="name")
    check_unique_names(cameras, path)
    trig_d = data.get("trigger") or {}
    world_d = data.get("world") or {}
    if not isinstance(trig_d, dict):
        raise chk.fail("trigger", "expected a mapping")
    if not isinstance(world_d, dict):
        raise chk.fail("world", "expected a mapping")
    rate = trig_d.get("frame_rate_hz", 50.0)
    if not _is_number(rate) or not np.isfinite(rate) or rate <= 0:
        raise chk.fail("trigger.frame_rate_hz", f"expected a positive number (Hz), got {rate!r}")
    trigger = TriggerConfig(
        frame_rate_hz=float(rate), source=str(trig_d.get("source", "trigger-box")),
        extra={k: v for k, v in trig_d.items() if k not in ("frame_rate_hz", "source")})
    world = WorldFrame(
        kind=str(world_d.get("kind", "first-camera")),
        description=str(world_d.get("description", WorldFrame.description)),
        up=str(world_d.get("up", "-y")),
        extra={k: v for k, v in world_d.items() if k not in ("kind", "description", "up")})
    extra = {k: v for k, v in data.items() if k not in _TOP_KEYS}
    return Rig(cameras, trigger, world, extra)


def read_calibration(path: str | Path) -> Rig:
    """Read ``calibration.yaml``. Raises :class:`FileFormatError` naming file, camera and field."""
    path = Path(path)
    return rig_from_dict(load_yaml(path), path)


# ----------------------------------------------------------------------------------------------
# writing
def camera_to_dict(cam: Camera) -> dict[str, Any]:
    d: dict[str, Any] = {"name": cam.name, "image_size": flow(list(cam.image_size)),
                         "model": cam.model, "K": flow(cam.K), "dist": flow(cam.dist),
                         "R": flow(cam.R_cam_world), "t": flow(cam.t_cam_world)}
    if cam.mrcal_intrinsics is not None:
        d["mrcal_intrinsics"] = flow(cam.mrcal_intrinsics)
    if cam.serial is not None:
        d["serial"] = cam.serial
    dev = cam.device.to_dict()
    if dev:
        d["device"] = dev
    d.update(cam.extra)
    return d


def rig_to_dict(rig: Rig) -> dict[str, Any]:
    return {"format": FORMAT, "units": "metres", "world": rig.world.to_dict(),
            "trigger": rig.trigger.to_dict(), **rig.extra,
            "cameras": [camera_to_dict(c) for c in rig.cameras]}


def dumps_calibration(rig: Rig) -> str:
    header = ("# studio-calibration/1: R, t map world -> camera (X_cam = R X_world + t), metres;\n"
              "# K in pixels with pixel centres at integer coordinates (OpenCV); "
              "see docs/formats.md\n")
    return header + dump_yaml(rig_to_dict(rig))


def write_calibration(rig: Rig, path: str | Path) -> None:
    """Write ``calibration.yaml`` atomically (temporary file + rename)."""
    atomic_write_text(path, dumps_calibration(rig))
