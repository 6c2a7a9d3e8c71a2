"""The studio-size accuracy run (14 cameras, 1024 px, COLMAP on): slow."""

from __future__ import annotations

import pytest

# the targets (mean <= 1.5 mm, p95 <= 5 mm); measured 0.82 / 2.55 mm on this subject
# and 0.86 / 2.71 mm on the subject of seed 1 (docs/character-builder.md)
MAX_MEAN_MM = 1.5
MAX_P95_MM = 5.0
MAX_JOINT_MEDIAN_MM = 8.0
"""Measured 2.4 mm (seed 0) and 2.9 mm (seed 1)."""


@pytest.mark.slow
def test_studio_accuracy(tmp_path):
    from bench.bench_template import main

    result = main(tmp_path, quick=False)
    assert result["template"]["mean_mm"] < MAX_MEAN_MM
    assert result["template"]["p95_mm"] < MAX_P95_MM
    assert result["joint_median_mm"] < MAX_JOINT_MEDIAN_MM
