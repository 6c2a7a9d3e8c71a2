"""``studio track`` end to end on the small simulated session turned into a training set
(``train_dataset`` and ``truth_motion`` of tests/deepcap/conftest.py): the result files, the
metrics against the simulator's truth (only with ``--truth``), resuming, and bad input."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from deepcap.track.mvbl import TrackConfig
from deepcap.track.run import TrackJob, run_tracking
from rig.cli.main import main
from rig.errors import ConfigError
from rig.formats.yamlio import load_yaml
from tests.capture.keypoints.simsession import small_session
from tests.crashkill import compare_trees

FAST = TrackConfig(first_iterations=60, iterations=20, init_3d_iterations=300,
                   refit_3d_iterations=60)
"""Few iterations: the small session's 4 cameras x 6 frames run in seconds."""
GLE_MM = 15.0
"""Root error allowed with 1 px keypoint noise in 4 cameras of 256 px (1 px is about 1.5 cm at
3.6 m with this focal length; the hips and torso average it down)."""
MPJPE_MM = 25.0
"""Procrustes joint error allowed in the same setting (limbs seen by 4 low-resolution views)."""


def test_track_command_writes_the_result_and_metrics(train_dataset, truth_motion, tmp_path,
                                                     capsys):
    out = tmp_path / "result"
    code = main(["track", str(train_dataset), "-o", str(out), "--frames", "0:3",
                 "--iterations", "20", "--first-iterations", "60", "--device", "cpu",
                 "--truth", str(truth_motion)])
    assert code == 0, capsys.readouterr().err
    manifest = load_yaml(out / "track.yaml")
    assert manifest["format"] == "studio-track/1" and manifest["counts"]["frames"] == 3
    with np.load(out / "track.npz") as z:
        assert z["frames"].tolist() == [0, 1, 2]
        assert z["joints"].shape == (3, 23, 3) and z["vertices"].shape[0] == 3
        assert np.isfinite(z["vertices"]).all()
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["GLE_mm"] < GLE_MM and metrics["MPJPE_mm"] < MPJPE_MM, metrics
    assert "GLE" in capsys.readouterr().out
    assert not (out / ".partial.npz").exists()
    # a finished result is not overwritten without --force
    assert main(["track", str(train_dataset), "-o", str(out)]) == 2
    assert "--force" in capsys.readouterr().err


def test_an_interrupted_run_resumes_where_it_stopped(train_dataset, tmp_path):
    out = tmp_path / "resumed"
    job = TrackJob(train_dataset, out, frames=(0, 4), checkpoint_every=1)
    seen = []

    def stop_after_two(done, total, pose):
        seen.append(done)
        if done == 2:
            raise KeyboardInterrupt

    with pytest.raises(KeyboardInterrupt):
        run_tracking(job, FAST, stop_after_two)
    assert (out / ".partial.npz").is_file() and not (out / "track.yaml").exists()
    starts = []
    run_tracking(job, FAST, lambda d, n, p: starts.append(d) if p is None else None)
    assert starts == [2]  # two frames came from the checkpoint
    ref = run_tracking(TrackJob(train_dataset, tmp_path / "straight", frames=(0, 4)), FAST)
    with np.load(out / "track.npz") as a, np.load(tmp_path / "straight" / "track.npz") as b:
        assert np.array_equal(a["frames"], b["frames"])
        # the resumed run warm-starts frame 2 from the checkpoint's float64 copy of frame 1
        assert np.abs(a["joints"] - b["joints"]).max() < 1e-4
    assert ref["counts"]["frames"] == 4
    # no --truth: no metrics (the dataset's session has a truth, but it is not looked up)
    assert ref["metrics"] is None and ref["truth"] is None
    assert not (tmp_path / "straight" / "metrics.json").exists()


def test_bad_inputs_are_clear_errors(train_dataset, tmp_path, tmp_path_factory):
    session = small_session(tmp_path_factory)
    with pytest.raises(ConfigError, match="studio dataset"):
        run_tracking(TrackJob(session, tmp_path / "r"))
    with pytest.raises(ConfigError, match="no frame in the range"):
        run_tracking(TrackJob(train_dataset, tmp_path / "r", frames=(100, 200)))
    broken = tmp_path / "ds"
    shutil.copytree(train_dataset, broken)
    shutil.rmtree(broken / "subject")
    with pytest.raises(ConfigError, match="--subject"):
        run_tracking(TrackJob(broken, tmp_path / "r"))
    assert main(["track", str(train_dataset), "-o", str(tmp_path / "r"), "--frames", "x"]) == 2
    assert not (tmp_path / "r" / "track.yaml").exists()


@pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
@pytest.mark.gpu
def test_cuda_matches_the_cpu(train_dataset, truth_motion, tmp_path):
    cpu = run_tracking(TrackJob(train_dataset, tmp_path / "cpu", truth=truth_motion,
                                frames=(0, 2)), FAST)
    gpu = run_tracking(TrackJob(train_dataset, tmp_path / "gpu", truth=truth_motion,
                                frames=(0, 2), device="cuda"), FAST)
    assert abs(cpu["metrics"]["GLE_mm"] - gpu["metrics"]["GLE_mm"]) < 1.0


class _Killed(BaseException):
    """Stands for SIGKILL: nothing in the command catches it."""


def test_killed_after_its_result_before_removing_the_partial_files(train_dataset, tmp_path,
                                                                  monkeypatch, capsys):
    """A kill between ``track.yaml`` and the removal of ``.partial.*`` (tests/
    test_rerun_equality.py kills the command there): the rerun removes the leftovers and leaves
    the folder an uninterrupted run leaves; other settings are still refused."""
    argv = ["track", str(train_dataset), "--frames", "0:2", "--iterations", "3",
            "--first-iterations", "5", "--device", "cpu"]
    straight, out = tmp_path / "straight", tmp_path / "killed"
    assert main([*argv, "-o", str(straight)]) == 0, capsys.readouterr().err
    real = Path.unlink
    for stop_at in (".partial.npz", ".partial.json"):
        shutil.rmtree(out, ignore_errors=True)

        def killed(path, *a, stop_at=stop_at, **k):
            if path.name == stop_at:
                raise _Killed  # the process dies here
            return real(path, *a, **k)

        monkeypatch.setattr(Path, "unlink", killed)
        with pytest.raises(_Killed):
            main([*argv, "-o", str(out)])
        monkeypatch.setattr(Path, "unlink", real)
        assert (out / "track.yaml").is_file() and (out / ".partial.json").is_file()
        assert main([*argv, "-o", str(out), "--iterations", "4"]) == 2  # not this run's
        assert "already holds a tracking result" in capsys.readouterr().err
        assert main([*argv, "-o", str(out)]) == 0, capsys.readouterr().err
        diffs = compare_trees(out, straight, volatile={
            "track.npz": ("seconds",), "track.yaml": ("residuals.seconds_per_frame",)})
        assert not diffs, (stop_at, diffs)
        # finished and clean: the next rerun refuses as before
        assert main([*argv, "-o", str(out)]) == 2
        assert "--force" in capsys.readouterr().err
