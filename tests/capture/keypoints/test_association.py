"""Choosing the subject among several people in OpenPose JSON (capture/keypoints/association.py).

The files are made from the simulator's truth: the subject's true 2D landmarks (occluded ones
missing, pixel noise, OpenPose-like confidences near 0.6) plus bystanders, who are the subject's
own 3D landmarks moved elsewhere in the studio (and played in another order) projected through
the same cameras, detected more confidently than the subject; some views miss the subject. The
chosen person must be the subject wherever the subject was detected.
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from capture.keypoints.openpose_json import (
    BODY25_TO_STUDIO,
    BODY25B_TO_STUDIO,
    N_OPENPOSE_POINTS,
    read_openpose_folder,
    write_openpose_folder,
)
from capture.keypoints.truth import read_truth, truth_detector
from rig.cli.main import main
from rig.errors import ConfigError
from rig.formats.keypoints import read_keypoints
from rig.formats.studio import read_calibration
from rig.geometry.projection import project
from tests.capture.keypoints.synthetic import figure_world, synthetic_tracks

#: pixel noise of the simulated detections (OpenPose on a 256 px image: a few pixels)
NOISE_PX = 1.5


def _rows(uv: np.ndarray, conf: np.ndarray, model: str) -> np.ndarray:
    """Studio landmarks (M, 2), (M,) -> (25, 3) OpenPose rows of ``model`` (the inverse of the
    reader's table for the one-to-one landmarks; BODY_25B's neck and mid-hip are midpoints and
    are not written)."""
    table = {"BODY_25": BODY25_TO_STUDIO, "BODY_25B": BODY25B_TO_STUDIO}[model]
    out = np.zeros((N_OPENPOSE_POINTS, 3))
    for m, src in enumerate(table):
        if len(src) == 1 and conf[m] > 0 and np.all(np.isfinite(uv[m])):
            out[src[0]] = (uv[m, 0], uv[m, 1], conf[m])
    return out


def _write(folder: Path, cameras, frames, people, model: str) -> None:
    """people[f][c]: list of (uv (M, 2), conf (M,)) written in that order."""
    for c, name in enumerate(cameras):
        d = folder / f"{name}_json"
        d.mkdir(parents=True, exist_ok=True)
        for i, f in enumerate(frames):
            rows = [_rows(u, w, model) for u, w in people[i][c]]
            data = {"version": 1.3, "people": [
                {"person_id": [-1], "pose_keypoints_2d": r.ravel().tolist()} for r in rows
                if r[:, 2].any()]}
            (d / f"{name}_{int(f):012d}_keypoints.json").write_text(json.dumps(data))


def _project_all(X: np.ndarray, cams) -> np.ndarray:
    """(F, M, 3) -> (F, C, M, 2), NaN outside the image."""
    F, M = X.shape[:2]
    out = np.stack([project(X.reshape(-1, 3), cam).reshape(F, M, 2) for cam in cams], axis=1)
    W = np.array([cam.width for cam in cams])[None, :, None]
    H = np.array([cam.height for cam in cams])[None, :, None]
    inside = ((out[..., 0] >= 0) & (out[..., 1] >= 0) & (out[..., 0] <= W - 1)
              & (out[..., 1] <= H - 1))
    out[~inside] = np.nan
    return out


def _scene(subject_uv, subject_ok, bystanders_uv, rng, *, miss_rate: float,
           n_frames_missing: tuple[int, ...] = ()):
    """Per (frame, camera) the people of a file in a random order, and where the subject is.

    Returns:
        people[f][c] list of (uv, conf); subject_at (F, C) its index in the file (-1: missing).
    """
    F, C, M = subject_ok.shape
    people, subject_at = [], np.full((F, C), -1)
    for f in range(F):
        row = []
        for c in range(C):
            found = []
            if rng.random() >= miss_rate and f not in n_frames_missing:
                ok = subject_ok[f, c]
                u = np.where(ok[:, None], subject_uv[f, c] + rng.normal(0, NOISE_PX, (M, 2)),
                             np.nan)
                found.append(("s", u, np.where(ok, rng.uniform(0.5, 0.7, M), 0.0)))
            for b, buv in enumerate(bystanders_uv):
                ok = np.all(np.isfinite(buv[f, c]), axis=-1)
                if ok.sum() >= 4:
                    u = np.where(ok[:, None], buv[f, c] + rng.normal(0, NOISE_PX, (M, 2)), np.nan)
                    found.append((b, u, np.where(ok, rng.uniform(0.8, 0.95, M), 0.0)))
            order = rng.permutation(len(found))
            found = [found[k] for k in order]
            for k, (who, _, _) in enumerate(found):
                if who == "s":
                    subject_at[f, c] = k
            row.append([(u, w) for _, u, w in found])
        people.append(row)
    return people, subject_at


def _chosen_is_subject(kp, people, subject_at, model: str = "BODY_25", atol: float = 1e-9
                       ) -> tuple[int, int]:
    """(views where the subject was detected and chosen, views where it was detected), compared
    on the landmarks the model's file holds one to one (BODY_25B's neck and mid-hip are read as
    midpoints)."""
    table = {"BODY_25": BODY25_TO_STUDIO, "BODY_25B": BODY25B_TO_STUDIO}[model]
    direct = np.array([len(src) == 1 for src in table])
    good = total = 0
    for f in range(len(people)):
        for c in range(len(people[f])):
            k = subject_at[f, c]
            if k < 0:
                continue
            total += 1
            u, w = people[f][c][k]
            ok = (w > 0) & direct
            good += bool(np.allclose(kp.uv[f, c][ok], u[ok], rtol=0, atol=atol)
                         and np.isnan(kp.uv[f, c][(w == 0) & direct]).all())
    return good, total


def _bystanders_of(X: np.ndarray, offsets) -> list[np.ndarray]:
    """The subject's world landmarks (F, M, 3) moved by each offset and played backwards."""
    return [X[::-1] + np.asarray(o)[None, None] for o in offsets]


@pytest.mark.parametrize("model", ["BODY_25", "BODY_25B"])
def test_subject_chosen_in_a_simulated_session(sim_session, tmp_path, model) -> None:
    rig = read_calibration(sim_session / "ground_truth" / "calibration.yaml")
    truth, visible = read_truth(sim_session)
    X = np.load(sim_session / "ground_truth" / "motion.npz")["landmarks"]  # (F, M, 3)
    # two bystanders a little over a metre away (partly out of the 256 px frames)
    by_uv = [_project_all(B, rig.cameras)
             for B in _bystanders_of(X, [(0.9, 0.6, 0.0), (-0.8, -0.9, 0.0)])]
    ok = visible & np.all(np.isfinite(truth.uv), axis=-1)
    rng = np.random.default_rng(21)
    people, subject_at = _scene(truth.uv, ok, by_uv, rng, miss_rate=0.15)
    _write(tmp_path, rig.names, truth.frames, people, model)
    several = sum(len(people[f][c]) > 1 for f in range(len(people)) for c in range(len(rig)))
    assert several >= len(people) * len(rig) // 2  # the bystanders are in most views

    old = read_openpose_folder(tmp_path, model=model, cameras=rig.names)
    good_old, total = _chosen_is_subject(old, people, subject_at, model)
    assert good_old < 0.5 * total  # the most confident person is mostly a bystander

    kp = read_openpose_folder(tmp_path, model=model, cameras=rig.names, rig=rig)
    good, total = _chosen_is_subject(kp, people, subject_at, model)
    assert (subject_at < 0).any() and total > 0
    assert good == total
    assert kp.info["detector"]["person"] == "associate"
    # where the subject was missed nobody is taken (the bystanders are far from it)
    assert not kp.confident()[subject_at < 0].any()


def test_subject_followed_through_frames_without_it(tmp_path) -> None:
    """14 cameras, 100 frames: a bystander walks past the turning stick figure, 1 m away at the
    closest, more confident everywhere; for 5 frames no camera sees the subject. The subject is
    picked up again after the gap, not the bystander."""
    F = 100
    rig, X, uv = synthetic_tracks(F)
    t = np.linspace(0.0, 1.0, F)[:, None]
    walk = np.concatenate([-2.0 + 4.0 * t, 1.0 + 0.0 * t, 0.0 * t], axis=1)  # x from -2 to 2 m
    B = figure_world(F)[::-1] - figure_world(F)[::-1].mean(axis=1, keepdims=True) * [1, 1, 0]
    B = B + walk[:, None]
    by_uv = [_project_all(B, rig.cameras)]
    ok = np.all(np.isfinite(_project_all(X, rig.cameras)), axis=-1)
    rng = np.random.default_rng(5)
    people, subject_at = _scene(uv, ok, by_uv, rng, miss_rate=0.1,
                                n_frames_missing=(40, 41, 42, 43, 44))
    _write(tmp_path, rig.names, np.arange(F), people, "BODY_25")
    kp = read_openpose_folder(tmp_path, cameras=rig.names, rig=rig)
    good, total = _chosen_is_subject(kp, people, subject_at)
    assert good == total
    assert not kp.confident()[40:45].any()  # the bystander is not taken while the subject is away
    # nor in single views that missed the subject where the bystander overlaps its place
    assert not kp.confident()[subject_at < 0].any()
    old = read_openpose_folder(tmp_path, cameras=rig.names)
    good_old, _ = _chosen_is_subject(old, people, subject_at)
    assert good_old < 0.5 * total
    assert kp.info["detector"]["association"]["not_most_confident"] == total - good_old


def test_single_person_folder_reads_as_before(sim_session, tmp_path) -> None:
    """One person a file (the writer's own output): the same keypoints with or without the
    calibration, equal to what was written; ``associate`` keeps every view of the exact truth."""
    rig = read_calibration(sim_session / "ground_truth" / "calibration.yaml")
    kp = truth_detector(sim_session)
    write_openpose_folder(tmp_path, kp)
    plain = read_openpose_folder(tmp_path, cameras=kp.cameras)
    with_rig = read_openpose_folder(tmp_path, cameras=kp.cameras, rig=rig)
    assert with_rig.info["detector"]["person"] == "most-confident"
    for got in (plain, with_rig):
        np.testing.assert_array_equal(got.uv, kp.uv)
        np.testing.assert_array_equal(got.confidence, kp.confidence)
    forced = read_openpose_folder(tmp_path, cameras=kp.cameras, rig=rig, person="associate")
    views = kp.confident().sum(axis=-1) >= 4  # views with enough landmarks to take part
    np.testing.assert_array_equal(forced.uv[views], kp.uv[views])
    with pytest.raises(ConfigError, match="calibration"):
        read_openpose_folder(tmp_path, person="associate")
    with pytest.raises(ConfigError, match="person must be"):
        read_openpose_folder(tmp_path, person="best")


def test_cli_chooses_the_subject(sim_session, tmp_path, capsys) -> None:
    rig = read_calibration(sim_session / "ground_truth" / "calibration.yaml")
    truth, visible = read_truth(sim_session)
    X = np.load(sim_session / "ground_truth" / "motion.npz")["landmarks"]
    by_uv = [_project_all(X[::-1] + np.array([0.9, 0.6, 0.0]), rig.cameras)]
    ok = visible & np.all(np.isfinite(truth.uv), axis=-1)
    people, subject_at = _scene(truth.uv, ok, by_uv, np.random.default_rng(2), miss_rate=0.0)
    _write(tmp_path / "json", rig.names, truth.frames, people, "BODY_25")
    out = tmp_path / "raw.npz"
    rc = main(["keypoints", str(sim_session), "-o", str(tmp_path / "kp.npz"), "--raw", str(out),
               "--detector", "openpose-json", "--json", str(tmp_path / "json"),
               "--calibration", str(sim_session / "ground_truth" / "calibration.yaml")])
    assert rc == 0, capsys.readouterr().err
    raw = read_keypoints(out)
    good, total = _chosen_is_subject(raw, people, subject_at, atol=1e-3)  # float32 storage
    assert total > 0 and good == total
    err = np.linalg.norm(raw.uv - truth.uv, axis=-1)[raw.confident()]
    assert np.median(err) < 3 * NOISE_PX
    # the old rule on request takes the bystanders; an unknown rule is a one-line error
    rc = main(["keypoints", str(sim_session), "-o", str(tmp_path / "kp.npz"), "--raw", str(out),
               "--detector", "openpose-json", "--json", str(tmp_path / "json"), "--force",
               "--calibration", str(sim_session / "ground_truth" / "calibration.yaml"),
               "--person", "most-confident"])
    assert rc == 0, capsys.readouterr().err
    assert _chosen_is_subject(read_keypoints(out), people, subject_at, atol=1e-3)[0] < total
    rc = main(["keypoints", str(sim_session), "-o", str(tmp_path / "kp.npz"), "--force",
               "--detector", "openpose-json", "--json", str(tmp_path / "json"),
               "--person", "tallest"])
    assert rc == 2 and "person must be" in capsys.readouterr().err
