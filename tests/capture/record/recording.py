"""``studio record`` in a child process, for the crash tests (test_crash.py, test_crash_random.py):
the command line, its environment, a start that reads its status lines on a thread, and the
counts in a status line."""

from __future__ import annotations

import os
import queue
import re
import subprocess
import sys
import threading
from pathlib import Path

REPO = Path(__file__).resolve().parents[3]
_STATUS_RE = re.compile(r"(cam\d\d): (\d+) fr \(wr (\d+)\)")


def studio_cmd(*args: str) -> list[str]:
    return [sys.executable, "-m", "rig.cli.main", "record", *args]


def env() -> dict[str, str]:
    return {**os.environ, "PYTHONDONTWRITEBYTECODE": "1", "PYTHONUNBUFFERED": "1"}


def start_recording(studio: Path, session: Path, *, seconds: str, ring_seconds: float,
                    stderr: int) -> tuple[subprocess.Popen, queue.Queue[str]]:
    """``studio record STUDIO --session SESSION --seconds SECONDS --host h1 --ring-seconds R``
    started from the repository; its stdout lines arrive on the queue (a daemon thread reads
    them). ``stderr``: ``subprocess.PIPE`` or ``subprocess.DEVNULL``."""
    proc = subprocess.Popen(
        studio_cmd(str(studio), "--session", str(session), "--seconds", seconds, "--host", "h1",
                   "--ring-seconds", str(ring_seconds)),
        stdout=subprocess.PIPE, stderr=stderr, text=True, env=env(), cwd=REPO)
    lines: queue.Queue[str] = queue.Queue()
    threading.Thread(target=lambda: [lines.put(x) for x in proc.stdout], daemon=True).start()
    return proc, lines


def status_counts(line: str) -> dict[str, tuple[int, int]]:
    """Camera -> (frames acquired, frames written) of one status line (``cam00: 120 fr (wr
    118)``); empty for any other line."""
    return {c: (int(a), int(w)) for c, a, w in _STATUS_RE.findall(line)}
