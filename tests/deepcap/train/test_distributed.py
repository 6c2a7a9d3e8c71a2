"""Training under torchrun: two CPU processes (gloo) compute the gradients of one process with
the same global batch, and only rank 0 writes."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import torch

from deepcap.networks.model import load_model
from deepcap.train.config import DefNetTraining, PoseNetTraining, PoseStageConfig
from rig.cli.main import main
from rig.formats.yamlio import dump_yaml
from tests.deepcap.train.conftest import tiny_config

GRAD_RTOL = 1e-4
"""Gradient norms agree to float32 summation order (the all-reduce adds in another order)."""


def _log(model: Path) -> list[dict]:
    return [json.loads(x) for x in (model / "logs" / "train_log.jsonl").read_text().splitlines()]


def _torchrun(train_dataset: Path, out: Path, config: Path, *args: str) -> None:
    env = {**os.environ, "OMP_NUM_THREADS": "1", "PYTHONPATH": str(Path.cwd())}
    run = subprocess.run(
        [sys.executable, "-m", "torch.distributed.run", "--standalone", "--nproc-per-node", "2",
         "-m", "deepcap.train", str(train_dataset), "-o", str(out), "--config", str(config),
         "--device", "cpu", *args], env=env, capture_output=True, text=True, timeout=600)
    assert run.returncode == 0, run.stderr[-3000:]


def _same_steps(a: list[dict], b: list[dict], steps: list[int]) -> None:
    assert [r["step"] for r in a] == [r["step"] for r in b] == steps
    for ra, rb in zip(a, b):  # the global batch's loss and gradient, step by step
        assert np.isclose(ra["grad_norm"], rb["grad_norm"], rtol=GRAD_RTOL), (ra, rb)
        assert np.isclose(ra["loss"], rb["loss"], rtol=GRAD_RTOL), (ra, rb)


def test_two_processes_train_like_one_with_the_same_global_batch(train_dataset, tmp_path):
    """PoseNet's steps, then DefNet's steps from one and the same PoseNet. (DefNet is compared
    from identical PoseNet weights: the PoseNets of the two runs differ in the last float32
    bits, and the silhouette loss's boundary set is discrete, so one vertex in or out of it
    would move DefNet's first loss by more than the summation order does.)"""
    import shutil

    cfg = tiny_config(
        posenet=PoseNetTraining(stages=[PoseStageConfig(3, 1e-3, 0.01, [[0.0, 1.0]])],
                                batch_size=4),
        defnet=DefNetTraining(iterations=2, batch_size=2, learning_rate=1e-4),
        validation_fraction=0.0, checkpoint_every=100)
    f = tmp_path / "ddp.yaml"
    f.write_text(dump_yaml(cfg.to_dict()))
    one, two = tmp_path / "one", tmp_path / "two"
    assert main(["train", str(train_dataset), "-o", str(one), "--config", str(f), "--stage",
                 "posenet"]) == 0
    _torchrun(train_dataset, two, f, "--stage", "posenet")
    _same_steps(_log(one), _log(two), [0, 1, 2])
    wa, wb = load_model(one).posenet.state_dict(), load_model(two).posenet.state_dict()
    assert torch.allclose(wa["head.bias"], wb["head.bias"], atol=1e-5)
    # rank 0 alone logs and checkpoints: one TensorBoard file, one set of checkpoints
    assert len(list((two / "logs").glob("events.out.tfevents.*"))) == 1
    assert len(list((two / "checkpoints").iterdir())) == len(list(
        (one / "checkpoints").iterdir()))
    def1, def2 = tmp_path / "def1", tmp_path / "def2"
    shutil.copytree(one, def1)
    shutil.copytree(one, def2)
    assert main(["train", str(train_dataset), "-o", str(def1), "--config", str(f), "--stage",
                 "defnet"]) == 0
    _torchrun(train_dataset, def2, f, "--stage", "defnet")
    _same_steps([r for r in _log(def1) if r["phase"] == "defnet"],
                [r for r in _log(def2) if r["phase"] == "defnet"], [3, 4])
    da, db = load_model(def1).defnet.state_dict(), load_model(def2).defnet.state_dict()
    assert torch.allclose(da["head.bias"], db["head.bias"], atol=1e-5)
