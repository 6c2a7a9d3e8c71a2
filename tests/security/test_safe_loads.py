"""Model and checkpoint files load without pickle, YAML is safe-loaded, numpy never unpickles:
an ``ast`` scan of the product source, and pickle files whose payload would create a marker file
given to the suite's readers and commands: refused in one line, the payload never runs."""

from __future__ import annotations

import ast
import io
import shutil
import textwrap
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from rig.cli.main import main
from rig.errors import FileFormatError
from rig.formats.yamlio import dump_yaml, load_yaml
from tests.one_line import one_line_error

REPO = Path(__file__).resolve().parents[2]


# ------------------------------------------------------------------ no pickle: the source scan

PRODUCT = ("rig", "calibrate", "capture", "deepcap")
"""The product packages the scan reads (tests, bench and scripts are not shipped)."""

_PICKLE_LOADS = {f"{m}.{f}" for m in ("pickle", "_pickle", "cPickle", "dill", "cloudpickle")
                 for f in ("load", "loads", "Unpickler")} | {
    "joblib.load", "shelve.open", "shelve.DbfilenameShelf", "pandas.read_pickle"}
"""Calls that unpickle whatever they are given."""
_UNSAFE_YAML_CALLS = {"yaml.unsafe_load", "yaml.unsafe_load_all", "yaml.full_load",
                      "yaml.full_load_all"}
_UNSAFE_YAML_NAMES = {f"yaml.{n}" for n in ("Loader", "FullLoader", "UnsafeLoader", "CLoader",
                                             "CFullLoader", "CUnsafeLoader")}
_SAFE_YAML_LOADERS = {"yaml.SafeLoader", "yaml.CSafeLoader", "yaml.BaseLoader",
                      "yaml.CBaseLoader"}


def _aliases(tree_: ast.AST) -> dict[str, str]:
    """Local name -> qualified name of every import in the module (any scope)."""
    out = {}
    for node in ast.walk(tree_):
        if isinstance(node, ast.Import):
            for a in node.names:
                out[a.asname or a.name.split(".")[0]] = a.name if a.asname else a.name.split(".")[0]
        elif isinstance(node, ast.ImportFrom) and node.module and not node.level:
            for a in node.names:
                out[a.asname or a.name] = f"{node.module}.{a.name}"
    return out


def _qualified(node: ast.AST | None, aliases: dict[str, str]) -> str | None:
    """``np.lib.format.read_array`` -> ``numpy.lib.format.read_array`` (None: no import)."""
    if isinstance(node, ast.Name):
        return aliases.get(node.id)
    if isinstance(node, ast.Attribute):
        base = _qualified(node.value, aliases)
        return None if base is None else f"{base}.{node.attr}"
    return None


def _keyword(call: ast.Call, name: str) -> ast.expr | None:
    return next((k.value for k in call.keywords if k.arg == name), None)


def _is_const(node: ast.expr | None, value: object) -> bool:
    return isinstance(node, ast.Constant) and node.value is value


def unsafe_loads(source: str, filename: str = "<source>") -> list[str]:
    """``file:line: what`` for every load in ``source`` that can run code from a file: a pickle
    load (pickle, dill, joblib, cloudpickle, shelve, pandas), ``torch.load`` without
    ``weights_only=True``, ``numpy.load`` or ``read_array`` with ``allow_pickle`` anything but
    ``False``, a YAML load without a safe loader, any use of PyYAML's unsafe loader classes."""
    module = ast.parse(source, filename)
    aliases = _aliases(module)
    found = set()
    for node in ast.walk(module):
        if isinstance(node, ast.Attribute | ast.Name):
            name = _qualified(node, aliases)
            if name in _UNSAFE_YAML_NAMES:
                found.add((node.lineno, f"{name} (PyYAML's unsafe loader)"))
        if not isinstance(node, ast.Call) or (name := _qualified(node.func, aliases)) is None:
            continue
        if name in _PICKLE_LOADS:
            found.add((node.lineno, f"{name}() unpickles"))
        elif name in ("torch.load", "torch.serialization.load"):
            if not _is_const(_keyword(node, "weights_only"), True):
                found.add((node.lineno, f"{name}() without weights_only=True"))
        elif name in ("numpy.load", "numpy.lib.format.read_array"):
            flag = _keyword(node, "allow_pickle")
            if flag is not None and not _is_const(flag, False):
                found.add((node.lineno, f"{name}() with allow_pickle={ast.unparse(flag)}"))
        elif name in _UNSAFE_YAML_CALLS:
            found.add((node.lineno, f"{name}() is not a safe load"))
        elif name in ("yaml.load", "yaml.load_all"):
            loader = _keyword(node, "Loader") or (node.args[1] if len(node.args) > 1 else None)
            if _qualified(loader, aliases) not in _SAFE_YAML_LOADERS:
                found.add((node.lineno, f"{name}() without a safe Loader"))
    return [f"{filename}:{line}: {what}" for line, what in sorted(found)]


def test_the_scan_finds_each_kind_of_unsafe_load():
    planted = textwrap.dedent("""\
        import pickle, dill, joblib, yaml, torch
        import numpy as np
        import pickle as pk
        from numpy import load as npload
        from yaml import FullLoader
        from torch import load as tload
        pickle.loads(b"")
        pk.load(fh)
        dill.load(fh)
        joblib.load("m.pkl")
        torch.load("w.pth")
        torch.load("w.pth", weights_only=False)
        tload("w.pth", weights_only=flag)
        np.load("a.npy", allow_pickle=True)
        npload("a.npy", allow_pickle=flag)
        np.lib.format.read_array(fh, allow_pickle=True)
        yaml.load(text)
        yaml.load(text, Loader=yaml.Loader)
        yaml.unsafe_load(text)
        yaml.full_load(text)
        yaml.load(text, FullLoader)
        class L(yaml.UnsafeLoader): pass
        # safe: none of the lines below is reported
        torch.load("w.pth", map_location="cpu", weights_only=True)
        np.load("a.npy")
        np.load("a.npy", allow_pickle=False)
        np.lib.format.read_array(fh, allow_pickle=False)
        yaml.safe_load(text)
        yaml.load(text, Loader=yaml.SafeLoader)
        yaml.load(text, yaml.CSafeLoader)
        yaml.dump(data, Dumper=yaml.SafeDumper)
        pickle.dumps(obj)
        except pickle.UnpicklingError: pass
        """).replace("except", "try: pass\nexcept")
    found = unsafe_loads(planted, "planted.py")
    assert {int(hit.split(":")[1]) for hit in found} == set(range(7, 23)), found
    assert "planted.py:11: torch.load() without weights_only=True" in found


def test_the_product_loads_no_pickle_and_only_safe_yaml():
    """Checkpoints and weights: safetensors or ``torch.load(weights_only=True)``; YAML: safe
    loads; numpy: never ``allow_pickle=True``."""
    files = sorted(f for pkg in PRODUCT for f in (REPO / pkg).rglob("*.py"))
    assert len(files) > 100  # the scan reads the product, not an empty folder
    found = [hit for f in files
             for hit in unsafe_loads(f.read_text(encoding="utf-8"), str(f.relative_to(REPO)))]
    assert not found, "loads that can run code from a file:\n" + "\n".join(found)


# ------------------------------------------------- no pickle: pickle files given to the suite

class Payload:
    """Unpickling this creates ``marker``: what an attacker's code would do, harmlessly."""

    def __init__(self, marker: Path) -> None:
        self.marker = Path(marker)

    def __reduce__(self):
        return (Path.touch, (self.marker,))


def _object_npy(marker: Path) -> bytes:
    """A ``.npy`` of one pickled :class:`Payload` (dtype object)."""
    arr = np.empty(1, dtype=object)
    arr[0] = Payload(marker)
    buf = io.BytesIO()
    np.lib.format.write_array(buf, arr, allow_pickle=True)
    return buf.getvalue()


def _replace_member(npz: Path, member: str, data: bytes) -> None:
    """Rewrite ``npz`` with ``member`` (e.g. ``cameras.npy``) replaced by ``data``."""
    with zipfile.ZipFile(npz) as z:
        members = {n: z.read(n) for n in z.namelist()}
    members[member] = data
    with zipfile.ZipFile(npz, "w") as z:
        for n, raw in members.items():
            z.writestr(n, raw)


@pytest.fixture
def marker(tmp_path) -> Path:
    """The file a payload would create; each test proves its payload live before using it."""
    return tmp_path / "PAYLOAD_RAN"


def test_the_payloads_are_live(marker, tmp_path):
    """Without the suite's readers, each of these files runs its payload when loaded."""
    (tmp_path / "evil.npy").write_bytes(_object_npy(marker))
    np.load(tmp_path / "evil.npy", allow_pickle=True)
    assert marker.is_file()
    marker.unlink()
    torch.save({"w": Payload(marker)}, tmp_path / "evil.pth")
    torch.load(tmp_path / "evil.pth", weights_only=False)
    assert marker.is_file()


def test_the_readers_refuse_pickles_in_one_line(marker, tmp_path, sim_session, pipeline):
    from deepcap.character import load_character
    from deepcap.networks.backbone import load_state_file
    from rig.formats.arrays import read_npy, read_npz
    from rig.formats.keypoints import read_keypoints
    from rig.formats.subject import read_subject

    npy = tmp_path / "evil.npy"
    npy.write_bytes(_object_npy(marker))
    npz = tmp_path / "evil.npz"
    np.savez(npz, a=np.zeros(3))
    _replace_member(npz, "b.npy", _object_npy(marker))
    kp = tmp_path / "kp.npz"
    shutil.copyfile(pipeline["keypoints"], kp)
    _replace_member(kp, "cameras.npy", _object_npy(marker))
    subject = tmp_path / "subject"
    shutil.copytree(sim_session / "ground_truth" / "subject", subject)
    _replace_member(subject / "skinning.npz", "vertex_weights.npy", _object_npy(marker))
    pth = tmp_path / "evil.pth"
    torch.save({"conv1.weight": torch.zeros(1), "x": Payload(marker)}, pth)
    renamed = tmp_path / "evil.safetensors"
    shutil.copyfile(pth, renamed)
    cases = [(read_npy, npy), (lambda p: read_npy(p, mmap_mode="r"), npy), (read_npz, npz),
             (read_keypoints, kp), (read_subject, subject), (load_character, subject),
             (load_state_file, pth), (load_state_file, renamed)]
    for read, path in cases:
        with pytest.raises(FileFormatError) as err:
            read(path)
        assert str(path) in str(err.value) and "\n" not in str(err.value), err.value
    assert "never unpickles" in str(pytest.raises(FileFormatError, load_state_file, pth).value)
    assert not marker.exists()


def test_the_commands_refuse_pickles_in_one_line(marker, tmp_path, pipeline, capsys):
    """A pickled training-set shard and index (`studio track`), keypoints file
    (`studio dataset`), pretrained backbone (`studio train`), model weights
    (`studio export`) and checkpoint (`studio train --resume`)."""
    session, gt = pipeline["session"], pipeline["session"] / "ground_truth"
    evil = _object_npy(marker)
    for name in ("shards/shard_00000/dt.npy", "index.npy"):
        dataset = tmp_path / "dataset"
        shutil.rmtree(dataset, ignore_errors=True)
        shutil.copytree(pipeline["dataset"], dataset)
        (dataset / name).write_bytes(evil)
        code = main(["track", str(dataset), "-o", str(tmp_path / "result"), "--frames", "0:1",
                     "--device", "cpu"])
        one_line_error(capsys, code, str(dataset / name))
    kp = tmp_path / "kp.npz"
    shutil.copyfile(pipeline["keypoints"], kp)
    _replace_member(kp, "uv.npy", evil)
    code = main(["dataset", str(session), "-o", str(tmp_path / "ds"), "--keypoints", str(kp),
                 "--masks", str(gt / "masks"), "--subject", str(gt / "subject"),
                 "--calibration", str(gt / "calibration.yaml")])
    one_line_error(capsys, code, str(kp), "never unpickles")
    for suffix in (".pth", ".safetensors"):
        weights = tmp_path / f"resnet18{suffix}"
        torch.save({"conv1.weight": torch.zeros(1), "x": Payload(marker)}, weights)
        cfg = load_yaml(pipeline["config"])
        cfg["posenet_network"]["pretrained"] = str(weights)
        (tmp_path / "cfg.yaml").write_text(dump_yaml(cfg))
        code = main(["train", str(pipeline["dataset"]), "-o", str(tmp_path / "m"), "--config",
                     str(tmp_path / "cfg.yaml"), "--stage", "posenet", "--device", "cpu"])
        one_line_error(capsys, code, str(weights))
    model = tmp_path / "model"
    shutil.copytree(pipeline["model"], model)
    torch.save({"x": Payload(marker)}, model / "posenet.safetensors")
    one_line_error(capsys, main(["export", str(model), "--to", "onnx", "-o",
                                 str(tmp_path / "onnx")]),
                   str(model / "posenet.safetensors"))
    ckpts = sorted((model / "checkpoints").glob("step_*.safetensors"))
    assert ckpts
    torch.save({"x": Payload(marker)}, ckpts[-1])
    code = main(["train", str(pipeline["dataset"]), "-o", str(model), "--config",
                 str(pipeline["config"]), "--stage", "posenet", "--device", "cpu", "--resume"])
    one_line_error(capsys, code, str(ckpts[-1]))
    assert not marker.exists()
