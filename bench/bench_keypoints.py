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
  filtered (not in ``--quick``).

Writes ``OUT/keypoints.json`` (figures, per-camera offsets, the filter's and the association's
reports, the commands), prints a table; ``--markdown`` renders the table of docs/keypoints.md
from a result file. Asserts nothing about time.

    .venv/bin/python -m bench.bench_keypoints [--out bench/results] [--quick]
    .venv/bin/python -m bench.bench_keypoints --markdown bench/results/keypoints.json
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


def command(root: Path, out: Path, raw: Path, extra: list[str], workers: int) -> list[str]:
    """The ``studio keypoints`` command line of a row (``python -m rig.cli.main`` = ``studio``)."""
    return [sys.executable, "-m", "rig.cli.main", "keypoints", str(root), "--calibration",
            str(root / "Calib.qca.txt"), *extra, "--workers", str(workers), "--raw", str(raw),
            "-o", str(out), "--force"]


def run_keypoints(root: Path, work: Path, name: str, workers: int = 1) -> dict:
    """Run one row's ``studio keypoints``; ``{"kp", "raw", "command", "wall_s", "log"}``."""
    work.mkdir(parents=True, exist_ok=True)
    out, raw = work / f"{name}.npz", work / f"{name}_raw.npz"
    cmd = command(root, out, raw, RUNS[name][1], workers)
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


def score_run(root: Path, run: dict) -> dict:
    """The figures of one row: raw detections and filtered output."""
    cal = rk.read_qca(root / "Calib.qca.txt")
    raw, kp = rk.load_keypoints(run["raw"]), rk.load_keypoints(run["kp"])
    s_raw, s_kp = rk.score(raw, raw, cal), rk.score(kp, raw, cal)
    info = _info(run["kp"])
    return {"command": run["command"], "wall_s": run["wall_s"], "raw": s_raw, "filtered": s_kp,
            "targets": rk.targets(s_raw, s_kp),
            "filter_camera_offsets_px": info.get("filter", {}).get("report", {})
            .get("camera_offsets_px"),
            "association": info.get("detector", {}).get("association"),
            "detector": {k: v for k, v in info.get("detector", {}).items()
                         if k != "association"}}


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
    for name in RUNS:
        if quick and name != "people3":
            continue
        run = run_keypoints(root, out_dir / "keypoints_real", name, workers)
        rows[name] = {"label": RUNS[name][0], **score_run(root, run)}
        print_row(rows[name])
    return {"data": str(root), "rows": rows}


def _fmt(s: dict) -> str:
    h = s["held_out"]
    return (f"held-out {h['median_px']:5.1f} / {h['p90_px']:5.1f} px "
            f"(offsets out: {h['median_without_offsets_px']:4.1f} / "
            f"{h['p90_without_offsets_px']:4.1f}), bones {s['bone_std_mm']:5.1f} mm, coverage "
            f"{s['coverage']:.3f}")


def print_row(row: dict) -> None:
    print(f"{row['label']}: {row['command']} ({row['wall_s']:.0f} s)")
    print(f"  raw       {_fmt(row['raw'])}")
    print(f"  filtered  {_fmt(row['filtered'])}")
    t = row["targets"]
    print(f"  targets: held-out ratio {t['held_out_median_ratio']:.2f} (<= "
          f"{rk.TARGET_HELD_OUT_RATIO}: {t['held_out_median_ratio_met']}), bones "
          f"{t['bone_std_mm']:.1f} mm (<= {rk.TARGET_BONE_STD_MM}: {t['bone_std_met']}), "
          f"coverage {t['coverage']:.3f} (>= {rk.TARGET_COVERAGE}: {t['coverage_met']})")
    offs = row["raw"]["held_out"]["per_camera"]
    print("  held-out offsets (raw): " + ", ".join(
        f"{n} ({o['offset_px'][0]:+.1f}, {o['offset_px'][1]:+.1f}) px" for n, o in offs.items()))


def markdown(res: dict) -> str:
    """The real-data table of docs/keypoints.md from a result."""
    r = res["real_data"]
    if "skipped" in r:
        return f"Real data: skipped ({r['skipped']}).\n"
    lines = ["| input | held-out median / p90 px | same, each camera's offset taken out | "
             "bone-length std mm | coverage (own detections) |", "|---|---|---|---|---|"]
    for row in r["rows"].values():
        for key, what in (("raw", "raw detections (`--raw`)"), ("filtered", "filtered output")):
            s, h = row[key], row[key]["held_out"]
            lines.append(f"| {row['label']}: {what} | {h['median_px']:.1f} / {h['p90_px']:.1f} | "
                         f"{h['median_without_offsets_px']:.1f} / "
                         f"{h['p90_without_offsets_px']:.1f} | {s['bone_std_mm']:.1f} | "
                         f"{s['coverage']:.3f} ({s['coverage_detected']:.3f}) |")
    lines += ["", "| row | camera | held-out offset px (raw) | held-out median px raw / filtered "
              "| offset the filter found px |", "|---|---|---|---|---|"]
    for key, row in r["rows"].items():
        if key != "people3":  # the other row's views hold two people: no offsets to speak of
            continue
        found = row.get("filter_camera_offsets_px") or {}
        for name, o in row["raw"]["held_out"]["per_camera"].items():
            f = row["filtered"]["held_out"]["per_camera"][name]
            fo = found.get(name)
            lines.append(f"| `{' '.join(RUNS[key][1])}` | {name} | ({o['offset_px'][0]:+.1f}, "
                         f"{o['offset_px'][1]:+.1f}) | {o['median_px']:.1f} / "
                         f"{f['median_px']:.1f} | "
                         + (f"({fo[0]:+.1f}, {fo[1]:+.1f})" if fo else "-") + " |")
    return "\n".join(lines) + "\n"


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
    atomic_write_text(out_dir / "keypoints.json", json.dumps(res, indent=2) + "\n")
    print(markdown(res), end="")
    return res


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("bench/results"), help="output folder")
    ap.add_argument("--quick", action="store_true", help="the --people 3 row only")
    ap.add_argument("--markdown", type=Path, default=None, metavar="RESULT_JSON",
                    help="print the docs table of a result file and exit")
    args = ap.parse_args()
    if args.markdown is not None:
        print(markdown(json.loads(args.markdown.read_text())), end="")
    else:
        main(args.out, args.quick)
