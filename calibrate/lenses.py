"""Lenses calibrated before the extrinsic solve, and how they enter it.

A :class:`Lens` is one camera's intrinsics (fx, fy, cx, cy and the OpenCV distortion of the
suite's lens model) found before the joint solve: from the camera's own intrinsic take
(:mod:`calibrate.intrinsics`, with the take's covariance and quality figures) or read from a
previous calibration (``studio calibrate --intrinsics FILE``). The joint solve
(:func:`calibrate.pipeline.calibrate_detections`) then either holds it (``held``: the
intrinsics are fixed, the lens's numbers come out unchanged) or uses it as a Gaussian prior
(``prior``: mean the lens, inverse covariance the take's information matrix, so the
extrinsic take's corners can still move it where they say more than the take did). A lens
read from a file has no covariance and is always held.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from rig.errors import ConfigError, FileFormatError, StudioError

LENS_MODES = ("held", "prior")


@dataclass
class Lens:
    """One camera's lens, calibrated before the extrinsic solve."""

    camera: str
    image_size: tuple[int, int]
    """(width, height) px of the images it was calibrated on."""
    intrinsics: np.ndarray
    """(4 + D,) fx, fy, cx, cy (px, pixel centres at integer coordinates) and D OpenCV
    distortion coefficients (k1 k2 p1 p2 k3 ...)."""
    source: str
    """Where it came from, for people: the take's video or folder, or the calibration file."""
    kind: str = "file"
    """``take`` (its own intrinsic take) or ``file`` (a previous calibration)."""
    information: np.ndarray | None = None
    """(4 + D, 4 + D) inverse covariance of ``intrinsics`` from the take's solve (``None`` for
    a file's lens)."""
    quality: Any = None
    """The take's :class:`calibrate.quality.CameraQuality` (views, RMS, coverage, mrcal's
    projection uncertainty); ``None`` for a file's lens."""
    sigma_px: float = float("nan")
    """The take's corner noise (robust, per coordinate, px)."""
    warnings: list[str] = field(default_factory=list)

    @property
    def fx(self) -> float:
        return float(self.intrinsics[0])

    @property
    def fy(self) -> float:
        return float(self.intrinsics[1])

    def stddev(self) -> np.ndarray | None:
        """(4 + D,) standard deviations of the take's intrinsics, or ``None``."""
        if self.information is None:
            return None
        free = np.diag(self.information) > 0
        out = np.full(len(self.intrinsics), np.nan)
        try:
            cov = np.linalg.inv(self.information[np.ix_(free, free)])
        except np.linalg.LinAlgError:
            return out
        out[free] = np.sqrt(np.maximum(np.diag(cov), 0.0))
        return out


def read_lenses(path: str | Path, n_dist: int) -> dict[str, Lens]:
    """The lenses of a previous calibration (``calibration.yaml``, or any file
    :func:`rig.formats.registry.read_rig` reads), for a solve with ``n_dist`` distortion
    coefficients. A file with fewer coefficients is padded with zeros (the same lens); more
    are refused unless the extra ones are zero. Raises :class:`FileFormatError` naming the file
    and the camera for a lens the suite's model cannot hold (skew, a non-OpenCV model)."""
    from rig.formats.registry import read_rig

    path = Path(path)
    rig = read_rig(path)
    out: dict[str, Lens] = {}
    for cam in rig.cameras:
        if not cam.is_opencv:
            raise FileFormatError(path, f"lens model {cam.model!r} is not OpenCV's; --intrinsics "
                                        f"takes OpenCV lenses (K and dist)", camera=cam.name)
        K = np.asarray(cam.K, dtype=np.float64)
        if K[0, 1] != 0 or K[1, 0] != 0 or K[2, 0] != 0 or K[2, 1] != 0 or K[2, 2] != 1:
            raise FileFormatError(path, f"K {K.tolist()} has skew or is not normalised; the "
                                        f"suite's lens model has none", camera=cam.name,
                                  field="K")
        d = np.asarray(cam.dist, dtype=np.float64).reshape(-1)
        if d.size > n_dist and np.any(d[n_dist:] != 0):
            raise FileFormatError(
                path, f"{d.size} distortion coefficients, of which the lens model of this solve "
                      f"holds {n_dist}; pass the matching --model (opencv4 4, opencv5 5, "
                      f"rational 8, thin-prism 12)", camera=cam.name, field="dist")
        dist = np.zeros(n_dist)
        dist[: min(n_dist, d.size)] = d[: min(n_dist, d.size)]
        intr = np.concatenate([[K[0, 0], K[1, 1], K[0, 2], K[1, 2]], dist])
        if not np.all(np.isfinite(intr)) or intr[0] <= 0 or intr[1] <= 0:
            raise FileFormatError(path, f"the lens is not finite or has a focal length <= 0 "
                                        f"(fx {intr[0]}, fy {intr[1]})", camera=cam.name)
        out[cam.name] = Lens(cam.name, (int(cam.image_size[0]), int(cam.image_size[1])), intr,
                             str(path))
    if not out:
        raise FileFormatError(path, "no cameras")
    return out


def merge_lenses(takes: dict[str, Lens], files: dict[str, Lens]) -> dict[str, Lens]:
    """The lenses of the intrinsic takes and of a file together; a camera in both is an error
    (which one is meant?)."""
    both = [c for c in takes if c in files]
    if both:
        raise ConfigError(f"camera(s) {', '.join(both)} have both an intrinsic take "
                          f"({takes[both[0]].source}) and a lens in {files[both[0]].source}; "
                          f"give each camera one of them")
    return {**files, **takes}


def lenses_by_index(lenses: dict[str, Lens], cameras: list[str],
                    image_sizes: list[tuple[int, int]], n_dist: int) -> dict[int, Lens]:
    """camera index -> lens, checked against the capture: every lens names one of its cameras,
    has its image size and the solve's number of distortion coefficients."""
    index = {c: i for i, c in enumerate(cameras)}
    unknown = [c for c in lenses if c not in index]
    if unknown:
        src = lenses[unknown[0]].source
        raise StudioError(f"{src}: a lens for camera(s) {', '.join(unknown)}, which the capture "
                          f"does not have (it has {', '.join(cameras)})")
    out = {}
    for name, lens in lenses.items():
        c = index[name]
        if tuple(lens.image_size) != tuple(image_sizes[c]):
            w, h = lens.image_size
            W, H = image_sizes[c]
            raise StudioError(f"{lens.source}: camera {name!r}: the lens was calibrated on "
                              f"{w}x{h} images, the capture's are {W}x{H}")
        if len(lens.intrinsics) != 4 + n_dist:
            raise StudioError(f"{lens.source}: camera {name!r}: the lens has "
                              f"{len(lens.intrinsics) - 4} distortion coefficients, the solve "
                              f"{n_dist}")
        out[c] = lens
    return out


def lens_bundle_options(held: dict[int, Lens], mode: str) -> dict[str, Any]:
    """The :class:`calibrate.bundle.BundleConfig` fields that hold ``held``'s lenses or make
    them priors (``mode``, :data:`LENS_MODES`)."""
    if mode not in LENS_MODES:
        raise ConfigError(f"lens mode must be one of {', '.join(LENS_MODES)}, got {mode!r}")
    if not held:
        return {}
    prior = tuple((c, lens.intrinsics.copy(), lens.information.copy())
                  for c, lens in sorted(held.items())
                  if mode == "prior" and lens.information is not None)
    with_prior = {c for c, _m, _i in prior}
    return {"fixed_intrinsics_cameras": tuple(sorted(c for c in held if c not in with_prior)),
            "intrinsics_prior": prior}
