"""Safe YAML reading and human-readable writing (matrices as flow-style rows)."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np
import yaml

from rig.errors import FileFormatError
from rig.fileio import read_text


class _FlowList(list):
    """A list dumped in flow style: ``[1.0, 2.0, 3.0]``."""


class _Dumper(yaml.SafeDumper):
    pass


def _flow_list_representer(dumper: yaml.SafeDumper, data: _FlowList) -> yaml.Node:
    return dumper.represent_sequence("tag:yaml.org,2002:seq", data, flow_style=True)


def _float_representer(dumper: yaml.SafeDumper, value: float) -> yaml.Node:
    # repr() round-trips float64 exactly; YAML needs a dot or exponent to read it back as float
    if value != value:
        text = ".nan"
    elif value in (float("inf"), float("-inf")):
        text = ".inf" if value > 0 else "-.inf"
    else:
        text = repr(float(value))
        if "." not in text and "e" not in text and "n" not in text:
            text += ".0"
    return dumper.represent_scalar("tag:yaml.org,2002:float", text)


_Dumper.add_representer(_FlowList, _flow_list_representer)
_Dumper.add_representer(float, _float_representer)


def flow(values: Any) -> Any:
    """Turn numpy arrays / nested sequences of numbers into flow-style YAML lists of Python scalars."""
    if isinstance(values, np.ndarray):
        values = values.tolist()
    if isinstance(values, (list, tuple)):
        if all(not isinstance(v, (list, tuple, np.ndarray, dict)) for v in values):
            return _FlowList([_scalar(v) for v in values])
        return [flow(v) for v in values]
    return _scalar(values)


def _scalar(v: Any) -> Any:
    if isinstance(v, np.generic):
        return v.item()
    return v


def plain(obj: Any) -> Any:
    """Recursively convert numpy scalars/arrays inside dicts and lists to Python objects."""
    if isinstance(obj, dict):
        return {k: plain(v) for k, v in obj.items()}
    if isinstance(obj, np.ndarray):
        return flow(obj)
    if isinstance(obj, (list, tuple)) and not isinstance(obj, _FlowList):
        if obj and all(isinstance(v, (int, float, np.generic)) and not isinstance(v, bool)
                       for v in obj):
            return flow(list(obj))
        return [plain(v) for v in obj]
    return _scalar(obj)


def dump_yaml(data: Any) -> str:
    """YAML text of ``data`` with insertion order kept and numeric rows in flow style."""
    return yaml.dump(plain(data), Dumper=_Dumper, sort_keys=False, default_flow_style=False,
                     allow_unicode=True, width=120)


def load_yaml(path: str | Path) -> Any:
    """Read a YAML file with the safe loader; errors name the file and the line."""
    path = Path(path)
    text = read_text(path)
    try:
        return yaml.safe_load(text)
    except yaml.YAMLError as err:
        mark = getattr(err, "problem_mark", None)
        where = f" at line {mark.line + 1}, column {mark.column + 1}" if mark else ""
        problem = getattr(err, "problem", None) or str(err).splitlines()[0]
        if isinstance(err, yaml.reader.ReaderError):  # a character YAML does not allow
            where = f" at character {err.position}"
        # one line: the CLI prints the message as the error line
        problem = " ".join(str(problem).split())
        raise FileFormatError(path, f"not valid YAML{where}: {problem}") from None
