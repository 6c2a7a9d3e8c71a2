"""Worker processes that die with the command that started them.

A ``studio`` command killed with SIGKILL (the OOM killer, ``kill -9`` of its pid) takes no
process of its pool with it: its workers, their ``multiprocessing`` manager and the resource
tracker become orphans. Measured on ``studio dataset --workers 2``: 10 s after the parent was
killed its two workers were still building shards and renaming them into the output folder,
while a rerun would be writing the same folder. So every pool of the suite starts its processes
through :func:`process_pool` and :func:`manager`: on Linux each asks the kernel for SIGKILL when
its parent dies (``prctl(PR_SET_PDEATHSIG)``), and exits at once if the parent is already gone
(the race between ``fork`` and the ``prctl`` call). Elsewhere nothing changes.

The kernel sends the signal when the *thread* that started the child ends, not only the
process: pools must be created and fed (``submit``, ``map``) from a thread that outlives them,
as every pool here is (the main thread). The resource tracker needs nothing: it exits when the
last process holding its pipe is gone.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import signal
import sys
from collections.abc import Callable, Iterator
from concurrent.futures import ProcessPoolExecutor
from multiprocessing.managers import SyncManager

PR_SET_PDEATHSIG = 1

_prctl = None


def _load_prctl():
    """libc's ``prctl``, looked up once in the parent (a forked child then calls it without
    taking the dynamic loader's lock, which another thread may have held at the fork)."""
    global _prctl
    if _prctl is None and sys.platform.startswith("linux"):
        with contextlib.suppress(OSError, AttributeError):
            _prctl = ctypes.CDLL(None, use_errno=True).prctl
    return _prctl


def die_with_parent(parent_pid: int, then: Callable | None = None, args: tuple = ()) -> None:
    """Process initializer: SIGKILL this process when its parent dies (Linux), exit now if
    ``parent_pid`` is no longer its parent; then run ``then(*args)`` (a pool's own
    initializer)."""
    prctl = _load_prctl()
    if prctl is not None:
        prctl(PR_SET_PDEATHSIG, signal.SIGKILL, 0, 0, 0)
    if os.getppid() != parent_pid:
        os._exit(1)  # the parent died before the prctl: nothing to work for
    if then is not None:
        then(*args)


def process_pool(workers: int, ctx, initializer: Callable | None = None,
                 initargs: tuple = ()) -> ProcessPoolExecutor:
    """A :class:`ProcessPoolExecutor` of ``workers`` processes of the multiprocessing context
    ``ctx`` that die with this process (module docstring); ``initializer(*initargs)`` runs in
    each after that."""
    _load_prctl()
    return ProcessPoolExecutor(max_workers=workers, mp_context=ctx, initializer=die_with_parent,
                               initargs=(os.getpid(), initializer, initargs))


@contextlib.contextmanager
def manager(ctx) -> Iterator[SyncManager]:
    """A started :class:`SyncManager` (its queues carry the workers' progress) whose server
    process dies with this process; shut down at the end of the block."""
    _load_prctl()
    m = SyncManager(ctx=ctx)
    m.start(die_with_parent, (os.getpid(),))
    try:
        yield m
    finally:
        m.shutdown()
