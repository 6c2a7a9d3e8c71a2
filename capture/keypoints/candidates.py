"""Every person a detector found, per frame and camera, in one file (``candidates.npz``), so that
the subject can be chosen again (another calibration, other association settings) without
running the detector again.

``studio keypoints --people N --candidates FILE`` writes it after detecting and, when it exists
and was made from the same cameras, frames and detector settings, reads it instead of
detecting (the user path of docs/calibration.md section 8: keypoints, refine the calibration,
keypoints again with the refined one; the detections do not depend on the calibration).

Format ``studio-candidates/1`` (``numpy.load(path, allow_pickle=False)``), P people in all:

| array | shape, dtype | meaning |
|---|---|---|
| ``format`` | () str | ``studio-candidates/1`` |
| ``settings`` | () str | JSON: the detector's settings the people were found with |
| ``cameras`` | (C,) str | camera names, in the order of the detection |
| ``frames`` | (F,) int64 | trigger indices |
| ``frame_index``, ``camera_index`` | (P,) int32 | where each person was found |
| ``uv`` | (P, M, 2) float32 | its 21 landmarks, pixels, NaN where missing |
| ``confidence`` | (P, M) float32 | their confidences |

People keep the detector's order within a view (the order :func:`capture.keypoints.
association.select_subject` reports indices in).
"""

from __future__ import annotations

import json
from collections.abc import Sequence
from pathlib import Path

import numpy as np

from rig.errors import FileFormatError
from rig.fileio import atomic_path
from rig.formats.keypoints import N_LANDMARKS

CANDIDATES_FORMAT = "studio-candidates/1"

#: people[f][c] = (uv (K, M, 2), confidence (K, M))
People = list[list[tuple[np.ndarray, np.ndarray]]]


def write_candidates(path: str | Path, cameras: Sequence[str], frames: np.ndarray,
                     people: Sequence[Sequence[tuple[np.ndarray, np.ndarray]]],
                     settings: dict) -> None:
    """Write ``people[f][c]`` (uv (K, M, 2), confidence (K, M)) to ``path`` atomically."""
    fi, ci, uvs, confs = [], [], [], []
    for f, per_cam in enumerate(people):
        for c, (uv, conf) in enumerate(per_cam):
            for k in range(len(conf)):
                fi.append(f)
                ci.append(c)
                uvs.append(uv[k])
                confs.append(conf[k])
    arrays = {"format": np.array(CANDIDATES_FORMAT),
              "settings": np.array(json.dumps(settings, sort_keys=True)),
              "cameras": np.array(list(cameras), dtype=str),
              "frames": np.asarray(frames, dtype=np.int64),
              "frame_index": np.array(fi, dtype=np.int32),
              "camera_index": np.array(ci, dtype=np.int32),
              "uv": (np.stack(uvs) if uvs else np.zeros((0, N_LANDMARKS, 2))).astype(np.float32),
              "confidence": (np.stack(confs) if confs else np.zeros((0, N_LANDMARKS)))
              .astype(np.float32)}
    with atomic_path(path, suffix=".npz") as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)  # type: ignore[arg-type]  # numpy's stub: **arrays vs allow_pickle


def read_candidates(path: str | Path) -> tuple[list[str], np.ndarray, People, dict]:
    """``(cameras, frames, people, settings)`` of a candidates file; a
    :class:`rig.errors.FileFormatError` naming the file where it is not one."""
    path = Path(path)
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["format"]) != CANDIDATES_FORMAT:
                raise FileFormatError(path, f"not a {CANDIDATES_FORMAT} file (format "
                                            f"{str(z['format'])!r})")
            cameras = [str(c) for c in z["cameras"]]
            frames = z["frames"].astype(np.int64)
            fi, ci = z["frame_index"], z["camera_index"]
            uv, conf = z["uv"].astype(np.float64), z["confidence"].astype(np.float64)
            settings = json.loads(str(z["settings"]))
    except (OSError, KeyError, ValueError) as err:
        raise FileFormatError(path, f"cannot read the candidates ({err}); delete it to detect "
                                    f"again") from None
    F, C = len(frames), len(cameras)
    people: People = []
    for f in range(F):
        row = []
        for c in range(C):
            sel = (fi == f) & (ci == c)
            row.append((uv[sel], conf[sel]))
        people.append(row)
    return cameras, frames, people, settings
