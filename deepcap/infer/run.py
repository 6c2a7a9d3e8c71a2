"""``studio infer``: a subject model on one camera's frames (paper Sec. 3, deployment).

Per frame: the person's crop (mask and keypoints, ``rig.geometry.crops``), PoseNet then DefNet
(batched), the deformed template, and the single-view global alignment (Eqs. 4-5 with the input
camera's keypoints alone); then the 5-frame Gaussian smoothing of Sec. 5 (switchable).

Result folder (``studio-result/1``, docs/inference.md)::

    RESULT/result.yaml    manifest: model, source, camera (calibrated or assumed), frames,
                          skipped frames with the reason, settings, counts
    RESULT/result.npz     frames (F,), vertices (F, N, 3) float32 (the template's topology),
                          joints (F, J, 3), landmarks (F, M, 3), theta (F, D),
                          root_rotation_cam (F, 3) (Euler angles of PoseNet's root), translation (F, 3),
                          node_rotations, node_translations (F, K, 3) (DefNet; zeros without),
                          crops (F, 5), keypoint_confidence (F,), landmarks_used (F,),
                          near_singular (F,) bool, faces (T, 3); world coordinates of the
                          calibration (camera coordinates with an assumed camera)
    RESULT/inputs/        keypoints and masks the command made (when it made them)
    RESULT/.chunks/       per-batch partial results while running; a rerun continues after them
"""

from __future__ import annotations

import hashlib
import json
import shutil
from collections.abc import Callable
from dataclasses import KW_ONLY, dataclass
from pathlib import Path

import numpy as np
import torch

from deepcap.character.subject import load_character
from deepcap.infer.inputs import MonocularInputs, open_inputs
from deepcap.infer.smoothing import KERNEL_FRAMES, smooth_sequence
from deepcap.layers.character_model import CharacterModel
from deepcap.networks.model import SubjectModel, check_subject, crop_size, load_model
from deepcap.train.objectives import deformed_prediction, pose_prediction
from rig.errors import ConfigError, StudioError
from rig.fileio import atomic_path, atomic_write_text
from rig.formats.arrays import read_npz
from rig.formats.yamlio import dump_yaml
from rig.geometry.crops import person_crop
from rig.geometry.torch_ops import cameras_to_tensors

RESULT_FORMAT = "studio-result/1"
MIN_LANDMARKS = 4
"""Frames with fewer confident keypoints are skipped (the crop and the alignment need them)."""


@dataclass
class MonocularJob:
    """What ``studio infer`` and ``studio finetune`` share: a model folder, one camera's frames
    and what comes with them (:func:`deepcap.infer.inputs.open_inputs`), the folder to write.
    Everything after ``output`` is a keyword."""

    model: Path
    source: Path
    output: Path
    _: KW_ONLY
    camera: str | None = None
    calibration: Path | None = None
    fov_deg: float | None = None
    """Horizontal field of view of an uncalibrated camera (default 60 degrees)."""
    masks: Path | None = None
    key: bool = False
    """Key a green screen with ``studio key`` to make the masks."""
    keypoints: Path | None = None
    frames: tuple[int | None, int | None] = (None, None)
    device: str = "cpu"
    force: bool = False
    """Replace what ``output`` holds."""

    def open_inputs(self) -> MonocularInputs:
        """The frames, camera, keypoints and masks of ``source``; those the command makes
        (keypoints, keyed masks) are written under ``output``."""
        return open_inputs(self.source, self.output, camera=self.camera,
                           calibration=self.calibration, fov_deg=self.fov_deg,
                           keypoints=self.keypoints, masks=self.masks, key=self.key,
                           frames=self.frames)


@dataclass(kw_only=True)
class InferJob(MonocularJob):
    """``studio infer``: the shared inputs and how to run the networks."""

    batch_size: int = 16
    smooth: bool = True
    use_defnet: bool = True
    """False: PoseNet only (the skinned template), for the paper's PoseNet-only comparison."""


def _settings(job: InferJob, model: SubjectModel, inputs: MonocularInputs) -> dict:
    h = hashlib.sha256()
    for f in sorted(job.model.glob("*.safetensors")):
        h.update(f.read_bytes())
    return {"format": RESULT_FORMAT, "model_sha256": h.hexdigest(),
            "source": str(job.source.resolve()), "camera": inputs.camera.name,
            "frames": [int(inputs.frames[0]), int(inputs.frames[-1]), len(inputs.frames)],
            "keypoints": str(inputs.keypoints_file), "masks": str(inputs.masks_folder),
            "batch": int(job.batch_size), "smooth": bool(job.smooth),
            "K": inputs.camera.K.round(6).tolist(), "defnet": bool(job.use_defnet and
                                                                   model.defnet is not None)}


def run_inference(job: InferJob, progress: Callable[[int, int], None] | None = None,
                  model: SubjectModel | None = None) -> dict:
    """Infer every frame of ``job`` and write the result folder; returns the manifest.

    ``model``: the networks of ``job.model`` already loaded (and possibly wrapped, as the
    benchmark's mean-pose baseline does); default: loaded from ``job.model``."""
    out = job.output
    if (out / "result.yaml").is_file() and not job.force:
        raise ConfigError(f"{out} already holds a result; pass --force to replace it")
    model = model or load_model(job.model, job.device)
    if job.force:
        shutil.rmtree(out / "inputs", ignore_errors=True)  # made for another run: remade
    character = load_character(model.subject_folder, device=job.device)
    check_subject(model.manifest, character, job.model)
    inputs = job.open_inputs()
    cams = cameras_to_tensors([inputs.camera], dtype=torch.float32, device=job.device)
    layers = CharacterModel(character, cams, float(model.manifest.get("min_confidence", 0.4)))
    size = crop_size(model.manifest)
    settings = _settings(job, model, inputs)
    chunks = out / ".chunks"
    if job.force and (out / "result.yaml").is_file():
        (out / "result.yaml").unlink()
    out.mkdir(parents=True, exist_ok=True)
    sfile = chunks / "settings.json"
    if chunks.is_dir() and (not sfile.is_file() or json.loads(sfile.read_text()) != settings):
        shutil.rmtree(chunks)  # another run's partial results
    chunks.mkdir(exist_ok=True)
    atomic_write_text(sfile, json.dumps(settings))
    use_def = job.use_defnet and model.defnet is not None
    frames = inputs.frames
    skipped: list[list] = []
    B = max(1, job.batch_size)
    n_batches = (len(frames) + B - 1) // B
    if progress:
        progress(0, len(frames))
    for bi in range(n_batches):
        path = chunks / f"chunk_{bi:06d}.npz"
        sel = frames[bi * B:(bi + 1) * B]
        if path.is_file():
            part = read_npz(path)
            skipped += json.loads(str(part["skipped"]))
        else:
            part, sk = _infer_batch(model, layers, inputs, sel, bi * B, size, use_def,
                                    job.device)
            skipped += sk
            with atomic_path(path) as tmp, open(tmp, "wb") as fh:
                np.savez(fh, **part,  # type: ignore[arg-type]  # the stub: allow_pickle
                         skipped=np.array(json.dumps(sk)))
        if progress:
            progress(min(len(frames), (bi + 1) * B), len(frames))
    parts = [read_npz(chunks / f"chunk_{bi:06d}.npz") for bi in range(n_batches)]
    keys = [k for k in parts[0] if k != "skipped"]
    arrays = {k: np.concatenate([p[k] for p in parts]) for k in keys}
    if len(arrays["frames"]) == 0:
        raise ConfigError(f"{job.source}: no frame could be processed ({len(skipped)} skipped; "
                          f"first: frame {skipped[0][0]}: {skipped[0][1]})")
    if job.smooth:
        for k in ("vertices", "joints", "landmarks", "translation"):
            arrays[k] = smooth_sequence(arrays[k], arrays["frames"])
    arrays["faces"] = character.faces.cpu().numpy().astype(np.int64)
    with atomic_path(out / "result.npz") as tmp, open(tmp, "wb") as fh:
        np.savez(fh, **arrays)  # type: ignore[arg-type]  # the stub: allow_pickle
    cam = inputs.camera
    manifest = {
        "format": RESULT_FORMAT, "model": str(job.model.resolve()),
        "subject": model.manifest["subject"]["name"],
        "source": str(job.source.resolve()), "camera": {
            "name": cam.name, "calibrated": inputs.camera_known,
            "image_size": list(cam.image_size), "K": cam.K.tolist(), "dist": cam.dist.tolist(),
            "R_cam_world": cam.R_cam_world.tolist(), "t_cam_world": cam.t_cam_world.tolist(),
            "note": None if inputs.camera_known else (
                f"no calibration: a pinhole with {job.fov_deg or 60.0} degrees horizontal field "
                f"of view at the origin; metric scale and placement follow from that guess")},
        "networks": "posenet + defnet" if use_def else "posenet",
        "min_confidence": layers.min_confidence,
        "frames": {"processed": int(len(arrays["frames"])), "skipped": len(skipped),
                   "first": int(arrays["frames"][0]), "last": int(arrays["frames"][-1])},
        "skipped": skipped,
        "smoothing": {"gaussian_kernel_frames": KERNEL_FRAMES} if job.smooth else None,
        "inputs": {"keypoints": str(Path(inputs.keypoints_file).resolve()),
                   "masks": None if inputs.masks_folder is None
                   else str(Path(inputs.masks_folder).resolve())},
        "counts": {"vertices": character.n_vertices, "joints": character.n_joints,
                   "nodes": character.n_nodes},
        "joints": list(character.skeleton.joint_names),
        "landmarks": list(character.skeleton.landmark_names),
        "arrays": "result.npz",
    }
    atomic_write_text(out / "result.yaml", dump_yaml(manifest))
    shutil.rmtree(chunks, ignore_errors=True)
    return manifest


@torch.no_grad()
def _infer_batch(model: SubjectModel, layers: CharacterModel, inputs: MonocularInputs,
                 frames: np.ndarray, offset: int, size: int, use_def: bool, device: str
                 ) -> tuple[dict, list]:
    cam = inputs.camera
    min_conf = layers.min_confidence
    imgs, kps, confs, crops, done, skipped = [], [], [], [], [], []
    for i, f in enumerate(frames):
        f = int(f)
        uv, conf = inputs.keypoints_uv[offset + i], inputs.keypoints_confidence[offset + i]
        ok = (conf >= min_conf) & np.isfinite(uv).all(-1)
        if ok.sum() < MIN_LANDMARKS:
            skipped.append([f, f"{int(ok.sum())} confident keypoints (needs {MIN_LANDMARKS})"])
            continue
        try:
            image = inputs.source.read_rgb(cam.name, f)
            mask = inputs.mask(f)
        except StudioError as err:
            skipped.append([f, f"unreadable: {err}"])
            continue
        if image.shape[:2] != (cam.height, cam.width):
            skipped.append([f, f"image is {image.shape[1]}x{image.shape[0]}, the camera "
                               f"{cam.width}x{cam.height}"])
            continue
        if mask is not None and not mask.any():
            skipped.append([f, "empty mask"])
            continue
        crop, _, row = person_crop(image, mask, uv[ok], size, 0.1)
        imgs.append(crop)
        kps.append(np.where(ok[:, None], uv, 0.0))
        confs.append(np.where(ok, conf, 0.0))
        crops.append(row)
        done.append(f)
    if not done:
        return _empty(layers), skipped
    dev = torch.device(device)
    x = torch.from_numpy(np.stack(imgs)).to(dev).permute(0, 3, 1, 2).float() / 255
    kp = torch.tensor(np.stack(kps), dtype=torch.float32, device=dev)[:, None]  # (B, 1, M, 2)
    cf = torch.tensor(np.stack(confs), dtype=torch.float32, device=dev)[:, None]
    theta, alpha = model.posenet(x)
    cam_index = torch.zeros(len(done), dtype=torch.long, device=dev)
    pred = pose_prediction(layers, theta, alpha, cam_index, kp, cf)
    A = T = None
    if use_def:
        assert model.defnet is not None  # use_def: the model has a DefNet (run_inference)
        A, T = model.defnet(x)
    d = deformed_prediction(layers, pred, A, T)
    K = layers.character.n_nodes
    zeros = torch.zeros(len(done), K, 3, device=dev)
    c = np.stack(confs)
    return {
        "frames": np.array(done, np.int64),
        "vertices": d.vertices.cpu().numpy().astype(np.float32),
        "joints": pred.world_joints().cpu().double().numpy(),
        "landmarks": pred.landmarks.cpu().double().numpy(),
        "theta": theta.cpu().double().numpy(),
        "root_rotation_cam": _euler(alpha).cpu().double().numpy(),
        "translation": pred.translation.cpu().double().numpy(),
        "node_rotations": (A if A is not None else zeros).cpu().double().numpy(),
        "node_translations": (T if T is not None else zeros).cpu().double().numpy(),
        "crops": np.stack(crops), "keypoint_confidence": np.where(
            c > 0, c, np.nan).__array__().astype(np.float64).mean(1, where=c > 0),
        "landmarks_used": (c > 0).sum(1).astype(np.int64),
        "near_singular": (pred.near_singular.cpu().numpy().astype(bool)
                          if pred.near_singular is not None else np.zeros(len(done), bool)),
    }, skipped


def _euler(alpha: torch.Tensor) -> torch.Tensor:
    """(B, 3) Euler angles of PoseNet's root output, matrices (B, 3, 3) or angles (B, 3)."""
    from rig.geometry.torch_ops import matrix_to_euler_xyz

    return matrix_to_euler_xyz(alpha) if alpha.dim() == 3 else alpha


def _empty(layers: CharacterModel) -> dict:
    ch = layers.character
    N, J, M, D, K = ch.n_vertices, ch.n_joints, len(ch.skeleton.landmark_names), ch.n_dofs, \
        ch.n_nodes
    return {"frames": np.zeros(0, np.int64), "vertices": np.zeros((0, N, 3), np.float32),
            "joints": np.zeros((0, J, 3)), "landmarks": np.zeros((0, M, 3)),
            "theta": np.zeros((0, D)), "root_rotation_cam": np.zeros((0, 3)),
            "translation": np.zeros((0, 3)), "node_rotations": np.zeros((0, K, 3)),
            "node_translations": np.zeros((0, K, 3)), "crops": np.zeros((0, 5)),
            "keypoint_confidence": np.zeros(0), "landmarks_used": np.zeros(0, np.int64),
            "near_singular": np.zeros(0, bool)}
