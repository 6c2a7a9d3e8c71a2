"""Fuzzing the session readers (rig.formats.session, capture.session.verify; tests/fuzzing.py):
a small recorded session whose part manifest has fields deleted, retyped, made huge or given
hostile names, or whose manifest, camera description and frame index are broken byte-wise.
Opening it, reading every frame and verifying it (without repair) give results or one-line
errors, and write nothing."""

from __future__ import annotations

import copy
import functools
import json
import shutil
from pathlib import Path

import pytest
from hypothesis import strategies as st

from capture.session.verify import verify_session
from rig.formats.session import open_session
from tests.capture.session.recorded import write_two_camera_session
from tests.fuzzing import HOSTILE_NAMES, broken_bytes, case_folder, run_reader, tiers, values

MANIFEST = "parts/h/manifest.json"
FILES = (MANIFEST, "cameras/cam00/camera.json", "cameras/cam00/index.bin")


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    return write_two_camera_session(tmp_path_factory.mktemp("fuzz_session") / "s", 3, (6, 8))


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz_session_cases")


@functools.cache
def _originals(session: Path) -> dict[str, bytes]:
    return {rel: (session / rel).read_bytes() for rel in FILES}


@st.composite
def manifest_edits(draw, manifest: dict) -> bytes:
    m = copy.deepcopy(manifest)
    keys = sorted(set(m) | {"frames_written", "frames_expected", "pulses", "stop_reason"})
    for _ in range(draw(st.integers(1, 3))):
        key = draw(st.sampled_from(keys))
        op = draw(st.sampled_from(["delete", "value", "name", "names", "huge"]))
        if op == "delete":
            m.pop(key, None)
        elif op == "value":
            m[key] = draw(values())
        elif op == "name":
            m[key] = draw(st.sampled_from(HOSTILE_NAMES))
        elif op == "names":
            m[draw(st.sampled_from(["cameras", "rig_cameras"]))] = draw(
                st.lists(st.sampled_from(HOSTILE_NAMES + ["cam00", "cam01", "cam02"]),
                         max_size=3))
        else:
            m[key] = draw(st.sampled_from([2**63, 10**30, -1, -2**63]))
    if draw(st.booleans()):
        m["calibration"] = {"file": draw(st.sampled_from(HOSTILE_NAMES))}
    return json.dumps(m).encode()


@st.composite
def session_cases(draw, originals: dict[str, bytes]) -> tuple[str, bytes]:
    rel = draw(st.sampled_from([MANIFEST, MANIFEST, *FILES]))
    if rel == MANIFEST and draw(st.booleans()):
        return rel, draw(manifest_edits(json.loads(originals[MANIFEST])))
    return rel, draw(broken_bytes(originals[rel]))


def _use(path: Path) -> None:
    with open_session(path) as s:
        _ = s.manifest, s.calibration_path, s.diagnostics()
        for cam in s.cameras:
            for _ti, _image in s.iter_frames(cam):
                pass
    verify_session(path).text()


def _check(session: Path, root: Path, case) -> None:
    rel, data = case
    with case_folder(root) as folder:
        copy_ = folder / "s"
        shutil.copytree(session, copy_)
        (copy_ / rel).write_bytes(data)
        msg = run_reader(lambda: _use(copy_))
        if msg is not None:
            assert str(copy_) in msg or "camera" in msg, msg


def fuzz_session_readers(session, root, data):
    _check(session, root, data.draw(session_cases(_originals(session)), label="case"))


test_fuzz_session_readers, test_fuzz_session_readers_slow = tiers(fuzz_session_readers,
                                                                  data=st.data())
