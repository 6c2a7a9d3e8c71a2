"""The small simulated sessions the keying tests share (rendered once per test process under
pytest's base temporary folder; the same seed gives the same bytes)."""

from __future__ import annotations

from dataclasses import replace
from pathlib import Path

from rig.sim.subject.subject import SimSubjectConfig
from rig.sim.synthetic_session import SimSessionConfig, simulate_session

#: 3 cameras x 6 frames at 384 px with raw Bayer frames too: the subject is about 300 px tall;
#: the dance motion holds the arms away from the body (detached hands in some views)
SMALL = SimSessionConfig(n_cameras=3, n_frames=6, motion="dance", image_size=(384, 384),
                         subject=SimSubjectConfig(n_vertices=3000, texture_size_px=512),
                         graph_nodes=100, bayer=True)
#: the same studio with motion blur (4 sub-frames per exposure)
BLUR = replace(SMALL, n_cameras=2, n_frames=4, bayer=False, motion_blur=True)
#: the studio's own resolution, for the slow tier
FULL = replace(SMALL, n_cameras=4, n_frames=6, image_size=(1024, 1024), bayer=False,
               subject=SimSubjectConfig())
SEED = 21


def render(tmp_path_factory, name: str, config: SimSessionConfig) -> Path:
    out = tmp_path_factory.getbasetemp() / f"keying_{name}"
    if not (out / "ground_truth" / "landmarks2d.npz").is_file():
        simulate_session(out, config, seed=SEED, workers=2, progress=False, overwrite=True)
    return out
