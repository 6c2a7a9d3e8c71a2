"""Lenses calibrated before the extrinsic solve (calibrate.lenses, the one-camera solve of
calibrate.intrinsics, the bundle adjuster's held lenses and intrinsics priors), on corners
synthesised from the intrinsic-take poses of ``rig.sim.intrinsic_takes`` (no rendering)."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calibrate.bundle import BundleConfig
from calibrate.detect import Detection
from calibrate.intrinsics import calibrate_take
from calibrate.lenses import Lens, lens_bundle_options, read_lenses
from calibrate.pipeline import CalibrationConfig
from rig.boards import Board
from rig.camera import Camera
from rig.errors import ConfigError, FileFormatError
from rig.formats.studio import write_calibration
from rig.rig import Rig
from rig.sim.boards import corner_visibility
from rig.sim.intrinsic_takes import IntrinsicTakeConfig, intrinsic_take_poses

BOARD = Board.charuco((9, 7), 0.05, 0.038, "DICT_5X5_250")
NOISE_PX = 0.1
#: our standard deviations against OpenCV's (calibrateCameraExtended) on the same corners:
#: both are J^T J over the same residual model; they differ in the noise estimate (ours robust,
#: OpenCV's the RMS over the degrees of freedom) and in OpenCV's own Jacobian
STDDEV_RTOL = 0.1


def camera() -> Camera:
    return Camera(name="cam0", image_size=(1024, 768), K=[[900.0, 0, 515.0], [0, 902.0, 380.0],
                                                          [0, 0, 1]],
                  dist=[-0.11, 0.05, 0.0005, -0.0003, 0.0], R_cam_world=np.eye(3),
                  t_cam_world=np.zeros(3))


def detections(cam: Camera, n: int, seed: int) -> list[Detection]:
    rng = np.random.default_rng(seed)
    out = []
    for f, (R, t) in enumerate(intrinsic_take_poses(cam, BOARD, IntrinsicTakeConfig(n_frames=n),
                                                    rng)):
        uv, vis = corner_visibility(cam, BOARD, R, t)
        ids = np.flatnonzero(vis)
        noisy = uv[ids] + rng.normal(0.0, NOISE_PX, (len(ids), 2))
        out.append(Detection(cam.name, f"{f:06d}", ids, noisy, np.full(len(ids), NOISE_PX),
                             cam.image_size))
    return out


def test_take_poses_cover_the_image_and_are_seeded():
    cam = camera()
    a = intrinsic_take_poses(cam, BOARD, IntrinsicTakeConfig(n_frames=12), np.random.default_rng(1))
    b = intrinsic_take_poses(cam, BOARD, IntrinsicTakeConfig(n_frames=12), np.random.default_rng(1))
    assert all(np.array_equal(x[0], y[0]) and np.array_equal(x[1], y[1]) for x, y in zip(a, b))
    uv = np.concatenate([corner_visibility(cam, BOARD, R, t)[0][corner_visibility(
        cam, BOARD, R, t)[1]] for R, t in a])
    cells = np.zeros((8, 8), bool)
    cells[(uv[:, 1] / 768 * 8).astype(int), (uv[:, 0] / 1024 * 8).astype(int)] = True
    assert cells.mean() > 0.85  # 12 poses, one per cell of the 4 x 3 grid: the whole image


def test_one_camera_solve_matches_the_truth_and_opencv_stddevs():
    cam = camera()
    dets = detections(cam, 20, 2)
    cfg = CalibrationConfig(weighting="uniform", bundle=BundleConfig(prior_dist_sigma=None,
                                                                     outlier_rounds=1))
    lens = calibrate_take(dets, BOARD, cam.name, cam.image_size, cfg, "synthetic",
                          uncertainty=False)
    truth = np.array([cam.fx, cam.fy, cam.cx, cam.cy, *cam.dist])
    sd = lens.stddev()
    assert np.all(np.abs(lens.intrinsics - truth) < 5 * sd)  # within 5 sigma, every parameter
    obj = BOARD.corner_points()
    objp = [obj[d.ids].astype(np.float32) for d in dets]
    imgp = [d.uv.astype(np.float32).reshape(-1, 1, 2) for d in dets]
    rv = cv2.calibrateCameraExtended(objp, imgp, cam.image_size, None, None)
    sd_cv = rv[5].reshape(-1)[:9]  # fx fy cx cy k1 k2 p1 p2 k3
    np.testing.assert_allclose(sd, sd_cv, rtol=STDDEV_RTOL)


def test_read_lenses_pads_refuses_and_names_the_camera(tmp_path):
    cam = camera()
    four = cam.copy()
    four.dist = cam.dist[:4]
    path = tmp_path / "calibration.yaml"
    write_calibration(Rig([four]), path)
    lens = read_lenses(path, 5)["cam0"]
    assert np.array_equal(lens.intrinsics, [cam.fx, cam.fy, cam.cx, cam.cy, *cam.dist[:4], 0.0])
    eight = cam.copy()
    eight.dist = np.r_[cam.dist, 0.0, 0.0, 0.0]
    write_calibration(Rig([eight]), path)
    assert read_lenses(path, 5)["cam0"].intrinsics.shape == (9,)  # zero extras: the same lens
    eight.dist[5] = 0.02
    write_calibration(Rig([eight]), path)
    with pytest.raises(FileFormatError, match="camera 'cam0': field 'dist': 8 distortion"):
        read_lenses(path, 5)


def test_lens_options_hold_file_lenses_and_take_priors():
    info = np.eye(9)
    take = Lens("a", (10, 10), np.ones(9), "take", "take", information=info)
    file = Lens("b", (10, 10), np.ones(9), "file")
    held = lens_bundle_options({0: take, 1: file}, "held")
    assert held == {"fixed_intrinsics_cameras": (0, 1), "intrinsics_prior": ()}
    prior = lens_bundle_options({0: take, 1: file}, "prior")
    assert prior["fixed_intrinsics_cameras"] == (1,)  # a file's lens has no covariance
    assert [c for c, _m, _i in prior["intrinsics_prior"]] == [0]
    with pytest.raises(ConfigError, match="lens mode"):
        lens_bundle_options({}, "loose")


def test_a_strong_prior_is_the_held_lens_and_none_is_the_free_solve():
    from calibrate.pipeline import calibrate_detections

    cam = camera()
    # two cameras looking the same way 0.3 m apart, the same board poses
    cam1 = Camera(name="cam1", image_size=cam.image_size, K=cam.K, dist=cam.dist,
                  R_cam_world=np.eye(3), t_cam_world=np.array([-0.3, 0.0, 0.0]))
    poses = intrinsic_take_poses(cam, BOARD, IntrinsicTakeConfig(n_frames=12),
                                 np.random.default_rng(4))
    rng = np.random.default_rng(5)
    dets = []
    for f, (R, t) in enumerate(poses):
        for c in (cam, cam1):
            uv, vis = corner_visibility(c, BOARD, R, t)
            ids = np.flatnonzero(vis)
            if len(ids) >= 6:
                dets.append(Detection(c.name, f"{f:06d}", ids,
                                      uv[ids] + rng.normal(0, NOISE_PX, (len(ids), 2)),
                                      np.full(len(ids), NOISE_PX), c.image_size))
    sizes = {"cam0": cam.image_size, "cam1": cam.image_size}
    off = np.array([cam.fx * 1.002, cam.fy * 1.002, cam.cx + 1, cam.cy - 1, *cam.dist])
    strong = {"cam0": Lens("cam0", cam.image_size, off, "t", "take", information=np.eye(9) * 1e12)}
    weak = {"cam0": Lens("cam0", cam.image_size, off, "t", "take", information=np.eye(9) * 1e-12)}
    held = calibrate_detections(dets, BOARD, ["cam0", "cam1"], sizes,
                                CalibrationConfig(lens_mode="held"), strong)
    pr = calibrate_detections(dets, BOARD, ["cam0", "cam1"], sizes,
                              CalibrationConfig(lens_mode="prior"), strong)
    free = calibrate_detections(dets, BOARD, ["cam0", "cam1"], sizes, CalibrationConfig())
    loose = calibrate_detections(dets, BOARD, ["cam0", "cam1"], sizes,
                                 CalibrationConfig(lens_mode="prior"), weak)
    assert np.array_equal(held.state_ref.intrinsics[0], off)
    np.testing.assert_allclose(pr.state_ref.intrinsics[0], off, atol=1e-6)
    # an uninformative prior: the free solve (up to the k3 prior the free solve has)
    np.testing.assert_allclose(loose.state_ref.intrinsics[0, :4], free.state_ref.intrinsics[0, :4],
                               atol=0.05)
