"""Loaded by a Python process started with this folder on ``PYTHONPATH`` (tests/crashkill.py):
counts the file-system changes the process makes under ``$STUDIO_CRASH_ROOT`` and, with
``$STUDIO_CRASH_AT=k``, kills itself (its whole process group) with SIGKILL just before the
k-th one happens (with ``$STUDIO_CRASH_PARENT_ONLY``, itself alone: its worker processes
live on, unless they see to dying with it).

A change is a Python audit event: ``open`` for writing (``open()``, ``os.open``,
``tempfile.mkstemp``), ``os.rename``, ``os.replace``, ``os.remove``, ``os.rmdir``,
``os.mkdir``, ``os.truncate``, ``shutil.rmtree``. The hook runs before the operation, so "killed
at an ``os.replace``" means the temporary file is complete and not yet renamed, "killed at an
``open``" means the file before it is closed and this one not created. Writes into an open file
raise no event: a kill in the middle of a ``write`` is what the timed kills of the tests try.

Every event is logged, tab-separated (``index``, ``event``, ``time.monotonic()``, ``path``), to
``$STUDIO_CRASH_LOG``; a kill logs ``kill`` first. Only the process that loaded the hook first
counts (its pid is put in ``$STUDIO_CRASH_PID``): worker processes it spawns inherit the
variables and stay silent, so the indices are those of a single-process run.
"""

from __future__ import annotations

import os
import signal
import sys
import time

_ROOT = os.environ.get("STUDIO_CRASH_ROOT")
_WRITE_FLAGS = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_APPEND | os.O_TRUNC
_CHANGES = {"os.remove", "os.rmdir", "os.mkdir", "os.truncate", "shutil.rmtree"}


def _install(root: str, log_path: str, at: int | None) -> None:
    root = os.path.abspath(root)
    fd = os.open(log_path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)
    count = [0]
    parent_only = bool(os.environ.get("STUDIO_CRASH_PARENT_ONLY"))

    def under_root(target) -> str | None:
        if target is None or isinstance(target, int):
            return None
        try:
            path = os.path.abspath(os.fsdecode(target))
        except (TypeError, ValueError):
            return None
        return path if path == root or path.startswith(root + os.sep) else None

    def hook(event: str, args: tuple) -> None:
        if event == "open":
            if len(args) < 3 or not isinstance(args[2], int) or not args[2] & _WRITE_FLAGS:
                return
            targets = args[:1]
        elif event in ("os.rename", "os.replace"):
            targets = args[:2]
        elif event in _CHANGES:
            targets = args[:1]
        else:
            return
        paths = [p for p in map(under_root, targets) if p is not None]
        if not paths:
            return
        k = count[0]
        count[0] += 1
        if at is not None and k == at:
            os.write(fd, f"kill\t{event}\t{paths[-1]}\n".encode("utf-8", "surrogateescape"))
            # a session leader: its workers die with it, unless only the parent is to die
            # ($STUDIO_CRASH_PARENT_ONLY: its workers must then end themselves, rig.workers)
            if os.getpgrp() == os.getpid() and not parent_only:
                os.killpg(os.getpgrp(), signal.SIGKILL)
            os.kill(os.getpid(), signal.SIGKILL)
        os.write(fd, f"{k}\t{event}\t{time.monotonic():.6f}\t{paths[-1]}\n".encode(
            "utf-8", "surrogateescape"))

    sys.addaudithook(hook)


if _ROOT and os.environ.get("STUDIO_CRASH_PID", str(os.getpid())) == str(os.getpid()):
    os.environ["STUDIO_CRASH_PID"] = str(os.getpid())
    _at = os.environ.get("STUDIO_CRASH_AT")
    _install(_ROOT, os.environ["STUDIO_CRASH_LOG"], int(_at) if _at else None)
