"""Motion blur: how wide the subject's edge is smeared, from the neighbouring frames.

A camera integrates the scene over its exposure. Where the subject moves, its edge is smeared
over the distance it travelled while the shutter was open, and a pixel of the smear holds the
screen mixed with the subject by the fraction of the exposure the subject covered it. The
matte unmixes such pixels against the colour of the sure foreground next to them, but a smear
of strong chroma looks like sure foreground itself: one frame cannot tell a pixel 30 % covered
by a dark sleeve from a pixel of that sleeve lit by the screen's bounce light (docs/keying.md,
"Motion blur"). What tells them apart is how far the edge moved, which the neighbouring frames
say.

With ``n`` the outward normal of the frame's edge, ``f`` and ``g`` the normal components of
the optical flow from the frame to the next one and to the previous one (pixels), and ``e``
the shutter as a fraction of the frame interval, the edge during the exposure sweeps from
``(e / 2) g`` to ``(e / 2) f`` around its place at the frame's time (constant velocity on each
side of the middle), so the smear across it is

    ``W = (e / 2) (max(0, f, g) - min(0, f, g))``

wide: ``e |v . n|`` for steady motion, less where the edge turns back during the exposure.
:func:`smear_width` computes ``W`` at every pixel from the frames' own keys (the flow of their
mattes' signed distances, :func:`matte_flow`: the subject is the only thing that moves);
:func:`capture.keying.matte.solve_matte` then treats the coarse key less than ``W`` deep as
unknown, not sure foreground, and unmixes it against the most covered colour of the smear.

Shapes: H, W image rows and columns.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import TYPE_CHECKING

import cv2
import numpy as np

from rig.errors import ConfigError, ShapeError
from rig.geometry.distance_crops import signed_distance

if TYPE_CHECKING:
    from capture.keying.background import BackgroundModel
    from capture.keying.matte import KeyConfig, KeyResult


@dataclass(frozen=True)
class MotionConfig:
    """How the neighbouring frames size the motion smear."""

    shutter: float
    """Exposure time over the frame interval, in (0, 1]: ``exposure_us * 1e-6 * rate_hz``."""
    min_smear_px: float = 5.0
    """Narrower smears are left to the frame's own matte, whose band and local foreground
    colour reach a few pixels (docs/keying.md, "Motion blur": on the hard-case take 3, 4, 5,
    6 and 8 px gave mean IoU 0.9892, 0.9893, 0.9894, 0.9893 and 0.9890; at 384 px 0.9801,
    0.9800, 0.9799, 0.9794 and 0.9787)."""
    max_smear_px: float = 40.0
    """Widths are capped here: a longer flow is an occlusion or a limb that appears, not the
    motion of one edge."""
    normal_sigma_px: float = 2.0
    """Smoothing of the signed distance whose gradient gives the edge normal."""
    flow_reach_px: float = 64.0
    """The flow is computed between the mattes' signed distances clipped at this many pixels
    (:func:`matte_flow`): an edge is found again up to about this far, further than the limb
    is wide."""

    def __post_init__(self) -> None:
        if not 0 < self.shutter <= 1:
            raise ConfigError(f"the shutter must be in (0, 1] of the frame interval, got "
                              f"{self.shutter}")
        if not 0 < self.min_smear_px <= self.max_smear_px:
            raise ConfigError("need 0 < min_smear_px <= max_smear_px")
        if not self.flow_reach_px >= 1:
            raise ConfigError(f"flow_reach_px must be >= 1, got {self.flow_reach_px}")


def outward_normal(mask: np.ndarray, sigma_px: float) -> np.ndarray:
    """(H, W, 2) unit (x, y) normal pointing out of ``mask`` (H, W) bool at every pixel: the
    gradient of its smoothed signed distance (negative inside,
    :func:`rig.geometry.distance_crops.signed_distance`; zeros where that is flat)."""
    d = cv2.GaussianBlur(signed_distance(mask), (0, 0), sigma_px)
    gy, gx = np.gradient(d)
    norm = np.sqrt(gx * gx + gy * gy)
    inv = np.where(norm > 1e-3, 1.0 / np.maximum(norm, 1e-3), 0.0)
    return np.stack([gx * inv, gy * inv], axis=-1).astype(np.float32)


def matte_flow(alpha_from: np.ndarray, alpha_to: np.ndarray, reach_px: float = 64.0
               ) -> np.ndarray:
    """(H, W, 2) float32 optical flow (x, y pixels) from one soft matte (H, W) in [0, 1] to
    another: OpenCV's DIS flow between the signed distances of their 0.5 levels, clipped at
    ``reach_px`` and scaled to 8 bits. On the mattes themselves (flat 0 on the screen, flat 1
    inside) the flow finds an edge only within the limb's width: a forearm 30 px wide that
    moves 48 px has no overlap between the frames, and DIS's pyramid matched it backwards
    (tests/capture/keying/test_motion.py); the distance ramps reach ``reach_px`` either side
    of every edge."""
    dis = cv2.DISOpticalFlow.create(cv2.DISOpticalFlow_PRESET_MEDIUM)  # deterministic

    def ramp(alpha: np.ndarray) -> np.ndarray:
        sd = np.clip(signed_distance(alpha > 0.5), -reach_px, reach_px)  # +inf: no subject
        return np.round((sd + reach_px) * np.float32(127.5 / reach_px)).astype(np.uint8)

    # the stub wants an output array; None asks OpenCV to allocate it
    return np.asarray(dis.calc(ramp(alpha_from), ramp(alpha_to), None),  # type: ignore[call-overload]
                      np.float32)


def smear_width(mask: np.ndarray, alpha: np.ndarray, alpha_previous: np.ndarray | None,
                alpha_next: np.ndarray | None, motion: MotionConfig) -> np.ndarray | None:
    """(H, W) float32 smear width ``W`` (module docstring) at every pixel of a frame whose own
    key is ``mask`` (H, W) bool and ``alpha`` (H, W), from its neighbours' soft mattes (the
    frames one trigger before and after; None where missing: the other side's flow, reversed,
    stands for it). 0 where narrower than ``min_smear_px``; None when no neighbour is given or
    nothing is that wide."""
    for name, other in (("previous", alpha_previous), ("next", alpha_next)):
        if other is not None and other.shape != alpha.shape:
            raise ShapeError(f"the {name} frame's matte is {other.shape[1]}x{other.shape[0]}, "
                             f"this frame's {alpha.shape[1]}x{alpha.shape[0]}")
    if (alpha_previous is None and alpha_next is None) or not mask.any():
        return None
    from capture.keying.matte import mask_box

    # the flow and the normal where an edge can be: the three frames' subjects and the
    # distance ramps' reach round them (the subject covers a few % of a studio frame)
    union = mask.copy()
    for other in (alpha_previous, alpha_next):
        if other is not None:
            union |= other > 0.5
    box = mask_box(union, int(np.ceil(motion.flow_reach_px)) + 8)
    assert box is not None  # the mask is not empty
    h, w_img = mask.shape
    mask, alpha = mask[box], alpha[box]
    alpha_previous = alpha_previous[box] if alpha_previous is not None else None
    alpha_next = alpha_next[box] if alpha_next is not None else None
    n = outward_normal(mask, motion.normal_sigma_px)

    def normal_flow(other: np.ndarray) -> np.ndarray:
        flow = matte_flow(alpha, other, motion.flow_reach_px)
        return flow[..., 0] * n[..., 0] + flow[..., 1] * n[..., 1]

    f = normal_flow(alpha_next) if alpha_next is not None else None
    g = normal_flow(alpha_previous) if alpha_previous is not None else None
    if f is None:
        assert g is not None
        f = -g
    if g is None:
        g = -f
    zero = np.zeros_like(f)
    hi = np.maximum(np.maximum(f, g), zero)
    lo = np.minimum(np.minimum(f, g), zero)
    w = np.minimum(np.float32(0.5 * motion.shutter) * (hi - lo), np.float32(motion.max_smear_px))
    w = np.where(w >= np.float32(motion.min_smear_px), w, np.float32(0.0)).astype(np.float32)
    if not w.any():
        return None
    out = np.zeros((h, w_img), np.float32)
    out[box] = w
    return out


def key_moving(image: np.ndarray, background: BackgroundModel, own: KeyResult,
               previous: KeyResult | None, following: KeyResult | None, motion: MotionConfig,
               config: KeyConfig | None = None, *, raw_pattern: str | None = None) -> KeyResult:
    """The frame ``image`` keyed again with its motion smear measured from its own key
    ``own`` and its neighbours' (``previous``, ``following``: the frames one trigger before
    and after, keyed on their own; None where missing). ``background``, ``config`` and
    ``raw_pattern`` as for :func:`capture.keying.matte.key_frame`. Returns ``own`` where no
    smear is ``min_smear_px`` wide."""
    from capture.keying.matte import key_frame

    w = smear_width(own.mask, own.alpha, previous.alpha if previous is not None else None,
                    following.alpha if following is not None else None, motion)
    if w is None:
        return own
    return key_frame(image, background, config, raw_pattern=raw_pattern, smear=w,
                     screen_gain=own.screen_gain)


__all__ = ["MotionConfig", "key_moving", "matte_flow", "outward_normal", "smear_width"]
