"""keypoints.npz: round trip (order-stable, 14 cameras), validation errors, the threshold, the
mapping helper."""

from __future__ import annotations

import numpy as np
import pytest

from rig.errors import ConfigError, FileFormatError, ShapeError
from rig.formats.keypoints import (
    KEYPOINTS_FORMAT,
    LANDMARK_NAMES,
    Keypoints,
    apply_mapping,
    read_keypoints,
    write_keypoints,
)

# cam_10 sorts before cam_2 as a string: the file must keep the given order
CAMERAS = [f"cam_{i}" for i in range(14)]


def _kp(rng: np.random.Generator, F: int = 5) -> Keypoints:
    uv = rng.uniform(0, 1024, (F, 14, 21, 2))
    conf = rng.uniform(0, 1, (F, 14, 21))
    uv[0, 3, 4] = np.nan
    src = rng.integers(0, 3, (F, 14, 21)).astype(np.uint8)
    return Keypoints(CAMERAS, np.arange(F) * 2 + 7, uv, conf, "test", src, {"note": [1, 2]})


def test_round_trip_keeps_order_and_values(tmp_path) -> None:
    kp = _kp(np.random.default_rng(0))
    write_keypoints(tmp_path / "kp.npz", kp)
    got = read_keypoints(tmp_path / "kp.npz")
    assert got.cameras == CAMERAS
    np.testing.assert_array_equal(got.frames, kp.frames)
    # stored as float32: pixels to 1e-4 at 1024 px
    np.testing.assert_allclose(got.uv, kp.uv, atol=1e-4)
    np.testing.assert_allclose(got.confidence, kp.confidence, atol=1e-7)
    np.testing.assert_array_equal(got.source, kp.source)
    assert got.detector == "test" and got.info == {"note": [1, 2]}
    # missing is NaN and confidence 0, on both sides
    assert np.isnan(got.uv[0, 3, 4]).all() and got.confidence[0, 3, 4] == 0
    with np.load(tmp_path / "kp.npz", allow_pickle=False) as d:
        assert str(d["format"]) == KEYPOINTS_FORMAT
        assert tuple(d["landmarks"]) == LANDMARK_NAMES


def test_landmark_names_follow_openpose() -> None:
    assert len(LANDMARK_NAMES) == 21
    assert LANDMARK_NAMES[:3] == ("Nose", "Neck", "RShoulder")
    assert LANDMARK_NAMES[19:] == ("LBigToe", "RBigToe")


def test_read_errors_name_the_field(tmp_path) -> None:
    kp = _kp(np.random.default_rng(1))
    write_keypoints(tmp_path / "kp.npz", kp)
    with np.load(tmp_path / "kp.npz") as d:
        arrays = {k: d[k] for k in d.files}
    bad = dict(arrays, format=np.array("other/1"))
    np.savez(tmp_path / "a.npz", **bad)
    with pytest.raises(FileFormatError, match="format"):
        read_keypoints(tmp_path / "a.npz")
    bad = {k: v for k, v in arrays.items() if k != "uv"}
    np.savez(tmp_path / "b.npz", **bad)
    with pytest.raises(FileFormatError, match="'uv'"):
        read_keypoints(tmp_path / "b.npz")
    bad = dict(arrays, landmarks=arrays["landmarks"][::-1])
    np.savez(tmp_path / "c.npz", **bad)
    with pytest.raises(FileFormatError, match="landmarks"):
        read_keypoints(tmp_path / "c.npz")
    bad = dict(arrays, confidence=arrays["confidence"][:, :3])
    np.savez(tmp_path / "d.npz", **bad)
    with pytest.raises(FileFormatError, match="confidence"):
        read_keypoints(tmp_path / "d.npz")
    with pytest.raises(FileFormatError, match="not found"):
        read_keypoints(tmp_path / "missing.npz")


def test_constructor_checks() -> None:
    with pytest.raises(ShapeError):
        Keypoints(["a"], [0], np.zeros((1, 1, 20, 2)), np.zeros((1, 1, 20)), "x")
    with pytest.raises(ConfigError, match="increasing"):
        Keypoints(["a"], [1, 0], np.zeros((2, 1, 21, 2)), np.zeros((2, 1, 21)), "x")
    with pytest.raises(ConfigError, match="repeat"):
        Keypoints(["a", "a"], [0], np.zeros((1, 2, 21, 2)), np.zeros((1, 2, 21)), "x")


def test_confident_threshold() -> None:
    conf = np.full((1, 1, 21), 0.9)
    conf[0, 0, :3] = (0.39999, 0.4, 0.0)
    kp = Keypoints(["a"], [0], np.zeros((1, 1, 21, 2)), conf, "x")
    ok = kp.confident()
    assert not ok[0, 0, 0] and ok[0, 0, 1] and not ok[0, 0, 2]


def test_apply_mapping_midpoints_take_the_lower_confidence() -> None:
    pts = np.array([[0.0, 0.0], [10.0, 4.0], [np.nan, np.nan]])
    conf = np.array([0.9, 0.5, 0.8])
    uv, c = apply_mapping(pts, conf, [(1,), (0, 1), (0, 2)])
    np.testing.assert_array_equal(uv[0], [10, 4])
    np.testing.assert_array_equal(uv[1], [5, 2])
    assert c[1] == 0.5
    assert np.isnan(uv[2]).all() and c[2] == 0.0
