"""The chroma key of :mod:`capture.keying.matte` in torch: batched, on the GPU where there is one.

:class:`TorchKeyer` holds one camera's background (or a batch of cameras') on a device and
keys batches of frames with the same steps as :func:`capture.keying.matte.solve_matte`, but
on whole images instead of the subject's box and band: Gaussian filters are separable
convolutions with OpenCV's kernels and reflect-101 borders, binary and grey morphology are
max-pools (borders never erode or dilate, as OpenCV's defaults), so the soft matte agrees with
the numpy path to float rounding wherever the numpy path solved it. The connected-component
clean-up has no torch counterpart; :meth:`TorchKeyer.masks` runs it with OpenCV on the CPU
inside each frame's box.

Shapes: B frames, H, W image rows and columns.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import cv2
import numpy as np
import torch
import torch.nn.functional as F

from capture.keying.background import BackgroundModel
from capture.keying.matte import (
    AGGREGATE_KERNEL,
    BALANCE_PX,
    CROSS_KERNEL,
    PLATE_NEFF,
    KeyConfig,
    clean_mask,
    context_margin,
    lowres_factor,
    screen_gains,
    unmix_coverage,
)
from capture.keying.sensor import channel_weights, tone_to_linear_lut
from rig.errors import ShapeError


def _gauss_kernel(sigma: float, device, dtype) -> torch.Tensor:
    radius = max(1, int(np.ceil(4 * sigma)))
    k = cv2.getGaussianKernel(2 * radius + 1, sigma, cv2.CV_32F).reshape(-1)
    return torch.as_tensor(k, device=device, dtype=dtype)


def gaussian(x: torch.Tensor, sigma: float) -> torch.Tensor:
    """Separable Gaussian of (B, C, H, W), 4 sigma radius, reflect-101 borders (as
    :func:`capture.keying.matte.gaussian`)."""
    k = _gauss_kernel(sigma, x.device, x.dtype)
    r = (k.numel() - 1) // 2
    b, c, h, w = x.shape
    n = b * c
    # one group per plane: much faster on the CPU than planes as a batch
    y = x.reshape(1, n, h, w)
    y = F.conv2d(F.pad(y, (r, r, 0, 0), mode="reflect"), k.view(1, 1, 1, -1).expand(n, 1, 1, -1),
                 groups=n)
    y = F.conv2d(F.pad(y, (0, 0, r, r), mode="reflect"), k.view(1, 1, -1, 1).expand(n, 1, -1, 1),
                 groups=n)
    return y.reshape(b, c, h, w)


def _max_square(x: torch.Tensor, radius: int) -> torch.Tensor:
    """(B, H, W) max over (2r+1)^2 squares, separably; the border never contributes."""
    k = 2 * radius + 1
    y = F.max_pool2d(x[:, None], (1, k), stride=1, padding=(0, radius))
    return F.max_pool2d(y, (k, 1), stride=1, padding=(radius, 0))[:, 0]


def dilate(mask: torch.Tensor, radius: int) -> torch.Tensor:
    """Binary (or grey) dilation of (B, H, W) by a (2r+1)^2 square."""
    if radius <= 0:
        return mask
    if mask.dtype == torch.bool:
        return _max_square(mask.to(torch.float16 if mask.is_cuda else torch.float32),
                           radius) > 0.5
    return _max_square(mask, radius)


def erode(mask: torch.Tensor, radius: int) -> torch.Tensor:
    """Binary (or grey) erosion of (B, H, W) by a (2r+1)^2 square."""
    if radius <= 0:
        return mask
    if mask.dtype == torch.bool:
        return ~dilate(~mask, radius)
    return -_max_square(-mask, radius)


def normalized_convolution(values: torch.Tensor, weight: torch.Tensor, sigma: float
                           ) -> tuple[torch.Tensor, torch.Tensor]:
    """(B, C, H, W) weighted Gaussian average over ``weight`` (B, H, W) and the smoothed
    weight (B, H, W)."""
    w = weight.to(values.dtype)[:, None]
    den = gaussian(w, sigma)
    num = gaussian(values * w, sigma)
    inv = torch.where(den > 1e-6, 1.0 / den.clamp_min(1e-6), torch.zeros_like(den))
    return num * inv, den[:, 0]


def chroma_distance(lin: torch.Tensor, bg: torch.Tensor, eps: float) -> torch.Tensor:
    """(B, H, W) chroma distance of linear (B, 3, H, W) to the background (B|1, 3, H, W)."""
    g_b = bg[:, 1].clamp_min(1e-6)
    q1 = lin[:, 0] - bg[:, 0] / g_b * lin[:, 1]
    q2 = lin[:, 2] - bg[:, 2] / g_b * lin[:, 1]
    return torch.sqrt(q1 * q1 + q2 * q2) / (lin.sum(dim=1) + eps)


def plate_corrected_distance(d: torch.Tensor, lin: torch.Tensor, bg: torch.Tensor,
                             noise: torch.Tensor, config: KeyConfig,
                             bright_test: torch.Tensor) -> torch.Tensor:
    """(B, H, W) the chroma distance ``d`` (B, H, W) corrected by the plate test of
    :func:`capture.keying.matte.plate_corrected_distance` (lin (B, 3, H, W), bg
    (B|1, 3, H, W), noise (B|1, 2), bright_test (B|1,) bool: the background is a plate)."""
    cfg = config
    gain = noise[:, 0].view(-1, 1, 1, 1)
    floor2 = (noise[:, 1] ** 2).view(-1, 1, 1, 1)
    p = F.avg_pool2d(F.pad(lin, (1, 1, 1, 1), mode="reflect"), 3, stride=1)
    bg = F.avg_pool2d(F.pad(bg, (1, 1, 1, 1), mode="reflect"), 3, stride=1)
    s = (p * bg).sum(dim=1) / ((bg * bg).sum(dim=1) + 1e-12)
    sb = s[:, None] * bg
    r = p - sb
    var = (gain * p.clamp_min(0) + floor2) / PLATE_NEFF + (cfg.plate_rel_error * sb) ** 2
    D = torch.sqrt((r * r / var).sum(dim=1))
    bright = (s > cfg.plate_bright) & bright_test.view(-1, 1, 1)
    fg = erode((D > cfg.plate_fg_sigma) | bright, cfg.plate_erode_px)
    shadow = erode((D < cfg.plate_bg_sigma) & ~bright, cfg.plate_erode_px)
    out = torch.where(fg, d.clamp_min(cfg.chroma_fg * 1.001), d)
    return torch.where(shadow & ~fg, torch.zeros_like(out), out)


def _aggregate(x: torch.Tensor, kernel: np.ndarray = AGGREGATE_KERNEL) -> torch.Tensor:
    """3x3 correlation of (B, H, W) with ``kernel``, reflect-101 borders (cv2.filter2D)."""
    k = torch.as_tensor(kernel, device=x.device, dtype=x.dtype)
    b, h, w = x.shape
    y = F.pad(x[None], (1, 1, 1, 1), mode="reflect")
    return F.conv2d(y, k.view(1, 1, 3, 3).expand(b, 1, 3, 3), groups=b)[0]


def solve_matte(lin: torch.Tensor, bg: torch.Tensor, d: torch.Tensor, weights: torch.Tensor,
                noise: torch.Tensor, config: KeyConfig) -> torch.Tensor:
    """(B, H, W) soft matte; the steps of :func:`capture.keying.matte.solve_matte`.

    Args:
        lin: (B, 3, H, W) linear frames. bg: (B|1, 3, H, W) backgrounds. d: (B, H, W) chroma
        distance. weights: (B|1, 3, H, W) channel weights. noise: (B|1, 2) (gain, floor).
    """
    cfg = config
    gain = noise[:, 0].view(-1, 1, 1, 1)
    floor2 = (noise[:, 1] ** 2).view(-1, 1, 1, 1)
    coarse = d > cfg.chroma_key
    bg_core = ~dilate(coarse, cfg.bg_clear_px) & (d < cfg.chroma_bg)
    ratio = (lin * bg).sum(dim=1) / ((bg * bg).sum(dim=1) + 1e-12)
    s, s_w = normalized_convolution(ratio[:, None], bg_core, cfg.shadow_sigma_px)
    s = torch.where(s_w > 1e-3, s[:, 0], torch.ones_like(s_w))
    sb = s[:, None] * bg
    resid = lin - sb
    z2 = torch.where(weights >= 1.0, resid * resid / (gain * sb + floor2),
                     torch.zeros_like(resid)).sum(dim=1)
    outer = coarse & ~erode(coarse, cfg.peel_px)
    agrees = outer & (z2 < cfg.peel_sigma ** 2)
    for _ in range(cfg.peel_px):
        coarse = coarse & ~(coarse & ~erode(coarse, 1) & agrees)
    fg_core = erode(coarse, cfg.core_erode_px) & (d > cfg.chroma_fg)
    band = dilate(coarse, cfg.band_px) & ~erode(coarse, cfg.band_px) & ~fg_core \
        & ~(bg_core & ~coarse)
    alpha = coarse.to(lin.dtype)
    f_near, w_near = normalized_convolution(lin, fg_core, cfg.fg_sigma_px)
    f_far, w_far = normalized_convolution(lin, fg_core, cfg.fg_far_sigma_px)
    near = w_near > 0.02
    fg_col = torch.where(near[:, None], f_near, f_far)
    contrast = fg_col - sb
    wt = weights / (gain * (fg_col.abs() + sb) * 0.5 + floor2)
    wc, wsb = wt * contrast, wt * sb
    den, cb, bb, cr, br = (_aggregate((x * y).sum(dim=1)) for x, y in (
        (wc, contrast), (wc, sb), (wsb, sb), (wc, resid), (wsb, resid)))
    c = torch.sqrt((resid * resid).sum(dim=1))
    c_in, c_out = dilate(c, 1), erode(c, 1)
    a = unmix_coverage(den.double(), cb.double(), bb.double(), cr.double(), br.double(),
                       cfg.brightness_prior).clamp(0.0, 1.0).to(lin.dtype)
    has_fg = near | (w_far > 1e-3)
    ramp = ((d - cfg.chroma_bg) / (cfg.chroma_fg - cfg.chroma_bg)).clamp(0.0, 1.0)
    a = torch.where(has_fg & (den > cfg.min_contrast ** 2), a, ramp)
    a_step = (c / c_in.clamp_min(1e-6)).clamp(0.0, 1.0)
    step = (c_out < cfg.step_ratio * c) & (a >= cfg.step_min_alpha)
    a = torch.where(step, torch.maximum(a, a_step), a)
    nonbg = (z2 > cfg.peel_sigma ** 2).to(lin.dtype)
    votes = _aggregate(nonbg, CROSS_KERNEL)
    miss = resid - a[:, None] * contrast
    chi2 = (miss * miss / (gain * (fg_col.abs() + sb) * 0.5 + floor2)).sum(dim=1)
    lum = torch.as_tensor([0.2126, 0.7152, 0.0722], device=lin.device, dtype=lin.dtype)
    lum = lum.view(1, 3, 1, 1)
    dark = (lin * lum).sum(dim=1) < cfg.bounce_dark_ratio * torch.minimum(
        (fg_col * lum).sum(dim=1), (sb * lum).sum(dim=1))
    off = (chi2 > cfg.offline_sigma ** 2) & ((nonbg > 0) | (votes >= 3)) \
        & (dark | (c_out < cfg.step_ratio * c))
    a = torch.where(off, torch.ones_like(a), a)
    alpha = torch.where(band, a, alpha)
    return torch.where(fg_core, torch.ones_like(alpha), alpha)


def _fit(gains: torch.Tensor, bg: torch.Tensor) -> torch.Tensor:
    """``gains`` (B, 3, 1, 1) as they are, or a field (B, 3, hb, wb) resized to ``bg``'s
    (.., 3, H, W) size (bilinear, as :func:`capture.keying.matte.gain_image`)."""
    if gains.shape[-2:] == (1, 1):
        return gains
    return F.interpolate(gains, size=tuple(bg.shape[-2:]), mode="bilinear",
                         align_corners=False)


@dataclass
class TorchKeyResult:
    """A keyed batch."""

    alpha: torch.Tensor
    """(B, H, W) soft matte on the keyer's device (0 outside each frame's box)."""
    chroma: torch.Tensor
    """(B, H, W) chroma distance."""
    boxes: list[tuple[slice, slice] | None]
    """Per frame, the rows and columns worth keying (None: nothing found)."""


class TorchKeyer:
    """Keys batches of frames of one or several cameras on a torch device.

    Args:
        backgrounds: one :class:`BackgroundModel` (every frame of a batch from that camera) or
            B of them (frame b of each batch from camera b).
        config: key parameters.
        device: torch device (``"cuda"`` for the GPU).
        dtype: float32 (float16 loses the noise model's small variances).
    """

    def __init__(self, backgrounds: BackgroundModel | Sequence[BackgroundModel],
                 config: KeyConfig | None = None, device: str | torch.device = "cpu",
                 dtype: torch.dtype = torch.float32) -> None:
        self.config = config or KeyConfig()
        models = [backgrounds] if isinstance(backgrounds, BackgroundModel) else list(backgrounds)
        if not models:
            raise ShapeError("TorchKeyer needs at least one background model")
        sizes = {m.linear.shape for m in models}
        if len(sizes) != 1:
            raise ShapeError(f"background models differ in size: {sorted(sizes)}")
        self.device = torch.device(device)
        self.dtype = dtype
        self.shape = models[0].linear.shape[:2]
        h, w = self.shape
        self.factor = lowres_factor(h, w)

        def as_t(a: np.ndarray) -> torch.Tensor:
            return torch.as_tensor(np.array(a), device=self.device, dtype=dtype)

        self.models = models
        self.bg = as_t(np.stack([m.linear.transpose(2, 0, 1) for m in models]))
        self.bg_low = F.avg_pool2d(self.bg, self.factor) if self.factor > 1 else self.bg
        self.noise = as_t(np.array([m.noise for m in models], np.float64))
        self.plates = torch.as_tensor([m.source == "plates" for m in models], device=device)
        self.weights = as_t(np.stack([channel_weights((h, w), m.cfa,
                                                      self.config.interpolated_weight)
                                      .transpose(2, 0, 1) for m in models]))
        lut = tone_to_linear_lut(self.config.tone, float(self.config.gamma), 8)
        self.lut = as_t(lut)

    def linearize(self, frames: torch.Tensor) -> torch.Tensor:
        """(B, H, W, 3) uint8 RGB -> (B, 3, H, W) linear."""
        return self.lut[frames.long()].permute(0, 3, 1, 2)

    def gains(self, frames: torch.Tensor) -> torch.Tensor | None:
        """(B, 3, 1, 1) per frame the scale of its background model to the frame's screen
        (:func:`capture.keying.matte.screen_gains`, on the CPU from the frames' block means;
        1 where it finds none), (B, 3, hb, wb) when a frame's tint changes across its screen
        (the field at block resolution), or None: ``config.balance`` off or no frame needs
        one."""
        if not self.config.balance:
            return None
        b, h, w, _ = frames.shape
        f = max(1, min(h, w) // BALANCE_PX)
        small = frames.permute(0, 3, 1, 2).to(self.dtype)
        if f > 1:
            small = torch.round(F.avg_pool2d(small[..., :h // f * f, :w // f * f], f))
        lin = self.linearize(small.clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1))
        lin_np = lin.permute(0, 2, 3, 1).float().cpu().numpy()
        found = []
        for i in range(b):
            m = self.models[i if len(self.models) > 1 else 0]
            found.append(screen_gains(lin_np[i], m.lowres(f), m.noise, self.config, f))
        if all(g is None for g in found):
            return None
        hb, wb = (1, 1) if all(g is None or g.ndim == 1 for g in found) else lin_np.shape[1:3]
        out = np.ones((b, hb, wb, 3), np.float32)
        for i, g in enumerate(found):
            if g is not None:
                out[i] = g
        return torch.as_tensor(out, device=self.device, dtype=self.dtype).permute(0, 3, 1, 2)

    def _boxes(self, frames: torch.Tensor, gains: torch.Tensor | None = None
               ) -> tuple[torch.Tensor, list]:
        """Per frame the box of :func:`capture.keying.matte.locate_subject`, as a (B, H, W)
        mask and as slices."""
        b, h, w, _ = frames.shape
        f = self.factor
        if f > 1:
            small = F.avg_pool2d(frames.permute(0, 3, 1, 2).to(self.dtype), f)
            small = torch.round(small).clamp(0, 255).to(torch.uint8).permute(0, 2, 3, 1)
        else:
            small = frames
        lin = self.linearize(small)
        bg_low = self.bg_low if gains is None else self.bg_low * _fit(gains, self.bg_low)
        d = chroma_distance(lin, bg_low, self.config.eps)
        if self.config.plate_test:  # block means: the noise variance over f * f pixels
            noise = self.noise / torch.as_tensor([f * f, f], device=self.device,
                                                 dtype=self.noise.dtype)
            d = plate_corrected_distance(d, lin, bg_low, noise, self.config, self.plates)
        hit = d > self.config.chroma_key
        rows, cols = hit.any(dim=2).cpu().numpy(), hit.any(dim=1).cpu().numpy()
        margin = context_margin(self.config) + f
        inside = torch.zeros((b, h, w), dtype=torch.bool, device=self.device)
        boxes: list[tuple[slice, slice] | None] = []
        for i in range(b):
            ys, xs = np.flatnonzero(rows[i]), np.flatnonzero(cols[i])
            if ys.size == 0:
                boxes.append(None)
                continue
            box = (slice(max(0, ys[0] * f - margin), min(h, (ys[-1] + 1) * f + margin)),
                   slice(max(0, xs[0] * f - margin), min(w, (xs[-1] + 1) * f + margin)))
            inside[i, box[0], box[1]] = True
            boxes.append(box)
        return inside, boxes

    @torch.no_grad()
    def key(self, frames: torch.Tensor | np.ndarray) -> TorchKeyResult:
        """Soft mattes of (B, H, W, 3) uint8 RGB frames (numpy or torch)."""
        frames = torch.as_tensor(frames, device=self.device)
        if frames.ndim == 3:
            frames = frames[None]
        if frames.ndim != 4 or frames.shape[-1] != 3 or tuple(frames.shape[1:3]) != self.shape:
            raise ShapeError(f"frames must be (B, {self.shape[0]}, {self.shape[1]}, 3) uint8, "
                             f"got {tuple(frames.shape)}")
        if frames.dtype != torch.uint8:
            raise ShapeError(f"frames must be uint8, got {frames.dtype}")
        n = self.bg.shape[0]
        if n not in (1, frames.shape[0]):
            raise ShapeError(f"{n} background models for a batch of {frames.shape[0]} frames")
        gains = self.gains(frames)
        bg = self.bg if gains is None else self.bg * _fit(gains, self.bg)
        inside, boxes = self._boxes(frames, gains)
        lin = self.linearize(frames)
        d = chroma_distance(lin, bg, self.config.eps)
        if self.config.plate_test:
            d = plate_corrected_distance(d, lin, bg, self.noise, self.config, self.plates)
        alpha = solve_matte(lin, bg, d, self.weights, self.noise, self.config)
        alpha = torch.where(inside, alpha, torch.zeros_like(alpha))
        return TorchKeyResult(alpha=alpha, chroma=d, boxes=boxes)

    def masks(self, result: TorchKeyResult) -> np.ndarray:
        """(B, H, W) bool cleaned-up masks (OpenCV on the CPU, inside each box)."""
        alpha = result.alpha.float().cpu().numpy()
        d = result.chroma.float().cpu().numpy()
        h, w = self.shape
        out = np.zeros(alpha.shape, bool)
        for i, box in enumerate(result.boxes):
            if box is None:
                continue
            ys, xs = box
            out[i, ys, xs] = clean_mask(alpha[i, ys, xs], d[i, ys, xs], self.config,
                                        image_area=h * w)
        return out


__all__ = ["TorchKeyResult", "TorchKeyer", "chroma_distance", "gaussian",
           "plate_corrected_distance", "solve_matte"]
