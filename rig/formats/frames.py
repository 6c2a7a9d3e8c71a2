"""Where frames come from, the one home of every command's frame input:

- image folders ``CAPTURE/<camera>/<frame:06d>.png|jpg`` (the simulated sessions' layout), or a
  single folder of numbered images (one camera, named after the folder);
- recorder sessions (docs/session-format.md, read through :func:`rig.formats.session
  .open_session`, imported only when a session is opened);
- video files (any container PyAV reads: ``.mp4``, ``.mov``, ``.mkv``, ``.avi``, ...): one file
  is one camera named after the file's stem, and ``CAPTURE/<camera>.mp4`` files side by side are
  the cameras of a capture; frame ``i`` is the i-th decoded frame.

All give camera names, frame indices and RGB images (H, W, 3) uint8; Mono8 recordings are
repeated to three channels and Bayer recordings demosaiced.
"""

from __future__ import annotations

import re
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from rig.errors import ConfigError, FileFormatError

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff")
VIDEO_SUFFIXES = (".mp4", ".mov", ".mkv", ".avi", ".webm", ".m4v", ".mpg", ".mpeg")
_DIGITS = re.compile(r"(\d+)")


def natural_key(name: str) -> list:
    """Sort key that orders embedded numbers numerically: cam2 before cam10 (case-blind)."""
    return [int(t) if t.isdigit() else t.lower() for t in _DIGITS.split(name)]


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
        # the simulator's truth is never listed: it is for scoring only (--truth)
        found = {d.name: _image_files(d) for d in sorted(self.path.iterdir())
                 if d.is_dir() and d.name != "ground_truth"}
        found = {k: v for k, v in found.items() if v}
        if not found and _image_files(self.path):  # a single camera's folder of images
            found = {self.path.name: _image_files(self.path)}
            self._root_is_camera = True
        if not found:
            raise FileFormatError(self.path, "no camera folders with images (expected "
                                             "CAPTURE/<camera>/<frame:06d>.png)")
        if cameras is None:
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


class VideoSource:
    """Video files as cameras: one file (camera = its stem) or a folder of them. Frames are
    decoded with PyAV in order; reading frame i after frame i - 1 costs one decode, other
    jumps seek to the nearest key frame before i and decode forward."""

    def __init__(self, path: str | Path, cameras: list[str] | None = None) -> None:
        self.path = Path(path)
        if self.path.is_file():
            files = {self.path.stem: self.path}
        else:
            files = {p.stem: p for p in sorted(self.path.iterdir())
                     if p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES}
        if not files:
            raise FileFormatError(self.path, f"no video files ({', '.join(VIDEO_SUFFIXES)})")
        names = list(cameras) if cameras is not None else sorted(files, key=natural_key)
        missing = [c for c in names if c not in files]
        if missing:
            raise FileFormatError(self.path, f"no video for camera(s) {', '.join(missing)} "
                                             f"(videos: {', '.join(sorted(files))})")
        self.cameras = names
        self._files = {c: files[c] for c in names}
        self._open: dict[str, tuple] = {}
        self._counts: dict[str, int] = {}
        self._rates: dict[str, float | None] = {}
        for c in names:
            self._probe(c)

    def _container(self, camera: str):
        try:
            import av
        except ModuleNotFoundError:
            raise FileFormatError(self._files[camera], "reading videos needs PyAV (pip "
                                                       "install av)") from None
        try:
            return av.open(str(self._files[camera]))
        except Exception as err:  # noqa: BLE001 - any FFmpeg failure: not a readable video
            raise FileFormatError(self._files[camera], f"cannot open the video ({err})",
                                  camera=camera) from None

    def _probe(self, camera: str) -> None:
        with self._container(camera) as c:
            if not c.streams.video:
                raise FileFormatError(self._files[camera], "the file has no video stream",
                                      camera=camera)
            st = c.streams.video[0]
            n = int(st.frames or 0)
            rate = float(st.average_rate) if st.average_rate else None
            if n <= 0:  # the container does not say: count by decoding
                n = sum(1 for _ in c.decode(video=0))
        self._counts[camera] = n
        self._rates[camera] = rate

    def frames(self) -> np.ndarray:
        return np.arange(max(self._counts.values()), dtype=np.int64)

    def has(self, camera: str, frame: int) -> bool:
        return 0 <= int(frame) < self._counts[camera]

    def read_rgb(self, camera: str, frame: int) -> np.ndarray:
        frame = int(frame)
        if not self.has(camera, frame):
            raise FileFormatError(self._files[camera], f"no frame {frame} (the video has "
                                                       f"{self._counts[camera]})", camera=camera)
        state = self._open.get(camera)
        if state is None or state[2] > frame:
            if state is not None:
                state[0].close()
            c = self._container(camera)
            state = (c, c.decode(video=0), 0)
        container, decoder, at = state
        try:
            while True:
                img = next(decoder)
                if at == frame:
                    break
                at += 1
        except StopIteration:
            raise FileFormatError(self._files[camera], f"the video ends before frame {frame}",
                                  camera=camera) from None
        except Exception as err:  # noqa: BLE001 - a corrupt packet
            raise FileFormatError(self._files[camera], f"cannot decode frame {frame} ({err})",
                                  camera=camera) from None
        self._open[camera] = (container, decoder, at + 1)
        return np.ascontiguousarray(img.to_ndarray(format="rgb24"))

    @property
    def calibration_path(self) -> Path | None:
        base = self.path if self.path.is_dir() else self.path.parent
        p = base / "calibration.yaml"
        return p if p.is_file() else None

    @property
    def frame_rate_hz(self) -> float | None:
        rates = [r for r in self._rates.values() if r]
        return rates[0] if rates else None

    def close(self) -> None:
        for c, _, _ in self._open.values():
            c.close()
        self._open.clear()


def is_session(path: str | Path) -> bool:
    """True for a recorder session folder (it has ``parts/<host>/manifest.json``)."""
    return any((Path(path) / "parts").glob("*/manifest.json"))


def is_video(path: str | Path) -> bool:
    """A video file, or a folder holding video files and no camera image folders."""
    p = Path(path)
    if p.is_file():
        return p.suffix.lower() in VIDEO_SUFFIXES
    if not p.is_dir():
        return False
    return any(q.suffix.lower() in VIDEO_SUFFIXES for q in p.iterdir() if q.is_file()) and \
        not any(q.is_dir() and _image_files(q) for q in p.iterdir() if q.name != "ground_truth")


FrameSourceType = ImageFolderSource | SessionSource | VideoSource


def open_frames(path: str | Path, cameras: list[str] | None = None) -> FrameSourceType:
    """A recorder session, a video file (or folder of videos) or an image folder, whichever
    ``path`` is."""
    if is_session(path):
        return SessionSource(path, cameras)
    if is_video(path):
        return VideoSource(path, cameras)
    return ImageFolderSource(path, cameras)


def check_image_sizes(source: FrameSourceType, rig, calibration: str | Path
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
