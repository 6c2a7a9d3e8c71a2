"""Kill a ``studio`` command with SIGKILL part-way, run it again, and compare its output folder
with that of an uninterrupted run (issue 17: "killed anywhere, a rerun resumes and the result
equals an uninterrupted run").

Two ways to kill:

- at a chosen file-system change (:func:`run` with ``kill_at``): ``crash_site/sitecustomize.py``
  counts the changes the command makes under its output folder (opens for writing, renames,
  removals, new folders) and SIGKILLs the process group just before the chosen one. The
  reference run (``kill_at=None``) lists them, so a test can kill at every one or at a seeded
  sample, the same moment on every run;
- after a delay (:func:`run_killed_after`): SIGKILL from the test at a wall-clock moment, which
  can land inside a ``write`` (a torn file, which an atomic writer must never show).

The comparison (:func:`canonical`, :func:`differences`) reads each file by its kind (``.npz``,
``.npy`` arrays, YAML, JSON, JSON lines, bytes otherwise), after dropping the fields a test names
as volatile (wall-clock times, creation stamps).
"""

from __future__ import annotations

import fnmatch
import json
import math
import os
import re
import signal
import subprocess
import sys
import tempfile
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

SITE = Path(__file__).parent / "crash_site"
REPO = Path(__file__).resolve().parents[1]


@dataclass
class Run:
    """What one run of a command did."""

    argv: list[str]
    returncode: int
    stdout: str
    stderr: str
    seconds: float
    events: list[tuple[int, str, str]]
    """``(index, event, absolute path)`` of each change under the watched folder, in order
    (empty without ``root``)."""
    active_s: float = 0.0
    """Seconds from the first change under the watched folder to the last."""
    killed: tuple[str, str] | None = None
    """``(event, path)`` the hook killed the process at."""
    orphans: list[str] = field(default_factory=list)
    """Processes of the command still alive ``LINGER_S`` after only its parent was killed."""

    def describe(self) -> str:
        return (f"studio {' '.join(self.argv)}: exit {self.returncode} after "
                f"{self.seconds:.1f} s\nstdout: {self.stdout[-1500:]}\n"
                f"stderr: {self.stderr[-3000:]}")


def env() -> dict[str, str]:
    """The commands' environment: one thread per library (the same floating-point sums in every
    run), no debug tracebacks."""
    e = {k: v for k, v in os.environ.items() if not k.startswith("STUDIO_")}
    e.update(OMP_NUM_THREADS="1", MKL_NUM_THREADS="1", OPENBLAS_NUM_THREADS="1",
             PYTHONDONTWRITEBYTECODE="1", PYTHONUNBUFFERED="1")
    return e


def studio(argv: list[str]) -> list[str]:
    return [sys.executable, "-m", "rig.cli.main", *map(str, argv)]


def run(argv: list, *, root: Path | None = None, kill_at: int | None = None,
        timeout_s: float = 600.0, parent_only: bool = False) -> Run:
    """Run ``studio argv`` in its own process group; with ``root``, list its changes under
    ``root`` and (``kill_at``) SIGKILL it just before change number ``kill_at`` (its whole
    process group, or with ``parent_only`` the command's own process: then :attr:`Run.orphans`
    lists the processes of the group still alive ``LINGER_S`` later, which are killed)."""
    argv = [str(a) for a in argv]
    with tempfile.TemporaryDirectory(prefix="crashkill-") as tmp:
        log = Path(tmp) / "events.log"
        e = env()
        if root is not None:
            e.update(STUDIO_CRASH_ROOT=str(root), STUDIO_CRASH_LOG=str(log),
                     PYTHONPATH=os.pathsep.join([str(SITE), *filter(None, [e.get("PYTHONPATH")])]))
            if kill_at is not None:
                e["STUDIO_CRASH_AT"] = str(kill_at)
            if parent_only:
                e["STUDIO_CRASH_PARENT_ONLY"] = "1"
        t0 = time.monotonic()
        # files, not pipes: workers that outlive a killed parent may hold them open
        with open(Path(tmp) / "out", "w+") as out, open(Path(tmp) / "err", "w+") as err:
            proc = subprocess.Popen(studio(argv), env=e, cwd=REPO, stdout=out, stderr=err,
                                    text=True, start_new_session=True)
            try:
                proc.wait(timeout=timeout_s)
            finally:
                orphans = reap_group(proc.pid) if parent_only else []
            out.seek(0)
            err.seek(0)
            stdout, stderr = out.read(), err.read()
        seconds = time.monotonic() - t0
        events, killed, times = [], None, []
        if log.is_file():
            for line in log.read_text(encoding="utf-8", errors="surrogateescape").splitlines():
                k, event, rest = line.split("\t", 2)
                if k == "kill":
                    killed = (event, rest)
                else:
                    t, path = rest.split("\t", 1)
                    events.append((int(k), event, path))
                    times.append(float(t))
    active = times[-1] - times[0] if times else 0.0
    return Run(argv, proc.returncode, stdout, stderr, seconds, events, active, killed, orphans)


LINGER_S = 5.0
"""How long the processes of a command whose parent was killed may take to end."""


def group_alive(pgid: int) -> list[str]:
    """The live (not zombie) processes of process group ``pgid``: ``pid command`` each."""
    alive = []
    for d in Path("/proc").iterdir():
        if not d.name.isdigit():
            continue
        try:
            fields = (d / "stat").read_text().rsplit(")", 1)[1].split()
            cmd = (d / "cmdline").read_bytes().replace(b"\0", b" ").decode(errors="replace")
        except OSError:
            continue
        if int(fields[2]) == pgid and fields[0] != "Z":  # fields: state, ppid, pgrp, ...
            alive.append(f"{d.name} {cmd.strip()[:160]}")
    return alive


def reap_group(pgid: int, linger_s: float = LINGER_S) -> list[str]:
    """Wait up to ``linger_s`` for process group ``pgid`` (a killed command's workers) to end;
    returns what was still alive then (and kills it, so that it disturbs nothing after)."""
    t0 = time.monotonic()
    while True:
        alive = group_alive(pgid)
        if not alive or time.monotonic() - t0 > linger_s:
            break
        time.sleep(0.05)
    if alive:
        try:
            os.killpg(pgid, signal.SIGKILL)
        except ProcessLookupError:
            pass
    return alive


def run_parent_killed(argv: list, started: Callable[[], bool], *, timeout_s: float = 600.0
                      ) -> Run:
    """Start ``studio argv``, SIGKILL its own process (not its workers) once ``started()`` is
    true (polled every 5 ms; e.g. a worker's first output is there), if it is still running;
    :attr:`Run.orphans` lists its processes still alive ``LINGER_S`` later."""
    argv = [str(a) for a in argv]
    t0 = time.monotonic()
    with tempfile.TemporaryFile("w+") as err:  # a file, not a pipe: orphans may hold it
        proc = subprocess.Popen(studio(argv), env=env(), cwd=REPO, stdout=subprocess.DEVNULL,
                                stderr=err, text=True, start_new_session=True)
        while not started() and proc.poll() is None and time.monotonic() - t0 < timeout_s:
            time.sleep(0.005)
        if proc.poll() is None:
            os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=timeout_s)
        orphans = reap_group(proc.pid)
        err.seek(0)
        return Run(argv, proc.returncode, "", err.read(), time.monotonic() - t0, [],
                   orphans=orphans)


def run_killed_after(argv: list, delay_s: float, *, started: Path | None = None,
                     timeout_s: float = 600.0) -> Run:
    """Start ``studio argv``, SIGKILL its process group ``delay_s`` after the start, or after
    ``started`` appeared (its first output: the kill lands in the work, not the imports), if it
    is still running; wait for it."""
    argv = [str(a) for a in argv]
    t0 = time.monotonic()
    proc = subprocess.Popen(studio(argv), env=env(), cwd=REPO, stdout=subprocess.DEVNULL,
                            stderr=subprocess.PIPE, text=True, start_new_session=True)
    while started is not None and not started.exists() and proc.poll() is None:
        if time.monotonic() - t0 > timeout_s:
            break
        time.sleep(0.005)
    try:
        proc.wait(timeout=delay_s)
    except subprocess.TimeoutExpired:
        os.killpg(proc.pid, signal.SIGKILL)
    _, err = proc.communicate(timeout=timeout_s)
    return Run(argv, proc.returncode, "", err, time.monotonic() - t0, [])


# ----------------------------------------------------------------------------- comparing
def files(root: Path) -> dict[str, Path]:
    """Every file under ``root`` by its relative POSIX path (hidden ones included)."""
    if not root.exists():
        return {}
    return {p.relative_to(root).as_posix(): p for p in sorted(root.rglob("*")) if p.is_file()}


def hidden(rel: str) -> bool:
    """A path with a component that starts with a dot (temporaries, a job's private state)."""
    return any(part.startswith(".") for part in rel.split("/"))


def temporaries(root: Path) -> list[str]:
    """Files and folders under ``root`` whose name marks a temporary (``*.tmp*``)."""
    if not root.exists():
        return []
    return sorted(p.relative_to(root).as_posix() for p in root.rglob("*") if ".tmp" in p.name)


def _drop(value, dotted: str):
    head, _, rest = dotted.partition(".")
    if isinstance(value, dict) and head in value:
        if rest:
            value[head] = _drop(value[head], rest)
        else:
            del value[head]
    elif isinstance(value, list) and head == "*":
        value = [_drop(v, rest) if rest else v for v in value]
    return value


def canonical(path: Path, drop: tuple[str, ...] = ()):
    """The content of ``path`` by its kind, without the dotted keys ``drop`` (``a.b``; ``*`` for
    every element of a list, e.g. ``*.steps_per_s`` of a JSON-lines file). Arrays of an ``.npz``
    are its top-level keys. Other files are bytes; there a ``drop`` of ``re:PATTERN`` blanks
    what the regular expression matches (a time in an HTML page)."""
    from rig.formats.yamlio import load_yaml

    name = path.name
    patterns = [d[3:] for d in drop if d.startswith("re:")]
    if patterns:
        data = path.read_bytes()
        for pattern in patterns:
            data = re.sub(pattern.encode(), b"~", data)
        return data
    if name.endswith(".npz"):
        with np.load(path, allow_pickle=False) as z:
            value = {k: z[k] for k in z.files}
    elif name.endswith(".npy"):
        value = np.load(path, allow_pickle=False)
    elif name.endswith((".yaml", ".yml")) and not name.endswith(".opencv.yml"):
        value = load_yaml(path)
    elif name.endswith(".json"):
        value = json.loads(path.read_text(encoding="utf-8"))
    elif name.endswith(".jsonl"):
        value = [json.loads(ln) for ln in path.read_text(encoding="utf-8").splitlines()]
    else:
        return path.read_bytes()
    for key in drop:
        value = _drop(value, key)
    return value


def differences(a, b, where: str = "") -> list[str]:
    """Where ``a`` and ``b`` differ (NaN equals NaN; arrays by dtype, shape and every bit)."""
    if isinstance(a, np.ndarray) or isinstance(b, np.ndarray):
        if not (isinstance(a, np.ndarray) and isinstance(b, np.ndarray)):
            return [f"{where}: array against {type(b).__name__}"]
        if a.dtype != b.dtype or a.shape != b.shape:
            return [f"{where}: {a.dtype}{a.shape} against {b.dtype}{b.shape}"]
        same = (np.array_equal(a, b, equal_nan=True) if a.dtype.kind in "fc"
                else np.array_equal(a, b))
        if not same:
            n = int((a != b).sum()) if a.dtype.kind not in "fc" else int(
                (~((a == b) | (np.isnan(a) & np.isnan(b)))).sum())
            return [f"{where}: {n} of {a.size} elements differ"]
        return []
    if isinstance(a, dict) and isinstance(b, dict):
        out = [f"{where}.{k}: only in one" for k in sorted(set(a) ^ set(b), key=str)]
        for k in a:
            if k in b:
                out += differences(a[k], b[k], f"{where}.{k}")
        return out
    if isinstance(a, list) and isinstance(b, list):
        if len(a) != len(b):
            return [f"{where}: {len(a)} against {len(b)} items"]
        return [d for i, (x, y) in enumerate(zip(a, b)) for d in differences(x, y, f"{where}[{i}]")]
    if isinstance(a, float) and isinstance(b, float) and math.isnan(a) and math.isnan(b):
        return []
    if type(a) is not type(b) or a != b:
        return [f"{where}: {_shown(a)} against {_shown(b)}"]
    return []


def _shown(v) -> str:
    return f"{len(v)} bytes" if isinstance(v, bytes) else repr(v)[:80]


def drops_for(rel: str, volatile: dict[str, tuple[str, ...]]) -> tuple[str, ...]:
    return tuple(k for pattern, keys in volatile.items() if fnmatch.fnmatch(rel, pattern)
                 for k in keys)


def matches(rel: str, patterns: tuple[str, ...]) -> bool:
    return any(fnmatch.fnmatch(rel, p) for p in patterns)


def compare_trees(got: Path, want: Path, *, volatile: dict[str, tuple[str, ...]],
                  skip: tuple[str, ...] = ()) -> list[str]:
    """The differences between two output folders: files only in one (hidden ones included),
    and every shared file's content (less the ``volatile`` keys of the files they match);
    ``skip``: path patterns not compared."""
    g = {r: p for r, p in files(got).items() if not matches(r, skip)}
    w = {r: p for r, p in files(want).items() if not matches(r, skip)}
    out = [f"{r}: only in the resumed run" for r in sorted(set(g) - set(w))]
    out += [f"{r}: missing after the rerun" for r in sorted(set(w) - set(g))]
    for r in sorted(set(g) & set(w)):
        d = drops_for(r, volatile)
        out += [f"{r}{x}" for x in differences(canonical(g[r], d), canonical(w[r], d))]
    return out
