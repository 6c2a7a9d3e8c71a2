"""Run a ``studio`` command in its own process and report every path under a ``ground_truth``
folder it opened, listed or decoded (issue 14: no stage reads the simulator's truth unless the
user passes it with ``--truth``).

The hook is ``truth_audit_site/sitecustomize.py``, put on ``PYTHONPATH`` so that the command and
every worker process it starts load it. :meth:`AuditedRun.truth_reads` leaves out the paths
under the value of each ``--truth`` option of the command line.
"""

from __future__ import annotations

import os
import subprocess
import sys
import tempfile
from dataclasses import dataclass
from pathlib import Path

SITE = Path(__file__).parent / "truth_audit_site"


@dataclass
class AuditedRun:
    """What one audited command did."""

    argv: list[str]
    returncode: int
    stdout: str
    stderr: str
    accesses: list[tuple[str, str, str]]
    """``(event, mode, absolute path)`` of every access under a ``ground_truth`` folder, in
    order, of the command and its workers; ``mode`` is the ``open`` mode (``None`` for
    ``os.open`` and for listings)."""

    def allowed(self) -> list[Path]:
        """The ``--truth`` values of the command line, as absolute paths."""
        return [Path(os.path.abspath(v)) for v in truth_values(self.argv)]

    def truth_reads(self) -> list[str]:
        """The accessed paths that no ``--truth`` option names (each once, in order)."""
        allowed = self.allowed()
        out: list[str] = []
        for _, _, path in self.accesses:
            p = Path(path)
            if not any(p == a or a in p.parents for a in allowed) and path not in out:
                out.append(path)
        return out

    def describe(self) -> str:
        return (f"studio {' '.join(self.argv)} (exit {self.returncode}) read the simulator's "
                f"truth without --truth: {self.truth_reads()}\nstderr: {self.stderr[-2000:]}")


def truth_values(argv: list[str]) -> list[str]:
    """Values of ``--truth X`` and ``--truth=X`` in ``argv``."""
    out = []
    for i, a in enumerate(argv):
        if a == "--truth" and i + 1 < len(argv):
            out.append(argv[i + 1])
        elif a.startswith("--truth="):
            out.append(a.split("=", 1)[1])
    return out


def run_audited(command: list[str], *, timeout_s: float = 900.0, display_argv: list[str] |
                None = None) -> AuditedRun:
    """Run ``command`` (a full command line) with the audit hook in every Python process."""
    with tempfile.TemporaryDirectory(prefix="truth-audit-") as logs:
        env = dict(os.environ)
        env["STUDIO_TRUTH_AUDIT"] = logs
        env["PYTHONPATH"] = os.pathsep.join([str(SITE), *filter(None, [env.get("PYTHONPATH")])])
        proc = subprocess.run(command, env=env, capture_output=True, text=True,
                              timeout=timeout_s, check=False)
        accesses = []
        for log in sorted(Path(logs).glob("*.log")):
            for line in log.read_text(encoding="utf-8", errors="surrogateescape").splitlines():
                event, mode, path = line.split("\t", 2)
                accesses.append((event, mode, path))
    return AuditedRun(display_argv if display_argv is not None else command, proc.returncode,
                      proc.stdout, proc.stderr, accesses)


def run_studio(argv: list[str], *, timeout_s: float = 900.0) -> AuditedRun:
    """``studio ARGV`` in its own process (as ``studio demo`` runs its stages), audited."""
    return run_audited([sys.executable, "-m", "rig.cli.main", *argv], timeout_s=timeout_s,
                       display_argv=list(argv))


def run_python(code: str) -> AuditedRun:
    """``python -c CODE``, audited (the hook's own tests)."""
    return run_audited([sys.executable, "-c", code], timeout_s=120.0)
