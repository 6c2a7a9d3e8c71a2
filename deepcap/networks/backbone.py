"""Image backbones of PoseNet and DefNet (paper Sec. 3.2: ResNet-50 pretrained on ImageNet).

A backbone maps an RGB crop (B, 3, S, S) in [0, 1] (background 0, the dataset's convention) to a
feature vector (B, F). The ImageNet normalisation is part of the network, so every caller feeds
the crops as stored. Backbones come from torchvision; weights are never downloaded: ImageNet
weights are read from a local file the user gives (``pretrained``: a torchvision ``state_dict``
in safetensors, or a ``.pth`` read with ``torch.load(weights_only=True)``), otherwise the
backbone starts from torchvision's random initialisation (seeded by the caller).

``norm``:
- ``batch``: BatchNorm as in torchvision (training statistics per batch; under DDP on CUDA the
  trainer converts it to SyncBatchNorm so the statistics are those of the global batch);
- ``frozen``: BatchNorm held at its running statistics (the usual choice when fine-tuning
  ImageNet weights with small per-GPU batches; identical on any number of processes);
- ``group``: GroupNorm with 32 groups (batch-independent, for training from scratch with small
  batches, and on CPU processes that cannot synchronise BatchNorm).
"""

from __future__ import annotations

import pickle
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import torch
from torch import nn

from rig.errors import ConfigError, FileFormatError

BACKBONES: dict[str, int] = {"resnet18": 512, "resnet34": 512, "resnet50": 2048,
                             "resnet101": 2048}
"""Supported torchvision backbones and their feature sizes."""
IMAGENET_MEAN = (0.485, 0.456, 0.406)
IMAGENET_STD = (0.229, 0.224, 0.225)


@dataclass
class NetworkConfig:
    """One regressor's architecture (PoseNet and DefNet share the layout, paper Sec. 3.3)."""

    backbone: str = "resnet50"
    """torchvision backbone (paper: ResNet-50); one of :data:`BACKBONES`."""
    input_size_px: int = 256
    """Side of the square input the backbone sees (paper: 256). Crops of another size (the
    dataset stores 256) are resized bilinearly inside the network."""
    norm: Literal["batch", "frozen", "group"] = "batch"
    """Normalisation layers (module docstring)."""
    pretrained: str | None = None
    """Local file with ImageNet weights of the backbone (never downloaded), or None."""
    root_rotation: Literal["6d", "euler"] = "6d"
    """PoseNet's root-rotation output (DefNet ignores it): ``6d``, two matrix columns
    orthonormalised by Gram-Schmidt (Zhou et al., CVPR 2019: continuous, no gimbal lock), or
    ``euler``, the paper's three angles. Relative to cameras on a ring, the root's Euler angles
    jump by up to 180 degrees between neighbouring cameras and pass through gimbal lock
    (docs/training.md), which the regression cannot follow."""

    def __post_init__(self) -> None:
        if self.backbone not in BACKBONES:
            raise ConfigError(f"network backbone {self.backbone!r} is not one of "
                              f"{sorted(BACKBONES)}")
        if self.root_rotation not in ("6d", "euler"):
            raise ConfigError(f"network root_rotation must be 6d or euler, got "
                              f"{self.root_rotation!r}")
        if self.norm not in ("batch", "frozen", "group"):
            raise ConfigError(f"network norm must be batch, frozen or group, got {self.norm!r}")
        if not 32 <= self.input_size_px <= 1024:
            raise ConfigError(f"network input_size_px must be in [32, 1024], got "
                              f"{self.input_size_px}")


class FrozenBatchNorm2d(nn.Module):
    """BatchNorm2d with fixed statistics and affine parameters: ``y = (x - mean) / sqrt(var +
    eps) * weight + bias``, the same in training and evaluation."""

    # buffers (register_buffer), declared for the type checker
    weight: torch.Tensor
    bias: torch.Tensor
    running_mean: torch.Tensor
    running_var: torch.Tensor

    def __init__(self, bn: nn.BatchNorm2d) -> None:
        super().__init__()
        self.eps = bn.eps
        for name in ("weight", "bias", "running_mean", "running_var"):
            self.register_buffer(name, getattr(bn, name).detach().clone())

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        scale = self.weight * torch.rsqrt(self.running_var + self.eps)
        shift = self.bias - self.running_mean * scale
        return x * scale[None, :, None, None] + shift[None, :, None, None]


def _replace_norm(module: nn.Module, norm: str) -> None:
    for name, child in module.named_children():
        if isinstance(child, nn.BatchNorm2d):
            if norm == "frozen":
                setattr(module, name, FrozenBatchNorm2d(child))
            elif norm == "group":
                gn = nn.GroupNorm(min(32, child.num_features), child.num_features)
                with torch.no_grad():
                    gn.weight.copy_(child.weight)
                    gn.bias.copy_(child.bias)
                setattr(module, name, gn)
        else:
            _replace_norm(child, norm)


def load_state_file(path: Path) -> dict[str, torch.Tensor]:
    """A state dict from safetensors or a weights-only torch file (never a pickle)."""
    if not path.is_file():
        raise FileFormatError(path, "weights file not found")
    try:
        if path.suffix == ".safetensors":
            from safetensors.torch import load_file

            return load_file(str(path))
        state = torch.load(path, map_location="cpu", weights_only=True)
    except pickle.UnpicklingError as err:
        # torch's message is many lines and suggests weights_only=False: never do that here
        named = re.search(r"GLOBAL (\S+)", str(err))
        raise FileFormatError(path, "refused: the file holds pickled Python objects"
                                    + (f" ({named.group(1)})" if named else "")
                                    + ", not only tensors, and the suite never unpickles; save "
                                      "the state dict as safetensors, or with torch.save of "
                                      "tensors only") from None
    except Exception as err:  # noqa: BLE001 - any reader failure is a bad file
        first = (str(err).strip().splitlines() or [""])[0]
        raise FileFormatError(path, f"cannot read weights ({type(err).__name__}: {first})"
                              ) from None
    if isinstance(state, dict) and "state_dict" in state and isinstance(state["state_dict"], dict):
        state = state["state_dict"]
    if not isinstance(state, dict):
        raise FileFormatError(path, "expected a state dict of tensors")
    return state


class Backbone(nn.Module):
    """ImageNet normalisation, resize to the configured input, torchvision ResNet trunk; returns
    (B, F) pooled features."""

    # (1, 3, 1, 1) buffers (register_buffer), declared for the type checker
    mean: torch.Tensor
    std: torch.Tensor

    def __init__(self, cfg: NetworkConfig) -> None:
        super().__init__()
        import torchvision

        net = getattr(torchvision.models, cfg.backbone)(weights=None)
        if cfg.pretrained:
            path = Path(cfg.pretrained)
            state = load_state_file(path)
            state = {k: v for k, v in state.items() if not k.startswith("fc.")}
            missing, unexpected = net.load_state_dict(state, strict=False)
            missing = [k for k in missing if not k.startswith("fc.")]
            if missing or unexpected:
                raise FileFormatError(path, f"not {cfg.backbone} weights: {len(missing)} "
                                            f"missing and {len(unexpected)} unexpected tensors "
                                            f"(first: {(missing or unexpected)[0]})")
        net.fc = nn.Identity()
        _replace_norm(net, cfg.norm)
        self.trunk = net
        self.size = cfg.input_size_px
        self.features = BACKBONES[cfg.backbone]
        self.register_buffer("mean", torch.tensor(IMAGENET_MEAN).view(1, 3, 1, 1),
                             persistent=False)
        self.register_buffer("std", torch.tensor(IMAGENET_STD).view(1, 3, 1, 1),
                             persistent=False)

    def forward(self, image: torch.Tensor) -> torch.Tensor:
        """image: (B, 3, S, S) RGB in [0, 1] -> (B, F)."""
        if image.dim() != 4 or image.shape[1] != 3:
            raise ConfigError(f"network input must be (B, 3, S, S), got {tuple(image.shape)}")
        if image.shape[-1] != self.size or image.shape[-2] != self.size:
            image = nn.functional.interpolate(image, size=(self.size, self.size),
                                              mode="bilinear", align_corners=False,
                                              antialias=image.shape[-1] > self.size)
        return self.trunk((image - self.mean) / self.std)


def make_backbone(cfg: NetworkConfig) -> Backbone:
    """The backbone of ``cfg`` (random init unless ``cfg.pretrained``)."""
    return Backbone(cfg)
