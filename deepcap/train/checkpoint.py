"""Training checkpoints: one safetensors file per checkpoint, written atomically.

A checkpoint holds everything a resumed run needs to continue exactly: the networks' weights
and buffers (``net.<name>.<key>``), the optimisers' state (``optim.<name>.state.<param>.<key>``
tensors; their param groups and scalar state in the metadata), the torch random generator
states (``rng.cpu``, ``rng.cuda.<i>``) and a JSON metadata record (``studio`` key: format, the
next step, the phase, the settings fingerprint, the optimisers' param groups and scalars). No pickle anywhere: safetensors holds
tensors only, the rest is JSON. The schedule is a function of the step (``schedule.py``), so the
step is its whole state.
"""

from __future__ import annotations

import json
import re
from collections.abc import Mapping
from pathlib import Path

import torch
from torch import nn

from rig.errors import FileFormatError
from rig.fileio import atomic_path

CHECKPOINT_FORMAT = "studio-checkpoint/1"
_NAME = re.compile(r"^step_(\d{9})\.safetensors$")


def checkpoint_path(folder: Path, next_step: int) -> Path:
    return folder / f"step_{next_step:09d}.safetensors"


def list_checkpoints(folder: Path) -> list[tuple[int, Path]]:
    """(next step, path) of the checkpoints in ``folder``, oldest first."""
    if not folder.is_dir():
        return []
    out = [(int(m.group(1)), p) for p in folder.iterdir() if (m := _NAME.match(p.name))]
    return sorted(out)


def _optimizer_tensors(name: str, opt: torch.optim.Optimizer) -> tuple[dict, dict]:
    sd = opt.state_dict()
    tensors, scalars = {}, {}
    for pid, st in sd["state"].items():
        for k, v in st.items():
            if isinstance(v, torch.Tensor):
                tensors[f"optim.{name}.state.{pid}.{k}"] = v.detach().cpu().contiguous()
            else:
                scalars[f"{pid}.{k}"] = v
    groups = [{k: (list(v) if isinstance(v, tuple) else v) for k, v in g.items()}
              for g in sd["param_groups"]]
    return tensors, {"param_groups": groups, "scalars": scalars}


def save_checkpoint(path: Path, nets: Mapping[str, nn.Module],
                    optimizers: Mapping[str, torch.optim.Optimizer], meta: dict) -> None:
    """Write a checkpoint atomically (a crash leaves the previous one intact)."""
    from safetensors.torch import save_file

    tensors: dict[str, torch.Tensor] = {}
    for name, net in nets.items():
        for k, v in net.state_dict().items():
            tensors[f"net.{name}.{k}"] = v.detach().cpu().contiguous().clone()
    optim_meta = {}
    for name, opt in optimizers.items():
        t, m = _optimizer_tensors(name, opt)
        tensors.update(t)
        optim_meta[name] = m
    tensors["rng.cpu"] = torch.get_rng_state()
    if torch.cuda.is_available() and torch.cuda.is_initialized():
        for i, s in enumerate(torch.cuda.get_rng_state_all()):
            tensors[f"rng.cuda.{i}"] = s
    record = {"format": CHECKPOINT_FORMAT, **meta, "optimizers": optim_meta}
    with atomic_path(path) as tmp:
        save_file(tensors, str(tmp), metadata={"studio": json.dumps(record)})


def read_checkpoint_meta(path: Path) -> dict:
    """The metadata record of a checkpoint (FileFormatError if it is not one)."""
    from safetensors import safe_open

    try:
        with safe_open(str(path), framework="pt") as f:
            meta = f.metadata() or {}
        record = json.loads(meta["studio"])
    except Exception as err:  # noqa: BLE001 - any failure means an unreadable checkpoint
        raise FileFormatError(path, f"not a readable training checkpoint "
                                    f"({type(err).__name__}: {err})") from None
    if record.get("format") != CHECKPOINT_FORMAT:
        raise FileFormatError(path, f"expected format {CHECKPOINT_FORMAT!r}", field="format")
    return record


def load_checkpoint(path: Path, nets: Mapping[str, nn.Module],
                    optimizers: Mapping[str, torch.optim.Optimizer],
                    device: torch.device | str = "cpu") -> dict:
    """Restore networks, optimisers and generator states from ``path``; returns the metadata."""
    from safetensors.torch import load_file

    record = read_checkpoint_meta(path)
    try:
        tensors = load_file(str(path))
    except Exception as err:  # noqa: BLE001
        raise FileFormatError(path, f"cannot read the checkpoint's tensors ({err})") from None
    for name, net in nets.items():
        prefix = f"net.{name}."
        weights = {k[len(prefix):]: v for k, v in tensors.items() if k.startswith(prefix)}
        try:
            net.load_state_dict(weights)
        except RuntimeError as err:
            raise FileFormatError(path, f"network {name!r} does not match this run's "
                                        f"architecture: {str(err).splitlines()[0]}") from None
    for name, opt in optimizers.items():
        m = record["optimizers"].get(name)
        if m is None:
            raise FileFormatError(path, f"no state of optimiser {name!r}")
        state: dict[int, dict] = {}
        prefix = f"optim.{name}.state."
        for k, v in tensors.items():
            if k.startswith(prefix):
                pid, key = k[len(prefix):].split(".", 1)
                state.setdefault(int(pid), {})[key] = v.to(device)
        for k, v in m["scalars"].items():
            pid, key = k.split(".", 1)
            state.setdefault(int(pid), {})[key] = v
        groups = [{k: (tuple(v) if k == "betas" else v) for k, v in g.items()}
                  for g in m["param_groups"]]
        opt.load_state_dict({"state": state, "param_groups": groups})
    torch.set_rng_state(tensors["rng.cpu"])
    cuda = sorted(k for k in tensors if k.startswith("rng.cuda."))
    if cuda and torch.cuda.is_available():
        torch.cuda.set_rng_state_all([tensors[k] for k in cuda][:torch.cuda.device_count()])
    return record


def prune_checkpoints(folder: Path, keep: int) -> None:
    """Delete all but the newest ``keep`` checkpoints."""
    for _, p in list_checkpoints(folder)[:-keep]:
        p.unlink(missing_ok=True)
