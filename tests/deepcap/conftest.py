"""Fixtures of the deepcap tests: one small simulated subject folder per session, the rig."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest
import torch

from rig.geometry.torch_ops import cameras_to_tensors
from tests.deepcap.synthetic import SubjectFixture, make_test_subject, studio_rig


@pytest.fixture(scope="session")
def subject_fixture(tmp_path_factory) -> SubjectFixture:
    """An 800-vertex, 60-node simulated subject written as a subject folder (built once)."""
    return make_test_subject(tmp_path_factory.mktemp("deepcap") / "S1")


@pytest.fixture(scope="session")
def character64(subject_fixture):
    """The test subject read by deepcap's own reader, float64 on the CPU."""
    from deepcap.character import load_character

    return load_character(subject_fixture.folder, dtype=torch.float64)


@pytest.fixture(scope="session")
def rig14():
    """The simulated 14-camera studio."""
    return studio_rig()


@pytest.fixture(scope="session")
def cams64(rig14):
    """rig14 as float64 CameraTensors on the CPU."""
    return cameras_to_tensors(rig14, dtype=torch.float64)


@pytest.fixture(scope="session")
def train_dataset(tmp_path_factory) -> Path:
    """The small session (4 cameras x 6 frames, 256 px) as a training set: truth keypoints
    with 1 px noise, the simulator's masks (this builds the test's input; no command reads
    the truth)."""
    from capture.dataset.build import DatasetConfig, build_dataset
    from capture.keypoints.truth import TruthNoise, truth_detector
    from rig.formats.keypoints import write_keypoints
    from rig.formats.studio import read_calibration
    from tests.capture.keypoints.simsession import small_session

    session = small_session(tmp_path_factory)
    kp = truth_detector(session, TruthNoise(noise_px=1.0, confidence_range=(0.8, 1.0)),
                        rng=np.random.default_rng(0))
    root = tmp_path_factory.mktemp("train")
    write_keypoints(root / "kp.npz", kp)
    out = root / "dataset"
    (root / "session").write_text(str(session))
    build_dataset(session, read_calibration(session / "ground_truth" / "calibration.yaml"), kp,
                  session / "ground_truth" / "masks", session / "ground_truth" / "subject", out,
                  DatasetConfig(frames_per_shard=3), workers=1, progress=False)
    return out


@pytest.fixture(scope="session")
def truth_motion(train_dataset) -> Path:
    """The simulator's true poses of the session (validation metrics only, as --truth)."""
    from rig.formats.yamlio import load_yaml

    src = Path(load_yaml(train_dataset / "dataset.yaml")["source"]["path"])
    return src / "ground_truth" / "motion.npz"


@pytest.fixture(scope="session")
def config_file(tmp_path_factory) -> Path:
    """tiny_config() as a YAML file for ``studio train --config``."""
    from rig.formats.yamlio import dump_yaml
    from tests.deepcap.train.conftest import tiny_config

    f = tmp_path_factory.mktemp("cfg") / "tiny.yaml"
    f.write_text(dump_yaml(tiny_config().to_dict()))
    return f


@pytest.fixture(scope="session")
def trained(train_dataset, truth_motion, config_file, tmp_path_factory) -> Path:
    """A model trained by ``studio train`` with the tiny config (every phase)."""
    from rig.cli.main import main

    out = tmp_path_factory.mktemp("model") / "model"
    code = main(["train", str(train_dataset), "-o", str(out), "--config", str(config_file),
                 "--truth", str(truth_motion), "--device", "cpu"])
    assert code == 0
    return out


@pytest.fixture(scope="session")
def train_session(train_dataset) -> Path:
    """The simulated session the training set was built from (a source for ``studio infer``)."""
    return Path((train_dataset.parent / "session").read_text())


@pytest.fixture(scope="session")
def train_keypoints(train_dataset) -> Path:
    """The keypoints file of the training set's session (truth with 1 px noise)."""
    return train_dataset.parent / "kp.npz"
