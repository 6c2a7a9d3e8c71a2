"""Which samples each step trains on, as a pure function of (seed, phase, step).

Step s of a phase with global batch B takes the draws k = s B .. s B + B - 1 of an endless
sequence of epochs over the training samples; epoch e is the permutation seeded by
(seed, phase, e). Process r of W takes positions r B/W .. (r + 1) B/W - 1 of every global batch,
so W processes together see exactly the batch of one process, and a run resumed at step s
sees the batches an uninterrupted run would have. The draw number k (offset by the phase) also
seeds the sample's augmentation (``StudioTrainingDataset``), so it too is reproduced.
"""

from __future__ import annotations

from collections.abc import Iterator

import numpy as np
import torch
from torch.utils.data import Sampler

from rig.errors import ConfigError

_PHASE_DRAWS = 1 << 40
"""Draw numbers of phase p start at p * 2^40 (distinct augmentations per phase)."""


class BatchPlan:
    """The batches of one phase.

    Args:
        samples: (n,) dataset sample numbers to train on (the held-out ones excluded).
        batch_size: global batch B (over all processes).
        seed: the run's seed; phase: the phase index.
        rank, world: this process and the number of processes (B must divide by W).
    """

    def __init__(self, samples: np.ndarray, batch_size: int, seed: int, phase: int,
                 rank: int = 0, world: int = 1) -> None:
        if len(samples) == 0:
            raise ConfigError("no training samples (all frames held out?)")
        if batch_size % world:
            raise ConfigError(f"the batch size {batch_size} does not divide by the {world} "
                              f"training processes")
        self.samples = np.asarray(samples, np.int64)
        self.batch, self.seed, self.phase = int(batch_size), int(seed), int(phase)
        self.rank, self.world = int(rank), int(world)
        self._perm: dict[int, np.ndarray] = {}

    def _permutation(self, epoch: int) -> np.ndarray:
        p = self._perm.get(epoch)
        if p is None:
            state = np.random.SeedSequence([self.seed, self.phase, epoch]).generate_state(2)
            g = torch.Generator().manual_seed(int(state[0]) << 32 | int(state[1]))
            p = self.samples[torch.randperm(len(self.samples), generator=g).numpy()]
            self._perm[epoch] = p  # a step spans at most two epochs: keep the last two
            while len(self._perm) > 2:
                self._perm.pop(min(self._perm))
        return p

    def items(self, step: int) -> list[tuple[int, int]]:
        """(sample, draw) pairs of this process's share of step ``step``."""
        per = self.batch // self.world
        out = []
        n = len(self.samples)
        for j in range(self.rank * per, (self.rank + 1) * per):
            k = step * self.batch + j
            out.append((int(self._permutation(k // n)[k % n]), self.phase * _PHASE_DRAWS + k))
        return out


class PlanSampler(Sampler):
    """A batch sampler for ``DataLoader(batch_sampler=...)``: the plan's batches of steps
    ``first .. stop - 1``."""

    def __init__(self, plan: BatchPlan, first: int, stop: int) -> None:
        self.plan, self.first, self.stop = plan, int(first), int(stop)

    def __len__(self) -> int:
        return max(0, self.stop - self.first)

    def __iter__(self) -> Iterator[list[tuple[int, int]]]:
        for s in range(self.first, self.stop):
            yield self.plan.items(s)
