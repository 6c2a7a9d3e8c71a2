"""Subject-model benchmark (issues 12 and 13): what the trained PoseNet and DefNet buy, on the
suite's own outputs.

Input: a ``studio demo`` folder (default ``out/demo``, made with ``studio demo --quick`` when it
holds no trained model). Every stage there ran on the previous stage's output (estimated
calibration, keyed masks, MediaPipe keypoints, the template built from the T-pose photos); the
simulator's truth is read here only to score. Two test sets, both through a camera whose views
were never a network input in training (``validation_camera``):

- **studio**: the training session's frames that the multi-view baseline tracked, seen from the
  held-out camera. Rows: the multi-view baseline (``studio track``, every camera), PoseNet
  monocular, PoseNet + DefNet, and a trivial baseline: the training set's mean articulation (the
  mean of the baseline's joint angles over the session) with PoseNet's root rotation, aligned
  the same way (Eqs. 4-5 on the input camera's keypoints).
- **held-out take**: another motion in another look (paint, light, lens), the demo's
  ``heldout/``: the mean-pose baseline, PoseNet, PoseNet + DefNet, and the fine-tuned model.

Metrics (docs/evaluation.md): GLE, MPJPE (Procrustes), 3DPCK, AUC on every frame, and AMVIoU,
RVIoU, SVIoU with the true translation. Writes bench/results/model.json and prints the tables;
asserts nothing.

    .venv/bin/python -m bench.bench_model [--demo out/demo] [--quick]
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

from rig.fileio import atomic_write_text

HELD_OUT_CAMERA = "cam05"


class MeanArticulation(torch.nn.Module):
    """PoseNet's root rotation with a fixed articulation ``theta`` (D,): the trivial
    baseline."""

    def __init__(self, posenet: torch.nn.Module, theta: np.ndarray):
        super().__init__()
        self.posenet = posenet
        self.register_buffer("theta", torch.as_tensor(theta, dtype=torch.float32))

    def forward(self, x: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
        _, alpha = self.posenet(x)
        return self.theta.expand(len(x), -1).to(alpha), alpha


def _ensure_demo(demo: Path, quick: bool) -> None:
    if (demo / "model" / "model.yaml").is_file() and (demo / "track" / "track.yaml").is_file():
        return
    # the bench scores the demo's model; a full one is `make demo`'s job
    cmd = [sys.executable, "-m", "rig.cli.main", "demo", "--out", str(demo), "--until", "eval"]
    if quick:
        cmd.append("--quick")
    print("no trained model in", demo, "- running:", " ".join(cmd[2:]), flush=True)
    subprocess.run(cmd, check=True)


def infer_held_out(demo: Path, model_dir: Path, source: Path, out: Path,
                   frames: tuple[int, int] | None, masks: Path | None, keypoints: Path | None,
                   use_defnet: bool = True, mean_theta: np.ndarray | None = None
                   ) -> tuple[Path, float]:
    """``studio infer`` of ``model_dir`` on ``source`` through the held-out camera (keyed when
    no ``masks`` are given); returns the result folder and the seconds it took."""
    from deepcap.infer.run import InferJob, run_inference
    from deepcap.networks.model import load_model

    model = load_model(model_dir, "cpu")
    if mean_theta is not None:
        model.posenet = MeanArticulation(model.posenet, mean_theta).eval()
    job = InferJob(model_dir, source, out, camera=HELD_OUT_CAMERA,
                   calibration=demo / "calibration.yaml", masks=masks, keypoints=keypoints,
                   key=masks is None, frames=frames or (None, None), device="cpu",
                   use_defnet=use_defnet, force=True)
    t0 = time.perf_counter()
    run_inference(job, model=model)
    return out, time.perf_counter() - t0


def _table(rows: list[dict]) -> str:
    cols = ["label", "frames_pose", "GLE_mm", "MPJPE_mm", "3DPCK", "AUC", "AMVIoU", "RVIoU",
            "SVIoU"]
    lines = ["| " + " | ".join(cols) + " |", "|" + "---|" * len(cols)]
    for r in rows:
        cells = []
        for c in cols:
            v = r.get(c)
            cells.append("-" if v is None else f"{v:.1f}" if isinstance(v, float) else str(v))
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(out_dir: str | Path = "bench/results", quick: bool = False,
         demo: str | Path = "out/demo") -> dict:
    from deepcap.evaluate.run import evaluate, read_prediction, read_truth
    from rig.formats.arrays import read_npz
    from rig.formats.yamlio import load_yaml

    demo = Path(demo)
    _ensure_demo(demo, quick)
    work = Path(tempfile.mkdtemp(prefix="bench-model-"))
    track = read_npz(demo / "track" / "track.npz", ("frames", "theta"))
    mean_theta = track["theta"].mean(0)
    tracked = (int(track["frames"].min()), int(track["frames"].max()) + 1)
    result: dict = {"demo": str(demo), "held_out_camera": HELD_OUT_CAMERA,
                    "model": load_yaml(demo / "model" / "model.yaml").get("training", {}),
                    "mean_pose": "mean of the multi-view baseline's joint angles over the "
                                 f"{len(track['frames'])} tracked frames, PoseNet's root "
                                 "rotation", "sets": {}}
    model = demo / "model"
    sets = {"studio": (demo / "session", tracked, demo / "masks", demo / "keypoints.npz",
                       demo / "session" / "ground_truth")}
    if (demo / "heldout" / "ground_truth").is_dir():
        sets["held-out take"] = (demo / "heldout", None, None, None,
                                 demo / "heldout" / "ground_truth")
    for name, (source, frames, masks, kps, truth_dir) in sets.items():
        truth = read_truth(truth_dir)
        runs = [("mean pose", dict(mean_theta=mean_theta, use_defnet=False)),
                ("PoseNet", dict(use_defnet=False)), ("PoseNet + DefNet", {})]
        if name != "studio" and (demo / "model_finetuned" / "model.yaml").is_file():
            runs.append(("fine-tuned", dict(model_dir=demo / "model_finetuned")))
        rows, timing = [], {}
        if name == "studio":
            rows.append(evaluate(read_prediction(demo / "track", "multi-view baseline"), truth,
                                 pose_every=1, iou_every=1))
        for label, kw in runs:
            mdir = kw.pop("model_dir", model)
            folder, secs = infer_held_out(demo, mdir, source,
                                          work / f"{name}-{label}".replace(" ", "_"),
                                          frames, masks, kps, **kw)
            row = evaluate(read_prediction(folder, label), truth, pose_every=1, iou_every=1)
            rows.append(row)
            timing[label] = round(secs, 1)
        result["sets"][name] = {"frames": None if frames is None else list(frames),
                                "rows": rows, "infer_s": timing}
        print(f"\n{name} (camera {HELD_OUT_CAMERA}, held out of training)")
        print(_table(rows))
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    studio_rows = {r["label"]: r for r in result["sets"]["studio"]["rows"]}
    result["summary"] = {
        f"{k} MPJPE mm": round(studio_rows[k]["MPJPE_mm"], 1)
        for k in ("mean pose", "PoseNet", "multi-view baseline")}
    result["summary"].update({f"{k} AMVIoU %": round(studio_rows[k]["AMVIoU"], 1)
                              for k in ("PoseNet", "PoseNet + DefNet")})
    atomic_write_text(out / "model.json", json.dumps(result, indent=2, default=float) + "\n")
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="make the demo with --quick if needed")
    ap.add_argument("--demo", default="out/demo", help="a `studio demo` output folder")
    ap.add_argument("--out", default="bench/results")
    args = ap.parse_args()
    main(args.out, args.quick, args.demo)
