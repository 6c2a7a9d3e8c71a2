"""``simulate_session(rig=...)`` / ``studio sim session --rig``: a take rendered with a given
studio (the truth of a calibration capture), so that one calibration serves every take."""

from __future__ import annotations

import numpy as np

from rig.drivers.simulated.studio_rig import StudioRigConfig, make_studio_rig
from rig.formats.studio import read_calibration, write_calibration
from rig.sim.subject.subject import SimSubjectConfig
from rig.sim.synthetic_session import SimSessionConfig, simulate_session


def test_a_session_renders_with_the_given_rig(tmp_path):
    given = make_studio_rig(StudioRigConfig(n_cameras=3), rng=np.random.default_rng(123))
    out = tmp_path / "take"
    cfg = SimSessionConfig(n_cameras=3, n_frames=1, image_size=(128, 128), output_format="images",
                           subject=SimSubjectConfig(n_vertices=600, texture_size_px=64),
                           graph_nodes=40)
    # workers=2: rendered in spawned processes, no EGL context in the test process (it crashes
    # torch code that runs after it in the same pytest worker)
    simulate_session(out, cfg, seed=5, workers=2, progress=False, rig=given)
    truth = read_calibration(out / "ground_truth" / "calibration.yaml")
    assert truth.names == given.names
    for got, want in zip(truth.cameras, given.cameras):
        assert tuple(got.image_size) == (128, 128)
        # the same camera, scaled from 1024 to 128 px
        np.testing.assert_allclose(got.center_world, want.center_world, atol=1e-12)
        np.testing.assert_allclose(got.R_cam_world, want.R_cam_world, atol=1e-12)
        np.testing.assert_allclose(got.K[0, 0], want.K[0, 0] / 8, rtol=1e-12)
    # the default draws another ring from the seed
    other = tmp_path / "default"
    simulate_session(other, cfg, seed=5, workers=2, progress=False)
    drawn = read_calibration(other / "ground_truth" / "calibration.yaml")
    assert np.abs(drawn[0].center_world - given[0].center_world).max() > 1e-3


def test_cli_option(tmp_path):
    from rig.cli.main import main

    given = make_studio_rig(StudioRigConfig(n_cameras=2), rng=np.random.default_rng(4))
    write_calibration(given, tmp_path / "cal.yaml")
    out = tmp_path / "tpose"
    assert main(["sim", "tpose", str(out), "--rig", str(tmp_path / "cal.yaml"), "--size",
                 "96", "--workers", "2"]) == 0
    truth = read_calibration(out / "ground_truth" / "calibration.yaml")
    assert truth.names == given.names and tuple(truth[0].image_size) == (96, 96)
