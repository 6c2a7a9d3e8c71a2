"""Bad input: clear messages naming the camera and the problem."""

from __future__ import annotations

import shutil

import cv2
import numpy as np
import pytest

from capture.template.character import (
    LANDMARKS,
    check_tpose,
    read_keypoints,
    triangulate_landmarks,
)
from capture.template.cli import TemplateConfig, build_template
from capture.template.reconstruct import check_masks, load_photo_set
from rig.errors import FileFormatError, StudioError
from rig.formats.studio import read_calibration

MAX_LANDMARK_ERROR_MM = 2.0
"""Triangulating the simulator's exact projections: only float rounding and the 8 px
outlier gate matter."""


@pytest.fixture(scope="module")
def rig(tpose_small):
    return read_calibration(tpose_small / "ground_truth" / "calibration.yaml")


def test_landmarks_triangulate_to_truth(rig, tpose_small):
    import numpy as np

    kp = read_keypoints(tpose_small / "ground_truth" / "landmarks2d.npz")
    X = triangulate_landmarks(rig, kp)
    truth = np.load(tpose_small / "ground_truth" / "motion.npz")["landmarks"][0]
    assert 1000 * np.abs(X - truth).max() < MAX_LANDMARK_ERROR_MM
    check_tpose(X)


def test_not_a_tpose_is_refused(rig, tpose_small):
    kp = read_keypoints(tpose_small / "ground_truth" / "landmarks2d.npz")
    X = triangulate_landmarks(rig, kp)
    arm_down = X.copy()
    w, e = LANDMARKS.index("LWrist"), LANDMARKS.index("LElbow")
    s = LANDMARKS.index("LShoulder")
    arm_down[e] = X[s] + np.array([0.0, 0.0, -0.3])
    arm_down[w] = X[s] + np.array([0.0, 0.0, -0.55])
    with pytest.raises(StudioError, match="left arm is .* below horizontal"):
        check_tpose(arm_down)


MAX_INFERRED_KNEE_MM = 15.0
"""A knee hidden under a skirt, placed with the reference body's proportions: the simulated
bodies share them up to their drawn leg shape."""


def test_knee_hidden_by_a_skirt_is_inferred(rig, tpose_small):
    kp = read_keypoints(tpose_small / "ground_truth" / "landmarks2d.npz")
    m = LANDMARKS.index("RKnee")
    kp.confidence[:, m] = 0.0
    X = triangulate_landmarks(rig, kp)
    truth = np.load(tpose_small / "ground_truth" / "motion.npz")["landmarks"][0]
    assert 1000 * np.linalg.norm(X[m] - truth[m]) < MAX_INFERRED_KNEE_MM
    with pytest.raises(StudioError, match="'RKnee' is seen by fewer than two cameras"):
        triangulate_landmarks(rig, kp, infer_hidden_knees=False)


def test_keypoint_seen_by_one_camera(rig, tpose_small):
    kp = read_keypoints(tpose_small / "ground_truth" / "landmarks2d.npz")
    m = LANDMARKS.index("Nose")
    kp.confidence[:, m] = 0.0
    kp.confidence[2, m] = 1.0
    with pytest.raises(StudioError, match=r"'Nose' is seen by fewer than two cameras \(cam02\)"):
        triangulate_landmarks(rig, kp)


def test_mask_from_another_camera_is_named(rig, tpose_small, tmp_path):
    masks = tmp_path / "masks"
    shutil.copytree(tpose_small / "ground_truth" / "masks", masks)
    shifted = cv2.imread(str(masks / "cam03" / "000000.png"), cv2.IMREAD_GRAYSCALE)
    cv2.imwrite(str(masks / "cam03" / "000000.png"), np.roll(shifted, 120, axis=1))
    photos = load_photo_set(tpose_small, rig, masks)
    with pytest.raises(FileFormatError, match="cam03.*green screen"):
        check_masks(photos)


def test_missing_mask_names_the_camera(rig, tpose_small, tmp_path):
    masks = tmp_path / "masks"
    shutil.copytree(tpose_small / "ground_truth" / "masks", masks)
    shutil.rmtree(masks / "cam05")
    with pytest.raises(FileFormatError, match="no mask for camera 'cam05'"):
        load_photo_set(tpose_small, rig, masks)


def test_masks_that_disagree_are_named(tpose_small, tmp_path):
    """A mask eroded by 12 px stays on the subject (so the colour check passes) but carves the
    hull away from the other cameras' silhouettes: the builder names that camera."""
    masks = tmp_path / "masks"
    shutil.copytree(tpose_small / "ground_truth" / "masks", masks)
    path = masks / "cam01" / "000000.png"
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    cv2.imwrite(str(path), cv2.erode(m, np.ones((25, 25), np.uint8)))
    cfg = TemplateConfig(n_vertices=1500, graph_nodes=100, use_colmap=False, report=False)
    with pytest.raises(StudioError, match="masks disagree.*cam0"):
        build_template(tpose_small, tpose_small / "ground_truth" / "calibration.yaml",
                       tmp_path / "S", masks_dir=masks,
                       keypoints=tpose_small / "ground_truth" / "landmarks2d.npz", config=cfg)


def test_cut_off_subject_is_named(tpose_small, tmp_path):
    """A silhouette that reaches the image border means the body leaves that camera's view."""
    masks = tmp_path / "masks"
    shutil.copytree(tpose_small / "ground_truth" / "masks", masks)
    path = masks / "cam04" / "000000.png"
    m = cv2.imread(str(path), cv2.IMREAD_GRAYSCALE)
    cols = np.nonzero(m.max(axis=0))[0]
    feet = m[:, cols].max(axis=1).nonzero()[0].max()
    m[feet:, cols[len(cols) // 2]] = 255  # a one-pixel streak from the feet to the border
    cv2.imwrite(str(path), m)
    cfg = TemplateConfig(n_vertices=1500, graph_nodes=100, use_colmap=False, report=False)
    with pytest.raises(StudioError, match="touches the image border in cam04"):
        build_template(tpose_small, tpose_small / "ground_truth" / "calibration.yaml",
                       tmp_path / "S", masks_dir=masks,
                       keypoints=tpose_small / "ground_truth" / "landmarks2d.npz", config=cfg)
