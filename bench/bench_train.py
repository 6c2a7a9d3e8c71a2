"""Training benchmark (issue "Train a subject model"): where a training step's time goes, as a
ratio to the bare ResNet-50 forward + backward on the same batch in the same run, and the
loader's throughput against what the step consumes.

On a training set built by the suite's own stages (``--dataset DATASET``; by default the one
``studio demo --quick`` writes under ``--work``, built first when missing: calibration from
board images, keyed masks, MediaPipe keypoints, the template from T-pose photos). Times, with
the paper's networks (ResNet-50 at 256 px, BatchNorm) at a CPU-sized batch:

- PoseNet step: loading the batch, the GPU-style augmentation, the network forward, the
  kinematics + alignment + keypoint and limit losses, backward, Adam;
- DefNet step: the frozen PoseNet's forward, DefNet's forward, the deformation layer, the
  boundary raster, rho, the silhouette, keypoint-graph and ARAP losses, backward, Adam;
- the peers: a bare torchvision ResNet-50 forward + backward on the same batch (and for DefNet
  one more no-grad forward: PoseNet's), so ``overhead = step / peer - 1`` is what the layers,
  losses and data path add (goal: under 25 %). Each repeat times a step and its peer back to
  back (alternating which goes first); besides the ratio of the medians the table gives the
  median of the per-repeat ratios (``paired``), which a load changing over the run disturbs
  less, and the same with process CPU time (``cpu``);
- the boundary raster alone (coverage masks of every view of one DefNet batch, then the
  boundary vertices) with each rasteriser, ``'outline'`` (what the step uses) and the exact
  ``'torch'`` reference, and how many boundary vertices the two disagree on;
- the loader: samples per second with 0 and 2 workers (PoseNet's keypoint-only samples, DefNet's
  with every view's distance image) against the samples per second a step consumes.

Writes ``OUT/train.json``, prints a table, asserts nothing. Compare ratios, not seconds: the
machine may be shared.

    .venv/bin/python -m bench.bench_train [--dataset DATASET] [--out bench/results] [--quick]
        [--batch 4] [--threads 2] [--device cpu|cuda]
"""

from __future__ import annotations

import argparse
import gc
import json
import platform
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import torch

from rig.fileio import atomic_write_text

REPO = Path(__file__).resolve().parent.parent


def _sync(device: torch.device) -> None:
    if device.type == "cuda":
        torch.cuda.synchronize(device)


def demo_dataset(work: Path) -> Path:
    """The training set of ``studio demo --quick`` in ``work`` (run up to it when missing)."""
    ds = work / "dataset"
    if not (ds / "dataset.yaml").is_file():
        cmd = [sys.executable, "-m", "rig.cli.main", "demo", "--quick", "--out", str(work),
               "--until", "dataset"]
        print("building the training set with the suite's stages:", " ".join(cmd[3:]))
        subprocess.run(cmd, check=True, cwd=REPO)
    return ds


def _median_times(fn, device: torch.device, repeats: int) -> dict:
    fn()  # warm-up: allocator, kernel choice, first memory maps
    walls: list[float] = []
    parts: list[dict] = []
    for _ in range(repeats):
        _sync(device)
        t0 = time.perf_counter()
        p = fn()
        _sync(device)
        walls.append(time.perf_counter() - t0)
        parts.append(p)
    k = int(np.argsort(walls)[len(walls) // 2])
    return {"wall_s": walls[k], "parts_s": parts[k]}


def _paired_times(fn, peer, device: torch.device, repeats: int) -> tuple[dict, dict, float]:
    """:func:`_median_times` of ``fn`` and of its ``peer`` run back to back in every repeat
    (alternating which goes first), and the median of the per-repeat ratios ``fn / peer``: on
    a shared machine the two halves of a pair see about the same load, separate runs need not."""
    fn(), peer()  # warm-up
    walls: dict = {"fn": [], "peer": []}
    cpus: dict = {"fn": [], "peer": []}
    parts: list[dict] = []
    for r in range(repeats):
        for which in (("fn", "peer") if r % 2 == 0 else ("peer", "fn")):
            _sync(device)
            t0, c0 = time.perf_counter(), time.process_time()
            p = (fn if which == "fn" else peer)()
            _sync(device)
            walls[which].append(time.perf_counter() - t0)
            cpus[which].append(time.process_time() - c0)
            if which == "fn":
                parts.append(p)
    k = int(np.argsort(walls["fn"])[len(walls["fn"]) // 2])
    ratio = float(np.median(np.array(walls["fn"]) / np.array(walls["peer"])))
    cpu_ratio = float(np.median(np.array(cpus["fn"]) / np.array(cpus["peer"])))
    return ({"wall_s": walls["fn"][k], "parts_s": parts[k], "walls_s": walls["fn"],
             "cpu_s": cpus["fn"], "paired_cpu_ratio": cpu_ratio},
            {"wall_s": float(np.median(walls["peer"])), "walls_s": walls["peer"],
             "cpu_s": cpus["peer"]}, ratio)


def raster_times(model, posenet, defnet, b: dict, front_only: bool, device: torch.device,
                 repeats: int) -> dict:
    """Median seconds of the boundary raster of batch ``b``'s DefNet mesh in every view, per
    rasteriser, and the boundary vertices each disagrees on with ``'torch'``."""
    from deepcap.data.loader import augment_batch
    from deepcap.layers.visibility import boundary_vertices, coverage_mask
    from deepcap.losses.silhouette import project_to_dt
    from deepcap.train.objectives import deformed_prediction, pose_prediction

    with torch.no_grad():
        image = augment_batch(b["image"], b["mask"], b["augment"])
        theta, alpha = posenet(image)
        A, T = defnet(image)
        pred = pose_prediction(model, theta, alpha, b["camera"], b["keypoints"], b["confidence"])
        V = deformed_prediction(model, pred, A, T).vertices
        uv = project_to_dt(V, model.cams, b["dt_scale"], b["dt_offset"])  # (B, C, N, 2)
    D, faces = b["dt"].shape[-1], model.character.faces
    out: dict = {"views": int(uv.shape[0] * uv.shape[1]), "triangles": int(faces.shape[0]),
                 "dt_px": int(D)}
    sets = {}
    for method in ("torch", "outline"):
        def run(method=method) -> dict:
            sets[method] = boundary_vertices(uv, coverage_mask(uv, faces, (D, D), method=method,
                                                               front_only=front_only))
            return {}

        out[f"{method}_s"] = _median_times(run, device, repeats)["wall_s"]
    out["boundary_vertices"] = int(sets["torch"].sum())
    out["boundary_differing"] = int((sets["torch"] != sets["outline"]).sum())
    return out


def step_times(dataset: Path, batch: int, device: torch.device, repeats: int) -> dict:
    """Median wall seconds of one PoseNet and one DefNet step and of their peers."""
    import torchvision

    from deepcap.character.subject import load_character
    from deepcap.data.loader import DatasetReader, StudioTrainingDataset
    from deepcap.layers.character_model import CharacterModel
    from deepcap.networks.regressors import DefNet, PoseNet
    from deepcap.track.mvbl import is_closed
    from deepcap.track.run import cameras_from_dataset
    from deepcap.train.config import paper_profile
    from deepcap.train.schedule import make_phases
    from deepcap.train.trainer import make_optimizer, step_objective

    cfg = paper_profile()
    reader = DatasetReader(dataset)
    character = load_character(dataset / "subject", device=device)
    model = CharacterModel(character, cameras_from_dataset(reader, torch.float32, str(device)))
    front = is_closed(character.faces)
    names = list(character.skeleton.landmark_names)
    phases = make_phases(cfg)
    torch.manual_seed(0)
    posenet = PoseNet(character.n_dofs, cfg.posenet_network).to(device)
    defnet = DefNet(character.n_nodes, cfg.defnet_network).to(device)
    # the peers: bare torchvision ResNet-50 on the same batch
    x = torch.rand(batch, 3, 256, 256, device=device)
    bare = torchvision.models.resnet50(weights=None).to(device)
    frozen = torchvision.models.resnet50(weights=None).to(device).eval()

    def fwd_bwd() -> dict:
        bare.zero_grad(set_to_none=True)
        bare(x).square().mean().backward()
        return {}

    def fwd_then_fwd_bwd() -> dict:
        with torch.no_grad():
            frozen(x)
        return fwd_bwd()

    peers = {"posenet": ("resnet50_fwd_bwd", fwd_bwd),
             "defnet": ("resnet50_fwd_plus_fwd_bwd", fwd_then_fwd_bwd)}
    out: dict = {}
    last: dict = {}
    for phase in (phases[0], phases[-1]):
        net = posenet if phase.network == "posenet" else defnet
        posenet.train(phase.network == "posenet").requires_grad_(phase.network == "posenet")
        defnet.train(phase.network == "defnet").requires_grad_(phase.network == "defnet")
        opt = make_optimizer(net)
        ds = StudioTrainingDataset(dataset, cfg.augment, multiview=True, defer_augmentation=True,
                                   with_dt=phase.network == "defnet")
        rng = np.random.default_rng(0)

        def step(ds=ds, rng=rng, phase=phase, net=net, opt=opt) -> dict:
            parts: dict = {}
            clock = [time.perf_counter()]

            def mark(name: str) -> None:
                _sync(device)
                now = time.perf_counter()
                parts[name] = parts.get(name, 0.0) + now - clock[0]
                clock[0] = now

            idx = rng.integers(0, len(ds), batch)
            items = [ds[(int(i), int(i))] for i in idx]
            b = {k: torch.stack([it[k] for it in items]).to(device) for k in items[0]}
            last["batch"] = b
            mark("data")
            loss, _ = step_objective(model, posenet, net, phase, 0, b, cfg, front, names, mark)
            opt.zero_grad(set_to_none=True)
            loss.backward()
            mark("backward")
            opt.step()
            mark("optimizer")
            return parts

        peer_name, peer = peers[phase.network]
        out[phase.network], out[peer_name], ratio = _paired_times(step, peer, device, repeats)
        out[phase.network]["paired_ratio"] = ratio
    out["raster"] = raster_times(model, posenet, defnet, last["batch"], front, device, repeats)
    return out


def loader_rates(dataset: Path, batch: int, batches: int) -> dict:
    """Samples per second of the training DataLoader (the trainer's settings)."""
    from torch.utils.data import DataLoader

    from deepcap.data.loader import AugmentConfig, DatasetReader, StudioTrainingDataset
    from deepcap.train.sampling import BatchPlan, PlanSampler

    n = len(DatasetReader(dataset))
    rates: dict = {}
    for kind, with_dt in (("posenet", False), ("defnet", True)):
        for workers in (0, 2):
            ds = StudioTrainingDataset(dataset, AugmentConfig(), multiview=True, with_dt=with_dt,
                                       defer_augmentation=True)
            plan = BatchPlan(np.arange(n), batch, 0, 0)
            loader = DataLoader(ds, batch_sampler=PlanSampler(plan, 0, batches + 1),
                                num_workers=workers,
                                multiprocessing_context="spawn" if workers else None)
            it = iter(loader)
            next(it)  # worker start-up is not throughput
            t0 = time.perf_counter()
            for _ in range(batches):
                next(it)
            rates[f"{kind}_workers{workers}"] = batch * batches / (time.perf_counter() - t0)
            del it, loader
            gc.collect()
    return rates


def main(out_dir: Path | str = Path("bench/results"), quick: bool = False, *,
         dataset: Path | None = None, work: Path = Path("out/bench_train"),
         batch: int | None = None, threads: int | None = None, device: str | None = None,
         repeats: int | None = None) -> dict:
    device_ = torch.device(device or ("cuda" if torch.cuda.is_available() else "cpu"))
    if threads:
        torch.set_num_threads(threads)
    batch = batch or (2 if quick else 4) if device_.type == "cpu" else batch or 32
    repeats = repeats or (1 if quick else 3)
    ds = dataset or demo_dataset(work)
    print(f"training benchmark on {ds}: batch {batch}, {device_}, "
          f"{torch.get_num_threads()} threads")
    st = step_times(ds, batch, device_, repeats)
    lr = loader_rates(ds, batch, 2 if quick else 6)
    pose, dnet = st["posenet"], st["defnet"]
    peer1, peer2 = st["resnet50_fwd_bwd"]["wall_s"], st["resnet50_fwd_plus_fwd_bwd"]["wall_s"]
    result = {
        "config": {"dataset": str(ds), "batch": batch, "device": str(device_),
                   "threads": torch.get_num_threads(), "torch": torch.__version__,
                   "machine": platform.processor() or platform.machine(), "repeats": repeats,
                   "networks": "ResNet-50 at 256 px, BatchNorm (the paper's)"},
        "steps": st, "loader_samples_per_s": lr,
        "demand_samples_per_s": {"posenet": batch / pose["wall_s"],
                                 "defnet": batch / dnet["wall_s"]},
    }
    result["summary"] = {
        "posenet_step_s": pose["wall_s"], "defnet_step_s": dnet["wall_s"],
        "posenet_overhead_vs_resnet50": pose["wall_s"] / peer1 - 1,
        "defnet_overhead_vs_resnet50": dnet["wall_s"] / peer2 - 1,
        "posenet_overhead_paired": pose["paired_ratio"] - 1,
        "defnet_overhead_paired": dnet["paired_ratio"] - 1,
        "posenet_overhead_paired_cpu": pose["paired_cpu_ratio"] - 1,
        "defnet_overhead_paired_cpu": dnet["paired_cpu_ratio"] - 1,
        "posenet_samples_per_s": batch / pose["wall_s"],
        "defnet_samples_per_s": batch / dnet["wall_s"],
        "raster_outline_s": st["raster"]["outline_s"],
        "raster_torch_s": st["raster"]["torch_s"],
        "loader_posenet_2workers_over_demand": lr["posenet_workers2"]
        / result["demand_samples_per_s"]["posenet"],
        "loader_defnet_2workers_over_demand": lr["defnet_workers2"]
        / result["demand_samples_per_s"]["defnet"],
    }
    print(f"\n{'step':10s} {'wall s':>8s} {'peer s':>8s} {'overhead':>9s} {'paired':>8s} "
          f"{'cpu':>8s}  parts (s)")
    for name, peer in (("posenet", peer1), ("defnet", peer2)):
        s = st[name]
        parts = "  ".join(f"{k} {v:.3f}" for k, v in s["parts_s"].items())
        print(f"{name:10s} {s['wall_s']:8.3f} {peer:8.3f} {s['wall_s'] / peer - 1:8.1%} "
              f"{s['paired_ratio'] - 1:8.1%} {s['paired_cpu_ratio'] - 1:8.1%}  {parts}")
    print("(overhead: median step / median peer - 1; paired: the median of step / peer - 1 over "
          "repeats that time each step right next to its peer; cpu: the same with process CPU "
          "time)")
    r = st["raster"]
    print(f"\nboundary raster of one DefNet batch ({r['views']} views, {r['triangles']} triangles, "
          f"{r['dt_px']} px): outline {r['outline_s']:.3f} s (the step's), torch "
          f"{r['torch_s']:.3f} s (exact reference); boundary vertices differing "
          f"{r['boundary_differing']} of {r['boundary_vertices']}")
    print("\nloader samples/s:", "  ".join(f"{k} {v:.1f}" for k, v in lr.items()))
    print("step demand samples/s:", "  ".join(
        f"{k} {v:.1f}" for k, v in result["demand_samples_per_s"].items()))
    out = Path(out_dir) / "train.json"
    out.parent.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out, json.dumps(result, indent=2) + "\n")
    print(f"wrote {out}")
    return result


def _cli(argv: list[str] | None = None) -> None:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--out", type=Path, default=Path("bench/results"))
    p.add_argument("--quick", action="store_true")
    p.add_argument("--dataset", type=Path, default=None, help="a training set (default: build "
                   "the demo's under --work)")
    p.add_argument("--work", type=Path, default=Path("out/bench_train"))
    p.add_argument("--batch", type=int, default=None)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--device", default=None)
    p.add_argument("--repeats", type=int, default=None)
    a = p.parse_args(argv)
    main(a.out, a.quick, dataset=a.dataset, work=a.work, batch=a.batch, threads=a.threads,
         device=a.device, repeats=a.repeats)


if __name__ == "__main__":
    _cli()
