"""Fuzzing the keypoints reader (rig.formats.keypoints.read_keypoints, tests/fuzzing.py):
keypoint files broken byte-wise, with arrays of the wrong dtype and shape, missing and extra
arrays, hostile camera names and texts. Reading gives keypoints or one one-line error."""

from __future__ import annotations

import functools
import io
import json
from pathlib import Path

import numpy as np
import pytest
from hypothesis import strategies as st

from rig.formats.keypoints import N_LANDMARKS, Keypoints, read_keypoints, write_keypoints
from tests.fuzzing import HOSTILE_NAMES, broken_bytes, case_folder, hostile_text, run_reader, tiers

NAMES = ("format", "detector", "info", "cameras", "frames", "landmarks", "uv", "confidence",
         "source")


@functools.cache
def _valid(tmp: Path) -> tuple[bytes, dict[str, np.ndarray]]:
    """A real keypoints file (3 frames x 2 cameras, some missing) and its arrays."""
    rng = np.random.default_rng(3)
    uv = rng.uniform(0, 100, (3, 2, N_LANDMARKS, 2))
    conf = rng.uniform(0, 1, (3, 2, N_LANDMARKS))
    kp = Keypoints(["cam00", "cam01"], [0, 1, 5], uv, conf, "truth",
                   source=np.zeros((3, 2, N_LANDMARKS), np.uint8), info={"noise_px": 1.0})
    write_keypoints(tmp / "kp.npz", kp)
    with np.load(tmp / "kp.npz") as z:
        return (tmp / "kp.npz").read_bytes(), {k: z[k] for k in z.files}


def wrong_arrays() -> st.SearchStrategy[np.ndarray]:
    dtype = st.sampled_from([np.float64, np.float32, np.float16, np.int64, np.uint8, np.bool_,
                             np.complex64, "<U5", "|S3"])
    shape = st.one_of(st.lists(st.integers(0, 4), max_size=5).map(tuple),
                      st.sampled_from([(3, 2, N_LANDMARKS, 2), (3, 2, N_LANDMARKS), (2,), (3,),
                                       (N_LANDMARKS,), (), (3, 3, N_LANDMARKS)]))
    fill = st.one_of(st.floats(allow_nan=True), st.integers(-5, 2**40), hostile_text())

    def make(t):
        dt, shp, v = t
        try:
            with np.errstate(all="ignore"):
                return np.full(shp, v).astype(dt)
        except (ValueError, OverflowError, TypeError):
            return np.zeros(shp, dtype=dt)
    return st.tuples(dtype, shape, fill).map(make)


@st.composite
def keypoint_cases(draw, valid: tuple[bytes, dict[str, np.ndarray]]) -> bytes:
    data, arrays = valid
    if draw(st.booleans()):
        return draw(broken_bytes(data, (30, len(data) - 22)))
    a = dict(arrays)
    for _ in range(draw(st.integers(1, 3))):
        name = draw(st.sampled_from(NAMES + ("extra", "../up", "/abs")))
        op = draw(st.sampled_from(["drop", "wrong", "text", "names", "frames"]))
        if op == "drop":
            a.pop(name, None)
        elif op == "wrong":
            a[name] = draw(wrong_arrays())
        elif op == "text":
            a[name] = np.array(draw(st.one_of(hostile_text(), st.sampled_from(
                ["studio-keypoints/1", "studio-keypoints/2", "{}", "[1, 2]", "{\"a\": ",
                 json.dumps({"x": [1e308, None]})]))))
        elif op == "names":
            a["cameras"] = np.array(draw(st.lists(st.sampled_from(HOSTILE_NAMES + ["cam00"]),
                                                  min_size=0, max_size=3)), dtype=str)
        else:
            a["frames"] = np.array(draw(st.lists(st.integers(-2**63, 2**63 - 1), max_size=4)),
                                   dtype=np.int64)
    buf = io.BytesIO()
    np.savez(buf, **a)
    return buf.getvalue()


def _check(root: Path, data: bytes) -> None:
    with case_folder(root) as folder:
        path = folder / "kp.npz"
        path.write_bytes(data)
        got: list[Keypoints] = []
        msg = run_reader(lambda: got.append(read_keypoints(path)))
        if msg is not None:
            assert str(path) in msg, msg
            return
        kp = got[0]
        F, C = len(kp.frames), len(kp.cameras)
        assert kp.uv.shape == (F, C, N_LANDMARKS, 2) and kp.confidence.shape == (F, C, N_LANDMARKS)


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz_keypoints")


@pytest.fixture(scope="module")
def valid(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz_keypoints_valid")


def fuzz_keypoints(root, valid, data):
    _check(root, data.draw(keypoint_cases(_valid(valid)), label="file"))


test_fuzz_keypoints, test_fuzz_keypoints_slow = tiers(fuzz_keypoints, data=st.data())


def test_truncation_at_every_length(root, valid):
    data, _ = _valid(valid)
    with case_folder(root) as folder:
        path = folder / "kp.npz"
        for n in range(len(data)):
            path.write_bytes(data[:n])
            msg = run_reader(lambda: read_keypoints(path))
            assert msg is not None and str(path) in msg, (n, msg)
