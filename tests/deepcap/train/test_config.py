"""The training config: the paper's numbers, the small profile, YAML overrides and refusals."""

from __future__ import annotations

import pytest

from deepcap.train.config import load_config, paper_profile, small_profile
from rig.errors import ConfigError


def test_the_paper_profile_holds_the_papers_schedule():
    cfg = paper_profile()
    st = cfg.posenet.stages
    assert [s.iterations for s in st] == [120_000] * 3
    assert [s.learning_rate for s in st] == [1e-5, 1e-6, 1e-6]
    assert [s.w_keypoints for s in st] == [0.01, 1e-4, 1e-5]
    assert cfg.posenet.batch_size == 90 and cfg.defnet.batch_size == 50
    d = cfg.defnet
    assert (d.iterations, d.learning_rate, d.w_silhouette, d.w_kpgraph, d.w_arap) == (
        120_000, 1e-5, 1000.0, 0.05, 1500.0)
    assert cfg.posenet_network.backbone == "resnet50" and cfg.posenet_network.input_size_px == 256
    assert cfg.min_confidence == 0.4


def test_a_yaml_file_overrides_the_profile(tmp_path):
    f = tmp_path / "train.yaml"
    f.write_text("profile: small\nposenet: {batch_size: 6}\ndefnet: {w_arap: 10}\n"
                 "posenet_network: {backbone: resnet34}\n")
    cfg = load_config(f)
    assert cfg.profile == "small" and cfg.posenet.batch_size == 6
    assert cfg.defnet.w_arap == 10.0 and cfg.defnet.iterations == small_profile().defnet.iterations
    assert cfg.posenet_network.backbone == "resnet34"
    assert len(cfg.posenet.stages) == 3
    # the command-line profile wins over the file's
    assert load_config(f, "paper").posenet.stages[0].iterations == 120_000


@pytest.mark.parametrize("text, words", [
    ("posenet: {batchsize: 4}\n", "batchsize"),
    ("defnet: {iterations: many}\n", "defnet.iterations"),
    ("posenet_network: {backbone: vgg}\n", "vgg"),
    ("profile: huge\n", "profile"),
    ("validation_fraction: 1.5\n", "validation_fraction"),
    ("- a list\n", "mapping"),
])
def test_bad_settings_are_refused_by_name(tmp_path, text, words):
    f = tmp_path / "train.yaml"
    f.write_text(text)
    with pytest.raises(ConfigError, match=words):
        load_config(f)
