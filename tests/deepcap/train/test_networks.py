"""PoseNet and DefNet: sizes from the subject, starting outputs, weights files."""

from __future__ import annotations

import pytest
import torch

from deepcap.networks import DefNet, NetworkConfig, PoseNet
from deepcap.networks.backbone import FrozenBatchNorm2d, load_state_file
from rig.errors import ConfigError, FileFormatError

SMALL = NetworkConfig(backbone="resnet18", input_size_px=32, norm="group")


def test_output_sizes_come_from_the_subject(character64):
    torch.manual_seed(0)
    pose = PoseNet(character64.n_dofs, SMALL)
    deform = DefNet(character64.n_nodes, SMALL)
    x = torch.rand(2, 3, 64, 64)  # resized to the configured input inside
    theta, alpha = pose(x)
    A, T = deform(x)
    assert theta.shape == (2, character64.n_dofs) and alpha.shape == (2, 3)
    assert A.shape == T.shape == (2, character64.n_nodes, 3)
    # zero-initialised heads: the rest pose (plus the set bias) and no deformation
    assert torch.all(theta == 0) and torch.all(A == 0) and torch.all(T == 0)
    pose.set_output_bias(alpha=torch.tensor([0.1, -0.2, 0.3]))
    assert torch.allclose(pose(x)[1], torch.tensor([[0.1, -0.2, 0.3]] * 2))


def test_frozen_batchnorm_equals_batchnorm_in_eval_mode():
    bn = torch.nn.BatchNorm2d(4)
    with torch.no_grad():
        bn.running_mean.copy_(torch.randn(4))
        bn.running_var.copy_(torch.rand(4) + 0.5)
        bn.weight.copy_(torch.randn(4))
        bn.bias.copy_(torch.randn(4))
    x = torch.randn(3, 4, 5, 5)
    assert torch.allclose(FrozenBatchNorm2d(bn)(x), bn.eval()(x), atol=1e-6)


def test_imagenet_weights_load_from_a_local_file_only(tmp_path):
    import torchvision
    from safetensors.torch import save_file

    ref = torchvision.models.resnet18(weights=None)
    f = tmp_path / "resnet18.safetensors"
    save_file({k: v.contiguous() for k, v in ref.state_dict().items()}, str(f))
    net = PoseNet(5, NetworkConfig("resnet18", 32, "batch", pretrained=str(f)))
    got = net.backbone.trunk.state_dict()
    assert torch.equal(got["layer1.0.conv1.weight"], ref.state_dict()["layer1.0.conv1.weight"])
    # weights of another architecture, and a file that is not a weights file, are refused
    with pytest.raises(FileFormatError, match="not resnet34 weights"):
        PoseNet(5, NetworkConfig("resnet34", 32, "batch", pretrained=str(f)))
    bad = tmp_path / "bad.pth"
    bad.write_bytes(b"\x80\x04not a pickle of tensors")
    with pytest.raises(FileFormatError, match="bad.pth"):
        load_state_file(bad)
    with pytest.raises(ConfigError):
        NetworkConfig(backbone="vgg16")
