"""OpenPose JSON (one file per image, ``--write_json``) <-> studio keypoints.

Layout read: ``DIR/<camera>/*.json`` or ``DIR/<camera>_json/*.json`` (Pose2Sim); the frame is
the last run of digits in the file name (``000012_keypoints.json``,
``video_000000000012_keypoints.json``). Each file holds ``people``, each with
``pose_keypoints_2d`` = [x0, y0, c0, x1, ...] for 25 points; a point with c = 0 is missing. When
files hold several people and a calibration is given, the subject is the person the views agree
on, followed in time (:mod:`capture.keypoints.association`); without a calibration, or when no
file holds more than one person, the one with the highest summed confidence is taken. Pixel coordinates are OpenPose's: the centre of the top-left pixel is (0, 0), as
in the suite.

Models (docs/keypoints.md): ``BODY_25`` maps one to one (0-18, 19, 22);
``BODY_25B`` (COCO order plus feet) maps eyes, ears, limbs by name and puts the neck and mid-hip at
the midpoints of the shoulders and hips; BODY_25B's own neck point 17 sits under the chin and is
not used. :func:`write_openpose_folder` writes BODY_25 files, the exact inverse of reading them.
"""

from __future__ import annotations

import json
import re
from collections.abc import Sequence
from pathlib import Path
from typing import TYPE_CHECKING, Any, Literal

import numpy as np

from rig.errors import ConfigError, FileFormatError
from rig.fileio import atomic_write_text
from rig.formats.frames import natural_key
from rig.formats.keypoints import N_LANDMARKS, Keypoints, apply_mapping
from rig.rig import Rig
from rig.skeleton import STUDIO_LANDMARK_BODY25_INDEX

if TYPE_CHECKING:
    from capture.keypoints.association import AssociationConfig

OpenPoseModel = Literal["BODY_25", "BODY_25B"]
N_OPENPOSE_POINTS = 25

BODY25_TO_STUDIO: tuple[tuple[int, ...], ...] = tuple((i,) for i in STUDIO_LANDMARK_BODY25_INDEX)
"""Studio landmark m <- BODY_25 point(s) ``BODY25_TO_STUDIO[m]``."""

BODY25B_TO_STUDIO: tuple[tuple[int, ...], ...] = (
    (0,),       # Nose
    (5, 6),     # Neck = mid shoulders (BODY_25B 17 "UpperNeck" sits under the chin: unused)
    (6,), (8,), (10,),      # RShoulder, RElbow, RWrist
    (5,), (7,), (9,),       # LShoulder, LElbow, LWrist
    (11, 12),   # MidHip = mid hips
    (12,), (14,), (16,),    # RHip, RKnee, RAnkle
    (11,), (13,), (15,),    # LHip, LKnee, LAnkle
    (2,), (1,), (4,), (3,),  # REye, LEye, REar, LEar
    (19,), (22,),           # LBigToe, RBigToe
)
"""Studio landmark m <- BODY_25B point(s); two indices mean the midpoint."""

MAPPINGS: dict[str, tuple[tuple[int, ...], ...]] = {"BODY_25": BODY25_TO_STUDIO,
                                                    "BODY_25B": BODY25B_TO_STUDIO}
_DIGITS = re.compile(r"(\d+)")


def _table(model: str) -> tuple[tuple[int, ...], ...]:
    key = model.upper().replace("-", "_")
    if key not in MAPPINGS:
        raise ConfigError(f"unknown OpenPose model {model!r}; expected BODY_25 or BODY_25B")
    return MAPPINGS[key]


def frame_number(path: Path) -> int:
    """The trigger index in an OpenPose file name: its last run of digits."""
    runs = _DIGITS.findall(path.name.removesuffix(".json"))
    if not runs:
        raise FileFormatError(path, "no frame number in the file name (expected digits, as in "
                                    "000012_keypoints.json)")
    return int(runs[-1])


def read_openpose_people(path: str | Path, model: str = "BODY_25"
                         ) -> tuple[np.ndarray, np.ndarray]:
    """One OpenPose JSON file -> studio landmarks of every person in it, in the file's order.

    Returns:
        uv (K, M, 2) pixels (NaN where missing) and confidence (K, M); K = 0 when the file has
        no people.
    """
    path = Path(path)
    table = _table(model)
    try:
        data = json.loads(path.read_text(encoding="utf-8"))
    except (OSError, UnicodeDecodeError) as err:
        raise FileFormatError(path, f"cannot read: {err}") from None
    except json.JSONDecodeError as err:
        raise FileFormatError(path, f"not JSON: {err}") from None
    people = data.get("people") if isinstance(data, dict) else None
    if not isinstance(people, list):
        raise FileFormatError(path, "expected an object with a 'people' list", field="people")
    all_uv = np.full((len(people), N_LANDMARKS, 2), np.nan)
    all_conf = np.zeros((len(people), N_LANDMARKS))
    for k, person in enumerate(people):
        flat = person.get("pose_keypoints_2d") if isinstance(person, dict) else None
        if not isinstance(flat, list) or len(flat) != 3 * N_OPENPOSE_POINTS:
            raise FileFormatError(path, f"people[{k}]: expected {3 * N_OPENPOSE_POINTS} numbers "
                                        f"(25 points x, y, c), got "
                                        f"{len(flat) if isinstance(flat, list) else type(flat)}",
                                  field="pose_keypoints_2d")
        try:
            pts = np.asarray(flat, dtype=np.float64).reshape(N_OPENPOSE_POINTS, 3)
        except (TypeError, ValueError):
            raise FileFormatError(path, f"people[{k}]: non-numeric keypoints",
                                  field="pose_keypoints_2d") from None
        conf = np.where(np.isfinite(pts[:, 2]), pts[:, 2], 0.0)
        xy = np.where((conf > 0)[:, None], pts[:, :2], np.nan)
        all_uv[k], all_conf[k] = apply_mapping(xy, conf, table)
    return all_uv, all_conf


def most_confident(confidence: np.ndarray) -> int:
    """Index of the person (K, M) with the highest summed confidence (the first of equals);
    -1 when there is nobody."""
    return int(np.argmax(confidence.sum(axis=1))) if len(confidence) else -1


def read_openpose_file(path: str | Path, model: str = "BODY_25"
                       ) -> tuple[np.ndarray, np.ndarray]:
    """One OpenPose JSON file -> studio landmarks of its most confident person.

    Returns:
        uv (M, 2) pixels (NaN where missing) and confidence (M,); all missing when the file has
        no people.
    """
    uv, conf = read_openpose_people(path, model)
    k = most_confident(conf)
    if k < 0:
        return np.full((N_LANDMARKS, 2), np.nan), np.zeros(N_LANDMARKS)
    return uv[k], conf[k]


def _camera_dirs(folder: Path) -> dict[str, Path]:
    dirs = {}
    for d in folder.iterdir():
        if d.is_dir() and any(d.glob("*.json")):
            name = d.name.removesuffix("_json")
            if name in dirs:
                raise FileFormatError(folder, f"two folders for camera {name!r}", camera=name)
            dirs[name] = d
    return dirs


PersonRule = Literal["auto", "most-confident", "associate"]


def read_openpose_folder(folder: str | Path, *, model: str = "BODY_25",
                         cameras: Sequence[str] | None = None,
                         frames: Sequence[int] | None = None, rig: Rig | None = None,
                         person: PersonRule = "auto",
                         association: AssociationConfig | None = None) -> Keypoints:
    """OpenPose JSON output of every camera -> :class:`Keypoints`.

    Args:
        folder: holds one sub-folder per camera (``<camera>`` or ``<camera>_json``).
        model: ``BODY_25`` or ``BODY_25B`` (the file does not say which).
        cameras: camera order (the calibration's); default: the folders, cam2 before cam10.
        frames: the trigger indices to fill; default: every frame any camera has.
        rig: the calibration of these images; needed to choose the subject among several people
            (:mod:`capture.keypoints.association`).
        person: which person of a file is the subject. ``most-confident``: the highest summed
            confidence; ``associate``: agreement across views and in time (needs ``rig``);
            ``auto``: ``associate`` when ``rig`` is given and some file holds several people,
            else ``most-confident`` (so a single-person folder reads as it always did).
    """
    folder = Path(folder)
    if person not in ("auto", "most-confident", "associate"):
        raise ConfigError(f"person must be auto, most-confident or associate, got {person!r}")
    if person == "associate" and rig is None:
        raise ConfigError("choosing the subject by agreement across views needs the calibration "
                          "(pass --calibration)")
    if not folder.is_dir():
        raise FileFormatError(folder, "OpenPose JSON folder not found")
    dirs = _camera_dirs(folder)
    if not dirs:
        raise FileFormatError(folder, "no camera sub-folders with .json files (expected "
                                      "DIR/<camera>/*.json or DIR/<camera>_json/*.json)")
    names = list(cameras) if cameras is not None else sorted(dirs, key=natural_key)
    missing = [n for n in names if n not in dirs]
    if missing:
        raise FileFormatError(folder, f"no JSON folder for camera(s) {', '.join(missing)} "
                                      f"(found {', '.join(sorted(dirs, key=natural_key))})")
    files: dict[str, dict[int, Path]] = {}
    for name in names:
        per: dict[int, Path] = {}
        for p in dirs[name].glob("*.json"):
            f = frame_number(p)
            if f in per:
                raise FileFormatError(p, f"frame {f} also in {per[f].name}", camera=name)
            per[f] = p
        files[name] = per
    all_frames = (np.asarray(sorted(frames), dtype=np.int64) if frames is not None else
                  np.array(sorted(set().union(*[set(v) for v in files.values()])), dtype=np.int64))
    F, C = len(all_frames), len(names)
    row = {int(f): i for i, f in enumerate(all_frames)}
    empty = (np.zeros((0, N_LANDMARKS, 2)), np.zeros((0, N_LANDMARKS)))
    people = [[empty] * C for _ in range(F)]
    for c, name in enumerate(names):
        for f, p in files[name].items():
            if f in row:
                people[row[f]][c] = read_openpose_people(p, model)
    from capture.keypoints.association import select_subject

    uv, conf, rule, report = select_subject(people, names, all_frames, rig, person, association,
                                            source=str(folder))
    key = model.upper().replace("-", "_")
    info: dict[str, Any] = {"detector": {"name": "openpose-json", "model": key,
                                         "folder": str(folder), "person": rule}}
    if report is not None:
        info["detector"]["association"] = report.to_dict()
    return Keypoints(names, all_frames, uv, conf, f"openpose-{key.lower().replace('_', '')}",
                     info=info)


def studio_to_body25(uv: np.ndarray, confidence: np.ndarray) -> np.ndarray:
    """(M, 2), (M,) studio landmarks -> (25, 3) BODY_25 rows x, y, c (zeros where missing)."""
    out = np.zeros((N_OPENPOSE_POINTS, 3))
    ok = np.all(np.isfinite(uv), axis=-1) & (confidence > 0)
    for m, b in enumerate(STUDIO_LANDMARK_BODY25_INDEX):
        if ok[m]:
            out[b] = (uv[m, 0], uv[m, 1], confidence[m])
    return out


def write_openpose_folder(folder: str | Path, kp: Keypoints) -> None:
    """Write ``kp`` as BODY_25 OpenPose JSON: ``folder/<camera>/<frame:012d>_keypoints.json``
    (a frame with no confident point gets an empty ``people`` list)."""
    folder = Path(folder)
    for c, name in enumerate(kp.cameras):
        d = folder / name
        d.mkdir(parents=True, exist_ok=True)
        for i, f in enumerate(kp.frames):
            rows = studio_to_body25(kp.uv[i, c], kp.confidence[i, c])
            people = []
            if rows[:, 2].any():
                people.append({"person_id": [-1],
                               "pose_keypoints_2d": [float(v) for v in rows.ravel()],
                               "face_keypoints_2d": [], "hand_left_keypoints_2d": [],
                               "hand_right_keypoints_2d": []})
            atomic_write_text(d / f"{int(f):012d}_keypoints.json",
                              json.dumps({"version": 1.3, "people": people}))
