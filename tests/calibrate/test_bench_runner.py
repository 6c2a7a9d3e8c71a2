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


def _fake_benchmarks(tmp_path, monkeypatch, sources: dict[str, str]):
    """A ``bench`` package of the given modules (name -> source) where the runner looks, and
    the empty results folder it writes to."""
    import bench.run_all as ra

    pkg = tmp_path / "bench"
    pkg.mkdir()
    (pkg / "__init__.py").write_text("")
    for name, source in sources.items():
        (pkg / f"{name}.py").write_text(source)
    monkeypatch.setattr(ra, "BENCH_DIR", pkg)
    monkeypatch.setattr(ra, "REPO", tmp_path)
    out = tmp_path / "results"
    out.mkdir()
    return out


DOC_METHODS = {"ours": (0.023, 0.51, 12.7), "mrcal": (0.057, 2.09, 15.4),
               "cv2_multiview": (0.347, 9.97, 15.3)}
"""Triangulation RMS (mm), worst camera centre (mm) and detection + solve CPU time (s) of the
seed-7 table in docs/calibration.md (section 6)."""


def test_the_calibration_benchmark_is_runnable(tmp_path, monkeypatch, capsys):
    """The runner's row of the calibration benchmark holds what the benchmark's summary computes
    from the methods' results: our errors, the ratios to the better peer (recomputed here from
    the table: mrcal is the more accurate peer, cv2 the faster one) and the verdicts."""
    import json

    import pytest

    import bench.run_all as ra
    from bench import bench_calibration as bc

    assert dict(discover())["bench_calibration"] is True
    methods = {k: {"triangulation_rms_mm": tri, "center_error_max_mm": centre,
                   "total_cpu_s": cpu, "total_s": 2.0 * cpu}
               for k, (tri, centre, cpu) in DOC_METHODS.items()}
    res = {"methods": methods, "targets": bc.targets(methods),
           "real_data": {"ours": {"rms_mm": 0.30}, "peer": {"rms_mm": 0.60}}}
    summary = bc.summary(res)
    assert summary["ours_triangulation_rms_mm"] == 0.023
    assert summary["triangulation_ratio"] == pytest.approx(0.023 / 0.057)
    assert summary["center_ratio"] == pytest.approx(0.51 / 2.09)
    assert res["targets"]["time_ratio_to_fastest_peer"] == pytest.approx(12.7 / 15.3)
    assert summary["error_target_met"] is True  # 0.40 and 0.24, both within the 0.5 target
    assert summary["time_target_met"] is True
    assert set(summary) == {"ours_triangulation_rms_mm", "ours_center_error_max_mm",
                            "triangulation_ratio", "center_ratio", "error_target_met",
                            "time_target_met", "real_board_rms_mm",
                            "real_board_rms_ratio_to_peer"}
    assert summary["real_board_rms_ratio_to_peer"] == pytest.approx(0.5)
    # the benchmark's file, collected by the runner as `make bench` does
    out = _fake_benchmarks(tmp_path, monkeypatch, {"bench_calibration": (
        "from pathlib import Path\n"
        "def main(out_dir, quick=False):\n"
        f"    (Path(out_dir) / 'calibration.json').write_text("
        f"{json.dumps({**res, 'summary': summary})!r})\n")})
    run = ra.run_one("bench_calibration", out, True, 60)
    assert run.status == "ok" and run.files == ["calibration.json"]
    assert run.summary == summary
    md = ra.summary_markdown([run], {"cpu": "test cpu", "cpus": 2, "python": "3.12"}, True)
    print_summary([run])
    printed = capsys.readouterr().out
    for key, value in summary.items():
        assert f"| {key} | {ra._fmt(value)} |" in md
        assert f"{key} = {ra._fmt(value)}" in printed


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

    out = _fake_benchmarks(tmp_path, monkeypatch, {
        name: ("import json\nfrom pathlib import Path\n"
               "def main(out_dir, quick=False):\n"
               f"    (Path(out_dir) / '{name}.json').write_text(json.dumps("
               f"{{'summary': {{'{name} figure': {fig}}}}}))\n")
        for name, fig in (("bench_x", 1), ("bench_y", 2))})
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


def test_the_calibration_capture_follows_the_seed(tmp_path, monkeypatch):
    """``bench_calibration --seed N`` renders (and caches) the capture of seed N; seed 7, that
    of docs/calibration.md's tables, is the default."""
    import numpy as np

    import rig.sim.calibration_capture as cc
    from bench import bench_calibration as bc

    drawn = {}

    def fake(path, cfg, rng, **kwargs):
        drawn[path.name] = rng.random()
        return "rendered"

    monkeypatch.setattr(cc, "simulate_calibration_capture", fake)
    a = bc.capture_dir(tmp_path, bc.QUICK, seed=3)
    b = bc.capture_dir(tmp_path, bc.QUICK)
    assert a.name.endswith("_seed3") and b.name.endswith("_seed7") and bc.SEED == 7
    assert drawn[a.name] == np.random.default_rng(3).random()
    assert drawn[b.name] == np.random.default_rng(7).random()
