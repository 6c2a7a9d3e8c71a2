"""Every number of DeepCap's training in one place, with its unit and its source.

The paper's schedule (DeepCap, Habermann et al., TPAMI, Sec. 4) is :func:`paper_profile`, the
default on a GPU; :func:`small_profile` scales iterations, batch and network for a 2-core CPU (a
smoke-sized model for tests and the demo) and says so wherever it is used. A YAML file given to
``studio train --config`` overrides any field of the chosen profile (``profile: small`` or
``paper`` selects the base); unknown keys are refused by name.

Loss units: keypoint terms in squared image pixels (Eqs. 6, 12), the silhouette term in squared
distance-image pixels at 350 x 350 (Eq. 11), the limit term in squared radians (Eqs. 7-8), ARAP
in metres (Eq. 13, L1 of the 3-vector). The weights are the paper's numbers applied to these
sums; the paper does not state its units, so the relative weight of ARAP and the silhouette term
is a choice (docs/training.md).
"""

from __future__ import annotations

import dataclasses
import typing
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal

from deepcap.data.loader import AugmentConfig
from deepcap.networks.backbone import NetworkConfig
from rig.errors import ConfigError
from rig.formats.yamlio import load_yaml


@dataclass
class PoseStageConfig:
    """One of PoseNet's three training stages (paper Sec. 4)."""

    iterations: int
    """Optimiser steps of the stage (paper: 120k each)."""
    learning_rate: float
    """Adam learning rate (paper: 1e-5, then 1e-6, 1e-6)."""
    w_keypoints: float
    """Weight of L_kp, Eq. 6, squared pixels (paper: 0.01, then 1e-4, 1e-5)."""
    limit_schedule: list[list[float]] = field(default_factory=lambda: [[0.0, 0.0]])
    """Weight of L_limit (Eqs. 7-8) as [fraction of the stage, weight] breakpoints, each weight
    holding until the next breakpoint (paper, stage 1: 1.0 for the first 40k of 120k, 0.1 until
    60k, then 0: [[0, 1], [1/3, 0.1], [1/2, 0]]; later stages: 0)."""
    reweight_fraction: float = 1.0 / 3.0
    """The hierarchical landmark weights (torso 3, elbows and knees 2, others 1) hold for this
    fraction of the stage, then all landmarks 3 (paper Sec. 3.2: the first third)."""


@dataclass
class PoseNetTraining:
    """PoseNet's schedule (paper Sec. 4)."""

    stages: list[PoseStageConfig] = field(default_factory=list)
    batch_size: int = 90
    """Samples (camera, frame) per step, over all processes (paper: 90)."""


@dataclass
class DefNetTraining:
    """DefNet's schedule, PoseNet frozen (paper Sec. 4)."""

    iterations: int = 120_000
    """Optimiser steps (paper: 120k)."""
    batch_size: int = 50
    """Samples per step over all processes (paper: 50)."""
    learning_rate: float = 1.0e-5
    """Adam learning rate (paper: 1e-5)."""
    w_silhouette: float = 1000.0
    """Weight of L_sil, Eq. 11, squared DT pixels (paper: 1k)."""
    w_kpgraph: float = 0.05
    """Weight of L_kpg, Eq. 12, squared pixels (paper: 0.05)."""
    w_arap: float = 1500.0
    """Weight of L_arap, Eq. 13, metres (paper: 1.5k)."""
    data_to_model: bool = True
    """Add the silhouette term's data-to-model half: every contour pixel of a keyed mask pulls
    the nearest boundary vertex within 30 px of a 350-px crop (``deepcap.losses.silhouette.
    data_to_model_loss``). Not in the paper's text, which states only the model-to-data half
    (Eq. 11); false trains with Eq. 11 alone. Why it is on: docs/training.md "Measured"."""
    translation_scale_m: float = 0.1
    """DefNet's translation outputs in units of this many metres (an output scaling, not a
    loss weight; docs/training.md)."""


@dataclass
class TrainConfig:
    """The whole training run."""

    profile: Literal["paper", "small"] = "paper"
    """Which base profile the other values came from (reported in the model and the logs)."""
    posenet_network: NetworkConfig = field(default_factory=NetworkConfig)
    """PoseNet's architecture (paper: ResNet-50, 256 x 256, ImageNet weights)."""
    defnet_network: NetworkConfig = field(default_factory=NetworkConfig)
    """DefNet's architecture (paper: the same as PoseNet's)."""
    posenet: PoseNetTraining = field(default_factory=PoseNetTraining)
    defnet: DefNetTraining = field(default_factory=DefNetTraining)
    augment: AugmentConfig = field(default_factory=AugmentConfig)
    """Foreground colour augmentation (paper Sec. 3.1)."""
    min_confidence: float = 0.4
    """Detections below this confidence do not count (paper Eq. 2)."""
    seed: int = 0
    """Seeds the network initialisation, the sample order and the augmentation."""
    workers: int = 2
    """DataLoader worker processes per training process (0: load in the main process)."""
    validation_fraction: float = 0.1
    """The last fraction of the frames (at least one frame) is held out for validation and never
    trained on; 0 keeps every frame for training and skips validation."""
    validation_camera: str | None = None
    """Hold out this camera instead: it is never an input during training (its views still
    supervise other inputs' losses) and validation runs on it."""
    train_cameras: list[str] | None = None
    """Only these cameras' views supervise the losses and are network inputs (less
    ``validation_camera``): the camera-count ablation of the paper's Table 3 (Sec. 5). None:
    every camera."""
    frame_fraction: float = 1.0
    """Train on the first this fraction of the training frames (at least one frame): the
    frame-count ablation of Table 3, read as a shorter recording of the same session."""
    validation_every: int = 1000
    """Steps between validation passes (and at the end of every phase: each PoseNet stage and
    DefNet)."""
    validation_samples: int = 64
    """At most this many held-out samples per validation pass (spread evenly)."""
    checkpoint_every: int = 1000
    """Steps between checkpoints (and at the end of each stage)."""
    keep_checkpoints: int = 2
    """Checkpoints kept on disk (the newest ones)."""
    log_every: int = 20
    """Steps between scalar log entries (TensorBoard and train_log.jsonl: every step is
    written to the JSONL log)."""
    image_every: int = 1000
    """Steps between overlay images in TensorBoard (at validation passes)."""
    front_only: bool | None = None
    """Rasterise front faces only for the silhouette boundary (exact for a closed template);
    None: when the template is closed."""
    init_pose: Literal["rest", "fit"] = "rest"
    """PoseNet's starting joint angles: ``rest``, the rest pose; ``fit``, the mean of the
    multi-view landmark fit over up to 16 training frames (``deepcap/train/initial_pose.py``; measured
    in docs/training.md: better articulation, worse keypoints in a short CPU run)."""

    def __post_init__(self) -> None:
        for name in ("validation_every", "checkpoint_every", "log_every", "image_every",
                     "keep_checkpoints", "validation_samples"):
            if getattr(self, name) < 1:
                raise ConfigError(f"training config: {name} must be >= 1")
        if self.init_pose not in ("fit", "rest"):
            raise ConfigError(f"training config: init_pose must be fit or rest, got "
                              f"{self.init_pose!r}")
        if not 0 <= self.validation_fraction < 1:
            raise ConfigError("training config: validation_fraction must be in [0, 1)")
        if self.workers < 0:
            raise ConfigError("training config: workers must be >= 0")
        if not 0 < self.frame_fraction <= 1:
            raise ConfigError("training config: frame_fraction must be in (0, 1]")
        if self.train_cameras is not None and (
                not self.train_cameras or len(set(self.train_cameras)) != len(self.train_cameras)):
            raise ConfigError("training config: train_cameras must list one or more distinct "
                              "camera names")
        for i, st in enumerate(self.posenet.stages):
            if st.iterations < 0 or st.learning_rate <= 0:
                raise ConfigError(f"training config: posenet.stages[{i}] needs iterations >= 0 "
                                  f"and learning_rate > 0")
            for bp in st.limit_schedule:
                if len(bp) != 2 or not 0 <= bp[0] <= 1:
                    raise ConfigError(f"training config: posenet.stages[{i}].limit_schedule "
                                      f"entries are [fraction in 0..1, weight], got {bp}")
        if self.defnet.iterations < 0 or self.defnet.learning_rate <= 0:
            raise ConfigError("training config: defnet needs iterations >= 0 and "
                              "learning_rate > 0")
        if self.posenet.batch_size < 1 or self.defnet.batch_size < 1:
            raise ConfigError("training config: batch sizes must be >= 1")

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)


PAPER_LIMIT_SCHEDULE = [[0.0, 1.0], [1.0 / 3.0, 0.1], [0.5, 0.0]]
"""Stage 1's limit weight (paper Sec. 4: 1.0 until 40k of 120k, 0.1 until 60k, then 0)."""


def paper_profile() -> TrainConfig:
    """The paper's schedule (Sec. 4): ResNet-50 at 256 px, PoseNet 3 x 120k steps at batch 90,
    DefNet 120k steps at batch 50."""
    return TrainConfig(
        profile="paper",
        posenet=PoseNetTraining(stages=[
            PoseStageConfig(120_000, 1e-5, 0.01, [list(b) for b in PAPER_LIMIT_SCHEDULE]),
            PoseStageConfig(120_000, 1e-6, 1e-4),
            PoseStageConfig(120_000, 1e-6, 1e-5)], batch_size=90),
        defnet=DefNetTraining(), workers=8)


def small_profile() -> TrainConfig:
    """A CPU-sized run (2 cores, minutes): ResNet-18 at 128 px with GroupNorm from scratch,
    the paper's three PoseNet stages and DefNet scaled to a few hundred steps at batch 8 / 4,
    PoseNet's learning rates raised for the short schedule (DefNet keeps the paper's). Not the paper's model: a smoke-sized one
    that exercises every part of the training."""
    net = NetworkConfig(backbone="resnet18", input_size_px=128, norm="group")
    return TrainConfig(
        profile="small",
        posenet_network=net, defnet_network=dataclasses.replace(net),
        posenet=PoseNetTraining(stages=[
            PoseStageConfig(240, 1e-3, 0.01, [list(b) for b in PAPER_LIMIT_SCHEDULE]),
            PoseStageConfig(80, 2e-4, 1e-4),
            PoseStageConfig(80, 1e-4, 1e-5)], batch_size=8),
        # DefNet keeps the paper's 1e-5: at 1e-4 its zero-initialised head jumps to one large
        # deformation for every sample (docs/training.md "Measured")
        defnet=DefNetTraining(iterations=120, batch_size=4, learning_rate=1e-5),
        workers=0, validation_every=100, checkpoint_every=50, log_every=5, image_every=100,
        validation_samples=16)


PROFILES = {"paper": paper_profile, "small": small_profile}


def _build(cls: type, data: Any, where: str) -> Any:
    """A dataclass ``cls`` from ``data`` (a dict; unknown keys refused)."""
    if dataclasses.is_dataclass(data) and not isinstance(data, type):
        data = dataclasses.asdict(data)
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping, got {type(data).__name__}")
    hints = typing.get_type_hints(cls)
    names = {f.name for f in dataclasses.fields(cls)}
    unknown = sorted(set(data) - names)
    if unknown:
        raise ConfigError(f"{where}: unknown key(s) {unknown} (known: {sorted(names)})")
    kwargs = {}
    for name, value in data.items():
        hint = hints[name]
        kwargs[name] = _value(hint, value, f"{where}.{name}")
    try:
        return cls(**kwargs)
    except TypeError as err:
        raise ConfigError(f"{where}: {err}") from None


def _value(hint: Any, value: Any, where: str) -> Any:
    origin = typing.get_origin(hint)
    if isinstance(hint, type) and dataclasses.is_dataclass(hint):
        return _build(hint, value, where)
    if origin is list:
        (item,) = typing.get_args(hint) or (Any,)
        if not isinstance(value, list):
            raise ConfigError(f"{where}: expected a list, got {value!r}")
        return [_value(item, v, f"{where}[{i}]") for i, v in enumerate(value)]
    if origin is Literal:
        if value not in typing.get_args(hint):
            raise ConfigError(f"{where}: expected one of {typing.get_args(hint)}, got {value!r}")
        return value
    args = [a for a in typing.get_args(hint) if a is not type(None)]
    if value is None:
        if type(None) in typing.get_args(hint):
            return None
        raise ConfigError(f"{where}: may not be empty")
    target = args[0] if args else hint
    if typing.get_origin(target) is list:  # an optional list
        return _value(target, value, where)
    if target is float and isinstance(value, (int, float)) and not isinstance(value, bool):
        return float(value)
    if target is int and isinstance(value, int) and not isinstance(value, bool):
        return value
    if target is bool and isinstance(value, bool):
        return value
    if target is str and isinstance(value, str):
        return value
    if target is Any:
        return value
    raise ConfigError(f"{where}: expected {getattr(target, '__name__', target)}, got {value!r}")


def _merge(base: dict, override: dict) -> dict:
    out = dict(base)
    for k, v in override.items():
        out[k] = _merge(base[k], v) if isinstance(v, dict) and isinstance(base.get(k), dict) else v
    return out


def config_from_dict(data: dict, where: str = "training config") -> TrainConfig:
    """A config from a (partial) mapping: ``profile`` picks the base, the rest overrides it."""
    if not isinstance(data, dict):
        raise ConfigError(f"{where}: expected a mapping")
    profile = data.get("profile", "paper")
    if profile not in PROFILES:
        raise ConfigError(f"{where}: profile must be one of {sorted(PROFILES)}, got {profile!r}")
    base = PROFILES[profile]().to_dict()
    return _build(TrainConfig, _merge(base, data), where)


def load_config(path: Path | None, profile: str | None = None) -> TrainConfig:
    """The config of ``studio train``: the profile (default ``paper``), overridden by the YAML
    file ``path`` (safe-loaded) if given; a ``profile`` argument wins over the file's."""
    data: dict = {}
    if path is not None:
        loaded = load_yaml(path)
        if loaded is None:
            loaded = {}
        if not isinstance(loaded, dict):
            raise ConfigError(f"{path}: expected a mapping of training settings")
        data = loaded
    if profile is not None:
        data = {**data, "profile": profile}
    return config_from_dict(data, str(path) if path is not None else "training config")
