"""mrcal ``.cameramodel`` files, written and read with mrcal's own API (``mrcal.cameramodel``).

A rig is a folder with one file per camera, named ``<index>-<camera>.cameramodel`` with the rig
index zero-padded (``00-cam00.cameramodel``) so that a shell glob lists them in the rig's order.
Conversions at this boundary (reference: docs/formats.md):

- lens: OpenCV with 4/5/8/12 coefficients <-> ``LENSMODEL_OPENCV4/5/8/12``, intrinsics
  ``fx fy cx cy`` then the coefficients in OpenCV order; pixel centres at integer coordinates
  in both. Other mrcal models (``LENSMODEL_SPLINED_STEREOGRAPHIC_...``, ``CAHVOR``, ...) become
  ``Camera(model='mrcal:LENSMODEL_...', mrcal_intrinsics=...)`` with ``K`` from fx fy cx cy;
- pose: ``rt_cam_ref`` = (Rodrigues vector, translation in metres) world -> camera, "ref" being
  our world frame.

mrcal writes 10 significant digits, so a file round trip keeps values to 5e-10 relative
(2e-7 px on a 1024 px image); in memory (:func:`camera_to_cameramodel`) the trip is exact.
"""

from __future__ import annotations

import ast
import re
import warnings
from pathlib import Path
from typing import Any

import numpy as np

from rig.camera import Camera
from rig.errors import FileFormatError, StudioError
from rig.fileio import atomic_dir, atomic_path
from rig.formats.fields import check_unique_names
from rig.formats.frames import natural_key
from rig.formats.studio import camera_from_dict
from rig.names import name_problem
from rig.rig import Rig, WorldFrame

SUFFIX = ".cameramodel"
#: OpenCV distortion length -> mrcal lens model
LENSMODEL_OF_LENGTH = {4: "LENSMODEL_OPENCV4", 5: "LENSMODEL_OPENCV5", 8: "LENSMODEL_OPENCV8",
                       12: "LENSMODEL_OPENCV12"}
_LENGTH_OF_LENSMODEL = {v: k for k, v in LENSMODEL_OF_LENGTH.items()}
_FILE_RE = re.compile(r"^(\d+)-(.+)\.cameramodel$")
_FIELDS: dict[str | None, str] = {
    "K": "intrinsics", "dist": "intrinsics", "R": "rt_cam_ref", "t": "rt_cam_ref",
    "image_size": "imagersize"}


def _mrcal():
    # imported late (a large C extension); its `import pipes` warns on Python 3.12: not ours
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        import mrcal
    return mrcal


# ----------------------------------------------------------------------------------------------
# camera <-> mrcal.cameramodel
def camera_to_cameramodel(cam: Camera):
    """The ``mrcal.cameramodel`` of ``cam`` (exact: no text involved)."""
    mrcal = _mrcal()
    if cam.is_opencv:
        lensmodel = LENSMODEL_OF_LENGTH.get(cam.dist.size)
        if lensmodel is None:
            raise StudioError(f"camera {cam.name!r}: mrcal has no lens model for a "
                              f"{cam.dist.size}-coefficient OpenCV model (the tilted-sensor "
                              f"terms tx, ty); mrcal supports 4, 5, 8 and 12 coefficients")
        if cam.K[0, 1] != 0.0:
            raise StudioError(f"camera {cam.name!r}: mrcal lens models have no skew "
                              f"(K[0, 1] = {cam.K[0, 1]})")
        intrinsics = np.concatenate([[cam.fx, cam.fy, cam.cx, cam.cy], cam.dist])
    else:
        lensmodel = cam.model.removeprefix("mrcal:")
        intrinsics = np.asarray(cam.mrcal_intrinsics, dtype=np.float64)
    rt = np.concatenate([mrcal.r_from_R(cam.R_cam_world), cam.t_cam_world])
    try:
        return mrcal.cameramodel(intrinsics=(lensmodel, intrinsics), rt_cam_ref=rt,
                                 imagersize=np.array(cam.image_size))
    except Exception as err:  # mrcal raises plain Exception / RuntimeError for bad intrinsics
        raise StudioError(f"camera {cam.name!r}: mrcal rejects the camera: {err}") from None


def cameramodel_to_camera(model, name: str, *, path: Path | None = None, index: int = 0
                          ) -> Camera:
    """The :class:`Camera` of a ``mrcal.cameramodel``; validated like every other format."""
    mrcal = _mrcal()
    lensmodel, intrinsics = model.intrinsics()
    intrinsics = np.asarray(intrinsics, dtype=np.float64)
    rt = np.asarray(model.rt_cam_ref(), dtype=np.float64)
    if not np.all(np.isfinite(rt)):
        raise FileFormatError(path, "contains NaN or infinity", camera=name, field="rt_cam_ref")
    if not np.all(np.isfinite(intrinsics)):
        raise FileFormatError(path, "contains NaN or infinity", camera=name, field="intrinsics")
    meta = mrcal.lensmodel_metadata_and_config(lensmodel)
    if not meta.get("has_core", 0):
        raise FileFormatError(path, f"lens model {lensmodel} has no fx fy cx cy core",
                              camera=name, field="lensmodel")
    fx, fy, cx, cy = intrinsics[:4]
    d: dict[str, Any] = {"name": name, "image_size": [int(v) for v in model.imagersize()],
                         "K": [[fx, 0.0, cx], [0.0, fy, cy], [0.0, 0.0, 1.0]],
                         "R": mrcal.R_from_r(rt[:3]).tolist(), "t": rt[3:].tolist()}
    if lensmodel in _LENGTH_OF_LENSMODEL:
        d["dist"] = intrinsics[4:].tolist()
    elif lensmodel == "LENSMODEL_PINHOLE":
        d["dist"] = [0.0, 0.0, 0.0, 0.0]
    else:
        d["model"] = f"mrcal:{lensmodel}"
        d["mrcal_intrinsics"] = intrinsics.tolist()
    try:
        return camera_from_dict(d, path, index)
    except FileFormatError as err:
        raise FileFormatError(err.path, err.detail, camera=err.camera,
                              field=_FIELDS.get(err.field, err.field)) from None


# ----------------------------------------------------------------------------------------------
# files
def camera_file_name(index: int, name: str, n_cameras: int) -> str:
    """``<index>-<name>.cameramodel``, the index zero-padded to at least 2 digits."""
    width = max(2, len(str(n_cameras - 1)))
    return f"{index:0{width}d}-{name}{SUFFIX}"


def write_mrcal(rig: Rig, path: str | Path, *, overwrite: bool = True) -> None:
    """Write ``rig`` as a folder of ``.cameramodel`` files (or one file if ``path`` ends in
    ``.cameramodel`` and the rig has one camera).

    Atomic (temporary folder renamed onto ``path``). An existing folder is replaced only when
    ``overwrite`` and it holds nothing but ``.cameramodel`` files.
    """
    path = Path(path)
    models = [camera_to_cameramodel(cam) for cam in rig]
    for cam in rig:
        if name_problem(cam.name) is not None or cam.name.startswith("."):
            raise StudioError(f"camera {cam.name!r}: the name must be usable in a file name "
                              f"(no '/', '\\', NUL or control characters, not starting with "
                              f"'.')")
    if path.suffix == SUFFIX:
        if len(rig) != 1:
            raise StudioError(f"{path}: one .cameramodel file holds one camera, the rig has "
                              f"{len(rig)}; give a folder instead")
        if path.exists() and not overwrite:
            raise StudioError(f"{path} already exists")
        with atomic_path(path) as tmp:
            models[0].write(str(tmp), note=f"studio suite camera {rig[0].name!r}")
        return
    if path.exists():
        if not overwrite:
            raise StudioError(f"{path} already exists")
        if not path.is_dir():
            raise StudioError(f"{path} exists and is not a folder")
        foreign = sorted(p.name for p in path.iterdir() if p.suffix != SUFFIX)
        if foreign:
            raise StudioError(f"{path} holds files other than .cameramodel "
                              f"({', '.join(foreign[:3])}); refusing to replace it")
    with atomic_dir(path, overwrite=True) as tmp:
        for i, (cam, model) in enumerate(zip(rig, models, strict=True)):
            model.write(str(tmp / camera_file_name(i, cam.name, len(rig))),
                        note=f"studio suite camera {cam.name!r}, rig index {i}")


def read_mrcal(path: str | Path) -> Rig:
    """Read a folder of ``.cameramodel`` files (rig order = the numeric file-name prefix) or
    one ``.cameramodel`` file. Raises :class:`FileFormatError` naming file, camera and field."""
    path = Path(path)
    if path.is_dir():
        files = _ordered_files(path)
    elif path.is_file():
        files = [path]
    else:
        raise FileFormatError(path, "file not found")
    cameras = []
    for index, file in enumerate(files):
        match = _FILE_RE.match(file.name)
        name = match.group(2) if match else file.stem
        cameras.append(cameramodel_to_camera(_load(file, name), name, path=file, index=index))
    check_unique_names(cameras, files, field="file name")
    return Rig(cameras, world=WorldFrame(kind="custom", up="unknown",
                                         description=f"reference frame of the mrcal models "
                                                     f"in {path.name}"))


def _ordered_files(folder: Path) -> list[Path]:
    files = [p for p in folder.iterdir() if p.suffix == SUFFIX and p.is_file()]
    if not files:
        raise FileFormatError(folder, "no .cameramodel files in this folder")
    matches = {p: _FILE_RE.match(p.name) for p in files}
    if all(matches.values()):
        number = {p: int(m.group(1)) for p, m in matches.items() if m is not None}
        indexed = sorted(files, key=number.__getitem__)
        indices = [number[p] for p in indexed]
        for a, b, file in zip(indices, indices[1:], indexed[1:], strict=False):
            if a == b:
                raise FileFormatError(file, f"rig index {b} used by two files",
                                      field="file name")
        return indexed
    return sorted(files, key=lambda p: natural_key(p.name))


def _load(file: Path, name: str):
    """Check the fields (for messages naming them), then let mrcal parse the file."""
    try:
        text = file.read_text(encoding="utf-8")
    except (OSError, UnicodeDecodeError) as err:
        raise FileFormatError(file, f"cannot read: {err}") from None
    try:
        data = ast.literal_eval(text)
    except (SyntaxError, ValueError, TypeError, MemoryError, RecursionError):
        raise FileFormatError(file, "not a valid .cameramodel (a Python dict literal)",
                              camera=name) from None
    if not isinstance(data, dict):
        raise FileFormatError(file, "expected a dict", camera=name)
    _check_fields(data, file, name)
    mrcal = _mrcal()
    try:
        return mrcal.cameramodel(str(file))
    except Exception as err:  # mrcal raises plain Exception (and subclasses) for bad content
        raise FileFormatError(file, f"mrcal cannot read it: {err}", camera=name) from None


def _check_fields(data: dict, file: Path, name: str) -> None:
    lensmodel = data.get("lensmodel", data.get("distortion_model"))
    if lensmodel is None:
        raise FileFormatError(file, "missing required field", camera=name, field="lensmodel")
    if not isinstance(lensmodel, str) or not lensmodel.startswith(("LENSMODEL_", "DISTORTION_")):
        raise FileFormatError(file, f"expected 'LENSMODEL_...', got {lensmodel!r}", camera=name,
                              field="lensmodel")
    for field, size in (("intrinsics", None), ("rt_cam_ref", 6), ("imagersize", 2)):
        key = "extrinsics" if field == "rt_cam_ref" and field not in data else field
        value = data.get(key)
        if value is None:
            raise FileFormatError(file, "missing required field", camera=name, field=field)
        if not isinstance(value, (list, tuple)) or not all(
                isinstance(v, (int, float)) and not isinstance(v, bool) for v in value):
            raise FileFormatError(file, f"expected a list of numbers, got {value!r}",
                                  camera=name, field=key)
        if size is not None and len(value) != size:
            raise FileFormatError(file, f"expected {size} numbers, got {len(value)}",
                                  camera=name, field=key)
        if not all(np.isfinite(value)):
            raise FileFormatError(file, "contains NaN or infinity", camera=name, field=key)
    if not all(isinstance(v, int) and v > 0 for v in data["imagersize"]):
        raise FileFormatError(file, "expected [width, height] as positive integers",
                              camera=name, field="imagersize")
    lensmodel = lensmodel.replace("DISTORTION", "LENSMODEL")  # mrcal's legacy spelling
    try:
        n_params = _mrcal().lensmodel_num_params(lensmodel)
    except (RuntimeError, ValueError, TypeError):
        raise FileFormatError(file, f"unknown mrcal lens model {lensmodel!r}", camera=name,
                              field="lensmodel") from None
    if len(data["intrinsics"]) != n_params:
        raise FileFormatError(file, f"{lensmodel} has {n_params} intrinsics, got "
                                    f"{len(data['intrinsics'])}", camera=name, field="intrinsics")
