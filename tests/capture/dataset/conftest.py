"""Dataset fixtures: the small simulated session and its truth keypoints."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pytest

from capture.keypoints.truth import TruthNoise, truth_detector
from rig.formats.keypoints import write_keypoints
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
