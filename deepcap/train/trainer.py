"""The training run: PoseNet's stages, then DefNet with PoseNet frozen (paper Sec. 4), on one
process or many (torch DistributedDataParallel under torchrun), resumable exactly.

The loop is short on purpose; what it calls lives elsewhere: the schedule
(``deepcap.train.schedule``), the samples of each step (``sampling``), the losses
(``objectives``), checkpoints (``checkpoint``), validation (``validate``) and the model folder
(``deepcap.networks.model``). Output folder (docs/training.md)::

    MODEL/model.yaml, posenet.safetensors, defnet.safetensors, config.yaml, subject/
    MODEL/checkpoints/step_<next step>.safetensors     the newest ``keep_checkpoints``
    MODEL/logs/train_log.jsonl                         every step's losses, lr, phase
    MODEL/logs/validation.jsonl                        every validation pass
    MODEL/logs/events.out.tfevents.*                   TensorBoard
"""

from __future__ import annotations

import dataclasses
import json
import math
import os
import shutil
import time
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Literal

import numpy as np
import torch
from torch.utils.data import DataLoader

from deepcap.character.subject import load_character
from deepcap.data.loader import DatasetReader, StudioTrainingDataset, augment_batch
from deepcap.layers.character_model import CharacterModel
from deepcap.networks.model import MODEL_FORMAT, save_weights, subject_record
from deepcap.networks.regressors import DefNet, PoseNet
from deepcap.track.mvbl import is_closed
from deepcap.track.run import cameras_from_dataset, open_training_set
from deepcap.train.checkpoint import (
    checkpoint_path,
    list_checkpoints,
    load_checkpoint,
    prune_checkpoints,
    save_checkpoint,
)
from deepcap.train.config import TrainConfig
from deepcap.train.initial_pose import initial_pose_bias
from deepcap.train.objectives import (
    defnet_objective,
    deformed_prediction,
    pose_prediction,
    posenet_objective,
)
from deepcap.train.sampling import BatchPlan, PlanSampler
from deepcap.train.schedule import Phase, landmark_weights, limit_weight, make_phases
from deepcap.train.validate import evenly, validate
from rig.errors import ConfigError, StudioError
from rig.fileio import atomic_write_text, sha256_file
from rig.formats.arrays import ArraySpec, read_npz
from rig.formats.yamlio import dump_yaml

VOLATILE = ("workers", "log_every", "image_every", "validation_every", "checkpoint_every",
            "keep_checkpoints", "validation_samples")
"""Config fields that do not change the trained weights: a resumed run may change them."""


class TrainingDiverged(StudioError):
    """A loss or gradient became NaN or infinite; the last good checkpoint is kept."""


@dataclass
class TrainJob:
    """What to train, from what, and where."""

    dataset: Path
    output: Path
    config: TrainConfig
    stage: Literal["posenet", "defnet", "all"] = "all"
    device: str = "cpu"
    resume: bool = False
    force: bool = False
    """Start over: delete the output folder's checkpoints, logs and weights first."""
    subject: Path | None = None
    """Subject folder; default the dataset's copy (DATASET/subject)."""
    truth: Path | None = None
    """A ``motion.npz`` of true poses, for validation metrics only."""
    progress: bool = True
    stop_after: int | None = None
    """Stop (as if interrupted) once this many global steps are done: for tests and for
    splitting a long run into sessions."""


@dataclass
class Dist:
    """This process's place in a distributed run (torchrun's environment variables)."""

    rank: int = 0
    world: int = 1
    local_rank: int = 0

    @property
    def main(self) -> bool:
        return self.rank == 0

    @classmethod
    def from_env(cls, device: str) -> Dist:
        world = int(os.environ.get("WORLD_SIZE", "1"))
        if world <= 1:
            return cls()
        import torch.distributed as dist

        if not dist.is_initialized():
            dist.init_process_group("nccl" if device.startswith("cuda") else "gloo")
        return cls(dist.get_rank(), dist.get_world_size(),
                   int(os.environ.get("LOCAL_RANK", "0")))

    def barrier(self) -> None:
        if self.world > 1:
            import torch.distributed as dist

            dist.barrier()

    def mean(self, values: dict[str, torch.Tensor]) -> dict[str, float]:
        """The values averaged over the processes (the global batch's means, for the log)."""
        t = torch.stack([v.detach().to(torch.float64) for v in values.values()])
        if self.world > 1:
            import torch.distributed as dist

            dist.all_reduce(t)
            t = t / self.world
        return dict(zip(values, t.tolist()))

    def all_finite(self, x: torch.Tensor) -> bool:
        ok = torch.isfinite(x).all().to(torch.float32).reshape(1)
        if self.world > 1:
            import torch.distributed as dist

            dist.all_reduce(ok, op=dist.ReduceOp.MIN)
        return bool(ok.item() > 0)


def _sha256(path: Path) -> str:
    return sha256_file(path) if path.is_file() else ""


def camera_mask(reader: DatasetReader, cfg: TrainConfig) -> np.ndarray | None:
    """(C,) bool: the cameras of ``cfg.train_cameras`` (None: every camera)."""
    if cfg.train_cameras is None:
        return None
    unknown = [c for c in cfg.train_cameras if c not in reader.camera_names]
    if unknown:
        raise ConfigError(f"train_cameras: {', '.join(unknown)} not a camera of the dataset "
                          f"({', '.join(reader.camera_names)})")
    return np.isin(np.asarray(reader.camera_names), cfg.train_cameras)


def split_samples(reader: DatasetReader, cfg: TrainConfig) -> tuple[np.ndarray, np.ndarray]:
    """Training and held-out sample numbers: the last ``validation_fraction`` of the frames, or
    every sample of ``validation_camera``, are held out. Of the rest, training keeps the
    samples of ``train_cameras`` and the first ``frame_fraction`` of the frames (Table 3's
    ablations)."""
    ids = np.arange(len(reader))
    frame, camera = reader.index[:, 0], reader.index[:, 1]
    if cfg.validation_camera is not None:
        if cfg.validation_camera not in reader.camera_names:
            raise ConfigError(f"validation_camera {cfg.validation_camera!r} is not a camera of "
                              f"the dataset ({', '.join(reader.camera_names)})")
        held = camera == reader.camera_names.index(cfg.validation_camera)
    elif cfg.validation_fraction <= 0 or len(reader.frames) < 2:
        held = np.zeros(len(ids), bool)
    else:
        n_val = max(1, int(round(cfg.validation_fraction * len(reader.frames))))
        held = frame >= reader.frames[-n_val]
    train = ~held
    use = camera_mask(reader, cfg)
    if use is not None:
        train &= use[camera]
    if cfg.frame_fraction < 1 and train.any():
        kept = np.unique(frame[train])
        n = max(1, int(round(cfg.frame_fraction * len(kept))))
        train &= frame <= kept[n - 1]
    if not train.any():
        raise ConfigError(f"{reader.path}: no training samples left after holding out the "
                          f"validation set (train_cameras {cfg.train_cameras}, validation_camera "
                          f"{cfg.validation_camera})")
    return ids[train], ids[held]


def _settings(job: TrainJob, reader: DatasetReader, record: dict) -> dict:
    cfg = {k: v for k, v in job.config.to_dict().items() if k not in VOLATILE}
    return {"dataset_sha256": _sha256(job.dataset / "index.npy"),
            "dataset_manifest_sha256": _sha256(job.dataset / "dataset.yaml"),
            "subject_topology_sha256": record["topology_sha256"], "config": cfg}


def _read_truth(path: Path) -> dict:
    """``--truth``: a motion.npz with ``frames`` (F,) and ``joints`` (F, J, 3)."""
    return read_npz(path, {"frames": ArraySpec((None,), kind="iu"),
                           "joints": ArraySpec((None, None, 3), kind="f")},
                    expected="a motion.npz with arrays 'frames' and 'joints'")


class _Logs:
    """Rank 0's logs: JSONL files and TensorBoard."""

    def __init__(self, folder: Path, first_step: int) -> None:
        from torch.utils.tensorboard import SummaryWriter

        folder.mkdir(parents=True, exist_ok=True)
        self.steps = folder / "train_log.jsonl"
        self.val = folder / "validation.jsonl"
        for f in (self.steps, self.val):  # a resumed run drops what came after its checkpoint
            if f.is_file():
                keep = [ln for ln in f.read_text().splitlines()
                        if ln.strip() and json.loads(ln)["step"] < first_step]
                atomic_write_text(f, "".join(k + "\n" for k in keep))
        self.validated: dict[str, dict] = {}
        """Each network's last validation before ``first_step`` (a resumed run's model.yaml
        reports it as the uninterrupted run's does)."""
        if self.val.is_file():
            for ln in self.val.read_text().splitlines():
                rec = json.loads(ln)
                self.validated[rec.pop("phase").split("-")[0]] = rec
                rec.pop("step")
        self.tb = SummaryWriter(str(folder), purge_step=first_step)
        self.fh = open(self.steps, "a", encoding="utf-8")  # noqa: SIM115 - closed in close()

    def step(self, rec: dict, tb: bool) -> None:
        self.fh.write(json.dumps(rec) + "\n")
        self.fh.flush()
        if tb:
            for k, v in rec["losses"].items():
                self.tb.add_scalar(f"loss/{k}", v, rec["step"])
            self.tb.add_scalar(f"lr/{rec['network']}", rec["lr"], rec["step"])

    def validation(self, step: int, phase: str, metrics: dict, overlay) -> None:
        with open(self.val, "a", encoding="utf-8") as f:
            f.write(json.dumps({"step": step, "phase": phase, **metrics}) + "\n")
        for k, v in metrics.items():
            if math.isfinite(v):
                self.tb.add_scalar(f"val/{k}", v, step)
        if overlay is not None:
            self.tb.add_image("val/overlay_mesh_red_mask_green", overlay, step)
        self.tb.flush()

    def close(self) -> None:
        self.fh.close()
        self.tb.close()


def train(job: TrainJob, on_step: Callable[[int, int, Phase, dict], None] | None = None
          ) -> dict:
    """Run (or continue) the training of ``job``; returns the model manifest (model.yaml), or
    a partial record ``{"stopped_at": step}`` when ``job.stop_after`` stopped it.

    ``on_step(step, total, phase, losses)`` is called after every step on rank 0.
    """
    cfg = job.config
    dist = Dist.from_env(job.device)
    device = _process_device(job, dist)
    reader, subject = open_training_set(job.dataset, job.subject)
    character = load_character(subject, dtype=torch.float32, device=device)
    cams = cameras_from_dataset(reader, torch.float32, str(device))
    model = CharacterModel(character, cams, cfg.min_confidence)
    front_only = cfg.front_only if cfg.front_only is not None else is_closed(character.faces)
    record = subject_record(character, subject)
    train_ids, val_ids = split_samples(reader, cfg)
    supervising = camera_mask(reader, cfg)
    phases = make_phases(cfg, job.stage)
    uneven = sorted({f"{p.network} {p.batch_size}" for p in phases if p.batch_size % dist.world})
    if uneven:  # before any step: the paper's 90 / 50 split over 3 processes fails at DefNet
        raise ConfigError(f"the batch sizes ({', '.join(uneven)}) do not divide by the "
                          f"{dist.world} processes; pick a process count that divides each, or "
                          f"set posenet.batch_size / defnet.batch_size in --config")
    truth = _read_truth(job.truth) if job.truth is not None else None

    settings = _settings(job, reader, record)
    existing = _checkpoints_to_resume(job, dist, phases)
    torch.manual_seed(cfg.seed)
    posenet = PoseNet(character.n_dofs, cfg.posenet_network).to(device)
    defnet = DefNet(character.n_nodes, cfg.defnet_network, cfg.defnet.translation_scale_m
                    ).to(device)
    optims = {"posenet": make_optimizer(posenet), "defnet": make_optimizer(defnet)}
    nets = {"posenet": posenet, "defnet": defnet}
    next_step = phases[0].start
    if job.resume and existing:
        next_step = max(next_step, _resume(existing[-1][1], nets, optims, device, settings))
    elif phases[0].network == "defnet":
        _load_trained_posenet(job.output, posenet)
    else:  # a fresh run: PoseNet starts at the data's average pose, upright in the cameras
        theta0, alpha0 = initial_pose_bias(model, reader, train_ids, fit_iterations=(
            200 if cfg.init_pose == "fit" else 0), cameras=supervising)
        posenet.set_output_bias(theta=theta0 if cfg.init_pose == "fit" else None,
                                alpha=alpha0)

    logs = _Logs(job.output / "logs", next_step) if dist.main else None
    t0 = time.perf_counter()
    total = phases[-1].stop
    stopped = False
    last_val: dict[str, dict] = dict(logs.validated) if logs is not None else {}
    try:
        for phase in phases:
            if phase.stop <= next_step:
                continue
            stopped = _run_phase(job, dist, device, phase, max(phase.start, next_step), model,
                                 nets, optims, front_only, train_ids, val_ids, truth, settings,
                                 logs, total, last_val, on_step, supervising)
            next_step = phase.stop
            if stopped:
                break
    finally:
        if logs is not None:
            logs.close()
    if stopped:
        return {"stopped_at": job.stop_after}
    manifest: dict = {}
    if dist.main:
        trained = {p.network for p in make_phases(cfg, "all")} if job.stage == "all" else (
            {job.stage} | ({"posenet"} if job.stage == "defnet" else set()))
        manifest = _write_model(job, reader, character, subject, record, posenet,
                                defnet if "defnet" in trained else None, settings, last_val,
                                time.perf_counter() - t0, dist.world, device)
    dist.barrier()
    return manifest


def _process_device(job: TrainJob, dist: Dist) -> torch.device:
    """This process's device: its own GPU (``cuda:LOCAL_RANK``) when several processes train
    on CUDA, else ``job.device``; made the current CUDA device."""
    device = torch.device(f"cuda:{dist.local_rank}" if job.device.startswith("cuda")
                          and dist.world > 1 else job.device)
    if device.type == "cuda":
        torch.cuda.set_device(device)
    return device


def _checkpoints_to_resume(job: TrainJob, dist: Dist, phases: list[Phase]
                           ) -> list[tuple[int, Path]]:
    """The checkpoints in the output folder a run continues from (``list_checkpoints``, oldest
    first), after ``--force`` removed the last run's (rank 0; every rank waits for it); a
    :class:`ConfigError` where the folder holds a run or a model that neither ``--resume`` nor
    ``--force`` was given for."""
    out, ckdir, logdir = job.output, job.output / "checkpoints", job.output / "logs"
    existing = list_checkpoints(ckdir)
    if dist.main and job.force:
        for p in (ckdir, logdir):
            shutil.rmtree(p, ignore_errors=True)
        for f in ("model.yaml", "posenet.safetensors", "defnet.safetensors", "config.yaml"):
            (out / f).unlink(missing_ok=True)
        existing = []
    dist.barrier()
    if job.force:
        existing = []
    if (existing and not job.resume and phases[0].network == "defnet"
            and (out / "posenet.safetensors").is_file() and existing[-1][0] <= phases[0].start):
        existing = []  # a finished `--stage posenet` run: DefNet starts from its PoseNet
    if existing and not job.resume:
        raise ConfigError(f"{out} holds checkpoints of a training run; pass --resume to continue "
                          f"it or --force to start over")
    if (out / "model.yaml").is_file() and not job.resume and not job.force and (
            job.stage != "defnet"):
        raise ConfigError(f"{out} already holds a trained model; pass --force to replace it")
    return existing


def _resume(path: Path, nets: dict[str, torch.nn.Module], optims: dict[str, torch.optim.Adam],
            device: torch.device, settings: dict) -> int:
    """Load the checkpoint ``path`` into ``nets`` and ``optims``; returns the step it continues
    at. A checkpoint written with other settings is a :class:`ConfigError` naming them."""
    meta = load_checkpoint(path, nets, optims, device)
    if meta.get("settings") != settings:
        diff = _differences(meta.get("settings", {}), settings)
        raise ConfigError(f"{path}: the checkpoint was written with other settings "
                          f"({diff}); resume with the same dataset, subject and config, or "
                          f"pass --force to start over")
    return int(meta["next_step"])


def _load_trained_posenet(out: Path, posenet: torch.nn.Module) -> None:
    """``--stage defnet``: the PoseNet of an earlier ``--stage posenet`` run into ``posenet``."""
    wpath = out / "posenet.safetensors"
    if not wpath.is_file():
        raise ConfigError(f"--stage defnet needs a trained PoseNet: {wpath} not found (run "
                          f"`studio train ... --stage posenet -o {out}` first)")
    from deepcap.networks.model import _load_weights

    _load_weights(wpath, posenet)


def make_optimizer(net: torch.nn.Module) -> torch.optim.Adam:
    """Adam (paper Sec. 4), fused (one kernel over all parameters: 7x faster than the
    per-tensor loop for a ResNet-50 on a CPU); the learning rate is set per phase."""
    return torch.optim.Adam(net.parameters(), lr=1e-5, fused=True)


def _differences(a: dict, b: dict, prefix: str = "") -> str:
    out = []
    for k in sorted(set(a) | set(b)):
        if isinstance(a.get(k), dict) and isinstance(b.get(k), dict):
            d = _differences(a[k], b[k], f"{prefix}{k}.")
            if d:
                out.append(d)
        elif a.get(k) != b.get(k):
            out.append(f"{prefix}{k}: {a.get(k)!r} -> {b.get(k)!r}")
    return "; ".join(out[:3])


def _batch_to(batch: dict, device: torch.device) -> dict:
    return {k: v.to(device, non_blocking=True) for k, v in batch.items()}


def step_objective(model: CharacterModel, posenet: torch.nn.Module, net: torch.nn.Module,
                   phase: Phase, local: int, b: dict, cfg: TrainConfig, front_only: bool,
                   names: list[str], mark: Callable[[str], None] | None = None
                   ) -> tuple[torch.Tensor, dict[str, torch.Tensor]]:
    """The objective of one training step on batch ``b`` (on the device), before backward.

    ``net`` is the network being trained (PoseNet, or DefNet with ``posenet`` frozen),
    possibly DDP-wrapped; ``local`` the step within the phase. ``mark(name)`` is called after
    ``augment``, ``network``, ``layers`` and inside the DefNet objective (the training
    benchmark times the parts)."""
    image = augment_batch(b["image"], b["mask"], b["augment"])
    if mark:
        mark("augment")
    kp, conf = b["keypoints"], b["confidence"]
    if phase.network == "posenet":
        st = phase.stage
        assert st is not None
        theta, alpha = net(image)
        if mark:
            mark("network")
        pred = pose_prediction(model, theta, alpha, b["camera"], kp, conf)
        lam = landmark_weights(names, st, local, phase.iterations, device=kp.device)
        w_lim = limit_weight(st, local, phase.iterations)
        out = posenet_objective(model, pred, kp, conf, lam, st.w_keypoints, w_lim)
        if mark:
            mark("layers_losses")
        return out
    with torch.no_grad():
        theta, alpha = posenet(image)
    A, T = net(image)
    if mark:
        mark("network")
    with torch.no_grad():
        pred = pose_prediction(model, theta, alpha, b["camera"], kp, conf)
    deformed = deformed_prediction(model, pred, A, T)
    if mark:
        mark("layers")
    d = cfg.defnet
    return defnet_objective(model, deformed, A, T, kp, conf, b["dt"].to(torch.float32),
                            b["dt_scale"], b["dt_offset"], b["views"], d.w_silhouette,
                            d.w_kpgraph, d.w_arap, front_only, mark=mark,
                            data_to_model=d.data_to_model)


def _run_phase(job: TrainJob, dist: Dist, device: torch.device, phase: Phase, first: int,
               model: CharacterModel, nets: dict, optims: dict, front_only: bool,
               train_ids: np.ndarray, val_ids: np.ndarray, truth: dict | None, settings: dict,
               logs: _Logs | None, total: int, last_val: dict, on_step,
               supervising: np.ndarray | None = None) -> bool:
    """Steps ``first .. phase.stop - 1``; True when ``job.stop_after`` stopped the run."""
    cfg = job.config
    posenet, defnet = nets["posenet"], nets["defnet"]
    training = nets[phase.network]
    opt = optims[phase.network]
    for g in opt.param_groups:
        g["lr"] = phase.learning_rate
    posenet.train(phase.network == "posenet")
    posenet.requires_grad_(phase.network == "posenet")
    defnet.train(phase.network == "defnet")
    defnet.requires_grad_(phase.network == "defnet")
    net = training
    if dist.world > 1:
        from torch.nn.parallel import DistributedDataParallel as DDP

        if device.type == "cuda" and cfg_norm(cfg, phase) == "batch":
            # the same Parameter objects in SyncBatchNorm modules: the optimiser is unchanged
            training = torch.nn.SyncBatchNorm.convert_sync_batchnorm(training)
            nets[phase.network] = training
        net = DDP(training, device_ids=[device.index] if device.type == "cuda" else None)
    dataset = StudioTrainingDataset(
        job.dataset, cfg.augment, seed=cfg.seed, multiview=True,
        with_dt=phase.network == "defnet", defer_augmentation=True,
        dt_dtype=torch.float16 if device.type == "cuda" else torch.float32,
        cameras=supervising)
    plan = BatchPlan(train_ids, phase.batch_size, cfg.seed, phase.index, dist.rank, dist.world)
    # its own generator: the loader's worker seed is then not drawn from torch's global one,
    # which the checkpoints save (a resumed phase drew it after the checkpoint, not before)
    loader = DataLoader(dataset, batch_sampler=PlanSampler(plan, first - phase.start,
                                                           phase.iterations),
                        num_workers=cfg.workers, pin_memory=device.type == "cuda",
                        multiprocessing_context="spawn" if cfg.workers > 0 else None,
                        generator=torch.Generator().manual_seed(cfg.seed + phase.index))
    val_set = StudioTrainingDataset(job.dataset, None, multiview=True, with_dt=False)
    val_samples = evenly(val_ids, cfg.validation_samples)
    names = list(model.character.skeleton.landmark_names)
    params = [p for p in training.parameters() if p.requires_grad]
    t_phase = time.perf_counter()
    for local, batch in enumerate(loader, start=first - phase.start):
        step = phase.start + local
        b = _batch_to(batch, device)
        loss, terms = step_objective(model, posenet, net, phase, local, b, cfg, front_only,
                                     names)
        if not dist.all_finite(loss):
            bad = [k for k, v in terms.items() if not torch.isfinite(v)] or ["total"]
            raise TrainingDiverged(f"{phase.name} step {step}: the {', '.join(bad)} loss is "
                                   f"{float(loss.detach())}; training stopped, the last good checkpoint "
                                   f"in {job.output / 'checkpoints'} is kept (check the "
                                   f"dataset and --resume, or start over with a lower learning "
                                   f"rate: --force --config)")
        opt.zero_grad(set_to_none=True)
        loss.backward()
        gnorm = torch.nn.utils.clip_grad_norm_(params, float("inf"))
        if not dist.all_finite(gnorm):
            raise TrainingDiverged(f"{phase.name} step {step}: the gradient of the "
                                   f"{phase.network} loss is not finite; training stopped, the "
                                   f"last good checkpoint in {job.output / 'checkpoints'} is "
                                   f"kept")
        opt.step()
        done = step + 1
        means = dist.mean({"total": loss, **terms})
        if logs is not None:
            rec = {"step": step, "phase": phase.name, "network": phase.network,
                   "lr": phase.learning_rate, "loss": means["total"], "losses": means,
                   "grad_norm": float(gnorm),
                   "steps_per_s": (local + 1 - (first - phase.start))
                   / max(time.perf_counter() - t_phase, 1e-9)}
            logs.step(rec, tb=step % cfg.log_every == 0)
            if on_step is not None:
                on_step(done, total, phase, rec)
        end_of_phase = local + 1 == phase.iterations
        if len(val_samples) and logs is not None and (done % cfg.validation_every == 0
                                                      or end_of_phase):
            v = validate(model, posenet, defnet if phase.network == "defnet" else None,
                         val_set, val_samples, truth=truth, front_only=front_only)
            last_val[phase.network] = v.metrics
            logs.validation(step, phase.name, v.metrics,
                            v.overlay if done % cfg.image_every == 0 or end_of_phase else None)
        stop = job.stop_after is not None and done >= job.stop_after
        if done % cfg.checkpoint_every == 0 or end_of_phase or stop:
            if dist.main:
                save_checkpoint(checkpoint_path(job.output / "checkpoints", done),
                                {"posenet": _bare(posenet), "defnet": _bare(defnet)}, optims,
                                {"next_step": done, "phase": phase.name,
                                 "settings": settings})
                prune_checkpoints(job.output / "checkpoints", cfg.keep_checkpoints)
            dist.barrier()
        if stop:
            return True
    return False


def cfg_norm(cfg: TrainConfig, phase: Phase) -> str:
    return (cfg.posenet_network if phase.network == "posenet" else cfg.defnet_network).norm


def _bare(net: torch.nn.Module) -> torch.nn.Module:
    """The network inside a DDP wrapper (or ``net`` itself)."""
    inner = getattr(net, "module", net)
    return inner if isinstance(inner, torch.nn.Module) else net


def _write_model(job: TrainJob, reader: DatasetReader, character, subject: Path, record: dict,
                 posenet: PoseNet, defnet: DefNet | None, settings: dict, last_val: dict,
                 seconds: float, world: int, device: torch.device) -> dict:
    cfg = job.config
    out = job.output
    out.mkdir(parents=True, exist_ok=True)
    save_weights(out / "posenet.safetensors", _bare(posenet))
    if defnet is not None:
        save_weights(out / "defnet.safetensors", _bare(defnet))
    else:
        (out / "defnet.safetensors").unlink(missing_ok=True)
    if (out / "subject").resolve() != subject.resolve():
        tmp = out / ".subject.tmp"
        shutil.rmtree(tmp, ignore_errors=True)
        shutil.copytree(subject, tmp)
        shutil.rmtree(out / "subject", ignore_errors=True)
        tmp.rename(out / "subject")
    atomic_write_text(out / "config.yaml", dump_yaml(cfg.to_dict()))

    def net_record(name: str, net_cfg, extra: dict) -> dict:
        d = dataclasses.asdict(net_cfg)
        d.pop("pretrained")
        return {"file": f"{name}.safetensors", **d,
                "pretrained_from": net_cfg.pretrained, **extra}

    manifest = {
        "format": MODEL_FORMAT,
        "created_utc": time.strftime("%Y-%m-%dT%H:%M:%SZ", time.gmtime()),
        "subject": record,
        "dataset": {"path": str(job.dataset.resolve()),
                    "index_sha256": settings["dataset_sha256"],
                    "manifest_sha256": settings["dataset_manifest_sha256"],
                    "cameras": list(reader.camera_names), "frames": int(len(reader.frames)),
                    "samples": int(len(reader))},
        "networks": {
            "posenet": net_record("posenet", cfg.posenet_network,
                                  {"outputs": {"theta": character.n_dofs, "alpha": 6 if
                                              cfg.posenet_network.root_rotation == "6d" else 3}}),
            "defnet": None if defnet is None else net_record(
                "defnet", cfg.defnet_network,
                {"outputs": {"A": character.n_nodes, "T": character.n_nodes},
                 "translation_scale_m": cfg.defnet.translation_scale_m})},
        "dofs": list(character.skeleton.dof_names),
        "joints": list(character.skeleton.joint_names),
        "min_confidence": cfg.min_confidence,
        "training": {"profile": cfg.profile, "config": "config.yaml",
                     "steps": make_phases(cfg, "all")[-1].stop, "seconds": round(seconds, 1),
                     "processes": world, "device": device.type,
                     "validation": last_val or None},
    }
    atomic_write_text(out / "model.yaml", dump_yaml(manifest))
    return manifest
