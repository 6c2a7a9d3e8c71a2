"""``keypoints.npz`` (format ``studio-keypoints/1``, docs/keypoints.md): per frame and camera the
21 studio landmarks (docs/conventions.md, OpenPose order) in image pixels with a confidence.

Arrays (``numpy.load(path, allow_pickle=False)``; the suite reads them with
``rig.formats.arrays.read_npz``), F frames, C cameras, M = 21 landmarks:

- ``format`` () str ``studio-keypoints/1``; ``detector`` () str; ``info`` () str (JSON: how the
  file was made, filter settings and counts);
- ``cameras`` (C,) str in rig order (a list, never re-sorted); ``frames`` (F,) int64 trigger
  indices, strictly increasing; ``landmarks`` (M,) str, the 21 names;
- ``uv`` (F, C, M, 2) float32 pixels (OpenCV: the centre of the top-left pixel is (0, 0)), NaN
  where the detector gave nothing; ``confidence`` (F, C, M) float32 in [0, 1], 0 where ``uv`` is
  NaN. Confidences below :data:`CONFIDENCE_THRESHOLD` count as missing (paper Eq. 2);
- optional ``source`` (F, C, M) uint8: :data:`SOURCE_DETECTED`, :data:`SOURCE_REPROJECTED`,
  :data:`SOURCE_INTERPOLATED`, :data:`SOURCE_MISSING` (written by the filters).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rig.errors import ConfigError, FileFormatError, ShapeError
from rig.fileio import atomic_path
from rig.formats.arrays import ArraySpec, read_npz
from rig.names import check_plain_name
from rig.skeleton import STUDIO_LANDMARKS

KEYPOINTS_FORMAT = "studio-keypoints/1"
LANDMARK_NAMES: tuple[str, ...] = tuple(name for name, _ in STUDIO_LANDMARKS)
"""The 21 studio landmarks in OpenPose order (docs/conventions.md)."""
N_LANDMARKS = len(LANDMARK_NAMES)
CONFIDENCE_THRESHOLD = 0.4
"""Detections below this confidence count as missing (paper Eq. 2)."""

SOURCE_DETECTED = 0
SOURCE_REPROJECTED = 1
"""Filled in by projecting the point triangulated from the other views."""
SOURCE_INTERPOLATED = 2
"""Filled in across a short gap of the camera's own track."""
SOURCE_MISSING = 255

#: Left/right landmark pairs (studio indices), grouped by limb; used by the swap fixer.
LIMB_GROUPS: dict[str, tuple[tuple[int, int], ...]] = {
    "arms": ((2, 5), (3, 6), (4, 7)),
    "legs": ((9, 12), (10, 13), (11, 14), (20, 19)),
    "face": ((15, 16), (17, 18)),
}


@dataclass
class Keypoints:
    """2D landmarks of a session: F frames x C cameras x M landmarks.

    Missing detections have ``uv`` NaN and ``confidence`` 0.
    """

    cameras: list[str]
    """Camera names in rig order."""
    frames: np.ndarray
    """(F,) int64 trigger indices, strictly increasing."""
    uv: np.ndarray
    """(F, C, M, 2) float pixels, NaN where missing."""
    confidence: np.ndarray
    """(F, C, M) float in [0, 1]; 0 exactly where missing (a zero confidence makes uv NaN)."""
    detector: str
    """What produced the detections (``mediapipe-pose-full``, ``openpose-body25``, ``truth``)."""
    source: np.ndarray | None = None
    """(F, C, M) uint8 provenance (``SOURCE_*``) or None for raw detections."""
    info: dict[str, Any] = field(default_factory=dict)
    """JSON-serialisable notes: detector settings, filter settings and counts."""

    def __post_init__(self) -> None:
        self.cameras = [str(c) for c in self.cameras]
        self.frames = np.asarray(self.frames, dtype=np.int64)
        # copies: missing entries are normalised in place below
        self.uv = np.array(self.uv, dtype=np.float64)
        self.confidence = np.array(self.confidence, dtype=np.float64)
        F, C = len(self.frames), len(self.cameras)
        if self.frames.ndim != 1:
            raise ShapeError(f"frames must have shape (F,), got {self.frames.shape}")
        if self.uv.shape != (F, C, N_LANDMARKS, 2):
            raise ShapeError(f"uv must have shape ({F}, {C}, {N_LANDMARKS}, 2), got "
                             f"{self.uv.shape}")
        if self.confidence.shape != (F, C, N_LANDMARKS):
            raise ShapeError(f"confidence must have shape ({F}, {C}, {N_LANDMARKS}), got "
                             f"{self.confidence.shape}")
        if self.source is not None:
            self.source = np.asarray(self.source, dtype=np.uint8)
            if self.source.shape != self.confidence.shape:
                raise ShapeError(f"source must have shape {self.confidence.shape}, got "
                                 f"{self.source.shape}")
        if F > 1 and not np.all(np.diff(self.frames) > 0):
            raise ConfigError("keypoint frames must be strictly increasing trigger indices")
        if len(set(self.cameras)) != C:
            raise ConfigError(f"camera names repeat: {self.cameras}")
        for name in self.cameras:  # OpenPose export and the keying write <folder>/<camera>/
            check_plain_name(name, "camera name")
        # one representation of "missing": NaN uv and confidence 0
        missing = (~np.all(np.isfinite(self.uv), axis=-1) | ~np.isfinite(self.confidence)
                   | (self.confidence <= 0))
        self.uv[missing] = np.nan
        self.confidence[missing] = 0.0
        self.confidence = np.clip(self.confidence, 0.0, 1.0)

    @property
    def n_frames(self) -> int:
        return len(self.frames)

    def camera_index(self, name: str) -> int:
        try:
            return self.cameras.index(name)
        except ValueError:
            raise ConfigError(f"no camera {name!r} in the keypoints (cameras: "
                              f"{', '.join(self.cameras)})") from None

    def frame_index(self, frame: int) -> int | None:
        """Row of trigger index ``frame`` or None when the file has no such frame."""
        k = int(np.searchsorted(self.frames, frame))
        return k if k < len(self.frames) and self.frames[k] == frame else None

    def confident(self, threshold: float = CONFIDENCE_THRESHOLD) -> np.ndarray:
        """(F, C, M) bool: a detection at or above ``threshold`` (paper Eq. 2)."""
        return (self.confidence >= threshold) & np.all(np.isfinite(self.uv), axis=-1)

    def subset_cameras(self, names: Sequence[str]) -> Keypoints:
        """The keypoints of ``names``, in that order."""
        idx = [self.camera_index(n) for n in names]
        return Keypoints(list(names), self.frames.copy(), self.uv[:, idx], self.confidence[:, idx],
                         self.detector, None if self.source is None else self.source[:, idx],
                         dict(self.info))

    def copy(self) -> Keypoints:
        return Keypoints(list(self.cameras), self.frames.copy(), self.uv.copy(),
                         self.confidence.copy(), self.detector,
                         None if self.source is None else self.source.copy(), dict(self.info))


def apply_mapping(points: np.ndarray, confidence: np.ndarray,
                  table: Sequence[tuple[int, ...]]) -> tuple[np.ndarray, np.ndarray]:
    """Map another skeleton's points onto the 21 studio landmarks.

    Args:
        points: (..., S, 2) source points; confidence: (..., S) source confidences.
        table: M entries of source indices; one index copies the point, two give the midpoint
            with the lower of the two confidences (a midpoint is only as good as its worse end).
    Returns:
        uv (..., M, 2) and confidence (..., M); NaN / 0 where a source point is missing.
    """
    points = np.asarray(points, dtype=np.float64)
    confidence = np.asarray(confidence, dtype=np.float64)
    if points.shape[:-1] != confidence.shape or points.shape[-1] != 2:
        raise ShapeError(f"points (..., S, 2) and confidence (..., S) disagree: {points.shape} "
                         f"vs {confidence.shape}")
    uv = np.stack([points[..., list(src), :].mean(axis=-2) for src in table], axis=-2)
    conf = np.stack([confidence[..., list(src)].min(axis=-1) for src in table], axis=-1)
    bad = ~np.all(np.isfinite(uv), axis=-1) | (conf <= 0)
    uv[bad] = np.nan
    conf[bad] = 0.0
    return uv, conf


def write_keypoints(path: str | Path, kp: Keypoints) -> None:
    """Write ``kp`` to ``path`` (``.npz``) atomically."""
    arrays: dict[str, np.ndarray] = {
        "format": np.array(KEYPOINTS_FORMAT), "detector": np.array(kp.detector),
        "info": np.array(json.dumps(kp.info, sort_keys=True)),
        "cameras": np.array(kp.cameras, dtype=str), "frames": kp.frames.astype(np.int64),
        "landmarks": np.array(LANDMARK_NAMES, dtype=str),
        "uv": kp.uv.astype(np.float32), "confidence": kp.confidence.astype(np.float32),
    }
    if kp.source is not None:
        arrays["source"] = kp.source.astype(np.uint8)
    with atomic_path(path, suffix=".npz") as tmp, open(tmp, "wb") as fh:
        # numpy's stub matches **arrays against allow_pickle
        np.savez(fh, **arrays)  # type: ignore[arg-type]


_TEXT = ArraySpec((), kind="U")
_ARRAYS = {"format": _TEXT, "cameras": ArraySpec((None,), kind="U"),
           "frames": ArraySpec((None,), kind="iu"),
           "landmarks": ArraySpec((N_LANDMARKS,), kind="U"),
           "uv": ArraySpec((None, None, N_LANDMARKS, 2), kind="f"),
           "confidence": ArraySpec((None, None, N_LANDMARKS), kind="f")}
_OPTIONAL = {"detector": _TEXT, "info": _TEXT,
             "source": ArraySpec((None, None, N_LANDMARKS), kind="u")}


def read_keypoints(path: str | Path) -> Keypoints:
    """Read a ``keypoints.npz``; errors name the file and the field."""
    path = Path(path)
    if not path.exists():
        raise FileFormatError(path, "keypoints file not found (make one with `studio "
                                    "keypoints`)")
    data = read_npz(path, _ARRAYS, _OPTIONAL,
                    expected="keypoints from `studio keypoints`, docs/keypoints.md")
    fmt = str(data["format"])
    if fmt != KEYPOINTS_FORMAT:
        raise FileFormatError(path, f"expected {KEYPOINTS_FORMAT!r}, got {fmt!r}", field="format")
    names = tuple(str(n) for n in data["landmarks"])
    if names != LANDMARK_NAMES:
        raise FileFormatError(path, f"expected the 21 studio landmarks {LANDMARK_NAMES}, "
                                    f"got {names}", field="landmarks")
    try:
        info = json.loads(str(data["info"])) if "info" in data else {}
    except json.JSONDecodeError as err:
        raise FileFormatError(path, f"not JSON: {err}", field="info") from None
    if not isinstance(info, dict):
        raise FileFormatError(path, "expected a JSON object", field="info")
    try:
        return Keypoints(
            cameras=[str(c) for c in data["cameras"]], frames=data["frames"],
            uv=data["uv"], confidence=data["confidence"],
            detector=str(data["detector"]) if "detector" in data else "unknown",
            source=data.get("source"), info=info)
    except (ShapeError, ConfigError) as err:
        raise FileFormatError(path, str(err)) from None
