"""bench/run_all.py finds the benchmarks it can run (``main(out_dir, quick)``) and skips the
others; the calibration benchmark is one of them."""

from __future__ import annotations

from bench.run_all import BenchRun, discover, has_main, print_summary


def test_has_main_wants_out_dir_and_quick(tmp_path):
    ok = tmp_path / "bench_a.py"
    ok.write_text("def main(out_dir, quick=False):\n    return {}\n")
    other = tmp_path / "bench_b.py"
    other.write_text("def main(argv=None):\n    return 0\n")
    none = tmp_path / "bench_c.py"
    none.write_text("x = 1\n")
    assert has_main(ok) and not has_main(other) and not has_main(none)
    assert discover(tmp_path) == [("bench_a", True), ("bench_b", False), ("bench_c", False)]


def test_the_calibration_benchmark_is_runnable(capsys):
    found = dict(discover())
    assert found["bench_calibration"] is True
    print_summary([BenchRun("bench_calibration", "ok", 1.5, ["calibration.json"],
                            {"triangulation_ratio": 0.35, "error_target_met": True})])
    out = capsys.readouterr().out
    assert "bench_calibration" in out and "triangulation_ratio = 0.35" in out
    assert "error_target_met = yes" in out


def test_a_command_line_main_runs_through_bench(tmp_path):
    from bench.run_all import entry_point

    cli = tmp_path / "bench_d.py"
    cli.write_text("def main(argv=None):\n    return 0\n\n"
                   "def bench(out_dir, quick=False):\n    return main([])\n")
    assert entry_point(cli) == "bench" and has_main(cli)


def test_make_bench_runs_every_benchmark():
    """No benchmark is left out of ``make bench`` (the recorder and renderer were)."""
    assert all(runnable for _, runnable in discover()), discover()


def test_each_run_collects_only_what_it_wrote(tmp_path, monkeypatch):
    """Two fake benchmarks run one after the other: the second's row holds its own file and
    figures, not the first's written a moment before."""
    import bench.run_all as ra

    pkg = tmp_path / "bench"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    for name, fig in (("bench_x", 1), ("bench_y", 2)):
        (pkg / f"{name}.py").write_text(
            "import json\nfrom pathlib import Path\n"
            "def main(out_dir, quick=False):\n"
            f"    (Path(out_dir) / '{name}.json').write_text(json.dumps("
            f"{{'summary': {{'{name} figure': {fig}}}}}))\n")
    monkeypatch.setattr(ra, "BENCH_DIR", pkg)
    monkeypatch.setattr(ra, "REPO", tmp_path)
    out = tmp_path / "results"
    out.mkdir()
    a = ra.run_one("bench_x", out, True, 60)
    b = ra.run_one("bench_y", out, True, 60)
    assert a.status == b.status == "ok"
    assert a.files == ["bench_x.json"] and b.files == ["bench_y.json"]
    assert b.summary == {"bench_y figure": 2}
    md = ra.summary_markdown([a, b], {"cpu": "test cpu", "cpus": 2, "python": "3.12"}, True)
    assert "| bench_y | ok |" in md and "bench_y figure | 2 |" in md and "test cpu" in md


def test_a_partial_run_keeps_the_other_modules_rows(tmp_path):
    """``--only`` reruns some modules; the table keeps the others' latest rows, marked."""
    import json

    from bench.run_all import keep_earlier

    summary = tmp_path / "summary.json"
    summary.write_text(json.dumps({"runs": [
        {"module": "bench_a", "status": "ok", "seconds": 3.0, "files": ["a.json"],
         "summary": {"a": 1}},
        {"module": "bench_b", "status": "ok", "seconds": 4.0, "files": ["b.json"],
         "summary": {"b": 2}},
        {"module": "bench_gone", "status": "ok", "seconds": 1.0, "files": [], "summary": {}}]}))
    fresh = [BenchRun("bench_b", "ok", 5.0, ["b.json"], {"b": 3})]
    rows = keep_earlier(summary, fresh, {"bench_a", "bench_b"})
    assert [r.module for r in rows] == ["bench_a", "bench_b"]
    assert rows[0].status == "ok (earlier run)" and rows[0].summary == {"a": 1}
    assert rows[1].summary == {"b": 3}  # the new run wins
    assert keep_earlier(tmp_path / "missing.json", fresh, {"bench_b"}) == fresh
