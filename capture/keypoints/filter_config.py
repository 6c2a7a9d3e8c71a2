"""The settings of the keypoint filters (:class:`FilterConfig`) and what they did
(:class:`FilterReport`); the steps are described in :mod:`capture.keypoints.filtering`."""

from __future__ import annotations

from dataclasses import asdict, dataclass, field
from typing import Literal

from rig.formats.keypoints import CONFIDENCE_THRESHOLD


@dataclass
class FilterConfig:
    """Settings of :func:`filter_keypoints`."""

    threshold: float = CONFIDENCE_THRESHOLD
    """Confidences below this count as missing (paper Eq. 2)."""
    temporal: Literal["savgol", "butterworth", "none"] = "savgol"
    """Zero-phase temporal filter of the 2D tracks."""
    savgol_window_frames: int = 11
    """Savitzky-Golay window (odd), frames. At 50 Hz, 11 frames (0.22 s) behaves like a 6 Hz
    Butterworth; 21 smeared fast wrists of the simulated dance (3.4 -> 6 px
    median) while 11 brought them to 1.7 px (docs/keypoints.md)."""
    savgol_order: int = 3
    """Savitzky-Golay polynomial order."""
    butterworth_cutoff_hz: float = 6.0
    """Butterworth cut-off frequency."""
    butterworth_order: int = 4
    """Butterworth order (forward-backward doubles the attenuation)."""
    frame_rate_hz: float | None = None
    """Frame rate of the trigger indices; needed by the Butterworth filter."""
    temporal_outlier_frac: float = 0.05
    """A sample further than this fraction of the person's size in that camera (median diagonal
    of the landmarks' bounding box) from the running median of its track is an outlier and
    becomes a gap before the filter (0: off)."""
    temporal_outlier_window_frames: int = 7
    """Window of that running median, frames (odd)."""
    max_gap_frames: int = 5
    """Gaps of a track up to this many frames are interpolated; longer ones split the track."""
    multiview: bool = True
    """Use the calibration (swap fixing, down-weighting, filling); needs a rig."""
    fix_swaps: bool = True
    """Try left/right swaps of the limb groups per camera and keep what the other views agree
    with."""
    downweight: bool = True
    """Judge each detection by its agreement with the other views (``mismatch``)."""
    mismatch: Literal["residual", "cauchy"] = "residual"
    """``residual``: a detection is missing when its distance to the other views' point, less
    its camera's constant offset, exceeds ``residual_sigmas`` times the detector's noise
    (estimated per landmark from the same residuals); confidences are kept. ``cauchy``: every
    confidence is multiplied by ``1 / (1 + (r / s)^2)`` and what falls below the threshold is
    missing (drops far more of a detector whose confidences sit near 0.65 than of one near 1)."""
    residual_sigmas: float = 5.0
    """Residual test: the bound in noise standard deviations (per coordinate). For Gaussian
    noise the residual's length exceeds 5 sigma with probability exp(-12.5) = 4e-6."""
    residual_floor_frac: float = 0.005
    """Residual test: the bound is at least this fraction of the image's larger side (5 px at
    1024 px), so that a near-noiseless detector does not reject sub-pixel disagreements."""
    camera_offset_rounds: int = 8
    """Rounds of (of the cameras with the largest median residual vectors, the one whose taking
    it as its constant offset lowers the median residual most does; triangulate again) at most. A miscalibrated camera shifts all its points
    alike; that is reported (``FilterReport.camera_offsets_px``), not taken for detection
    errors (0: off)."""
    camera_offset_min_px: float = 0.5
    """The offset rounds stop when no camera's median residual is this large."""
    fill_gaps: bool = True
    """Fill missing detections by reprojecting the triangulated landmark."""
    consistency_scale_frac: float = 0.03
    """Cauchy scale s of the multi-view residuals as a fraction of the image's larger side
    (31 px at 1024 px)."""
    swap_ratio: float = 0.5
    """A swap is kept when its mean residual is below this fraction of the unswapped one..."""
    swap_margin_frac: float = 0.01
    """...and lower by at least this fraction of the image's larger side (10 px at 1024 px)."""
    swap_min_views: int = 3
    """Other views a landmark needs before its left/right labels are judged (with two, one
    wrong view can outvote the right one)."""
    swap_temporal: bool = True
    """Also test each camera's left/right labels against the previous frames' triangulated
    landmarks, frame by frame (:func:`capture.keypoints.limb_swaps.temporal_swaps`): with views
    split two against two the other views have no majority, the subject's last pose has."""
    swap_rounds: int = 16
    """Rounds of (fix the most contradicted view's swap, triangulate again) at most."""
    irls_iterations: int = 6
    """Reweighting iterations of the robust triangulation."""
    fill_min_views: int = 3
    """Confident views a landmark needs to be filled into the others."""
    fill_confidence: float = 0.5
    """Confidence given to reprojected fills (above the threshold, below real detections)."""
    chunk_frames: int = 1024
    """Frames processed at once by the multi-view steps (memory)."""


@dataclass
class FilterReport:
    """What the filters did (counts of detections)."""

    below_threshold: int = 0
    swaps: dict[str, int] = field(default_factory=dict)
    """Swapped (frame, camera) groups per limb group."""
    swaps_per_camera: dict[str, int] = field(default_factory=dict)
    swaps_temporal: int = 0
    """(frame, camera) views swapped by the test against the previous frames."""
    downweighted_to_missing: int = 0
    """Detections the other views contradicted (made missing)."""
    downweighted_per_camera: dict[str, int] = field(default_factory=dict)
    camera_offsets_px: dict[str, list[float]] = field(default_factory=dict)
    """Per camera the constant (du, dv) by which its detections sit off the other views' points
    (the first chunk's estimate): a calibration error, which the refinement from the subject
    fixes; the residual test and the fills allow for it."""
    noise_px: list[float] = field(default_factory=list)
    """Per landmark the detector's estimated noise (standard deviation per coordinate) of the
    residual test (first chunk)."""
    temporal_outliers: int = 0
    reprojected: int = 0
    interpolated: int = 0
    smoothed_tracks: int = 0

    def to_dict(self) -> dict:
        return asdict(self)
