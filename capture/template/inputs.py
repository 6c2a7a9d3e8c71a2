"""The T-pose set's masks and 2-D keypoints when the user gives none: made by the suite's own
stages, never taken from the simulator's ``ground_truth/`` (that is for scoring only).

- masks: the keying library of ``studio key`` (:func:`capture.keying.cli.run_key`), with the
  set's background plates (``TPOSE/background/<camera>/``) when it has them, else a background
  estimated from the photos;
- keypoints: the MediaPipe detector of ``studio keypoints``, every photo detected on its own
  (``static_image_mode``: a T-pose set has one frame, nothing to track), then the multi-view
  filters with the given calibration (left/right swaps, outliers, missing views re-projected);
  no temporal filter (one frame).

Both are written to ``<SUBJECT>_inputs/`` beside the subject folder (``masks/<camera>/000000.png``
and ``keypoints.npz``, the files ``studio key`` and ``studio keypoints`` write), so a run can be
inspected and repeated with ``--masks`` and ``--keypoints``.
"""

from __future__ import annotations

import shutil
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rig.errors import ConfigError, FileFormatError, StudioError


@dataclass
class TemplateInputs:
    """The masks and keypoints a build uses, and where each came from."""

    masks_dir: Path
    keypoints: Path
    masks_source: str
    """``given`` or what made them (``keyed (studio key)``)."""
    keypoints_source: str
    """``given`` or what made them (``detected (studio keypoints --detector mediapipe)``)."""


def inputs_dir(subject_dir: str | Path) -> Path:
    """``<SUBJECT>_inputs``: where :func:`prepare_inputs` writes what it makes."""
    subject_dir = Path(subject_dir)
    return subject_dir.with_name(subject_dir.name + "_inputs")


def key_photos(tpose_dir: str | Path, masks_dir: str | Path, *, workers: int = 1) -> Path:
    """Key the green screen of a T-pose set into ``masks_dir/<camera>/<frame>.png``."""
    from capture.keying.cli import run_key

    summary = run_key(tpose_dir, masks_dir, workers=workers, progress=False)
    if summary.corrupt:
        c = summary.corrupt[0]
        raise FileFormatError(Path(tpose_dir) / c["camera"] / c["frame"],
                              f"cannot key this photo ({c['error']})", camera=c["camera"])
    return Path(masks_dir)


def detect_keypoints(tpose_dir: str | Path, calibration: str | Path, out: str | Path, *,
                     frame: int = 0, workers: int = 1) -> Path:
    """MediaPipe keypoints of one frame of a T-pose set, multi-view filtered, into ``out``."""
    from capture.keypoints.filtering import FilterConfig, filter_keypoints
    from capture.keypoints.mediapipe_detector import MediapipeConfig, mediapipe_keypoints
    from rig.formats.frames import check_image_sizes, open_frames
    from rig.formats.keypoints import write_keypoints
    from rig.formats.studio import read_calibration

    rig = read_calibration(calibration)
    src = open_frames(tpose_dir)
    try:
        check_image_sizes(src, rig, calibration)
        cameras = [c for c in rig.names if c in src.cameras]
        if frame not in set(int(f) for f in src.frames()):
            raise FileFormatError(Path(tpose_dir), f"no photos of frame {frame}")
    finally:
        src.close()
    if len(cameras) < 2:
        raise ConfigError(f"{tpose_dir}: fewer than two of its cameras are in {calibration}")
    try:
        raw = mediapipe_keypoints(tpose_dir, cameras, np.array([frame]),
                                  MediapipeConfig(static_image_mode=True), workers=workers,
                                  progress=False)
    except StudioError as err:
        raise StudioError(f"detecting the T-pose keypoints: {err}; or pass --keypoints "
                          "(from `studio keypoints`)") from None
    filtered, _ = filter_keypoints(raw, rig, FilterConfig(temporal="none", multiview=True))
    write_keypoints(out, filtered)
    return Path(out)


def prepare_inputs(tpose_dir: str | Path, calibration: str | Path, subject_dir: str | Path, *,
                   masks_dir: str | Path | None = None, keypoints: str | Path | None = None,
                   overwrite: bool = False, frame: int = 0, workers: int = 1,
                   log: Callable[[str], None] | None = None) -> TemplateInputs:
    """The given masks and keypoints, the missing ones made (module docstring).

    Raises:
        ConfigError: ``subject_dir`` or the inputs folder exists and ``overwrite`` is false.
    """
    say = log or (lambda _msg: None)
    tpose_dir, subject_dir = Path(tpose_dir), Path(subject_dir)
    if subject_dir.exists() and not overwrite:
        raise ConfigError(f"{subject_dir} already exists (use --force to replace it)")
    made = inputs_dir(subject_dir)
    if masks_dir is None or keypoints is None:
        if made.exists():
            if not overwrite:
                raise ConfigError(f"{made} already exists (use --force to replace it, or pass "
                                  f"--masks {made / 'masks'} --keypoints "
                                  f"{made / 'keypoints.npz'})")
            # keying resumes by skipping existing masks: those of an older set must go
            shutil.rmtree(made)
        made.mkdir(parents=True)
    masks_source = keypoints_source = "given"
    if masks_dir is None:
        masks_dir = key_photos(tpose_dir, made / "masks", workers=workers)
        masks_source = "keyed (studio key)"
        say(f"no --masks: keyed the photos into {masks_dir} (as `studio key {tpose_dir} -o "
            f"{masks_dir}`)")
    if keypoints is None:
        keypoints = detect_keypoints(tpose_dir, calibration, made / "keypoints.npz",
                                     frame=frame, workers=workers)
        keypoints_source = "detected (studio keypoints --detector mediapipe)"
        say(f"no --keypoints: detected them with MediaPipe into {keypoints} (as `studio "
            f"keypoints {tpose_dir} --calibration {calibration} --static --filter none -o "
            f"{keypoints}`)")
    return TemplateInputs(Path(masks_dir), Path(keypoints), masks_source, keypoints_source)
