"""The projection uncertainty (``calibrate.quality.mrcal_uncertainty``) hands mrcal the solved
problem as it is, not through ``mrcal.cameramodel`` (which serialises it to text and parses it
back on every call): the same numbers, camera by camera."""

from __future__ import annotations

import numpy as np
import pytest

from calibrate import quality
from calibrate.pipeline import CalibrationConfig, calibrate_capture
from rig.boards import read_board

mrcal = pytest.importorskip("mrcal")


def test_uncertainty_is_the_camera_models_exactly(capture512, monkeypatch):
    board = read_board(capture512 / "board.yaml")
    res = calibrate_capture(capture512, board, CalibrationConfig(), workers=1, progress=False)
    fast = quality.assess(res, held_out=False)
    monkeypatch.setattr(quality, "_solved_camera", lambda inputs, icam: mrcal.cameramodel(
        optimization_inputs=inputs, icam_intrinsics=icam))
    models = quality.assess(res, held_out=False)
    a = np.array([(c.uncertainty_px, c.uncertainty_corner_px) for c in fast.cameras])
    b = np.array([(c.uncertainty_px, c.uncertainty_corner_px) for c in models.cameras])
    assert np.all(np.isfinite(a[:, 0])) and np.all(a[:, 0] > 0)
    # (an image corner where the lens model folds back has no uncertainty: NaN in both)
    np.testing.assert_allclose(a, b, rtol=1e-12, atol=0, equal_nan=True)


def test_worker_processes_give_the_same_numbers(capture512, monkeypatch):
    """Large problems spread the cameras over processes: the numbers are the in-process ones."""
    import rig.workers

    board = read_board(capture512 / "board.yaml")
    res = calibrate_capture(capture512, board, CalibrationConfig(), workers=1, progress=False)
    one = quality.assess(res, held_out=False, workers=1)
    monkeypatch.setattr(quality, "PARALLEL_MIN_VIEWS", 0)  # this small capture too
    pools = []
    real_pool = rig.workers.process_pool
    monkeypatch.setattr(rig.workers, "process_pool",
                        lambda n, *a: pools.append(n) or real_pool(n, *a))
    two = quality.assess(res, held_out=False, workers=2)
    assert pools == [2]
    a = np.array([(c.uncertainty_px, c.uncertainty_corner_px) for c in one.cameras])
    b = np.array([(c.uncertainty_px, c.uncertainty_corner_px) for c in two.cameras])
    assert np.all(np.isfinite(a[:, 0]))
    np.testing.assert_array_equal(a, b)
