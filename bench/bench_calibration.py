"""Calibration benchmark: our calibrator against mrcal and cv2.calibrateMultiview on the same
images of a simulated 12-camera ring, with ablations that say where the gain comes from.

One capture (12 cameras at 1024 x 1024, 40 board poses of a ChArUco 9x7 board of 0.11 m
squares, ``rig.sim.calibration_capture``, seed 7 or ``--seed``; rendered once into ``OUT/cache``) is
detected with our point-symmetry corners and with OpenCV's ChArUco corners (OpenCV's default
marker search; once more with our two-pass marker search, for a like-for-like time). Then

- ours: symmetry corners, their weights, our bundle adjustment (``calibrate_detections``);
- mrcal on OpenCV's corners, staged as mrcal-calibrate-cameras does (``calibrate.peers``);
- cv2.calibrateMultiview on OpenCV's full-board detections;
- ablations: ours on OpenCV's corners, mrcal on our corners, ours with uniform weights, ours
  without the k3 prior.

Each is scored against the truth with ``calibrate.evaluate.compare_to_truth`` (gauge-free
triangulation RMS of volume points, worst camera centre and rotation after rigid alignment,
focal %, principal point), with its outlier fraction and its detection + solve time (same
machine, same run: the ratios are what to read). The corners of each detector are compared
with the true corners. Times are CPU seconds (detection worker processes included), the
measure a shared machine does not distort much; wall times are recorded beside them. The
capture is also written once as a Bayer session (``OUT/cache/..._session``) and detected from
there, to time and score that path. The scale run (14 cameras x 2,000 frames, measured from
videos, and the solvers on 2,000 synthesised board poses) is ``bench/bench_calibration_scale.py``;
it reads the corner noise measured here from ``OUT/calibration.json``.

    .venv/bin/python -m bench.bench_calibration --markdown bench/results/calibration.json

prints the tables of docs/calibration.md (sections 5 and 6) from a result file.

Real data: caliscope's 4-webcam recording (``/work/shared/data/real/caliscope_charuco_4cam``)
calibrated from its videos and scored, with the peer's published calibration, by the
independent board-geometry check of ``bench/real_caliscope.py`` (shared with
``tests/calibrate/test_real_caliscope.py``); skipped where the recording is not installed.
``--real-only`` runs that row alone (``OUT/calibration_real.json``).

    .venv/bin/python -m bench.bench_calibration [--quick] [--seed N] [--real-only] [--out bench/results]

Per-image costs are measured on one OpenCV thread, as the detection workers run. Writes ``OUT/calibration.json`` and prints a table; asserts nothing about time.
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import resource
import time
from pathlib import Path

import cv2
import numpy as np

from calibrate.bundle import BundleConfig
from calibrate.capture_io import SessionFrame, find_capture, open_capture, read_session_frame
from calibrate.detect import (
    Detection,
    DetectionConfig,
    detect_board,
    detect_capture,
    read_gray_image,
)
from calibrate.evaluate import compare_to_truth
from calibrate.peers import solve_cv2_multiview, solve_mrcal
from calibrate.pipeline import CalibrationConfig, calibrate_detections
from rig.boards import Board, read_board
from rig.errors import StudioError
from rig.fileio import atomic_write_text
from rig.formats.arrays import read_npz
from rig.formats.studio import read_calibration
from rig.rig import Rig

SEED = 7
FULL = {"n_cameras": 12, "n_frames": 40, "image_size": (1024, 1024)}
QUICK = {"n_cameras": 8, "n_frames": 16, "image_size": (1024, 1024)}
#: the issue's target: half the better peer's error, detection + solve no slower
TARGET_ERROR_RATIO = 0.5


# ----------------------------------------------------------------------------------------------
# the capture
def capture_dir(out_dir: Path, spec: dict, seed: int = SEED) -> Path:
    """Render the benchmark capture of ``seed`` into ``out_dir/cache`` unless it is there
    already."""
    from rig.sim.calibration_capture import CalibrationCaptureConfig, simulate_calibration_capture

    w, h = spec["image_size"]
    path = out_dir / "cache" / f"ring{spec['n_cameras']}_f{spec['n_frames']}_{w}px_seed{seed}"
    if not (path / "ground_truth" / "corners.npz").exists():
        cfg = CalibrationCaptureConfig(n_cameras=spec["n_cameras"], n_frames=spec["n_frames"],
                                       image_size=spec["image_size"])
        print(f"rendering the benchmark capture into {path} (once)")
        summary = simulate_calibration_capture(path, cfg, np.random.default_rng(seed),
                                               overwrite=True, progress=False)
        print(f"  {summary}")
    return path


#: raw response of a colour sensor's red and blue sites to white light, relative to green: the
#: benchmark's grey renders become BayerRG8 mosaics with these gains
BAYER_RAW_GAINS = {(0, 0): 0.55, (1, 1): 0.75}


def bayer_mosaic(gray: np.ndarray) -> np.ndarray:
    raw = gray.astype(np.float64)
    for (dy, dx), g in BAYER_RAW_GAINS.items():
        raw[dy::2, dx::2] *= g
    return np.clip(np.rint(raw), 0, 255).astype(np.uint8)


def session_dir(root: Path, pixel_format: str = "BayerRG8") -> Path:
    """The capture as a recorded session (zstd; frame f at trigger index f), written once."""
    from rig.formats.session import CameraInfo, SessionWriter

    path = root.with_name(f"{root.name}_session_{pixel_format}")
    if (path / "parts").is_dir():
        return path
    cap = find_capture(root)
    sizes = {c: cv2.imread(str(cap.images[(c, cap.frames[0])]), cv2.IMREAD_GRAYSCALE).shape[::-1]
             for c in cap.cameras}
    tmp = path.with_name(path.name + ".tmp")
    import shutil

    shutil.rmtree(tmp, ignore_errors=True)
    infos = [CameraInfo(c, sizes[c], pixel_format) for c in cap.cameras]
    with SessionWriter(tmp, infos, compress="zstd", rig_cameras=cap.cameras) as w:
        for c in cap.cameras:
            for f in cap.frames:
                img = cv2.imread(str(cap.images[(c, f)]), cv2.IMREAD_GRAYSCALE)
                w.write(c, int(f), bayer_mosaic(img) if pixel_format.startswith("Bayer") else img)
    tmp.rename(path)
    return path


class CpuTimer:
    """Wall and CPU time of a block, worker processes included (they are reaped inside)."""

    def __enter__(self) -> CpuTimer:
        self.w0 = time.perf_counter()
        self.c0 = time.process_time()
        ch = resource.getrusage(resource.RUSAGE_CHILDREN)
        self.ch0 = ch.ru_utime + ch.ru_stime
        return self

    def __exit__(self, *exc) -> None:
        ch = resource.getrusage(resource.RUSAGE_CHILDREN)
        self.wall_s = time.perf_counter() - self.w0
        self.cpu_s = time.process_time() - self.c0 + (ch.ru_utime + ch.ru_stime - self.ch0)


#: the detections compared: ours; OpenCV's ChArUco corners as OpenCV's users get them (its
#: default marker search), which the peers solve from; and OpenCV's corners from the same
#: two-pass marker search ours uses (timing like for like)
DETECTORS = {
    "symmetry": DetectionConfig(),
    "opencv": DetectionConfig(refine="opencv", aruco_threshold_windows_px=None),
    "opencv_2pass": DetectionConfig(refine="opencv"),
}


def detect(root: Path, board: Board, name: str, workers: int):
    cap = open_capture(root)
    items = [(p, c, f) for (c, f), p in cap.images.items()]
    with CpuTimer() as t:
        dets, warnings, sizes = detect_capture(items, board, DETECTORS[name.split("@")[0]],
                                               workers=workers, progress=False)
    return dets, sizes, cap.cameras, {"wall_s": t.wall_s, "cpu_s": t.cpu_s, "images": len(items),
                                      "views": len(dets), "warnings": warnings}


def corner_accuracy(dets: list[Detection], truth_npz: dict, cameras: list[str]) -> dict:
    """Detected minus true corners: RMS per axis, robust sigma, p99 and found fraction."""
    ci = {c: i for i, c in enumerate(cameras)}
    gt, visible = truth_npz["corners_px"], truth_npz["visible"]
    errs = [d.uv - gt[ci[d.camera], int(d.frame)][d.ids] for d in dets]
    E = np.concatenate(errs) if errs else np.zeros((0, 2))
    n = np.linalg.norm(E, axis=1)
    robust = 1.4826 * np.median(np.abs(E)) if len(E) else np.nan
    tail = n > 5.0 * robust
    return {"corners": int(len(E)), "visible": int(visible.sum()),
            "found_fraction": float(len(E) / max(int(visible.sum()), 1)),
            "rms_x_px": float(np.sqrt(np.mean(E[:, 0] ** 2))),
            "rms_y_px": float(np.sqrt(np.mean(E[:, 1] ** 2))),
            "robust_sigma_px": float(robust), "p99_px": float(np.percentile(n, 99)),
            "max_px": float(n.max()), "tail_fraction": float(np.mean(tail)),
            "tail_rms_px": float(np.sqrt(np.mean(n[tail] ** 2))) if tail.any() else 0.0}


# ----------------------------------------------------------------------------------------------
# solves
def _ours(cfg: CalibrationConfig):
    def run(dets, board, cameras, sizes) -> tuple[Rig, float]:
        res = calibrate_detections(dets, board, cameras, sizes, cfg)
        total = sum(len(m) for m in res.bundle.inlier)
        out = sum(int(np.sum(~m)) for m in res.bundle.inlier)
        return res.rig, out / max(total, 1)
    return run


def _mrcal(dets, board, cameras, sizes) -> tuple[Rig, float]:
    rig = solve_mrcal(dets, board, cameras, sizes)
    s = rig.extra["solver"]
    return rig, s["n_outliers"] / max(s["n_corners"], 1)


def _multiview(dets, board, cameras, sizes) -> tuple[Rig, float]:
    return solve_cv2_multiview(dets, board, cameras, sizes), 0.0


METHODS = [
    # key, label, corners, solver
    ("ours", "ours", "symmetry", _ours(CalibrationConfig())),
    ("mrcal", "mrcal", "opencv", _mrcal),
    ("cv2_multiview", "cv2.calibrateMultiview", "opencv", _multiview),
    ("ours_opencv_corners", "ours, OpenCV corners", "opencv", _ours(CalibrationConfig())),
    ("mrcal_our_corners", "mrcal, our corners", "symmetry", _mrcal),
    ("ours_uniform_weights", "ours, uniform weights", "symmetry",
     _ours(CalibrationConfig(weighting="uniform"))),
    ("ours_no_k3_prior", "ours, no k3 prior", "symmetry",
     _ours(CalibrationConfig(bundle=BundleConfig(prior_dist_sigma=None)))),
    ("ours_session", "ours, Bayer session", "symmetry@session", _ours(CalibrationConfig())),
]
PEERS = ("mrcal", "cv2_multiview")


def run_methods(dets: dict, board: Board, cameras: list[str], sizes: dict, truth: Rig,
                det_time: dict) -> dict:
    out = {}
    for key, label, corners, solver in METHODS:
        if corners not in dets:
            continue
        row = {"label": label, "corners": corners}
        try:
            with CpuTimer() as t:
                rig, outliers = solver(dets[corners], board, cameras, sizes)
        except StudioError as err:
            row["error"] = str(err)
            out[key] = row
            print(f"  {label}: FAILED ({err})")
            continue
        acc = compare_to_truth(rig, truth).as_dict()
        row.update(acc)
        row["outlier_fraction"] = outliers
        row["solve_s"], row["solve_cpu_s"] = t.wall_s, t.cpu_s
        row["detect_s"], row["detect_cpu_s"] = det_time[corners]["wall_s"], det_time[corners]["cpu_s"]
        row["total_s"] = row["detect_s"] + row["solve_s"]
        row["total_cpu_s"] = row["detect_cpu_s"] + row["solve_cpu_s"]
        out[key] = row
        print(f"  {label}: tri {acc['triangulation_rms_mm']:.4f} mm, worst centre "
              f"{acc['center_error_max_mm']:.3f} mm, solve {t.wall_s:.1f} s")
    if "opencv_2pass" in det_time:
        out["ours"]["detect_2pass_cpu_s"] = det_time["opencv_2pass"]["cpu_s"]
    base = out["ours"].get("total_cpu_s")
    for row in out.values():
        if base and "total_cpu_s" in row:
            row["time_ratio_to_ours"] = row["total_cpu_s"] / base
    return out


# ----------------------------------------------------------------------------------------------
# per-image detection costs
def per_image_costs(root: Path, board: Board, cameras: list[str], truth_npz: dict,
                    n_each: int, session: Path | None = None) -> dict:
    """CPU ms per image, one process on one OpenCV thread (as the detection workers run): PNG
    decode (as the workers decode: ``calibrate.detect.read_gray_image``), reading a session frame (zstd Bayer, white balanced), and detection on images
    without / with the board, for each detector."""
    visible = truth_npz["visible"].sum(axis=-1) >= 6  # (C, F) a detectable view
    rng = np.random.default_rng(0)
    picks = {}
    for has_board in (False, True):
        cf = np.argwhere(visible == has_board)
        sel = cf[rng.choice(len(cf), size=min(n_each, len(cf)), replace=False)] if len(cf) else cf
        picks[has_board] = [(cameras[c], int(f)) for c, f in sel]
    threads = cv2.getNumThreads()
    cv2.setNumThreads(1)
    try:
        out: dict = {}
        keys = picks[False] + picks[True]
        t = time.process_time()
        images = {k: read_gray_image(root / k[0] / f"{k[1]:06d}.png") for k in keys}
        out["decode_ms"] = (time.process_time() - t) / max(len(keys), 1) * 1e3
        if session is not None:
            frames = [SessionFrame(session, c, f) for c, f in keys]
            read_session_frame(frames[0])  # opens the session (once per worker)
            t = time.process_time()
            for fr in frames:
                read_session_frame(fr)
            out["session_read_ms"] = (time.process_time() - t) / max(len(keys), 1) * 1e3
        spent = {(name, has): 0.0 for name in DETECTORS for has in (False, True)}
        for has_board in (False, True):
            for k in picks[has_board]:  # every detector on each image in turn: the same load
                for name, cfg in DETECTORS.items():
                    t = time.process_time()
                    detect_board(images[k], board, config=cfg)
                    spent[(name, has_board)] += time.process_time() - t
    finally:
        cv2.setNumThreads(threads)
    for (name, has_board), sec in spent.items():
        n = max(len(picks[has_board]), 1)
        out[f"{name}_{'board' if has_board else 'empty'}_ms"] = sec / n * 1e3
    return out


# ----------------------------------------------------------------------------------------------
# the real-data row
def real_data_row(workers: int) -> dict:
    """caliscope's real 4-webcam recording (``bench/real_caliscope.py``) calibrated straight
    from its videos by ours (``calibrate_capture``, default options) and scored by the
    independent board-geometry check, beside the peer's published calibration of the same
    recording scored the same way; then ours calibrated on the even sync indices alone, both
    scored on the odd ones (the peer's calibration saw every frame). A dict with ``skipped``
    where the recording or PyAV is missing."""
    from bench import real_caliscope as rc
    from calibrate.pipeline import calibrate_capture
    from calibrate.quality import assess

    root = rc.find_data()
    if root is None:
        return {"skipped": f"{rc.SET} not found in {', '.join(map(str, rc.ROOTS))}"}
    try:
        import av  # noqa: F401 - the videos are read with PyAV
    except ImportError:
        return {"skipped": "reading the videos needs PyAV (pip install av)"}
    with CpuTimer() as t:
        res = calibrate_capture(root, rc.BOARD, CalibrationConfig(), workers=workers,
                                progress=False)
    quality = assess(res)
    with CpuTimer() as t_cv:
        by_sync = rc.corners_by_sync(root, rc.opencv_corners(root))
    frames = sorted({f for _c, f in by_sync})
    peer = rc.peer_cameras(root)
    with open(root / "caliscope_camera_array.toml", "rb") as fh:
        import tomllib

        peer_rms = {f"cam_{k}": float(v["error"]) for k, v in tomllib.load(fh)["cameras"].items()}
    sizes = {c.name: c.image_size for c in res.rig.cameras}
    even = calibrate_detections([d for d in res.detections if int(d.frame) % 2 == 0], rc.BOARD,
                                res.rig.names, sizes, CalibrationConfig())
    odd = [f for f in frames if f % 2]
    cams = []
    for q, cam in zip(quality.cameras, res.rig.cameras, strict=True):
        K = peer[cam.name][0]
        cams.append({"camera": cam.name, "views": q.views, "rms_px": q.rms_px,
                     "coverage": q.coverage, "uncertainty_corner_px": q.uncertainty_corner_px,
                     "fx": cam.fx, "fy": cam.fy, "peer_fx": float(K[0, 0]),
                     "peer_fy": float(K[1, 1]), "peer_rms_point_px": peer_rms.get(cam.name),
                     "fx_vs_peer_pct": 100.0 * (cam.fx / K[0, 0] - 1.0)})
    out = {
        "data": str(root), "board": rc.BOARD.describe(), "notes": res.notes,
        "calibrate_wall_s": t.wall_s, "calibrate_cpu_s": t.cpu_s, "opencv_corners_cpu_s": t_cv.cpu_s,
        "verdict": quality.verdict, "reasons": quality.reasons, "cameras": cams,
        "ours": rc.board_geometry(rc.rig_cameras(res.rig), by_sync, frames),
        "peer": rc.board_geometry(peer, by_sync, frames),
        "ours_even_on_odd": rc.board_geometry(rc.rig_cameras(even.rig), by_sync, odd),
        "peer_on_odd": rc.board_geometry(peer, by_sync, odd)}
    return out


def print_real(r: dict) -> None:
    if "skipped" in r:
        print(f"\nreal data: skipped ({r['skipped']})")
        return
    print(f"\nreal data: {r['data']} ({r['board']}); calibrated in {r['calibrate_wall_s']:.1f} s "
          f"({r['calibrate_cpu_s']:.1f} CPU s), verdict {r['verdict'].upper()}")
    print(f"  board geometry on OpenCV's corners ({r['ours']['frame_sets']} frame sets, "
          f"{r['ours']['corners']} corners):")
    for key, label in (("ours", "ours"), ("peer", "peer (published)"),
                       ("ours_even_on_odd", "ours, even frames, on odd"),
                       ("peer_on_odd", "peer, on odd")):
        g = r[key]
        print(f"    {label:28s} RMS {g['rms_mm']:.3f} mm, median {g['median_mm']:.3f} mm, "
              f"median reprojection {g['median_reprojection_px']:.3f} px")
    for c in r["cameras"]:
        print(f"    {c['camera']}: fx {c['fx']:.1f} (peer {c['peer_fx']:.1f}, "
              f"{c['fx_vs_peer_pct']:+.1f} %), {c['views']} views, RMS {c['rms_px']:.3f} px, "
              f"coverage {c['coverage']:.0%}")


def markdown_real(r: dict) -> str:
    """The real-data table of docs/calibration.md section 5."""
    if "skipped" in r:
        return f"Real data: skipped ({r['skipped']}).\n"
    lines = [f"caliscope's 4-webcam recording, board geometry on OpenCV's corners (independent "
             f"check, `bench/real_caliscope.py`; {r['ours']['frame_sets']} frame sets, "
             f"{r['ours']['corners']} corners):", "",
             "| calibration | scored on | board RMS mm | median mm | median reprojection px |",
             "|---|---|---|---|---|"]
    for key, label, on in (("ours", "ours, from the videos", "every frame set"),
                           ("peer", "caliscope's published", "every frame set"),
                           ("ours_even_on_odd", "ours, even sync indices only", "odd ones"),
                           ("peer_on_odd", "caliscope's published", "odd ones")):
        g = r[key]
        lines.append(f"| {label} | {on} ({g['frame_sets']}) | {g['rms_mm']:.2f} | "
                     f"{g['median_mm']:.2f} | {g['median_reprojection_px']:.2f} |")
    lines += ["", "| camera | views | RMS px | coverage | fx ours / peer | fx vs peer |",
              "|---|---|---|---|---|---|"]
    for c in r["cameras"]:
        lines.append(f"| {c['camera']} | {c['views']} | {c['rms_px']:.2f} | {c['coverage']:.0%} | "
                     f"{c['fx']:.0f} / {c['peer_fx']:.0f} | {c['fx_vs_peer_pct']:+.1f} % |")
    lines += ["", f"Ours: verdict `{r['verdict']}`, detection + solve {r['calibrate_cpu_s']:.0f} "
              f"CPU s ({r['calibrate_wall_s']:.0f} s wall)."]
    return "\n".join(lines) + "\n"


# ----------------------------------------------------------------------------------------------
def targets(methods: dict) -> dict:
    peers = [methods[k] for k in PEERS if "triangulation_rms_mm" in methods[k]]
    ours = methods["ours"]
    if not peers or "triangulation_rms_mm" not in ours:
        return {"met": False, "reason": "a solve failed"}
    best_tri = min(p["triangulation_rms_mm"] for p in peers)
    best_centre = min(p["center_error_max_mm"] for p in peers)
    # CPU time (worker processes included): on a shared machine wall time measures the load
    fastest = min(p["total_cpu_s"] for p in peers)
    fastest_wall = min(p["total_s"] for p in peers)
    out = {"best_peer_triangulation_rms_mm": best_tri, "best_peer_center_error_max_mm": best_centre,
           "triangulation_ratio": ours["triangulation_rms_mm"] / best_tri,
           "center_ratio": ours["center_error_max_mm"] / best_centre,
           "time_ratio_to_fastest_peer": ours["total_cpu_s"] / fastest,
           "wall_time_ratio_to_fastest_peer": ours["total_s"] / fastest_wall}
    if "detect_2pass_cpu_s" in ours:
        out["time_ratio_same_marker_search"] = ours["total_cpu_s"] / min(
            p["total_cpu_s"] - p["detect_cpu_s"] + ours["detect_2pass_cpu_s"] for p in peers)
    out["error_target_met"] = bool(out["triangulation_ratio"] <= TARGET_ERROR_RATIO
                                   and out["center_ratio"] <= TARGET_ERROR_RATIO)
    out["time_target_met"] = bool(out["time_ratio_to_fastest_peer"] <= 1.0)
    return out


def summary(res: dict) -> dict:
    """The figures ``make bench`` tabulates (``bench/run_all.py``): our errors, the ratios to
    the better peer and whether the targets are met, and the real recording's board RMS."""
    out = {"ours_triangulation_rms_mm": res["methods"]["ours"].get("triangulation_rms_mm"),
           "ours_center_error_max_mm": res["methods"]["ours"].get("center_error_max_mm"),
           **{k: v for k, v in res["targets"].items() if k.endswith(("ratio", "met"))}}
    if "ours" in res.get("real_data", {}):
        out["real_board_rms_mm"] = res["real_data"]["ours"]["rms_mm"]
        out["real_board_rms_ratio_to_peer"] = (res["real_data"]["ours"]["rms_mm"]
                                               / res["real_data"]["peer"]["rms_mm"])
    return out


def print_table(res: dict) -> None:
    s = res["setup"]
    print(f"\ncalibration benchmark: {s['cameras']} cameras x {s['frames']} frames, "
          f"{s['image_size'][0]} px, {s['board']}; seed {s['seed']}; {res['machine']['cpus']} CPUs, "
          f"load {res['machine']['load_average_start'][0]:.1f} -> "
          f"{res['machine']['load_average_end'][0]:.1f}")
    print(f"{'corners':22s} {'n':>6s} {'found':>6s} {'rms x':>7s} {'rms y':>7s} {'robust':>7s} "
          f"{'p99':>6s} {'max':>6s}  (px, against the true corners)")
    for key, a in res["corners"].items():
        print(f"{key:22s} {a['corners']:6d} {a['found_fraction']:6.1%} {a['rms_x_px']:7.4f} "
              f"{a['rms_y_px']:7.4f} {a['robust_sigma_px']:7.4f} {a['p99_px']:6.3f} "
              f"{a['max_px']:6.2f}")
    print(f"\n{'method':26s} {'corners':9s} {'tri mm':>7s} {'centre':>7s} {'rot deg':>7s} "
          f"{'focal%':>7s} {'pp px':>6s} {'outl':>6s} {'det cpu':>7s} {'solve':>6s} "
          f"{'total':>6s} {'x ours':>6s} {'wall s':>6s}")
    for row in res["methods"].values():
        if "error" in row:
            print(f"{row['label']:26s} {row['corners']:9s} FAILED: {row['error']}")
            continue
        print(f"{row['label']:26s} {row['corners']:9s} {row['triangulation_rms_mm']:7.4f} "
              f"{row['center_error_max_mm']:7.3f} {row['rotation_error_max_deg']:7.4f} "
              f"{row['focal_error_max_pct']:7.4f} {row['principal_point_error_max_px']:6.2f} "
              f"{row['outlier_fraction']:6.1%} {row['detect_cpu_s']:7.1f} {row['solve_cpu_s']:6.2f} "
              f"{row['total_cpu_s']:6.1f} {row.get('time_ratio_to_ours', float('nan')):6.2f} "
              f"{row['total_s']:6.1f}")
    print("(det cpu, solve, total: CPU seconds, detection worker processes included; wall s: "
          "detection + solve wall clock)")
    t = res["targets"]
    if "triangulation_ratio" in t:
        print(f"\ntarget (half the better peer, no slower): triangulation {t['triangulation_ratio']:.2f}x "
              f"the best peer, worst centre {t['center_ratio']:.2f}x, detection + solve "
              f"{t['time_ratio_to_fastest_peer']:.2f}x the fastest peer's CPU time "
              f"({t['wall_time_ratio_to_fastest_peer']:.2f}x wall) -> error target "
              f"{'MET' if t['error_target_met'] else 'NOT met'}, time target "
              f"{'MET' if t['time_target_met'] else 'NOT met'}")
    if "time_ratio_same_marker_search" in t:
        print(f"with the peers' OpenCV corners from our two-pass marker search: "
              f"{t['time_ratio_same_marker_search']:.2f}x the fastest peer's CPU time")
    c = res["per_image_cpu_ms"]
    if "session_read_ms" in c:
        print(f"per session frame (zstd BayerRG8 read + white balance), CPU ms: "
              f"{c['session_read_ms']:.1f}")
    print(f"per image, CPU ms: PNG decode {c['decode_ms']:.1f}; OpenCV detection (default) empty "
          f"{c['opencv_empty_ms']:.1f} / board {c['opencv_board_ms']:.1f}; same, two-pass marker "
          f"search {c['opencv_2pass_empty_ms']:.1f} / {c['opencv_2pass_board_ms']:.1f}; ours "
          f"{c['symmetry_empty_ms']:.1f} / {c['symmetry_board_ms']:.1f}")
    if "real_data" in res:
        print_real(res["real_data"])


def markdown_tables(res: dict) -> str:
    """The tables of docs/calibration.md sections 5 and 6 from a result."""
    lines = ["Corner accuracy on those images, against the true corners (px per axis):", "",
             "| corners | views | found | RMS x / y | robust sigma | 99th percentile | max |",
             "|---|---|---|---|---|---|---|"]
    names = {"symmetry": "ours (point symmetry)", "opencv": "OpenCV `CharucoDetector`",
             "opencv_2pass": "OpenCV corners, our marker search",
             "symmetry@session": "ours, from the Bayer session"}
    for key, a in res["corners"].items():
        lines.append(f"| {names.get(key, key)} | {res['detection'][key]['views']} | "
                     f"{a['found_fraction']:.1%} | {a['rms_x_px']:.3f} / {a['rms_y_px']:.3f} | "
                     f"{a['robust_sigma_px']:.3f} | {a['p99_px']:.2f} | {a['max_px']:.2f} |")
    lines += ["", "| method | corners | triangulation RMS mm | worst centre mm | worst rotation deg "
              "| worst focal % | worst pp px | outliers | detection + solve CPU s | x ours (CPU) |",
              "|---|---|---|---|---|---|---|---|---|---|"]
    for row in res["methods"].values():
        if "error" in row:
            lines.append(f"| {row['label']} | {row['corners']} | failed: {row['error']} |")
            continue
        lines.append(
            f"| {row['label']} | {row['corners']} | {row['triangulation_rms_mm']:.3f} | "
            f"{row['center_error_max_mm']:.2f} | {row['rotation_error_max_deg']:.3f} | "
            f"{row['focal_error_max_pct']:.3f} | {row['principal_point_error_max_px']:.2f} | "
            f"{row['outlier_fraction']:.1%} | {row['total_cpu_s']:.1f} | "
            f"{row.get('time_ratio_to_ours', float('nan')):.2f} |")
    t, c = res["targets"], res["per_image_cpu_ms"]
    lines += ["", f"Target: triangulation {t['triangulation_ratio']:.2f} x and worst centre "
              f"{t['center_ratio']:.2f} x the better peer's; detection + solve "
              f"{t['time_ratio_to_fastest_peer']:.2f} x the fastest peer's CPU time "
              f"({t.get('time_ratio_same_marker_search', float('nan')):.2f} x when the peers' "
              f"corners come from our marker search).", "",
              "| step (per 1024 px image, CPU ms, one OpenCV thread) | time |", "|---|---|",
              f"| PNG decode | {c['decode_ms']:.1f} |"]
    if "session_read_ms" in c:
        lines.append(f"| session frame: read, zstd BayerRG8 decode, white balance | "
                     f"{c['session_read_ms']:.1f} |")
    lines += [f"| OpenCV ChArUco, default marker search: no board / board | "
              f"{c['opencv_empty_ms']:.1f} / {c['opencv_board_ms']:.1f} |",
              f"| same, our marker search (cascade of windows 3 and 13 px) | "
              f"{c['opencv_2pass_empty_ms']:.1f} / {c['opencv_2pass_board_ms']:.1f} |",
              f"| ours (our marker search + symmetry refinement) | "
              f"{c['symmetry_empty_ms']:.1f} / {c['symmetry_board_ms']:.1f} |"]
    if "real_data" in res:
        lines += ["", markdown_real(res["real_data"]).rstrip("\n")]
    return "\n".join(lines) + "\n"


def main(out_dir: Path | str = Path("bench/results"), quick: bool = False,
         seed: int = SEED) -> dict:
    """Run the benchmark on the capture of ``seed``; writes ``out_dir/calibration.json`` and
    prints the table."""
    out_dir = Path(out_dir)
    spec = QUICK if quick else FULL
    load0 = list(os.getloadavg())
    root = capture_dir(out_dir, spec, seed)
    board = read_board(root / "board.yaml")
    truth = read_calibration(root / "ground_truth" / "calibration.yaml")
    truth_npz = read_npz(root / "ground_truth" / "corners.npz",
                         ("corners_px", "visible", "camera_names"))
    workers = os.cpu_count() or 1
    dets, det_time, corner_acc = {}, {}, {}
    session = session_dir(root)
    for name in [*DETECTORS, "symmetry@session"]:
        d, sizes, cameras, t = detect(session if name.endswith("@session") else root, board,
                                      name, workers)
        dets[name], det_time[name] = d, t
        corner_acc[name] = corner_accuracy(d, truth_npz, cameras)
        print(f"detected ({name}): {t['views']} views in {t['cpu_s']:.1f} CPU s")
    methods = run_methods(dets, board, cameras, sizes, truth, det_time)
    costs = per_image_costs(root, board, cameras, truth_npz, 12 if quick else 40, session)
    res = {
        "setup": {"cameras": spec["n_cameras"], "frames": spec["n_frames"],
                  "image_size": list(spec["image_size"]), "board": board.describe(),
                  "seed": seed, "quick": quick, "capture": str(root),
                  "session": f"{session} (BayerRG8, zstd; raw red/blue gains "
                             f"{BAYER_RAW_GAINS[(0, 0)]}/{BAYER_RAW_GAINS[(1, 1)]})"},
        "machine": {"cpus": os.cpu_count(), "python": platform.python_version(),
                    "opencv": cv2.__version__, "load_average_start": load0,
                    "load_average_end": list(os.getloadavg())},
        "detection": det_time, "corners": corner_acc, "methods": methods,
        "targets": targets(methods), "per_image_cpu_ms": costs,
    }
    res["real_data"] = real_data_row(workers)
    res["summary"] = summary(res)
    atomic_write_text(out_dir / "calibration.json", json.dumps(res, indent=2) + "\n")
    print_table(res)
    return res


if __name__ == "__main__":
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("bench/results"), help="output folder")
    ap.add_argument("--quick", action="store_true", help="small capture")
    ap.add_argument("--seed", type=int, default=SEED, help="seed of the simulated capture "
                    f"(default {SEED}, the capture of docs/calibration.md's tables)")
    ap.add_argument("--markdown", type=Path, default=None, metavar="RESULT_JSON",
                    help="print the docs tables of a result file and exit")
    ap.add_argument("--real-only", action="store_true",
                    help="run only the real-data row; writes OUT/calibration_real.json")
    args = ap.parse_args()
    if args.markdown is not None:
        result = json.loads(args.markdown.read_text())
        print(markdown_tables(result) if "methods" in result else
              markdown_real(result["real_data"]), end="")
    elif args.real_only:
        real = {"machine": {"cpus": os.cpu_count(), "load_average_start": list(os.getloadavg())},
                "real_data": real_data_row(os.cpu_count() or 1)}
        real["machine"]["load_average_end"] = list(os.getloadavg())
        atomic_write_text(args.out / "calibration_real.json", json.dumps(real, indent=2) + "\n")
        print_real(real["real_data"])
    else:
        main(args.out, args.quick, args.seed)
