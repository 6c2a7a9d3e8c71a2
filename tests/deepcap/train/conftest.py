"""Training fixtures: the small simulated session as a training set, and a tiny config."""

from __future__ import annotations

import dataclasses

from deepcap.networks.backbone import NetworkConfig
from deepcap.train.config import DefNetTraining, PoseNetTraining, PoseStageConfig, small_profile


def tiny_config(**overrides):
    """The small profile cut to a few steps of a ResNet-18 at 32 px: every phase runs, in
    seconds."""
    net = NetworkConfig(backbone="resnet18", input_size_px=32, norm="group")
    cfg = dataclasses.replace(
        small_profile(), posenet_network=net, defnet_network=dataclasses.replace(net),
        posenet=PoseNetTraining(stages=[
            PoseStageConfig(4, 1e-3, 0.01, [[0.0, 1.0], [1 / 3, 0.1], [0.5, 0.0]]),
            PoseStageConfig(2, 2e-4, 1e-4), PoseStageConfig(2, 1e-4, 1e-5)], batch_size=4),
        defnet=DefNetTraining(iterations=3, batch_size=2, learning_rate=1e-4),
        validation_every=100, checkpoint_every=3, log_every=1, image_every=100,
        validation_samples=4, workers=0)
    return dataclasses.replace(cfg, **overrides)
