"""Validation of PoseNet (and DefNet) on held-out samples during training (paper Sec. 5
metrics).

Each held-out sample (a camera at a frame) goes through the networks as at deployment: its crop
alone, the translation from the global alignment with the input camera's keypoints only (the
monocular result). Reported:

- against the multi-view evidence (always): the landmarks' reprojection error in every camera
  (median and mean px over confident detections) and the silhouette overlap with every camera's
  keyed mask, AMVIoU / SVIoU / RVIoU (%), for PoseNet alone and with DefNet. The overlap uses
  the multi-view aligned translation, as the paper's IoU uses the true one: it scores the shape,
  not the monocular depth;
- against a truth (``motion.npz`` with ``frames`` and ``joints``, when the user passes one):
  GLE, MPJPE after Procrustes, 3DPCK and AUC (``deepcap.evaluate.metrics.pose_metrics``),
  after rescaling the bones to the true lengths as ``studio eval`` does (paper Sec. 5).
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import torch

from deepcap.data.loader import DatasetReader, StudioTrainingDataset
from deepcap.evaluate.bones import rescale_bones
from deepcap.evaluate.metrics import mask_iou, pose_metrics
from deepcap.evaluate.silhouettes import crop_coverage, crop_masks, iou_summary
from deepcap.layers.character_model import CharacterModel
from deepcap.losses.keypoints import reprojection_residuals
from deepcap.networks.regressors import DefNet, PoseNet
from deepcap.train.objectives import deformed_prediction, pose_prediction


@dataclass
class ValidationResult:
    metrics: dict[str, float]
    overlay: np.ndarray | None = None
    """(3, H, W) float image: the first sample's crop with the predicted silhouette (red) and
    the keyed mask (green) blended in."""
    per_sample: dict[str, np.ndarray] = field(default_factory=dict)


def monocular_confidence(confidence: torch.Tensor, camera: torch.Tensor) -> torch.Tensor:
    """(B, C, M) confidences with every camera but each sample's input camera zeroed."""
    keep = torch.zeros_like(confidence)
    idx = torch.arange(len(camera), device=camera.device)
    keep[idx, camera] = confidence[idx, camera]
    return keep


def evenly(ids: np.ndarray, n: int) -> np.ndarray:
    """At most ``n`` of ``ids`` spread evenly."""
    if len(ids) <= n:
        return ids
    return ids[np.linspace(0, len(ids) - 1, n).round().astype(int)]


@torch.no_grad()
def validate(model: CharacterModel, posenet: PoseNet, defnet: DefNet | None,
             dataset: StudioTrainingDataset, samples: np.ndarray, *, truth: dict | None = None,
             batch_size: int = 8, front_only: bool = False) -> ValidationResult:
    """Metrics of the networks on dataset samples ``samples`` (module docstring).

    ``truth``: {"frames": (F,), "joints": (F, J, 3)} world joints of the true poses, or None.
    """
    reader: DatasetReader = dataset.reader
    dev = model.cams.device
    was = posenet.training, defnet.training if defnet is not None else False
    posenet.eval()
    if defnet is not None:
        defnet.eval()
    errs, joints, frames, ious, ious_pose, cams_in = [], [], [], [], [], []
    overlay = None
    row_of = {int(f): i for i, f in enumerate(reader.frames)}
    for s in range(0, len(samples), batch_size):
        items = [dataset[int(i)] for i in samples[s:s + batch_size]]
        b = {k: torch.stack([it[k] for it in items]).to(dev) for k in
             ("image", "camera", "keypoints", "confidence", "frame")}
        theta, alpha = posenet(b["image"])
        mono = pose_prediction(model, theta, alpha, b["camera"], b["keypoints"],
                               monocular_confidence(b["confidence"], b["camera"]))
        multi = pose_prediction(model, theta, alpha, b["camera"], b["keypoints"],
                                b["confidence"])
        r = reprojection_residuals(mono.landmarks, model.cams, b["keypoints"])  # (B, C, M, 2)
        ok = (b["confidence"] >= model.min_confidence) & torch.isfinite(r).all(-1)
        errs.append(r.norm(dim=-1)[ok].cpu().numpy())
        joints.append(mono.world_joints().cpu().double().numpy())
        frames.append(b["frame"].cpu().numpy())
        cams_in.append(b["camera"].cpu().numpy())
        rows = [row_of[int(f)] for f in b["frame"].cpu()]
        mk = [crop_masks(reader, r_) for r_ in rows]
        masks = np.stack([m[0] for m in mk])
        crops = np.stack([m[1] for m in mk])
        valid = np.stack([m[2] for m in mk])
        V0 = deformed_prediction(model, multi, None, None).vertices
        cov0 = crop_coverage(V0, model.character.faces, model.cams, crops, masks.shape[-1],
                             front_only)
        ious_pose.append(_iou(cov0, masks, valid))
        cov = cov0
        if defnet is not None:
            A, T = defnet(b["image"])
            V = deformed_prediction(model, multi, A, T).vertices
            cov = crop_coverage(V, model.character.faces, model.cams, crops, masks.shape[-1],
                                front_only)
            ious.append(_iou(cov, masks, valid))
        if overlay is None:
            c0 = int(b["camera"][0])
            overlay = _overlay(b["image"][0].cpu().numpy(), cov[0, c0], masks[0, c0])
    posenet.train(was[0])
    if defnet is not None:
        defnet.train(was[1])
    e = np.concatenate(errs) if errs else np.zeros(0)
    cam_arr = np.concatenate(cams_in)
    metrics: dict[str, float] = {
        "samples": float(len(samples)),
        "keypoint_error_px_median": float(np.median(e)) if e.size else float("nan"),
        "keypoint_error_px_mean": float(e.mean()) if e.size else float("nan")}
    for k, v in iou_summary(np.concatenate(ious_pose), cam_arr).items():
        metrics[f"{k}_posenet"] = v
    if ious:
        metrics.update(iou_summary(np.concatenate(ious), cam_arr))
    J = np.concatenate(joints)
    F = np.concatenate(frames)
    if truth is not None:
        pos = {int(f): i for i, f in enumerate(truth["frames"])}
        keep = [i for i, f in enumerate(F) if int(f) in pos]
        if keep:
            gt = truth["joints"][[pos[int(F[i])] for i in keep]]
            names = model.character.skeleton.joint_names
            m = pose_metrics(rescale_bones(J[keep], gt, names), gt, names)  # as studio eval
            metrics.update({k: m[k] for k in ("GLE_mm", "MPJPE_mm", "3DPCK", "AUC")})
    return ValidationResult(metrics, overlay, {"frames": F, "cameras": cam_arr, "joints": J})


def _iou(cover: np.ndarray, masks: np.ndarray, valid: np.ndarray) -> np.ndarray:
    return np.where(valid, mask_iou(cover, masks), np.nan)


def _overlay(image: np.ndarray, cover: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(3, S, S): the crop, the predicted silhouette in red and the keyed mask in green."""
    out = 0.6 * image.copy()
    out[0] += 0.4 * cover
    out[1] += 0.4 * mask
    return np.clip(out, 0, 1).astype(np.float32)
