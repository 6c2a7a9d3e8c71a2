"""Fixtures: one small simulated T-pose set and one subject built from it, per session.

8 cameras at 512 px keep the fast tier fast; the accuracy run at the studio's 14 cameras and
1024 px is marked slow (test_accuracy.py).
"""

from __future__ import annotations

from pathlib import Path

import pytest

SMALL_CAMERAS = 8
SMALL_PX = 512


def simulate_tpose(out: Path, n_cameras: int, px: int, *, seed: int = 0) -> Path:
    from rig.sim.subject.subject import SimSubjectConfig
    from rig.sim.synthetic_session import SimSessionConfig, simulate_session

    cfg = SimSessionConfig(n_cameras=n_cameras, n_frames=1, image_size=(px, px), tpose_set=True,
                           subject=SimSubjectConfig(n_vertices=4000, texture_size_px=1024))
    simulate_session(out, cfg, seed=seed, workers=2, progress=False)
    return out


@pytest.fixture(scope="session")
def tpose_small(tmp_path_factory) -> Path:
    """A simulated T-pose set: 8 cameras, 512 px."""
    return simulate_tpose(tmp_path_factory.mktemp("tpose") / "set", SMALL_CAMERAS, SMALL_PX)


@pytest.fixture(scope="session")
def built_small(tpose_small, tmp_path_factory):
    """``(BuildReport, subject folder)`` built from :func:`tpose_small` (no COLMAP, 2500
    vertices, 200 nodes). The builder's own accuracy: the simulator's exact masks, landmarks and
    clothing labels as inputs (the suite's keyed and detected ones: bench/bench_template.py and
    tests/rig/test_demo_truth.py)."""
    from capture.template.cli import TemplateConfig, build_template

    out = tmp_path_factory.mktemp("subject") / "S"
    cfg = TemplateConfig(n_vertices=2500, graph_nodes=200, texture_px=512, use_colmap=False)
    gt = tpose_small / "ground_truth"
    report = build_template(tpose_small, gt / "calibration.yaml", out, masks_dir=gt / "masks",
                            keypoints=gt / "landmarks2d.npz", labels=gt / "subject", config=cfg)
    return report, out
