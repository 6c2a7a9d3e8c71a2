"""What ``studio report`` reads from a demo folder: :class:`Demo` (the folder and what the sections
share), the stages' manifests and logs, track and result meshes, a result's camera. Every file is
read through the suite's reader of its format; a file that does not hold what it should raises a
:class:`~rig.errors.FileFormatError` naming it."""

from __future__ import annotations

import html
import json
import os
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rig.cli.report_html import (
    Images,
)
from rig.errors import FileFormatError
from rig.formats.arrays import ArraySpec

CONFIDENCE_THRESHOLD = 0.4
"""Keypoints below this confidence count as missing (paper Eq. 2, docs/keypoints.md)."""


@dataclass
class Demo:
    """The demo folder and what the sections share."""

    path: Path
    truth: Path | None
    page_dir: Path
    """The folder the page is written to (links are relative to it)."""
    stages: dict = field(default_factory=dict)
    """``stages.json``."""
    images: Images = field(default_factory=Images)
    warnings: list[str] = field(default_factory=list)
    heldout_box: tuple | None = None
    """``(image size, crop box)`` of the inference strips, for the export's video frames."""
    _rig: Any = None

    def p(self, *parts: str) -> Path:
        return self.path.joinpath(*parts)

    def shown(self, path: Path) -> str:
        """``path`` as the text shows it: relative to the demo folder where it is inside."""
        try:
            return str(Path(path).resolve().relative_to(self.path.resolve()))
        except ValueError:
            return str(path)

    def href(self, path: Path) -> str:
        """A link to ``path`` from the page (relative, so the two can move together)."""
        return html.escape(Path(os.path.relpath(Path(path).resolve(),
                                                self.page_dir.resolve())).as_posix())

    def rig(self):
        """The estimated calibration (``calibration.yaml``), or None when there is none."""
        if self._rig is None and self.p("calibration.yaml").is_file():
            from rig.formats.studio import read_calibration

            self._rig = read_calibration(self.p("calibration.yaml"))
        return self._rig


def read_mapping(path: Path) -> dict:
    """A JSON (``.json``) or YAML file (safe loaders) that must hold a mapping: the manifests
    and summaries the stages write. FileFormatError naming the file otherwise."""
    if path.suffix == ".json":
        from rig.formats.session import read_json

        data = read_json(path)
    else:
        from rig.formats.yamlio import load_yaml

        data = load_yaml(path)
    if not isinstance(data, dict):
        raise FileFormatError(path, f"expected a mapping, got {type(data).__name__}")
    return data


def read_jsonl(path: Path) -> list[dict]:
    """Records of a JSON-lines log (``train_log.jsonl``); a torn last line is left out."""
    from rig.fileio import read_text

    out = []
    lines = read_text(path).splitlines()
    for i, line in enumerate(lines):
        if not line.strip():
            continue
        try:
            rec = json.loads(line)
        except json.JSONDecodeError:
            if i == len(lines) - 1:
                break  # the run was stopped while writing it
            raise FileFormatError(path, f"line {i + 1} is not JSON") from None
        if isinstance(rec, dict):
            out.append(rec)
    return out


MESH_ARRAYS = {"frames": ArraySpec((None,), kind="iu"),
               "vertices": ArraySpec((None, None, 3), kind="f")}
"""The arrays of a track or result file the strips draw."""


def read_meshes(path: Path, faces: np.ndarray | None = None) -> dict[str, np.ndarray]:
    """``frames`` (F,), ``vertices`` (F, N, 3) and ``faces`` (T, 3) of a ``track.npz`` or
    ``result.npz`` (``faces`` given for a track, whose topology is the subject's)."""
    from rig.formats.arrays import read_npz

    a = read_npz(path, MESH_ARRAYS | ({} if faces is not None else
                                      {"faces": ArraySpec((None, 3), kind="iu")}))
    f = a["faces"] if faces is None else np.asarray(faces)
    n = a["vertices"].shape[1]
    if len(a["frames"]) != len(a["vertices"]) or (f.size and (f.min() < 0 or f.max() >= n)):
        raise FileFormatError(path, f"{len(a['frames'])} frames, {len(a['vertices'])} meshes of "
                                    f"{n} vertices: they do not match each other or the faces",
                              field="vertices")
    a["faces"] = f
    return a


def camera_from_result(path: Path, manifest: dict):
    """The ``camera`` entry of a ``studio-result/1`` manifest (``path``) as a
    :class:`rig.camera.Camera`."""
    from rig.camera import Camera

    cam: Any = manifest.get("camera")  # a TypeError below when missing
    try:
        return Camera(str(cam["name"]), tuple(cam["image_size"]), np.array(cam["K"], float),
                      np.array(cam.get("dist") or [0.0] * 5, float),
                      np.array(cam["R_cam_world"], float), np.array(cam["t_cam_world"], float))
    except (KeyError, TypeError, ValueError) as err:
        raise FileFormatError(path, f"expected name, image_size, K, dist, R_cam_world and "
                                    f"t_cam_world ({type(err).__name__}: {err})",
                              field="camera") from None


def read_stages(demo_dir: Path) -> dict:
    """``DEMO_DIR/stages.json``; what makes a folder a demo folder."""
    if not demo_dir.is_dir():
        raise FileFormatError(demo_dir, "demo folder not found (the --out folder of `studio "
                                        "demo`)")
    path = demo_dir / "stages.json"
    if not path.is_file():
        raise FileFormatError(demo_dir, "not a `studio demo` output folder: no stages.json "
                                        "(run `studio demo --out DIR` first)")
    st = read_mapping(path)
    if not isinstance(st.get("stages"), list) or not all(isinstance(s, dict)
                                                         for s in st["stages"]):
        raise FileFormatError(path, "expected a list of {stage, argv, seconds, exit_code}",
                              field="stages")
    return st
