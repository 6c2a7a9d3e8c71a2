"""The training schedule as a function of the step: which network trains, at which learning
rate, with which loss weights (paper Sec. 4). The loop asks; nothing here holds state.

The run is a list of phases - PoseNet's three stages, then DefNet - and one global step counter
over all of them, so a checkpoint's step alone says where a resumed run continues.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

import torch

from deepcap.losses.keypoints import hierarchical_weights
from deepcap.train.config import PoseStageConfig, TrainConfig
from rig.errors import ConfigError


@dataclass(frozen=True)
class Phase:
    """A stretch of training of one network with one setting."""

    name: str
    """``posenet-1``, ``posenet-2``, ``posenet-3`` or ``defnet``."""
    network: Literal["posenet", "defnet"]
    index: int
    """Position in the run (also seeds the phase's sample order)."""
    start: int
    """Global step of the phase's first iteration."""
    iterations: int
    batch_size: int
    learning_rate: float
    stage: PoseStageConfig | None = None
    """PoseNet stage settings (None for DefNet)."""

    @property
    def stop(self) -> int:
        return self.start + self.iterations


def make_phases(cfg: TrainConfig, stage: Literal["posenet", "defnet", "all"] = "all"
                ) -> list[Phase]:
    """The phases of a run. ``stage`` limits which network trains; the step counter stays that
    of the whole run, so ``--stage defnet`` after ``--stage posenet`` continues it."""
    out: list[Phase] = []
    start = 0
    for i, st in enumerate(cfg.posenet.stages):
        out.append(Phase(f"posenet-{i + 1}", "posenet", len(out), start, st.iterations,
                         cfg.posenet.batch_size, st.learning_rate, st))
        start += st.iterations
    d = cfg.defnet
    out.append(Phase("defnet", "defnet", len(out), start, d.iterations, d.batch_size,
                     d.learning_rate))
    out = [p for p in out if p.iterations > 0]
    if stage != "all":
        out = [p for p in out if p.network == stage]
    if not out:
        raise ConfigError(f"the training config has no iterations for {stage}")
    return out


def total_steps(phases: list[Phase]) -> int:
    return phases[-1].stop


def phase_at(phases: list[Phase], step: int) -> Phase | None:
    """The phase that runs global step ``step`` (None past the end or between selected
    phases' ranges before the first)."""
    for p in phases:
        if p.start <= step < p.stop:
            return p
    return None


def limit_weight(stage: PoseStageConfig, local_step: int, iterations: int) -> float:
    """L_limit's weight at ``local_step`` of a PoseNet stage (piecewise constant breakpoints)."""
    frac = local_step / max(iterations, 1)
    w = 0.0
    for at, weight in sorted(stage.limit_schedule):
        if frac >= at:
            w = float(weight)
    return w


def landmark_weights(names: list[str] | tuple[str, ...], stage: PoseStageConfig,
                     local_step: int, iterations: int, *, dtype: torch.dtype = torch.float32,
                     device: torch.device | str | None = None) -> torch.Tensor:
    """lambda_m (M,) of Eq. 6: hierarchical (torso 3, elbows and knees 2, others 1) for the
    stage's first ``reweight_fraction``, then 3 for all (paper Sec. 3.2)."""
    early = local_step < stage.reweight_fraction * iterations
    # hierarchical_weights holds the paper's factors: iteration 0 of 1 is early, 1 of 1 late
    return hierarchical_weights(names, 0 if early else 1, 1, dtype=dtype, device=device)
