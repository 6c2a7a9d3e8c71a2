"""rig.workers: the processes of a pool and of its manager die with the process that started
them (SIGKILLed parent: no orphan goes on writing). The commands killed this way are
tests/test_rerun_equality.py (``test_parent_killed_while_workers_run_...``)."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import pytest

from tests.crashkill import REPO, group_alive

pytestmark = pytest.mark.skipif(not sys.platform.startswith("linux"),
                                reason="PR_SET_PDEATHSIG is Linux's")

PARENT = """
import multiprocessing as mp, os, sys, time
from rig.workers import manager, process_pool

def pid_of_worker(_):
    return os.getpid()

if __name__ == "__main__":
    ctx = mp.get_context(sys.argv[1])
    with manager(ctx) as m, process_pool(2, ctx) as pool:
        m.Queue()  # the manager serves
        pids = sorted(set(pool.map(pid_of_worker, range(8))))
        print(" ".join(map(str, pids)), flush=True)
        pool.submit(time.sleep, 60)
        time.sleep(60)
"""
GONE_S = 5.0
"""How long the kernel and the reaper may take to end the orphans."""


@pytest.mark.parametrize("method", ["spawn", "fork"])
def test_workers_and_manager_die_with_a_killed_parent(method, tmp_path):
    script = tmp_path / "parent.py"
    script.write_text(PARENT)
    proc = subprocess.Popen([sys.executable, str(script), method], cwd=REPO, text=True,
                            stdout=subprocess.PIPE, start_new_session=True,
                            env={**os.environ, "PYTHONPATH": str(REPO)})
    try:
        line = proc.stdout.readline()
        assert line.strip(), "the parent printed no worker"
        assert len(group_alive(proc.pid)) >= 3  # the parent, its workers, the manager
        os.kill(proc.pid, signal.SIGKILL)  # the parent alone
        proc.wait(timeout=10)
        t0 = time.monotonic()
        while group_alive(proc.pid) and time.monotonic() - t0 < GONE_S:
            time.sleep(0.05)
        assert not group_alive(proc.pid), group_alive(proc.pid)
    finally:
        try:
            os.killpg(proc.pid, signal.SIGKILL)
        except ProcessLookupError:
            pass
        proc.stdout.close()


def test_a_worker_whose_parent_is_already_gone_exits(tmp_path):
    code = ("from rig.workers import die_with_parent; import os; "
            "die_with_parent(os.getppid() + 1); print('went on')")
    r = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                       env={**os.environ, "PYTHONPATH": str(REPO)}, timeout=60, check=False)
    assert r.returncode == 1 and "went on" not in r.stdout
