"""DeepCap layers benchmark: one forward + backward of every layer and loss, batched.

The DefNet training step of the paper (Sec. 4): a batch of 50 frames, each seen by 14 cameras,
a ~6k-vertex template with a ~500-node graph, 350 x 350 distance-transform crops. Timed here:
kinematics, global alignment, deformation, boundary rasterisation (no gradient), the losses
(Eqs. 6-8, 11-13) and the backward pass of their sum; then the same batch through one
torchvision ResNet-50 forward + backward (weights=None, 50 x 3 x 256 x 256) in the same run, the
network the paper runs twice per step (PoseNet, DefNet), so the layer cost is reported as a
ratio to it. Then how the step grows with vertices, nodes and cameras. The machine may be
shared: compare ratios, not seconds. Writes JSON, prints a table, asserts nothing about time.

    .venv/bin/python -m bench.bench_layers [--out bench/results] [--quick] [--device cuda]
        [--threads 2]      (or bench.run_all, which calls main(out_dir, quick))
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import torch

from deepcap.character import Character
from deepcap.layers import CharacterModel
from deepcap.layers.visibility import coverage_mask
from deepcap.losses import hierarchical_weights
from deepcap.losses.silhouette import crop_affine, project_to_dt
from deepcap.train.objectives import (
    defnet_objective,
    deformed_prediction,
    pose_prediction,
    posenet_objective,
)
from rig.drivers.simulated.studio_rig import StudioRigConfig, make_studio_rig
from rig.fileio import atomic_write_text
from rig.geometry.torch_ops import cameras_to_tensors, project_points
from rig.mesh.graph import (
    EmbeddedGraphConfig,
    attach_landmarks,
    build_embedded_graph,
    node_skin_weights,
)
from rig.mesh.rigidity import edge_weights, node_rigidity
from rig.sim.subject.subject import SimSubjectConfig, make_subject

DT_SIZE = 350
"""Distance-transform crop size (paper Sec. 4)."""
LOSS_WEIGHTS = {"sil": 1000.0, "kpg": 0.05, "arap": 1500.0, "kp": 0.01, "limit": 1.0}
"""DefNet / PoseNet weights of the paper (Sec. 4); they do not change the cost."""


def make_character(n_vertices: int, n_nodes: int, seed: int = 0) -> Character:
    """A simulated clothed subject (rig.sim) with its embedded graph, in memory."""
    sim = make_subject(SimSubjectConfig(n_vertices=n_vertices, texture_size_px=64),
                       rng=np.random.default_rng(seed))
    g = build_embedded_graph(sim.vertices_rest, sim.faces, EmbeddedGraphConfig(n_nodes=n_nodes))
    s = sim.vertex_rigidity
    return Character.from_arrays(
        vertices=sim.vertices_rest, faces=sim.faces, skeleton=sim.skeleton.to_dict(),
        vertex_skin_weights=sim.skin_weights, node_skin_weights=node_skin_weights(
            g, sim.skin_weights), nodes=g.nodes, edges=g.edges,
        vertex_node_indices=g.vertex_node_indices, vertex_node_weights=g.vertex_node_weights,
        landmark_node=attach_landmarks(g, sim.skeleton.rest_landmarks()), vertex_rigidity=s,
        node_rigidity=node_rigidity(g, s), edge_weights=edge_weights(g, s),
        name=f"bench-{n_vertices}", dtype=torch.float32)


@dataclass
class Batch:
    """Network outputs (leaf tensors with gradients) and the supervision of one step."""

    theta: torch.Tensor
    alpha: torch.Tensor
    A: torch.Tensor
    T: torch.Tensor
    cam_index: torch.Tensor
    keypoints: torch.Tensor
    confidence: torch.Tensor
    dt: torch.Tensor
    scale: torch.Tensor
    offset: torch.Tensor


def make_batch(model: CharacterModel, batch: int, rng: np.random.Generator) -> Batch:
    """A plausible batch: poses inside the limits, keypoints of a nearby truth with noise,
    DT crops of the truth mesh (rasterised with cv2, distance by cv2.distanceTransform)."""
    c, cams, dev = model.character, model.cams, model.character.device
    lim = c.skeleton.limits.cpu().numpy()
    C = len(cams)

    def f32(x):
        return torch.tensor(np.asarray(x), dtype=torch.float32, device=dev)

    theta = f32(0.5 * (lim[:, 0] + lim[:, 1]) + 0.25 * (lim[:, 1] - lim[:, 0])
                * rng.uniform(-1, 1, (batch, len(lim))))
    alpha = f32(rng.uniform(-0.3, 0.3, (batch, 3)))
    t = f32(np.array([0.0, 0.0, 0.95]) + rng.normal(0, 0.2, (batch, 3)))
    with torch.no_grad():
        truth = model.pose_world(theta, alpha, t)
        uv = project_points(truth.vertices.unsqueeze(1), cams)  # (B, C, N, 2)
        lo, hi = uv.amin(-2), uv.amax(-2)
        side = (hi - lo).amax(-1) * 1.15
        x0 = (lo + hi)[..., 0] / 2 - side / 2
        y0 = (lo + hi)[..., 1] / 2 - side / 2
        scale, offset = crop_affine(x0, y0, side, side, (DT_SIZE, DT_SIZE))
        cover = coverage_mask(project_to_dt(truth.vertices, cams, scale, offset), c.faces,
                              (DT_SIZE, DT_SIZE)).cpu().numpy()
        kp = project_points(truth.landmarks.unsqueeze(1), cams)  # (B, C, M, 2)
    dt = np.stack([cv2.distanceTransform((1 - m).astype(np.uint8), cv2.DIST_L2, 5)
                   for m in cover.reshape(-1, DT_SIZE, DT_SIZE)]).reshape(cover.shape)
    noise = f32(rng.normal(0, 3.0, tuple(kp.shape)))
    return Batch(
        theta=(theta + 0.05).requires_grad_(), alpha=(alpha + 0.02).requires_grad_(),
        A=f32(rng.normal(0, 0.02, (batch, c.n_nodes, 3))).requires_grad_(),
        T=f32(rng.normal(0, 0.005, (batch, c.n_nodes, 3))).requires_grad_(),
        cam_index=torch.tensor(rng.integers(0, C, batch), device=dev),
        keypoints=kp + noise, confidence=f32(rng.uniform(0.2, 1.0, (batch, C, kp.shape[2]))),
        dt=torch.tensor(dt, device=dev), scale=scale, offset=offset)


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def train_step(model: CharacterModel, b: Batch, raster: str, timings: dict | None = None,
               front_only: bool = False) -> torch.Tensor:
    """One forward + backward of the product's training objectives (``deepcap.train
    .objectives``: PoseNet's and DefNet's losses on the same batch); per-stage wall times into
    ``timings``."""
    dev = b.theta.device
    clock = [time.perf_counter()]

    def mark(name: str) -> None:
        if timings is not None:
            _sync(dev)
            now = time.perf_counter()
            timings[name] = timings.get(name, 0.0) + now - clock[0]
            clock[0] = now

    c = model.character
    pred = pose_prediction(model, b.theta, b.alpha, b.cam_index, b.keypoints, b.confidence)
    mark("pose")
    deformed = deformed_prediction(model, pred, b.A, b.T)
    mark("deformation")
    views = torch.ones(b.dt.shape[:2], dtype=torch.bool, device=dev)
    w = LOSS_WEIGHTS
    total_def, _ = defnet_objective(model, deformed, b.A, b.T, b.keypoints, b.confidence, b.dt,
                                    b.scale, b.offset, views, w["sil"], w["kpg"], w["arap"],
                                    front_only, raster, mark)
    lam = hierarchical_weights(c.skeleton.landmark_names, 0, 3, device=dev)
    total_pose, _ = posenet_objective(model, pred, b.keypoints, b.confidence, lam, w["kp"],
                                      w["limit"])
    total = total_def + total_pose
    mark("losses")
    total.backward()
    mark("backward")
    return total.detach()


def timed(fn: Callable[[], object], device: torch.device, repeats: int) -> dict:
    """Median wall and process-CPU seconds of ``repeats`` calls after one warm-up call (kernel
    selection on a GPU, first-touch allocations on a CPU). CPU time counts every thread of this
    process and is less sensitive to other load on a shared machine than wall time."""
    fn()
    wall, cpu = [], []
    for _ in range(repeats):
        _sync(device)
        t0, c0 = time.perf_counter(), time.process_time()
        fn()
        _sync(device)
        wall.append(time.perf_counter() - t0)
        cpu.append(time.process_time() - c0)
    return {"wall_s": float(np.median(wall)), "cpu_s": float(np.median(cpu))}


def step_seconds(character: Character, n_cameras: int, batch: int, device: torch.device,
                 repeats: int, raster: str, front_only: bool = False) -> tuple[dict, dict]:
    """Times of one training step and the mean per-stage wall seconds of those steps."""
    rig = make_studio_rig(StudioRigConfig(n_cameras=n_cameras), rng=np.random.default_rng(1))
    model = CharacterModel(character.to(device=device),
                           cameras_to_tensors(rig, dtype=torch.float32, device=device))
    b = make_batch(model, batch, np.random.default_rng(2))
    stages: dict = {}
    count = [0]

    def step():
        for x in (b.theta, b.alpha, b.A, b.T):
            x.grad = None
        train_step(model, b, raster, stages, front_only)
        count[0] += 1

    times = timed(step, device, repeats)
    return times, {k: v / count[0] for k, v in stages.items()}


def resnet_seconds(batch: int, device: torch.device, repeats: int) -> dict:
    """One torchvision ResNet-50 forward + backward, weights=None, batch x 3 x 256 x 256."""
    import torchvision

    net = torchvision.models.resnet50(weights=None).to(device)
    x = torch.randn(batch, 3, 256, 256, device=device)

    def step():
        net.zero_grad(set_to_none=True)
        net(x).square().mean().backward()

    if device.type == "cpu":  # a minute per call on a small CPU: warm up small, time once
        net(x[:2]).square().mean().backward()
        _sync(device)
        t0, c0 = time.perf_counter(), time.process_time()
        step()
        return {"wall_s": time.perf_counter() - t0, "cpu_s": time.process_time() - c0}
    return timed(step, device, repeats)


def main(out_dir: Path | str = Path("bench/results"), quick: bool = False, *,
         device: str | None = None, threads: int | None = None, batch: int | None = None,
         cameras: int = 14, vertices: int = 6000, nodes: int = 500, repeats: int | None = None,
         raster: str = "outline") -> dict:
    """Run the benchmark, write ``OUT/layers.json``, print a table, return the result.

    ``quick``: batch 10, one repeat and a smaller scaling sweep (the ResNet-50 reference runs on
    the same batch in both modes).
    """
    args = argparse.Namespace(
        device=device or ("cuda" if torch.cuda.is_available() else "cpu"),
        threads=threads or torch.get_num_threads(), batch=batch or (10 if quick else 50),
        cameras=cameras, vertices=vertices, nodes=nodes,
        repeats=repeats or (1 if quick else 3), raster=raster, quick=quick,
        out=Path(out_dir) / "layers.json")
    torch.set_num_threads(args.threads)
    device = torch.device(args.device)

    print(f"deepcap layers: batch {args.batch} x {args.cameras} cameras, {args.vertices} "
          f"vertices, {args.nodes} nodes, {device}, {args.threads} threads")
    main_char = make_character(args.vertices, args.nodes)
    step, stages = step_seconds(main_char, args.cameras, args.batch, device, args.repeats,
                                args.raster)
    result: dict = {
        "config": {"batch": args.batch, "cameras": args.cameras,
                   "vertices": main_char.n_vertices, "faces": main_char.n_faces,
                   "nodes": main_char.n_nodes, "dt_size": DT_SIZE, "device": str(device),
                   "threads": args.threads, "raster": args.raster, "repeats": args.repeats,
                   "torch": torch.__version__,
                   "machine": platform.processor() or platform.machine()},
        "step": step, "stages_wall_s": stages}
    differentiable = sum(v for k, v in stages.items() if k not in ("raster_boundary", "rho"))
    result["differentiable_part_wall_s"] = differentiable
    raster_times = {args.raster: stages["raster_boundary"]}
    variants = [("outline", False), ("torch", False), ("torch", True)] + (
        [("cv2", False)] if device.type == "cpu" else [])
    for method, front in variants:
        name = method + (" front_only" if front else "")
        if name not in raster_times:
            raster_times[name] = step_seconds(main_char, args.cameras, args.batch, device, 1,
                                              method, front)[1]["raster_boundary"]
    result["raster_boundary_wall_s_by_method"] = raster_times
    r = resnet_seconds(args.batch, device, args.repeats)
    result["resnet50_fwd_bwd"] = r
    result["ratio_to_resnet50"] = {"wall": step["wall_s"] / r["wall_s"],
                                   "cpu": step["cpu_s"] / r["cpu_s"],
                                   "differentiable_part_wall": differentiable / r["wall_s"]}
    sweep: dict = {"vertices": {}, "nodes": {}, "cameras": {}}
    nv = (1500, 3000, 6000) if args.quick else (1500, 3000, 6000, 12000)
    nk = (125, 500) if args.quick else (125, 250, 500, 1000)
    nc = (2, 7, 14) if args.quick else (2, 4, 7, 14)
    small_batch = max(1, args.batch // 5)
    for n in nv:
        ch = main_char if n == args.vertices else make_character(n, args.nodes)
        sweep["vertices"][ch.n_vertices] = step_seconds(ch, args.cameras, small_batch, device,
                                                        args.repeats, args.raster)[0]
    for k in nk:
        ch = main_char if k == args.nodes else make_character(args.vertices, k)
        sweep["nodes"][ch.n_nodes] = step_seconds(ch, args.cameras, small_batch, device,
                                                  args.repeats, args.raster)[0]
    for c in nc:
        sweep["cameras"][c] = step_seconds(main_char, c, small_batch, device, args.repeats,
                                           args.raster)[0]
    result["scaling_batch"] = small_batch
    result["scaling"] = sweep

    print(f"\none step (forward + backward), median of {args.repeats}: "
          f"{step['wall_s']:.3f} s wall, {step['cpu_s']:.3f} s CPU")
    total = max(sum(stages.values()), 1e-12)
    for k, v in stages.items():
        print(f"  {k:16s} {v:8.3f} s  {100 * v / total:5.1f} %")
    print(f"  differentiable layers and losses (all but raster and rho): {differentiable:.3f} s")
    for k, v in raster_times.items():
        print(f"  raster + boundary, {k:16s}: {v:.3f} s")
    q = result["ratio_to_resnet50"]
    print(f"ResNet-50 fwd+bwd, batch {args.batch}: {r['wall_s']:.3f} s wall, "
          f"{r['cpu_s']:.3f} s CPU")
    print(f"  layers / ResNet-50: {q['wall']:.3f} (wall), {q['cpu']:.3f} (CPU), "
          f"differentiable part {q['differentiable_part_wall']:.3f}")
    print(f"\nscaling (batch {small_batch}, one step, wall / CPU seconds):")
    for dim, row in sweep.items():
        print(f"  {dim:9s} " + "  ".join(f"{k}: {v['wall_s']:.2f}/{v['cpu_s']:.2f}"
                                         for k, v in row.items()))
    result["summary"] = {"layers_step_wall_s": step["wall_s"],
                         "resnet50_fwd_bwd_wall_s": r["wall_s"],
                         "layers_over_resnet50_wall": q["wall"],
                         "layers_over_resnet50_cpu": q["cpu"],
                         "differentiable_over_resnet50_wall": q["differentiable_part_wall"]}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(args.out, json.dumps(result, indent=2) + "\n")
    print(f"\nwrote {args.out}")
    return result


def _cli(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("bench/results"), help="output folder")
    p.add_argument("--quick", action="store_true", help="batch 10, smaller scaling sweep")
    p.add_argument("--device", default=None, help="cpu or cuda (default: cuda if available)")
    p.add_argument("--threads", type=int, default=None, help="torch threads (default: torch's)")
    p.add_argument("--batch", type=int, default=None, help="frames (default 50, quick 10)")
    p.add_argument("--cameras", type=int, default=14)
    p.add_argument("--vertices", type=int, default=6000)
    p.add_argument("--nodes", type=int, default=500)
    p.add_argument("--repeats", type=int, default=None, help="default 3, quick 1")
    p.add_argument("--raster", default="outline", choices=("outline", "torch", "cv2"))
    a = p.parse_args(argv)
    main(a.out, a.quick, device=a.device, threads=a.threads, batch=a.batch, cameras=a.cameras,
         vertices=a.vertices, nodes=a.nodes, repeats=a.repeats, raster=a.raster)


if __name__ == "__main__":
    _cli()
