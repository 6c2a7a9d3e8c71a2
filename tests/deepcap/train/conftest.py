"""Training fixtures: the small simulated session as a training set, and a tiny config."""

from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np
import pytest

from deepcap.networks.backbone import NetworkConfig
from deepcap.train.config import DefNetTraining, PoseNetTraining, PoseStageConfig, small_profile


def tiny_config(**overrides):
    """The small profile cut to a few steps of a ResNet-18 at 32 px: every phase runs, in
    seconds."""
    net = NetworkConfig(backbone="resnet18", input_size_px=32, norm="group")
    cfg = dataclasses.replace(
        small_profile(), posenet_network=net, defnet_network=dataclasses.replace(net),
        posenet=PoseNetTraining(stages=[
            PoseStageConfig(4, 1e-3, 0.01, [[0.0, 1.0], [1 / 3, 0.1], [0.5, 0.0]]),
            PoseStageConfig(2, 2e-4, 1e-4), PoseStageConfig(2, 1e-4, 1e-5)], batch_size=4),
        defnet=DefNetTraining(iterations=3, batch_size=2, learning_rate=1e-4),
        validation_every=100, checkpoint_every=3, log_every=1, image_every=100,
        validation_samples=4, workers=0)
    return dataclasses.replace(cfg, **overrides)


@pytest.fixture(scope="session")
def train_dataset(tmp_path_factory) -> Path:
    """The small session (4 cameras x 6 frames, 256 px) as a training set: truth keypoints
    with 1 px noise, the simulator's masks (this builds the test's input; no command reads
    the truth)."""
    from capture.dataset.build import DatasetConfig, build_dataset
    from capture.keypoints.format import write_keypoints
    from capture.keypoints.truth import TruthNoise, truth_detector
    from rig.formats.studio import read_calibration
    from tests.capture.keypoints.simsession import small_session

    session = small_session(tmp_path_factory)
    kp = truth_detector(session, TruthNoise(noise_px=1.0, confidence_range=(0.8, 1.0)),
                        rng=np.random.default_rng(0))
    root = tmp_path_factory.mktemp("train")
    write_keypoints(root / "kp.npz", kp)
    out = root / "dataset"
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
