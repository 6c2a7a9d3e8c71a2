"""Character-builder benchmark: reconstruction accuracy against the true mesh, and time.

Every input comes from the suite's own stages, as in ``studio demo``: a simulated calibration
capture calibrated by ``calibrate`` (the floor board sets the world frame), a T-pose set
rendered with that studio (14 cameras at 1024 px; ``quick``: 8 at 512 px), its masks keyed and
its keypoints detected with MediaPipe (:func:`capture.template.inputs.prepare_inputs`, what
``studio template`` does without ``--masks`` and ``--keypoints``), no clothing labels. The
simulator's truth is read only to score: against the true template, the symmetric Chamfer
distance (mean, p95, mm) of the visual hull alone and of the final template, split by body
region (each sample belongs to the region of its nearest true vertex: the joint that moves it
most, and the skirt by its true clothing label), the joint errors (mm), and the wall and CPU
time of every step. Writes bench/results/template.json and prints a table; asserts nothing.

    .venv/bin/python -m bench.bench_template [--quick] [--seed N] [--out DIR]
        [--steps limbs,hems,photo,sparse,fit | none] [--ablation]
    .venv/bin/python -m bench.bench_template --tpose DIR --calibration FILE

``--tpose`` reuses a set written by ``studio sim tpose`` (its ``ground_truth`` scores);
``--calibration`` is then that studio's calibration from ``studio calibrate``.

``--steps`` builds with only the listed steps after the visual hull (:data:`STEPS`; the
remeshing always runs). ``--ablation`` also builds once for each leading part of
:data:`STEPS` (none, the limb prior, then the hems, ...) on the same inputs and prints the
table of docs/character-builder.md ("Steps and what each contributes"), written to the JSON as
``ablation``.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shutil
import time
from pathlib import Path

import numpy as np

from rig.fileio import atomic_write_text

REGIONS = {
    "head": ("head", "neck"),
    "torso": ("pelvis", "spine_lower", "spine_upper", "r_clavicle", "l_clavicle"),
    "upper_arms": ("r_shoulder", "l_shoulder"),
    "forearms": ("r_elbow", "l_elbow"),
    "hands": ("r_wrist", "l_wrist", "r_hand", "l_hand"),
    "legs": ("r_hip", "l_hip", "r_knee", "l_knee"),
    "feet": ("r_ankle", "l_ankle", "r_toe", "l_toe"),
}
"""Body regions by the joint with the largest skinning weight (plus ``skirt`` by label)."""

STEPS = ("limbs", "hems", "photo", "sparse", "fit")
"""The builder's steps after the visual hull, in the order they run: the limb prior, the hem
closing, the photo-consistency offsets, the sparse COLMAP points (``RefineConfig`` and
``TemplateConfig.use_colmap``) and, after the remeshing, the fit of the remeshed template to the
refined surface (``TemplateConfig.fit_remeshed``)."""

STEP_LABELS = {"limbs": "limb prior (arms, hands, legs)",
               "hems": "hem closing at the silhouettes' hem height (skirt)",
               "photo": "gated photo-consistency (curvature-bent patches)",
               "sparse": "sparse COLMAP points",
               "fit": "fitting the remeshed template to the refined surface"}


def parse_steps(text: str) -> tuple[str, ...]:
    """``--steps``: comma-separated names of :data:`STEPS` (``all``, ``none``), in
    :data:`STEPS` order."""
    if text.strip() in ("all", ""):
        return STEPS
    if text.strip() == "none":
        return ()
    names = [t.strip() for t in text.split(",") if t.strip()]
    unknown = [n for n in names if n not in STEPS]
    if unknown:
        raise argparse.ArgumentTypeError(f"unknown step {', '.join(unknown)}: the steps are "
                                         f"{', '.join(STEPS)} (or all, none)")
    return tuple(n for n in STEPS if n in names)


def template_config(steps=STEPS):
    """The builder's default ``TemplateConfig`` with only ``steps`` (of :data:`STEPS`) on."""
    from dataclasses import replace

    from capture.template.cli import TemplateConfig

    cfg = TemplateConfig()
    return replace(cfg, use_colmap="sparse" in steps, fit_remeshed="fit" in steps,
                   refine=replace(cfg.refine, limb_prior="limbs" in steps,
                                  hem_closing="hems" in steps,
                                  photo_consistency="photo" in steps))


def vertex_regions(truth) -> tuple[list[str], np.ndarray]:
    """``(region names, (N,) region index of every true vertex)``."""
    names = list(REGIONS) + ["skirt"]
    joint_region = {}
    for k, joints in enumerate(REGIONS.values()):
        for j in joints:
            joint_region[truth.skeleton.joint_index(j)] = k
    owner = np.argmax(truth.skin_weights, axis=1)
    region = np.array([joint_region[int(j)] for j in owner], dtype=np.int64)
    if "skirt" in truth.rigidity_table.names:
        region[truth.vertex_labels == truth.rigidity_table.names.index("skirt")] = len(names) - 1
    return names, region


def chamfer_by_region(vertices, faces, truth, *, n_samples: int = 50000,
                      rng: np.random.Generator) -> dict:
    """Symmetric Chamfer mean / p95 (mm) overall and per body region, and each region's share
    of the overall mean (``contribution_mm``: the regions' contributions add up to the mean)."""
    from scipy.spatial import cKDTree

    from capture.template.report import sample_surface, surface_distance

    names, region = vertex_regions(truth)
    a_pts = sample_surface(vertices, faces, n_samples, rng)
    b_pts = sample_surface(truth.vertices, truth.faces, n_samples, rng)
    a = surface_distance(a_pts, truth.vertices, truth.faces)
    b = surface_distance(b_pts, vertices, faces)
    tree = cKDTree(truth.vertices)
    reg = region[tree.query(np.concatenate([a_pts, b_pts]))[1]]
    both = 1000.0 * np.concatenate([a, b])
    out = {"mean_mm": float(both.mean()), "p95_mm": float(np.percentile(both, 95)),
           "max_mm": float(both.max()), "accuracy_mm": float(1000.0 * a.mean()),
           "completeness_mm": float(1000.0 * b.mean()), "regions": {}}
    for k, name in enumerate(names):
        sel = reg == k
        if sel.any():
            out["regions"][name] = {
                "area_fraction": round(float(sel.mean()), 4),
                "mean_mm": round(float(both[sel].mean()), 3),
                "p95_mm": round(float(np.percentile(both[sel], 95)), 3),
                "contribution_mm": round(float(both[sel].sum() / len(both)), 3)}
    return out


def _calibrate(work: Path, n_cam: int, px: int, seed: int):
    """``(estimated calibration path, true rig)``: a simulated board capture (1024 px: the
    floor board that sets the world frame is too small at 512) of a studio drawn from ``seed``,
    calibrated by the suite and scaled to ``px`` (the true rig renders the T-pose set)."""
    from calibrate.pipeline import CalibrationConfig, calibrate_capture
    from rig.boards import read_board
    from rig.formats.studio import read_calibration, write_calibration
    from rig.rig import Rig
    from rig.sim.calibration_capture import CalibrationCaptureConfig, simulate_calibration_capture

    capture = work / "calibration_capture"
    simulate_calibration_capture(capture, CalibrationCaptureConfig(n_cameras=n_cam),
                                 rng=np.random.default_rng(seed), progress=False)
    est = calibrate_capture(capture, read_board(capture / "board.yaml"),
                            CalibrationConfig(floor_frame="000000"), progress=False).rig
    est = Rig([c.scaled(px / c.width) for c in est.cameras], trigger=est.trigger,
              world=est.world, extra=dict(est.extra))
    write_calibration(est, work / "calibration.yaml")
    return work / "calibration.yaml", read_calibration(capture / "ground_truth" / "calibration.yaml")


def main(out_dir: str | Path = "bench/results", quick: bool = False,
         tpose: str | Path | None = None, seed: int = 0,
         calibration: str | Path | None = None, steps: tuple[str, ...] = STEPS,
         ablation: bool = False) -> dict:
    import tempfile

    from capture.template.cli import build_template
    from capture.template.hull import visual_hull
    from capture.template.inputs import prepare_inputs
    from capture.template.reconstruct import load_photo_set
    from rig.formats.studio import read_calibration
    from rig.formats.subject import read_subject

    _check_options(tpose, calibration, steps, ablation)
    work = Path(tempfile.mkdtemp(prefix="bench-template-"))
    tpose, calibration, calibrate_s, sim_s = _tpose_set(work, quick, tpose, calibration, seed)
    truth = read_subject(tpose / "ground_truth" / "subject")  # scoring only
    rng = np.random.default_rng(seed)
    rig = read_calibration(calibration)
    n_cam, px = len(rig), int(rig.cameras[0].image_size[0])
    t1 = time.perf_counter()
    inputs = prepare_inputs(tpose, calibration, work / "subject")
    inputs_s = time.perf_counter() - t1
    photos = load_photo_set(tpose, rig, inputs.masks_dir)
    hull = visual_hull(photos.cameras, photos.masks)
    hull_stats = chamfer_by_region(hull.vertices, hull.faces, truth, rng=rng)
    rows = _ablation_rows(tpose, calibration, work, inputs, truth, seed) if ablation else []
    load0 = os.getloadavg()
    c0 = time.process_time()
    report = build_template(tpose, calibration, work / "subject", masks_dir=inputs.masks_dir,
                            keypoints=inputs.keypoints, config=template_config(steps))
    cpu_s = time.process_time() - c0
    built = read_subject(work / "subject")
    final = chamfer_by_region(built.vertices, built.faces, truth, rng=rng)
    joint_mm = 1000 * np.linalg.norm(built.skeleton.rest_joint_positions()
                                     - truth.skeleton.rest_joint_positions(), axis=1)
    if ablation:
        rows.append({"steps": list(steps), "mean_mm": final["mean_mm"], "p95_mm": final["p95_mm"]})
    result = {
        "cameras": n_cam, "image_px": px, "seed": seed, "steps": list(steps),
        "cpu_count": os.cpu_count(),
        "inputs": {"calibration": "studio calibrate of a simulated capture" if calibrate_s
                   else str(calibration), "masks": inputs.masks_source,
                   "keypoints": inputs.keypoints_source, "labels": "none"},
        "load_average_before": [round(x, 2) for x in load0],
        "load_average": [round(x, 2) for x in os.getloadavg()],
        "python": platform.python_version(), "simulate_s": round(sim_s, 1),
        "calibrate_s": round(calibrate_s, 1), "key_and_detect_s": round(inputs_s, 1),
        "hull": {**hull_stats, "voxel_m": hull.voxel_m, "time_s": hull.elapsed_s},
        "template": {**final, "n_vertices": built.n_vertices},
        "joints_mm": dict(zip(built.skeleton.joint_names, np.round(joint_mm, 1).tolist())),
        "joint_median_mm": float(np.median(joint_mm)),
        "timings_s": report.timings_s, "total_s": report.total_s,
        "cpu_s": round(cpu_s, 1), "cpu_timings_s": report.cpu_timings_s,
        "refine": report.refine, "n_sparse_points": report.n_sparse_points,
    }
    table = {"hull": {"mean_mm": hull_stats["mean_mm"], "p95_mm": hull_stats["p95_mm"]},
             "rows": rows}
    if ablation:
        result["ablation"] = table
    shutil.rmtree(work, ignore_errors=True)
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    atomic_write_text(out / "template.json", json.dumps(result, indent=2) + "\n")
    print_table(result, joint_mm, inputs_s, cpu_s, load0)
    if ablation:
        print(ablation_markdown(table, seed))
    return result


def _check_options(tpose: str | Path | None, calibration: str | Path | None,
                   steps: tuple[str, ...], ablation: bool) -> None:
    """``--tpose`` with ``--calibration``, ``--ablation`` without ``--steps`` (SystemExit)."""
    if (tpose is None) != (calibration is None):
        raise SystemExit("--tpose and --calibration go together (a simulated set and its "
                         "studio's calibration from `studio calibrate`)")
    if ablation and tuple(steps) != STEPS:
        raise SystemExit("--ablation builds with every leading part of all the steps; leave "
                         "out --steps")


def _tpose_set(work: Path, quick: bool, tpose: str | Path | None,
               calibration: str | Path | None, seed: int) -> tuple[Path, Path, float, float]:
    """``(T-pose set, its calibration, calibrate s, simulate s)``: the ones given, or a
    studio drawn from ``seed`` calibrated by the suite (:func:`_calibrate`) and a T-pose set
    rendered with it (14 cameras at 1024 px; ``quick``: 8 at 512 px)."""
    from rig.sim.synthetic_session import SimSessionConfig, simulate_session

    n_cam, px = (8, 512) if quick else (14, 1024)
    t0 = time.perf_counter()
    if tpose is None:
        calibration, true_rig = _calibrate(work, n_cam, px, seed)
        calibrate_s = time.perf_counter() - t0
        tpose = work / "tpose"
        simulate_session(tpose, SimSessionConfig(n_cameras=n_cam, n_frames=1,
                                                 image_size=(px, px), tpose_set=True),
                         seed=seed, progress=False, rig=true_rig)
    else:
        calibrate_s = 0.0
    tpose, calibration = Path(tpose), Path(calibration)  # both given: _check_options
    return tpose, calibration, calibrate_s, time.perf_counter() - t0 - calibrate_s


def _ablation_rows(tpose: Path, calibration: Path, work: Path, inputs, truth, seed: int
                   ) -> list[dict]:
    """One row per leading part of :data:`STEPS` but the whole (which ``main`` builds): the
    template built with those steps only, scored against the truth."""
    from capture.template.cli import build_template
    from rig.formats.subject import read_subject

    rows = []
    for k in range(len(STEPS)):
        row_dir = work / f"ablation_{k}"
        build_template(tpose, calibration, row_dir, masks_dir=inputs.masks_dir,
                       keypoints=inputs.keypoints, config=template_config(STEPS[:k]))
        row = read_subject(row_dir)
        c = chamfer_by_region(row.vertices, row.faces, truth,
                              rng=np.random.default_rng([seed, k]))
        rows.append({"steps": list(STEPS[:k]), "mean_mm": c["mean_mm"], "p95_mm": c["p95_mm"]})
    return rows


def print_table(result: dict, joint_mm: np.ndarray, inputs_s: float, cpu_s: float,
                load0: tuple[float, float, float]) -> None:
    """The inputs, the Chamfer distances by region (hull and final template), the joint errors
    ``joint_mm`` (J,) and the time of each step."""
    inputs, hull_stats, final = result["inputs"], result["hull"], result["template"]
    print(f"inputs: {inputs['calibration']}, masks {inputs['masks']}, keypoints "
          f"{inputs['keypoints']} ({inputs_s:.1f} s), no labels; seed {result['seed']}")
    print(f"{'region':14s} {'hull mean':>9s} {'p95':>6s} {'final mean':>10s} {'p95':>6s} "
          f"{'share':>6s}")
    for name, r in final["regions"].items():
        h = hull_stats["regions"].get(name, {})
        print(f"{name:14s} {h.get('mean_mm', float('nan')):9.2f} "
              f"{h.get('p95_mm', float('nan')):6.2f} {r['mean_mm']:10.2f} {r['p95_mm']:6.2f} "
              f"{r['contribution_mm']:6.3f}")
    print(f"{'all':14s} {hull_stats['mean_mm']:9.2f} {hull_stats['p95_mm']:6.2f} "
          f"{final['mean_mm']:10.2f} {final['p95_mm']:6.2f}")
    print(f"joints: median {np.median(joint_mm):.1f} mm, max {joint_mm.max():.1f} mm ("
          + ", ".join(f"{n} {e:.0f}" for n, e in zip(result["joints_mm"], joint_mm)
                      if e > 8.0) + ")")
    print(f"  {'step':24s} {'wall s':>7s} {'cpu s':>7s}")
    for k, v in result["timings_s"].items():
        print(f"  {k:24s} {v:7.1f} {result['cpu_timings_s'].get(k, float('nan')):7.1f}")
    print(f"  {'total':24s} {result['total_s']:7.1f} {cpu_s:7.1f}  (load average "
          f"{load0[0]:.1f} before, {os.getloadavg()[0]:.1f} after, {os.cpu_count()} cores)")


def ablation_markdown(ablation: dict, seed: int) -> str:
    """The ablation table (docs/character-builder.md) from the JSON's ``ablation`` entry: the
    hull alone, then one row per leading part of :data:`STEPS` (each remeshed)."""
    lines = ["| steps after the visual hull | Chamfer mean / p95 (mm) |", "|---|---|",
             f"| none: distance-based visual hull, 10 mm voxels, marching cubes (not remeshed) "
             f"| {ablation['hull']['mean_mm']:.2f} / {ablation['hull']['p95_mm']:.2f} |"]
    for row in ablation["rows"]:
        steps = row["steps"]
        label = ("remeshed hull, no refinement" if not steps
                 else "+ " + STEP_LABELS[steps[-1]])
        lines.append(f"| {label} | {row['mean_mm']:.2f} / {row['p95_mm']:.2f} |")
    lines.append(f"\n(`python -m bench.bench_template --seed {seed} --ablation`)")
    return "\n".join(lines)


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--quick", action="store_true", help="8 cameras at 512 px")
    ap.add_argument("--seed", type=int, default=0, help="seed of the simulated studio and "
                    "subject")
    ap.add_argument("--tpose", default=None, help="reuse this simulated T-pose set")
    ap.add_argument("--calibration", default=None, help="with --tpose: its studio's "
                    "calibration from `studio calibrate`")
    ap.add_argument("--steps", type=parse_steps, default=STEPS,
                    help=f"the steps after the visual hull to run, comma-separated, of "
                    f"{', '.join(STEPS)} (or all, none); default all")
    ap.add_argument("--ablation", action="store_true",
                    help="also build with each leading part of the steps and print the "
                    "ablation table")
    ap.add_argument("--out", default="bench/results")
    args = ap.parse_args()
    main(args.out, args.quick, args.tpose, args.seed, args.calibration, args.steps,
         args.ablation)
