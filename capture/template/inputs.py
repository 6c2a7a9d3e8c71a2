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

A T-pose recorded by the studio (a recorder session, or the cameras' videos) is first written
out as a photo set of one frame (:func:`extract_photos`: ``photos/<camera>/<frame:06d>.png``,
with the source's empty-studio plates as ``photos/background/<camera>/``).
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
    """The photos, masks and keypoints a build uses, and where each came from."""

    masks_dir: Path
    keypoints: Path
    masks_source: str
    """``given`` or what made them (``keyed (studio key)``)."""
    keypoints_source: str
    """``given`` or what made them (``detected (studio keypoints --detector mediapipe)``)."""
    photos_dir: Path | None = None
    """The photo set (the T-pose folder itself, or :func:`extract_photos`' folder)."""
    frame: int = 0
    """The frame of the T-pose."""


def is_recorded(path: str | Path) -> bool:
    """Whether a T-pose source is a recorder session or videos rather than a photo set."""
    from rig.formats.frames import is_session, is_video

    return is_session(path) or is_video(path)


def extract_photos(source: str | Path, out: str | Path, frame: int | None = None
                   ) -> tuple[Path, int]:
    """One frame of a recorded T-pose (a session or videos) as a photo set in ``out``:
    ``<camera>/<frame:06d>.png`` for every camera (RGB as :meth:`rig.formats.frames
    .FrameSource.read_rgb` gives it) and the source's plates as ``background/<camera>/``
    (:meth:`capture.keying.cli.SessionSource.plates`, ``VideoFolderSource.plates``).
    ``frame``: a frame every camera has (None: the first such). Returns ``(out, frame)``."""
    from capture.keying.cli import open_source, source_spec
    from rig.fileio import atomic_write_image
    from rig.formats.frames import open_frames

    out = Path(out)
    src = open_frames(source)
    try:
        common = sorted(set.intersection(*[{int(f) for f in src.frames() if src.has(c, int(f))}
                                           for c in src.cameras])) if src.cameras else []
        if frame is None:
            if not common:
                raise FileFormatError(Path(source), "no frame that every camera has")
            frame = common[0]
        elif frame not in common:  # so at least one camera lacks it
            missing = [c for c in src.cameras if not src.has(c, int(frame))]
            raise FileFormatError(Path(source), f"--frame {frame}: not recorded by camera "
                                                f"{', '.join(missing)}")
        for cam in src.cameras:
            rgb = src.read_rgb(cam, int(frame))
            atomic_write_image(out / cam / f"{int(frame):06d}.png",
                               np.ascontiguousarray(rgb[..., ::-1]))
    finally:
        src.close()
    keying = open_source(source_spec(Path(source)))
    for cam in keying.cameras:
        for i, plate in enumerate(keying.plates(cam)):
            # RGB (8 bits, or 16 for a video's plate with its chroma rebuilt) as OpenCV's BGR
            img = plate[..., ::-1] if plate.ndim == 3 else plate
            atomic_write_image(out / "background" / cam / f"{i:06d}.png",
                               np.ascontiguousarray(img))
    return out, int(frame)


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
                   overwrite: bool = False, frame: int | None = None, workers: int = 1,
                   log: Callable[[str], None] | None = None) -> TemplateInputs:
    """The photo set (a recorded T-pose written out as one), the given masks and keypoints,
    the missing ones made (module docstring). ``frame``: the T-pose's frame (None: 0 for a
    photo set, the first frame every camera has for a recording).

    Raises:
        ConfigError: ``subject_dir`` or the inputs folder exists and ``overwrite`` is false.
    """
    say = log or (lambda _msg: None)
    tpose_dir, subject_dir = Path(tpose_dir), Path(subject_dir)
    if subject_dir.exists() and not overwrite:
        raise ConfigError(f"{subject_dir} already exists (use --force to replace it)")
    made = inputs_dir(subject_dir)
    recorded = is_recorded(tpose_dir)
    if masks_dir is None or keypoints is None or recorded:
        if made.exists():
            if not overwrite:
                raise ConfigError(f"{made} already exists (use --force to replace it, or pass "
                                  f"--masks {made / 'masks'} --keypoints "
                                  f"{made / 'keypoints.npz'})")
            # keying resumes by skipping existing masks: those of an older set must go
            shutil.rmtree(made)
        made.mkdir(parents=True)
    if recorded:
        source = tpose_dir
        try:
            tpose_dir, frame = extract_photos(source, made / "photos", frame)
        except StudioError:
            shutil.rmtree(made)  # made above: nothing half-written stays behind
            raise
        say(f"{source} is a recording: its frame {frame} written as photos into {tpose_dir}")
    frame = 0 if frame is None else int(frame)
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
    return TemplateInputs(Path(masks_dir), Path(keypoints), masks_source, keypoints_source,
                          photos_dir=tpose_dir, frame=frame)
