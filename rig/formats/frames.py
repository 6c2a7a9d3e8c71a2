"""Where frames come from, the one home of every command's frame input:

- image folders ``CAPTURE/<camera>/<frame:06d>.png|jpg`` (the simulated sessions' layout), or a
  single folder of numbered images (one camera, named after the folder);
- recorder sessions (docs/session-format.md, read through :func:`rig.formats.session
  .open_session`, imported only when a session is opened);
- video files (any container PyAV reads: ``.mp4``, ``.mov``, ``.mkv``, ``.avi``, ...): one file
  is one camera named after the file's stem, and ``CAPTURE/<camera>.mp4`` files side by side are
  the cameras of a capture (or ``CAPTURE/<camera>/<name>.mp4``, one video a camera folder); frame ``i`` is the i-th decoded frame of every camera, unless the
  folder holds a ``timestamps.csv`` (:func:`read_sync_timestamps`, caliscope's file): then frame
  ``s`` is sync index ``s``, the frames of the cameras that belong together.

All give camera names, frame indices and RGB images (H, W, 3) uint8; Mono8 recordings are
repeated to three channels and Bayer recordings demosaiced.
"""

from __future__ import annotations

import bisect
import csv
import re
from pathlib import Path
from typing import Protocol

import cv2
import numpy as np

from rig.errors import ConfigError, FileFormatError
from rig.formats.images import read_rgb, to_rgb8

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
        return read_rgb(p, camera=camera)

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
        return to_rgb8(self._session.read(camera, int(frame), demosaic=True))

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


TIMESTAMPS_FILE = "timestamps.csv"
"""The synchronisation file of a folder of videos (caliscope's ``timestamps.csv``)."""
_TRAILING_NUMBER = re.compile(r"(\d+)$")


def _camera_of_id(cam_id: str, cameras: list[str]) -> str | None:
    """The camera a timestamps file's ``cam_id`` names: the camera of that name, else the one
    camera whose name ends in that number (``0`` -> ``cam_0`` or ``port_0``)."""
    if cam_id in cameras:
        return cam_id
    if not cam_id.isdigit():
        return None
    hits = [c for c in cameras if (m := _TRAILING_NUMBER.search(c)) and int(m.group(1)) == int(cam_id)]
    return hits[0] if len(hits) == 1 else None


def read_sync_timestamps(path: str | Path, cameras: list[str], counts: dict[str, int]
                         ) -> dict[str, dict[int, int]]:
    """Read a ``timestamps.csv`` (caliscope's format): camera -> {sync index: decoded frame
    position}.

    Columns ``sync_index, cam_id, frame_index`` (others, such as ``frame_time``, are ignored),
    one row per frame of a camera; the frames of the cameras sharing a ``sync_index`` belong
    together (a camera without a row for a sync index dropped that frame). ``cam_id`` names a
    camera (:func:`_camera_of_id`: its name, or the number its name ends in). ``frame_index``
    counts the camera's frames from when it started; its video's first frame is the camera's
    smallest ``frame_index`` in the file (caliscope's convention), so the decoded position is
    ``frame_index - min(frame_index)``. ``cameras``: the videos' cameras; ``counts``: their frame
    counts. Raises FileFormatError naming the file (and line) for a missing column, a value that
    is not an integer, a ``cam_id`` with no video, a camera listed twice in one sync index, a
    frame past the end of its video, or a video the file does not list.
    """
    path = Path(path)
    try:
        with path.open(newline="", encoding="utf-8") as f:
            reader = csv.DictReader(f)
            header = [h.strip() for h in (reader.fieldnames or [])]
            missing = [k for k in ("sync_index", "cam_id", "frame_index") if k not in header]
            if missing:
                raise FileFormatError(path, f"missing column(s) {', '.join(missing)} (expected "
                                            "sync_index, cam_id, frame_index, frame_time)")
            rows = []
            for line, row in enumerate(reader, start=2):
                row = {(k or "").strip(): (v or "").strip() for k, v in row.items()}
                try:
                    rows.append((line, int(row["sync_index"]), row["cam_id"],
                                 int(row["frame_index"])))
                except ValueError:
                    raise FileFormatError(path, f"line {line}: sync_index and frame_index must be "
                                                f"integers, got {row['sync_index']!r}, "
                                                f"{row['frame_index']!r}") from None
    except (OSError, UnicodeDecodeError, csv.Error) as err:
        raise FileFormatError(path, f"cannot read the timestamps file ({err})") from None
    index: dict[str, dict[int, int]] = {}
    for line, sync, cam_id, frame in rows:
        camera = _camera_of_id(cam_id, cameras)
        if camera is None:
            raise FileFormatError(path, f"line {line}: cam_id {cam_id!r} has no video (videos: "
                                        f"{', '.join(cameras)}; expected {cam_id}.mp4 or a name "
                                        f"ending in {cam_id})")
        frames = index.setdefault(camera, {})
        if sync in frames:
            raise FileFormatError(path, f"line {line}: camera {camera!r} is listed twice in sync "
                                        f"index {sync}")
        frames[sync] = frame
    unlisted = [c for c in cameras if c not in index]
    if unlisted:
        raise FileFormatError(path, f"no frames of camera(s) {', '.join(unlisted)}: every video "
                                    f"beside the file needs its rows")
    out: dict[str, dict[int, int]] = {}
    for camera, frames in index.items():
        first = min(frames.values())
        pos = {s: f - first for s, f in sorted(frames.items())}
        last = max(pos.values())
        if last >= counts[camera]:
            raise FileFormatError(path, f"camera {camera!r}: frame_index {last + first} is past the "
                                        f"end of its video ({counts[camera]} frames from "
                                        f"frame_index {first})", camera=camera)
        out[camera] = pos
    return out


#: 8-bit pixel formats whose first plane is the luma (grey) image
_LUMA_FORMATS = frozenset({"yuv420p", "yuvj420p", "yuv422p", "yuvj422p", "yuv444p", "yuvj444p",
                           "yuv440p", "yuvj440p", "yuv411p", "yuv410p", "nv12", "nv21", "nv16",
                           "nv24", "nv42", "gray"})
#: packed 8-bit 4:2:2 formats (what V4L2 webcams send, rawvideo in AVI): the luma's byte of
#: each 2-byte pixel
_PACKED_LUMA = {"yuyv422": 0, "yvyu422": 0, "uyvy422": 1}
#: limited-range luma (16-235) to 0-255, as swscale converts it to grey
_LIMITED_TO_FULL = np.clip(np.rint((np.arange(256) - 16.0) * 255.0 / 219.0), 0, 255).astype(np.uint8)


def _full_range(frame) -> bool:
    """Whether a decoded PyAV frame's luma spans 0-255 (JPEG's ``yuvj`` formats, grey, or
    signalled full range) rather than the limited 16-235."""
    name = frame.format.name
    return name.startswith("yuvj") or name == "gray" or int(frame.color_range or 0) == 2


def _luma(frame) -> np.ndarray:
    """(H, W) uint8 grey image of a decoded PyAV frame: the luma plane itself where the pixel
    format has one (expanded from limited range as swscale does: the same bytes, measured; at
    1280x720 0.1 ms against swscale's 2 ms), else PyAV's conversion to grey."""
    name = frame.format.name
    if name not in _LUMA_FORMATS:
        return np.ascontiguousarray(frame.to_ndarray(format="gray"))
    plane = frame.planes[0]
    y = np.frombuffer(plane, np.uint8).reshape(frame.height, plane.line_size)[:, : frame.width]
    if _full_range(frame):
        return np.ascontiguousarray(y)
    return cv2.LUT(np.ascontiguousarray(y), _LIMITED_TO_FULL)


_HIGH_BIT_LUMA = re.compile(r"^yuvj?4[0-4][0-4]p(9|10|12|14|16)le$")


def luma_codes(frame) -> np.ndarray | None:
    """(H, W) float32 luma of a decoded PyAV frame in full-range 8-bit code values (limited
    range expanded, 9-16-bit formats scaled to 0-255, no rounding; the luma bytes of packed
    4:2:2), or None for pixel formats without a luma (RGB, ...)."""
    name = frame.format.name
    plane = frame.planes[0]
    m = _HIGH_BIT_LUMA.match(name)
    if m:
        bits = int(m.group(1))
        raw = np.frombuffer(plane, "<u2").reshape(frame.height, plane.line_size // 2)
        y = raw[:, : frame.width].astype(np.float32)
        lo, span = 16.0 * 2 ** (bits - 8), 219.0 * 2 ** (bits - 8)
        top = 2.0 ** bits - 1.0
    elif name in _LUMA_FORMATS:
        y = np.frombuffer(plane, np.uint8).reshape(frame.height, plane.line_size)[
            :, : frame.width].astype(np.float32)
        lo, span, top = 16.0, 219.0, 255.0
    elif name in _PACKED_LUMA:
        packed = np.frombuffer(plane, np.uint8).reshape(frame.height, plane.line_size)
        y = packed[:, _PACKED_LUMA[name]: 2 * frame.width: 2].astype(np.float32)
        lo, span, top = 16.0, 219.0, 255.0
    else:
        return None
    return y * np.float32(255.0 / top) if _full_range(frame) else (y - np.float32(lo)) * np.float32(255.0 / span)


def chroma_factors(frame) -> tuple[int, int]:
    """``(fx, fy)`` chroma subsampling of a decoded PyAV frame with a luma plane: (2, 2) for
    4:2:0, (2, 1) for 4:2:2 (planar or packed), (1, 1) without subsampling (or without chroma
    planes)."""
    if frame.format.name in _PACKED_LUMA:
        return 2, 1
    planes = frame.planes
    if len(planes) < 2 or frame.format.name.startswith(("rgb", "bgr", "gbr", "argb", "abgr")):
        return 1, 1
    return (max(1, round(planes[0].width / planes[1].width)),
            max(1, round(planes[0].height / planes[1].height)))


class VideoSource:
    """Video files as cameras: one file (camera = its stem) or a folder of them. Frames are
    decoded with PyAV in order; reading frame i after frame i - 1 costs one decode. A jump back,
    or more than :attr:`SEEK_AHEAD` frames ahead past a key frame, seeks to the key frame
    before it (by the presentation timestamps of the stream's packets, :meth:`seekable`) and
    decodes forward from there; a stream whose timestamps cannot address every frame is
    reopened and decoded from its start instead.

    Frame numbers are decoded positions, or with a ``timestamps.csv`` beside the videos sync
    indices (:func:`read_sync_timestamps`): ``frames()`` lists them, ``has`` says whether a
    camera has the frame (a camera may drop one)."""

    SEEK_AHEAD = 48
    """Frames ahead of the decoder's position beyond which a read seeks (where a key frame lies
    in between) instead of decoding every frame in between."""

    def __init__(self, path: str | Path, cameras: list[str] | None = None) -> None:
        self.path = Path(path)
        if self.path.is_file():
            files = {self.path.stem: self.path}
        else:
            files = {p.stem: p for p in sorted(self.path.iterdir())
                     if p.is_file() and p.suffix.lower() in VIDEO_SUFFIXES}
            if not files:
                files = _camera_folder_videos(self.path)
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
        self._pts: dict[str, list[int] | None] = {}
        self._keys: dict[str, list[int]] = {}
        self._counts: dict[str, int] = {}
        self._rates: dict[str, float | None] = {}
        self._sizes: dict[str, tuple[int, int]] = {}
        self._codecs: dict[str, str] = {}
        for c in names:
            self._counts[c], self._rates[c], self._sizes[c] = self._probe(c, files[c])
        self._sync: dict[str, dict[int, int]] | None = None
        ts = self.timestamps_path
        if ts is not None:  # checked against every video of the folder, selected or not
            counts = {c: self._counts[c] if c in self._counts else self._probe(c, p)[0]
                      for c, p in files.items()}
            sync = read_sync_timestamps(ts, sorted(files, key=natural_key), counts)
            self._sync = {c: sync[c] for c in names}

    def video_path(self, camera: str) -> Path:
        """The video file of ``camera``."""
        return self._files[camera]

    @property
    def timestamps_path(self) -> Path | None:
        """The folder's ``timestamps.csv``, if any (a single video file has none)."""
        if not self.path.is_dir():
            return None
        p = self.path / TIMESTAMPS_FILE
        return p if p.is_file() else None

    @staticmethod
    def _open_file(path: Path, camera: str):
        try:
            import av
        except ModuleNotFoundError:
            raise FileFormatError(path, "reading videos needs PyAV (pip install av)") from None
        try:
            return av.open(str(path))
        except Exception as err:  # noqa: BLE001 - any FFmpeg failure: not a readable video
            raise FileFormatError(path, f"cannot open the video ({err})", camera=camera) from None

    def _container(self, camera: str):
        return self._open_file(self._files[camera], camera)

    def _probe(self, camera: str, path: Path) -> tuple[int, float | None, tuple[int, int]]:
        """(frame count, frame rate or None, (width, height)) of one video."""
        with self._open_file(path, camera) as c:
            if not c.streams.video:
                raise FileFormatError(path, "the file has no video stream", camera=camera)
            st = c.streams.video[0]
            n = int(st.frames or 0)
            rate = float(st.average_rate) if st.average_rate else None
            size = (int(st.codec_context.width), int(st.codec_context.height))
            if n <= 0:  # the container does not say: count by decoding
                try:
                    n = sum(1 for _ in c.decode(video=0))
                except Exception as err:  # noqa: BLE001 - a corrupt stream
                    raise FileFormatError(path, f"cannot decode the video ({err})",
                                          camera=camera) from None
        if n <= 0:
            raise FileFormatError(path, "the video has no frames", camera=camera)
        return n, rate, size

    def frames(self) -> np.ndarray:
        if self._sync is not None:
            return np.array(sorted(set().union(*[set(v) for v in self._sync.values()])),
                            dtype=np.int64)
        return np.arange(max(self._counts.values()), dtype=np.int64)

    def has(self, camera: str, frame: int) -> bool:
        if self._sync is not None:
            return int(frame) in self._sync[camera]
        return 0 <= int(frame) < self._counts[camera]

    def image_size(self, camera: str) -> tuple[int, int]:
        """(width, height) of the camera's frames, as the container describes the stream."""
        return self._sizes[camera]

    def position(self, camera: str, frame: int) -> int:
        """The decoded position (0 = the video's first frame) of ``frame``."""
        frame = int(frame)
        if not self.has(camera, frame):
            what = (f"the timestamps file {self.timestamps_path} lists no frame {frame} for it"
                    if self._sync is not None else f"the video has {self._counts[camera]} frames")
            raise FileFormatError(self._files[camera], f"no frame {frame} ({what})",
                                  camera=camera)
        return self._sync[camera][frame] if self._sync is not None else frame

    def seekable(self, camera: str) -> bool:
        """Whether the camera's frames can be reached by seeking: every packet of its video
        stream has a presentation timestamp, all different, one per frame (the sorted
        timestamps are the frames' in display order; read once, without decoding)."""
        if camera not in self._pts:
            pts: list[int] | None = None
            keys: list[int] = []
            try:
                with self._container(camera) as c:
                    st = c.streams.video[0]
                    packets = [(p.pts, p.is_keyframe) for p in c.demux(st) if p.size > 0]
                if all(t is not None for t, _ in packets):
                    ordered = sorted(int(t) for t, _ in packets)
                    if len(set(ordered)) == len(ordered) == self._counts[camera]:
                        pts = ordered
                        at = {t: i for i, t in enumerate(ordered)}
                        keys = sorted(at[int(t)] for t, k in packets if k)
            except Exception:  # noqa: BLE001 - a stream that cannot be demuxed: decode it
                pts = None
            self._pts[camera] = pts
            self._keys[camera] = keys
        return self._pts[camera] is not None

    def _key_before(self, camera: str, pos: int) -> int:
        """The position of the last key frame at or before ``pos`` (0 when none is known)."""
        keys = self._keys.get(camera) or [0]
        i = bisect.bisect_right(keys, pos) - 1
        return keys[i] if i >= 0 else 0

    def _seek(self, camera: str, pos: int):
        """``(container, decoder, img)`` with ``img`` the frame at ``pos``, decoded from the key
        frame before it; None where the stream lands elsewhere (then it is decoded from its
        start)."""
        pts = self._pts[camera]
        assert pts is not None
        c = self._container(camera)
        try:
            st = c.streams.video[0]
            c.seek(pts[pos], stream=st, backward=True, any_frame=False)
            decoder = c.decode(st)
            for img in decoder:
                if img.pts is None or img.pts > pts[pos]:
                    break
                if img.pts == pts[pos]:
                    return c, decoder, img
        except Exception:  # noqa: BLE001 - the seek failed: decode from the start
            pass
        c.close()
        return None

    def _decode(self, camera: str, frame: int):
        """The PyAV frame of ``frame``, decoding forward from the last frame read (or from the
        key frame before it: class doc)."""
        pos = self.position(camera, frame)
        state = self._open.get(camera)
        # far ahead: seek only where a key frame lies between the decoder and the frame
        far = (state is not None and pos - state[2] > self.SEEK_AHEAD and self.seekable(camera)
               and self._key_before(camera, pos) > state[2])
        if state is None or state[2] > pos or far:
            if state is not None:
                state[0].close()
                self._open.pop(camera, None)
            if pos > 0 and self.seekable(camera):
                found = self._seek(camera, pos)
                if found is not None:
                    self._open[camera] = (found[0], found[1], pos + 1)
                    return found[2]
            c = self._container(camera)
            state = (c, c.decode(video=0), 0)
        container, decoder, at = state
        try:
            while True:
                img = next(decoder)
                if at == pos:
                    break
                at += 1
        except StopIteration:
            self._open.pop(camera, None)
            container.close()
            raise FileFormatError(self._files[camera], f"the video ends before frame {pos}",
                                  camera=camera) from None
        except Exception as err:  # noqa: BLE001 - a corrupt packet
            self._open.pop(camera, None)
            container.close()
            raise FileFormatError(self._files[camera], f"cannot decode frame {pos} ({err})",
                                  camera=camera) from None
        self._open[camera] = (container, decoder, at + 1)
        return img

    def read_rgb(self, camera: str, frame: int) -> np.ndarray:
        return np.ascontiguousarray(self._decode(camera, frame).to_ndarray(format="rgb24"))

    def read_gray(self, camera: str, frame: int) -> np.ndarray:
        """(H, W) uint8 grey image (the luma, :func:`_luma`)."""
        return _luma(self._decode(camera, frame))

    def read_rgb_luma(self, camera: str, frame: int
                      ) -> tuple[np.ndarray, np.ndarray | None, tuple[int, int]]:
        """One decode: the (H, W, 3) uint8 RGB, the (H, W) float32 luma it was converted from
        (:func:`luma_codes`, None without one) and the chroma subsampling (:func:`chroma_factors`)."""
        img = self._decode(camera, frame)
        luma = luma_codes(img)
        return (np.ascontiguousarray(img.to_ndarray(format="rgb24")), luma,
                chroma_factors(img) if luma is not None else (1, 1))

    def codec(self, camera: str) -> str:
        """The FFmpeg decoder name of the camera's video stream (``h264``, ``hevc``, ``ffv1``)."""
        if camera not in self._codecs:
            with self._container(camera) as c:
                self._codecs[camera] = str(c.streams.video[0].codec_context.name)
        return self._codecs[camera]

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


_NOT_CAMERAS = ("background", "ground_truth")


def _videos_in(d: Path) -> list[Path]:
    return sorted(q for q in d.iterdir() if q.is_file() and q.suffix.lower() in VIDEO_SUFFIXES
                  and not q.name.startswith("."))


def _camera_folder_videos(root: Path) -> dict[str, Path]:
    """``CAPTURE/<camera>/<video>``: camera folder -> its one video (``background/``, the
    empty-studio plates, and ``ground_truth/`` are not cameras). Raises FileFormatError for a
    camera folder holding several (one recording a camera; join segments first)."""
    out = {}
    for d in sorted(root.iterdir()):
        if not d.is_dir() or d.name in _NOT_CAMERAS or d.name.startswith("."):
            continue
        videos = _videos_in(d)
        if len(videos) > 1:
            raise FileFormatError(d, f"{len(videos)} videos ({', '.join(v.name for v in videos)}); "
                                     "a camera folder holds one recording")
        if videos:
            out[d.name] = videos[0]
    return out


def is_video(path: str | Path) -> bool:
    """A video file, a folder holding video files (``CAPTURE/<camera>.mp4``), or a folder of
    camera folders each holding a video (``CAPTURE/<camera>/<name>.mp4``), with no camera
    image folders."""
    p = Path(path)
    if p.is_file():
        return p.suffix.lower() in VIDEO_SUFFIXES
    if not p.is_dir():
        return False
    subs = [q for q in p.iterdir() if q.is_dir() and q.name not in _NOT_CAMERAS]
    if any(_image_files(q) for q in subs):
        return False
    return bool(_videos_in(p)) or any(_videos_in(q) for q in subs)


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
