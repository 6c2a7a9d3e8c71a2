"""Where frames come from: image folders (``CAPTURE/<camera>/<frame:06d>.png|jpg``, the simulated
sessions' layout) and recorder sessions (docs/session-format.md, read through
:func:`rig.formats.session.open_session`, imported only when a session is opened).

Both give camera names, trigger indices and RGB images (H, W, 3) uint8; Mono8 recordings are
repeated to three channels and Bayer recordings demosaiced.
"""

from __future__ import annotations

from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from rig.errors import ConfigError, FileFormatError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff")


class FrameSource(Protocol):
    """Frames of several cameras addressed by trigger index."""

    path: Path
    cameras: list[str]

    def frames(self) -> np.ndarray:
        """(F,) sorted trigger indices any camera has."""

    def has(self, camera: str, frame: int) -> bool: ...

    def read_rgb(self, camera: str, frame: int) -> np.ndarray:
        """(H, W, 3) uint8 RGB."""

    @property
    def calibration_path(self) -> Path | None: ...

    @property
    def frame_rate_hz(self) -> float | None: ...


def _to_rgb(image: np.ndarray) -> np.ndarray:
    if image.ndim == 2:
        image = np.repeat(image[:, :, None], 3, axis=2)
    if image.dtype == np.uint16:
        image = (image >> 8).astype(np.uint8)
    return np.ascontiguousarray(image)


def _image_files(d: Path) -> dict[int, Path]:
    out = {}
    for p in d.iterdir():
        if p.suffix.lower() in IMAGE_SUFFIXES and p.stem.isdigit():
            out[int(p.stem)] = p
    return out


class ImageFolderSource:
    """``CAPTURE/<camera>/<frame>.png``: every sub-folder holding images directly is a camera
    (``background/``, ``raw/``, ``ground_truth/`` hold folders and are skipped)."""

    def __init__(self, path: str | Path, cameras: list[str] | None = None) -> None:
        self.path = Path(path)
        if not self.path.is_dir():
            raise FileFormatError(self.path, "capture folder not found")
        found = {d.name: _image_files(d) for d in sorted(self.path.iterdir()) if d.is_dir()}
        found = {k: v for k, v in found.items() if v}
        if not found:
            raise FileFormatError(self.path, "no camera folders with images (expected "
                                             "CAPTURE/<camera>/<frame:06d>.png)")
        if cameras is None:
            from capture.keypoints.openpose_json import natural_key

            cameras = sorted(found, key=natural_key)
        missing = [c for c in cameras if c not in found]
        if missing:
            raise FileFormatError(self.path, f"no image folder for camera(s) "
                                             f"{', '.join(missing)}")
        self.cameras = list(cameras)
        self._files = {c: found[c] for c in self.cameras}

    def frames(self) -> np.ndarray:
        all_f = set().union(*[set(v) for v in self._files.values()])
        return np.array(sorted(all_f), dtype=np.int64)

    def has(self, camera: str, frame: int) -> bool:
        return int(frame) in self._files[camera]

    def read_rgb(self, camera: str, frame: int) -> np.ndarray:
        p = self._files[camera].get(int(frame))
        if p is None:
            raise FileFormatError(self.path / camera, f"no image for frame {frame}",
                                  camera=camera)
        img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
        if img is None:
            raise FileFormatError(p, "cannot decode the image", camera=camera)
        if img.ndim == 3:
            img = cv2.cvtColor(img, cv2.COLOR_BGRA2RGB if img.shape[2] == 4 else
                               cv2.COLOR_BGR2RGB)
        return _to_rgb(img)

    @property
    def calibration_path(self) -> Path | None:
        p = self.path / "calibration.yaml"
        return p if p.is_file() else None

    @property
    def frame_rate_hz(self) -> float | None:
        return None

    def close(self) -> None:
        pass


class SessionSource:
    """A recorder session, read through ``rig.formats.session.open_session``."""

    def __init__(self, path: str | Path, cameras: list[str] | None = None) -> None:
        from rig.formats.session import open_session

        self.path = Path(path)
        self._session = open_session(self.path)
        self.cameras = list(cameras) if cameras is not None else list(self._session.cameras)
        for c in self.cameras:
            if c not in self._session.cameras:
                raise FileFormatError(self.path, f"the session has no camera {c!r} (cameras: "
                                                 f"{', '.join(self._session.cameras)})")

    def frames(self) -> np.ndarray:
        return np.asarray(self._session.frames(), dtype=np.int64)

    def has(self, camera: str, frame: int) -> bool:
        return self._session.has(camera, int(frame))

    def read_rgb(self, camera: str, frame: int) -> np.ndarray:
        return _to_rgb(self._session.read(camera, int(frame), demosaic=True))

    @property
    def calibration_path(self) -> Path | None:
        return self._session.calibration_path

    @property
    def frame_rate_hz(self) -> float | None:
        for m in self._session.parts.values():
            rate = m.get("trigger", {}).get("rate_hz") if isinstance(m.get("trigger"), dict) \
                else m.get("rate_hz")
            if isinstance(rate, (int, float)) and rate > 0:
                return float(rate)
        return None

    def close(self) -> None:
        self._session.close()


def is_session(path: str | Path) -> bool:
    """True for a recorder session folder (it has ``parts/<host>/manifest.json``)."""
    return any((Path(path) / "parts").glob("*/manifest.json"))


def open_frames(path: str | Path, cameras: list[str] | None = None
                ) -> ImageFolderSource | SessionSource:
    """A recorder session or an image folder, whichever ``path`` is."""
    if is_session(path):
        return SessionSource(path, cameras)
    return ImageFolderSource(path, cameras)


def check_image_sizes(source: ImageFolderSource | SessionSource, rig, calibration: str | Path
                      ) -> None:
    """Raise ConfigError when a camera's frames differ in size from its calibration (the
    multi-view filters and the crops would silently use the wrong cameras). Reads the first
    frame of each camera the calibration also has."""
    frames = source.frames()
    if len(frames) == 0:
        return
    for name in source.cameras:
        if name not in rig.names:
            continue
        h, w = source.read_rgb(name, int(frames[0])).shape[:2]
        want = tuple(int(v) for v in rig[name].image_size)
        if (w, h) != want:
            raise ConfigError(f"camera {name!r}: frames are {w}x{h} px, the calibration "
                              f"{calibration} says {want[0]}x{want[1]}; calibrate at the "
                              f"recording's resolution (or scale the calibration: "
                              f"rig.camera.Camera.scaled)")
