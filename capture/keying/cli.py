"""``studio key SESSION|CAPTURE -o OUT``: green-screen masks (and mattes, DT crops) of a take.

Input: an image folder (``CAPTURE/<camera>/<frame>.png``, as ``studio session export`` and
``studio sim session --format images`` write; ``--raw`` keys ``CAPTURE/raw/<camera>/`` Bayer
frames instead), a recorder session folder (read through :mod:`capture.session`, raw Bayer
frames demosaiced here) or videos (``CAPTURE/<camera>.mp4`` side by side, one video a camera
folder, or one file; read by :class:`rig.formats.frames.VideoSource`, frame ``i`` written as
``<i:06d>.png``). Background plates: ``SOURCE/background/<camera>/`` (images, or for videos
also ``SOURCE/background/<camera>.mp4``) when present, ``--background DIR|SESSION|VIDEOS``
otherwise, else each camera's background is estimated from the take itself.

Output (docs/keying.md)::

    OUT/<camera>/<frame>.png            mask, 0 / 255
    OUT/alpha/<camera>/<frame>.png      soft matte, 0..255 (--soft)
    OUT/dt/<camera>/<frame>.npz         350 x 350 distance-transform crop + crop parameters (--dt)
    OUT/foreground/<camera>/<frame>.png despilled RGBA foreground (--foreground)
    OUT/preview/<camera>.png            the middle frame, mask outlined (--preview)
    OUT/background/<camera>.npz         the camera's background model
    OUT/key.json                        summary: counts, skipped corrupt images, settings

Motion blur (``--shutter``, docs/keying.md "Motion blur"): with the exposure known as a
fraction of the frame interval (a session's ``exposure_us`` times its trigger rate, or given),
every frame is keyed on its own, then again with the width of its motion smear measured
against the frames one trigger before and after (:mod:`capture.keying.motion`).

Every file is written atomically; a rerun skips frames whose outputs exist (resume). Corrupt
or unreadable images are listed and skipped: the command then exits with code 1 (0 when every
frame was keyed; 2 for usage errors).
"""

from __future__ import annotations

import json
import os
import re
from concurrent.futures import FIRST_COMPLETED, ProcessPoolExecutor, wait
from dataclasses import asdict, dataclass, field, replace
from pathlib import Path
from typing import Annotated, Any

import numpy as np
import typer

from rig.cli.options import camera_names
from rig.errors import ConfigError, FileFormatError, StudioError
from rig.fileio import atomic_path, atomic_write_image, atomic_write_text, remove_temporaries

EXIT_CORRUPT = 1
VIDEO_CHUNK_FRAMES = 96
"""Frames of a seekable video keyed by one job: each job decodes from the key frame before its
first frame (a group of pictures is up to 250 frames with x264's defaults, 10 ms a 1024 px
frame against 0.4 s to key it)."""
IMAGE_EXTS = (".png", ".jpg", ".jpeg", ".tif", ".tiff", ".bmp")
JPEG_EXTS = (".jpg", ".jpeg")
_BAYER = {"BayerRG": "RGGB", "BayerGR": "GRBG", "BayerGB": "GBRG", "BayerBG": "BGGR"}


def _natural(name: str) -> list:
    """Sort key that puts cam2 before cam10."""
    return [int(t) if t.isdigit() else t for t in re.split(r"(\d+)", name)]


def _images_in(folder: Path) -> list[Path]:
    if not folder.is_dir():
        return []
    return sorted((p for p in folder.iterdir() if p.suffix.lower() in IMAGE_EXTS
                   and not p.name.startswith(".")), key=lambda p: _natural(p.stem))


def read_image(path: Path) -> np.ndarray:
    """An image file as RGB (H, W, 3) or a single-channel (H, W) array; FileFormatError when
    it cannot be decoded. A JPEG with subsampled chroma is decoded by FFmpeg
    (:func:`rig.formats.images.read_jpeg_planes`) and its chroma rebuilt from the luma as for
    video (:func:`capture.keying.codec.restore_chroma`): (H, W, 3) uint16 RGB; others (4:4:4,
    grey, CMYK, or a JPEG FFmpeg cannot decode) are read by OpenCV as they are
    (:func:`rig.formats.images.read_image`)."""
    from rig.formats.images import jpeg_problem
    from rig.formats.images import read_image as rig_read_image

    path = Path(path)
    if path.suffix.lower() in JPEG_EXTS:
        problem = jpeg_problem(path)
        if problem:
            raise FileFormatError(path, problem)
        from capture.keying.codec import restore_chroma
        from rig.formats.images import read_jpeg_planes

        try:
            rgb, luma, factors = read_jpeg_planes(path)
        except FileFormatError:  # a JPEG FFmpeg cannot decode: libjpeg's, as it is
            luma, factors = None, (1, 1)
        if luma is not None and factors != (1, 1):
            return restore_chroma(rgb, luma, factors)
    return rig_read_image(path)


# ---------------------------------------------------------------------------------- sources
@dataclass(frozen=True)
class SourceSpec:
    """A picklable description of the input, opened in every worker process."""

    kind: str
    """'images', 'session' or 'video'."""
    path: str
    raw: bool = False
    """Image folders: key ``path/raw/<camera>/`` Bayer frames."""
    pattern: str = "RGGB"
    """Bayer pattern of raw image folders."""
    chroma_siting: str = "auto"
    """Videos and packed 4:2:2 session cameras: where the chroma samples sit, ``auto`` (told
    from each camera's first frame), ``centre`` or ``left`` (``--chroma-siting``)."""


def is_session(path: Path) -> bool:
    """A recorder session folder (``cameras/`` and ``parts/``)?"""
    return (path / "cameras").is_dir() and (path / "parts").is_dir()


def _open_session(path: Path):
    """capture.session's reader, imported only when a session is keyed."""
    try:
        from capture.session import open_session
    except ImportError:  # pragma: no cover - the format lives in rig.formats.session
        from rig.formats.session import open_session
    return open_session(path)


class ImageFolderSource:
    """Frames of ``ROOT/<camera>/<frame>.<ext>`` (or ``ROOT/raw/<camera>/`` with ``raw``)."""

    SKIP = {"background", "raw", "ground_truth", "alpha", "dt", "foreground", "masks"}

    def __init__(self, spec: SourceSpec) -> None:
        self.spec = spec
        self.root = Path(spec.path)
        base = self.root / "raw" if spec.raw else self.root
        if not base.is_dir():
            raise ConfigError(f"{base} is not a folder" + (" (--raw needs ROOT/raw/<camera>/)"
                                                           if spec.raw else ""))
        self.base = base
        self.cameras = sorted((d.name for d in base.iterdir() if d.is_dir()
                               and d.name not in self.SKIP and not d.name.startswith(".")
                               and _images_in(d)), key=_natural)

    def frames(self, camera: str) -> list[str]:
        return [p.name for p in _images_in(self.base / camera)]

    def read(self, camera: str, frame: str) -> np.ndarray:
        return read_image(self.base / camera / frame)

    def raw_pattern(self, camera: str) -> str | None:
        return self.spec.pattern if self.spec.raw else None

    def plates(self, camera: str) -> list[np.ndarray]:
        return [read_image(p) for p in _images_in(self.root / "background" / camera)]

    def shutter(self, camera: str) -> float | None:
        """An image folder does not say how long its frames were exposed."""
        return None

    def lossy(self, camera: str) -> bool:
        """Whether the camera's frames are JPEG files (coding error: ``--codec-noise``)."""
        return any(p.suffix.lower() in JPEG_EXTS for p in _images_in(self.base / camera)[:1])


class SessionSource:
    """Frames of a recorder session (trigger indices as ``<index:06d>`` frame names). Bayer
    cameras are keyed as mosaics (:meth:`raw_pattern`); packed 4:2:2 cameras (``YUV422_8``, a
    webcam's YUYV) with their chroma rebuilt from the full-resolution luma, as for video."""

    def __init__(self, spec: SourceSpec) -> None:
        self.spec = spec
        self.root = Path(spec.path)
        self.session = _open_session(self.root)
        self.cameras = list(self.session.cameras)
        self._siting: dict[str, str] = {}

    def frames(self, camera: str) -> list[str]:
        return [f"{int(t):06d}" for t in self.session.trigger_indices(camera)]

    def is_yuv422(self, camera: str) -> bool:
        """Whether the camera records packed 4:2:2 (``YUV422_8``)."""
        from rig.formats.session.codecs import is_yuv422

        return is_yuv422(self.session.camera_info(camera).pixel_format)

    def _rgb_luma(self, camera: str, frame: str) -> tuple[np.ndarray, np.ndarray]:
        from rig.formats.session.codecs import yuv422_luma, yuv422_to_rgb

        packed = self.session.read(camera, int(frame))
        return yuv422_to_rgb(packed), yuv422_luma(packed)

    def read(self, camera: str, frame: str) -> np.ndarray:
        if self.is_yuv422(camera):
            rgb, luma = self._rgb_luma(camera, frame)
            return _rebuilt(rgb, luma, (2, 1), self.chroma_siting(camera) or "centre")
        return self.session.read(camera, int(frame))

    def lossy(self, camera: str) -> bool:
        """Whether the camera delivered its frames compressed (``CameraInfo.delivered_codec``,
        a webcam's MJPG decoded by the driver): their coding error (``--codec-noise``)."""
        from capture.keying.codec import is_lossy

        codec = self.session.camera_info(camera).delivered_codec
        return codec is not None and is_lossy(codec)

    def chroma_siting(self, camera: str) -> str | None:
        """Where a packed 4:2:2 camera's chroma samples sit (``--chroma-siting``, or told from
        its first frame: :func:`capture.keying.codec.chroma_siting`; V4L2 defines YUYV's
        between the pair's two pixels); None for cameras without subsampled chroma."""
        if not self.is_yuv422(camera):
            return None
        if self.spec.chroma_siting != "auto":
            return self.spec.chroma_siting
        if camera not in self._siting:
            from capture.keying.codec import chroma_siting

            tis = self.session.trigger_indices(camera)
            siting = "centre"
            if len(tis):
                rgb, luma = self._rgb_luma(camera, f"{int(tis[0]):06d}")
                siting = chroma_siting(rgb, luma, (2, 1))
            self._siting[camera] = siting
        return self._siting[camera]

    def raw_pattern(self, camera: str) -> str | None:
        fmt = self.session.camera_info(camera).pixel_format
        if fmt.startswith("Bayer"):
            return _BAYER[fmt[:7]]
        if fmt.startswith("Mono"):
            raise ConfigError(f"{self.root}: camera {camera!r} records {fmt}: a grey image "
                              f"cannot be chroma keyed")
        return None

    def plates(self, camera: str) -> list[np.ndarray]:
        return [read_image(p) for p in _images_in(self.root / "background" / camera)]

    def shutter(self, camera: str) -> float | None:
        """The camera's exposure over the trigger interval (its recorded ``exposure_us`` times
        the session's trigger rate); None when either is not recorded."""
        exposure = self.session.camera_info(camera).settings.get("exposure_us")
        rate = next((p.get("trigger", {}).get("rate_hz")
                     for p in self.session.manifest["parts"].values()
                     if (p.get("trigger") or {}).get("rate_hz")), None)
        if not isinstance(exposure, int | float) or not rate or exposure <= 0:
            return None
        return min(float(exposure) * 1e-6 * float(rate), 1.0)


def _rebuilt(rgb: np.ndarray, luma: np.ndarray | None, factors: tuple[int, int],
             siting: str) -> np.ndarray:
    """(H, W, 3) RGB converted from luma and chroma: uint8 as converted, or uint16 with
    subsampled chroma rebuilt from the luma (:func:`capture.keying.codec.restore_chroma`,
    chroma samples sited at ``siting``)."""
    from capture.keying.codec import restore_chroma

    if luma is None or factors == (1, 1):
        return rgb
    return restore_chroma(rgb, luma, factors, siting=siting)


def _decoded_rgb(video, camera: str, index: int, siting: str = "centre") -> np.ndarray:
    """(H, W, 3) RGB of frame ``index`` of a :class:`rig.formats.frames.VideoSource` camera
    (:func:`_rebuilt`)."""
    rgb, luma, factors = video.read_rgb_luma(camera, index)
    return _rebuilt(rgb, luma, factors, siting)


class VideoFolderSource:
    """Frames of video files (:class:`rig.formats.frames.VideoSource`: ``ROOT/<camera>.mp4``,
    ``ROOT/<camera>/<name>.mp4`` or one file; frame names ``<index:06d>``, the decoded position
    or the sync index of a ``timestamps.csv``). Plates: ``ROOT/background/<camera>/`` images or
    ``ROOT/background/<camera>.mp4``'s first frames."""

    PLATE_FRAMES = 10
    """Frames of a plate video averaged into the background model."""

    def __init__(self, spec: SourceSpec) -> None:
        from rig.formats.frames import VideoSource

        self.spec = spec
        self.root = Path(spec.path)
        self.video = VideoSource(self.root)
        self.cameras = list(self.video.cameras)
        self._siting: dict[str, str] = {}

    def frames(self, camera: str) -> list[str]:
        return [f"{int(i):06d}" for i in self.video.frames() if self.video.has(camera, int(i))]

    def read(self, camera: str, frame: str) -> np.ndarray:
        return _decoded_rgb(self.video, camera, int(Path(frame).stem),
                            self.chroma_siting(camera))

    def chroma_siting(self, camera: str) -> str:
        """Where the camera's chroma samples sit (:func:`capture.keying.codec.chroma_siting`),
        told from its first frame, a key frame (the encoder's blur of the chroma in the
        frames predicted from it hides the siting), and used for its plates too."""
        if self.spec.chroma_siting != "auto":
            return self.spec.chroma_siting
        if camera not in self._siting:
            from capture.keying.codec import chroma_siting

            first = next((int(i) for i in self.video.frames() if self.video.has(camera, int(i))),
                         None)
            siting = "centre"
            if first is not None:
                rgb, luma, factors = self.video.read_rgb_luma(camera, first)
                if luma is not None and factors != (1, 1):
                    siting = chroma_siting(rgb, luma, factors)
            self._siting[camera] = siting
        return self._siting[camera]

    def raw_pattern(self, camera: str) -> str | None:
        return None

    def seekable(self, camera: str) -> bool:
        """Whether a frame is reached from the key frame before it
        (:meth:`rig.formats.frames.VideoSource.seekable`), not from the video's start."""
        return self.video.seekable(camera)

    def lossy(self, camera: str) -> bool:
        """Whether the camera's video codec leaves coding error (:func:`capture.keying.codec
        .is_lossy`)."""
        from capture.keying.codec import is_lossy

        return is_lossy(self.video.codec(camera))

    def plates(self, camera: str) -> list[np.ndarray]:
        folder = self.root / "background"
        if not self.root.is_dir() or not folder.is_dir():
            return []
        images = _images_in(folder / camera)
        if images:
            return [read_image(p) for p in images]
        from rig.formats.frames import VIDEO_SUFFIXES, VideoSource

        if not any((folder / f"{camera}{ext}").is_file() for ext in VIDEO_SUFFIXES):
            return []
        plate = VideoSource(folder, [camera])
        try:
            siting = self.chroma_siting(camera)
            return [_decoded_rgb(plate, camera, int(i), siting)
                    for i in plate.frames()[:self.PLATE_FRAMES]]
        finally:
            plate.close()

    def shutter(self, camera: str) -> float | None:
        """A video file does not say how long its frames were exposed."""
        return None


def open_source(spec: SourceSpec) -> ImageFolderSource | SessionSource | VideoFolderSource:
    if spec.kind == "session":
        return SessionSource(spec)
    if spec.kind == "video":
        return VideoFolderSource(spec)
    return ImageFolderSource(spec)


def source_spec(path: Path, raw: bool = False, pattern: str = "RGGB",
                chroma_siting: str = "auto") -> SourceSpec:
    from rig.formats.frames import is_video

    if not path.exists():
        raise ConfigError(f"{path} does not exist")
    if is_session(path):
        if raw:
            raise ConfigError("--raw is for image folders; sessions hold raw frames already")
        return SourceSpec("session", str(path), chroma_siting=chroma_siting)
    if is_video(path):
        if raw:
            raise ConfigError(f"{path}: --raw is for image folders of Bayer frames, not videos")
        return SourceSpec("video", str(path), chroma_siting=chroma_siting)
    return SourceSpec("images", str(path), raw=raw, pattern=pattern)


# ------------------------------------------------------------------------------- the work
@dataclass(frozen=True)
class KeyJobOptions:
    """What a keying run writes (picklable, sent to the workers)."""

    out: str
    soft: bool = False
    dt: bool = False
    foreground: bool = False
    estimate: bool = False
    background: SourceSpec | None = None
    key: Any = None
    """capture.keying.matte.KeyConfig."""
    codec_noise: float | None = None
    """Coding error in 8-bit codes added to every camera's noise model; None: ``auto``
    (:data:`AUTO_CODEC_NOISE` for cameras of lossy video or JPEG frames, 0 otherwise)."""
    preview: tuple[tuple[str, str], ...] = ()
    """(camera, frame) pairs: the frame whose :func:`preview_image` is written as
    ``OUT/preview/<camera>.png`` (``--preview``)."""

    def preview_frame(self, camera: str) -> str | None:
        return next((f for c, f in self.preview if c == camera), None)

    def outputs(self, camera: str, frame: str) -> list[Path]:
        out, stem = Path(self.out), Path(frame).stem
        paths = [out / camera / f"{stem}.png"]
        if frame == self.preview_frame(camera):
            paths.append(out / "preview" / f"{camera}.png")
        if self.soft:
            paths.append(out / "alpha" / camera / f"{stem}.png")
        if self.dt:
            paths.append(out / "dt" / camera / f"{stem}.npz")
        if self.foreground:
            paths.append(out / "foreground" / camera / f"{stem}.png")
        return paths


def _write_png(path: Path, image: np.ndarray) -> None:
    atomic_write_image(path, image)


PREVIEW_OUTLINE_BGR = (255, 0, 255)
"""The mask's outline in a preview: magenta, which a green screen never is."""


def preview_image(image: np.ndarray, mask: np.ndarray, key_config, raw_pattern: str | None
                  ) -> np.ndarray:
    """(H, W, 3) uint8 BGR: the frame as read (RGB, 16-bit or a Bayer mosaic) with what the key
    calls background dimmed to a third and the mask's outline drawn (2 px from 1000 px up)."""
    import cv2

    from capture.keying.sensor import as_rgb

    rgb, _ = as_rgb(image, key_config, raw_pattern)
    if rgb.dtype == np.uint16:
        rgb = (rgb >> 8).astype(np.uint8)
    bgr = np.ascontiguousarray(rgb[..., ::-1])
    out = np.where(mask[..., None], bgr, (bgr // 3).astype(np.uint8))
    contours, _ = cv2.findContours(mask.astype(np.uint8), cv2.RETR_LIST,
                                   cv2.CHAIN_APPROX_NONE)
    cv2.drawContours(out, contours, -1, PREVIEW_OUTLINE_BGR, 2 if min(mask.shape) >= 1000 else 1)
    return out


def _plates_for(camera: str, src, opts: KeyJobOptions) -> list[np.ndarray]:
    if opts.estimate:
        return []
    if opts.background is not None:
        other = open_source(opts.background)
        plates = other.plates(camera)
        if plates:
            return plates
        if camera not in other.cameras:
            raise ConfigError(f"--background {opts.background.path}: no camera {camera!r}")
        return [other.read(camera, f) for f in other.frames(camera)[:10]]
    return src.plates(camera)


def unseen_message(background: dict[str, Any]) -> str:
    """The line that says how much of a camera's estimated background the take never showed."""
    return (f"camera {background['camera']}: {background['unseen_px']} pixels "
            f"({100 * (1 - background['coverage']):.2f} %) were never seen as background in "
            f"the {background['frames']} frames the background was estimated from; they are "
            f"interpolated from the screen around them (an empty-studio plate, --background, "
            f"keys them exactly)")


def background_job(spec: SourceSpec, camera: str, opts: KeyJobOptions) -> dict[str, Any]:
    """Build (or reuse) ``OUT/background/<camera>.npz``; returns its summary."""
    import cv2

    from capture.keying.background import (
        BackgroundConfig,
        background_from_plates,
        estimate_background,
        load_background,
        save_background,
    )

    cv2.setNumThreads(1)
    path = Path(opts.out) / "background" / f"{camera}.npz"
    corrupt: list[dict[str, str]] = []
    if path.is_file():
        model = load_background(path)
        src = open_source(spec)
        _check_plate_size(src, camera, model, opts, path)
        sampled = sampled_frames(src, camera, model)
        sigma = codec_sigma(src, camera, opts)
        if abs(model.coding_error - sigma) > 1e-9:
            raise ConfigError(f"camera {camera!r}: {path} (from an earlier run) includes a "
                              f"coding error of {model.coding_error:g} codes, this run "
                              f"{sigma:g} (--codec-noise): remove it to build it again, or "
                              f"key into another folder")
        siting = _siting_of(src, camera)
        if model.chroma_siting != siting:
            raise ConfigError(f"camera {camera!r}: {path} (from an earlier run) was built "
                              f"with the chroma sited {model.chroma_siting or 'as decoded'}, "
                              f"this run {siting or 'as decoded'} (--chroma-siting): remove it "
                              f"to build it again, or key into another folder")
    else:
        src = open_source(spec)
        plates = _plates_for(camera, src, opts)
        pattern = src.raw_pattern(camera)
        if plates:
            model = background_from_plates(camera, plates, opts.key, raw_pattern=pattern)
        else:
            images = []
            for f in spread(src.frames(camera), BackgroundConfig().max_frames):
                try:
                    images.append(src.read(camera, f))
                except StudioError as err:
                    corrupt.append({"camera": camera, "frame": f, "error": str(err)})
            # of the first readable frame's size (one of another size is listed when keyed)
            images = [x for x in images if x.shape[:2] == images[0].shape[:2]]
            model = estimate_background(camera, images, opts.key, raw_pattern=pattern)
        sigma = codec_sigma(src, camera, opts)
        if sigma > 0:
            from capture.keying.codec import code_noise

            gain, floor = code_noise(sigma, opts.key.tone, opts.key.gamma)
            model = replace(model, noise=(model.noise[0] + gain,
                                          float(np.hypot(model.noise[1], floor))),
                            coding_error=sigma)
        _check_plate_size(src, camera, model, opts, None)
        sampled = sampled_frames(src, camera, model)
        if plates:
            model = _registered(model, sampled, opts, pattern)
        model = replace(model, chroma_siting=_siting_of(src, camera))
        save_background(model, path)
        model = load_background(path)  # as the key jobs (and a resumed run) read it
    w, h = model.image_size
    return {"camera": camera, "source": model.source, "frames": model.n_frames,
            "coverage": round(model.coverage, 4),
            "unseen_px": int(round((1.0 - model.coverage) * w * h)), "cfa": model.cfa,
            "noise": [float(model.noise[0]), float(model.noise[1])],
            "coding_error": model.coding_error, "chroma_siting": model.chroma_siting,
            "shift_px": [round(v, 3) for v in model.shift_px],
            "screen": _screen_of(src, camera, model, opts, sampled), "corrupt": corrupt}


def _registered(model, sampled: list[np.ndarray], opts: KeyJobOptions, pattern: str | None):
    """The plates' ``model`` moved to the take's screen where the camera's
    :func:`sampled_frames` ``sampled`` show it shifted
    (:func:`capture.keying.background.register_plates`: the camera moved after the plates
    were shot), else as it is."""
    from capture.keying.background import register_plates, shifted_model

    shift = register_plates(model, sampled, opts.key, pattern) if sampled else None
    return model if shift is None else shifted_model(model, shift)


SHIFT_REPORTED_PX = 0.5
"""Plates moved by more than this (px) to match the take are reported by ``studio key``."""


def shift_message(camera: str, shift: list[float]) -> str:
    """The line ``studio key`` prints for a camera whose plates were moved to the take."""
    return (f"camera {camera}: the take is shifted by ({shift[0]:+.2f}, {shift[1]:+.2f}) px "
            f"against its plates (the camera moved after they were shot); the plates' model "
            f"is moved to match (key.json backgrounds[].shift_px)")


def _siting_of(src, camera: str) -> str | None:
    """The camera's chroma siting where its frames are video
    (:meth:`VideoFolderSource.chroma_siting`; ``"centre"`` where nothing is subsampled) or a
    session's packed 4:2:2 (:meth:`SessionSource.chroma_siting`), else None."""
    siting = getattr(src, "chroma_siting", None)
    return siting(camera) if siting is not None else None


AUTO_CODEC_NOISE = 3.0
"""``--codec-noise auto``: the coding error (8-bit codes) assumed for cameras of lossy video
(H.264, HEVC, ...) and of JPEG frames. On the hard-case take encoded with x264 (docs/keying.md,
"Compressed video") 2, 3 and 4 codes gave mean IoU 0.9806, 0.9828 and 0.9832 at crf 18 and the
worst frame fell beyond 4; a setting, not a measurement of the codec at hand."""


def codec_sigma(src, camera: str, opts: KeyJobOptions) -> float:
    """The coding error (8-bit codes) added to ``camera``'s noise model (``opts.codec_noise``,
    or with ``auto`` :data:`AUTO_CODEC_NOISE` where the camera's frames are lossy video or
    JPEG files)."""
    if opts.codec_noise is not None:
        return float(opts.codec_noise)
    lossy = getattr(src, "lossy", None)
    return AUTO_CODEC_NOISE if lossy is not None and lossy(camera) else 0.0


def _check_plate_size(src, camera: str, model, opts: KeyJobOptions, reused: Path | None
                      ) -> None:
    """ConfigError when ``camera``'s first readable frame differs in size from its background
    model (plates of another camera or resolution; a model reused from an earlier run)."""
    for f in src.frames(camera)[:5]:
        try:
            h, w = src.read(camera, f).shape[:2]
        except StudioError:
            continue  # listed as corrupt when keyed
        if (w, h) == tuple(model.image_size):
            return
        mw, mh = model.image_size
        if reused is not None:
            where = f"{reused} (from an earlier run: remove it to build it again)"
        elif opts.background is not None:
            where = f"from --background {opts.background.path}"
        else:
            where = f"from the {model.source} of {Path(src.root) / 'background'}"
        raise ConfigError(f"camera {camera!r}: the frames are {w}x{h} px, the background "
                          f"model {where} {mw}x{mh} px: plates of the same camera at the "
                          f"recording's resolution are needed")


def frame_neighbours(frames: list[str]) -> dict[str, tuple[str | None, str | None]]:
    """Every frame's neighbours, the frames one trigger (or one number: ``000131.png``) before
    and after, where the camera has them (None otherwise; names without a number have none)."""
    by_index: dict[int, str] = {}
    for f in frames:
        stem = Path(f).stem
        if stem.isdigit():
            by_index[int(stem)] = f
    out: dict[str, tuple[str | None, str | None]] = {}
    for f in frames:
        stem = Path(f).stem
        i = int(stem) if stem.isdigit() else None
        out[f] = (None, None) if i is None else (by_index.get(i - 1), by_index.get(i + 1))
    return out


class _FirstPass:
    """Frames of one camera keyed on their own, kept while a neighbour may still need them."""

    def __init__(self, src, camera: str, model, opts: KeyJobOptions, pattern: str | None
                 ) -> None:
        self.src, self.camera, self.model, self.opts, self.pattern = \
            src, camera, model, opts, pattern
        self.cache: dict[str, Any] = {}
        self.errors: dict[str, str] = {}

    def get(self, frame: str | None):
        """(image, KeyResult) of ``frame``, or None (no frame; unreadable: see ``errors``)."""
        from capture.keying.matte import key_frame

        if frame is None:
            return None
        if frame not in self.cache:
            try:
                image = self.src.read(self.camera, frame)
                self.cache[frame] = (image, key_frame(image, self.model, self.opts.key,
                                                      raw_pattern=self.pattern))
            except (StudioError, KeyError) as err:
                self.errors[frame] = str(err)
                self.cache[frame] = None
        return self.cache[frame]

    def keep_only(self, frames: set[str]) -> None:
        for f in [f for f in self.cache if f not in frames]:
            del self.cache[f]


def key_job(spec: SourceSpec, camera: str, frames: list[str], opts: KeyJobOptions,
            motion: Any = None, neighbours: dict[str, tuple[str | None, str | None]] | None
            = None) -> dict[str, Any]:
    """Key ``frames`` of ``camera`` and write their outputs; returns counts and problems.
    ``motion`` (capture.keying.motion.MotionConfig) with ``neighbours`` (frame -> the frames
    one trigger before and after, :func:`frame_neighbours`): key each frame again with its
    motion smear measured against them."""
    import cv2

    from capture.keying.background import load_background
    from capture.keying.matte import foreground_rgba
    from capture.keying.motion import key_moving
    from rig.geometry.distance_crops import distance_transform_crop

    cv2.setNumThreads(1)
    src = open_source(spec)
    model = load_background(Path(opts.out) / "background" / f"{camera}.npz")
    pattern = src.raw_pattern(camera)
    first = _FirstPass(src, camera, model, opts, pattern)
    done, corrupt = 0, []
    for f in frames:
        own = first.get(f)
        if own is None:
            corrupt.append({"camera": camera, "frame": f, "error": first.errors[f]})
            continue
        image, result = own
        if motion is not None and neighbours is not None:
            before, after = neighbours.get(f, (None, None))
            prev, nxt = first.get(before), first.get(after)
            result = key_moving(image, model, result, prev[1] if prev else None,
                                nxt[1] if nxt else None, motion, opts.key, raw_pattern=pattern)
            first.keep_only({f, *(g for g in (after,) if g is not None)})
        else:
            first.keep_only(set())
        # a resumed frame may miss only some outputs: write just those
        out, stem = Path(opts.out), Path(f).stem
        mask_png = out / camera / f"{stem}.png"
        if not mask_png.is_file():
            _write_png(mask_png, result.mask.astype(np.uint8) * 255)
        alpha_png = out / "alpha" / camera / f"{stem}.png"
        if opts.soft and not alpha_png.is_file():
            _write_png(alpha_png, np.round(result.alpha * 255).astype(np.uint8))
        dt_npz = out / "dt" / camera / f"{stem}.npz"
        if opts.dt and not dt_npz.is_file():
            dt, crop = distance_transform_crop(result.mask)
            with atomic_path(dt_npz) as tmp, open(tmp, "wb") as fh:
                np.savez_compressed(fh, dt=dt.astype(np.float16), crop=crop.to_array(),
                                    image_size=np.array(model.image_size))
        fg_png = out / "foreground" / camera / f"{stem}.png"
        if opts.foreground and not fg_png.is_file():
            rgba = foreground_rgba(image, result, model, opts.key)
            _write_png(fg_png, cv2.cvtColor(rgba, cv2.COLOR_RGBA2BGRA))
        preview_png = out / "preview" / f"{camera}.png"
        if f == opts.preview_frame(camera) and not preview_png.is_file():
            atomic_write_image(preview_png, preview_image(image, result.mask, opts.key,
                                                          pattern))
        done += 1
    return {"camera": camera, "keyed": done, "corrupt": corrupt}


# --------------------------------------------------------------------------------- the run
def parse_codec_noise(text: str) -> float | str:
    """``--codec-noise``'s value (and :func:`run_key`'s, as text): ``auto``, ``off`` (0) or
    codes in [0, 255)."""
    t = text.strip().lower()
    if t in ("auto", "off"):
        return "auto" if t == "auto" else 0.0
    try:
        value = float(t)
    except ValueError:
        value = float("nan")
    if not 0 <= value < 255:
        raise ConfigError(f"--codec-noise: expected auto, off or the coding error in 8-bit "
                          f"codes (0-255), got {text!r}")
    return value


def parse_shutter(text: str) -> float | str | None:
    """``--shutter``'s value: ``auto``, ``off`` (None) or a fraction in (0, 1]."""
    t = text.strip().lower()
    if t in ("auto", "off"):
        return None if t == "off" else "auto"
    try:
        value = float(t)
    except ValueError:
        value = float("nan")
    if not 0 < value <= 1:
        raise ConfigError(f"--shutter: expected auto, off or the exposure as a fraction of "
                          f"the frame interval in (0, 1], got {text!r}")
    return value


def _motion_configs(src, cameras: list[str], shutter: float | str | None) -> dict[str, Any]:
    """camera -> MotionConfig for the motion-blur key, or None (keyed frame by frame)."""
    from capture.keying.motion import MotionConfig

    out: dict[str, Any] = {}
    for cam in cameras:
        value = src.shutter(cam) if shutter == "auto" else shutter
        out[cam] = None if value is None else MotionConfig(shutter=float(value))
    return out


@dataclass
class KeySummary:
    """What :func:`run_key` did."""

    cameras: list[str]
    keyed: int = 0
    skipped: int = 0
    """Frames whose outputs existed already (resume)."""
    corrupt: list[dict[str, str]] = field(default_factory=list)
    backgrounds: list[dict[str, Any]] = field(default_factory=list)


def spread(frames: list[str], n: int) -> list[str]:
    """At most ``n`` of ``frames``, evenly spread from the first to the last."""
    if not frames:
        return []
    return [frames[int(i)] for i in np.unique(np.linspace(0, len(frames) - 1, n)
                                              .round().astype(int))]


SCREEN_SAMPLES = 8
"""Frames of each camera, evenly spread over the take, on which ``studio key`` reports how the
screen differs from the background model (``key.json``'s ``backgrounds[].screen``); every
frame is keyed against its own measurement."""


def screen_summary(gains: list[np.ndarray | None]) -> dict[str, Any]:
    """``backgrounds[].screen`` of one camera from sampled frames' gains
    (:func:`capture.keying.matte.frame_gain`: (3,), a field (hb, wb, 3), or None: the frame
    needs none): ``sampled``, ``rescaled`` (of those, the frames keyed against a rescaled
    model), ``across`` (of those, the frames whose tint changed across the screen: a field),
    ``median_gain`` (R, G, B over all sampled frames and a field's blocks, 1 for frames not
    rescaled), ``max_change`` (the largest ``|gain - 1|`` of any channel, frame and block)."""
    per = [np.ones((1, 3)) if x is None else np.asarray(x, np.float64).reshape(-1, 3)
           for x in gains]
    med = np.array([np.median(x, axis=0) for x in per]).reshape(-1, 3)
    return {"sampled": int(len(gains)), "rescaled": int(sum(x is not None for x in gains)),
            "across": int(sum(x is not None and x.ndim == 3 for x in gains)),
            "median_gain": [round(float(v), 4) for v in np.median(med, axis=0)] if per
            else [1.0, 1.0, 1.0],
            "max_change": round(max(float(np.abs(x - 1.0).max()) for x in per), 4) if per
            else 0.0}


def sampled_frames(src, camera: str, model) -> list[np.ndarray]:
    """:data:`SCREEN_SAMPLES` frames of the camera spread over the take, as read, without the
    unreadable ones and those of another size than ``model`` (both are listed as corrupt when
    keyed)."""
    w, h = model.image_size
    frames = []
    for f in spread(src.frames(camera), SCREEN_SAMPLES):
        try:
            image = src.read(camera, f)
        except StudioError:
            continue
        if image.shape[:2] == (h, w):
            frames.append(image)
    return frames


def _screen_of(src, camera: str, model, opts: KeyJobOptions, sampled: list[np.ndarray]
               ) -> dict[str, Any]:
    """:func:`screen_summary` of the camera's :func:`sampled_frames` ``sampled``."""
    from capture.keying.matte import frame_gain
    from capture.keying.sensor import as_rgb

    gains = []
    for image in sampled:
        try:
            rgb, _ = as_rgb(image, opts.key, src.raw_pattern(camera))
        except StudioError:
            continue
        gains.append(frame_gain(rgb, model, opts.key))
    return screen_summary(gains)


SCREEN_CHANGE_REPORTED = 0.05
"""A screen that differs from its model by more than this (5 %) is reported by ``studio
key``: the plates and the take were not shot with the same white balance or exposure."""


def screen_message(camera: str, s: dict[str, Any]) -> str:
    """The line ``studio key`` prints for a camera whose screen differed from its model."""
    r, g, b = s["median_gain"]
    k = s.get("across", 0)
    across = (f", the tint changing across the screen in {k} of them (a light changed "
              f"differently across the set)") if k else ""
    return (f"camera {camera}: the screen differs from its background model by up to "
            f"{100 * s['max_change']:.1f} % (median gain R {r:.3f}, G {g:.3f}, B {b:.3f} over "
            f"{s['sampled']} sampled frames): white balance or exposure changed between the "
            f"plates and the take{across}; each frame is keyed against the model rescaled to "
            f"its own screen")


def _pool(workers: int) -> ProcessPoolExecutor:
    """Spawned workers that die with this process (a killed ``studio key`` leaves none
    writing into the folder a rerun uses; rig.workers)."""
    import multiprocessing as mp

    from rig.workers import process_pool

    return process_pool(workers, mp.get_context("spawn"))


def _run_jobs(fn, jobs: list[tuple], workers: int, on_done) -> list[Any]:
    """Run ``fn(*job)`` for every job (in-process with one worker); ``on_done(job, result)``."""
    results = []
    if workers <= 1 or len(jobs) <= 1:
        for job in jobs:
            r = fn(*job)
            on_done(job, r)
            results.append(r)
        return results
    with _pool(min(workers, len(jobs))) as pool:
        pending = {pool.submit(fn, *job): job for job in jobs}
        while pending:
            finished, _ = wait(pending, return_when=FIRST_COMPLETED)
            for fut in finished:
                job = pending.pop(fut)
                r = fut.result()
                on_done(job, r)
                results.append(r)
    return results


def parse_chroma_siting(text: str) -> str:
    """``--chroma-siting``'s value: ``auto``, ``centre`` (or ``center``) or ``left``."""
    from capture.keying.codec import SITINGS

    t = text.strip().lower()
    t = "centre" if t == "center" else t
    if t != "auto" and t not in SITINGS:
        raise ConfigError(f"--chroma-siting: expected auto, {', '.join(SITINGS)}, got {text!r}")
    return t


def run_key(source: str | Path, out: str | Path, *, workers: int = 1, soft: bool = False,
            dt: bool = False, foreground: bool = False, background: str | Path | None = None,
            estimate: bool = False, raw: bool = False, cameras: list[str] | None = None,
            key_config=None, progress: bool = True, chunk_frames: int = 8, preview: bool = False,
            shutter: float | str | None = "auto", codec_noise: float | str = "auto",
            chroma_siting: str = "auto") -> KeySummary:
    """Key a take (see the module docstring); the library side of ``studio key``.

    ``shutter``: the exposure over the frame interval for the motion-blur key: a fraction in
    (0, 1], ``"auto"`` (each camera's own where the source records it: sessions) or None
    (every frame keyed on its own). ``codec_noise``: the coding error in 8-bit codes added to
    every camera's noise model, or ``"auto"`` (:data:`AUTO_CODEC_NOISE` for lossy video and
    JPEG frames). ``chroma_siting``: where the chroma samples of videos sit (``auto``: told from
    each camera's first frame; ``centre``, ``left``: :func:`parse_chroma_siting`)."""
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TimeElapsedColumn

    from capture.keying.matte import KeyConfig
    from capture.keying.sensor import CFA_PATTERNS

    kcfg = key_config or KeyConfig()
    pattern = kcfg.cfa if kcfg.cfa in CFA_PATTERNS else "RGGB"
    siting = parse_chroma_siting(chroma_siting)
    spec = source_spec(Path(source), raw=raw, pattern=pattern, chroma_siting=siting)
    if siting != "auto" and spec.kind not in ("video", "session"):
        raise ConfigError(f"--chroma-siting {siting}: {source} is not video (a JPEG's chroma is "
                          f"sited at the centre of its blocks, as the format defines)")
    bg_spec = (source_spec(Path(background), pattern=pattern, chroma_siting=siting)
               if background is not None else None)
    src = open_source(spec)
    if siting != "auto" and isinstance(src, SessionSource) and not any(
            src.is_yuv422(c) for c in src.cameras):
        raise ConfigError(f"--chroma-siting {siting}: no camera of the session {source} records "
                          f"subsampled chroma (only YUV422_8 cameras and videos have a siting)")
    names = list(src.cameras)
    if cameras:
        unknown = [c for c in cameras if c not in names]
        if unknown:
            raise ConfigError(f"{source}: no cameras {unknown} (cameras: {', '.join(names)})")
        names = [c for c in names if c in cameras]
    if not names:
        raise ConfigError(f"{source}: no camera folders with images (or session cameras) found")
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    remove_temporaries(out, recursive=True)  # what a killed run left half-written
    codec_noise = parse_codec_noise(str(codec_noise))
    previews: tuple[tuple[str, str], ...] = ()
    if preview:  # each camera's middle frame
        previews = tuple((cam, fs[len(fs) // 2]) for cam in names if (fs := src.frames(cam)))
    opts = KeyJobOptions(out=str(out), soft=soft, dt=dt, foreground=foreground,
                         estimate=estimate, background=bg_spec, key=kcfg,
                         codec_noise=None if codec_noise == "auto" else float(codec_noise),
                         preview=previews)
    summary = KeySummary(cameras=names)
    motions = _motion_configs(src, names, shutter)
    todo: dict[str, list[str]] = {}
    neighbours: dict[str, dict[str, tuple[str | None, str | None]]] = {}
    for cam in names:
        frames = src.frames(cam)
        missing = [f for f in frames if not all(p.is_file() for p in opts.outputs(cam, f))]
        summary.skipped += len(frames) - len(missing)
        if missing:
            todo[cam] = missing
            if motions[cam] is not None:
                todo_set = set(missing)
                neighbours[cam] = {f: n for f, n in frame_neighbours(frames).items()
                                   if f in todo_set}
    total = sum(len(v) for v in todo.values())
    with Progress("[progress.description]{task.description}", BarColumn(), MofNCompleteColumn(),
                  TimeElapsedColumn(), disable=not progress) as bar:
        # a resumed run reads the models of cameras already done too: key.json lists them all
        bg_cams = [c for c in names if c in todo or (out / "background" / f"{c}.npz").is_file()]
        t_bg = bar.add_task(f"background models ({len(bg_cams)} cameras)", total=len(bg_cams))
        bg_jobs = [(spec, cam, opts) for cam in bg_cams]
        summary.backgrounds = _run_jobs(background_job, bg_jobs, workers,
                                        lambda job, r: bar.advance(t_bg))
        summary.backgrounds.sort(key=lambda b: names.index(b["camera"]))
        for b in summary.backgrounds:
            summary.corrupt.extend(b.pop("corrupt"))
        t_key = bar.add_task(f"keying {total} frames", total=total)
        # a video camera's frames are decoded with the siting its background model was, told
        # once rather than again by every job
        sitings = {b["camera"]: b["chroma_siting"] for b in summary.backgrounds
                   if b.get("chroma_siting")}
        jobs = []
        for cam, frames in todo.items():
            cam_spec = replace(spec, chroma_siting=sitings[cam]) if cam in sitings else spec
            # a chunk keys its two outer neighbours as well: longer chunks with motion
            step = chunk_frames * (4 if motions[cam] is not None else 1)
            if isinstance(src, VideoFolderSource):
                if src.seekable(cam):  # a chunk decodes from the key frame before it
                    step = max(step, VIDEO_CHUNK_FRAMES)
                else:  # decoded from the start: a chunk decodes every frame before it
                    per_camera = -(-max(workers, 1) // len(todo))
                    step = max(step, -(-len(frames) // per_camera))
            for i in range(0, len(frames), step):
                part = frames[i:i + step]
                near = {f: neighbours[cam][f] for f in part} if cam in neighbours else None
                jobs.append((cam_spec, cam, part, opts, motions[cam], near))

        def done(job, r):
            bar.advance(t_key, len(job[2]))
            summary.keyed += r["keyed"]
            summary.corrupt.extend(r["corrupt"])

        _run_jobs(key_job, jobs, workers, done)
    # a resumed run may have listed the same corrupt frame while estimating and keying
    seen, unique = set(), []
    for c in summary.corrupt:
        if (c["camera"], c["frame"]) not in seen:
            seen.add((c["camera"], c["frame"]))
            unique.append(c)
    summary.corrupt = unique
    report = {"format": "studio-key/1", "source": str(source), **asdict(summary),
              "config": asdict(kcfg), "outputs": {"soft": soft, "dt": dt,
                                                  "foreground": foreground,
                                                  "preview": dict(opts.preview)},
              "motion": {cam: None if m is None else asdict(m) for cam, m in motions.items()},
              "codec_noise": codec_noise, "chroma_siting": siting}
    atomic_write_text(out / "key.json", json.dumps(report, indent=1) + "\n")
    return summary


# -------------------------------------------------------------------------------- command
def key(
    source: Annotated[Path, typer.Argument(help="Session folder, image folder "
                                           "(SOURCE/<camera>/<frame>.png) or videos "
                                           "(SOURCE/<camera>.mp4, or one file).",
                                           show_default=False)],
    out: Annotated[Path, typer.Option("-o", "--out", help="Output folder.",
                                      show_default=False)],
    workers: Annotated[int, typer.Option("--workers", help="Parallel processes (0 = all "
                                         "cores).")] = 0,
    soft: Annotated[bool, typer.Option("--soft", help="Also write soft mattes "
                                       "OUT/alpha/<camera>/<frame>.png.")] = False,
    dt: Annotated[bool, typer.Option("--dt", help="Also write 350x350 distance-transform "
                                     "crops OUT/dt/<camera>/<frame>.npz.")] = False,
    foreground: Annotated[bool, typer.Option("--foreground", help="Also write despilled RGBA "
                                             "foregrounds.")] = False,
    preview: Annotated[bool, typer.Option("--preview", help="Also write OUT/preview/<camera>"
                                          ".png: each camera's middle frame with the mask's "
                                          "outline and the background dimmed.")] = False,
    background: Annotated[Path | None, typer.Option("--background", help="Empty-studio "
                                                    "plates: an image folder, a session or "
                                                    "videos of the empty studio.")]
    = None,
    estimate: Annotated[bool, typer.Option("--estimate", help="Estimate the background from "
                                           "the take even where plates exist.")] = False,
    raw: Annotated[bool, typer.Option("--raw", help="Key SOURCE/raw/<camera>/ Bayer frames "
                                      "(image folders).")] = False,
    cameras: Annotated[str | None, typer.Option("--cameras", help="Comma-separated camera "
                                                "names (default: all).")] = None,
    tone: Annotated[str, typer.Option("--tone", help="Tone curve of the frames: srgb, gamma "
                                      "or linear.")] = "srgb",
    cfa: Annotated[str, typer.Option("--cfa", help="Bayer pattern behind RGB frames: auto, "
                                     "none, RGGB, BGGR, GRBG, GBRG (also the pattern of "
                                     "--raw frames).")] = "auto",
    sharp_edges: Annotated[bool, typer.Option("--sharp-edges", help="Point-sampled colour "
                                              "(renders without anti-aliasing): the "
                                              "sharp-edge rule of the matte.")] = False,
    shutter: Annotated[str, typer.Option("--shutter", help="Exposure over the frame "
                                         "interval, for motion blur: auto (a session's "
                                         "exposure_us x trigger rate; image folders: off), "
                                         "off, or a fraction in (0, 1]. Frames are then keyed "
                                         "again with their smear measured against the frames "
                                         "one trigger before and after.")] = "auto",
    codec_noise: Annotated[str, typer.Option("--codec-noise", help="Coding error of the "
                                             "frames in 8-bit codes, added to the noise "
                                             "model: auto (3 for lossy video such as H.264 "
                                             "or HEVC and for JPEG frames, else 0), off, or a "
                                             "number.")] = "auto",
    chroma_siting: Annotated[str, typer.Option("--chroma-siting", help="Videos and "
                                               "YUV422_8 session cameras: where the "
                                               "chroma samples sit, for rebuilding the "
                                               "chroma from the luma: auto (told from each "
                                               "camera's first frame), centre (JPEG, "
                                               "swscale) or left (MPEG-2 and H.264's "
                                               "default).")] = "auto",
) -> None:
    """Key green-screen frames into masks (and soft mattes, DT crops, foregrounds).

    Resumable: frames whose outputs exist are skipped. Corrupt images are listed and skipped;
    the exit code is then 1.
    """
    from rich.console import Console

    from capture.keying.matte import KeyConfig

    try:
        kcfg = KeyConfig(tone=tone, cfa=cfa,  # type: ignore[arg-type]
                         step_ratio=0.5 if sharp_edges else 0.0)
    except ConfigError as err:
        raise ConfigError(f"--tone/--cfa: {err}") from None
    if workers < 0:
        raise ConfigError(f"--workers must be >= 0, got {workers}")
    names = camera_names(cameras)
    summary = run_key(source, out, workers=workers or os.cpu_count() or 1, soft=soft, dt=dt,
                      foreground=foreground, preview=preview, background=background,
                      estimate=estimate,
                      raw=raw, cameras=names, key_config=kcfg, shutter=parse_shutter(shutter),
                      codec_noise=parse_codec_noise(codec_noise),
                      chroma_siting=parse_chroma_siting(chroma_siting))
    console = Console(stderr=False)
    sources = sorted({b["source"] for b in summary.backgrounds})
    console.print(f"keyed {summary.keyed} frames of {len(summary.cameras)} cameras into {out} "
                  f"({summary.skipped} already there; backgrounds: "
                  f"{', '.join(sources) or 'reused'})", highlight=False)
    for b in summary.backgrounds:
        if b["source"] == "estimated" and b.get("unseen_px", 0) > 0:
            console.print(unseen_message(b), highlight=False, markup=False)
    for b in summary.backgrounds:
        if float(np.hypot(*b.get("shift_px", (0.0, 0.0)))) > SHIFT_REPORTED_PX:
            console.print(shift_message(b["camera"], b["shift_px"]), highlight=False,
                          markup=False)
        if b["screen"]["max_change"] > SCREEN_CHANGE_REPORTED:
            console.print(screen_message(b["camera"], b["screen"]), highlight=False,
                          markup=False)
    if summary.corrupt:
        console.print(f"[bold]{len(summary.corrupt)} corrupt images skipped:[/bold]")
        for c in summary.corrupt:
            console.print(f"  {c['camera']}/{c['frame']}: {c['error']}", highlight=False,
                          markup=False)
        raise typer.Exit(EXIT_CORRUPT)


__all__ = ["ImageFolderSource", "KeySummary", "SessionSource", "key", "run_key"]
