"""What inference and fine-tuning read per frame of a monocular source: the image, the person's
mask and the 2D keypoints, and the camera.

- Frames: ``rig.formats.frames.open_frames`` (a video file, an image folder, a recorder session
  or a simulated session; ``--camera`` picks one camera of several).
- Keypoints: a ``keypoints.npz`` the user gives (``studio keypoints``), or made here by running
  ``studio keypoints SOURCE --detector mediapipe --no-multiview`` into ``OUT/inputs/``.
- Masks: a folder ``MASKS/<camera>/<frame:06d>.png`` the user gives (``studio key`` or any
  segmentation), or made here with ``studio key SOURCE --cameras CAMERA`` for green-screen
  footage (``--key``), or none: then the crop keeps its background and only the keypoints drive
  the alignment.
- Camera: a calibration (``--calibration``, or the source's own copy) naming the camera; without
  one, a pinhole at the frame's centre with ``fov_deg`` horizontal field of view, placed at the
  world origin (the result says so: its metric scale and placement are up to that guess).

The studio-side stages run as ``studio`` commands in their own processes (deepcap reads the
files they write, never their code).
"""

from __future__ import annotations

import math
import subprocess
import sys
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rig.camera import Camera
from rig.errors import ConfigError, FileFormatError, StudioError
from rig.formats.frames import FrameSource, ImageFolderSource, open_frames
from rig.formats.keypoints import read_keypoints

DEFAULT_FOV_DEG = 60.0
"""Horizontal field of view assumed without a calibration (a typical phone or webcam)."""


@dataclass
class MonocularInputs:
    """One camera's frames and what comes with them."""

    source: FrameSource
    """The frame source (``read_rgb(camera, frame)``)."""
    camera: Camera
    camera_known: bool
    """False: the camera is the field-of-view guess."""
    frames: np.ndarray
    """(F,) frame indices to process."""
    keypoints_uv: np.ndarray
    """(F, M, 2) pixels, NaN where missing."""
    keypoints_confidence: np.ndarray
    """(F, M)."""
    masks: ImageFolderSource | None
    keypoints_file: Path
    masks_folder: Path | None

    def mask(self, frame: int) -> np.ndarray | None:
        """(H, W) bool mask of ``frame`` (None without masks or when the frame has none)."""
        if self.masks is None or not self.masks.has(self.camera.name, frame):
            return None
        return self.masks.read_rgb(self.camera.name, frame)[..., 0] > 127


def _studio(argv: list[str]) -> None:
    """Run one ``studio`` command in its own process; its one-line error becomes ours."""
    run = subprocess.run([sys.executable, "-m", "rig.cli.main", *argv], capture_output=True,
                         text=True, check=False)
    if run.returncode != 0:
        last = (run.stderr.strip().splitlines() or ["(no message)"])[-1]
        raise ConfigError(f"`studio {' '.join(argv[:2])} ...` failed: {last}")


def guessed_camera(name: str, width: int, height: int, fov_deg: float) -> Camera:
    """A distortion-free pinhole at the image centre with ``fov_deg`` horizontal field of view,
    at the world origin looking along +z."""
    if not 1.0 < fov_deg < 179.0:
        raise ConfigError(f"--fov must be in (1, 179) degrees, got {fov_deg}")
    f = 0.5 * width / math.tan(math.radians(fov_deg) / 2)
    K = np.array([[f, 0, (width - 1) / 2], [0, f, (height - 1) / 2], [0, 0, 1]])
    return Camera(name, (width, height), K, np.zeros(5))


def frame_range(frames: np.ndarray, lo: int | None, hi: int | None) -> np.ndarray:
    return frames[(frames >= (lo if lo is not None else frames.min()))
                  & (frames < (hi if hi is not None else frames.max() + 1))]


def open_inputs(source: Path, out: Path, *, camera: str | None = None,
                calibration: Path | None = None, fov_deg: float | None = None,
                keypoints: Path | None = None, masks: Path | None = None, key: bool = False,
                frames: tuple[int | None, int | None] = (None, None)) -> MonocularInputs:
    """Everything a monocular run reads (module docstring); makes the missing keypoints and,
    with ``key``, masks under ``out/inputs/``."""
    if not source.exists():
        raise ConfigError(f"{source}: not found (expected a video file, an image folder or a "
                          f"session)")
    if calibration is not None and fov_deg is not None:
        raise ConfigError("--fov guesses an uncalibrated camera; it cannot go with "
                          "--calibration")
    src = open_frames(source, [camera] if camera else None)
    if len(src.cameras) > 1:
        raise ConfigError(f"{source} has {len(src.cameras)} cameras ({', '.join(src.cameras)}): "
                          f"pick one with --camera")
    name = src.cameras[0]
    all_frames = src.frames()
    sel = frame_range(all_frames, *frames)
    if len(sel) == 0:
        raise ConfigError(f"{source}: no frame in the range {frames[0]}:{frames[1]} (it has "
                          f"{int(all_frames[0])}..{int(all_frames[-1])})")
    first = src.read_rgb(name, int(sel[0]))
    h, w = first.shape[:2]
    cal = calibration or src.calibration_path
    if cal is not None and fov_deg is None:
        from rig.formats.studio import read_calibration

        rig = read_calibration(cal)
        if name not in rig.names:
            raise ConfigError(f"{cal} has no camera {name!r} (cameras: {', '.join(rig.names)})")
        cam = rig[name]
        if tuple(cam.image_size) != (w, h):
            raise ConfigError(f"camera {name!r}: frames are {w}x{h} px, {cal} says "
                              f"{cam.image_size[0]}x{cam.image_size[1]}")
        known = True
    else:
        cam = guessed_camera(name, w, h, fov_deg or DEFAULT_FOV_DEG)
        known = False
    inputs = out / "inputs"
    if keypoints is None:
        keypoints = inputs / "keypoints.npz"
        if not keypoints.is_file():
            inputs.mkdir(parents=True, exist_ok=True)
            argv = ["keypoints", str(source), "--detector", "mediapipe", "--no-multiview",
                    "-o", str(keypoints), "--force"]
            if camera:
                argv += ["--cameras", camera]
            _studio(argv)
    kp = read_keypoints(keypoints)
    if name not in kp.cameras:
        raise FileFormatError(keypoints, f"no keypoints of camera {name!r} (cameras: "
                                         f"{', '.join(kp.cameras)})")
    ci = kp.cameras.index(name)
    row = {int(f): i for i, f in enumerate(kp.frames)}
    M = kp.uv.shape[2]
    uv = np.full((len(sel), M, 2), np.nan)
    conf = np.zeros((len(sel), M))
    for i, f in enumerate(sel):
        r = row.get(int(f))
        if r is not None:
            uv[i], conf[i] = kp.uv[r, ci], kp.confidence[r, ci]
    if key and masks is None:
        masks = inputs / "masks"
        if not (masks / name).is_dir():
            _studio(["key", str(source), "-o", str(masks), "--cameras", name])
    mask_src = None
    if masks is not None:
        try:
            mask_src = ImageFolderSource(masks, [name])
        except StudioError as err:
            raise ConfigError(f"--masks {masks}: {err}") from None
    return MonocularInputs(src, cam, known, sel, uv, conf, mask_src, keypoints, masks)
