"""DeepCap's two regressors (paper Secs. 3.2-3.3): PoseNet (joint angles and the camera-relative
root rotation) and DefNet (the embedded graph's node rotations and translations), both an image
backbone with a fully connected head, and the ``studio-model/1`` folder that holds them."""

from deepcap.networks.backbone import BACKBONES, NetworkConfig, make_backbone
from deepcap.networks.regressors import DefNet, PoseNet

__all__ = ["BACKBONES", "DefNet", "NetworkConfig", "PoseNet", "make_backbone"]
