"""The bundle adjuster: exact recovery of a known rig from exact corners, gauge-free accuracy
from noisy ones, agreement with cv2.calibrateCamera on a single camera, outlier rejection,
priors and fixed parameters. Holds the synthetic-capture helper the other solver tests use."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calibrate.bundle import BundleAdjuster, BundleConfig
from calibrate.detect import Detection
from calibrate.evaluate import compare_to_truth
from calibrate.pipeline import CalibrationConfig, calibrate_detections
from rig.boards import Board
from rig.drivers.simulated.studio_rig import StudioRigConfig, make_studio_rig
from rig.rig import Rig
from rig.sim.boards import corner_visibility, facing_rotation, floor_board_pose

BOARD = Board.charuco((9, 7), 0.11, 0.085, "DICT_5X5_250")
#: exact corners: only float rounding and the LM tolerance remain
EXACT_TRI_MM, EXACT_CENTRE_MM, EXACT_FOCAL_PCT = 1e-4, 1e-3, 1e-6
#: 0.05 px noise, 6 cameras x 30 poses, ~10 views a camera (measured over seeds 1-2: 0.064-0.070
#: mm, 1.0-1.8 mm worst centre, 0.05 % focal): about 2x margin
NOISY_TRI_MM, NOISY_CENTRE_MM, NOISY_FOCAL_PCT = 0.15, 3.5, 0.12


def ring_poses(rig: Rig, board: Board, n_frames: int, rng: np.random.Generator,
               *, floor: bool = True, toward: float = 0.45) -> list[tuple[np.ndarray, np.ndarray]]:
    """Board poses (R_world_board, t_world_board) walking round the ring: pose k faces the
    cameras k and k + 1 (mod C) from a point between them and the volume centre, jittered in
    position, tilt and roll; pose 0 lies on the floor at the world origin (``floor``). Fast,
    unlike the rejection sampler of rig.sim.boards, and it keeps views local: cameras far apart
    on the ring share none. ``toward``: how far from the centre towards the cameras (farther
    boards are smaller in the image: more full views)."""
    C = len(rig)
    centres = rig.centers_world()
    poses = [floor_board_pose(board)] if floor else []
    for k in range(n_frames - len(poses)):
        a, b = centres[k % C], centres[(k + 1) % C]
        mid = 0.5 * (a + b)
        centre = toward * np.array([mid[0], mid[1], 0.0]) + rng.normal(0.0, 0.1, 3)
        centre[2] = rng.uniform(0.9, 1.5)
        to = mid - centre
        normal = to / np.linalg.norm(to)
        tilt = cv2.Rodrigues(rng.normal(0.0, np.radians(12.0), 3))[0]
        R = facing_rotation(tilt @ normal, rng.uniform(-0.5, 0.5))
        poses.append((R, centre - R @ board.center_board))
    return poses


def synthetic_capture(n_cameras: int = 6, n_frames: int = 30, sigma_px: float = 0.05, *,
                      seed: int = 0, board: Board = BOARD, outlier_fraction: float = 0.0,
                      max_obliquity_deg: float = 70.0, image_size=(1024, 1024),
                      toward: float = 0.45):
    """(true rig, detections, poses): a simulated ring and board poses (``ring_poses``), every
    view with at least 6 visible corners, Gaussian noise ``sigma_px`` per axis and a fraction
    of gross errors (3-8 px). Frame 0 is the board lying on the floor at the world origin."""
    rng = np.random.default_rng(seed)
    rig = make_studio_rig(StudioRigConfig(n_cameras=n_cameras, image_size=image_size), rng=rng)
    poses = ring_poses(rig, board, n_frames, rng, toward=toward)
    dets = []
    for f, (R, t) in enumerate(poses):
        for cam in rig:
            uv, vis = corner_visibility(cam, board, R, t, max_obliquity_deg=max_obliquity_deg)
            ids = np.flatnonzero(vis)
            if len(ids) < 6:
                continue
            uv = uv[ids] + rng.normal(0.0, sigma_px, (len(ids), 2))
            bad = rng.random(len(ids)) < outlier_fraction
            angle = rng.uniform(0, 2 * np.pi, bad.sum())
            uv[bad] += rng.uniform(3.0, 8.0, bad.sum())[:, None] * np.stack(
                [np.cos(angle), np.sin(angle)], axis=-1)
            dets.append(Detection(cam.name, f"{f:06d}", ids, uv, np.full(len(ids), 0.05),
                                  cam.image_size))
    return rig, dets, poses


def solve(rig: Rig, dets, config: CalibrationConfig | None = None):
    return calibrate_detections(dets, BOARD, rig.names, {c.name: c.image_size for c in rig},
                                config or CalibrationConfig())


def test_exact_corners_give_the_exact_rig():
    rig, dets, _ = synthetic_capture(sigma_px=0.0)
    res = solve(rig, dets, CalibrationConfig(bundle=BundleConfig(prior_dist_sigma=None)))
    acc = compare_to_truth(res.rig, rig)
    assert acc.triangulation_rms_mm < EXACT_TRI_MM
    assert acc.center_error_max_mm < EXACT_CENTRE_MM
    assert acc.focal_error_max_pct < EXACT_FOCAL_PCT
    for est, true in zip(res.rig.cameras, rig.cameras, strict=True):
        assert np.allclose(est.dist, true.dist, atol=1e-6)


def test_noisy_corners_give_an_accurate_rig():
    rig, dets, _ = synthetic_capture(sigma_px=0.05, seed=1)
    res = solve(rig, dets)
    acc = compare_to_truth(res.rig, rig)
    assert acc.triangulation_rms_mm < NOISY_TRI_MM
    assert acc.center_error_max_mm < NOISY_CENTRE_MM
    assert acc.focal_error_max_pct < NOISY_FOCAL_PCT
    # the robust noise estimate sees the 0.05 px that went in (unit weights here)
    assert 0.035 < res.bundle.sigma_px < 0.065


def test_single_camera_agrees_with_cv2_calibrateCamera():
    """One camera, no priors, no rejection: the same least-squares problem as OpenCV's."""
    rig, dets, _ = synthetic_capture(n_cameras=4, n_frames=24, sigma_px=0.1, seed=2)
    cam = rig[0]
    mine = [d for d in dets if d.camera == cam.name]
    assert len(mine) >= 6
    cfg = CalibrationConfig(weighting="uniform", bundle=BundleConfig(
        prior_dist_sigma=None, outlier_rounds=1, outlier_threshold=1e9))
    res = calibrate_detections(mine, BOARD, [cam.name], {cam.name: cam.image_size}, cfg)
    obj = BOARD.corner_points()
    rms, K, dist, _r, _t = cv2.calibrateCamera(
        [obj[d.ids].astype(np.float32) for d in mine],
        [d.uv.astype(np.float32).reshape(-1, 1, 2) for d in mine], cam.image_size, None, None,
        criteria=(cv2.TERM_CRITERIA_COUNT + cv2.TERM_CRITERIA_EPS, 200, 1e-15))
    est = res.rig[0]
    # the same optimum: equal RMS, and the two lenses map every pixel alike (k3 itself sits in
    # a flat valley of the cost and agrees only to ~1e-4)
    ours_rms = np.sqrt(np.mean(np.concatenate(res.bundle.residuals) ** 2) * 2)  # per point
    assert abs(ours_rms - rms) < 1e-6
    assert abs(est.fx - K[0, 0]) < 5e-3 and abs(est.fy - K[1, 1]) < 5e-3
    g = np.stack(np.meshgrid(np.linspace(0, 1, 9), np.linspace(0, 1, 9)), -1).reshape(-1, 2)
    rays = cv2.undistortPoints((g * (np.array(cam.image_size) - 1)).reshape(-1, 1, 2), K, dist)
    rays = np.concatenate([rays.reshape(-1, 2), np.ones((len(g), 1))], axis=1)
    ours, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), est.K, est.dist)
    theirs, _ = cv2.projectPoints(rays, np.zeros(3), np.zeros(3), K, dist)
    assert np.abs(ours - theirs).max() < 5e-3


def test_gross_errors_are_rejected():
    rig, dets, _ = synthetic_capture(sigma_px=0.05, seed=3, outlier_fraction=0.01)
    clean_rig, clean, _ = synthetic_capture(sigma_px=0.05, seed=3)
    res = solve(rig, dets)
    truth = {(d.camera, d.frame): d for d in clean}
    flagged = missed = 0
    for m, d in zip(res.bundle.inlier, _views(res), strict=True):
        bad = np.linalg.norm(d.uv - truth[(d.camera, d.frame)].uv, axis=1) > 1.0
        flagged += int(np.sum(bad & ~m))
        missed += int(np.sum(bad & m))
    assert flagged >= 0.95 * (flagged + missed) and flagged > 10
    acc, ref = compare_to_truth(res.rig, rig), compare_to_truth(solve(clean_rig, clean).rig, rig)
    assert acc.triangulation_rms_mm < 1.5 * ref.triangulation_rms_mm + 0.005


def _views(res):
    """The detection behind each observation of a result (same order)."""
    by_key = {(d.camera, d.frame): d for d in res.detections}
    names = res.rig.names
    return [by_key[(names[o.camera], res.frames[o.frame])] for o in res.observations]


def test_priors_and_fixed_parameters():
    rig, dets, _ = synthetic_capture(sigma_px=0.05, seed=4)
    tight = solve(rig, dets, CalibrationConfig(bundle=BundleConfig(
        prior_dist_sigma=(0.0, 0.0, 0.0, 0.0, 1e-7), fix_aspect_ratio=1.0)))
    for cam in tight.rig:
        assert abs(cam.dist[4]) < 1e-5  # k3 held at 0 by a tight prior
        assert cam.fy == pytest.approx(cam.fx, rel=1e-12)
    loose = solve(rig, dets, CalibrationConfig(bundle=BundleConfig(prior_dist_sigma=None)))
    assert max(abs(c.dist[4]) for c in loose.rig) > 1e-4  # free k3 moves
    # extrinsics-only refinement leaves the seed intrinsics untouched
    state = loose.state_ref.copy()
    obj = BOARD.corner_points()
    fixed = BundleAdjuster(obj, loose.observations, BundleConfig(fix_intrinsics=True)).solve(state)
    assert np.array_equal(fixed.state.intrinsics, state.intrinsics)


def test_principal_point_prior_needs_image_sizes():
    from rig.errors import StudioError

    rig, dets, _ = synthetic_capture(sigma_px=0.05, seed=5, n_frames=20)
    res = solve(rig, dets)
    ba = BundleAdjuster(BOARD.corner_points(), res.observations,
                        BundleConfig(prior_principal_point_sigma_px=5.0))
    with pytest.raises(StudioError, match="image sizes"):
        ba.solve(res.state_ref)
    sizes = [c.image_size for c in rig]
    pulled = BundleAdjuster(BOARD.corner_points(), res.observations,
                            BundleConfig(prior_principal_point_sigma_px=1e-4),
                            image_sizes=sizes).solve(res.state_ref)
    assert np.allclose(pulled.state.intrinsics[:, 2:4], (np.array(sizes) - 1) / 2, atol=0.05)
