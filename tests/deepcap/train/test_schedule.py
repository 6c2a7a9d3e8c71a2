"""The schedule as a function of the step, and the batches each step takes."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from deepcap.losses.keypoints import ELBOW_KNEE_LANDMARKS, TORSO_LANDMARKS
from deepcap.train.config import paper_profile
from deepcap.train.sampling import BatchPlan
from deepcap.train.schedule import landmark_weights, limit_weight, make_phases, phase_at
from rig.errors import ConfigError
from tests.deepcap.train.conftest import tiny_config


def test_the_limit_weight_follows_the_paper_in_stage_one():
    st = paper_profile().posenet.stages[0]
    n = st.iterations
    # paper Sec. 4: 1.0 for the first 40k iterations, 0.1 between 40k and 60k, then 0
    assert limit_weight(st, 0, n) == 1.0 and limit_weight(st, 39_999, n) == 1.0
    assert limit_weight(st, 40_000, n) == 0.1 and limit_weight(st, 59_999, n) == 0.1
    assert limit_weight(st, 60_000, n) == 0.0 and limit_weight(st, n - 1, n) == 0.0
    assert limit_weight(paper_profile().posenet.stages[1], 0, n) == 0.0


def test_landmark_weights_favour_the_torso_in_the_first_third():
    st = paper_profile().posenet.stages[0]
    names = ["Nose", *TORSO_LANDMARKS, *ELBOW_KNEE_LANDMARKS]
    early = landmark_weights(names, st, 39_999, 120_000)
    assert early.tolist() == [1.0] + [3.0] * len(TORSO_LANDMARKS) + [2.0] * 4
    assert torch.all(landmark_weights(names, st, 40_000, 120_000) == 3.0)


def test_phases_cover_the_run_with_one_step_counter():
    ph = make_phases(paper_profile())
    assert [p.name for p in ph] == ["posenet-1", "posenet-2", "posenet-3", "defnet"]
    assert [p.start for p in ph] == [0, 120_000, 240_000, 360_000]
    assert phase_at(ph, 359_999).name == "posenet-3" and phase_at(ph, 360_000).name == "defnet"
    only_def = make_phases(paper_profile(), "defnet")
    assert len(only_def) == 1 and only_def[0].start == 360_000
    assert make_phases(tiny_config(), "posenet")[-1].stop == 8


def test_processes_share_each_global_batch_exactly():
    samples = np.arange(10, 23)
    one = BatchPlan(samples, 6, seed=3, phase=1)
    two = [BatchPlan(samples, 6, seed=3, phase=1, rank=r, world=2) for r in range(2)]
    for step in range(7):  # several epochs of 13 samples
        assert one.items(step) == two[0].items(step) + two[1].items(step)
    # every epoch is a permutation of the samples
    drawn = [i for s in range(13) for i, _ in one.items(s)]
    for e in range(6):
        assert sorted(drawn[13 * e:13 * (e + 1)]) == samples.tolist()
    # draws are unique (each gets its own augmentation) and differ between phases
    draws = [d for s in range(13) for _, d in one.items(s)]
    assert len(set(draws)) == len(draws)
    assert not set(draws) & {d for s in range(13) for _, d in BatchPlan(
        samples, 6, 3, phase=2).items(s)}
    with pytest.raises(ConfigError, match="divide"):
        BatchPlan(samples, 5, 0, 0, rank=0, world=2)
