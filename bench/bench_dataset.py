"""Training-set benchmark: dataset build throughput (samples per second, 1 and 2 processes), the
loader's samples per second per worker with the paper's augmentation (multi-view supervision
included), the keypoint filters' throughput, and the storage per sample (what 14 cameras x
30,000 frames need).

On a simulated session (rendered here, or ``--session`` to reuse one with ground truth).
Writes ``OUT/dataset.json`` and prints a table; asserts nothing.
"""

from __future__ import annotations

import argparse
import gc
import json
import os
import platform
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from rig.fileio import atomic_write_text
from rig.formats.arrays import read_npy


def _session(scratch: Path, quick: bool) -> tuple[Path, dict]:
    from rig.sim.subject.subject import SimSubjectConfig
    from rig.sim.synthetic_session import SimSessionConfig, simulate_session

    cfg = (SimSessionConfig(n_cameras=4, n_frames=8, image_size=(512, 512),
                            subject=SimSubjectConfig(n_vertices=3000, texture_size_px=512),
                            graph_nodes=100) if quick else
           SimSessionConfig(n_cameras=14, n_frames=16, motion="dance"))
    out = scratch / "session"
    t0 = time.perf_counter()
    simulate_session(out, cfg, seed=1, workers=os.cpu_count(), progress=False)
    return out, {"rendered_s": round(time.perf_counter() - t0, 1)}


def _loader_rate(ds_dir: Path, workers: int, batches: int, batch_size: int, **kw) -> float:
    from deepcap.data.loader import make_loader

    loader = make_loader(ds_dir, batch_size=batch_size, seed=0, workers=workers,
                         replacement=True, **kw)
    it = iter(loader)
    next(it)  # worker start-up and first memory maps are not throughput
    t0 = time.perf_counter()
    n = 0
    for _ in range(batches):
        n += len(next(it)["index"])
    rate = n / (time.perf_counter() - t0)
    del it  # stop the workers before the next configuration starts its own
    gc.collect()
    return rate


def run(out_dir: Path, quick: bool, session: Path | None = None) -> dict:
    from capture.dataset.build import DatasetConfig, build_dataset
    from capture.keypoints.filtering import FilterConfig, filter_keypoints
    from capture.keypoints.truth import TruthNoise, truth_detector
    from rig.formats.studio import read_calibration

    scratch = Path(tempfile.mkdtemp(prefix="bench_dataset_"))
    try:
        info: dict = {}
        if session is None:
            session, info = _session(scratch, quick)
        gt = session / "ground_truth"
        rig = read_calibration(gt / "calibration.yaml")
        raw = truth_detector(session, TruthNoise(noise_px=2.0, swap_rate=0.05, dropout_rate=0.1,
                                                 outlier_rate=0.02),
                             rng=np.random.default_rng(0))
        t0 = time.perf_counter()
        kp, _ = filter_keypoints(raw, rig, FilterConfig())
        filter_s = time.perf_counter() - t0
        n_det = raw.confidence.size
        result: dict = {
            "machine": {"cpus": os.cpu_count(), "processor": platform.processor()
                        or platform.machine()},
            "session": {"path": str(session), "cameras": len(kp.cameras),
                        "frames": kp.n_frames, "image_size": list(rig[0].image_size), **info},
            "keypoint_filters": {"detections": n_det,
                                 "detections_per_s": round(n_det / filter_s)},
            "build": {}, "loader": {}}
        ds_dir = None
        for workers in (1, 2):
            out = scratch / f"ds{workers}"
            res = build_dataset(session, rig, kp, gt / "masks", gt / "subject", out,
                                DatasetConfig(frames_per_shard=2 if quick else 4),
                                workers=workers, progress=False)
            result["build"][f"workers_{workers}"] = {
                "samples": res.samples, "seconds": round(res.elapsed_s, 2),
                "samples_per_s": round(res.samples / res.elapsed_s, 2)}
            ds_dir = out
        shard = next((ds_dir / "shards").iterdir())
        n = len(read_npy(shard / "frame.npy", mmap_mode="r"))
        per_sample = sum(f.stat().st_size for f in shard.glob("*.npy")) / max(n, 1)
        result["storage"] = {"bytes_per_sample": round(per_sample),
                             "gb_for_14_cameras_x_30000_frames":
                                 round(per_sample * 14 * 30000 / 1e9, 1)}
        batches, batch = (3, 4) if quick else (10, 8)
        import torch

        for workers in (0, 1, 2):
            rate = _loader_rate(ds_dir, workers, batches, batch)
            result["loader"][f"workers_{workers}"] = {
                "samples_per_s": round(rate, 2),
                "samples_per_s_per_worker": round(rate / max(workers, 1), 2)}
        # what a GPU trainer asks for: DTs kept at their stored float16 and the colour
        # augmentation left to the GPU (augment_batch); PoseNet's single-view samples
        for name, kw in (("multiview_dt_float16_deferred_aug",
                          {"dt_dtype": torch.float16, "defer_augmentation": True}),
                         ("single_view", {"multiview": False}),
                         ("single_view_deferred_aug", {"multiview": False,
                                                       "defer_augmentation": True})):
            for workers in (0, 2):
                rate = _loader_rate(ds_dir, workers, batches, batch, **kw)
                result["loader"][f"{name}_workers_{workers}"] = {
                    "samples_per_s": round(rate, 2),
                    "samples_per_s_per_worker": round(rate / max(workers, 1), 2)}
        # the physical limit of one worker: copying a multi-view sample's DT bytes in memory
        dt = read_npy(shard / "dt.npy", mmap_mode="r")
        block = np.asarray(dt[: len(kp.cameras)]).copy()
        dst = np.empty_like(block)
        t0 = time.perf_counter()
        reps = 200
        for _ in range(reps):
            np.copyto(dst, block)
        result["loader"]["memcpy_limit_dt_float16_samples_per_s"] = round(
            reps / (time.perf_counter() - t0), 1)
        atomic_write_text(out_dir / "dataset.json", json.dumps(result, indent=2) + "\n")
        return result
    finally:
        shutil.rmtree(scratch, ignore_errors=True)


def print_table(r: dict) -> None:
    s = r["session"]
    print(f"dataset benchmark: {s['cameras']} cameras x {s['frames']} frames at "
          f"{s['image_size'][0]}x{s['image_size'][1]} px, {r['machine']['cpus']} CPUs")
    print(f"{'stage':34s} {'samples/s':>10s} {'per worker':>11s}")
    for k, v in r["build"].items():
        n = int(k.split("_")[1])
        print(f"{'build, ' + str(n) + ' process(es)':34s} {v['samples_per_s']:10.2f} "
              f"{v['samples_per_s'] / n:11.2f}")
    for k, v in r["loader"].items():
        if not isinstance(v, dict):
            print(f"{k:34s} {v:10.1f}")
            continue
        n = int(k.rsplit("_", 1)[1])
        kind = k.rsplit("_workers", 1)[0]
        kind = "" if kind == "workers" else f" ({kind})"
        label = "loader" + kind + ", " + ("main process" if n == 0 else f"{n} worker(s)")
        print(f"{label:34s} {v['samples_per_s']:10.2f} {v['samples_per_s_per_worker']:11.2f}")
    print(f"keypoint filters: {r['keypoint_filters']['detections_per_s']} detections/s; storage "
          f"{r['storage']['bytes_per_sample'] / 1e6:.2f} MB per sample, "
          f"{r['storage']['gb_for_14_cameras_x_30000_frames']} GB for 14 x 30,000")


def main(out_dir: str | Path = "bench/results", quick: bool = False,
         session: str | Path | None = None) -> dict:
    """Run the benchmark, write ``out_dir/dataset.json``, print the table."""
    res = run(Path(out_dir), quick, Path(session) if session else None)
    print_table(res)
    return res


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("bench/results"), help="output folder")
    ap.add_argument("--quick", action="store_true", help="4 cameras x 8 frames at 512 px")
    ap.add_argument("--session", type=Path, default=None,
                    help="reuse a simulated session (with ground_truth/) instead of rendering")
    a = ap.parse_args()
    main(a.out, a.quick, a.session)
