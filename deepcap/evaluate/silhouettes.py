"""Silhouette overlap of a predicted mesh with the keyed masks, per view (paper Sec. 5):
AMVIoU is the mean over all views, SVIoU over the input view, RVIoU over the other views."""

from __future__ import annotations

import numpy as np
import torch
from torch import Tensor

from deepcap.data.loader import DatasetReader, crop_affine_of
from deepcap.evaluate.metrics import mask_iou
from deepcap.layers.visibility import coverage_mask
from deepcap.losses.silhouette import project_to_dt
from rig.geometry.torch_ops import CameraTensors


def crop_masks(reader: DatasetReader, frame_row: int) -> tuple[np.ndarray, np.ndarray,
                                                                np.ndarray]:
    """Every camera's stored input-crop mask of a frame: masks (C, S, S) bool, crops (C, 5)
    ``[x0, y0, scale_x, scale_y, size]``, valid (C,) bool (the camera has a sample)."""
    C, S = len(reader.camera_names), reader.input_size
    masks = np.zeros((C, S, S), bool)
    crops = np.zeros((C, 5))
    valid = reader.table[frame_row] >= 0
    for c in np.flatnonzero(valid):
        a = reader.read(int(reader.table[frame_row, c]), ("mask", "input_crop"))
        masks[c] = a["mask"] > 127
        crops[c] = a["input_crop"]
    return masks, crops, valid


@torch.no_grad()
def crop_coverage(vertices: Tensor, faces: Tensor, cams: CameraTensors, crops: np.ndarray,
                  size: int, front_only: bool = False) -> np.ndarray:
    """(B, C, S, S) bool silhouettes of world ``vertices`` (B, N, 3) in every view's crop
    (``crops`` (B, C, 5) rows, S = ``size``)."""
    sc, of = crop_affine_of(crops)  # (B, C, 2) each
    scale = torch.as_tensor(sc, dtype=vertices.dtype, device=vertices.device)
    offset = torch.as_tensor(of, dtype=vertices.dtype, device=vertices.device)
    uv = project_to_dt(vertices, cams, scale, offset)  # (B, C, N, 2)
    return coverage_mask(uv, faces, (size, size), front_only=front_only).cpu().numpy()


@torch.no_grad()
def view_ious(vertices: Tensor, faces: Tensor, cams: CameraTensors, masks: np.ndarray,
              crops: np.ndarray, valid: np.ndarray, front_only: bool = False) -> np.ndarray:
    """IoU of the mesh silhouette with each view's mask in that view's crop.

    Args:
        vertices: (B, N, 3) world vertices; faces: (T, 3).
        cams: (C,) cameras; masks: (B, C, S, S) bool; crops: (B, C, 5) crop rows; valid: (B, C).
    Returns:
        (B, C) IoU, NaN where not valid.
    """
    cover = crop_coverage(vertices, faces, cams, crops, masks.shape[-1], front_only)
    return np.where(valid, mask_iou(cover, masks), np.nan)


def iou_summary(iou: np.ndarray, input_camera: np.ndarray) -> dict[str, float]:
    """AMVIoU, SVIoU and RVIoU (%) of (B, C) per-view IoUs with input cameras (B,)."""
    B, C = iou.shape
    is_input = np.zeros((B, C), bool)
    is_input[np.arange(B), input_camera] = True
    return {"AMVIoU": float(np.nanmean(iou) * 100),
            "SVIoU": float(np.nanmean(np.where(is_input, iou, np.nan)) * 100),
            "RVIoU": float(np.nanmean(np.where(~is_input, iou, np.nan)) * 100) if C > 1
            else float("nan")}
