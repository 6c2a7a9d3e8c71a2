"""Finding the images of a calibration capture: an image folder, a recorded session or videos.

A capture folder holds ``CAPTURE/<camera>/<frame>.png|jpg``: the camera folders are the
sub-folders that directly hold images (others, such as ``ground_truth/``, are ignored); the same
frame name in two camera folders means the same instant. Camera order is the order of a
calibration or studio file when one is given, else natural order of the folder names
(``cam2`` before ``cam10``).

A recorded session (docs/session-format.md, a folder with ``parts/<host>/manifest.json``) is
read in place: every frame with pixels and a trigger index, named by its trigger index
(``000012``), so that frames of the same trigger pulse are the same instant; unmatched frames
(trigger index -1) and host-overflow records (no pixels) are left out by the reader. Camera
order is the session's rig order, or that of the file given. Frames reach the detector as
8-bit (or 16-bit) grey: Mono as recorded, RGB through ``COLOR_RGB2GRAY``, Bayer mosaics white
balanced site by site and used at full resolution without interpolation (a black-and-white
board is then the same grey on every site; :func:`to_gray` says why and gives the measurement),
or on request through OpenCV's bilinear demosaicing to grey.

Videos (``CAPTURE/<camera>.mp4``, any container PyAV reads, and an optional caliscope
``timestamps.csv`` saying which frames belong together) are opened through
:class:`rig.formats.frames.VideoSource`, the suite's one video reader; their frames are not
listed one by one but decoded in order, once, by :func:`calibrate.video.detect_video`. Frame
names are the frame indices (or sync indices) as ``000026``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rig.errors import FileFormatError, StudioError
from rig.formats.frames import natural_key
from rig.formats.session.codecs import bayer_conversion, demosaic, is_yuv422, yuv422_luma

IMAGE_SUFFIXES = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp", ".pgm")
NOT_CAMERAS = frozenset({"ground_truth"})
"""Sub-folders never listed as cameras: the simulator's truth is for scoring only (``--truth``)."""


@dataclass(frozen=True)
class SessionFrame:
    """One frame of a recorded session, as a detection worker reads it."""

    session: Path
    camera: str
    trigger_index: int

    def __str__(self) -> str:
        return f"{self.session}: camera {self.camera!r}, frame {self.trigger_index}"


@dataclass
class Capture:
    """The images of a synchronized capture."""

    root: Path
    cameras: list[str]
    """Camera names in rig order."""
    frames: list[str]
    """Frame names (file stems, or trigger indices as ``000012``) in natural order, the union
    over cameras."""
    images: dict[tuple[str, str], Path | SessionFrame]
    """(camera, frame) -> image path or session frame, for the images that exist."""
    kind: str = "images"
    """``images`` (a folder of image files), ``session`` (a recorded session) or ``video``
    (video files)."""
    image_sizes: dict[str, tuple[int, int]] = field(default_factory=dict)
    """camera -> (width, height) where the capture says so without reading an image (a
    session's stream descriptions, a video's stream)."""
    source: Any = None
    """``video``: the open :class:`rig.formats.frames.VideoSource` (``images`` is empty: the
    frames are decoded in order, not addressed one by one). Close it when done."""

    def path(self, camera: str, frame: str) -> Path | SessionFrame | None:
        return self.images.get((camera, frame))


def is_session(path: str | Path) -> bool:
    """True when ``path`` is a recorded session folder (``parts/<host>/manifest.json``)."""
    path = Path(path)
    return path.is_dir() and any((path / "parts").glob("*/manifest.json"))


def open_capture(root: str | Path, camera_order: list[str] | None = None) -> Capture:
    """A session (:func:`find_session_capture`), videos (:func:`find_video_capture`) or an
    image folder (:func:`find_capture`)."""
    from rig.formats.frames import is_video

    if is_session(root):
        return find_session_capture(root, camera_order)
    if is_video(root):
        return find_video_capture(root, camera_order)
    return find_capture(root, camera_order)


def find_video_capture(root: str | Path, camera_order: list[str] | None = None) -> Capture:
    """Open a video file or a folder of ``<camera>.mp4`` videos (with its ``timestamps.csv``,
    if any). Raises FileFormatError naming the file for an unreadable video, a missing camera
    or a bad timestamps file."""
    from rig.formats.frames import VideoSource

    src = VideoSource(root, camera_order)
    frames = [f"{int(i):06d}" for i in src.frames()]
    return Capture(root=Path(root), cameras=list(src.cameras), frames=frames, images={},
                   kind="video", image_sizes={c: src.image_size(c) for c in src.cameras},
                   source=src)


def find_session_capture(root: str | Path, camera_order: list[str] | None = None) -> Capture:
    """Index a recorded session's frames (see the module docstring)."""
    from rig.formats.session import open_session

    root = Path(root)
    with open_session(root) as session:
        names = list(session.cameras)
        if camera_order is not None:
            missing = [c for c in camera_order if c not in names]
            if missing:
                raise StudioError(f"{root}: the session has no camera(s) {', '.join(missing)} "
                                  f"named in the rig file (it has {', '.join(names)})")
            names = list(camera_order)
        images: dict[tuple[str, str], Path | SessionFrame] = {}
        for c in names:
            for ti in session.trigger_indices(c).tolist():
                images[(c, f"{ti:06d}")] = SessionFrame(root, c, int(ti))
        sizes: dict[str, tuple[int, int]] = {}
        for c in names:
            width, height = session.camera_info(c).image_size
            sizes[c] = (width, height)
    if not images:
        raise StudioError(f"{root}: the session holds no frames with a trigger index")
    frames = sorted({f for _c, f in images}, key=natural_key)
    return Capture(root=root, cameras=names, frames=frames, images=images, kind="session",
                   image_sizes=sizes)


BAYER_MODES = ("white-balance", "demosaic")

_SESSIONS: dict = {}
"""Open sessions of this process (a detection worker opens each session once)."""


def bayer_plane_gains(raw: np.ndarray, quantile: float = 0.99) -> np.ndarray:
    """(2, 2) gains of the mosaic's sites (row parity, column parity) that bring each Bayer
    plane's ``quantile`` level to the green planes' mean: the brightest parts of a frame (the
    board's white squares, lights) are taken to be neutral. Clipped to [0.25, 4]."""
    h, w = raw.shape
    r4 = raw[: h - h % 2, : w - w % 2].reshape(h // 2, 2, w // 2, 2)
    ref = np.empty((2, 2))
    levels = 256 if raw.dtype == np.uint8 else 65536
    for dy in (0, 1):
        for dx in (0, 1):
            sub = r4[::2, dy, ::2, dx]  # every other site of the plane is enough
            counts = np.cumsum(np.bincount(sub.ravel(), minlength=levels))
            ref[dy, dx] = np.searchsorted(counts, quantile * sub.size)
    green = 0.5 * (ref[0, 1] + ref[1, 0])
    return np.clip(green / np.maximum(ref, 1.0), 0.25, 4.0)


def white_balanced_mosaic(raw: np.ndarray) -> np.ndarray:
    """The (H, W) mosaic with every site scaled by :func:`bayer_plane_gains`: a grey image
    where the scene is neutral (a black-and-white board), at full resolution and without the
    blur of interpolation. A gain error leaves a pattern of period 2 px, which the point
    symmetry refinement does not see: ``c + d`` and ``c - d`` fall on the same Bayer phase."""
    import cv2

    g = bayer_plane_gains(raw)
    h, w = raw.shape
    if raw.dtype != np.uint8 or w % 2:
        r = raw.astype(np.float32)
        for dy in (0, 1):
            for dx in (0, 1):
                r[dy::2, dx::2] *= np.float32(g[dy, dx])
        return np.clip(np.rint(r), 0, np.iinfo(raw.dtype).max).astype(raw.dtype)
    out = np.empty_like(raw)
    levels = np.arange(256, dtype=np.float64)[:, None]
    for dy in (0, 1):
        # the rows of one parity as a 2-channel image (even, odd columns): one LUT per channel
        lut = np.clip(np.rint(levels * g[dy][None, :]), 0, 255).astype(np.uint8).reshape(256, 1, 2)
        rows = raw[dy::2]
        out[dy::2] = cv2.LUT(rows.reshape(rows.shape[0], w // 2, 2), lut).reshape(rows.shape[0], w)
    return out


def to_gray(image: np.ndarray, pixel_format: str, bayer: str = "white-balance") -> np.ndarray:
    """(H, W) grey image of a frame as recorded in ``pixel_format`` (uint8 or uint16).

    Bayer mosaics: ``white-balance`` (:func:`white_balanced_mosaic`) or ``demosaic`` (OpenCV's
    bilinear demosaicing to grey). On 60 board views of the benchmark capture mosaicked with
    raw red and blue gains of 0.55 and 0.75, white balance found the same 58 views and corners
    as the grey originals; demosaicing found 48 (interpolation blurs the bits of markers under
    about 20 px), with the same corner errors on the views it found. Packed 4:2:2
    (``YUV422_8``): its luma, at every pixel."""
    import cv2

    if pixel_format.startswith("Bayer"):
        if image.ndim != 2 or bayer_conversion(pixel_format) is None:
            raise FileFormatError(None, f"cannot read a {pixel_format} frame of shape "
                                        f"{image.shape} as a Bayer mosaic")
        if bayer == "white-balance":
            return white_balanced_mosaic(image)
        if bayer == "demosaic":
            return demosaic(image, pixel_format, to="GRAY")
        raise StudioError(f"bayer must be one of {', '.join(BAYER_MODES)}, got {bayer!r}")
    if is_yuv422(pixel_format):  # packed 4:2:2: the luma itself, full range
        return np.clip(np.rint(yuv422_luma(image)), 0, 255).astype(np.uint8)
    if image.ndim == 3:
        return cv2.cvtColor(image, cv2.COLOR_RGB2GRAY)  # session frames are RGB, not BGR
    return image


def read_session_frame(frame: SessionFrame, bayer: str = "white-balance") -> np.ndarray:
    """The grey image of a session frame (:func:`to_gray`). Raises FileFormatError for a
    frame that cannot be read (torn or corrupt record, checksum mismatch) or that the recorder
    marked as not ok (incomplete, timeout, ...)."""
    from rig.formats.session import open_session

    session = _SESSIONS.get(frame.session)
    if session is None:
        session = _SESSIONS[frame.session] = open_session(frame.session)
    record = session.record(frame.camera, frame.trigger_index)
    if record.status != "ok":
        raise FileFormatError(frame.session, f"frame {frame.trigger_index} was recorded as "
                                             f"{record.status!r}", camera=frame.camera)
    fmt = session.camera_info(frame.camera).pixel_format
    return to_gray(session.read(frame.camera, frame.trigger_index), fmt, bayer)


def find_capture(root: str | Path, camera_order: list[str] | None = None) -> Capture:
    """Index a capture folder. Raises StudioError when it holds no camera folders."""
    root = Path(root)
    if not root.is_dir():
        raise StudioError(f"{root}: not a folder; expected CAPTURE/<camera>/<frame>.png or a "
                          "recorded session")
    cams: dict[str, dict[str, Path]] = {}
    for sub in sorted(root.iterdir(), key=lambda p: natural_key(p.name)):
        if not sub.is_dir() or sub.name.startswith(".") or sub.name in NOT_CAMERAS:
            continue
        imgs = {p.stem: p for p in sub.iterdir()
                if p.is_file() and p.suffix.lower() in IMAGE_SUFFIXES and not p.name.startswith(".")}
        if imgs:
            cams[sub.name] = imgs
    if not cams:
        raise StudioError(f"{root}: no camera folders with images found; expected "
                          f"{root}/<camera>/<frame>.png (or .jpg)")
    names = list(cams)
    if camera_order is not None:
        missing = [c for c in camera_order if c not in cams]
        if missing:
            raise StudioError(f"{root}: no image folder for camera(s) {', '.join(missing)} "
                              f"named in the rig file")
        names = list(camera_order)
    frames = sorted({f for c in names for f in cams[c]}, key=natural_key)
    images: dict[tuple[str, str], Path | SessionFrame] = {
        (c, f): p for c in names for f, p in cams[c].items()}
    return Capture(root=root, cameras=names, frames=frames, images=images)
