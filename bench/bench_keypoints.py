"""Keypoint benchmark on real multi-view video (issue 16): ``studio keypoints`` with MediaPipe on
Pose2Sim's multi-person demo (4 video cameras, two people and a bystander, the lab's Qualisys
calibration, no detections shipped), scored by the independent held-out check of
``bench/real_keypoints.py`` (triangulate from the other views' raw detections with OpenCV and a
plain DLT, project into the held-out camera; the points the suite filled in excluded), next to
the detector's raw output of the same run.

Rows: ``studio keypoints VIDEOS --calibration Calib.qca.txt`` with

- ``--people 3``: every image searched for up to 3 people (MediaPipe finds one an image; the
  found ones are painted over and it looks again), the subject chosen by agreement across views
  and in time (``--person auto``); the raw detections (``--raw``) and the filtered output;
- ``--people 1`` (the default): one person tracked per camera, whoever MediaPipe follows; raw and
  filtered (not in ``--quick``);
- ``people3_refined2``: one more round: the refined calibration refined again from the
  keypoints made with it, and ``studio keypoints`` again;
- ``people3_refined``: the user path of docs/calibration.md section 8: the ``--people 3`` row's
  output refined (``studio calibrate refine``), then ``studio keypoints`` again with the
  refined calibration, MediaPipe's people re-used from the first run (``--candidates``), scored
  through the refined calibration on all frames and on the frames the refinement did not fit;
  ``people3_refined_committed``: the same with the calibration refined from the committed
  keypoints of the clip (``tests/data/pose2sim_multiperson_4cam/keypoints/people3.npz``).

Writes ``OUT/keypoints.json`` (figures, per-camera offsets, the filter's and the association's
reports, the commands), prints a table; ``--markdown`` renders the table of docs/keypoints.md
from a result file. Asserts nothing about time.

**The calibration refined from the subject** (issue 15, ``studio calibrate refine``): the lab
calibration refined from the ``--people 3`` row's filtered keypoints (or, with
``--refine-only``, from the copy in ``tests/data/pose2sim_multiperson_4cam/keypoints``), under
the default settings and variants (no prior, a tighter prior, other fit / held-out splits),
each scored by the same independent held-out check on the frames its fit did not use (the
refined calibration written as a Qualisys file and read by ``bench/real_keypoints.py``'s own
reader), before and after. Writes ``OUT/keypoints_refine.json``; ``--markdown-refine`` renders
the tables of docs/calibration.md.

    .venv/bin/python -m bench.bench_keypoints [--out bench/results] [--quick]
    .venv/bin/python -m bench.bench_keypoints --markdown bench/results/keypoints.json
    .venv/bin/python -m bench.bench_keypoints --refine-only [--out bench/results]
    .venv/bin/python -m bench.bench_keypoints --markdown-refine bench/results/keypoints_refine.json
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import shlex
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bench import real_keypoints as rk
from rig.fileio import atomic_write_text

REPO = Path(__file__).resolve().parents[1]
#: the rows: name -> (label, extra arguments of studio keypoints)
RUNS = {
    "people3": ("MediaPipe, `--people 3`, subject by association", ["--people", "3"]),
    "people1": ("MediaPipe, `--people 1` (one tracked person a camera)", ["--people", "1"]),
}


def command(root: Path, out: Path, raw: Path, extra: list[str], workers: int,
            calibration: Path | None = None) -> list[str]:
    """The ``studio keypoints`` command line of a row (``python -m rig.cli.main`` = ``studio``)."""
    return [sys.executable, "-m", "rig.cli.main", "keypoints", str(root), "--calibration",
            str(calibration or root / "Calib.qca.txt"), *extra, "--workers", str(workers),
            "--raw", str(raw), "-o", str(out), "--force"]


def candidates_path(work: Path) -> Path:
    """Every person MediaPipe found in the ``--people 3`` row (``studio keypoints
    --candidates``): written by its first run, re-used by every later one (the detections do
    not depend on the calibration)."""
    return work / "people3_candidates.npz"


def run_keypoints(root: Path, work: Path, name: str, workers: int = 1,
                  calibration: Path | None = None, out_name: str | None = None) -> dict:
    """Run one row's ``studio keypoints``; ``{"kp", "raw", "command", "wall_s", "log"}``."""
    work.mkdir(parents=True, exist_ok=True)
    out_name = out_name or name
    out, raw = work / f"{out_name}.npz", work / f"{out_name}_raw.npz"
    extra = list(RUNS[name][1])
    if name == "people3":
        extra += ["--candidates", str(candidates_path(work))]
    cmd = command(root, out, raw, extra, workers, calibration)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, check=False,
                          env={**os.environ, "COLUMNS": "160"})
    wall = time.perf_counter() - t0
    log = "\n".join(line for line in (proc.stdout + proc.stderr).splitlines()
                    if not line.startswith(("W0000", "I0000", "WARNING: All log")))
    if proc.returncode != 0:
        raise RuntimeError(f"studio keypoints failed (rc {proc.returncode}):\n{log[-3000:]}")
    shown = ["studio", *cmd[3:]]
    return {"kp": out, "raw": raw, "command": shlex.join(shown), "wall_s": wall, "log": log}


def _info(path: Path) -> dict:
    with np.load(path, allow_pickle=False) as z:
        return json.loads(str(z["info"]))


def score_run(root: Path, run: dict, calibration: Path | None = None,
              frames: np.ndarray | None = None) -> dict:
    """The figures of one row: raw detections and filtered output, scored through
    ``calibration`` (a Qualisys file; default the lab's), on ``frames`` (a row mask; default
    all)."""
    cal = rk.read_qca(calibration or root / "Calib.qca.txt")
    raw, kp = rk.load_keypoints(run["raw"]), rk.load_keypoints(run["kp"])
    if frames is not None:
        raw, kp = (_frames(k, frames) for k in (raw, kp))
    s_raw, s_kp = rk.score(raw, raw, cal), rk.score(kp, raw, cal)
    info = _info(run["kp"])
    # what an output without error would score here (the check's floor, rk.held_out_floor)
    floor = rk.held_out_floor(rk.triangulate_own(kp, cal).reshape(-1, 3), cal, kp["cameras"])
    return {"command": run["command"], "wall_s": run["wall_s"], "raw": s_raw, "filtered": s_kp,
            "targets": rk.targets(s_raw, s_kp), "held_out_floor": floor,
            "swaps": info.get("filter", {}).get("report", {}).get("swaps"),
            "swaps_temporal": info.get("filter", {}).get("report", {}).get("swaps_temporal"),
            "filter_camera_offsets_px": info.get("filter", {}).get("report", {})
            .get("camera_offsets_px"),
            "association": info.get("detector", {}).get("association"),
            "detector": {k: v for k, v in info.get("detector", {}).items()
                         if k != "association"}}


def _frames(k: dict, rows: np.ndarray) -> dict:
    return {**k, **{key: k[key][rows] for key in ("frames", "uv", "confidence", "source")}}


#: the refined row: the user path of docs/calibration.md section 8
REFINED_LABEL = ("MediaPipe, `--people 3`, the calibration refined from the subject "
                 "(`studio calibrate refine`)")


#: the same, the calibration refined from the committed keypoints of the clip (made before
#: the temporal swap test and the consensus check; docs/calibration.md section 8's refinement)
REFINED_COMMITTED_LABEL = ("MediaPipe, `--people 3`, the calibration refined from the committed "
                           "keypoints (`tests/data/.../people3.npz`)")


REFINED2_LABEL = ("MediaPipe, `--people 3`, the calibration refined twice (the refined one "
                  "refined again from the keypoints made with it)")


def refined_row(root: Path, work: Path, lab: dict, workers: int = 1,
                refine_from: Path | None = None, name: str = "people3_refined",
                calibration_in: Path | None = None) -> dict:
    """``studio keypoints`` (the ``people3`` row, ``lab``) -> ``studio calibrate refine`` ->
    ``studio keypoints`` again with the refined calibration (MediaPipe's people re-used from
    the first run's ``--candidates``), scored through the refined calibration (written as a
    Qualisys file, read by ``bench/real_keypoints.py``'s own reader): on all frames and on the
    frames the refinement did not fit (its held-out blocks)."""
    from calibrate.subject_refine import split_frames
    from rig.formats.registry import write_rig
    from rig.formats.studio import read_calibration

    refined = work / f"{name}_calibration.yaml"
    cmd_refine, wall_refine, log = _studio(["calibrate", "refine",
                                            str(calibration_in or root / "Calib.qca.txt"),
                                            "--keypoints", str(refine_from or lab["kp"]), "-o",
                                            str(refined), "--force"])
    qca = work / f"{name}_calibration.qca.txt"
    rig = read_calibration(refined)
    write_rig(rig, qca, "qualisys")
    run = run_keypoints(root, work, "people3", workers, calibration=refined, out_name=name)
    n = len(rk.load_keypoints(run["kp"])["frames"])
    held = split_frames(n, 10, 2)  # studio calibrate refine's defaults
    row = {"label": REFINED_LABEL, **score_run(root, run, qca),
           "held_out_frames": score_run(root, run, qca, held),
           "refine_command": cmd_refine, "refine_wall_s": wall_refine, "refine_log": log,
           "refine_accepted": {c.name: bool(c.extra["refined_from_subject"]["accepted"])
                               for c in rig.cameras},
           "candidates_reused": _info(run["kp"]).get("detector", {}).get("candidates_reused")}
    row["command"] = f"{cmd_refine}; {run['command']}"
    return row


def real_rows(out_dir: Path, quick: bool, workers: int = 1) -> dict:
    """Every row on the real clip; a dict with ``skipped`` where the clip, PyAV or MediaPipe is
    missing."""
    root = rk.find_data()
    if root is None:
        return {"skipped": f"{rk.SET} not found in {', '.join(map(str, rk.ROOTS))}"}
    try:
        import av  # noqa: F401 - the videos are read with PyAV
    except ImportError:
        return {"skipped": "reading the videos needs PyAV (pip install av)"}
    from capture.keypoints.mediapipe_detector import mediapipe_available

    if not mediapipe_available():
        return {"skipped": "mediapipe is not installed (scripts/install_python_deps.sh)"}
    rows = {}
    work = out_dir / "keypoints_real"
    for name in RUNS:
        if quick and name != "people3":
            continue
        run = run_keypoints(root, work, name, workers)
        rows[name] = {"label": RUNS[name][0], **score_run(root, run)}
        print_row(rows[name])
        if name == "people3":
            rows["people3_refined"] = refined_row(root, work, run, workers)
            print_row(rows["people3_refined"])
            # a second round: the refined calibration refined again from the keypoints made
            # with it (the first round keeps cameras whose change falls below significance)
            again = rows["people3_refined"]
            rows["people3_refined2"] = refined_row(
                root, work, run, workers, work / "people3_refined.npz", "people3_refined2",
                work / "people3_refined_calibration.yaml")
            rows["people3_refined2"]["label"] = REFINED2_LABEL
            rows["people3_refined2"]["command"] = (f"{again['command']}; "
                                                   f"{rows['people3_refined2']['command']}")
            print_row(rows["people3_refined2"])
            committed = REFINE_KEYPOINTS / "people3.npz"
            if committed.is_file():  # the refinement of docs/calibration.md section 8
                rows["people3_refined_committed"] = refined_row(
                    root, work, run, workers, committed, "people3_refined_committed")
                rows["people3_refined_committed"]["label"] = REFINED_COMMITTED_LABEL
                print_row(rows["people3_refined_committed"])
    return {"data": str(root), "rows": rows}


def _fmt(s: dict) -> str:
    h = s["held_out"]
    own = s.get("held_out_own")
    return (f"held-out {h['median_px']:5.1f} / {h['p90_px']:5.1f} px "
            f"(offsets out: {h['median_without_offsets_px']:4.1f} / "
            f"{h['p90_without_offsets_px']:4.1f}"
            + (f"; own views {own['median_px']:4.1f} / {own['p90_px']:5.1f}" if own else "")
            + f"), bones {s['bone_std_mm']:5.1f} mm, coverage {s['coverage']:.3f}")


def print_row(row: dict) -> None:
    print(f"{row['label']}: {row['command']} ({row['wall_s']:.0f} s)")
    print(f"  raw       {_fmt(row['raw'])}")
    print(f"  filtered  {_fmt(row['filtered'])}")
    t = row["targets"]
    print(f"  targets: held-out ratio {t['held_out_median_ratio']:.2f} (<= "
          f"{rk.TARGET_HELD_OUT_RATIO}: {t['held_out_median_ratio_met']}; against its own "
          f"views {t.get('held_out_own_median_ratio', float('nan')):.2f}: "
          f"{t.get('held_out_own_median_ratio_met')}), bones "
          f"{t['bone_std_mm']:.1f} mm (<= {rk.TARGET_BONE_STD_MM}: {t['bone_std_met']}), "
          f"coverage {t['coverage']:.3f} (>= {rk.TARGET_COVERAGE}: {t['coverage_met']})")
    if row.get("held_out_floor"):
        f = row["held_out_floor"]
        print(f"  the check's floor: an output without error scores {f['ratio']:.2f} x detections "
              f"with independent noise ({f['points']} landmarks of this output)")
    if row.get("held_out_frames"):
        h = row["held_out_frames"]
        print(f"  frames the refinement did not fit: raw {_fmt(h['raw'])}")
        print(f"                                     filtered {_fmt(h['filtered'])}")
    offs = row["raw"]["held_out"]["per_camera"]
    print("  held-out offsets (raw): " + ", ".join(
        f"{n} ({o['offset_px'][0]:+.1f}, {o['offset_px'][1]:+.1f}) px" for n, o in offs.items()))


def markdown(res: dict) -> str:
    """The real-data table of docs/keypoints.md from a result."""
    r = res["real_data"]
    if "skipped" in r:
        return f"Real data: skipped ({r['skipped']}).\n"
    lines = ["| input | held-out median / p90 px | same, each camera's offset taken out | "
             "against its own views | bone-length std mm | coverage (own detections) |",
             "|---|---|---|---|---|---|"]
    for row in r["rows"].values():
        for key, what in (("raw", "raw detections (`--raw`)"), ("filtered", "filtered output")):
            s, h = row[key], row[key]["held_out"]
            own = s.get("held_out_own")
            lines.append(f"| {row['label']}: {what} | {h['median_px']:.1f} / {h['p90_px']:.1f} | "
                         f"{h['median_without_offsets_px']:.1f} / "
                         f"{h['p90_without_offsets_px']:.1f} | "
                         + (f"{own['median_px']:.1f} / {own['p90_px']:.1f}" if own else "-")
                         + f" | {s['bone_std_mm']:.1f} | "
                         f"{s['coverage']:.3f} ({s['coverage_detected']:.3f}) |")
    for key, row in r["rows"].items():
        ref = row.get("held_out_frames")
        if ref:
            acc = ", ".join(f"{n} {'accepted' if a else 'kept'}"
                            for n, a in row.get("refine_accepted", {}).items())
            lines += ["", f"`{key}` ({acc}) on the 50 frames the refinement did not fit (its "
                      "held-out blocks): raw " + _fmt(ref["raw"]) + "; filtered "
                      + _fmt(ref["filtered"]) + "."]
    lines += ["", "| row | camera | held-out offset px (raw) | held-out median px raw / filtered "
              "| offset the filter found px |", "|---|---|---|---|---|"]
    for key, row in r["rows"].items():
        if not key.startswith("people3"):  # people1's views hold two people: no offsets
            continue
        found = row.get("filter_camera_offsets_px") or {}
        for name, o in row["raw"]["held_out"]["per_camera"].items():
            f = row["filtered"]["held_out"]["per_camera"][name]
            fo = found.get(name)
            lines.append(f"| `{key}` | {name} | ({o['offset_px'][0]:+.1f}, "
                         f"{o['offset_px'][1]:+.1f}) | {o['median_px']:.1f} / "
                         f"{f['median_px']:.1f} | "
                         + (f"({fo[0]:+.1f}, {fo[1]:+.1f})" if fo else "-") + " |")
    return "\n".join(lines) + "\n"


#: the refinement rows: name -> (label, extra arguments of studio calibrate refine)
REFINE_RUNS = {
    "default": ("defaults (prior 1 deg / 50 mm, alternate 10-frame blocks held out)", []),
    "no_prior": ("no prior", ["--prior-deg", "0", "--prior-mm", "0"]),
    "tight_prior": ("prior 0.5 deg / 20 mm", ["--prior-deg", "0.5", "--prior-mm", "20"]),
    "blocks20": ("alternate 20-frame blocks held out", ["--block-frames", "20"]),
    "blocks10_every5": ("every 5th 10-frame block held out (frames 40-49, 90-99)",
                        ["--held-out-every", "5"]),
}
#: the committed keypoints of the --people 3 row (tests/data/.../keypoints/README.md)
REFINE_KEYPOINTS = REPO / "tests" / "data" / rk.SET / "keypoints"


def _args(extra: list[str], name: str, default: int) -> int:
    return int(extra[extra.index(name) + 1]) if name in extra else default


def refine_row(calibration: Path, kp_path: Path, raw_path: Path, work: Path, name: str) -> dict:
    """One refinement row: ``studio calibrate refine`` and the independent held-out check before
    and after on the frames its fit did not use."""
    from calibrate.subject_refine import split_frames
    from rig.formats.registry import write_rig
    from rig.formats.studio import read_calibration

    work.mkdir(parents=True, exist_ok=True)
    out = work / f"refined_{name}.yaml"
    extra = REFINE_RUNS[name][1]
    cmd = [sys.executable, "-m", "rig.cli.main", "calibrate", "refine", str(calibration),
           "--keypoints", str(kp_path), "-o", str(out), "--force", *extra]
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - t0
    if proc.returncode != 0:
        raise RuntimeError(f"studio calibrate refine failed (rc {proc.returncode}):\n"
                           f"{proc.stderr[-3000:]}")
    rig = read_calibration(out)
    qca = work / f"refined_{name}.qca.txt"
    write_rig(rig, qca, "qualisys")
    before, after = rk.read_qca(calibration), rk.read_qca(qca)
    kp, raw = rk.load_keypoints(kp_path), rk.load_keypoints(raw_path)
    rows = split_frames(len(kp["frames"]), _args(extra, "--block-frames", 10),
                        _args(extra, "--held-out-every", 2))

    def frames(k: dict) -> dict:
        return {**k, **{key: k[key][rows] for key in ("frames", "uv", "confidence", "source")}}

    kp_h, raw_h = frames(kp), frames(raw)
    score = {label: {"filtered": rk.held_out(kp_h, raw_h, cal), "raw": rk.held_out(raw_h, raw_h,
                                                                                     cal)}
             for label, cal in (("before", before), ("after", after))}
    cams = {c.name: c.extra["refined_from_subject"] for c in rig.cameras}
    shown = ["studio", *cmd[3:]]
    return {"label": REFINE_RUNS[name][0], "command": shlex.join(shown), "wall_s": wall,
            "held_out_frames": int(rows.sum()), "score": score, "cameras": cams,
            "summary": rig.extra["subject_refinement"], "log": proc.stdout}


def refine_rows(calibration: Path, kp_path: Path, raw_path: Path, out_dir: Path) -> dict:
    rows = {}
    for name in REFINE_RUNS:
        rows[name] = refine_row(calibration, kp_path, raw_path, out_dir / "refine_real", name)
        s = rows[name]["score"]
        print(f"refine, {rows[name]['label']}: held-out median filtered "
              f"{s['before']['filtered']['median_px']:.1f} -> "
              f"{s['after']['filtered']['median_px']:.1f} px, raw "
              f"{s['before']['raw']['median_px']:.1f} -> {s['after']['raw']['median_px']:.1f} px")
    return {"calibration": str(calibration), "keypoints": str(kp_path), "raw": str(raw_path),
            "rows": rows}


def markdown_refine_sim(sim: dict) -> str:
    lines = ["| camera | moved | rotation error deg before -> after | centre error mm before -> "
             "after | change found deg / mm | sigmas | verdict |", "|---|---|---|---|---|---|---|"]
    for name, c in sim["cameras"].items():
        lines.append(
            f"| {name} | {'yes' if c['moved'] else 'no'} | {c['rotation_error_before_deg']:.3f} "
            f"-> {c['rotation_error_after_deg']:.3f} | {c['centre_error_before_mm']:.1f} -> "
            f"{c['centre_error_after_mm']:.1f} | {c['rotation_deg']:.3f} +- "
            f"{c['rotation_sigma_deg']:.3f} / {c['centre_mm']:.1f} +- {c['centre_sigma_mm']:.1f} "
            f"| {c['sigmas']:.1f} | {'accepted' if c['accepted'] else 'refused'} |")
    t = sim["triangulation_rms_mm"]
    lines += ["", f"Volume triangulated through the rig against the truth (gauge-free, "
              f"`calibrate.evaluate.compare_to_truth`): {t['before']:.2f} -> {t['after']:.2f} mm "
              f"RMS; held-out leave-one-camera-out median "
              f"{sim['summary']['held_out_loo_median_px']['before']:.2f} -> "
              f"{sim['summary']['held_out_loo_median_px']['after']:.2f} px."]
    return "\n".join(lines) + "\n"


def markdown_refine(res: dict) -> str:
    """The tables of docs/calibration.md (refinement from the subject) from a result."""
    out = markdown_refine_sim(res["refine_sim"]) + "\n" if "refine_sim" in res else ""
    return out + _markdown_refine_real(res)


def _markdown_refine_real(res: dict) -> str:
    r = res["refine"]
    if "skipped" in r:
        return f"Refinement: skipped ({r['skipped']}).\n"
    lines = ["| settings | held-out frames | filtered keypoints: held-out median / p90 px, lab "
             "-> refined | raw detections: median px, lab -> refined | cameras accepted | "
             "rotation change deg | centre change mm |", "|---|---|---|---|---|---|---|"]
    for row in r["rows"].values():
        b, a = row["score"]["before"], row["score"]["after"]
        cams = row["cameras"].values()
        rot = [c["rotation_deg"] for c in cams if c["accepted"]]
        cen = [c["centre_mm"] for c in cams if c["accepted"]]
        lines.append(
            f"| {row['label']} | {row['held_out_frames']} | {b['filtered']['median_px']:.1f} / "
            f"{b['filtered']['p90_px']:.1f} -> {a['filtered']['median_px']:.1f} / "
            f"{a['filtered']['p90_px']:.1f} | {b['raw']['median_px']:.1f} -> "
            f"{a['raw']['median_px']:.1f} | {len(rot)} of {len(row['cameras'])} | "
            + (f"{min(rot):.2f}-{max(rot):.2f} | {min(cen):.0f}-{max(cen):.0f} |" if rot
               else "- | - |"))
    d = r["rows"]["default"]
    lines += ["", "Defaults, per camera (`" + d["command"] + "`):", "",
              "| camera | rotation deg | centre mm | sigmas | keypoints | verdict | held-out "
              "median px lab -> refined | held-out offset px lab -> refined |",
              "|---|---|---|---|---|---|---|---|"]
    for name, c in d["cameras"].items():
        b = d["score"]["before"]["filtered"]["per_camera"][name]
        a = d["score"]["after"]["filtered"]["per_camera"][name]
        lines.append(
            f"| {name} | {c['rotation_deg']:.3f} +- {c['rotation_sigma_deg']:.3f} | "
            f"{c['centre_mm']:.1f} +- {c['centre_sigma_mm']:.1f} | {c['sigmas']:.1f} | "
            f"{c['keypoints']} | {'accepted' if c['accepted'] else 'refused'} | "
            f"{b['median_px']:.1f} -> {a['median_px']:.1f} | ({b['offset_px'][0]:+.1f}, "
            f"{b['offset_px'][1]:+.1f}) -> ({a['offset_px'][0]:+.1f}, {a['offset_px'][1]:+.1f}) |")
    return "\n".join(lines) + "\n"


#: the simulated row: a take of the simulated ring, two of its cameras moved since the "board
#: session" (the board calibration is the truth with them moved back)
SIM_TAKE = ["--cameras", "8", "--frames", "60", "--size", "512", "--motion", "dance", "--seed",
            "3", "--format", "images"]
SIM_KEYPOINTS = ["--detector", "truth", "--noise-px", "2", "--outlier-rate", "0.02", "--seed",
                 "1"]
SIM_MOVED, SIM_MOVE_DEG, SIM_MOVE_MM, SIM_SEED = (2, 5), 1.0, 50.0, 11


def _studio(args: list[str]) -> tuple[str, float, str]:
    """Run ``studio ARGS``; (the command as shown, wall s, stdout)."""
    t0 = time.perf_counter()
    proc = subprocess.run([sys.executable, "-m", "rig.cli.main", *args], cwd=REPO,
                          capture_output=True, text=True, check=False,
                          env={**os.environ, "COLUMNS": "160"})
    if proc.returncode != 0:
        raise RuntimeError(f"studio {args[0]} failed (rc {proc.returncode}):\n"
                           f"{proc.stderr[-3000:]}")
    return shlex.join(["studio", *args]), time.perf_counter() - t0, proc.stdout


def sim_refine_row(work: Path) -> dict:
    """The simulated row: render a take (once), move two cameras of its true calibration to
    make the stale "board calibration", make keypoints with ``studio keypoints --detector
    truth`` (filtered with the stale calibration, as a user's would be), refine, score against
    the truth (the take's ``ground_truth/calibration.yaml``: where the cameras are now)."""
    from calibrate.evaluate import compare_to_truth
    from calibrate.subject_report import pose_error
    from calibrate.subject_solver import changed_pose
    from rig.formats.studio import read_calibration, write_calibration

    work.mkdir(parents=True, exist_ok=True)
    take = work / "take"
    commands = []
    if not (take / "ground_truth" / "landmarks2d.npz").is_file():
        commands.append(_studio(["sim", "session", str(take), *SIM_TAKE, "--force"])[0])
    truth = read_calibration(take / "ground_truth" / "calibration.yaml")
    board = truth.copy()
    rng = np.random.default_rng(SIM_SEED)
    for c in SIM_MOVED:
        phi, d = rng.normal(size=3), rng.normal(size=3)
        phi *= np.radians(SIM_MOVE_DEG) / np.linalg.norm(phi)
        d *= SIM_MOVE_MM / 1000.0 / np.linalg.norm(d)
        cam = truth[c]
        board.cameras[c] = cam.with_pose(*changed_pose(cam.R_cam_world, cam.center_world, phi,
                                                       d))
    write_calibration(board, work / "board.yaml")
    kp = work / "kp.npz"
    commands.append(_studio(["keypoints", str(take), *SIM_KEYPOINTS, "--truth",
                             str(take / "ground_truth" / "landmarks2d.npz"), "--calibration",
                             str(work / "board.yaml"), "-o", str(kp), "--force"])[0])
    out = work / "refined.yaml"
    cmd, wall, log = _studio(["calibrate", "refine", str(work / "board.yaml"), "--keypoints",
                              str(kp), "-o", str(out), "--truth",
                              str(take / "ground_truth" / "calibration.yaml"), "--force"])
    commands.append(cmd)
    refined = read_calibration(out)
    before, after = pose_error(board, truth), pose_error(refined, truth)
    cams = {}
    for (name, rb, cb), (_, ra, ca) in zip(before, after):
        cams[name] = {"moved": truth.index(name) in SIM_MOVED, "rotation_error_before_deg": rb,
                      "rotation_error_after_deg": ra, "centre_error_before_mm": cb,
                      "centre_error_after_mm": ca, **refined[name].extra["refined_from_subject"]}
    return {"commands": commands, "wall_s": wall, "log": log, "cameras": cams,
            "triangulation_rms_mm": {"before": compare_to_truth(board, truth).triangulation_rms_mm,
                                     "after": compare_to_truth(refined, truth).triangulation_rms_mm},
            "summary": refined.extra["subject_refinement"]}


def main_refine(out_dir: Path | str = Path("bench/results"), kp_dir: Path = REFINE_KEYPOINTS,
                name: str = "people3") -> dict:
    """The refinement rows alone (the real ones from keypoints already made, and the simulated
    one); ``OUT/keypoints_refine.json``."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    root = rk.find_data()
    calibration = (root / "Calib.qca.txt") if root is not None else (
        REPO / "tests" / "data" / rk.SET / "Calib.qca.txt")
    kp, raw = kp_dir / f"{name}.npz", kp_dir / f"{name}_raw.npz"
    load0 = list(os.getloadavg())
    if kp.is_file() and raw.is_file() and calibration.is_file():
        ref = refine_rows(calibration, kp, raw, out_dir)
    else:
        ref = {"skipped": f"{kp} or {raw} or {calibration} not found"}
    sim = sim_refine_row(out_dir / "refine_sim")
    res = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                       "load_average_start": load0, "load_average_end": list(os.getloadavg())},
           "refine": ref, "refine_sim": sim}
    atomic_write_text(out_dir / "keypoints_refine.json", json.dumps(res, indent=2) + "\n")
    print(markdown_refine(res), end="")
    return res


def main(out_dir: Path | str = Path("bench/results"), quick: bool = False) -> dict:
    """Run the benchmark; writes ``out_dir/keypoints.json`` and prints the table."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    load0 = list(os.getloadavg())
    res = {"machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                       "load_average_start": load0},
           "real_data": real_rows(out_dir, quick, workers=min(4, os.cpu_count() or 1))}
    res["machine"]["load_average_end"] = list(os.getloadavg())
    rows = res["real_data"].get("rows", {})
    if "people3" in rows:
        row = rows["people3"]
        res["summary"] = {"real_held_out_median_px": row["filtered"]["held_out"]["median_px"],
                          "real_held_out_median_raw_px": row["raw"]["held_out"]["median_px"],
                          "real_bone_std_mm": row["filtered"]["bone_std_mm"],
                          "real_coverage": row["filtered"]["coverage"],
                          **{k: v for k, v in row["targets"].items() if k.endswith("met")}}
    if "people3_refined" in rows:
        row = rows["people3_refined"]
        res["summary_refined"] = {
            "real_held_out_median_px": row["filtered"]["held_out"]["median_px"],
            "real_held_out_median_raw_px": row["raw"]["held_out"]["median_px"],
            "real_bone_std_mm": row["filtered"]["bone_std_mm"],
            "real_coverage": row["filtered"]["coverage"],
            **{k: v for k, v in row["targets"].items() if k.endswith("met")}}
    atomic_write_text(out_dir / "keypoints.json", json.dumps(res, indent=2) + "\n")
    print(markdown(res), end="")
    # the refinement from the subject: from this run's own keypoints, else the committed copy
    main_refine(out_dir, out_dir / "keypoints_real" if "people3" in rows else REFINE_KEYPOINTS)
    return res


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("bench/results"), help="output folder")
    ap.add_argument("--quick", action="store_true", help="the --people 3 row only")
    ap.add_argument("--markdown", type=Path, default=None, metavar="RESULT_JSON",
                    help="print the docs table of a result file and exit")
    ap.add_argument("--refine-only", action="store_true",
                    help="only the calibration refined from the committed keypoints")
    ap.add_argument("--markdown-refine", type=Path, default=None, metavar="RESULT_JSON",
                    help="print the refinement tables of a keypoints_refine.json and exit")
    args = ap.parse_args()
    if args.markdown is not None:
        print(markdown(json.loads(args.markdown.read_text())), end="")
    elif args.markdown_refine is not None:
        print(markdown_refine(json.loads(args.markdown_refine.read_text())), end="")
    elif args.refine_only:
        main_refine(args.out)
    else:
        main(args.out, args.quick)
