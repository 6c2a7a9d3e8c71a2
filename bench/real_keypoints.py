"""An independent held-out check of 2D keypoints on real multi-view video: Pose2Sim's
multi-person demo (``pose2sim_multiperson_4cam``: 4 synchronised video cameras, 1088 x 1920
portrait, 60 fps, 100 frames, two people on and beside a treadmill, the lab's Qualisys
calibration; README and LICENSE beside the data), shared by
``tests/capture/keypoints/test_real_pose2sim.py`` and the real-data section of
``bench/bench_keypoints.py``.

Nothing here uses the code it scores (``capture.keypoints``) or the suite's geometry
(``rig.geometry``) or calibration readers: the calibration is read from ``Calib.qca.txt`` as
the dataset's README describes (:func:`read_qca`), keypoint files with ``numpy.load``, points
undistorted and projected by OpenCV, triangulated by a plain linear DLT (:func:`dlt`).

Figures (:func:`score`), for keypoints ``out`` (the output scored) and ``raw`` (the detector's
own detections of the same run, ``studio keypoints --raw``):

- **held-out error**: for every camera c, frame and landmark, the landmark is triangulated
  from the *raw* detections of the other cameras (all of them confident: 3 of 4), projected into
  c and compared with ``out``'s point in c, where ``out`` has one of its own (confidence
  >= 0.4, ``source`` detected: the points the suite filled in by reprojection or interpolation
  are excluded). Median and 90th percentile in pixels; per camera also the median *vector*, the
  constant offset a miscalibrated camera shows, and the median after taking it out;
- **bone-length std**: the 13 bones of the arms, legs and trunk triangulated from ``out``'s own
  points in all 4 views, per bone the std over the frames where it was, mean over the bones, mm;
- **coverage**: the fraction of (frame, camera, landmark) entries where ``out`` has a confident
  point (any source; ``coverage_detected``: its own detections only).

The same reference (raw detections of the other views) scores the raw detections and the
filtered output, so the two rows differ only in what is compared with it.

- **held-out error against its own views** (``held_out_own``): the same, with the reference
  triangulated from ``out``'s *own* detections in the other views (confident, ``source``
  detected) instead of the raw ones: each output judged by its own views, as issue 16's table
  scored each row ("triangulate from 3 views, project into the 4th, points the suite filled
  in excluded"). For the raw detections the two are one. It credits a correction made in every
  view (mirrored arms relabelled in all four), which the raw reference scores as an error
  where the other views' raw detections were wrong, and it shares the raw reference's
  weakness: points an output drops from its own detections leave both the scored and the
  reference set.
"""

from __future__ import annotations

import xml.etree.ElementTree as ET
from pathlib import Path

import cv2
import numpy as np

from rig.formats.arrays import read_npz

SET = "pose2sim_multiperson_4cam"
ROOTS = [Path(__file__).resolve().parents[1] / "tests" / "data",
         Path(__file__).resolve().parents[1] / "tests" / "data" / "real",
         Path("/work/shared/data/real")]
CAMERAS = ["cam01", "cam02", "cam03", "cam04"]
#: keypoints.npz: below this confidence a point is missing (paper Eq. 2)
THRESHOLD = 0.4
#: keypoints.npz ``source``: the detector's own point
SOURCE_DETECTED = 0
#: studio landmark indices (docs/conventions.md, OpenPose order): neck-shoulders, upper arms,
#: forearms, mid-hip-hips, thighs, shins, neck-mid-hip
BONES = ((1, 2), (2, 3), (3, 4), (1, 5), (5, 6), (6, 7), (8, 9), (9, 10), (10, 11), (8, 12),
         (12, 13), (13, 14), (1, 8))
#: the issue's targets (issue 16): held-out median <= 0.7 x the raw detector's, bone-length std
#: <= 10 mm, coverage >= 0.95
TARGET_HELD_OUT_RATIO = 0.7
TARGET_BONE_STD_MM = 10.0
TARGET_COVERAGE = 0.95
#: OpenCV's undistortion iterated to convergence (its default is 5 fixed iterations)
UNDISTORT_CRITERIA = (3, 100, 1e-12)  # cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS


def find_data() -> Path | None:
    """The clip's folder, or ``None`` where it is not installed."""
    for root in ROOTS:
        if (root / SET / "cam01.mp4").is_file() and (root / SET / "Calib.qca.txt").is_file():
            return root / SET
    return None


# ----------------------------------------------------------------------------------------------
# the calibration, read as the dataset's README says (independently of rig.formats.qualisys)
def read_qca(path: str | Path) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]]:
    """``camera -> (K (3, 3), dist (5,), R_cam_world (3, 3), t_cam_world (3,) metres)``.

    README: intrinsic values in 1/64 pixel; the ``transform`` rotation stored transposed, its
    translation in millimetres, camera -> world: invert to world -> camera, then rotate 180
    degrees about the camera's x axis. Distortion: OpenCV k1 k2 p1 p2 k3 as in the file.
    """
    root = ET.parse(path).getroot()
    out = {}
    for cam in root.iter("camera"):
        fov = cam.find("fov_video").attrib
        tr = {k: float(v) for k, v in cam.find("transform").attrib.items()}
        it = {k: float(v) for k, v in cam.find("intrinsic").attrib.items()}
        K = np.array([[it["focalLengthU"] / 64, 0, it["centerPointU"] / 64 - float(fov["left"])],
                      [0, it["focalLengthV"] / 64, it["centerPointV"] / 64 - float(fov["top"])],
                      [0, 0, 1]])
        dist = np.array([it["radialDistortion1"], it["radialDistortion2"],
                         it["tangentalDistortion1"], it["tangentalDistortion2"],
                         it["radialDistortion3"]])
        stored = np.array([[tr[f"r{i}{j}"] for j in (1, 2, 3)] for i in (1, 2, 3)])
        R_world_cam = stored.T  # "stored transposed"
        c_world = np.array([tr["x"], tr["y"], tr["z"]]) / 1000.0
        R = R_world_cam.T  # invert camera -> world
        t = -R @ c_world
        flip = np.diag([1.0, -1.0, -1.0])  # 180 degrees about the camera's x axis
        out[cam.get("serial")] = (K, dist, flip @ R, flip @ t)
    return out


# ----------------------------------------------------------------------------------------------
# geometry: OpenCV and a plain DLT
def projection_matrices(cal: dict, cameras: list[str]) -> np.ndarray:
    """(C, 3, 4) ``[R | t]`` (normalised image coordinates)."""
    return np.stack([np.hstack([cal[c][2], cal[c][3][:, None]]) for c in cameras])


def undistort(uv: np.ndarray, K: np.ndarray, dist: np.ndarray) -> np.ndarray:
    """(..., 2) pixels -> (..., 2) normalised undistorted coordinates (NaN stays NaN)."""
    flat = uv.reshape(-1, 2)
    ok = np.all(np.isfinite(flat), axis=-1)
    out = np.full(flat.shape, np.nan)
    if ok.any():
        out[ok] = cv2.undistortPoints(flat[ok].reshape(-1, 1, 2), K, dist,
                                      criteria=UNDISTORT_CRITERIA).reshape(-1, 2)
    return out.reshape(uv.shape)


def project(X: np.ndarray, K: np.ndarray, dist: np.ndarray, R: np.ndarray, t: np.ndarray
            ) -> np.ndarray:
    """(N, 3) world points -> (N, 2) pixels (NaN where X is NaN or behind the camera)."""
    out = np.full((len(X), 2), np.nan)
    ok = np.all(np.isfinite(X), axis=-1)
    ok[ok] = (X[ok] @ R.T + t)[:, 2] > 0
    if ok.any():
        rvec = cv2.Rodrigues(R)[0]
        out[ok] = cv2.projectPoints(X[ok].reshape(-1, 1, 3), rvec, t, K, dist)[0].reshape(-1, 2)
    return out


def dlt(xn: np.ndarray, P: np.ndarray, use: np.ndarray) -> np.ndarray:
    """Linear triangulation, every view weighted alike.

    Args:
        xn: (N, V, 2) normalised coordinates; P: (V, 3, 4); use: (N, V) bool, the views to use.
    Returns:
        (N, 3) points, NaN where fewer than 2 views are used.
    """
    N, V = use.shape
    rows = np.zeros((N, V, 2, 4))
    x = np.nan_to_num(xn)
    rows[:, :, 0] = x[..., 0, None] * P[None, :, 2] - P[None, :, 0]
    rows[:, :, 1] = x[..., 1, None] * P[None, :, 2] - P[None, :, 1]
    rows *= use[..., None, None]
    _, _, vt = np.linalg.svd(rows.reshape(N, 2 * V, 4))
    Xh = vt[:, -1]
    with np.errstate(invalid="ignore", divide="ignore"):
        X = Xh[:, :3] / Xh[:, 3:4]
    X[use.sum(axis=1) < 2] = np.nan
    return X


# ----------------------------------------------------------------------------------------------
# keypoints files
def load_keypoints(path: str | Path) -> dict[str, np.ndarray]:
    """``cameras, frames, uv (F, C, M, 2), confidence (F, C, M), source (F, C, M)`` of a
    keypoints.npz (``source`` all detected when the file has none)."""
    out: dict = read_npz(path, ("cameras", "frames", "uv", "confidence"), ("source",))
    if "source" not in out:
        out["source"] = np.zeros(out["confidence"].shape, np.uint8)
    out["cameras"] = [str(c) for c in out["cameras"]]
    out["uv"] = out["uv"].astype(np.float64)
    out["confidence"] = out["confidence"].astype(np.float64)
    return out


def _confident(kp: dict) -> np.ndarray:
    return (kp["confidence"] >= THRESHOLD) & np.all(np.isfinite(kp["uv"]), axis=-1)


# ----------------------------------------------------------------------------------------------
# the figures
def held_out_vectors(out: dict, raw: dict, cal: dict) -> dict[str, np.ndarray]:
    """Per camera the (N, 2) pixel vectors from the projection of the point triangulated from
    the other views' raw detections to ``out``'s own point (module doc)."""
    cams = raw["cameras"]
    if out["cameras"] != cams or not np.array_equal(out["frames"], raw["frames"]):
        raise ValueError("the scored keypoints and the raw detections differ in cameras or "
                         "frames")
    F, C, M, _ = raw["uv"].shape
    P = projection_matrices(cal, cams)
    xn = np.stack([undistort(raw["uv"][:, c], *cal[n][:2]) for c, n in enumerate(cams)],
                  axis=1)  # (F, C, M, 2)
    raw_ok = _confident(raw)
    own = _confident(out) & (out["source"] == SOURCE_DETECTED)
    vectors = {}
    for c, name in enumerate(cams):
        others = [d for d in range(C) if d != c]
        use = raw_ok[:, others].transpose(0, 2, 1).reshape(F * M, C - 1)  # (F M, C - 1)
        full = use.all(axis=1)  # every other view: 3 of 4
        X = dlt(xn[:, others].transpose(0, 2, 1, 3).reshape(F * M, C - 1, 2), P[others],
                use & full[:, None])
        p = project(X, *cal[name]).reshape(F, M, 2)
        scored = own[:, c] & full.reshape(F, M) & np.all(np.isfinite(p), axis=-1)
        vectors[name] = (out["uv"][:, c] - p)[scored]
    return vectors


def held_out(out: dict, raw: dict, cal: dict) -> dict:
    """Held-out errors of ``out`` against the raw detections of the other views (module doc)."""
    per_camera, errors, centred = {}, [], []
    for name, v in held_out_vectors(out, raw, cal).items():
        err = np.linalg.norm(v, axis=-1)
        offset = np.median(v, axis=0) if len(v) else np.zeros(2)
        per_camera[name] = {"points": int(len(v)),
                            "median_px": float(np.median(err)) if len(v) else None,
                            "offset_px": [float(offset[0]), float(offset[1])],
                            "median_without_offset_px": (
                                float(np.median(np.linalg.norm(v - offset, axis=-1)))
                                if len(v) else None)}
        errors.append(err)
        centred.append(np.linalg.norm(v - offset, axis=-1))
    e, e0 = np.concatenate(errors), np.concatenate(centred)
    return {"points": int(e.size), "median_px": float(np.median(e)),
            "p90_px": float(np.percentile(e, 90)),
            "median_without_offsets_px": float(np.median(e0)),
            "p90_without_offsets_px": float(np.percentile(e0, 90)), "per_camera": per_camera}


def bone_std_mm(kp: dict, cal: dict) -> dict:
    """Bone lengths triangulated from ``kp``'s own points in every view (module doc)."""
    X = triangulate_own(kp, cal)
    lengths = np.stack([np.linalg.norm(X[:, a] - X[:, b], axis=-1) for a, b in BONES], axis=1)
    frames = np.isfinite(lengths).sum(axis=0)
    with np.errstate(invalid="ignore"):
        std = np.nanstd(np.where(frames[None] >= 2, lengths, np.nan), axis=0)
    return {"bone_std_mm": float(1000.0 * np.nanmean(std)),
            "per_bone_std_mm": [float(1000.0 * s) for s in std],
            "bone_frames": [int(n) for n in frames],
            "median_length_mm": [float(1000.0 * v) if np.isfinite(v) else None
                                 for v in np.nanmedian(lengths, axis=0)]}


def own_detections(kp: dict) -> dict:
    """``kp`` with only its own detections confident (the points it filled in at confidence 0):
    the reference of :func:`held_out` for ``held_out_own`` (module doc)."""
    return {**kp, "confidence": np.where(kp["source"] == SOURCE_DETECTED, kp["confidence"], 0.0)}


def score(out: dict, raw: dict, cal: dict) -> dict:
    """Every figure of the module doc for ``out`` (raw detections: ``out`` = ``raw``)."""
    ok = _confident(out)
    res = {"held_out": held_out(out, raw, cal),
           "held_out_own": held_out(out, own_detections(out), cal), "coverage": float(ok.mean()),
           "coverage_detected": float((ok & (out["source"] == SOURCE_DETECTED)).mean())}
    res.update(bone_std_mm(out, cal))
    return res


def triangulate_own(kp: dict, cal: dict) -> np.ndarray:
    """(F, M, 3) landmarks triangulated from ``kp``'s own points in every view (NaN where a
    view lacks one), as :func:`bone_std_mm` triangulates them."""
    cams = kp["cameras"]
    F, C, M, _ = kp["uv"].shape
    P = projection_matrices(cal, cams)
    xn = np.stack([undistort(kp["uv"][:, c], *cal[n][:2]) for c, n in enumerate(cams)], axis=1)
    own = _confident(kp) & (kp["source"] == SOURCE_DETECTED)
    use = own.transpose(0, 2, 1).reshape(F * M, C)
    use = use & use.all(axis=1, keepdims=True)
    return dlt(xn.transpose(0, 2, 1, 3).reshape(F * M, C, 2), P, use).reshape(F, M, 3)


def _noise(rng: np.random.Generator, shape: tuple, sigma_px: float, noise: str) -> np.ndarray:
    if noise == "gauss":
        return rng.normal(0.0, sigma_px, shape)
    if noise == "laplace":
        return rng.laplace(0.0, sigma_px, shape)
    if noise == "t3":
        return rng.standard_t(3, shape) * sigma_px
    raise ValueError(f"noise must be gauss, laplace or t3, got {noise!r}")


def _as_keypoints(uv: np.ndarray, cameras: list[str]) -> dict:
    """(N, C, 2) points, one landmark a frame, all confident and detected, as a keypoints dict."""
    n, c = uv.shape[:2]
    return {"cameras": list(cameras), "frames": np.arange(n), "uv": uv[:, :, None],
            "confidence": np.ones((n, c, 1)), "source": np.zeros((n, c, 1), np.uint8)}


def held_out_floor(X: np.ndarray, cal: dict, cameras: list[str], sigma_px: float = 10.0,
                   noise: str = "gauss", seed: int = 0, output_error: float = 0.0) -> dict:
    """What the held-out check gives an output of known error: the points ``X`` (N, 3)
    projected into ``cameras`` are the truth, the "raw detections" are the truth plus
    independent noise of scale ``sigma_px`` in every view (``gauss``: normal per coordinate;
    ``laplace``; ``t3``: Student's t with 3 degrees of freedom, heavy-tailed), the output the
    truth plus ``output_error`` times another, independent draw of that noise; both are
    scored by :func:`held_out` against those detections. Returns the medians, their ratio and
    the mean squares of the held-out vectors. With ``output_error`` 0 the output is the truth:
    the reference is triangulated from noisy views, so even the truth is off it, and
    ``ratio`` is the lowest held-out ratio any filter can reach on this rig and these poses
    when the detector's errors are independent between views."""
    rng = np.random.default_rng(seed)
    X = X[np.all(np.isfinite(X), axis=-1)]
    truth = np.stack([project(X, *cal[c]) for c in cameras], axis=1)  # (N, C, 2)
    raw = _as_keypoints(truth + _noise(rng, truth.shape, sigma_px, noise), cameras)
    out = truth
    if output_error:
        out = truth + output_error * _noise(rng, truth.shape, sigma_px, noise)
    res: dict = {"points": int(len(X)), "noise": noise, "sigma_px": sigma_px,
                 "output_error": output_error}
    for name, kp in (("raw", raw), ("output", _as_keypoints(out, cameras))):
        v = np.concatenate(list(held_out_vectors(kp, raw, cal).values()))
        res[f"{name}_median_px"] = float(np.median(np.linalg.norm(v, axis=-1)))
        res[f"{name}_mean_square_px2"] = float(np.mean(np.sum(v * v, axis=-1)))
    res["ratio"] = res["output_median_px"] / res["raw_median_px"]
    return res


def targets(raw_score: dict, filtered_score: dict) -> dict:
    """The issue's targets for the filtered output against the raw detections."""
    ratio = filtered_score["held_out"]["median_px"] / raw_score["held_out"]["median_px"]
    own = filtered_score["held_out_own"]["median_px"] / raw_score["held_out_own"]["median_px"]
    return {"held_out_median_ratio": ratio,
            "held_out_median_ratio_met": bool(ratio <= TARGET_HELD_OUT_RATIO),
            "held_out_own_median_ratio": own,
            "held_out_own_median_ratio_met": bool(own <= TARGET_HELD_OUT_RATIO),
            "bone_std_mm": filtered_score["bone_std_mm"],
            "bone_std_met": bool(filtered_score["bone_std_mm"] <= TARGET_BONE_STD_MM),
            "coverage": filtered_score["coverage"],
            "coverage_met": bool(filtered_score["coverage"] >= TARGET_COVERAGE),
            "filtered_bones_no_less_steady": bool(filtered_score["bone_std_mm"]
                                                  <= raw_score["bone_std_mm"])}


def main(argv: list[str] | None = None) -> dict:
    """``python -m bench.real_keypoints KEYPOINTS.npz [--calibration QCA]``: the held-out
    check's floor (:func:`held_out_floor`) on the rig of ``QCA`` (default the clip's lab
    calibration) and the poses of ``KEYPOINTS.npz``, for the three noise shapes, and how an
    output with a fraction of the detector's (independent) error scores."""
    import argparse
    import json
    import sys

    ap = argparse.ArgumentParser(description=main.__doc__)
    ap.add_argument("keypoints", type=Path)
    ap.add_argument("--calibration", type=Path, default=None)
    args = ap.parse_args(argv)
    qca = args.calibration
    if qca is None:
        for root in ROOTS:
            if (root / SET / "Calib.qca.txt").is_file():
                qca = root / SET / "Calib.qca.txt"
                break
    for path, what in ((args.keypoints, "a keypoints.npz"), (qca, "a Qualisys Calib.qca.txt")):
        if path is None or not Path(path).is_file():
            print(f"error: {path}: not found (expected {what})", file=sys.stderr)
            raise SystemExit(2)
    cal = read_qca(qca)
    kp = load_keypoints(args.keypoints)
    X = triangulate_own(kp, cal).reshape(-1, 3)
    res = {"keypoints": str(args.keypoints), "calibration": str(qca),
           "floor": {n: held_out_floor(X, cal, kp["cameras"], noise=n)
                     for n in ("gauss", "laplace", "t3")},
           "output_error_fraction": {
               str(q): held_out_floor(X, cal, kp["cameras"], output_error=q)["ratio"]
               for q in (0.0, 0.25, 0.4, 0.5, 0.6, 0.75, 1.0)}}
    print(json.dumps(res, indent=1))
    return res


if __name__ == "__main__":
    main()
