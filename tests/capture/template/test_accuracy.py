"""The studio-size accuracy run (14 cameras, 1024 px, COLMAP on): slow."""

from __future__ import annotations

import pytest

# the targets (mean <= 1.5 mm, p95 <= 5 mm), on the suite's own inputs (estimated
# calibration, keyed masks, MediaPipe keypoints): measured 1.26 / 4.10 mm on this subject
# (seed 0, docs/character-builder.md: `python -m bench.bench_template --seed 0`)
MAX_MEAN_MM = 1.5
MAX_P95_MM = 5.0
MAX_JOINT_MEDIAN_MM = 20.0
"""Measured 17.8 mm (seed 0): the skeleton follows MediaPipe's landmarks, whose wrists, hips and
ankles are not the simulator's joints (2.4 mm with the simulator's exact landmarks)."""


@pytest.mark.slow
def test_studio_accuracy(tmp_path):
    from bench.bench_template import main

    result = main(tmp_path, quick=False)
    assert result["template"]["mean_mm"] < MAX_MEAN_MM
    assert result["template"]["p95_mm"] < MAX_P95_MM
    assert result["joint_median_mm"] < MAX_JOINT_MEDIAN_MM
