"""Run every benchmark: ``python -m bench.run_all --out bench/results [--quick]``.

Each ``bench/bench_*.py`` module with a top-level ``main(out_dir, quick)`` (or, where ``main``
is a command line, ``bench(out_dir, quick)``) runs in its own subprocess (a crash or a leak in
one does not touch the others), writing its JSON under ``--out``; a module with neither is
listed as skipped with the command to run it. Afterwards the JSON files each run wrote (new or
changed while it ran) are collected into ``OUT/summary.json``, and one table of every module's
``summary`` figures, with the machine it ran on, is printed and written to ``OUT/summary.md``
(the table the README shows). Exit status 1 when any benchmark failed. Nothing here asserts a
time.
"""

from __future__ import annotations

import argparse
import ast
import json
import subprocess
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path

from rig.fileio import atomic_write_text

BENCH_DIR = Path(__file__).resolve().parent
REPO = BENCH_DIR.parent
_RUNNER = ("import sys; from pathlib import Path; from bench.{module} import {entry}; "
           "{entry}(Path(sys.argv[1]), sys.argv[2] == '1')")


@dataclass
class BenchRun:
    module: str
    status: str = "skipped"
    """``ok``, ``failed (rc N)``, ``timeout`` or ``skipped (...)``."""
    seconds: float = 0.0
    files: list[str] = field(default_factory=list)
    summary: dict = field(default_factory=dict)


def entry_point(path: Path) -> str | None:
    """``main`` when ``path`` defines ``def main(out_dir, quick, ...)`` at module level, else
    ``bench`` when it defines ``def bench(out_dir, quick, ...)``, else None."""
    tree = ast.parse(path.read_text(), filename=str(path))
    found = set()
    for node in tree.body:
        if isinstance(node, ast.FunctionDef) and node.name in ("main", "bench"):
            names = [a.arg for a in node.args.posonlyargs + node.args.args]
            if names[:2] == ["out_dir", "quick"]:
                found.add(node.name)
    return "main" if "main" in found else "bench" if "bench" in found else None


def has_main(path: Path) -> bool:
    """True when ``path`` can be run by ``make bench`` (:func:`entry_point`)."""
    return entry_point(path) is not None


def discover(bench_dir: Path = BENCH_DIR) -> list[tuple[str, bool]]:
    """(module name, runnable) for every bench_*.py, sorted by name."""
    return [(p.stem, has_main(p)) for p in sorted(bench_dir.glob("bench_*.py"))]


def _stamps(out_dir: Path) -> dict[str, tuple[int, int]]:
    return {p.name: (p.stat().st_mtime_ns, p.stat().st_size) for p in out_dir.glob("*.json")
            if p.name != "summary.json"}


def run_one(module: str, out_dir: Path, quick: bool, timeout_s: float | None) -> BenchRun:
    run = BenchRun(module)
    entry = entry_point(BENCH_DIR / f"{module}.py") or "main"
    before = _stamps(out_dir)
    t0 = time.perf_counter()
    try:
        proc = subprocess.run([sys.executable, "-c",
                               _RUNNER.format(module=module, entry=entry), str(out_dir),
                               "1" if quick else "0"], cwd=REPO, timeout=timeout_s, check=False)
        run.status = "ok" if proc.returncode == 0 else f"failed (rc {proc.returncode})"
    except subprocess.TimeoutExpired:
        run.status = f"timeout ({timeout_s:.0f} s)"
    run.seconds = time.perf_counter() - t0
    for name, stamp in sorted(_stamps(out_dir).items()):  # what this run wrote, nothing older
        if before.get(name) == stamp:
            continue
        run.files.append(name)
        try:
            data = json.loads((out_dir / name).read_text())
        except (OSError, json.JSONDecodeError):
            continue
        if isinstance(data, dict) and isinstance(data.get("summary"), dict):
            run.summary.update(data["summary"])
    return run


def keep_earlier(summary: Path, runs: list[BenchRun], known: set[str]) -> list[BenchRun]:
    """``runs`` plus the rows of an earlier ``summary.json`` for the modules this invocation
    did not run (``--only``), so the table always holds every module's latest figures; a row
    kept from before says so in its status."""
    done = {r.module for r in runs if not r.status.startswith("skipped")}
    try:
        old = json.loads(summary.read_text()).get("runs", [])
    except (OSError, json.JSONDecodeError, AttributeError):
        old = []
    keep = []
    for row in old:
        if not isinstance(row, dict) or row.get("module") in done or row.get("module") not in known:
            continue
        if str(row.get("status", "")).startswith("skipped"):
            continue
        status = str(row.get("status", ""))
        keep.append(BenchRun(row["module"], status if "earlier" in status else
                             f"{status} (earlier run)", float(row.get("seconds", 0.0)),
                             list(row.get("files", [])), dict(row.get("summary", {}))))
    fresh = [r for r in runs if r.module in done or r.module not in {k.module for k in keep}]
    return sorted(fresh + keep, key=lambda r: r.module)


def machine() -> dict:
    """What the figures were measured on."""
    import os
    import platform

    info = {"platform": platform.platform(), "cpus": os.cpu_count(), "python":
            platform.python_version()}
    try:
        with open("/proc/cpuinfo") as f:
            info["cpu"] = next((ln.split(":", 1)[1].strip() for ln in f
                                if ln.startswith("model name")), platform.processor())
    except OSError:
        info["cpu"] = platform.processor()
    try:
        import torch

        info["torch"] = torch.__version__
        info["gpu"] = torch.cuda.get_device_name(0) if torch.cuda.is_available() else None
    except Exception:  # noqa: BLE001 - no torch: the machine line says so
        info["gpu"] = None
    return info


def summary_markdown(runs: list[BenchRun], info: dict, quick: bool) -> str:
    """One Markdown table of every module's summary figures, with the machine."""
    gpu = info.get("gpu") or "no GPU"
    lines = [f"Measured {time.strftime('%Y-%m-%d')} on {info.get('cpu')} ({info.get('cpus')} "
             f"cores), {gpu}, Python {info.get('python')}, torch {info.get('torch', '-')}"
             f"{' (--quick)' if quick else ''}.", "",
             "| benchmark | status | s | figure | value |", "|---|---|---|---|---|"]
    for r in runs:
        items = list(r.summary.items()) or [("-", "-")]
        for i, (k, v) in enumerate(items):
            head = (f"{r.module} | {r.status} | {r.seconds:.0f}" if i == 0 else " | | ")
            lines.append(f"| {head} | {k} | {_fmt(v)} |")
    return "\n".join(lines) + "\n"


def _fmt(value) -> str:
    if isinstance(value, bool):
        return "yes" if value else "no"
    if isinstance(value, float):
        return f"{value:.4g}"
    return str(value)


def print_summary(runs: list[BenchRun]) -> None:
    print(f"\n{'benchmark':24s} {'status':28s} {'seconds':>8s}  files / summary")
    for r in runs:
        files = ", ".join(r.files) or "-"
        print(f"{r.module:24s} {r.status:28s} {r.seconds:8.1f}  {files}")
        for key, value in r.summary.items():
            print(f"{'':63s}{key} = {_fmt(value)}")


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("bench/results"), help="output folder")
    ap.add_argument("--quick", action="store_true", help="the benchmarks' quick mode")
    ap.add_argument("--only", nargs="*", default=None, help="run only these modules")
    ap.add_argument("--timeout", type=float, default=None, help="seconds per benchmark")
    args = ap.parse_args(argv)
    out_dir = args.out.resolve()
    out_dir.mkdir(parents=True, exist_ok=True)
    runs = []
    for module, runnable in discover():
        if args.only is not None and module not in args.only:
            continue
        if not runnable:
            runs.append(BenchRun(module, f"skipped (python -m bench.{module})"))
            continue
        print(f"=== {module}", flush=True)
        runs.append(run_one(module, out_dir, args.quick, args.timeout))
    collected = {}
    for r in runs:
        for name in r.files:
            collected[name] = json.loads((out_dir / name).read_text())
    info = machine()
    runs = keep_earlier(out_dir / "summary.json", runs, {m for m, _ in discover()})
    atomic_write_text(out_dir / "summary.json", json.dumps(
        {"machine": info, "quick": args.quick, "runs": [r.__dict__ for r in runs],
         "results": collected}, indent=2) + "\n")
    md = summary_markdown(runs, info, args.quick)
    atomic_write_text(out_dir / "summary.md", md)
    print_summary(runs)
    print(f"\n{md}wrote {out_dir / 'summary.md'} and {out_dir / 'summary.json'}")
    return 1 if any(r.status.startswith(("failed", "timeout")) for r in runs) else 0


if __name__ == "__main__":
    sys.exit(main())
