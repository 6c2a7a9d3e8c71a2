"""``studio finetune``: in-the-wild domain adaptation (paper Sec. 3.4, Sec. 4).

Both networks are fine-tuned on the unlabelled frames of the target video with the training
losses restricted to the one camera that filmed them: PoseNet with the single-view keypoint loss
(weight 1e-6, no limit term), then DefNet, PoseNet frozen, with the single-view silhouette,
keypoint-graph and ARAP losses at their training weights (1k, 0.05, 1.5k); 250 iterations each
at learning rate 1e-6 and the training batch sizes (90, 50). The silhouette needs the person's
mask: without masks only PoseNet is adapted. Writes a new model folder (the old one is left
as it was) whose ``model.yaml`` records the adaptation.

**Depth prior (ours, not the paper's).** One camera's keypoint and silhouette losses leave the
subject's distance along the viewing ray free: the single-view alignment (Eqs. 4-5) places the
root where the adapted skeleton's projection fits, and a pose that shrinks or grows in the image
slides the root along the ray (measured in docs/inference.md: the global location error rose
from 58 to 243 mm on the demo's held-out take). ``w_depth`` adds ``(z - z0)^2`` (metres^2), the
change of the root's camera depth from what the model predicted for that frame before the
adaptation. 0 turns it off (the paper's adaptation).
"""

from __future__ import annotations

import dataclasses
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass

import numpy as np
import torch

from deepcap.character.subject import load_character
from deepcap.infer.inputs import MonocularInputs
from deepcap.infer.run import MIN_LANDMARKS, MonocularJob
from deepcap.layers.character_model import CharacterModel
from deepcap.networks.model import (
    SubjectModel,
    check_subject,
    crop_size,
    load_model,
    save_weights,
)
from deepcap.track.mvbl import is_closed
from deepcap.train.objectives import (
    defnet_objective,
    deformed_prediction,
    pose_prediction,
    posenet_objective,
)
from deepcap.train.trainer import make_optimizer
from rig.errors import ConfigError, StudioError
from rig.fileio import atomic_write_text
from rig.formats.yamlio import dump_yaml, load_yaml
from rig.geometry.crops import person_crop
from rig.geometry.distance_crops import distance_transform_crop
from rig.geometry.torch_ops import cameras_to_tensors


@dataclass
class FinetuneSettings:
    """The paper's adaptation schedule (Sec. 4); ``small`` scales it for a CPU."""

    posenet_iterations: int = 250
    defnet_iterations: int = 250
    learning_rate: float = 1e-6
    posenet_batch: int = 90
    defnet_batch: int = 50
    w_keypoints: float = 1e-6
    w_silhouette: float = 1000.0
    w_kpgraph: float = 0.05
    w_arap: float = 1500.0
    w_depth: float = 1.0
    """Weight of the depth prior (module docstring), metres^2; 0: the paper's adaptation."""
    seed: int = 0

    @classmethod
    def small(cls) -> FinetuneSettings:
        """A CPU-sized adaptation: 40 iterations each at batch 8 / 4, learning rate 1e-5."""
        return cls(posenet_iterations=40, defnet_iterations=40, learning_rate=1e-5,
                   posenet_batch=8, defnet_batch=4)


@dataclass
class FinetuneJob(MonocularJob):
    """``studio finetune``: the shared inputs (``output``: the new model folder) and the
    schedule, ``FinetuneJob(model, source, output, settings, camera=..., ...)``."""

    settings: FinetuneSettings


def _targets(job: FinetuneJob, size: int, min_conf: float
             ) -> tuple[dict, MonocularInputs]:
    """The target frames as tensors: image (F, 3, S, S), keypoints (F, 1, M, 2), confidence
    (F, 1, M), and with masks dt (F, 1, D, D), dt_scale / dt_offset (F, 1, 2)."""
    inputs = job.open_inputs()
    cam = inputs.camera
    imgs, kps, confs, dts, crops = [], [], [], [], []
    for i, f in enumerate(inputs.frames):
        uv, conf = inputs.keypoints_uv[i], inputs.keypoints_confidence[i]
        ok = (conf >= min_conf) & np.isfinite(uv).all(-1)
        if ok.sum() < MIN_LANDMARKS:
            continue
        try:
            image = inputs.source.read_rgb(cam.name, int(f))
            mask = inputs.mask(int(f))
        except StudioError:
            continue
        if inputs.masks is not None and (mask is None or not mask.any()):
            continue
        crop, _, _ = person_crop(image, mask, uv[ok], size, 0.1)
        imgs.append(crop)
        kps.append(np.where(ok[:, None], uv, 0.0))
        confs.append(np.where(ok, conf, 0.0))
        if mask is not None:
            dt, params = distance_transform_crop(mask)
            dts.append(dt)
            crops.append(params.to_array())
    if not imgs:
        raise ConfigError(f"{job.source}: no frame with {MIN_LANDMARKS} or more confident "
                          f"keypoints to adapt on")
    dev = torch.device(job.device)
    t = {"image": torch.from_numpy(np.stack(imgs)).permute(0, 3, 1, 2).contiguous(),
         "keypoints": torch.tensor(np.stack(kps), dtype=torch.float32)[:, None],
         "confidence": torch.tensor(np.stack(confs), dtype=torch.float32)[:, None]}
    if dts:
        c = np.stack(crops)
        t["dt"] = torch.tensor(np.stack(dts), dtype=torch.float32)[:, None]
        t["dt_scale"] = torch.tensor(c[:, 2:4], dtype=torch.float32)[:, None]
        t["dt_offset"] = torch.tensor(c[:, 2:4] * (0.5 - c[:, 0:2]) - 0.5,
                                      dtype=torch.float32)[:, None]
    return {k: v.to(dev) for k, v in t.items()}, inputs


def _root_depth(layers: CharacterModel, pred) -> torch.Tensor:
    """(B,) the root's depth in the (one) camera, metres: z of ``R_cam_world t + t_cam_world``
    for the aligned world translation t."""
    R, t = layers.cams.R_cam_world[0], layers.cams.t_cam_world[0]
    return (pred.translation @ R.T + t)[:, 2]


def finetune(job: FinetuneJob, progress: Callable[[str, int, int, float], None] | None = None
             ) -> dict:
    """Adapt the model of ``job`` to its target frames; returns the new model manifest."""
    out = job.output
    if out.resolve() == job.model.resolve():
        raise ConfigError("the fine-tuned model needs its own folder (-o), not the model's")
    if (out / "model.yaml").is_file() and not job.force:
        raise ConfigError(f"{out} already holds a model; pass --force to replace it")
    st = job.settings
    model = load_model(job.model, job.device)
    character = load_character(model.subject_folder, device=job.device)
    check_subject(model.manifest, character, job.model)
    min_conf = float(model.manifest.get("min_confidence", 0.4))
    data, inputs = _targets(job, crop_size(model.manifest), min_conf)
    cams = cameras_to_tensors([inputs.camera], dtype=torch.float32, device=job.device)
    layers = CharacterModel(character, cams, min_conf)
    front = is_closed(character.faces)
    names = list(character.skeleton.landmark_names)
    lam = torch.full((len(names),), 3.0, device=job.device)  # the late-stage weights
    batch = _sampler(data, st.seed, job.device)
    t0 = time.perf_counter()
    data["depth0"] = _depth_reference(model.posenet, layers, data)
    posenet, defnet = model.posenet, model.defnet
    stages = [("posenet", st.posenet_iterations)]
    if defnet is not None and "dt" in data:
        stages.append(("defnet", st.defnet_iterations))
    log: dict = {}
    for name, iterations in stages:
        net = posenet if name == "posenet" else defnet
        assert net is not None  # a defnet stage only with a DefNet (above)
        posenet.train(name == "posenet").requires_grad_(name == "posenet")
        if defnet is not None:
            defnet.train(name == "defnet").requires_grad_(name == "defnet")
        opt = make_optimizer(net)
        for group in opt.param_groups:
            group["lr"] = st.learning_rate
        losses: list[float] = []
        for it in range(iterations):
            b = batch(st.posenet_batch if name == "posenet" else st.defnet_batch)
            loss = (_posenet_loss(posenet, layers, b, st, lam) if name == "posenet" else
                    _defnet_loss(posenet, net, layers, b, st, front))
            if not torch.isfinite(loss):
                raise ConfigError(f"fine-tuning {name}, iteration {it}: the loss is "
                                  f"{float(loss.detach())}; the model was not changed")
            if losses and float(loss.detach()) > DIVERGED_FACTOR * max(losses[0], 1e-12):
                raise ConfigError(f"fine-tuning {name}, iteration {it}: the loss grew from "
                                  f"{losses[0]:.4g} to {float(loss.detach()):.4g} (diverged); "
                                  f"lower the learning rate ({st.learning_rate:g}); the model "
                                  f"was not changed")
            opt.zero_grad(set_to_none=True)
            loss.backward()
            opt.step()
            losses.append(float(loss.detach()))
            if progress:
                progress(name, it + 1, iterations, losses[-1])
        log[name] = _loss_log(iterations, losses)
    posenet.eval()
    if defnet is not None:
        defnet.eval()
    return _write_model(job, model, inputs, [s for s, _ in stages], log, has_masks="dt" in data,
                        frames=len(data["image"]), started=t0)


DIVERGED_FACTOR = 1e4
"""A stage whose loss grows to this many times its first has diverged: the adaptation stops
before it writes a model (a learning rate 3000 times the paper's took the small test model's
PoseNet loss from 468 to 1.7e9 in 8 iterations, its roots behind the camera)."""


def _sampler(data: dict, seed: int, device: str) -> Callable[[int], dict]:
    """``batch(size)``: ``size`` target frames drawn with replacement (one generator, seeded by
    ``seed``, for the whole adaptation), the image scaled to [0, 1], the one camera's index."""
    g = torch.Generator().manual_seed(seed)
    n = len(data["image"])
    cam0 = torch.zeros(1, dtype=torch.long, device=device)

    def batch(size: int) -> dict:
        idx = torch.randint(n, (size,), generator=g).to(device)
        b = {k: v[idx] for k, v in data.items()}
        b["image"] = b["image"].float() / 255
        b["camera"] = cam0.expand(size)
        return b

    return batch


@torch.no_grad()
def _depth_reference(posenet: torch.nn.Module, layers: CharacterModel, data: dict
                     ) -> torch.Tensor:
    """(F,) the depth prior's reference: each target frame's root depth in the camera as the
    model predicts it before the adaptation (PoseNet in eval mode, batches of 16)."""
    posenet_eval = posenet.eval()
    cam0 = torch.zeros(1, dtype=torch.long, device=data["image"].device)
    z0 = []
    for i in range(0, len(data["image"]), 16):
        img = data["image"][i:i + 16].float() / 255
        theta, alpha = posenet_eval(img)
        k = len(img)
        z0.append(_root_depth(layers, pose_prediction(
            layers, theta, alpha, cam0.expand(k), data["keypoints"][i:i + 16],
            data["confidence"][i:i + 16])))
    return torch.cat(z0)


def _posenet_loss(posenet: torch.nn.Module, layers: CharacterModel, b: dict,
                  st: FinetuneSettings, lam: torch.Tensor) -> torch.Tensor:
    """PoseNet's adaptation loss of batch ``b``: the single-view keypoint loss (no limit term)
    plus the depth prior (module docstring) where ``st.w_depth`` is not 0."""
    theta, alpha = posenet(b["image"])
    pred = pose_prediction(layers, theta, alpha, b["camera"], b["keypoints"], b["confidence"])
    loss, _ = posenet_objective(layers, pred, b["keypoints"], b["confidence"], lam,
                                st.w_keypoints, 0.0)
    if st.w_depth:
        loss = loss + st.w_depth * (_root_depth(layers, pred) - b["depth0"]).square().mean()
    return loss


def _defnet_loss(posenet: torch.nn.Module, defnet: torch.nn.Module, layers: CharacterModel,
                 b: dict, st: FinetuneSettings, front: bool) -> torch.Tensor:
    """DefNet's adaptation loss of batch ``b``, PoseNet frozen: the single-view silhouette,
    keypoint-graph and ARAP terms at ``st``'s weights."""
    with torch.no_grad():
        theta, alpha = posenet(b["image"])
        pred = pose_prediction(layers, theta, alpha, b["camera"], b["keypoints"],
                               b["confidence"])
    A, T = defnet(b["image"])
    views = torch.ones(len(A), 1, dtype=torch.bool, device=A.device)
    loss, _ = defnet_objective(layers, deformed_prediction(layers, pred, A, T), A, T,
                               b["keypoints"], b["confidence"], b["dt"], b["dt_scale"],
                               b["dt_offset"], views, st.w_silhouette, st.w_kpgraph, st.w_arap,
                               front)
    return loss


def _loss_log(iterations: int, losses: list[float]) -> dict:
    """A stage's record in ``model.yaml``: its iterations and the first, last and mean of the
    first and last 10 losses (None without an iteration)."""
    return {"iterations": iterations, "loss_first": losses[0] if losses else None,
            "loss_last": losses[-1] if losses else None,
            "loss_mean_first_10": float(np.mean(losses[:10])) if losses else None,
            "loss_mean_last_10": float(np.mean(losses[-10:])) if losses else None}


def _write_model(job: FinetuneJob, model: SubjectModel, inputs: MonocularInputs,
                 networks: list[str], log: dict, *, has_masks: bool, frames: int,
                 started: float) -> dict:
    """The new model folder: the original's config and subject, the adapted weights, and its
    ``model.yaml`` with the ``finetuned`` record (``started``: ``time.perf_counter()`` when the
    adaptation began); returns that manifest."""
    out = job.output
    out.mkdir(parents=True, exist_ok=True)
    for f in ("config.yaml",):
        shutil.copyfile(job.model / f, out / f)
    if (out / "subject").resolve() != model.subject_folder.resolve():
        shutil.rmtree(out / "subject", ignore_errors=True)
        shutil.copytree(model.subject_folder, out / "subject")
    save_weights(out / "posenet.safetensors", model.posenet)
    if model.defnet is not None:
        save_weights(out / "defnet.safetensors", model.defnet)
    manifest = load_yaml(job.model / "model.yaml")
    manifest["finetuned"] = {
        "from": str(job.model.resolve()), "source": str(job.source.resolve()),
        "camera": inputs.camera.name, "frames": int(frames),
        "masks": inputs.masks_folder is not None, "settings": dataclasses.asdict(job.settings),
        "networks": networks, "log": log, "seconds": round(time.perf_counter() - started, 1),
        "note": None if has_masks else "no masks: DefNet was not adapted"}
    atomic_write_text(out / "model.yaml", dump_yaml(manifest))
    return manifest
