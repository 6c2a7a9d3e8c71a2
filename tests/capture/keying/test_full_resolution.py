"""The issue's quality target at the studio's resolution (1024 px; slow tier: renders 4 cameras
x 6 frames plus a motion-blurred take, a few minutes on two cores)."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest

from capture.keying.background import background_from_plates
from capture.keying.matte import key_frame
from tests.capture.keying.conftest import boundary_error_px, iou, read_mask, read_rgb
from tests.capture.keying.simsession import FULL, render
from tests.capture.keying.test_matte import POINT_SAMPLED

pytestmark = pytest.mark.slow

# the issue: mean IoU >= 0.99, no frame below 0.97 (spill and shadows on, the studio's defaults)
MEAN_IOU, MIN_IOU = 0.99, 0.97
# motion blur (4 sub-frames): the half-exposure plateau along fast edges is ambiguous by
# construction (test_matte.py); measured 0.9896 mean, 0.985 worst on 4 x 8 frames
BLUR_MEAN_IOU, BLUR_MIN_IOU = 0.98, 0.97


def _key(session, cameras):
    ious, bnd = [], []
    for cam in cameras:
        model = background_from_plates(cam, [read_rgb(session / "background" / cam /
                                                      "000000.png")])
        for p in sorted((session / cam).iterdir()):
            truth = read_mask(session / "ground_truth" / "masks" / cam / p.name)
            mask = key_frame(read_rgb(p), model, POINT_SAMPLED).mask
            ious.append(iou(mask, truth))
            bnd.append(boundary_error_px(mask, truth))
    return np.array(ious), np.array(bnd)


def test_target_at_1024(tmp_path_factory) -> None:
    session = render(tmp_path_factory, "full", FULL)
    ious, bnd = _key(session, [f"cam{i:02d}" for i in range(FULL.n_cameras)])
    assert ious.mean() >= MEAN_IOU and ious.min() >= MIN_IOU, ious
    assert bnd.mean() <= 0.3, bnd


def test_motion_blur_at_1024(tmp_path_factory) -> None:
    cfg = replace(FULL, n_cameras=2, n_frames=5, motion_blur=True)
    session = render(tmp_path_factory, "full_blur", cfg)
    ious, _ = _key(session, ["cam00", "cam01"])
    assert ious.mean() >= BLUR_MEAN_IOU and ious.min() >= BLUR_MIN_IOU, ious
