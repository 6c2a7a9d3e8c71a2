"""``candidates.npz`` (every person a detector found): written and read back exactly, and re-used
by the MediaPipe path only for the same cameras, frames and settings."""

from __future__ import annotations

import numpy as np
import pytest

from capture.keypoints.candidates import read_candidates, write_candidates
from capture.keypoints.mediapipe_detector import _cached_people
from rig.errors import FileFormatError


def _people(rng, F=3, C=2):
    return [[(rng.normal(size=(k, 21, 2)), rng.random((k, 21)))
             for k in rng.integers(0, 4, size=C)] for _ in range(F)]


def test_round_trip(tmp_path) -> None:
    rng = np.random.default_rng(0)
    people = _people(rng)
    people[1][0][0][0, 3] = np.nan  # a missing landmark stays missing
    path = tmp_path / "c.npz"
    write_candidates(path, ["a", "b"], np.array([4, 5, 7]), people, {"x": 1})
    cams, frames, back, settings = read_candidates(path)
    assert cams == ["a", "b"] and frames.tolist() == [4, 5, 7] and settings == {"x": 1}
    for f in range(3):
        for c in range(2):
            np.testing.assert_allclose(back[f][c][0], people[f][c][0].astype(np.float32))
            np.testing.assert_allclose(back[f][c][1], people[f][c][1].astype(np.float32))


def test_reused_only_when_made_the_same_way(tmp_path) -> None:
    path = tmp_path / "c.npz"
    frames = np.array([0, 1, 2])
    write_candidates(path, ["a", "b"], frames, _people(np.random.default_rng(1)), {"x": 1})
    assert _cached_people(path, ["a", "b"], frames, {"x": 1}) is not None
    assert _cached_people(path, ["b", "a"], frames, {"x": 1}) is None
    assert _cached_people(path, ["a", "b"], frames + 1, {"x": 1}) is None
    assert _cached_people(path, ["a", "b"], frames, {"x": 2}) is None
    assert _cached_people(tmp_path / "none.npz", ["a", "b"], frames, {"x": 1}) is None


def test_not_a_candidates_file(tmp_path) -> None:
    path = tmp_path / "c.npz"
    np.savez(path, format=np.array("something-else"))
    with pytest.raises(FileFormatError, match="studio-candidates/1"):
        read_candidates(path)
