"""The product's training objectives (every layer and loss, forward + backward), as the layer
benchmark runs them, train the network outputs."""

from __future__ import annotations

import numpy as np
import torch

from bench.bench_layers import make_batch, train_step
from deepcap.layers import CharacterModel
from rig.geometry.torch_ops import cameras_to_tensors
from tests.deepcap.synthetic import studio_rig


def test_two_steps_reduce_the_loss(character64):
    model = CharacterModel(character64.to(dtype=torch.float32),
                           cameras_to_tensors(studio_rig(n_cameras=4), dtype=torch.float32))
    b = make_batch(model, 2, np.random.default_rng(0))
    stages: dict = {}
    first = train_step(model, b, "torch", stages)
    assert torch.isfinite(first)
    assert set(stages) == {"pose", "deformation", "raster_boundary", "rho", "losses",
                           "backward"}
    params = (b.theta, b.alpha, b.A, b.T)
    for x in params:
        assert x.grad is not None and torch.isfinite(x.grad).all()
    with torch.no_grad():  # one small gradient step on every input
        for x in params:
            x -= 1e-4 * x.grad / x.grad.abs().max().clamp_min(1e-12)
            x.grad = None
    assert train_step(model, b, "torch") < first
