"""Left/right swaps split two views against two (issue 16): the other views give no majority,
the previous frames do (``FilterConfig.swap_temporal``). Synthetic, known truth: the stick
figure of ``synthetic.py`` seen by 4 cameras, the arms' labels swapped in two of them for 30
frames (what BlazePose did on the real clip from frame 40)."""

from __future__ import annotations

import numpy as np
import pytest

from capture.keypoints.filtering import FilterConfig, filter_keypoints
from capture.keypoints.limb_swaps import permute_landmarks
from rig.formats.keypoints import LIMB_GROUPS

from .synthetic import as_keypoints, synthetic_tracks

NOISE_PX = 2.0
#: a view is still mirrored when its arm landmarks are on average this far from the truth: the
#: arms' two sides lie 40 px and more apart in these 1024 px views, noise is 2 px
MIRRORED_PX = 10.0
ARMS = [2, 3, 4, 5, 6, 7]


@pytest.fixture(scope="module")
def split():
    rig, _, uv = synthetic_tracks(100, n_cameras=4)
    noisy = uv + np.random.default_rng(0).normal(0, NOISE_PX, uv.shape)
    mask = np.zeros(uv.shape[:2], dtype=bool)
    mask[40:70, [1, 2]] = True
    permute_landmarks(noisy, mask, LIMB_GROUPS["arms"])
    return rig, uv, noisy, mask


def _mirrored(out, uv) -> np.ndarray:
    err = np.linalg.norm(out.uv - uv, axis=-1)[:, :, ARMS]
    return np.nanmean(err, axis=-1) > MIRRORED_PX


def _run(rig, noisy, temporal: bool):
    return filter_keypoints(as_keypoints(rig, noisy), rig,
                            FilterConfig(temporal="none", downweight=False, fill_gaps=False,
                                         swap_temporal=temporal))


def test_two_against_two_fixed_by_the_previous_frames(split) -> None:
    rig, uv, noisy, mask = split
    out, rep = _run(rig, noisy, True)
    assert not _mirrored(out, uv).any()
    # every swapped view fixed; the multi-view pass's own flips of the wrong pair undone
    assert rep.swaps_temporal >= mask.sum()
    assert set(rep.swaps) == {"arms"}


def test_the_other_views_alone_cannot_split_two_against_two(split) -> None:
    """Without the temporal test the greedy multi-view pass flips a pair, not always the
    wrong one: the failure the temporal test is for."""
    rig, uv, noisy, mask = split
    out, rep = _run(rig, noisy, False)
    assert _mirrored(out, uv).sum() >= 0.5 * mask.sum()
    assert rep.swaps_temporal == 0


def test_no_temporal_swaps_on_clean_views(split) -> None:
    rig, uv, _, _ = split
    noisy = uv + np.random.default_rng(1).normal(0, NOISE_PX, uv.shape)
    _, rep = _run(rig, noisy, True)
    assert rep.swaps_temporal == 0 and sum(rep.swaps.values()) == 0


def test_random_mirrors_on_14_cameras_still_fixed() -> None:
    """The multi-view case of test_filtering (20 % of the views mirrored whole, 14 cameras)
    with the test against the previous frames on: every judged view right, as without it."""
    from .synthetic import mirror_views

    rig, _, uv = synthetic_tracks(100)
    rng = np.random.default_rng(3)
    swapped = rng.random(uv.shape[:2]) < 0.2
    noisy = mirror_views(uv + rng.normal(0, NOISE_PX, uv.shape), swapped)
    out, _ = _run(rig, noisy, True)
    err = np.linalg.norm(out.uv - uv, axis=-1)[:, :, [2, 5, 9, 12]].mean(axis=-1)
    judged = np.linalg.norm(uv[:, :, 2] - uv[:, :, 5], axis=-1) > 20
    assert (err[judged] < 4 * NOISE_PX).mean() > 0.98
