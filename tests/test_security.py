"""Issue 17, "Security" (docs/reliability.md): the checks behind each of its four promises.

1. No command opens a listening socket unless asked: representative commands run in this
   process under :class:`NetWatch` (Python's socket audit events, and ``/proc`` for C code
   and the processes a command starts).
2. Session, subject and camera names cannot escape their folders: hostile names (``..``,
   ``../x``, absolute paths, NUL, separators, newlines, 300 characters) in every file and
   option whose names become paths; each is one ``error:`` line naming the value, and nothing
   appears outside the test's folder.
3. Model and checkpoint files load without pickle, YAML is safe-loaded, numpy never unpickles:
   an ``ast`` scan of the product source, and pickle files whose payload would create a marker
   file given to the suite's readers and commands: refused in one line, the payload never runs.
"""

from __future__ import annotations

import ast
import io
import json
import multiprocessing as mp
import os
import shutil
import socket
import subprocess
import sys
import textwrap
import threading
import zipfile
from pathlib import Path

import numpy as np
import pytest
import torch

from rig.cli.main import main
from rig.errors import FileFormatError
from rig.formats.yamlio import dump_yaml, load_yaml
from tests.one_line import one_line_error

REPO = Path(__file__).resolve().parents[1]


def hostile_names(root: Path) -> list[str]:
    """Names that would leave their folder (or break a one-line message) if used as paths;
    the absolute ones point into ``root``, so an escape would be seen there."""
    return ["", ".", "..", "../escaped", "../../escaped", "a/b", "a\\b", str(root / "abs"),
            "/", "nul\x00x", "new\nline", "x" * 300]


def tree(root: Path) -> set[str]:
    """Every path below ``root``, relative to it."""
    return {str(p.relative_to(root)) for p in root.rglob("*")}


# ------------------------------------------------------------ no listening socket unless asked

_TCP_LISTEN = "0A"
"""The LISTEN state in /proc/net/tcp (include/net/tcp_states.h)."""
_NET_TABLES = ("tcp", "tcp6", "udp", "udp6", "raw", "raw6")
_watches: list[list[str]] = []
"""Findings of the open :class:`NetWatch` es (the audit hook below is installed once)."""


def _audit_sockets(event: str, args: tuple) -> None:
    if not _watches:
        return
    if event == "socket.__new__" and args[1] in (socket.AF_INET, socket.AF_INET6):
        what = f"created an {socket.AddressFamily(args[1]).name} socket"
    elif event == "socket.bind" and isinstance(args[1], tuple):  # inet addresses are tuples
        what = f"bound a socket to {args[1]!r}"
    else:
        return
    for found in _watches:
        found.append(f"Python: {what}")


sys.addaudithook(_audit_sockets)


def _children(pid: int) -> list[int]:
    kids = []
    for f in Path(f"/proc/{pid}/task").glob("*/children"):
        try:
            kids += [int(k) for k in f.read_text().split()]
        except OSError:  # the thread or process ended
            continue
    return kids


def _descendants(pid: int) -> set[int]:
    """``pid`` and every live process below it."""
    out, todo = {pid}, [pid]
    while todo:
        for kid in _children(todo.pop()):
            if kid not in out:
                out.add(kid)
                todo.append(kid)
    return out


def _socket_inodes(pids: set[int]) -> dict[int, int]:
    """Socket inode -> pid, over the open file descriptors of ``pids``."""
    out = {}
    for pid in pids:
        try:
            fds = os.listdir(f"/proc/{pid}/fd")
        except OSError:
            continue
        for fd in fds:
            try:
                link = os.readlink(f"/proc/{pid}/fd/{fd}")
            except OSError:
                continue
            if link.startswith("socket:["):
                out[int(link[8:-1])] = pid
    return out


def _listeners() -> dict[int, tuple[str, str, str]]:
    """Inode -> (table, local address, state) of every inet socket of this network namespace
    that can receive from the network: TCP in LISTEN, any UDP or raw socket."""
    out = {}
    for table in _NET_TABLES:
        try:
            lines = Path(f"/proc/self/net/{table}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            if not table.startswith("tcp") or f[3] == _TCP_LISTEN:
                out[int(f[9])] = (table, f[1], f[3])
    return out


class NetWatch:
    """What a command run in this process, and any process it starts, does with the network:
    Python's audit events (an AF_INET or AF_INET6 socket created, a socket bound to an inet
    address) and, for C code and child processes, a thread that reads ``/proc`` every
    ``interval_s`` for a listening TCP, or any UDP or raw, socket held by this process or a
    descendant. AF_UNIX sockets (multiprocessing's pipes and managers) are not network
    sockets and are not counted; neither are sockets open before the watch started."""

    def __init__(self, interval_s: float = 0.02) -> None:
        self.interval_s = interval_s
        self.findings: list[str] = []
        self.polls = 0
        self.processes: set[int] = set()
        self._stop = threading.Event()

    def _poll(self) -> None:
        me = os.getpid()
        while True:
            pids = _descendants(me)
            self.processes |= pids
            owned = _socket_inodes(pids)
            for inode, (table, local, state) in _listeners().items():
                if inode in owned and inode not in self._seen:
                    self.findings.append(f"/proc: pid {owned[inode]} holds a {table} socket "
                                         f"on {local} (state {state})")
                    self._seen.add(inode)
            self.polls += 1
            if self._stop.wait(self.interval_s):
                return

    def __enter__(self) -> NetWatch:
        self._seen = set(_socket_inodes({os.getpid()}))
        self._thread = threading.Thread(target=self._poll, daemon=True)
        self._thread.start()
        _watches.append(self.findings)
        return self

    def __exit__(self, *exc) -> None:
        _watches.remove(self.findings)
        self._stop.set()
        self._thread.join()


def watched(capsys, *argv) -> NetWatch:
    """``studio argv`` in this process under a :class:`NetWatch`; asserts exit code 0."""
    with NetWatch() as watch:
        code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert code == 0, err
    assert watch.polls >= 1
    return watch


def test_the_watch_sees_a_listener_in_this_process_and_in_a_child():
    with NetWatch() as watch:
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.bind(("127.0.0.1", 0))
        srv.listen()
        watch._stop.wait(0.2)
        srv.close()
    assert any(f.startswith("Python: created an AF_INET") for f in watch.findings)
    assert any(f.startswith("Python: bound") for f in watch.findings)
    assert any(f.startswith("/proc:") and "tcp socket" in f for f in watch.findings)
    child = ("import socket, sys, time\ns = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
             "s.bind(('127.0.0.1', 0))\nprint('bound', flush=True)\ntime.sleep(2)\n")
    with NetWatch() as watch:  # a child process: only /proc can see it
        proc = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE)
        assert proc.stdout.readline() == b"bound\n"
        watch._stop.wait(0.2)
        proc.kill()
        proc.wait()
    assert [f for f in watch.findings if f"pid {proc.pid} holds a udp socket" in f], \
        watch.findings
    assert not [f for f in watch.findings if f.startswith("Python:")]


def test_sim_rig_record_and_session_commands_open_no_socket(tmp_path, capsys):
    from tests.capture.simstudio import write_studio_yaml

    for argv in (["sim", "rig", tmp_path / "rig" / "studio.yaml", "--cameras", "3"],):
        assert watched(capsys, *argv).findings == [], argv
    studio = write_studio_yaml(tmp_path / "STUDIO.yaml", 2)
    session = tmp_path / "S"
    for argv in (["record", studio, "--session", session, "--frames", 20, "--host", "h1"],
                 ["session", "info", session], ["session", "verify", session],
                 ["session", "export", session, "--images", tmp_path / "png"]):
        assert watched(capsys, *argv).findings == [], argv
    assert len(list((tmp_path / "png" / "cam01").glob("*.png"))) == 20


def _render_calibration_capture(root: Path) -> None:
    from tests.calibrate.conftest import render_capture

    render_capture(root, 512)


# the watch's thread is this process's second thread when calibrate forks its detection
# workers; it holds no lock a child needs (it only reads /proc)
@pytest.mark.filterwarnings("ignore:This process .* is multi-threaded:DeprecationWarning")
def test_calibrate_opens_no_socket(tmp_path, capsys):
    """The 6-camera capture of the calibration tests (rendered in a child process: an EGL
    context in this one would break the torch tests that follow it)."""
    capture = tmp_path / "capture"
    proc = mp.get_context("spawn").Process(target=_render_calibration_capture, args=(capture,))
    proc.start()
    proc.join()
    assert proc.exitcode == 0
    watch = watched(capsys, "calibrate", capture, "--board", capture / "board.yaml",
                    "-o", tmp_path / "calibration.yaml", "--workers", "2")
    assert watch.findings == []
    assert len(watch.processes) > 1  # the detection workers were watched too


# the pipeline of the training tests, each command watched: keypoints -> dataset -> train ->
# track; the training set is small (4 cameras x 6 frames, 32 px crops)

@pytest.fixture(scope="module")
def sim_session(tmp_path_factory) -> Path:
    """The small simulated session of the keypoint, dataset and training tests (rendered once
    per run)."""
    from tests.capture.keypoints.simsession import small_session

    return small_session(tmp_path_factory)


@pytest.fixture(scope="module")
def pipeline(sim_session, tmp_path_factory) -> dict:
    session = sim_session
    gt = session / "ground_truth"
    root = tmp_path_factory.mktemp("security")
    subject = root / "subject"  # a hostile subject name: the model's copy is MODEL/subject
    shutil.copytree(gt / "subject", subject)
    head = load_yaml(subject / "subject.yaml")
    head["name"] = "../../escaped"
    (subject / "subject.yaml").write_text(dump_yaml(head))
    from tests.deepcap.train.conftest import tiny_config

    cfg = tiny_config().to_dict()
    cfg["posenet"]["stages"] = cfg["posenet"]["stages"][:1]
    cfg["posenet"]["stages"][0]["iterations"] = 2
    (root / "tiny.yaml").write_text(dump_yaml(cfg))
    runs: dict[str, list[str]] = {}

    def run(name: str, *argv) -> None:
        with NetWatch() as watch:
            code = main([str(a) for a in argv])
        assert code == 0, (name, code)
        runs[name] = watch.findings

    run("keypoints", "keypoints", session, "-o", root / "kp.npz", "--detector", "truth",
        "--truth", gt / "landmarks2d.npz", "--noise-px", "1")
    run("dataset", "dataset", session, "-o", root / "dataset", "--keypoints", root / "kp.npz",
        "--masks", gt / "masks", "--subject", gt / "subject",
        "--calibration", gt / "calibration.yaml", "--input-size", "32", "--dt-size", "32",
        "--frames-per-shard", "3")
    run("train", "train", root / "dataset", "-o", root / "work" / "model", "--config",
        root / "tiny.yaml", "--stage", "posenet", "--device", "cpu", "--subject", subject)
    run("track", "track", root / "dataset", "-o", root / "track", "--frames", "0:1",
        "--iterations", "2", "--first-iterations", "2", "--device", "cpu")
    return {"root": root, "session": session, "dataset": root / "dataset",
            "model": root / "work" / "model", "config": root / "tiny.yaml",
            "keypoints": root / "kp.npz", "runs": runs}


def test_keypoints_dataset_train_and_track_open_no_socket(pipeline):
    """TensorBoard's SummaryWriter writes event files only (the train run is watched)."""
    assert pipeline["runs"] == {"keypoints": [], "dataset": [], "train": [], "track": []}
    assert list((pipeline["model"] / "logs").glob("events.out.tfevents.*"))


def test_the_model_copies_a_hostile_named_subject_into_its_own_folder(pipeline):
    model = pipeline["model"]
    assert load_yaml(model / "model.yaml")["subject"]["name"] == "../../escaped"
    assert (model / "subject" / "subject.yaml").is_file()
    assert tree(model.parent) == {"model"} | {f"model/{p}" for p in tree(model)}
    assert not list(pipeline["root"].parent.rglob("escaped"))


# ----------------------------------------------------- names cannot escape their folders

def _calibration(path: Path, n: int = 2) -> Path:
    from rig.drivers.simulated.studio_rig import StudioRigConfig, make_studio_rig
    from rig.formats.studio import write_calibration

    rig = make_studio_rig(StudioRigConfig(n_cameras=n, image_size=(64, 48)),
                          rng=np.random.default_rng(0))
    write_calibration(rig, path)
    return path


def _rename_first_camera(src: Path, dst: Path, name: str) -> Path:
    d = load_yaml(src)
    d["cameras"][0]["name"] = name
    dst.write_text(dump_yaml(d))
    return dst


def test_hostile_camera_names_in_a_calibration_file(tmp_path, capsys):
    """Camera names become OUT/<camera>/ (studio sim session --rig, key, dataset, template)
    and <i>-<camera>.cameramodel (studio rig convert --to mrcal): refused when the file is
    read, and by the mrcal writer."""
    from rig.camera import Camera
    from rig.errors import StudioError
    from rig.formats.mrcal_model import write_mrcal
    from rig.formats.studio import read_calibration
    from rig.rig import Rig

    work = tmp_path / "work"
    work.mkdir()
    good = _calibration(tmp_path / "good.yaml")
    before = tree(tmp_path)
    for name in hostile_names(tmp_path):
        bad = _rename_first_camera(good, work / "cal.yaml", name)
        with pytest.raises(FileFormatError, match="field 'name'") as err:
            read_calibration(bad)
        assert repr(name)[:40] in str(err.value) and "\n" not in str(err.value)
        one_line_error(capsys, main(["rig", "convert", str(bad), "-o", str(work / "models"),
                                     "--to", "mrcal"]), str(bad), repr(name)[:40])
        # PNG folders OUT/<camera>/: '../escaped' wrote OUT/../escaped/000000.png before
        one_line_error(capsys, main(["sim", "session", str(work / "out"), "--rig", str(bad),
                                     "--frames", "1", "--format", "images"]),
                       str(bad), repr(name)[:40])
        # the other rig formats may name cameras by paths (COLMAP: an image's name minus its
        # extension, 'cam00/000000'); the one writer of per-camera files refuses them
        with pytest.raises(StudioError, match="usable in a file name"):
            write_mrcal(Rig([Camera(name, (64, 48), np.eye(3))]), work / "models")
    assert tree(tmp_path) == before | {"work/cal.yaml"}


def test_hostile_camera_names_in_a_studio_config_and_hostile_hosts(tmp_path, capsys):
    from tests.capture.simstudio import write_studio_yaml

    work = tmp_path / "work"
    work.mkdir()
    studio = write_studio_yaml(tmp_path / "STUDIO.yaml", 2)
    before = tree(tmp_path)
    for name in hostile_names(tmp_path):
        bad = _rename_first_camera(studio, work / "studio.yaml", name)
        code = main(["record", str(bad), "--session", str(work / "S"), "--frames", "2",
                     "--host", "h"])
        one_line_error(capsys, code, str(bad), repr(name)[:40])
        if name:  # an empty --host is no --host: this machine's name
            code = main(["record", str(studio), "--session", str(work / "S"), "--frames", "2",
                         "--host", name])
            one_line_error(capsys, code, "host")
    assert tree(tmp_path) == before | {"work/studio.yaml"}


def test_hostile_camera_names_in_a_session_manifest(tmp_path, capsys):
    from tests.capture.simstudio import write_studio_yaml

    studio = write_studio_yaml(tmp_path / "STUDIO.yaml", 2)
    session = tmp_path / "S"
    assert main(["record", str(studio), "--session", str(session), "--frames", "3",
                 "--host", "h"]) == 0
    capsys.readouterr()
    manifest = session / "parts" / "h" / "manifest.json"
    good = json.loads(manifest.read_text())
    before = tree(tmp_path)
    for name in hostile_names(tmp_path):
        for key in ("cameras", "rig_cameras"):
            m = json.loads(json.dumps(good))
            m[key][0] = name
            manifest.write_text(json.dumps(m))
            for argv in (["info"], ["verify"], ["verify", "--repair"],
                         ["export", "--images", str(tmp_path / "png")]):
                code = main(["session", argv[0], str(session), *argv[1:]])
                one_line_error(capsys, code, str(manifest), key)
    assert tree(tmp_path) == before


def test_hostile_camera_names_in_keypoints_and_datasets(pipeline, tmp_path, capsys):
    """keypoints.npz's ``cameras`` (the OpenPose export writes FOLDER/<camera>/) and
    dataset.yaml's ``cameras``: refused by their readers, through `studio dataset` and
    `studio track`."""
    from rig.formats.keypoints import read_keypoints

    session, gt = pipeline["session"], pipeline["session"] / "ground_truth"
    dataset = tmp_path / "dataset"
    shutil.copytree(pipeline["dataset"], dataset)
    good_manifest = load_yaml(dataset / "dataset.yaml")
    with np.load(pipeline["keypoints"], allow_pickle=False) as z:
        arrays = dict(z)
    before = tree(tmp_path)
    for name in hostile_names(tmp_path):
        kp = tmp_path / "kp.npz"
        cams = [str(c) for c in arrays["cameras"]]
        np.savez(kp, **{**arrays, "cameras": np.array([name, *cams[1:]])})
        with pytest.raises(FileFormatError, match="camera name"):
            read_keypoints(kp)
        code = main(["dataset", str(session), "-o", str(tmp_path / "ds"), "--keypoints",
                     str(kp), "--masks", str(gt / "masks"), "--subject", str(gt / "subject"),
                     "--calibration", str(gt / "calibration.yaml")])
        one_line_error(capsys, code, str(kp), repr(name)[:40])
        kp.unlink()
        m = json.loads(json.dumps(good_manifest))
        m["cameras"][0] = name
        (dataset / "dataset.yaml").write_text(dump_yaml(m))
        code = main(["track", str(dataset), "-o", str(tmp_path / "result"), "--frames", "0:1",
                     "--device", "cpu"])
        one_line_error(capsys, code, str(dataset / "dataset.yaml"), "cameras")
    (dataset / "dataset.yaml").write_text(dump_yaml(good_manifest))
    assert tree(tmp_path) == before


def test_a_hostile_subject_name(sim_session, tmp_path, capsys):
    """`studio template --name` is refused before any work; the subject reader and writer
    refuse a name that is not one plain name."""
    from rig.formats.subject import read_subject, write_subject

    work = tmp_path / "work"
    work.mkdir()
    shutil.copytree(sim_session / "ground_truth" / "subject", tmp_path / "subject")
    subject = read_subject(tmp_path / "subject")
    before = tree(tmp_path)
    for name in hostile_names(tmp_path):
        code = main(["template", str(work / "tpose"), "--calibration", str(work / "cal.yaml"),
                     "-o", str(work / "subject"), "--name", name])
        one_line_error(capsys, code, "--name", repr(name)[:40])
        subject.name = name
        with pytest.raises(FileFormatError, match="subject.yaml: field 'name'"):
            write_subject(subject, work / "subject")
        head = load_yaml(tmp_path / "subject" / "subject.yaml")
        shutil.copytree(tmp_path / "subject", work / "copy")
        (work / "copy" / "subject.yaml").write_text(dump_yaml({**head, "name": name}))
        with pytest.raises(FileFormatError, match="field 'name'"):
            read_subject(work / "copy")
        shutil.rmtree(work / "copy")
    assert tree(tmp_path) == before


def test_hostile_names_in_a_model_manifest(pipeline, tmp_path, capsys):
    """model.yaml's subject folder and weights files (`studio infer`, `finetune` and
    `export` read them, finetune copies the subject folder): names inside the model folder."""
    from deepcap.networks.model import load_model

    model = tmp_path / "model"
    shutil.copytree(pipeline["model"], model)
    good = load_yaml(model / "model.yaml")
    before = tree(tmp_path)
    for name in [*hostile_names(tmp_path), None, 3]:
        for key in ("subject.folder", "networks.posenet.file"):
            m = json.loads(json.dumps(good))
            outer, inner = key.rsplit(".", 1)
            target = m
            for k in outer.split("."):
                target = target[k]
            target[inner] = name
            (model / "model.yaml").write_text(dump_yaml(m))
            with pytest.raises(FileFormatError, match=f"field '{key}'"):
                load_model(model)
            code = main(["export", str(model), "--to", "onnx", "-o", str(tmp_path / "onnx")])
            one_line_error(capsys, code, str(model / "model.yaml"), key)
    (model / "model.yaml").write_text(dump_yaml(good))
    assert tree(tmp_path) == before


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
