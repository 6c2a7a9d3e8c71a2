"""Keying benchmark: frames per second per core of the chroma key at 1024 x 1024.

Renders a few cameras of the simulated studio (the synthetic subject, spill and shadows on,
the RGGB sensor) with their empty-studio plates and true masks, then times on one thread:
the numpy key (:func:`capture.keying.matte.key_frame`), the torch key on the CPU and, where
CUDA is available, on the GPU (batched), and a peer measured in the same run: a plain HSV
``cv2.inRange`` green key with a 3x3 opening (what a quick studio script does). Reports the
IoU of each against the truth, the ratio of speeds to the peer, and how far each is from live
preview of the whole studio (14 cameras x 50 frames/s = 700 frames/s). Writes
``OUT/keying.json`` and prints a table; asserts nothing about time.

    .venv/bin/python -m bench.bench_keying [--out bench/results] [--quick]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import time
from pathlib import Path

import cv2
import numpy as np

from rig.fileio import atomic_write_text

LIVE_CAMERAS, LIVE_FPS = 14, 50.0


def studio_frames(size: int, n_cameras: int, quick: bool, seed: int = 0):
    """(frames (C, H, W, 3) uint8, plates (C, H, W, 3) uint8, truth masks (C, H, W) bool) of a
    dance pose seen by ``n_cameras`` ring cameras."""
    from rig.drivers.simulated.studio_rig import StudioRigConfig, make_studio_rig
    from rig.render import Mesh, Renderer
    from rig.sim.studio_scene import StudioSceneConfig, render_empty_studio, render_studio_frame
    from rig.sim.subject.motions import make_motion
    from rig.sim.subject.subject import SimSubjectConfig, make_subject

    rng = np.random.default_rng(seed)
    rig = make_studio_rig(StudioRigConfig(n_cameras=n_cameras, image_size=(size, size)), rng=rng)
    sub_cfg = SimSubjectConfig(n_vertices=3000, texture_size_px=512) if quick else \
        SimSubjectConfig()
    subject = make_subject(sub_cfg, rng=rng)
    seq = subject.pose_sequence(make_motion("dance", subject.skeleton, n_frames=8, fps=50.0,
                                            rng=rng))
    uv_vertex = np.asarray(subject.uv_vertex)
    uv = np.asarray(subject.uv, dtype=np.float64).copy()
    uv[:, 1] = 1.0 - uv[:, 1]
    mesh = Mesh(seq.vertices_world[5][uv_vertex], subject.faces_uv, uv=uv,
                texture=subject.texture)
    scene = StudioSceneConfig()
    frames, plates, truth = [], [], []
    with Renderer(size, size) as renderer:
        for i, cam in enumerate(rig.cameras):
            fr = render_studio_frame(renderer, cam, mesh, scene, np.random.default_rng(100 + i))
            bg = render_empty_studio(renderer, cam, scene, np.random.default_rng(200 + i))
            frames.append(fr.rgb)
            plates.append(bg.rgb)
            truth.append(fr.mask)
    return np.stack(frames), np.stack(plates), np.stack(truth)


def hsv_key(rgb: np.ndarray) -> np.ndarray:
    """The peer: HSV range of the green screen, then a 3x3 opening of the foreground."""
    hsv = cv2.cvtColor(rgb, cv2.COLOR_RGB2HSV)
    screen = cv2.inRange(hsv, (35, 80, 30), (90, 255, 255))
    fg = cv2.bitwise_not(screen)
    return cv2.morphologyEx(fg, cv2.MORPH_OPEN, np.ones((3, 3), np.uint8)) > 0


def _iou(a: np.ndarray, b: np.ndarray) -> float:
    return float((a & b).sum() / max((a | b).sum(), 1))


def _time_per_frame(fn, n_frames: int, repeats: int) -> float:
    """Median over repeats of (wall time of fn()) / n_frames, after one warm-up call."""
    fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        times.append((time.perf_counter() - t0) / n_frames)
    return float(np.median(times))


def run(quick: bool = False, size: int = 1024) -> dict:
    import torch

    from capture.keying.background import background_from_plates
    from capture.keying.matte import key_frame
    from capture.keying.torch_key import TorchKeyer

    n_cams = 3 if quick else 6
    repeats = 2 if quick else 5
    frames, plates, truth = studio_frames(size, n_cams, quick)
    models = [background_from_plates(f"cam{i:02d}", [plates[i]]) for i in range(n_cams)]
    cv2.setNumThreads(1)
    torch.set_num_threads(1)
    res: dict = {"image_size": [size, size], "frames": n_cams, "quick": quick,
                 "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                             "torch": torch.__version__, "opencv": cv2.__version__,
                             "cuda": torch.cuda.get_device_name(0)
                             if torch.cuda.is_available() else None,
                             "load_average_start": list(os.getloadavg())},
                 "threads": 1, "paths": {}}

    def add(name: str, sec: float, masks: list[np.ndarray]) -> None:
        res["paths"][name] = {"ms_per_frame": sec * 1e3, "frames_per_s": 1.0 / sec,
                              "mean_iou": float(np.mean([_iou(m, t) for m, t in
                                                         zip(masks, truth)]))}

    masks = [hsv_key(f) for f in frames]
    add("peer_hsv_inrange", _time_per_frame(lambda: [hsv_key(f) for f in frames], n_cams,
                                            repeats), masks)
    masks = [key_frame(f, m).mask for f, m in zip(frames, models)]
    add("numpy", _time_per_frame(lambda: [key_frame(f, m) for f, m in zip(frames, models)],
                                 n_cams, repeats), masks)
    keyer = TorchKeyer(models)
    tf = torch.from_numpy(frames)
    add("torch_cpu_matte", _time_per_frame(lambda: keyer.key(tf), n_cams, max(1, repeats // 2)),
        list(keyer.masks(keyer.key(tf))))
    if torch.cuda.is_available():
        # a batch of about one studio trigger: every camera's frame at once
        reps = max(1, LIVE_CAMERAS // n_cams)
        batch = torch.from_numpy(np.concatenate([frames] * reps)).cuda()
        gpu = TorchKeyer(models * reps, device="cuda")

        def on_gpu():
            gpu.key(batch)
            torch.cuda.synchronize()

        add("torch_cuda_matte", _time_per_frame(on_gpu, batch.shape[0], repeats),
            list(gpu.masks(gpu.key(batch)))[:n_cams])
        res["paths"]["torch_cuda_matte"]["batch"] = int(batch.shape[0])
    peer = res["paths"]["peer_hsv_inrange"]["ms_per_frame"]
    need = LIVE_CAMERAS * LIVE_FPS
    for p in res["paths"].values():
        p["time_ratio_to_peer"] = p["ms_per_frame"] / peer
        # how many times too slow one core (or the GPU) is for 700 frames/s
        p["live_preview_shortfall"] = need / p["frames_per_s"]
    res["live_preview_frames_per_s"] = need
    res["machine"]["load_average_end"] = list(os.getloadavg())
    return res


def print_table(res: dict) -> None:
    w, h = res["image_size"]
    m = res["machine"]
    print(f"keying benchmark: {w}x{h}, {res['frames']} studio frames, 1 thread, "
          f"{m['cpus']} CPUs (load {m['load_average_start'][0]:.1f} -> "
          f"{m['load_average_end'][0]:.1f}), CUDA: {m['cuda'] or 'none'}")
    print(f"{'path':26s} {'ms/frame':>9s} {'frames/s':>9s} {'x peer time':>12s} "
          f"{'mean IoU':>9s} {'live 700/s: x too slow':>23s}")
    labels = {"peer_hsv_inrange": "peer: HSV cv2.inRange", "numpy": "numpy key (1 core)",
              "torch_cpu_matte": "torch CPU (1 thread)",
              "torch_cuda_matte": "torch CUDA (batched)"}
    for key, p in res["paths"].items():
        print(f"{labels[key]:26s} {p['ms_per_frame']:9.1f} {p['frames_per_s']:9.1f} "
              f"{p['time_ratio_to_peer']:12.1f} {p['mean_iou']:9.4f} "
              f"{p['live_preview_shortfall']:23.1f}")
    cores = res["paths"]["numpy"]["live_preview_shortfall"]
    print(f"live preview of {LIVE_CAMERAS} cameras x {LIVE_FPS:.0f} frames/s needs "
          f"{res['live_preview_frames_per_s']:.0f} frames/s: about {cores:.0f} cores of the "
          f"numpy key" + ("" if "torch_cuda_matte" in res["paths"] else
                          "; no CUDA device here for the GPU figure"))


def main(out_dir: Path | str = Path("bench/results"), quick: bool = False) -> dict:
    """Run the benchmark, write ``out_dir/keying.json``, print the table, return the result."""
    res = run(quick=quick)
    out = Path(out_dir) / "keying.json"
    atomic_write_text(out, json.dumps(res, indent=2) + "\n")
    print_table(res)
    print(f"wrote {out}")
    return res


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("bench/results"), help="output folder")
    ap.add_argument("--quick", action="store_true", help="3 frames, a small subject")
    args = ap.parse_args()
    main(args.out, args.quick)
