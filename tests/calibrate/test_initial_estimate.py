"""The seed: the pose graph over shared board views, a ring whose opposite cameras never share
a view, and the errors for camera graphs that fall apart and cameras without views."""

from __future__ import annotations

import pytest

from calibrate.evaluate import compare_to_truth
from calibrate.initial_estimate import (
    CalibrationGraphError,
    camera_graph,
    init_extrinsics,
    init_intrinsics,
)
from calibrate.pipeline import detections_to_observations
from rig.errors import StudioError
from tests.calibrate.test_bundle import BOARD, solve, synthetic_capture

#: the seed chains PnP poses round the ring: a few mm and tenths of a degree per link
SEED_CENTRE_MM, SEED_ROTATION_DEG = 60.0, 0.6


def test_ring_whose_opposite_cameras_share_no_view():
    rig, dets, _ = synthetic_capture(n_cameras=8, n_frames=40, sigma_px=0.05, seed=6)
    # the floor pose (frame 0) is the only one every camera sees: drop it to keep views local
    dets = [d for d in dets if d.frame != "000000"]
    obs, frames = detections_to_observations(dets, rig.names)
    edges = camera_graph(obs, len(rig), [True] * len(obs))
    for a in range(4):
        assert (a, a + 4) not in edges  # opposite cameras: no shared view
    obj = BOARD.corner_points()
    intr = init_intrinsics(obj, obs, len(rig), [c.image_size for c in rig], rig.names)
    ini = init_extrinsics(obj, obs, intr, len(frames), rig.names)
    assert len(ini.tree_edges) == len(rig) - 1
    assert all(b - a in (1, 7) for a, b, _n in ini.tree_edges)  # neighbours only
    # the seed is close; the joint solve is accurate
    from calibrate.pipeline import CalibrationConfig, calibrate_detections

    seed_rig = calibrate_detections(dets, BOARD, rig.names, {c.name: c.image_size for c in rig},
                                    CalibrationConfig(bundle=_no_refinement())).rig
    acc_seed = compare_to_truth(seed_rig, rig)
    assert acc_seed.center_error_max_mm < SEED_CENTRE_MM
    assert acc_seed.rotation_error_max_deg < SEED_ROTATION_DEG
    acc = compare_to_truth(solve(rig, dets).rig, rig)
    assert acc.triangulation_rms_mm < 0.15 and acc.center_error_max_mm < 3.0


def _no_refinement():
    from calibrate.bundle import BundleConfig

    return BundleConfig(max_iterations=0, outlier_rounds=1, prior_dist_sigma=None)


def test_a_camera_graph_that_falls_apart_names_the_groups():
    rig, dets, _ = synthetic_capture(n_cameras=8, n_frames=40, sigma_px=0.05, seed=7)
    left = {f"cam0{i}" for i in range(4)}
    frames_cams: dict[str, set] = {}
    for d in dets:
        frames_cams.setdefault(d.frame, set()).add(d.camera)
    # keep only frames seen entirely by one half of the ring
    keep = {f for f, cams in frames_cams.items() if cams <= left or not cams & left}
    dets = [d for d in dets if d.frame in keep]
    with pytest.raises(CalibrationGraphError) as err:
        solve(rig, dets)
    msg = str(err.value)
    assert "2 groups" in msg
    assert "{cam00, cam01, cam02, cam03}" in msg and "{cam04, cam05, cam06, cam07}" in msg
    assert "hold the board between them" in msg


def test_a_camera_that_never_sees_the_board_is_named():
    rig, dets, _ = synthetic_capture(n_cameras=6, n_frames=30, seed=8)
    dets = [d for d in dets if d.camera != "cam03"]
    with pytest.raises(StudioError, match=r"cam03 never saw the board"):
        solve(rig, dets)


def test_a_camera_with_too_few_views_says_how_many_it_needs():
    rig, dets, _ = synthetic_capture(n_cameras=6, n_frames=30, seed=9)
    seen = [d for d in dets if d.camera == "cam02"]
    dets = [d for d in dets if d.camera != "cam02"] + seen[:2]
    with pytest.raises(StudioError, match=r"'cam02'.*only 2 image\(s\).*at least 4"):
        solve(rig, dets)
