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
    assert theta.shape == (2, character64.n_dofs) and alpha.shape == (2, 3, 3)
    assert A.shape == T.shape == (2, character64.n_nodes, 3)
    # zero-initialised heads: the rest pose, the identity root (or the set bias), no deformation
    assert torch.all(theta == 0) and torch.all(A == 0) and torch.all(T == 0)
    assert torch.allclose(alpha, torch.eye(3).expand(2, 3, 3))
    from rig.geometry.torch_ops import euler_xyz_to_matrix

    e = torch.tensor([0.1, -0.2, 0.3])
    pose.set_output_bias(alpha=e)
    assert torch.allclose(pose(x)[1], euler_xyz_to_matrix(e).expand(2, 3, 3), atol=1e-6)
    paper = PoseNet(character64.n_dofs, NetworkConfig("resnet18", 32, "group",
                                                      root_rotation="euler"))
    assert paper(x)[1].shape == (2, 3)
    paper.set_output_bias(alpha=e)
    assert torch.allclose(paper(x)[1], e.expand(2, 3))


def test_the_6d_root_follows_a_rotation_through_gimbal_lock():
    """Zhou et al.'s continuity, the reason for the 6D default: a yaw sweep of the upright root
    past b = 90 degrees moves the 6D outputs continuously while the Euler angles jump."""
    from rig.geometry.torch_ops import euler_xyz_to_matrix, matrix_to_euler_xyz

    yaw = torch.linspace(0, 2 * torch.pi, 721, dtype=torch.float64)
    upright = euler_xyz_to_matrix(torch.tensor([torch.pi / 2, 0.0, 0.0], dtype=torch.float64))
    Ry = euler_xyz_to_matrix(torch.stack([0 * yaw, yaw, 0 * yaw], -1))
    R = Ry @ upright
    six = R[..., :2].reshape(-1, 6)
    euler = matrix_to_euler_xyz(R)
    assert (six.diff(dim=0).abs().max() < 0.01).item()
    assert (euler.diff(dim=0).abs().max() > 3.0).item()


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
