"""COLMAP sparse models: the text files (``cameras.txt``, ``images.txt``, ``points3D.txt``) and
``pycolmap.Reconstruction`` (which also reads and writes the binary ``.bin`` model).

Conversions at this boundary only (reference: docs/formats.md):

- pixels: COLMAP puts the centre of the top-left pixel at (0.5, 0.5), we put it at (0, 0):
  ``cx_colmap = cx + 0.5``, ``cy_colmap = cy + 0.5``;
- lens: 4 coefficients -> ``OPENCV`` (fx fy cx cy k1 k2 p1 p2), 5 or 8 -> ``FULL_OPENCV``
  (fx fy cx cy k1 k2 p1 p2 k3 k4 k5 k6); COLMAP cannot store skew, thin-prism or tilt terms;
- pose: ``images.txt`` holds world -> camera as a unit quaternion ``QW QX QY QZ`` and ``TX TY TZ``
  (metres, as in our rig);
- one image per camera, ``IMAGE_ID = CAMERA_ID = rig index + 1``, named ``<camera>.png`` by
  default; reading names each camera after its image with the image extension removed, in
  ``IMAGE_ID`` order.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any

import numpy as np

from rig.camera import Camera
from rig.errors import FileFormatError, StudioError
from rig.fileio import atomic_dir, read_text
from rig.formats.fields import parse_numbers
from rig.formats.studio import camera_from_dict
from rig.rig import Rig, WorldFrame

#: files a COLMAP model folder may hold (text and binary); anything else blocks an overwrite
MODEL_FILES = frozenset({"cameras.txt", "images.txt", "points3D.txt", "rigs.txt", "frames.txt",
                         "cameras.bin", "images.bin", "points3D.bin", "rigs.bin", "frames.bin"})
#: image-name extensions removed to get the camera name back
IMAGE_EXTENSIONS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".exr", ".webp", ".pgm",
                    ".ppm")
#: COLMAP camera models that are exactly an OpenCV model: name -> (params, dist builder)
_READ_MODELS = {
    "SIMPLE_PINHOLE": 3, "PINHOLE": 4, "SIMPLE_RADIAL": 4, "RADIAL": 5, "OPENCV": 8,
    "FULL_OPENCV": 12,
}
_FIELDS: dict[str | None, str] = {
    "K": "PARAMS", "dist": "PARAMS", "R": "QW QX QY QZ", "t": "TX TY TZ",
    "image_size": "WIDTH HEIGHT", "name": "NAME"}
_PIXEL_SHIFT = 0.5  # COLMAP pixel centre (0.5, 0.5) minus ours (0, 0)


# ----------------------------------------------------------------------------------------------
# quaternions (Hamilton, w first, as COLMAP)
def matrix_to_quat_wxyz(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation matrix to a unit quaternion ``(4,)`` = (w, x, y, z), w >= 0.

    Shepperd's method: the largest of the four squared components is computed first, so the
    result keeps full precision for every rotation.
    """
    R = np.asarray(R, dtype=np.float64)
    tr = R[0, 0] + R[1, 1] + R[2, 2]
    diag = np.array([tr, R[0, 0], R[1, 1], R[2, 2]])
    k = int(np.argmax(diag))
    if k == 0:
        s = 2.0 * np.sqrt(1.0 + tr)
        q = [0.25 * s, (R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s]
    elif k == 1:
        s = 2.0 * np.sqrt(1.0 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [(R[2, 1] - R[1, 2]) / s, 0.25 * s, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s]
    elif k == 2:
        s = 2.0 * np.sqrt(1.0 - R[0, 0] + R[1, 1] - R[2, 2])
        q = [(R[0, 2] - R[2, 0]) / s, (R[0, 1] + R[1, 0]) / s, 0.25 * s, (R[1, 2] + R[2, 1]) / s]
    else:
        s = 2.0 * np.sqrt(1.0 - R[0, 0] - R[1, 1] + R[2, 2])
        q = [(R[1, 0] - R[0, 1]) / s, (R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, 0.25 * s]
    q_wxyz = np.array(q)
    q_wxyz /= np.linalg.norm(q_wxyz)
    return -q_wxyz if q_wxyz[0] < 0 else q_wxyz


def quat_wxyz_to_matrix(q: np.ndarray) -> np.ndarray:
    """Unit quaternion ``(4,)`` = (w, x, y, z) to a (3, 3) rotation matrix."""
    w, x, y, z = np.asarray(q, dtype=np.float64)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])


# ----------------------------------------------------------------------------------------------
# camera <-> COLMAP camera model
def camera_to_colmap_params(cam: Camera) -> tuple[str, list[float]]:
    """(model name, PARAMS) of ``cam`` in COLMAP's conventions (pixel centre at 0.5)."""
    cam.require_opencv("the COLMAP format")
    if cam.K[0, 1] != 0.0:
        raise StudioError(f"camera {cam.name!r}: COLMAP camera models have no skew "
                          f"(K[0, 1] = {cam.K[0, 1]}); use another format")
    d = cam.dist
    if d.size > 8 and np.any(d[8:] != 0.0):
        raise StudioError(
            f"camera {cam.name!r}: COLMAP cannot store the thin-prism (s1..s4) or tilted-sensor "
            f"(tx, ty) terms of a {d.size}-coefficient OpenCV model; use the studio, OpenCV or "
            f"mrcal format (mrcal keeps s1..s4), or refit with at most 8 coefficients")
    core = [cam.fx, cam.fy, cam.cx + _PIXEL_SHIFT, cam.cy + _PIXEL_SHIFT]
    if d.size == 4:
        return "OPENCV", core + d.tolist()
    return "FULL_OPENCV", core + np.concatenate([d[:8], np.zeros(8 - min(d.size, 8))]).tolist()


def colmap_params_to_intrinsics(model: str, params: list[float]) -> tuple[np.ndarray, np.ndarray]:
    """(K (3, 3), dist (D,)) of a COLMAP camera, pixel centres moved to integer coordinates.

    ``FULL_OPENCV`` whose k4 k5 k6 are all zero reads as 5 coefficients (what we write for 5).
    Raises ``KeyError`` for a model without an exact OpenCV equivalent, ``ValueError`` for a
    wrong parameter count.
    """
    want = _READ_MODELS[model]
    if len(params) != want:
        raise ValueError(f"{model} has {want} parameters, got {len(params)}")
    p = [float(v) for v in params]
    if model in ("SIMPLE_PINHOLE", "SIMPLE_RADIAL", "RADIAL"):
        fx = fy = p[0]
        cx, cy, extra = p[1], p[2], p[3:]
    else:
        fx, fy, cx, cy, extra = p[0], p[1], p[2], p[3], p[4:]
    if model == "SIMPLE_RADIAL":
        dist = [extra[0], 0.0, 0.0, 0.0]
    elif model == "RADIAL":
        dist = [extra[0], extra[1], 0.0, 0.0]
    elif model == "FULL_OPENCV":
        dist = extra[:5] if extra[5:] == [0.0, 0.0, 0.0] else extra
    else:
        dist = extra or [0.0, 0.0, 0.0, 0.0]
    K = np.array([[fx, 0.0, cx - _PIXEL_SHIFT], [0.0, fy, cy - _PIXEL_SHIFT], [0.0, 0.0, 1.0]])
    return K, np.array(dist, dtype=np.float64)


def _image_names(rig: Rig, image_names: list[str] | None) -> list[str]:
    names = [f"{cam.name}.png" for cam in rig] if image_names is None else list(image_names)
    if len(names) != len(rig):
        raise StudioError(f"image_names has {len(names)} names for {len(rig)} cameras")
    for cam, name in zip(rig, names, strict=True):
        if not name or any(ch.isspace() for ch in name):
            raise StudioError(f"camera {cam.name!r}: COLMAP image names cannot be empty or hold "
                              f"white space, got {name!r}")
    if len(set(names)) != len(names):
        raise StudioError("COLMAP image names must be unique")
    return names


def camera_name_from_image(image_name: str) -> str:
    """The camera name of an image: its image extension removed (``cam00.png`` -> ``cam00``)."""
    root, ext = os.path.splitext(image_name)
    return root if ext.lower() in IMAGE_EXTENSIONS and root else image_name


# ----------------------------------------------------------------------------------------------
# text model
def write_colmap(rig: Rig, path: str | Path, *, binary: bool = False,
                 image_names: list[str] | None = None, overwrite: bool = True) -> None:
    """Write ``rig`` as a COLMAP model folder: text (our writer) or ``binary`` (pycolmap).

    Atomic: the folder is built beside ``path`` and renamed onto it. An existing ``path`` is
    replaced only when ``overwrite`` and it holds nothing but COLMAP model files.
    """
    path = Path(path)
    _check_target(path, overwrite)
    texts = None if binary else _model_texts(rig, image_names)
    rec = rig_to_reconstruction(rig, image_names) if binary else None
    with atomic_dir(path, overwrite=True) as tmp:
        if rec is not None:
            rec.write(str(tmp))
        else:
            assert texts is not None  # written as text when not binary
            for name, text in texts.items():
                (tmp / name).write_text(text, encoding="utf-8")


def _check_target(path: Path, overwrite: bool) -> None:
    if not path.exists():
        return
    if not overwrite:
        raise StudioError(f"{path} already exists")
    if not path.is_dir():
        raise StudioError(f"{path} exists and is not a folder; a COLMAP model is a folder")
    foreign = sorted(p.name for p in path.iterdir() if p.name not in MODEL_FILES)
    if foreign:
        raise StudioError(f"{path} holds files that are not part of a COLMAP model "
                          f"({', '.join(foreign[:3])}{' ...' if len(foreign) > 3 else ''}); "
                          f"refusing to replace it, choose another folder")


def _model_texts(rig: Rig, image_names: list[str] | None) -> dict[str, str]:
    names = _image_names(rig, image_names)
    cams = ["# Camera list with one line of data per camera:",
            "#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]",
            "# Pixel centres at half-integers (COLMAP); written by the studio suite",
            f"# Number of cameras: {len(rig)}"]
    imgs = ["# Image list with two lines of data per image:",
            "#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME",
            "#   POINTS2D[] as (X, Y, POINT3D_ID)",
            f"# Number of images: {len(rig)}, mean observations per image: 0"]
    for i, (cam, image_name) in enumerate(zip(rig, names, strict=True)):
        model, params = camera_to_colmap_params(cam)
        cams.append(" ".join([str(i + 1), model, str(cam.width), str(cam.height),
                              *map(repr, params)]))
        q = matrix_to_quat_wxyz(cam.R_cam_world)
        imgs.append(" ".join([str(i + 1), *map(repr, q.tolist()),
                              *map(repr, cam.t_cam_world.tolist()), str(i + 1), image_name]))
        imgs.append("")
    pts = ["# 3D point list with one line of data per point:",
           "#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)",
           "# Number of points: 0, mean track length: 0"]
    return {"cameras.txt": "\n".join(cams) + "\n", "images.txt": "\n".join(imgs) + "\n",
            "points3D.txt": "\n".join(pts) + "\n"}


def read_colmap(path: str | Path) -> Rig:
    """Read a COLMAP model folder: ``cameras.txt``/``images.txt`` with our parser, else the
    binary model with pycolmap. Raises :class:`FileFormatError` naming file, camera and field."""
    path = Path(path)
    if not path.is_dir():
        raise FileFormatError(path, "not a folder; a COLMAP model is a folder holding "
                                    "cameras.txt and images.txt (or the .bin files)")
    if (path / "cameras.txt").is_file():
        return _read_text_model(path)
    if (path / "cameras.bin").is_file():
        import pycolmap

        try:
            rec = pycolmap.Reconstruction(str(path))
        except (RuntimeError, ValueError) as err:
            raise FileFormatError(path, f"pycolmap cannot read the binary model: {err}") from None
        return reconstruction_to_rig(rec, path=path)
    raise FileFormatError(path, "no cameras.txt or cameras.bin in this folder")


def _data_lines(file: Path) -> list[tuple[int, str]]:
    """(line number, stripped text) of every line; comments blanked, blank lines kept."""
    text = read_text(file)
    return [(n, "" if line.strip().startswith("#") else line.strip())
            for n, line in enumerate(text.splitlines(), start=1)]


def _parse_int(token: str, file: Path, camera: str, field: str, line: int) -> int:
    try:
        value = int(token)
    except ValueError:
        raise FileFormatError(file, f"line {line}: expected an integer, got {token!r}",
                              camera=camera, field=field) from None
    return value


def _read_text_model(path: Path) -> Rig:
    cams_file, imgs_file = path / "cameras.txt", path / "images.txt"
    intrinsics: dict[int, tuple[int, int, str, list[float], int]] = {}
    for n, line in _data_lines(cams_file):
        if not line:
            continue
        tok = line.split()
        label = f"CAMERA_ID {tok[0]}"
        if len(tok) < 5:
            raise FileFormatError(cams_file, f"line {n}: expected CAMERA_ID MODEL WIDTH HEIGHT "
                                             f"PARAMS[], got {line!r}", camera=label)
        cid = _parse_int(tok[0], cams_file, label, "CAMERA_ID", n)
        if cid in intrinsics:
            raise FileFormatError(cams_file, f"line {n}: camera id used more than once",
                                  camera=label, field="CAMERA_ID")
        w = _parse_int(tok[2], cams_file, label, "WIDTH", n)
        h = _parse_int(tok[3], cams_file, label, "HEIGHT", n)
        params = parse_numbers(tok[4:], cams_file, n, camera=label, field="PARAMS")
        intrinsics[cid] = (w, h, tok[1], params, n)
    cameras = []
    lines = _data_lines(imgs_file)
    i, index, seen_ids = 0, 0, set()
    while i < len(lines):
        n, line = lines[i]
        if not line:
            i += 1
            continue
        i += 2  # COLMAP: the line after an image line is its POINTS2D line, even when empty
        tok = line.split()
        if len(tok) < 10:
            raise FileFormatError(imgs_file, f"line {n}: expected IMAGE_ID QW QX QY QZ TX TY TZ "
                                             f"CAMERA_ID NAME, got {line!r}")
        image_name = " ".join(tok[9:])
        name = camera_name_from_image(image_name)
        iid = _parse_int(tok[0], imgs_file, name, "IMAGE_ID", n)
        if iid in seen_ids:
            raise FileFormatError(imgs_file, f"line {n}: image id used more than once",
                                  camera=name, field="IMAGE_ID")
        seen_ids.add(iid)
        q = np.array(parse_numbers(tok[1:5], imgs_file, n, camera=name, field="QW QX QY QZ"))
        t = parse_numbers(tok[5:8], imgs_file, n, camera=name, field="TX TY TZ")
        cid = _parse_int(tok[8], imgs_file, name, "CAMERA_ID", n)
        if cid not in intrinsics:
            raise FileFormatError(imgs_file, f"line {n}: camera id {cid} is not in cameras.txt",
                                  camera=name, field="CAMERA_ID")
        w, h, model, params, cam_line = intrinsics[cid]
        try:
            K, dist = colmap_params_to_intrinsics(model, params)
        except KeyError:
            raise FileFormatError(cams_file, f"line {cam_line}: camera model {model!r} has no "
                                             f"exact OpenCV equivalent (supported: "
                                             f"{', '.join(_READ_MODELS)})",
                                  camera=name, field="MODEL") from None
        except ValueError as err:
            raise FileFormatError(cams_file, f"line {cam_line}: {err}", camera=name,
                                  field="PARAMS") from None
        R = _quat_to_rotation(q, imgs_file, name, n)
        cameras.append(_camera({"name": name, "image_size": [w, h], "K": K.tolist(),
                                "dist": dist.tolist(), "R": R.tolist(), "t": t},
                               imgs_file, index, image_id=iid, cameras_file=cams_file))
        index += 1
    return _make_rig(cameras, imgs_file, path)


def _quat_to_rotation(q: np.ndarray, file: Path | None, camera: str, line: int | None
                      ) -> np.ndarray:
    norm = float(np.linalg.norm(q))
    if abs(norm - 1.0) > 1e-6:
        where = f"line {line}: " if line is not None else ""
        raise FileFormatError(file, f"{where}quaternion norm is {norm:.9g}, expected 1 (a "
                                    f"rotation)", camera=camera, field="QW QX QY QZ")
    return quat_wxyz_to_matrix(q / norm)


def _camera(d: dict[str, Any], file: Path | None, index: int, image_id: int,
            cameras_file: Path | None = None) -> Camera:
    """Validate through the calibration.yaml checks; name COLMAP's file and field on error."""
    try:
        return camera_from_dict(d, file, index)
    except FileFormatError as err:
        field = _FIELDS.get(err.field, err.field)
        where = cameras_file if cameras_file and field in ("PARAMS", "WIDTH HEIGHT") else file
        raise FileFormatError(where, f"image {image_id}: {err.detail}", camera=err.camera,
                              field=field) from None


def _make_rig(cameras: list[Camera], file: Path | None, model_path: Path | None) -> Rig:
    if not cameras:
        raise FileFormatError(file, "the model holds no images (one image per camera)")
    seen: set[str] = set()
    for cam in cameras:
        if cam.name in seen:
            raise FileFormatError(file, "two images give the same camera name (one image per "
                                        "camera expected)", camera=cam.name, field="NAME")
        seen.add(cam.name)
    where = f" {model_path.name}" if model_path is not None else ""
    return Rig(cameras, world=WorldFrame(kind="custom", up="unknown",
                                         description=f"world frame of the COLMAP model{where}"))


# ----------------------------------------------------------------------------------------------
# pycolmap
def rig_to_reconstruction(rig: Rig, image_names: list[str] | None = None):
    """A ``pycolmap.Reconstruction`` with one camera (trivial rig) and one posed image (trivial
    frame) per rig camera; ids = rig index + 1. Returns ``pycolmap.Reconstruction``."""
    import pycolmap

    names = _image_names(rig, image_names)
    rec = pycolmap.Reconstruction()
    for i, (cam, image_name) in enumerate(zip(rig, names, strict=True)):
        model, params = camera_to_colmap_params(cam)
        rec.add_camera_with_trivial_rig(pycolmap.Camera(
            model=model, width=cam.width, height=cam.height, params=params, camera_id=i + 1))
        pose = pycolmap.Rigid3d(pycolmap.Rotation3d(cam.R_cam_world), cam.t_cam_world)
        image = pycolmap.Image(name=image_name, camera_id=i + 1, image_id=i + 1)
        rec.add_image_with_trivial_frame(image, pose)
    return rec


def reconstruction_to_rig(rec, *, path: Path | None = None) -> Rig:
    """The rig of a ``pycolmap.Reconstruction``: one camera per posed image, in image-id order."""
    cameras = []
    for index, iid in enumerate(sorted(rec.images.keys())):
        image = rec.images[iid]
        name = camera_name_from_image(image.name)
        if not image.has_pose:
            raise FileFormatError(path, f"image {iid} has no pose", camera=name,
                                  field="cam_from_world")
        pose = image.cam_from_world
        pose = pose() if callable(pose) else pose  # a method in pycolmap >= 3.12
        colmap_cam = rec.cameras[image.camera_id]
        model = colmap_cam.model.name
        try:
            K, dist = colmap_params_to_intrinsics(model, list(colmap_cam.params))
        except KeyError:
            raise FileFormatError(path, f"camera model {model!r} has no exact OpenCV "
                                        f"equivalent", camera=name, field="MODEL") from None
        xyzw = np.asarray(pose.rotation.quat, dtype=np.float64)
        R = _quat_to_rotation(np.array([xyzw[3], *xyzw[:3]]), path, name, None)
        cameras.append(_camera({"name": name, "image_size": [colmap_cam.width, colmap_cam.height],
                                "K": K.tolist(), "dist": dist.tolist(), "R": R.tolist(),
                                "t": np.asarray(pose.translation, dtype=np.float64).tolist()},
                               path, index, image_id=iid))
    return _make_rig(cameras, path, path)
