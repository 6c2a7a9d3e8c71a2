"""``studio train`` end to end on the small simulated training set: the model folder, the
validation metrics, exact resume, a diverging run, and bad input."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest
import torch

from deepcap.character import load_character
from deepcap.networks.model import check_subject, load_model
from deepcap.train import trainer as trainer_module
from deepcap.train.trainer import TrainingDiverged, TrainJob, train
from rig.cli.main import main
from rig.errors import ConfigError
from rig.formats.yamlio import dump_yaml, load_yaml
from tests.deepcap.train.conftest import tiny_config

TOTAL_STEPS = 11
"""tiny_config: 4 + 2 + 2 PoseNet steps, 3 DefNet steps."""


def losses(model: Path) -> list[tuple[int, str, float]]:
    lines = (model / "logs" / "train_log.jsonl").read_text().splitlines()
    return [(r["step"], r["phase"], r["loss"]) for r in map(json.loads, lines)]


def test_the_model_folder_holds_both_networks_and_what_infer_needs(trained):
    m = load_yaml(trained / "model.yaml")
    assert m["format"] == "studio-model/1"
    assert m["networks"]["posenet"]["outputs"] == {"theta": 27, "alpha": 6}  # 6D root
    assert m["networks"]["posenet"]["root_rotation"] == "6d"
    assert m["networks"]["defnet"]["outputs"]["A"] == m["subject"]["n_nodes"]
    assert (trained / "subject" / "subject.yaml").is_file()
    assert load_yaml(trained / "config.yaml")["posenet"]["batch_size"] == 4
    model = load_model(trained)
    character = load_character(trained / "subject")
    check_subject(m, character, trained)
    x = torch.rand(2, 3, 256, 256)
    theta, alpha = model.posenet(x)
    A, T = model.defnet(x)
    assert theta.shape == (2, 27) and A.shape == (2, character.n_nodes, 3)
    assert torch.isfinite(theta).all() and torch.isfinite(A).all()
    # every step is logged, and the validation ran against the truth for both networks
    assert [s for s, _, _ in losses(trained)] == list(range(TOTAL_STEPS))
    v = m["training"]["validation"]
    assert {"GLE_mm", "MPJPE_mm", "3DPCK", "AUC", "AMVIoU_posenet"} <= set(v["posenet"])
    assert {"AMVIoU", "SVIoU", "RVIoU"} <= set(v["defnet"])
    assert 0 <= v["defnet"]["AMVIoU"] <= 100
    assert list((trained / "logs").glob("events.out.tfevents.*"))


def test_a_model_of_another_subject_is_refused_by_name(trained, character64):
    with pytest.raises(ConfigError, match="trained for subject 'sim'"):
        check_subject(load_yaml(trained / "model.yaml"), character64, trained)


def test_a_resumed_run_equals_the_uninterrupted_one(train_dataset, trained, config_file,
                                                     tmp_path, capsys):
    out = tmp_path / "resumed"
    base = ["train", str(train_dataset), "-o", str(out), "--config", str(config_file),
            "--device", "cpu"]
    # stopped inside PoseNet's second stage, then inside DefNet's training, then finished
    assert main([*base, "--stop-after", "5"]) == 0
    assert "stopped after step 5" in capsys.readouterr().out
    assert not (out / "model.yaml").exists()
    assert main(base) == 2  # checkpoints and no --resume: refused
    assert "--resume" in capsys.readouterr().err
    assert main([*base, "--resume", "--stop-after", "10"]) == 0
    assert main([*base, "--resume"]) == 0
    assert losses(out) == losses(trained)  # bit for bit on the CPU
    a = load_model(out).posenet.state_dict()
    b = load_model(trained).posenet.state_dict()
    assert all(torch.equal(a[k], b[k]) for k in a)


def test_resuming_with_other_settings_is_refused(train_dataset, tmp_path, capsys):
    out = tmp_path / "m"
    f1, f2 = tmp_path / "a.yaml", tmp_path / "b.yaml"
    f1.write_text(dump_yaml(tiny_config().to_dict()))
    f2.write_text(dump_yaml(tiny_config(seed=7).to_dict()))
    assert main(["train", str(train_dataset), "-o", str(out), "--config", str(f1),
                 "--stop-after", "1"]) == 0
    capsys.readouterr()
    assert main(["train", str(train_dataset), "-o", str(out), "--config", str(f2),
                 "--resume"]) == 2
    err = capsys.readouterr().err
    assert "other settings" in err and "seed" in err and "Traceback" not in err


def test_a_diverging_loss_stops_with_the_term_named_and_the_checkpoint_kept(
        train_dataset, tmp_path, monkeypatch):
    real = trainer_module.posenet_objective
    calls = [0]

    def poisoned(*args, **kw):
        total, terms = real(*args, **kw)
        calls[0] += 1
        if calls[0] == 5:  # step 4: after the checkpoint of step 3
            terms = {**terms, "keypoints": terms["keypoints"] * float("nan")}
            total = total * float("nan")
        return total, terms

    monkeypatch.setattr(trainer_module, "posenet_objective", poisoned)
    out = tmp_path / "nan"
    with pytest.raises(TrainingDiverged, match="posenet-2 step 4: the keypoints loss"):
        train(TrainJob(train_dataset, out, tiny_config(), progress=False))
    # the end of stage 1 (step 4) is the newest checkpoint: nothing after the NaN was written
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == [
        "step_000000003.safetensors", "step_000000004.safetensors"]
    assert not (out / "model.yaml").exists()


@pytest.mark.parametrize("argv, words", [
    (["--stage", "both"], "--stage"),
    (["--device", "cuda"], "cuda") if not torch.cuda.is_available() else (["--stage", "x"],
                                                                          "--stage"),
])
def test_bad_arguments_give_one_line(train_dataset, tmp_path, capsys, argv, words):
    assert main(["train", str(train_dataset), "-o", str(tmp_path / "m"), *argv]) == 2
    err = capsys.readouterr().err.strip()
    assert words in err and len(err.splitlines()) == 1


def test_a_recording_or_missing_folder_is_not_a_training_set(tmp_path, capsys):
    assert main(["train", str(tmp_path / "nothing"), "-o", str(tmp_path / "m")]) == 2
    assert "not a training set" in capsys.readouterr().err


def test_defnet_alone_needs_a_trained_posenet(train_dataset, tmp_path, capsys):
    assert main(["train", str(train_dataset), "-o", str(tmp_path / "m"), "--stage",
                 "defnet"]) == 2
    assert "--stage posenet" in capsys.readouterr().err


def test_defnet_continues_a_posenet_only_run_without_resume(train_dataset, config_file,
                                                            tmp_path):
    """--stage posenet, then --stage defnet into the same folder: DefNet trains on the frozen
    PoseNet that the first run wrote, bit for bit."""
    from safetensors.torch import load_file

    out = tmp_path / "m"
    base = ["train", str(train_dataset), "-o", str(out), "--config", str(config_file),
            "--device", "cpu"]
    assert main([*base, "--stage", "posenet"]) == 0
    pose = load_file(out / "posenet.safetensors")
    assert main([*base, "--stage", "defnet"]) == 0
    after = load_file(out / "posenet.safetensors")
    assert pose.keys() == after.keys() and all(torch.equal(pose[k], after[k]) for k in pose)
    assert (out / "defnet.safetensors").is_file()
    assert "defnet" in load_yaml(out / "model.yaml")["networks"]


def test_validation_holds_out_the_last_frames(train_dataset):
    from deepcap.data.loader import DatasetReader
    from deepcap.train.trainer import split_samples

    r = DatasetReader(train_dataset)
    tr, va = split_samples(r, tiny_config(validation_fraction=0.2))
    assert set(r.index[va, 0]) == {int(r.frames[-1])}
    assert not set(r.index[tr, 0]) & set(r.index[va, 0])
    tr, va = split_samples(r, tiny_config(validation_camera="cam01"))
    assert set(r.index[va, 1]) == {1} and 1 not in set(r.index[tr, 1])
    with pytest.raises(ConfigError, match="cam99"):
        split_samples(r, tiny_config(validation_camera="cam99"))
    assert np.all(np.sort(np.concatenate([tr, va])) == np.arange(len(r)))
