"""The simulator's truth as a 2D detector, optionally with a real detector's failure modes
(seeded noise, gross outliers, low-confidence dropouts, left/right swaps) to exercise the filters,
and the comparison of any keypoints against that truth.

Truth: ``SESSION/ground_truth/landmarks2d.npz`` (rig/sim/synthetic_session.py): ``uv``
(F, C, M, 2) and ``visible`` (F, C, M). Occluded or out-of-image landmarks are reported missing (confidence 0).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from rig.errors import ConfigError, FileFormatError, ShapeError
from rig.formats.arrays import ArraySpec, read_npz
from rig.formats.keypoints import (
    CONFIDENCE_THRESHOLD,
    LANDMARK_NAMES,
    LIMB_GROUPS,
    N_LANDMARKS,
    Keypoints,
)


@dataclass
class TruthNoise:
    """Failure modes injected into the true landmarks. Rates are per detection (frame, camera,
    landmark) unless stated; all draws come from the generator passed in."""

    noise_px: float = 0.0
    """Standard deviation of Gaussian pixel noise per coordinate."""
    outlier_rate: float = 0.0
    """Probability of a gross error: the point jumps by ``outlier_px`` in a random direction,
    with full confidence (the detector does not know)."""
    outlier_px: float = 60.0
    """Size of a gross error, pixels."""
    dropout_rate: float = 0.0
    """Probability that a detection comes back with a confidence below the 0.4 threshold
    (uniform in [0, 0.4)) at a noisy position."""
    swap_rate: float = 0.0
    """Probability per (frame, camera) that the whole body is mirrored left/right with full
    confidence (BlazePose does this: docs/implementation-notes.md Sec. 3)."""
    confidence_range: tuple[float, float] = (1.0, 1.0)
    """Confidences of good detections, uniform in this range."""
    report_occluded: bool = False
    """Report occluded (not visible) landmarks too, as a real detector does, instead of missing."""


def truth_path(session: str | Path) -> Path:
    """``SESSION/ground_truth/landmarks2d.npz``, or ``session`` itself when it names the file."""
    path = Path(session)
    return path if path.suffix == ".npz" else path / "ground_truth" / "landmarks2d.npz"


def read_truth(session: str | Path) -> tuple[Keypoints, np.ndarray]:
    """The true landmarks of a simulated session (or of its ``landmarks2d.npz``) as keypoints
    (confidence 1 where visible, all points present) and the (F, C, M) visibility."""
    path = truth_path(session)
    if not path.is_file():
        raise FileFormatError(path, "no simulator truth (ground_truth/landmarks2d.npz); the "
                                    "truth detector needs a simulated session (studio sim session)")
    d = read_npz(path, {"cameras": ArraySpec((None,), kind="U"),
                        "frames": ArraySpec((None,), kind="iu"),
                        "uv": ArraySpec((None, None, N_LANDMARKS, 2), kind="f"),
                        "visible": ArraySpec((None, None, N_LANDMARKS), kind="b")},
                 expected="the simulator's landmarks2d.npz")
    cameras = [str(c) for c in d["cameras"]]
    uv, visible = d["uv"].astype(np.float64), d["visible"]
    if visible.shape != uv.shape[:3]:
        raise FileFormatError(path, f"expected shape {uv.shape[:3]} (as uv), got "
                                    f"{visible.shape}", field="visible")
    conf = np.all(np.isfinite(uv), axis=-1).astype(np.float64)
    try:
        return Keypoints(cameras, d["frames"], uv, conf, "truth"), visible
    except (ShapeError, ConfigError) as err:
        raise FileFormatError(path, str(err)) from None


def mirror_permutation(groups: tuple[str, ...] = tuple(LIMB_GROUPS)) -> np.ndarray:
    """(M,) landmark permutation that swaps the left and right landmarks of ``groups``."""
    perm = np.arange(N_LANDMARKS)
    for g in groups:
        for a, b in LIMB_GROUPS[g]:
            perm[a], perm[b] = b, a
    return perm


def truth_detector(session: str | Path, noise: TruthNoise | None = None,
                   rng: np.random.Generator | None = None) -> Keypoints:
    """Keypoints from the simulator's truth, degraded by ``noise`` (needs ``rng`` if any rate or
    noise level is non-zero). Same generator state -> same keypoints."""
    noise = noise or TruthNoise()
    truth, visible = read_truth(session)
    uv = truth.uv.copy()
    F, C, M = visible.shape
    inside = np.all(np.isfinite(uv), axis=-1)
    present = inside & (visible | noise.report_occluded)
    active = (noise.noise_px > 0 or noise.outlier_rate > 0 or noise.dropout_rate > 0
              or noise.swap_rate > 0 or noise.confidence_range != (1.0, 1.0))
    if not active:
        conf = present.astype(np.float64)
        uv[~present] = np.nan
        return Keypoints(truth.cameras, truth.frames, uv, conf, "truth", info={
            "detector": {"name": "truth", "noise": None}})
    if rng is None:
        raise ConfigError("truth_detector with noise needs an explicit numpy Generator (rng)")
    for name in ("outlier_rate", "dropout_rate", "swap_rate"):
        if not 0.0 <= getattr(noise, name) <= 1.0:
            raise ConfigError(f"TruthNoise.{name} must be in [0, 1]")
    lo, hi = noise.confidence_range
    conf = rng.uniform(lo, hi, (F, C, M))
    uv = uv + rng.normal(0.0, noise.noise_px, uv.shape) if noise.noise_px > 0 else uv
    # gross outliers
    jump = rng.random((F, C, M)) < noise.outlier_rate
    angle = rng.uniform(0.0, 2 * np.pi, (F, C, M))
    uv[jump] += noise.outlier_px * np.stack([np.cos(angle), np.sin(angle)], axis=-1)[jump]
    # dropouts: low confidence, still a position
    drop = rng.random((F, C, M)) < noise.dropout_rate
    conf[drop] = rng.uniform(0.0, CONFIDENCE_THRESHOLD, int(drop.sum()))
    # whole-body left/right mirror of a view
    swapped = rng.random((F, C)) < noise.swap_rate
    perm = mirror_permutation()
    f_idx, c_idx = np.nonzero(swapped)
    uv[f_idx, c_idx] = uv[f_idx, c_idx][:, perm]
    conf[f_idx, c_idx] = conf[f_idx, c_idx][:, perm]
    present_now = present.copy()
    present_now[f_idx, c_idx] = present[f_idx, c_idx][:, perm]
    uv[~present_now] = np.nan
    conf[~present_now] = 0.0
    info = {"detector": {"name": "truth", "noise": {
        "noise_px": noise.noise_px, "outlier_rate": noise.outlier_rate,
        "outlier_px": noise.outlier_px, "dropout_rate": noise.dropout_rate,
        "swap_rate": noise.swap_rate, "confidence_range": list(noise.confidence_range),
        "report_occluded": noise.report_occluded}},
        "injected": {"outliers": int((jump & present).sum()), "dropouts": int((drop & present).sum()),
                     "swapped_views": int(swapped.sum())}}
    return Keypoints(truth.cameras, truth.frames, uv, conf, "truth", info=info)


@dataclass
class TruthComparison:
    """Keypoints against the truth, over the landmarks the truth marks visible."""

    median_px: np.ndarray
    """(M,) median 2D error per landmark over confident detections (NaN: none)."""
    median_all_px: float
    """Median over every confident visible detection."""
    p90_px: float
    detection_rate: np.ndarray
    """(M,) fraction of visible landmarks with a confident detection."""
    overall_detection_rate: float
    count: int
    """Confident visible detections compared."""

    def table_rows(self) -> list[tuple[str, str, str]]:
        return [(LANDMARK_NAMES[m], f"{self.median_px[m]:.1f}", f"{100 * self.detection_rate[m]:.0f}%")
                for m in range(N_LANDMARKS)]

    def to_dict(self) -> dict:
        return {"median_px": dict(zip(LANDMARK_NAMES, [round(float(v), 3) for v in self.median_px])),
                "median_all_px": round(self.median_all_px, 3), "p90_px": round(self.p90_px, 3),
                "detection_rate": dict(zip(LANDMARK_NAMES,
                                           [round(float(v), 4) for v in self.detection_rate])),
                "overall_detection_rate": round(self.overall_detection_rate, 4),
                "count": self.count}


def compare_to_truth(kp: Keypoints, session: str | Path,
                     threshold: float = CONFIDENCE_THRESHOLD) -> TruthComparison:
    """Median pixel error per landmark of ``kp`` against the simulator's truth, on the frames
    and cameras both have, over visible landmarks with confidence >= ``threshold``."""
    truth, visible = read_truth(session)
    cams = [c for c in kp.cameras if c in truth.cameras]
    if not cams:
        raise ConfigError("the keypoints and the truth share no camera")
    common, ik, it = np.intersect1d(kp.frames, truth.frames, return_indices=True)
    if common.size == 0:
        raise ConfigError("the keypoints and the truth share no frame")
    ck = [kp.cameras.index(c) for c in cams]
    ct = [truth.cameras.index(c) for c in cams]
    uv = kp.uv[ik][:, ck]
    ok = kp.confident(threshold)[ik][:, ck]
    tuv = truth.uv[it][:, ct]
    vis = visible[it][:, ct] & np.all(np.isfinite(tuv), axis=-1)
    err = np.linalg.norm(uv - tuv, axis=-1)
    use = ok & vis
    med = np.array([np.median(err[..., m][use[..., m]]) if use[..., m].any() else np.nan
                    for m in range(N_LANDMARKS)])
    n_vis = vis.sum(axis=(0, 1))
    rate = np.where(n_vis > 0, use.sum(axis=(0, 1)) / np.maximum(n_vis, 1), np.nan)
    all_err = err[use]
    return TruthComparison(
        median_px=med, median_all_px=float(np.median(all_err)) if all_err.size else float("nan"),
        p90_px=float(np.percentile(all_err, 90)) if all_err.size else float("nan"),
        detection_rate=rate, overall_detection_rate=float(use.sum() / max(vis.sum(), 1)),
        count=int(use.sum()))
