"""rig.fileio.remove_temporaries_of: a killed writer's temporaries beside its own outputs go,
another file's temporaries and every real file stay (``studio calibrate`` clears what a kill
inside the atomic write of its outputs left; tests/test_rerun_equality.py kills it there)."""

from __future__ import annotations

from rig.fileio import atomic_path, remove_temporaries_of


def test_only_the_named_outputs_temporaries_are_removed(tmp_path):
    out = tmp_path / "calibration.yaml"
    mine = tmp_path / ".calibration.yaml.k2j4x9_a.tmp.yaml"
    report = tmp_path / ".report.html.abc12345.tmp.html"
    theirs = tmp_path / ".other.yaml.zz9q8w7e.tmp.yaml"
    export = tmp_path / "calibration_colmap"
    (export / "sparse").mkdir(parents=True)
    inside = export / "sparse" / ".cameras.txt.q1w2e3r4.tmp.txt"
    keep = [tmp_path / "calibration.yaml.bak", tmp_path / ".calibration.yaml.partial",
            export / "sparse" / "cameras.txt"]
    for p in (mine, report, theirs, inside, *keep[:1], *keep[2:]):
        p.write_text("x")
    keep[1].mkdir()
    assert remove_temporaries_of([out, tmp_path / "report.html", export]) == 3
    assert not mine.exists() and not report.exists() and not inside.exists()
    assert theirs.exists() and all(p.exists() for p in keep)


def test_a_temporary_left_by_a_killed_atomic_write_is_named_for_its_file(tmp_path):
    out = tmp_path / "calibration.yaml"
    ctx = atomic_path(out)
    tmp = ctx.__enter__()  # never left: the process "died" inside the block
    tmp.write_text("half")
    assert remove_temporaries_of([out]) == 1 and not tmp.exists() and not out.exists()
