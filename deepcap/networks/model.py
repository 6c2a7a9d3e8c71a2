"""The trained subject model folder (``studio-model/1``), written by ``studio train`` and read
by ``studio infer`` (docs/training.md).

```
MODEL/
  model.yaml           format, subject and dataset fingerprints, networks, training summary
  posenet.safetensors  PoseNet's weights and buffers
  defnet.safetensors   DefNet's (absent when only PoseNet was trained)
  config.yaml          the training config that made it (deepcap.train.config)
  subject/             copy of the subject folder the networks were trained for
```

A model belongs to one subject: its ``subject.topology_sha256`` hashes the template's faces,
the graph's edges and the skeleton's DOF names, and :func:`check_subject` refuses a character
of another topology by name.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import torch

from deepcap.character.subject import Character
from deepcap.networks.backbone import NetworkConfig
from deepcap.networks.regressors import DefNet, PoseNet
from rig.errors import ConfigError, FileFormatError
from rig.formats.yamlio import load_yaml
from rig.names import name_problem

MODEL_FORMAT = "studio-model/1"


def topology_sha256(character: Character) -> str:
    """Hash of what the networks' outputs are tied to: faces, graph edges, DOF and landmark
    names, node and vertex counts."""
    h = hashlib.sha256()
    h.update(f"{character.n_vertices} {character.n_nodes} ".encode())
    h.update(character.faces.cpu().to(torch.int64).numpy().tobytes())
    h.update(character.edges.cpu().to(torch.int64).numpy().tobytes())
    sk = character.skeleton
    h.update(("|".join(sk.dof_names) + "#" + "|".join(sk.landmark_names)).encode())
    return h.hexdigest()


def subject_record(character: Character, folder: Path) -> dict:
    """The subject part of ``model.yaml``."""
    yaml_path = folder / "subject.yaml"
    return {"name": character.name, "folder": "subject",
            "sha256": hashlib.sha256(yaml_path.read_bytes()).hexdigest()
            if yaml_path.is_file() else None,
            "n_vertices": character.n_vertices, "n_faces": character.n_faces,
            "n_nodes": character.n_nodes, "n_dofs": character.n_dofs,
            "n_landmarks": len(character.skeleton.landmark_names),
            "landmarks": list(character.skeleton.landmark_names),
            "topology_sha256": topology_sha256(character)}


def check_subject(manifest: dict, character: Character, where: Path) -> None:
    """ConfigError unless ``character`` has the topology the model was trained for."""
    want = manifest["subject"]
    if topology_sha256(character) != want["topology_sha256"]:
        raise ConfigError(
            f"{where}: the model was trained for subject {want['name']!r} ({want['n_vertices']} "
            f"vertices, {want['n_nodes']} nodes, {want['n_dofs']} joint angles), not for "
            f"{character.name!r} ({character.n_vertices} vertices, {character.n_nodes} nodes, "
            f"{character.n_dofs} joint angles); use the model's own subject folder or train one "
            f"for this subject")


def save_weights(path: Path, net: torch.nn.Module) -> None:
    from safetensors.torch import save_file

    from rig.fileio import atomic_path

    state = {k: v.detach().cpu().contiguous().clone() for k, v in net.state_dict().items()}
    with atomic_path(path) as tmp:
        save_file(state, str(tmp))


def _load_weights(path: Path, net: torch.nn.Module) -> None:
    from safetensors.torch import load_file

    if not path.is_file():
        raise FileFormatError(path, "weights file missing")
    try:
        state = load_file(str(path))
        net.load_state_dict(state)
    except Exception as err:  # noqa: BLE001 - any failure: the file does not fit the manifest
        raise FileFormatError(path, f"weights do not load into the network model.yaml "
                                    f"describes ({type(err).__name__}: "
                                    f"{str(err).splitlines()[0]})") from None


def _network_config(d: dict, where: Path) -> NetworkConfig:
    try:
        return NetworkConfig(backbone=d["backbone"], input_size_px=int(d["input_size_px"]),
                             norm=d["norm"], pretrained=None,
                             root_rotation=d.get("root_rotation", "euler"))
    except (KeyError, TypeError, ValueError) as err:
        raise FileFormatError(where, f"network description incomplete ({err})") from None


def _inside(mpath: Path, name: object, field: str) -> None:
    """The manifest's file and folder names stay inside the model folder (a copied or
    downloaded model.yaml must not point ``studio infer`` or ``finetune`` elsewhere)."""
    problem = name_problem(name)
    if problem is not None:
        raise FileFormatError(mpath, f"expected a name inside the model folder, got {name!r} "
                                     f"({problem})", field=field)


@dataclass
class SubjectModel:
    """A trained model read from its folder."""

    folder: Path
    manifest: dict
    posenet: PoseNet
    defnet: DefNet | None

    @property
    def subject_folder(self) -> Path:
        return self.folder / self.manifest["subject"]["folder"]


def crop_size(manifest: dict) -> int:
    """Side (px) of the person crop a model's networks are fed: the training set's 256 (paper
    Sec. 3.1), or the network's input size when that is larger (the network resizes inside)."""
    size = int(manifest["networks"]["posenet"].get("input_size_px", 256))
    return max(256, size)


def load_model(folder: str | Path, device: torch.device | str = "cpu") -> SubjectModel:
    """Read a model folder; networks in eval mode on ``device``."""
    folder = Path(folder)
    mpath = folder / "model.yaml"
    if not mpath.is_file():
        hint = (" (training has not finished: `studio train ... --resume` continues it)"
                if (folder / "checkpoints").is_dir() else "")
        raise FileFormatError(folder, f"not a trained model: no model.yaml{hint}")
    m = load_yaml(mpath)
    if not isinstance(m, dict) or m.get("format") != MODEL_FORMAT:
        raise FileFormatError(mpath, f"expected format {MODEL_FORMAT!r}", field="format")
    try:
        subj, nets = m["subject"], m["networks"]
        n_dofs, n_nodes = int(subj["n_dofs"]), int(subj["n_nodes"])
        _ = subj["topology_sha256"], subj["name"]
    except (KeyError, TypeError, ValueError) as err:
        raise FileFormatError(mpath, f"missing or malformed field ({err})") from None
    for key, value in (("subject", subj), ("networks", nets)):
        if not isinstance(value, dict):
            raise FileFormatError(mpath, "expected a mapping", field=key)
    _inside(mpath, subj.get("folder"), "subject.folder")
    for key in ("posenet", "defnet") if nets.get("defnet") else ("posenet",):
        if not isinstance(nets.get(key), dict):
            raise FileFormatError(mpath, "expected a mapping (file, backbone, ...)",
                                  field=f"networks.{key}")
        _inside(mpath, nets[key].get("file"), f"networks.{key}.file")
    posenet = PoseNet(n_dofs, _network_config(nets["posenet"], mpath))
    _load_weights(folder / nets["posenet"]["file"], posenet)
    defnet = None
    if nets.get("defnet"):
        d = nets["defnet"]
        defnet = DefNet(n_nodes, _network_config(d, mpath),
                        float(d.get("translation_scale_m", 0.1)))
        _load_weights(folder / d["file"], defnet)
    posenet.to(device).eval()
    if defnet is not None:
        defnet.to(device).eval()
    return SubjectModel(folder, m, posenet, defnet)
