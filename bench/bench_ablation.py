"""The paper's ablation (Table 3, Sec. 5) on the demo's subject: how many cameras and how many
frames the weak multi-view supervision needs, and what DefNet adds to PoseNet.

Input: a ``studio demo`` folder (default ``out/demo``; made with ``studio demo --until train``
when it holds no training set). Every run trains on the demo's own training set (estimated
calibration, keyed masks, MediaPipe keypoints, the built template) with the demo's ``small``
settings (``train.yaml``), changing one thing:

- **cameras**: 1, 2, 3, 7 and all of the training cameras (``train_cameras``). The held-out
  camera (``cam05``) is never among them: it neither supervises nor is an input. The cameras
  are picked evenly by azimuth around the ring, starting half a gap after the held-out camera,
  so one camera sits about opposite it.
- **frames**: the first quarter, the first half and all of the session (``frame_fraction``:
  a shorter recording of the same session).
- **PoseNet-only** against **PoseNet + DefNet** for the model with every camera and frame.

Test sets, seen through the held-out camera only and scored against the simulator's truth
(read here only to score): another motion in the training studio's look (rendered by this
benchmark into ``DEMO/ablation/test_studio``, cached, as the paper's test sequences are of the
training studio), and with ``--other-look`` the demo's held-out take (another motion in
another look: paint, light, lens). Metrics as ``studio eval`` (docs/evaluation.md), every
frame: 3DPCK and AMVIoU (the paper's Table 3 columns), plus MPJPE and GLE.

Trained models are kept in ``DEMO/ablation/<run>/`` and reused when their config is unchanged,
so an interrupted benchmark continues where it stopped. Writes ``bench/results/ablation.json``
and ``ablation.md``; asserts nothing.

    .venv/bin/python -m bench.bench_ablation [--demo out/demo] [--quick] [--steps-scale S]
        [--other-look]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bench.bench_model import HELD_OUT_CAMERA, infer_held_out
from rig.fileio import atomic_write_text

CAMERA_COUNTS = (1, 2, 3, 7)
FRAME_FRACTIONS = (0.25, 0.5)
TEST_FRAMES = 24
"""Frames of the benchmark's own held-out motion (the demo's held-out take has 24 too)."""


def ring_order(centres: np.ndarray) -> np.ndarray:
    """Indices (C,) of camera centres (C, 3) sorted by azimuth around their mean, in the plane
    of the ring (the two principal directions of the centres)."""
    d = centres - centres.mean(0)
    _, _, vt = np.linalg.svd(d, full_matrices=False)
    az = np.arctan2(d @ vt[1], d @ vt[0])
    return np.argsort(az, kind="stable")


def pick_cameras(names: list[str], centres: np.ndarray, held_out: str, k: int) -> list[str]:
    """``k`` of the cameras other than ``held_out``, evenly spaced by azimuth, the first half a
    gap after the held-out camera (``k = 1``: about opposite it)."""
    order = [names[i] for i in ring_order(centres)]
    start = order.index(held_out)
    ring = order[start + 1:] + order[:start]  # the others, going round from the held-out one
    n = len(ring)
    if not 1 <= k <= n:
        raise ValueError(f"cannot pick {k} of {n} cameras")
    return [ring[int((i + 0.5) * n / k)] for i in range(k)]


def _run(cmd: list[str]) -> None:
    print("$", " ".join(cmd[2:]), flush=True)
    subprocess.run(cmd, check=True)


def _studio(*args: str) -> list[str]:
    return [sys.executable, "-m", "rig.cli.main", *args]


def _ensure_demo(demo: Path, quick: bool) -> None:
    if (demo / "dataset" / "dataset.yaml").is_file() and (demo / "train.yaml").is_file():
        return
    cmd = _studio("demo", "--out", str(demo), "--until", "train", *(["--quick"] if quick else []))
    print("no training set in", demo, "- running:", " ".join(cmd[2:]), flush=True)
    subprocess.run(cmd, check=True)


def _ensure_test_session(demo: Path, out: Path, frames: int) -> Path:
    """Another motion in the training studio's look, rendered with the studio's rig (the
    simulated world, as the demo's own sessions are)."""
    from rig.errors import StudioError
    from rig.formats.session import open_session

    try:  # rendered before: the session opens and has every frame
        if len(open_session(out).frames()) >= frames:
            return out
    except (StudioError, OSError):
        pass
    stage = next(s for s in _demo_stages(demo) if s["stage"] == "sim session")
    argv = stage["argv"]
    rig = argv[argv.index("--rig") + 1]
    size = argv[argv.index("--size") + 1] if "--size" in argv else "1024"
    _run(_studio("sim", "session", str(out), "--rig", rig, "--frames", str(frames), "--motion",
                 "walk", "--size", size, "--seed", "1", "--force"))
    return out


def _demo_stages(demo: Path) -> list[dict]:
    return json.loads((demo / "stages.json").read_text())["stages"]


def _train(demo: Path, folder: Path, overrides: dict, steps_scale: float) -> float:
    """Train (or reuse) the model of one ablation run; returns the training seconds."""
    from rig.formats.yamlio import dump_yaml, load_yaml

    base = load_yaml(demo / "train.yaml") or {}
    cfg = {**base, **overrides}
    if steps_scale != 1.0:
        from deepcap.train.config import config_from_dict

        full = config_from_dict(cfg).to_dict()
        cfg["posenet"] = {"stages": [
            dict(st, iterations=max(1, round(st["iterations"] * steps_scale)))
            for st in full["posenet"]["stages"]]}
        cfg["defnet"] = {"iterations": max(1, round(full["defnet"]["iterations"] * steps_scale))}
    folder.mkdir(parents=True, exist_ok=True)
    text = dump_yaml(cfg)
    cfg_file = folder / "train.yaml"
    done = folder / "model" / "model.yaml"
    if done.is_file() and cfg_file.is_file() and cfg_file.read_text() == text:
        return float(load_yaml(done)["training"].get("seconds", float("nan")))
    atomic_write_text(cfg_file, text)
    t0 = time.perf_counter()
    _run(_studio("train", str(demo / "dataset"), "-o", str(folder / "model"), "--config",
                 str(cfg_file), "--device", "cpu", "--force"))
    return time.perf_counter() - t0


def _score(demo: Path, model: Path, test: Path, work: Path, label: str, inputs: Path,
           use_defnet: bool = True) -> dict:
    """Infer through the held-out camera and score; the keyed masks and MediaPipe keypoints
    the first inference made are kept in ``inputs`` and given to the others (the same for
    every model)."""
    from deepcap.evaluate.run import evaluate, read_prediction, read_truth

    made = (inputs / "keypoints.npz").is_file()
    folder, _ = infer_held_out(demo, model, test, work, None,
                               inputs / "masks" if made else None,
                               inputs / "keypoints.npz" if made else None, use_defnet=use_defnet)
    if not made:
        shutil.copytree(folder / "inputs", inputs, dirs_exist_ok=True)
    row = evaluate(read_prediction(folder, label), read_truth(test / "ground_truth"),
                   pose_every=1, iou_every=1)
    return {k: row.get(k) for k in ("label", "frames_pose", "GLE_mm", "MPJPE_mm", "3DPCK",
                                    "AUC", "AMVIoU", "RVIoU", "SVIoU")}


def _table(rows: list[dict], sets: list[str]) -> str:
    head = ["group", "run", "cameras", "frames"]
    for s in sets:
        head += [f"{s}: 3DPCK %", f"{s}: AMVIoU %", f"{s}: MPJPE mm"]
    lines = ["| " + " | ".join(head) + " |", "|" + "---|" * len(head)]
    for r in rows:
        cells = [r["group"], r["run"], str(r["n_cameras"]), str(r["n_frames"])]
        for s in sets:
            m = r["scores"][s]
            cells += [f"{m['3DPCK']:.1f}", f"{m['AMVIoU']:.1f}", f"{m['MPJPE_mm']:.1f}"]
        lines.append("| " + " | ".join(cells) + " |")
    return "\n".join(lines)


def main(out_dir: str | Path = "bench/results", quick: bool = False,
         demo: str | Path = "out/demo", steps_scale: float | None = None,
         other_look: bool = False) -> dict:
    from deepcap.data.loader import DatasetReader
    from deepcap.train.config import config_from_dict
    from deepcap.train.trainer import split_samples
    from rig.formats.yamlio import load_yaml

    demo = Path(demo)
    _ensure_demo(demo, quick)
    scale = steps_scale if steps_scale is not None else (0.25 if quick else 1.0)
    root = demo / "ablation"
    reader = DatasetReader(demo / "dataset")
    names = list(reader.camera_names)
    centres = np.einsum("cji,cj->ci", -reader.cameras()["R_cam_world"],
                        reader.cameras()["t_cam_world"])  # C = -R^T t
    train_cams = [n for n in names if n != HELD_OUT_CAMERA]
    runs = [(f"{k} camera{'s' if k > 1 else ''}", "cameras",
             {"train_cameras": pick_cameras(names, centres, HELD_OUT_CAMERA, k)})
            for k in CAMERA_COUNTS if k < len(train_cams)]
    runs += [(f"{f:g} of the frames", "frames", {"frame_fraction": f}) for f in FRAME_FRACTIONS]
    runs.append(("all", "all", {}))
    tests = {"studio look": _ensure_test_session(demo, root / "test_studio", TEST_FRAMES)}
    if other_look and (demo / "heldout" / "ground_truth").is_dir():
        tests["other look"] = demo / "heldout"
    result: dict = {"demo": str(demo), "held_out_camera": HELD_OUT_CAMERA, "steps_scale": scale,
                    "base_config": load_yaml(demo / "train.yaml"), "tests": {
                        k: str(v) for k, v in tests.items()}, "runs": []}
    rows = []
    for run, group, overrides in runs:
        folder = root / run.replace(" ", "_")
        seconds = _train(demo, folder, {"validation_camera": HELD_OUT_CAMERA, **overrides},
                         scale)
        cfg = config_from_dict(load_yaml(folder / "train.yaml"))
        tr, _ = split_samples(reader, cfg)
        n_cams = len(np.unique(reader.index[tr, 1]))
        n_frames = len(np.unique(reader.index[tr, 0]))
        variants = [("PoseNet + DefNet", True)]
        if group == "all":
            variants = [("PoseNet-only", False), ("PoseNet + DefNet", True)]
        for label, use_defnet in variants:
            scores = {s: _score(demo, folder / "model", t, folder / f"infer_{s.replace(' ', '_')}"
                                f"_{'full' if use_defnet else 'posenet'}", label,
                                root / f"inputs_{s.replace(' ', '_')}", use_defnet)
                      for s, t in tests.items()}
            row = {"group": "DefNet" if group == "all" else group,
                   "run": run if group != "all" else label, "n_cameras": n_cams,
                   "n_frames": n_frames, "train_cameras": overrides.get("train_cameras",
                                                                        train_cams),
                   "frame_fraction": overrides.get("frame_fraction", 1.0),
                   "train_seconds": round(seconds, 1), "scores": scores}
            rows.append(row)
            print(_table([row], list(tests)).splitlines()[-1], flush=True)
    # the paper's layout: cameras, then frames, then PoseNet-only against the full model; the
    # model with every camera and frame closes the first two groups
    full = next(r for r in rows if r["group"] == "DefNet" and r["run"] == "PoseNet + DefNet")
    ordered = ([r for r in rows if r["group"] == "cameras"] + [dict(full, group="cameras",
                                                                    run="all cameras")]
               + [r for r in rows if r["group"] == "frames"] + [dict(full, group="frames",
                                                                     run="all frames")]
               + [r for r in rows if r["group"] == "DefNet"])
    result["runs"] = ordered
    table = _table(ordered, list(tests))
    result["table"] = table
    s = {}
    for r in ordered:
        m = r["scores"]["studio look"]
        s[f"{r['group']}: {r['run']} 3DPCK %"] = round(m["3DPCK"], 1)
        s[f"{r['group']}: {r['run']} AMVIoU %"] = round(m["AMVIoU"], 1)
    result["summary"] = s
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "ablation.json", json.dumps(result, indent=2, default=float) + "\n")
    atomic_write_text(out / "ablation.md", f"# Table 3 ablation ({demo}, camera "
                      f"{HELD_OUT_CAMERA} held out, steps x{scale:g})\n\n{table}\n")
    print(f"\nTable 3 ablation (camera {HELD_OUT_CAMERA} held out of training)\n{table}")
    return result


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demo", default="out/demo", help="a `studio demo` output folder")
    ap.add_argument("--quick", action="store_true",
                    help="a quarter of the demo's training steps (and `--quick` for the demo)")
    ap.add_argument("--steps-scale", type=float, default=None,
                    help="scale the demo's training steps by this factor")
    ap.add_argument("--other-look", action="store_true",
                    help="also score on the demo's held-out take in another look")
    ap.add_argument("--out", default="bench/results")
    args = ap.parse_args()
    main(args.out, args.quick, args.demo, args.steps_scale, args.other_look)
