"""Inference speed benchmark (issue "Deploy a subject model"): ``studio infer``'s whole pipeline
per frame, as a ratio to the two bare backbone forwards (PoseNet's and DefNet's) on the same
crops in the same run.

The networks are the paper's size (ResNet-50 at 256 x 256, BatchNorm, ``paper`` profile) with
their random initialisation: speed does not depend on the weights, and a trained paper model
does not fit a CPU session. The subject, the held-out take and its inputs are a ``studio demo``
folder's (default ``out/demo``, else ``out/quick``; made with ``studio demo --quick`` when
neither exists), so every input comes from the suite's own stages. Rows:

- **pipeline**: ``run_inference`` from the frames on disk to ``result.npz`` (frame decoding, the
  crop, both networks, kinematics, the single-view alignment, the deformation layer, the
  5-frame smoothing, the atomic write), with the demo's keypoints and masks given; per frame as
  the difference between a run of two batches and a run of one, so the fixed cost of a run
  (reading the model and subject) is reported apart;
- **peer**: ``posenet.backbone`` and ``defnet.backbone`` forwards (no heads, no grad) on the
  pipeline's own crops, the same batch size;
- ``overhead = pipeline / peer - 1`` (goal: under 15 %).

The one-off inputs (keying, MediaPipe) are timed separately, per frame, because a user who
already has masks and keypoints does not pay them. Writes ``OUT/infer.json`` and prints a table;
asserts nothing. Compare ratios, not seconds: the machine may be shared.

    .venv/bin/python -m bench.bench_infer [--demo out/demo] [--out bench/results] [--quick]
"""

from __future__ import annotations

import argparse
import copy
import json
import platform
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from rig.fileio import atomic_write_text
from rig.formats.arrays import read_npz

CAMERA = "cam05"


def _demo(demo: Path | None) -> Path:
    for d in ([demo] if demo else [Path("out/demo"), Path("out/quick")]):
        if (d / "model" / "model.yaml").is_file() and (d / "heldout").is_dir():
            return d
    d = demo or Path("out/quick")
    subprocess.run([sys.executable, "-m", "rig.cli.main", "demo", "--quick", "--out", str(d),
                    "--until", "infer"], check=True)
    return d


def paper_sized(model_dir: Path):
    """The demo model's subject with the paper's networks (random init, eval mode)."""
    from deepcap.networks.backbone import NetworkConfig
    from deepcap.networks.model import SubjectModel, load_model
    from deepcap.networks.regressors import DefNet, PoseNet

    small = load_model(model_dir)
    torch.manual_seed(0)
    cfg = NetworkConfig(backbone="resnet50", input_size_px=256, norm="batch")
    posenet = PoseNet(small.posenet.n_dofs, cfg).eval()
    defnet = DefNet(small.defnet.n_nodes, cfg, 0.1).eval()
    manifest = copy.deepcopy(small.manifest)
    for name in ("posenet", "defnet"):
        manifest["networks"][name].update({"backbone": "resnet50", "input_size_px": 256,
                                           "norm": "batch"})
    return SubjectModel(small.folder, manifest, posenet, defnet)


def main(out_dir: str | Path = "bench/results", quick: bool = False,
         demo: Path | None = None, batch: int = 8) -> dict:
    from deepcap.infer.run import InferJob, run_inference
    from deepcap.networks.model import load_model

    out_dir = Path(out_dir)
    d = _demo(demo)
    heldout = d / "heldout"
    batch = min(batch, 4) if quick else batch
    n = 2 * batch
    model = paper_sized(d / "model")
    with tempfile.TemporaryDirectory(prefix="bench_infer_") as tmp:
        tmp = Path(tmp)
        # the inputs a user may not have: keyed masks and MediaPipe keypoints, made once
        t0 = time.perf_counter()
        prep = InferJob(d / "model", heldout, tmp / "prep", camera=CAMERA,
                        calibration=d / "calibration.yaml", key=True, frames=(0, n),
                        batch_size=batch)
        run_inference(prep, model=load_model(d / "model"))
        prep_s = time.perf_counter() - t0
        kp, masks = tmp / "prep" / "inputs" / "keypoints.npz", tmp / "prep" / "inputs" / "masks"

        def timed(count: int) -> tuple[float, dict]:
            job = InferJob(d / "model", heldout, tmp / f"run{count}", camera=CAMERA,
                           calibration=d / "calibration.yaml", masks=masks, keypoints=kp,
                           frames=(0, count), batch_size=batch, force=True)
            run_inference(job, model=model)  # warm-up: caches, the allocator
            best, res = float("inf"), {}
            for _ in range(2 if quick else 5):
                t0 = time.perf_counter()
                res = run_inference(job, model=model)
                best = min(best, time.perf_counter() - t0)
            return best, res

        # the per-frame cost is the difference of two runs (one batch, two batches): the
        # fixed cost of a run (reading the model and the subject, hashing) cancels out
        t_one, _ = timed(batch)
        t_two, res = timed(2 * batch)
        done = int(res["frames"]["processed"])
        if done != 2 * batch:
            raise SystemExit(f"{heldout}: {done} frames processed, the benchmark needs "
                             f"{2 * batch}")
        startup_s = 2 * t_one - t_two
        times = [t_two - t_one]
        crops = read_npz(tmp / f"run{2 * batch}" / "result.npz", ("crops",))["crops"]
        from deepcap.infer.inputs import open_inputs
        from rig.geometry.crops import person_crop

        inputs = open_inputs(heldout, tmp / "peer", camera=CAMERA,
                             calibration=d / "calibration.yaml", masks=masks, keypoints=kp,
                             frames=(0, n))
        imgs = []
        for i in range(batch, 2 * batch):  # the frames of the second batch
            f = inputs.frames[i]
            uv, c = inputs.keypoints_uv[i], inputs.keypoints_confidence[i]
            ok = (c >= 0.4) & np.isfinite(uv).all(-1)
            crop, _, _ = person_crop(inputs.source.read_rgb(CAMERA, int(f)),
                                     inputs.mask(int(f)), uv[ok], 256, 0.1)
            imgs.append(crop)
        x_all = torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2).float() / 255
        peer = []
        with torch.no_grad():
            for _ in range(2 if quick else 5):
                t0 = time.perf_counter()
                for s in range(0, len(x_all), batch):
                    x = x_all[s:s + batch]
                    model.posenet.backbone(x)
                    model.defnet.backbone(x)
                peer.append(time.perf_counter() - t0)
    pipe_s, peer_s = times[0] / batch, min(peer) / batch
    result = {
        "benchmark": "infer", "demo": str(d), "frames": done, "batch": batch,
        "networks": "posenet + defnet, resnet50 at 256 px (random init)",
        "machine": {"cpus": torch.get_num_threads(), "platform": platform.platform(),
                    "torch": torch.__version__},
        "pipeline_s_per_frame": pipe_s, "pipeline_startup_s": startup_s, "peer_backbones_s_per_frame": peer_s,
        "overhead": pipe_s / peer_s - 1.0,
        "inputs_keying_and_mediapipe_s_per_frame": prep_s / max(done, 1),
        "crops_shape": list(crops.shape),
        "summary": {"infer: pipeline ms/frame (ResNet-50 x2, CPU)": round(pipe_s * 1e3, 1),
                    "infer: overhead over the bare backbones": round(pipe_s / peer_s - 1.0, 3)},
    }
    out_dir.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out_dir / "infer.json", json.dumps(result, indent=2) + "\n")
    print(f"\n{'row':40s} {'s / frame':>10s}")
    print(f"{'pipeline (studio infer, inputs given)':40s} {pipe_s:10.3f}")
    print(f"{'peer: the two bare backbone forwards':40s} {peer_s:10.3f}")
    print(f"{'(once per run: model, subject, checks)':40s} {startup_s:10.3f} s")
    print(f"{'overhead':40s} {100 * (pipe_s / peer_s - 1):9.1f}%")
    print(f"{'inputs once: keying + MediaPipe (+ small model)':40s} "
          f"{prep_s / max(done, 1):10.3f}")
    print(f"wrote {out_dir / 'infer.json'}")
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demo", type=Path, default=None)
    ap.add_argument("--out", type=Path, default=Path("bench/results"))
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--batch", type=int, default=8)
    a = ap.parse_args()
    main(a.out, a.quick, a.demo, a.batch)
