"""Fixtures of the security checks: the small simulated session, and the pipeline of the training
tests run on it once with each command watched (keypoints -> dataset -> train -> track; the
training set is small: 4 cameras x 6 frames, 32 px crops)."""

from __future__ import annotations

import shutil
from pathlib import Path

import pytest

from rig.cli.main import main
from rig.formats.yamlio import dump_yaml, load_yaml
from tests.security.netwatch import NetWatch


@pytest.fixture(scope="package")
def sim_session(tmp_path_factory) -> Path:
    """The small simulated session of the keypoint, dataset and training tests (rendered once
    per run)."""
    from tests.capture.keypoints.simsession import small_session

    return small_session(tmp_path_factory)


@pytest.fixture(scope="package")
def pipeline(sim_session, tmp_path_factory) -> dict:
    """The folders the watched commands wrote (``root``, ``dataset``, ``model``, ``keypoints``,
    the ``config`` they trained with) and each command's findings (``runs``)."""
    session = sim_session
    gt = session / "ground_truth"
    root = tmp_path_factory.mktemp("security")
    subject = root / "subject"  # a hostile subject name: the model's copy is MODEL/subject
    shutil.copytree(gt / "subject", subject)
    head = load_yaml(subject / "subject.yaml")
    head["name"] = "../../escaped"
    (subject / "subject.yaml").write_text(dump_yaml(head))
    from tests.deepcap.train.conftest import tiny_config

    cfg = tiny_config().to_dict()
    cfg["posenet"]["stages"] = cfg["posenet"]["stages"][:1]
    cfg["posenet"]["stages"][0]["iterations"] = 2
    (root / "tiny.yaml").write_text(dump_yaml(cfg))
    runs: dict[str, list[str]] = {}

    def run(name: str, *argv) -> None:
        with NetWatch() as watch:
            code = main([str(a) for a in argv])
        assert code == 0, (name, code)
        runs[name] = watch.findings

    run("keypoints", "keypoints", session, "-o", root / "kp.npz", "--detector", "truth",
        "--truth", gt / "landmarks2d.npz", "--noise-px", "1")
    run("dataset", "dataset", session, "-o", root / "dataset", "--keypoints", root / "kp.npz",
        "--masks", gt / "masks", "--subject", gt / "subject",
        "--calibration", gt / "calibration.yaml", "--input-size", "32", "--dt-size", "32",
        "--frames-per-shard", "3")
    run("train", "train", root / "dataset", "-o", root / "work" / "model", "--config",
        root / "tiny.yaml", "--stage", "posenet", "--device", "cpu", "--subject", subject)
    run("track", "track", root / "dataset", "-o", root / "track", "--frames", "0:1",
        "--iterations", "2", "--first-iterations", "2", "--device", "cpu")
    return {"root": root, "session": session, "dataset": root / "dataset",
            "model": root / "work" / "model", "config": root / "tiny.yaml",
            "keypoints": root / "kp.npz", "runs": runs}
