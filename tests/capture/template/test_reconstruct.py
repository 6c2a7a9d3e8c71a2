"""Sparse points: OpenCV SIFT in COLMAP's conventions, neighbour pairs, triangulation."""

from __future__ import annotations

import numpy as np
import pytest

from capture.template.reconstruct import (
    SparseConfig,
    camera_pairs,
    load_photo_set,
    opencv_sift,
    sparse_points,
)
from capture.template.report import signed_distance
from rig.formats.studio import read_calibration
from rig.formats.subject import read_subject

MAX_BLOB_OFFSET_PX = 0.1
"""A symmetric blob's SIFT keypoint sits at its centre up to the detector's sub-pixel fit."""
MAX_SPARSE_MEDIAN_MM = 2.0
"""8 cameras at 512 px: one pixel is 5 mm at the subject; points triangulated by 3+ views with
under 2 px error lie within a fraction of it (measured 1.1 mm)."""


def test_opencv_sift_in_colmap_conventions():
    # a blob centred at pixel (40.0, 25.0) in our convention (pixel centres at integers)
    h, w = 64, 96
    y, x = np.mgrid[0:h, 0:w]
    blob = np.exp(-((x - 40.0) ** 2 + (y - 25.0) ** 2) / (2 * 3.0 ** 2))
    img = np.repeat((40 + 180 * blob).astype(np.uint8)[..., None], 3, axis=2)
    kp, desc = opencv_sift(img, np.ones((h, w), bool), 50)
    assert len(kp) >= 1 and kp.dtype == np.float32 and desc.dtype == np.uint8
    best = kp[np.argmin(np.linalg.norm(kp[:, :2] - [40.5, 25.5], axis=1))]
    # COLMAP puts the centre of the top-left pixel at (0.5, 0.5)
    np.testing.assert_allclose(best[:2], [40.5, 25.5], atol=MAX_BLOB_OFFSET_PX)
    # RootSIFT (unit L2 norm) scaled by 512 and clipped, as COLMAP stores its own
    norms = np.linalg.norm(desc.astype(np.float64), axis=1)
    assert np.all((norms > 440) & (norms < 530)), norms


def test_camera_pairs_are_neighbours():
    from rig.drivers.simulated.studio_rig import StudioRigConfig, make_studio_rig

    rig = make_studio_rig(StudioRigConfig(n_cameras=14), rng=np.random.default_rng(0))
    cams = list(rig.cameras)
    pairs = camera_pairs(cams, 60.0)
    assert all(i < j for i, j in pairs) and len(set(pairs)) == len(pairs)
    z = np.stack([c.R_cam_world[2] for c in cams])
    ang = np.degrees(np.arccos(np.clip(np.einsum("ij,ij->i", z[[i for i, _ in pairs]],
                                                 z[[j for _, j in pairs]]), -1, 1)))
    assert ang.max() < 80.0  # ring neighbours; the two nearest may lie beyond the limit
    partners = np.bincount(np.array(pairs).ravel(), minlength=len(cams))
    assert partners.min() >= 2
    assert len(camera_pairs(cams, 181.0)) == len(cams) * (len(cams) - 1) // 2


@pytest.fixture(scope="module")
def photos(tpose_small):
    rig = read_calibration(tpose_small / "ground_truth" / "calibration.yaml")
    return load_photo_set(tpose_small, rig, tpose_small / "ground_truth" / "masks")


def test_sparse_points_lie_on_the_true_surface(photos, tpose_small):
    truth = read_subject(tpose_small / "ground_truth" / "subject", skeleton_as="dict")
    result = sparse_points(photos)
    assert result.method == "triangulation (poses fixed)"
    assert len(result.points) >= 20
    d_mm = 1000 * np.abs(signed_distance(result.points, truth.vertices, truth.faces))
    assert np.median(d_mm) < MAX_SPARSE_MEDIAN_MM
    assert np.all(result.track_lengths >= 3) and np.all(result.errors_px <= 2.0)
    # the same photos give the same points (fixed RANSAC seeds, sorted output)
    again = sparse_points(photos)
    np.testing.assert_array_equal(again.points, result.points)


def test_opencv_features_need_known_poses(photos):
    from rig.errors import ConfigError

    with pytest.raises(ConfigError, match="known_poses=False"):
        sparse_points(photos, SparseConfig(known_poses=False))


def test_colmap_own_sift_also_works(photos, tpose_small):
    truth = read_subject(tpose_small / "ground_truth" / "subject", skeleton_as="dict")
    result = sparse_points(photos, SparseConfig(detector="colmap", crop=False,
                                                max_pair_angle_deg=None))
    assert len(result.points) >= 20
    d_mm = 1000 * np.abs(signed_distance(result.points, truth.vertices, truth.faces))
    assert np.median(d_mm) < MAX_SPARSE_MEDIAN_MM
