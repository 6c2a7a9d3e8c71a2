"""Calibration at scale, measured: 14 webcams x 2,000 frames of a hand-held board, from videos,
with ``studio calibrate`` timed end to end and OpenCV's ChArUco detector timed on the same
decoded frames.

The capture (``bench/scale_capture.py``: a simulated 14-camera ring at 1280 x 720, 30 fps, a
ChArUco 9x7 board carried around it, one MPEG-4 video per camera) is rendered once into
``OUT/cache`` and reused. Then

- **ours**: ``studio calibrate CAPTURE --board CAPTURE/board.yaml -o ...`` as a subprocess,
  exactly as a user runs it (all cores, the default options: every frame decoded once in
  the main process, frame sets where nothing moved skipped, the quick no-board test, the
  detection processes, the solve, the quality checks), timed in wall and CPU seconds (its
  worker processes included). What its input stage did is read from its output (frames
  decoded, searched, ended by the quick no-board test, views with the board), and the
  calibration it wrote is scored against the truth (``calibrate.evaluate.compare_to_truth``).
- **OpenCV**: every frame of every video decoded again with the same reader
  (``rig.formats.frames.VideoSource.read_gray``) and searched by ``cv2.aruco.CharucoDetector``
  with its default parameters, in as many processes as there are cores (OpenCV on one thread
  each); decoding and detection timed apart.

The load average is recorded with every timing: the machine may run other work, so CPU seconds
are the figures to compare, and wall seconds say what a user waited on this machine.

A second part, moved here from ``bench_calibration.py``, times the solvers (ours, mrcal,
cv2.calibrateMultiview) on 14 cameras x 2,000 board poses of detections synthesised from the
true corners with the corner noise ``bench_calibration`` measured (``OUT/calibration.json``;
skipped without it, or with ``--no-solvers``): the peers cannot read videos.

    .venv/bin/python -m bench.bench_calibration_scale [--quick] [--no-solvers] [--out bench/results]
    .venv/bin/python -m bench.bench_calibration_scale --markdown bench/results/calibration_scale.json

writes ``OUT/calibration_scale.json``, prints a table (the markdown one is docs/calibration.md
section 6's); asserts nothing about time. ``--quick``: 6 cameras x 300 frames.
"""

from __future__ import annotations

import argparse
import json
import os
import re
import resource
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from bench.scale_capture import ScaleCaptureSpec, render_scale_capture
from rig.fileio import atomic_write_text

FULL = ScaleCaptureSpec()
QUICK = ScaleCaptureSpec(n_cameras=6, n_frames=300)
#: the issue's target for 14 cameras x 2,000 frames on 2 cores, detection included
TARGET_WALL_S = 300.0
#: the views a calibration can use: at least this many corners (DetectionConfig.min_corners)
MIN_CORNERS = 6
SEED = 7


def _children_cpu_s() -> float:
    ch = resource.getrusage(resource.RUSAGE_CHILDREN)
    return ch.ru_utime + ch.ru_stime


def _studio() -> list[str]:
    exe = Path(sys.executable).with_name("studio")
    return [str(exe)] if exe.is_file() else [sys.executable, "-m", "rig.cli.main"]


#: what ``studio calibrate`` prints about its video input (calibrate.pipeline's notes)
_SETS = re.compile(r"board searched in (\d+) of (\d+) frame sets")
_FRAMES = re.compile(r"video frames: (\d+) decoded, (\d+) searched, (\d+) of them ended by the "
                     r"quick no-board test, (\d+) with the board")


def parse_input_notes(stdout: str) -> dict:
    """The input-stage counts of ``studio calibrate``'s output on videos."""
    sets, frames = _SETS.search(stdout), _FRAMES.search(stdout)
    if sets is None or frames is None:
        return {}
    decoded, searched, quick, views = map(int, frames.groups())
    return {"frame_sets_searched": int(sets.group(1)), "frame_sets": int(sets.group(2)),
            "frames_decoded": decoded, "frames_searched": searched,
            "frames_skipped_by_subsampling": decoded - searched,
            "frames_ended_by_quick_test": quick, "views": views}


def run_ours(capture: Path, out_dir: Path, min_motion: float | None = None) -> dict:
    """``studio calibrate`` on the capture (with ``--min-motion`` if given), timed; its counts
    and its accuracy."""
    import shutil

    from calibrate.evaluate import compare_to_truth
    from calibrate.resume import state_folder
    from rig.formats.studio import read_calibration

    out = out_dir / "calibration_scale_run"
    out.mkdir(parents=True, exist_ok=True)
    # a cold run: no detections kept by an interrupted one
    shutil.rmtree(state_folder(out / "calibration.yaml"), ignore_errors=True)
    cmd = [*_studio(), "calibrate", str(capture), "--board", str(capture / "board.yaml"),
           "-o", str(out / "calibration.yaml"), "--force"]
    if min_motion is not None:
        cmd += ["--min-motion", f"{min_motion:g}"]
    load0 = list(os.getloadavg())
    c0, w0 = _children_cpu_s(), time.perf_counter()
    proc = subprocess.run(cmd, capture_output=True, text=True, check=False,
                          env={**os.environ, "OMP_NUM_THREADS": "1"})
    wall, cpu = time.perf_counter() - w0, _children_cpu_s() - c0
    row = {"command": " ".join(cmd[len(_studio()):]), "min_motion": min_motion, "wall_s": wall, "cpu_s": cpu, "load_start": load0,
           "load_end": list(os.getloadavg()), "returncode": proc.returncode}
    if proc.returncode != 0:
        row["error"] = (proc.stderr.strip().splitlines() or ["(no message)"])[-1]
        print(f"  studio calibrate FAILED: {row['error']}")
        return row
    row.update(parse_input_notes(proc.stdout))
    verdict = re.search(r"verdict (\w+)", proc.stdout)
    row["verdict"] = verdict.group(1) if verdict else None
    rig = read_calibration(out / "calibration.yaml")
    row.update(compare_to_truth(rig, read_calibration(
        capture / "ground_truth" / "calibration.yaml")).as_dict())
    return row


def _opencv_camera(args: tuple) -> dict:
    """Decode one camera's video and run OpenCV's default ChArUco detector on every frame."""
    import cv2

    from rig.boards import read_board
    from rig.formats.frames import VideoSource

    capture, camera = args
    cv2.setNumThreads(1)
    board = read_board(Path(capture) / "board.yaml")
    detector = cv2.aruco.CharucoDetector(board.cv2_board(0))
    src = VideoSource(capture, [camera])
    decode = detect = 0.0
    frames = views = corners = 0
    try:
        for f in src.frames().tolist():
            t = time.process_time()
            gray = src.read_gray(camera, f)
            t1 = time.process_time()
            uv, ids, _mc, _mi = detector.detectBoard(gray)
            detect += time.process_time() - t1
            decode += t1 - t
            frames += 1
            n = 0 if ids is None else len(ids)
            if n >= MIN_CORNERS:
                views += 1
                corners += n
    finally:
        src.close()
    return {"camera": camera, "frames": frames, "views": views, "corners": corners,
            "decode_cpu_s": decode, "detect_cpu_s": detect}


def run_opencv(capture: Path, cameras: list[str], workers: int) -> dict:
    """OpenCV's detector on every decoded frame, one camera per task, ``workers`` processes."""
    import multiprocessing

    from rig.workers import process_pool

    load0 = list(os.getloadavg())
    w0 = time.perf_counter()
    jobs = [(str(capture), c) for c in cameras]
    with process_pool(workers, multiprocessing.get_context("spawn")) as pool:
        per_camera = list(pool.map(_opencv_camera, jobs))
    wall = time.perf_counter() - w0
    decode = sum(r["decode_cpu_s"] for r in per_camera)
    detect = sum(r["detect_cpu_s"] for r in per_camera)
    frames = sum(r["frames"] for r in per_camera)
    return {"wall_s": wall, "cpu_s": decode + detect, "decode_cpu_s": decode,
            "detect_cpu_s": detect, "frames": frames,
            "views": sum(r["views"] for r in per_camera),
            "corners": sum(r["corners"] for r in per_camera),
            "decode_ms_per_frame": 1e3 * decode / max(frames, 1),
            "detect_ms_per_frame": 1e3 * detect / max(frames, 1),
            "workers": workers, "load_start": load0, "load_end": list(os.getloadavg())}


def detectable_views(capture: Path) -> dict:
    """Views the truth says a detector could use: at least MIN_CORNERS corners visible."""
    from rig.formats.arrays import read_npz

    z = read_npz(capture / "ground_truth" / "corners.npz", ("visible", "camera_names"))
    vis = z["visible"].sum(axis=-1) >= MIN_CORNERS  # (C, F)
    return {"views": int(vis.sum()), "camera_frames": int(vis.size),
            "fraction": float(vis.mean())}


def measured_run(out_dir: Path, spec: ScaleCaptureSpec, workers: int,
                 min_motion: tuple[float, ...] = ()) -> dict:
    """Ours with the default options, then once with each ``--min-motion`` of ``min_motion``
    (``ours_min_motion``), then OpenCV."""
    capture = out_dir / "cache" / spec.name
    render = render_scale_capture(capture, spec, workers=min(2, workers))
    from rig.formats.frames import VideoSource

    src = VideoSource(capture)
    cameras = list(src.cameras)
    src.close()
    res: dict = {"capture": str(capture), "render": render, "truth": detectable_views(capture)}
    print(f"timing studio calibrate on {capture} ...", flush=True)
    res["ours"] = run_ours(capture, out_dir)
    _print_ours(res["ours"])
    res["ours_min_motion"] = []
    for value in min_motion:
        print(f"timing studio calibrate --min-motion {value:g} ...", flush=True)
        res["ours_min_motion"].append(run_ours(capture, out_dir, value))
        _print_ours(res["ours_min_motion"][-1])
    print("timing OpenCV's CharucoDetector on the same decoded frames ...", flush=True)
    res["opencv"] = run_opencv(capture, cameras, workers)
    _print_opencv(res["opencv"])
    return res


def _print_ours(o: dict) -> None:
    if "error" in o:
        return
    print(f"  ours: {o['wall_s']:.0f} s wall, {o['cpu_s']:.0f} CPU s (load "
          f"{o['load_start'][0]:.1f} -> {o['load_end'][0]:.1f}); "
          f"{o.get('frames_decoded', '?')} frames decoded, "
          f"{o.get('frames_skipped_by_subsampling', '?')} skipped as still, "
          f"{o.get('frames_ended_by_quick_test', '?')} ended by the quick no-board test, "
          f"{o.get('views', '?')} views; triangulation {o['triangulation_rms_mm']:.4f} mm, "
          f"worst centre {o['center_error_max_mm']:.3f} mm, worst rotation "
          f"{o['rotation_error_max_deg']:.4f} deg, worst focal {o['focal_error_max_pct']:.3f} %")


def _print_opencv(c: dict) -> None:
    print(f"  OpenCV CharucoDetector: {c['wall_s']:.0f} s wall on {c['workers']} processes, "
          f"{c['cpu_s']:.0f} CPU s ({c['decode_ms_per_frame']:.1f} ms decode + "
          f"{c['detect_ms_per_frame']:.1f} ms detection a frame; load "
          f"{c['load_start'][0]:.1f} -> {c['load_end'][0]:.1f}); {c['views']} views of "
          f"{c['frames']} frames")


# ----------------------------------------------------------------------------------------------
# the solvers on synthesised detections (moved from bench_calibration.py)
def synthetic_detections(rig, board, poses: list, rng: np.random.Generator,
                         sigma_px: float, tail_fraction: float, tail_rms_px: float,
                         max_obliquity_deg: float = 70.0) -> tuple[list, int]:
    """Detections of board ``poses`` (``rig.sim.boards.BoardPose``) from the true corners:
    every visible corner of a view with at least 6 not all on one line, Gaussian noise
    ``sigma_px`` per axis, a ``tail_fraction`` of corners with an error of ``tail_rms_px``
    RMS instead (the measured tails). Returns the detections and the number of images
    (cameras x frames)."""
    from calibrate.detect import Detection
    from rig.sim.boards import corner_visibility

    dets = []
    for f, pose in enumerate(poses):
        for cam in rig:
            uv, vis = corner_visibility(cam, board, pose.R_world_board, pose.t_world_board,
                                        max_obliquity_deg=max_obliquity_deg)
            ids = np.flatnonzero(vis)
            if len(ids) < MIN_CORNERS or _collinear(board, ids):
                continue
            noise = rng.normal(0.0, sigma_px, (len(ids), 2))
            tail = rng.random(len(ids)) < tail_fraction
            noise[tail] = rng.normal(0.0, tail_rms_px / np.sqrt(2.0), (int(tail.sum()), 2))
            dets.append(Detection(cam.name, f"{f:06d}", ids, uv[ids] + noise,
                                  np.full(len(ids), sigma_px), cam.image_size))
    return dets, len(poses) * len(rig)


def _collinear(board, ids: np.ndarray) -> bool:
    """All corners on one line of the board (a single row or column at the image edge): such a
    view fixes no board pose; mrcal's seed rejects the whole problem over one."""
    P = board.corner_points()[ids]
    return bool(np.linalg.svd(P - P.mean(axis=0), compute_uv=False)[1] < 1e-6)


def solver_run(n_frames: int, corner_acc: dict, time_limit_s: float = 300.0) -> dict:
    """Ours, mrcal and cv2.calibrateMultiview on synthesised detections of 14 cameras x
    ``n_frames`` board poses (``corner_acc``: bench_calibration's measured corner noise)."""
    from bench.bench_calibration import METHODS
    from calibrate.evaluate import compare_to_truth
    from rig.drivers.simulated.studio_rig import StudioRigConfig, make_studio_rig
    from rig.sim.boards import board_pose_sequence
    from rig.sim.calibration_capture import default_calibration_board

    board = default_calibration_board()
    rig = make_studio_rig(StudioRigConfig(n_cameras=14), rng=np.random.default_rng(SEED))
    sizes = {c.name: c.image_size for c in rig}
    res: dict = {"cameras": len(rig), "frames": n_frames,
                 "note": "detections synthesised from the true corners with the measured "
                         "corner noise"}
    poses = board_pose_sequence(rig, board, n_frames, np.random.default_rng(SEED + 1),
                                floor_pose=True)
    synth = {}
    for corners in ("symmetry", "opencv"):
        a = corner_acc[corners]
        dets, n_images = synthetic_detections(rig, board, poses, np.random.default_rng(SEED + 2),
                                              a["robust_sigma_px"], a["tail_fraction"],
                                              a["tail_rms_px"])
        synth[corners] = dets
        res[f"{corners}_detection"] = {"images": n_images, "views": len(dets),
                                       "corners": int(sum(len(d.ids) for d in dets))}
    for key, label, corners, _solver in METHODS[:3]:
        out = _solve_in_child(key, synth[corners], board, rig.names, sizes, time_limit_s)
        if "error" in out:
            res[key] = {"label": label, "corners": corners, **out}
            print(f"  scale {label}: {out['error']}")
            continue
        acc = compare_to_truth(out["rig"], rig).as_dict()
        res[key] = {"label": label, "corners": corners, "solve_s": out["wall_s"],
                    "solve_cpu_s": out["cpu_s"], "outlier_fraction": out["outliers"], **acc}
        print(f"  scale {label}: solve {out['cpu_s']:.1f} CPU s, tri "
              f"{acc['triangulation_rms_mm']:.4f} mm")
    return res


def _child(key: str, dets, board, names, sizes, queue) -> None:
    from bench.bench_calibration import METHODS
    from rig.errors import StudioError

    solver = {k: fn for k, _label, _c, fn in METHODS}[key]
    t0, c0 = time.perf_counter(), time.process_time()
    try:
        est, outliers = solver(dets, board, names, sizes)
    except StudioError as err:
        queue.put({"error": str(err)})
        return
    queue.put({"rig": est, "outliers": outliers, "wall_s": time.perf_counter() - t0,
               "cpu_s": time.process_time() - c0})


def _solve_in_child(key: str, dets, board, names, sizes, time_limit_s: float) -> dict:
    """One scale solve in its own process, stopped after ``time_limit_s`` (a peer's solve can
    grow faster than linearly with the number of views)."""
    import multiprocessing
    import queue as queue_module

    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    proc = ctx.Process(target=_child, args=(key, dets, board, names, sizes, queue))
    proc.start()
    try:
        return queue.get(timeout=time_limit_s)
    except queue_module.Empty:
        return {"error": f"did not finish within {time_limit_s:.0f} s", "solve_s": time_limit_s,
                "timed_out": True}
    finally:
        if proc.is_alive():
            proc.terminate()
        proc.join()


# ----------------------------------------------------------------------------------------------
def summary(res: dict) -> dict:
    """The figures ``make bench`` tabulates: our wall and CPU time, whether the 5-minute target
    was met, and our accuracy on the measured run."""
    o = res["measured"]["ours"]
    if "error" in o:
        return {"scale_error": o["error"]}
    out = {"scale_wall_s": o["wall_s"], "scale_cpu_s": o["cpu_s"],
           "scale_target_met": bool(o["wall_s"] <= TARGET_WALL_S),
           "scale_triangulation_rms_mm": o["triangulation_rms_mm"]}
    cv = res["measured"].get("opencv")
    if cv:
        out["scale_opencv_detection_cpu_s"] = cv["cpu_s"]
    return out


def markdown_tables(res: dict) -> str:
    """The scale tables of docs/calibration.md section 6 from a result."""
    m = res["measured"]
    o, cv, r, t = m["ours"], m["opencv"], m["render"], m["truth"]
    n_cam, n_f = r["cameras"], r["frames"]
    lines = [f"Measured: {n_cam} cameras x {n_f} frames of {r['image_size'][0]}x"
             f"{r['image_size'][1]} MPEG-4 video at {r['fps']} fps ({n_cam * n_f:,} frames, "
             f"{t['views']:,} views with {MIN_CORNERS} or more corners visible), on "
             f"{res['machine']['cpus']} cores:", "",
             "| | wall s | CPU s | load average (start / end) | frames decoded | skipped as "
             "still | ended by the quick test | views found | triangulation RMS mm | worst "
             "centre mm |", "|---|---|---|---|---|---|---|---|---|---|"]
    for row in [o, *m.get("ours_min_motion", [])]:
        label = ("`studio calibrate`, end to end" if row.get("min_motion") is None else
                 f"`studio calibrate --min-motion {row['min_motion']:g}`")
        if "error" in row:
            lines.append(f"| {label} | failed: {row['error']} | | | | | | | | |")
            continue
        lines.append(
            f"| {label} | {row['wall_s']:.0f} | {row['cpu_s']:.0f} | "
            f"{row['load_start'][0]:.1f} / {row['load_end'][0]:.1f} | "
            f"{row['frames_decoded']:,} | {row['frames_skipped_by_subsampling']:,} | "
            f"{row['frames_ended_by_quick_test']:,} | {row['views']:,} | "
            f"{row['triangulation_rms_mm']:.4f} | {row['center_error_max_mm']:.3f} |")
    lines.append(
        f"| OpenCV `CharucoDetector` on the same decoded frames (decoding + detection only) | "
        f"{cv['wall_s']:.0f} | {cv['cpu_s']:.0f} ({cv['decode_cpu_s']:.0f} + "
        f"{cv['detect_cpu_s']:.0f}) | {cv['load_start'][0]:.1f} / {cv['load_end'][0]:.1f} | "
        f"{cv['frames']:,} | 0 | - | {cv['views']:,} | - | - |")
    if "error" not in o:
        lines += ["", f"Our calibration (default options) against the truth: worst rotation "
                  f"{o['rotation_error_max_deg']:.4f} deg, worst focal "
                  f"{o['focal_error_max_pct']:.3f} %, worst principal point "
                  f"{o['principal_point_error_max_px']:.2f} px; verdict `{o.get('verdict')}`."]
    sv = res.get("solvers", {})
    if "ours" in sv:
        lines += ["", f"Solvers on synthesised detections, {sv['cameras']} cameras x "
                  f"{sv['frames']} board poses (the measured corner noise):", "",
                  "| method | views | corners | solve CPU s | triangulation RMS mm | "
                  "worst centre mm |", "|---|---|---|---|---|---|"]
        for key in ("ours", "mrcal", "cv2_multiview"):
            row = sv.get(key, {})
            d = sv[f"{row.get('corners', 'opencv')}_detection"]
            if "error" in row or not row:
                lines.append(f"| {row.get('label', key)} | {d['views']} | {d['corners']} | "
                             f"{row.get('error', 'failed')} | - | - |")
                continue
            lines.append(f"| {row['label']} | {d['views']} | {d['corners']} | "
                         f"{row['solve_cpu_s']:.0f} | {row['triangulation_rms_mm']:.4f} | "
                         f"{row['center_error_max_mm']:.3f} |")
    elif "skipped" in sv:
        lines += ["", f"Solvers on synthesised detections: skipped ({sv['skipped']})."]
    return "\n".join(lines) + "\n"


def main(out_dir: Path | str = Path("bench/results"), quick: bool = False,
         solvers: bool = True, min_motion: tuple[float, ...] = ()) -> dict:
    """Render (once) and time the scale capture; writes ``out_dir/calibration_scale.json``."""
    out_dir = Path(out_dir)
    spec = QUICK if quick else FULL
    workers = os.cpu_count() or 1
    res: dict = {"machine": {"cpus": os.cpu_count(), "load_average_start": list(os.getloadavg())},
                 "target_wall_s": TARGET_WALL_S}
    res["measured"] = measured_run(out_dir, spec, workers, tuple(min_motion))
    if not solvers:
        res["solvers"] = {"skipped": "--no-solvers"}
    else:
        try:
            corner_acc = json.loads((out_dir / "calibration.json").read_text())["corners"]
        except (OSError, KeyError, json.JSONDecodeError):
            res["solvers"] = {"skipped": f"no corner noise measured: run bench.bench_calibration "
                                         f"first ({out_dir / 'calibration.json'})"}
        else:
            res["solvers"] = solver_run(200 if quick else 2000, corner_acc)
    res["machine"]["load_average_end"] = list(os.getloadavg())
    res["summary"] = summary(res)
    atomic_write_text(out_dir / "calibration_scale.json", json.dumps(res, indent=2) + "\n")
    print()
    print(markdown_tables(res), end="")
    return res


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("bench/results"), help="output folder")
    ap.add_argument("--quick", action="store_true", help="6 cameras x 300 frames")
    ap.add_argument("--no-solvers", action="store_true",
                    help="skip the solvers on synthesised detections")
    ap.add_argument("--min-motion", type=float, nargs="*", default=[], metavar="GREY",
                    help="also time studio calibrate with each of these --min-motion values")
    ap.add_argument("--markdown", type=Path, default=None, metavar="RESULT_JSON",
                    help="print the docs tables of a result file and exit")
    args = ap.parse_args()
    if args.markdown is not None:
        print(markdown_tables(json.loads(args.markdown.read_text())), end="")
    else:
        main(args.out, args.quick, not args.no_solvers, tuple(args.min_motion))
