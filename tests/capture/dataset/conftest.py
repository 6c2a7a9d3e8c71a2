"""Dataset fixtures: the small simulated session, its truth keypoints, and a builder of training
sets from them."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from capture.dataset.build import DatasetConfig, build_dataset
from capture.keypoints.truth import TruthNoise, truth_detector
from rig.formats.keypoints import read_keypoints, write_keypoints
from rig.formats.studio import read_calibration
from tests.capture.keypoints.simsession import small_session


@pytest.fixture(scope="session")
def sim_session(tmp_path_factory) -> Path:
    return small_session(tmp_path_factory)


@pytest.fixture(scope="session")
def sim_keypoints(sim_session, tmp_path_factory) -> Path:
    """Truth keypoints with 1 px noise and confidences in [0.6, 1]."""
    path = tmp_path_factory.getbasetemp() / "small_sim_keypoints.npz"
    if not path.is_file():
        kp = truth_detector(sim_session, TruthNoise(noise_px=1.0, confidence_range=(0.6, 1.0)),
                            rng=np.random.default_rng(0))
        write_keypoints(path, kp)
    return path


@pytest.fixture(scope="session")
def build_truth_dataset(sim_session, sim_keypoints):
    """``build_truth_dataset(out, cfg)``: the small session as a training set at ``out`` (one
    worker), from :func:`sim_keypoints` and the simulator's calibration, masks and subject."""
    def build(out: Path, cfg: DatasetConfig) -> Path:
        gt = sim_session / "ground_truth"
        build_dataset(sim_session, read_calibration(gt / "calibration.yaml"),
                      read_keypoints(sim_keypoints), gt / "masks", gt / "subject", out, cfg,
                      workers=1, progress=False)
        return out
    return build
