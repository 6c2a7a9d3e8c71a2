"""Calibration fixtures: one small rendered capture shared by the CLI and session-input tests
(rendering it takes about 7 CPU s)."""

from __future__ import annotations

import numpy as np
import pytest

from rig.sim.calibration_capture import CalibrationCaptureConfig, simulate_calibration_capture


def render_capture(root, size: int):
    """6 cameras x 20 board poses at ``size`` px, each pose seen whole by 2-4 cameras (seed 3)."""
    cfg = CalibrationCaptureConfig(n_cameras=6, n_frames=20, image_size=(size, size),
                                   min_cameras_per_pose=2, max_cameras_per_pose=4)
    simulate_calibration_capture(root, cfg, np.random.default_rng(3), workers=1, progress=False)
    return root


@pytest.fixture(scope="session")
def capture512(tmp_path_factory):
    """The 512 px capture folder (read-only for tests: copy it before changing anything)."""
    return render_capture(tmp_path_factory.mktemp("cal") / "capture", 512)
