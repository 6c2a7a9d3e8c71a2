"""DefNet benchmark (issue 12): what the silhouette term's two halves and the learning rate do to
DefNet, on the demo's own outputs.

Input: a ``studio demo`` folder (default ``out/demo``) with a trained model. Every variant
trains DefNet alone (``studio train --stage defnet``) from the demo's PoseNet on the demo's
training set, with the demo's config (the ``small`` profile, camera ``cam05`` held out) plus
the variant's ``defnet:`` overrides:

- ``eq11, lr 1e-4``: the paper's Eq. 11 alone at the learning rate the small profile had
  before (the demo's DefNet until 2026-12-24);
- ``both halves, lr 1e-4``: Eq. 11 plus the data-to-model half;
- ``eq11, lr 1e-5``: Eq. 11 alone at the paper's learning rate;
- ``both halves, lr 1e-5``: the default now;
- ``default, ARAP x1000``: the paper's ARAP weight applied per millimetre, the unit of the
  lab's implementation (the suite's L_arap is in metres).

Scored, each against PoseNet alone on the same inputs (AMVIoU %, docs/evaluation.md):

- **in-sample**: training samples (the 13 training cameras, training frames), through
  ``deepcap.train.validate`` (the multi-view aligned translation, as in training);
- **held-out camera**: the same frames seen by ``cam05``, never a network input;
- **held-out take**: the demo's ``heldout/`` take through ``cam05`` (another motion and look),
  ``studio infer`` then ``deepcap.evaluate`` with the true translation, when the demo has one;
- what DefNet outputs on the held-out camera's samples: the mean |A| (rad) and, per node, the
  spread of A across samples (rad; near 0 means one deformation for every input), and the
  boundary vertices of the deformed mesh relative to PoseNet's.

A second table takes the network out: A and T of one training frame optimised directly
(Adam, 200 steps at 1e-3) on the DefNet objective with Eq. 11 alone and with both halves,
and the mean IoU over the frame's views before and after. Models are kept in
``DEMO/defnet_ablation/<variant>`` and reused when their config is unchanged. Writes
``bench/results/defnet.json`` and ``defnet.md``; asserts nothing.

    .venv/bin/python -m bench.bench_defnet [--demo out/demo] [--quick]
"""

from __future__ import annotations

import argparse
import json
import shutil
import subprocess
import sys
import tempfile
from pathlib import Path

import numpy as np
import torch

from rig.fileio import atomic_write_text

HELD_OUT_CAMERA = "cam05"
VARIANTS: dict[str, dict] = {
    "eq11, lr 1e-4": {"learning_rate": 1.0e-4, "data_to_model": False},
    "both halves, lr 1e-4": {"learning_rate": 1.0e-4},
    "eq11, lr 1e-5": {"learning_rate": 1.0e-5, "data_to_model": False},
    "both halves, lr 1e-5 (default)": {"learning_rate": 1.0e-5},
    "default, ARAP x1000": {"learning_rate": 1.0e-5, "w_arap": 1.5e6},
}
QUICK = ("eq11, lr 1e-5", "both halves, lr 1e-5 (default)")


def _slug(name: str) -> str:
    return "".join(c if c.isalnum() else "_" for c in name).strip("_")


def variant_config(demo: Path, overrides: dict, iterations: int | None) -> str:
    """The demo's training config with the variant's ``defnet:`` overrides, as YAML text."""
    from rig.formats.yamlio import dump_yaml, load_yaml

    cfg = dict(load_yaml(demo / "train.yaml") or {})
    d = dict(cfg.get("defnet") or {})
    d.update(overrides)
    if iterations is not None:
        d["iterations"] = iterations
    cfg["defnet"] = d
    return dump_yaml(cfg)


def train_variant(demo: Path, folder: Path, config: str) -> Path:
    """DefNet trained from the demo's PoseNet into ``folder`` (reused when its config is the
    same)."""
    stamp = folder / "variant.yaml"
    if (folder / "model.yaml").is_file() and stamp.is_file() and stamp.read_text() == config:
        print(f"  reusing {folder}", flush=True)
        return folder
    shutil.rmtree(folder, ignore_errors=True)
    folder.mkdir(parents=True)
    shutil.copy2(demo / "model" / "posenet.safetensors", folder / "posenet.safetensors")
    cfg = folder / "config_in.yaml"
    cfg.write_text(config)
    cmd = [sys.executable, "-m", "rig.cli.main", "train", str(demo / "dataset"), "-o",
           str(folder), "--config", str(cfg), "--stage", "defnet", "--device", "cpu"]
    print("  " + " ".join(cmd[2:]), flush=True)
    subprocess.run(cmd, check=True)
    atomic_write_text(stamp, config)
    return folder


class _Scene:
    """The demo's character, cameras and training set, loaded once."""

    def __init__(self, demo: Path):
        from deepcap.character.subject import load_character
        from deepcap.data.loader import DatasetReader, StudioTrainingDataset
        from deepcap.layers.character_model import CharacterModel
        from deepcap.networks.model import load_model
        from deepcap.track.mvbl import is_closed
        from deepcap.track.run import cameras_from_dataset

        self.dataset = demo / "dataset"
        self.reader = DatasetReader(self.dataset)
        base = load_model(demo / "model")
        self.character = load_character(base.subject_folder, dtype=torch.float32,
                                        device="cpu")
        self.cams = cameras_from_dataset(self.reader, torch.float32, "cpu")
        self.model = CharacterModel(self.character, self.cams, 0.4)
        self.front_only = is_closed(self.character.faces)
        self.plain = StudioTrainingDataset(self.dataset, None, multiview=True, with_dt=False)
        self.with_dt = StudioTrainingDataset(self.dataset, None, multiview=True, with_dt=True)
        cam = self.reader.index[:, 1]
        held = self.reader.camera_names.index(HELD_OUT_CAMERA)
        self.samples = {"in-sample": np.flatnonzero(cam != held),
                        "held-out camera": np.flatnonzero(cam == held)}


def score_samples(scene: _Scene, model_dir: Path, n: int) -> dict:
    """AMVIoU of PoseNet alone and with DefNet on ``n`` samples of each set, and DefNet's
    output statistics on the held-out camera's samples."""
    from deepcap.layers.visibility import boundary_vertices, coverage_mask
    from deepcap.losses.silhouette import project_to_dt
    from deepcap.networks.model import load_model
    from deepcap.train.objectives import deformed_prediction, pose_prediction
    from deepcap.train.validate import evenly, validate

    m = load_model(model_dir)
    out: dict = {}
    for name, ids in scene.samples.items():
        v = validate(scene.model, m.posenet, m.defnet, scene.plain, evenly(ids, n),
                     front_only=scene.front_only).metrics
        out[name] = {"PoseNet": v["AMVIoU_posenet"], "PoseNet + DefNet": v["AMVIoU"]}
    A_all, counts = [], []
    for i in evenly(scene.samples["held-out camera"], min(n, 8)):
        it = scene.with_dt[int(i)]
        b = {k: v[None] for k, v in it.items() if torch.is_tensor(v)}
        with torch.no_grad():
            theta, alpha = m.posenet(b["image"])
            pred = pose_prediction(scene.model, theta, alpha, b["camera"], b["keypoints"],
                                   b["confidence"])
            A, T = m.defnet(b["image"])
            A_all.append(A[0].numpy())
            n_b = []
            for a, t in ((None, None), (A, T)):
                V = deformed_prediction(scene.model, pred, a, t).vertices
                uv = project_to_dt(V, scene.cams, b["dt_scale"], b["dt_offset"])
                D = b["dt"].shape[-1]
                cov = coverage_mask(uv, scene.character.faces, (D, D),
                                    front_only=scene.front_only)
                n_b.append(int((boundary_vertices(uv, cov) & b["views"][..., None]).sum()))
            counts.append(n_b[1] / max(n_b[0], 1))
    A_arr = np.stack(A_all)  # (S, K, 3)
    out["outputs"] = {"mean_abs_A_rad": float(np.abs(A_arr).mean()),
                      "spread_A_across_samples_rad": float(A_arr.std(0).mean()),
                      "boundary_vertices_vs_posenet": float(np.mean(counts))}
    return out


def score_take(demo: Path, model_dir: Path, work: Path) -> dict | None:
    """AMVIoU on the demo's held-out take through cam05, PoseNet alone and with DefNet."""
    if not (demo / "heldout" / "ground_truth").is_dir():
        return None
    from bench.bench_model import infer_held_out
    from deepcap.evaluate.run import evaluate, read_prediction, read_truth

    truth = read_truth(demo / "heldout" / "ground_truth")
    row = {}
    for label, use in (("PoseNet", False), ("PoseNet + DefNet", True)):
        folder, _ = infer_held_out(demo, model_dir, demo / "heldout",
                                   work / f"{model_dir.name}-{use}", None, None, None,
                                   use_defnet=use)
        row[label] = evaluate(read_prediction(folder, label), truth, pose_every=1,
                              iou_every=1)["AMVIoU"]
    return row


def direct_optimisation(scene: _Scene, model_dir: Path, steps: int, sample: int = 0) -> dict:
    """A and T of one training frame optimised directly (no network) on the DefNet objective,
    with Eq. 11 alone and with both halves: mean IoU over the frame's views before and after.
    """
    from deepcap.evaluate.silhouettes import crop_masks, view_ious
    from deepcap.networks.model import load_model
    from deepcap.train.config import DefNetTraining
    from deepcap.train.objectives import defnet_objective, deformed_prediction, pose_prediction

    m = load_model(model_dir)
    d = DefNetTraining()
    it = scene.with_dt[sample]
    b = {k: v[None] for k, v in it.items() if torch.is_tensor(v)}
    row = {int(f): i for i, f in enumerate(scene.reader.frames)}[int(it["frame"])]
    masks, crops, valid = crop_masks(scene.reader, row)
    with torch.no_grad():
        theta, alpha = m.posenet(b["image"])
        pred = pose_prediction(scene.model, theta, alpha, b["camera"], b["keypoints"],
                               b["confidence"])
    out = {}
    K = scene.character.n_nodes
    for label, d2m in (("eq11", False), ("both halves", True)):
        A = torch.zeros(1, K, 3, requires_grad=True)
        T = torch.zeros(1, K, 3, requires_grad=True)
        opt = torch.optim.Adam([A, T], lr=1e-3)
        ious = []
        for step in range(steps + 1):
            deformed = deformed_prediction(scene.model, pred, A, T)
            if step in (0, steps):
                iou = view_ious(deformed.vertices.detach(), scene.character.faces, scene.cams,
                                masks[None], crops[None], valid[None], scene.front_only)
                ious.append(float(np.nanmean(iou) * 100))
            if step == steps:
                break
            loss, _ = defnet_objective(scene.model, deformed, A, T, b["keypoints"],
                                       b["confidence"], b["dt"].float(), b["dt_scale"],
                                       b["dt_offset"], b["views"], d.w_silhouette,
                                       d.w_kpgraph, d.w_arap, scene.front_only,
                                       data_to_model=d2m)
            opt.zero_grad()
            loss.backward()
            opt.step()
        out[label] = {"IoU_before": ious[0], "IoU_after": ious[1]}
    return {"frame": int(it["frame"]), "camera": scene.reader.camera_names[int(it["camera"])],
            "steps": steps, "rows": out}


def markdown(res: dict) -> str:
    lines = ["| DefNet variant | in-sample | held-out camera | held-out take | mean abs A rad | "
             "spread of A rad | boundary vertices |", "|---|---|---|---|---|---|---|"]
    for name, r in res["variants"].items():
        def pair(s: dict | None) -> str:
            return "-" if s is None else f"{s['PoseNet']:.1f} -> {s['PoseNet + DefNet']:.1f}"
        o = r["outputs"]
        lines.append(f"| {name} | {pair(r['in-sample'])} | {pair(r['held-out camera'])} | "
                     f"{pair(r.get('held-out take'))} | {o['mean_abs_A_rad']:.3f} | "
                     f"{o['spread_A_across_samples_rad']:.3f} | "
                     f"{o['boundary_vertices_vs_posenet']:.2f} |")
    if res.get("direct"):
        dr = res["direct"]
        lines += ["", f"Direct optimisation of A and T, frame {dr['frame']} "
                      f"(input {dr['camera']}), {dr['steps']} Adam steps at 1e-3, mean IoU % "
                      "over its views:", "", "| silhouette term | before | after |",
                  "|---|---|---|"]
        for k, v in dr["rows"].items():
            lines.append(f"| {k} | {v['IoU_before']:.1f} | {v['IoU_after']:.1f} |")
    return "\n".join(lines)


def main(out_dir: str | Path = "bench/results", quick: bool = False,
         demo: str | Path = "out/demo", variants: list[str] | None = None) -> dict:
    demo = Path(demo)
    if not (demo / "model" / "posenet.safetensors").is_file():
        from bench.bench_model import _ensure_demo

        _ensure_demo(demo, quick)
    names = variants or list(QUICK if quick else VARIANTS)
    unknown = [n for n in names if n not in VARIANTS]
    if unknown:
        raise SystemExit(f"unknown variant(s) {unknown}; known: {list(VARIANTS)}")
    scene = _Scene(demo)
    work = Path(tempfile.mkdtemp(prefix="bench-defnet-"))
    res: dict = {"demo": str(demo), "held_out_camera": HELD_OUT_CAMERA, "variants": {}}
    for name in names:
        print(f"variant {name}", flush=True)
        folder = train_variant(demo, demo / "defnet_ablation" / _slug(name),
                               variant_config(demo, VARIANTS[name], 30 if quick else None))
        r = score_samples(scene, folder, 16 if quick else 32)
        r["held-out take"] = None if quick else score_take(demo, folder, work)
        res["variants"][name] = r
    res["direct"] = direct_optimisation(scene, demo / "model", 40 if quick else 200)
    shutil.rmtree(work, ignore_errors=True)
    default = res["variants"].get("both halves, lr 1e-5 (default)")
    if default:
        res["summary"] = {
            "DefNet minus PoseNet AMVIoU, held-out camera": round(
                default["held-out camera"]["PoseNet + DefNet"]
                - default["held-out camera"]["PoseNet"], 2)}
        if default.get("held-out take"):
            t = default["held-out take"]
            res["summary"]["DefNet minus PoseNet AMVIoU, held-out take"] = round(
                t["PoseNet + DefNet"] - t["PoseNet"], 2)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "defnet.json", json.dumps(res, indent=2, default=float) + "\n")
    table = markdown(res)
    atomic_write_text(out / "defnet.md", table + "\n")
    print(table)
    return res


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--demo", default="out/demo", help="a `studio demo` output folder")
    ap.add_argument("--out", default="bench/results")
    ap.add_argument("--quick", action="store_true", help="two variants, 30 DefNet steps")
    ap.add_argument("--variant", action="append", default=None,
                    help=f"run only these (repeatable): {', '.join(VARIANTS)}")
    args = ap.parse_args()
    main(args.out, args.quick, args.demo, args.variant)
