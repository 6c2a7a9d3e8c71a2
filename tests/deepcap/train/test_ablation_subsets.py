"""The training options behind the paper's Table 3 ablations: ``train_cameras`` (only those
cameras supervise and are inputs) and ``frame_fraction`` (the first part of the frames)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from deepcap.data.loader import DatasetReader, StudioTrainingDataset, frame_views
from deepcap.train.trainer import split_samples
from rig.cli.main import main
from rig.errors import ConfigError
from rig.formats.yamlio import dump_yaml, load_yaml
from tests.deepcap.train.conftest import tiny_config


def test_the_split_keeps_the_training_cameras_and_the_first_frames(train_dataset):
    r = DatasetReader(train_dataset)
    cfg = tiny_config(validation_camera="cam01", train_cameras=["cam00", "cam02"],
                      frame_fraction=0.5)
    tr, va = split_samples(r, cfg)
    assert set(r.index[tr, 1]) == {0, 2}
    assert set(r.index[va, 1]) == {1}
    half = r.frames[: int(round(0.5 * len(r.frames)))]
    assert set(r.index[tr, 0]) == set(half.tolist())
    # every kept (frame, camera) pair is there: nothing else was dropped
    assert len(tr) == int(np.isin(r.index[:, 0], half).sum() / len(r.camera_names) * 2)
    # with the validation held out by frames, the fraction is of the remaining frames
    tr, va = split_samples(r, tiny_config(validation_fraction=0.2, frame_fraction=0.25))
    kept = np.unique(r.index[tr, 0])
    assert len(kept) == max(1, round(0.25 * (len(r.frames) - 1)))
    assert kept.max() < r.index[va, 0].min()
    with pytest.raises(ConfigError, match="cam99"):
        split_samples(r, tiny_config(train_cameras=["cam00", "cam99"]))
    with pytest.raises(ConfigError, match="no training samples"):
        split_samples(r, tiny_config(validation_camera="cam01", train_cameras=["cam01"]))


@pytest.mark.parametrize("bad", [{"frame_fraction": 0.0}, {"frame_fraction": 1.5},
                                 {"train_cameras": []}, {"train_cameras": ["cam00", "cam00"]}])
def test_bad_subsets_are_refused(bad):
    with pytest.raises(ConfigError):
        tiny_config(**bad).__post_init__()


def test_masked_cameras_read_as_missing_and_the_others_are_unchanged(train_dataset):
    r = DatasetReader(train_dataset)
    C = len(r.camera_names)
    keep = np.zeros(C, bool)
    keep[[0, 3]] = True
    for row in range(len(r.frames)):
        full, part = frame_views(r, row), frame_views(r, row, cameras=keep)
        assert part["views"].tolist() == (full["views"].numpy() & keep).tolist()
        for k in ("keypoints", "confidence", "dt", "dt_scale", "dt_offset", "dt_K"):
            assert torch.equal(part[k][keep], full[k][keep]), k
            assert not part[k][~keep].any(), k
    ds = StudioTrainingDataset(train_dataset, None, cameras=keep)
    s = ds[int(r.table[0, 3])]
    assert s["confidence"][~torch.from_numpy(keep)].sum() == 0 and s["views"].sum() == 2


def test_one_camera_trains_and_starts_upright_in_that_camera(train_dataset, tmp_path):
    """One camera: nothing to triangulate, so the root starts at the template's orientation
    (init module docstring): PoseNet's first alpha is R_cam_world of that camera."""
    from deepcap.character import load_character
    from deepcap.layers.character_model import CharacterModel
    from deepcap.track.run import cameras_from_dataset
    from deepcap.train.initial_pose import initial_pose_bias
    from deepcap.train.trainer import camera_mask
    from rig.geometry.torch_ops import matrix_to_euler_xyz

    cfg = tiny_config(validation_camera="cam01", train_cameras=["cam02"], frame_fraction=0.5)
    d = cfg.to_dict()
    d["posenet"]["stages"] = [dict(d["posenet"]["stages"][0], iterations=2)]
    d["defnet"]["iterations"] = 1
    f = tmp_path / "one.yaml"
    f.write_text(dump_yaml(d))
    out = tmp_path / "model"
    assert main(["train", str(train_dataset), "-o", str(out), "--config", str(f),
                 "--device", "cpu"]) == 0
    saved = load_yaml(out / "config.yaml")
    assert saved["train_cameras"] == ["cam02"] and saved["frame_fraction"] == 0.5
    assert load_yaml(out / "model.yaml")["networks"]["defnet"]
    # the initial root bias: that camera's rotation (the camera model is the reference)
    r = DatasetReader(train_dataset)
    character = load_character(train_dataset / "subject", dtype=torch.float64)
    model = CharacterModel(character, cameras_from_dataset(r, torch.float64, "cpu"), 0.4)
    tr, _ = split_samples(r, cfg)
    _, alpha = initial_pose_bias(model, r, tr, fit_iterations=0, cameras=camera_mask(r, cfg))
    R = torch.as_tensor(r.cameras()["R_cam_world"][2], dtype=torch.float64)
    assert torch.allclose(alpha, matrix_to_euler_xyz(R), atol=1e-9)
    # and with every camera the root comes from triangulation instead: another rotation
    _, alpha_all = initial_pose_bias(model, r, tr, fit_iterations=0)
    assert not torch.allclose(alpha_all, alpha, atol=1e-3)
