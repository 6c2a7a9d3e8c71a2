"""``studio rig show | validate | convert`` through rig.cli.main.main and once as a process."""

from __future__ import annotations

import os
import subprocess
import sys
from importlib.metadata import EntryPoint
from pathlib import Path

import numpy as np
import pytest
import yaml

from rig.cli.main import main
from rig.errors import FileFormatError, StudioError
from rig.formats.registry import FORMATS, detect_format, read_rig, write_rig
from rig.formats.studio import dumps_calibration, write_calibration

#: where each format's output goes (files or folders)
OUTPUTS = {"studio": "out.yaml", "opencv": "out.yml", "colmap": "sparse", "mrcal": "models",
           "skeletool": "out.calibration", "qualisys": "out.qca.txt"}
#: round-trip tolerances of the formats (see their tests): mrcal keeps 10 significant digits;
#: Qualisys holds the camera centre in mm, t comes back within 1e-15 m, relative 1.6e-14 on
#: this rig's smallest |t| component (3 mm)
RTOL = {"studio": 0.0, "opencv": 0.0, "colmap": 2.3e-16, "mrcal": 5e-10, "skeletool": 2.3e-16,
        "qualisys": 1e-13}
R_ATOL = {"studio": 0.0, "opencv": 0.0, "colmap": 4e-15, "mrcal": 2e-9, "skeletool": 0.0,
          "qualisys": 0.0}
#: a lens only mrcal and calibration.yaml can hold
SPLINED = "mrcal:LENSMODEL_SPLINED_STEREOGRAPHIC_order=3_Nx=8_Ny=6_fov_x_deg=60"


@pytest.fixture
def calib(tmp_path, rig14):
    path = tmp_path / "calibration.yaml"
    write_calibration(rig14, path)
    return path


def run(capsys, *args):
    """(exit code, stdout, stderr) of ``studio rig ARGS``; stderr without the ``warning:``
    lines about other sub-commands that are not installed yet."""
    code = main(["rig", *map(str, args)])
    out, err = capsys.readouterr()
    return code, out, _without_warnings(err)


def _without_warnings(err: str) -> str:
    return "".join(ln for ln in err.splitlines(keepends=True) if not ln.startswith("warning: "))


def _no_traceback(err: str) -> None:
    assert "Traceback" not in err


@pytest.mark.parametrize("args", [[], ["show"], ["validate"], ["convert"]])
def test_every_command_has_help(capsys, args):
    code, out, err = run(capsys, *args, "--help")
    assert code == 0 and "Usage" in out
    _no_traceback(err)


def test_show(capsys, calib, rig14):
    code, out, err = run(capsys, "show", calib)
    assert code == 0, err
    positions = [out.index(f" {name} ") for name in rig14.names]
    assert positions == sorted(positions)  # rows in the rig's order
    cam = rig14[3]
    for text in (f"{cam.fx:.2f}", f"{cam.cy:.2f}", "1024x1024", cam.serial,
                 "world frame: simulation (up z)", "trigger: trigger-box at 50 Hz"):
        assert text in out
    c = cam.center_world
    assert f"({c[0]:+.3f}, {c[1]:+.3f}, {c[2]:+.3f})" in out
    centroid = rig14.centers_world().mean(axis=0)
    assert f"{np.linalg.norm(c - centroid):.3f}" in out


def test_show_with_explicit_format(capsys, calib):
    code, out, _ = run(capsys, "show", calib, "--from", "studio")
    assert code == 0 and "cam13" in out
    code, _, err = run(capsys, "show", calib, "--from", "opencv")
    assert code == 2 and err.startswith("error: ")


def test_validate_ok(capsys, calib):
    code, out, err = run(capsys, "validate", calib)
    assert code == 0, err
    assert out.startswith("ok: 14 cameras (cam00 ... cam13), studio format")


def test_validate_bad_file_one_line_exit_2(capsys, calib):
    d = yaml.safe_load(calib.read_text())
    d["cameras"][6]["R"] = (1.1 * np.array(d["cameras"][6]["R"])).tolist()
    calib.write_text(yaml.safe_dump(d, sort_keys=False))
    code, out, err = run(capsys, "validate", calib)
    assert code == 2 and out == ""
    assert err.count("\n") == 1 and err.startswith("error: ")
    assert str(calib) in err and "'cam06'" in err and "'R'" in err
    _no_traceback(err)


def test_validate_catches_implausible_rigs(capsys, tmp_path, rig14):
    rig = rig14.copy()
    rig.cameras[2].K[0, 2] = 5000.0
    write_calibration(rig, tmp_path / "a.yaml")
    code, _, err = run(capsys, "validate", tmp_path / "a.yaml")
    assert code == 2 and "principal point" in err and "'cam02'" in err
    rig = rig14.copy()
    rig.cameras[4] = rig.cameras[3].copy()
    rig.cameras[4].name = "twin"
    write_calibration(rig, tmp_path / "b.yaml")
    code, _, err = run(capsys, "validate", tmp_path / "b.yaml")
    assert code == 2 and "same position" in err


@pytest.mark.parametrize("args, message", [
    (["validate", "nope.yaml"], "file not found"),
    (["validate", "calibration.yaml", "--from", "fbx"], "unknown format 'fbx'"),
    (["show", "."], "cannot tell the format"),
])
def test_user_errors(capsys, calib, monkeypatch, args, message):
    monkeypatch.chdir(calib.parent)
    code, _, err = run(capsys, *args)
    assert code == 2 and message in err
    _no_traceback(err)


@pytest.mark.parametrize("fmt", FORMATS)
def test_convert_to_every_format_and_back(capsys, tmp_path, calib, rig14, fmt,
                                          assert_rigs_match):
    out = tmp_path / OUTPUTS[fmt]
    code, stdout, err = run(capsys, "convert", calib, "-o", out, "--to", fmt)
    assert code == 0, err
    assert stdout.startswith(f"wrote {out} ({fmt}, 14 cameras, from studio)")
    back = read_rig(out)  # detected from the output itself
    assert_rigs_match(back, rig14, rtol=RTOL[fmt], R_atol=R_ATOL[fmt])
    code, stdout, err = run(capsys, "validate", out)
    assert code == 0 and stdout.startswith(f"ok: 14 cameras (cam00 ... cam13), {fmt} format")
    # and back to calibration.yaml
    code, _, err = run(capsys, "convert", out, "-o", tmp_path / "again.yaml", "--to", "studio")
    assert code == 0, err


@pytest.mark.parametrize("fmt", ["opencv", "colmap"])
def test_convert_refuses_to_overwrite_without_force(capsys, tmp_path, calib, rig14, fmt):
    out = tmp_path / OUTPUTS[fmt]
    assert run(capsys, "convert", calib, "-o", out, "--to", fmt)[0] == 0
    before = {p: p.read_bytes() for p in ([out] if out.is_file() else sorted(out.iterdir()))}
    small = rig14.subset(["cam00", "cam01"])
    write_calibration(small, tmp_path / "small.yaml")
    code, _, err = run(capsys, "convert", tmp_path / "small.yaml", "-o", out, "--to", fmt)
    assert code == 2 and "--force" in err
    assert {p: p.read_bytes() for p in before} == before  # untouched
    code, _, err = run(capsys, "convert", tmp_path / "small.yaml", "-o", out, "--to", fmt,
                       "--force")
    assert code == 0, err
    assert read_rig(out).names == ["cam00", "cam01"]


@pytest.mark.parametrize("fmt", ["colmap", "opencv", "skeletool"])
def test_failed_convert_leaves_no_output(capsys, tmp_path, rig14, distorted, fmt):
    rig = distorted(rig14, 14, np.random.default_rng(0))
    if fmt != "colmap":  # COLMAP refuses the tilt terms; the others refuse a mrcal-only lens
        rig.cameras[9].model = SPLINED
        rig.cameras[9].mrcal_intrinsics = np.ones(4 + 2 * 8 * 6)
    src = tmp_path / "src"
    src.mkdir()
    write_calibration(rig, src / "calibration.yaml")
    dest = tmp_path / "dest"
    dest.mkdir()
    code, out, err = run(capsys, "convert", src / "calibration.yaml", "-o",
                         dest / OUTPUTS[fmt], "--to", fmt)
    assert code == 2 and err.startswith("error: ") and out == ""
    _no_traceback(err)
    assert list(dest.iterdir()) == []  # no output and no temporary


def test_convert_bad_target_format(capsys, tmp_path, calib):
    code, _, err = run(capsys, "convert", calib, "-o", tmp_path / "x", "--to", "fbx")
    assert code == 2 and "unknown format 'fbx'" in err
    assert not (tmp_path / "x").exists()


def test_convert_needs_output_and_format(capsys, calib):
    code, _, err = run(capsys, "convert", calib, "--to", "opencv")
    assert code == 2 and "--output" in err
    _no_traceback(err)


def test_console_script(tmp_path, rig14):
    studio = Path(sys.executable).with_name("studio")
    if not studio.exists():
        pytest.skip("the `studio` console script is not installed (pip install -e .)")
    good = tmp_path / "calibration.yaml"
    good.write_text(dumps_calibration(rig14))
    bad = tmp_path / "bad.yaml"
    bad.write_text(good.read_text().replace("units: metres", "units: inches"))
    env = {**os.environ, "COLUMNS": "80"}
    ok = subprocess.run([str(studio), "rig", "validate", str(good)], capture_output=True,
                        text=True, timeout=120, env=env)
    assert ok.returncode == 0 and ok.stdout.startswith("ok: 14 cameras"), ok.stderr
    fail = subprocess.run([str(studio), "rig", "validate", str(bad)], capture_output=True,
                          text=True, timeout=120, env=env)
    assert fail.returncode == 2 and fail.stdout == ""
    assert _without_warnings(fail.stderr) == (
        f"error: {bad}: field 'units': expected 'metres', got 'inches'\n")


# ----------------------------------------------------------------------------------------------
# the registry under the CLI
def test_detect_format(tmp_path, rig14):
    for fmt in FORMATS:
        out = tmp_path / OUTPUTS[fmt]
        write_rig(rig14, out, fmt)
        assert detect_format(out) == fmt
    write_rig(rig14, tmp_path / "rig.xml", "opencv")
    assert detect_format(tmp_path / "rig.xml") == "opencv"
    old = tmp_path / "opencv4.yaml"  # OpenCV 4's header, a .yaml suffix
    old.write_text((tmp_path / "out.yml").read_text().replace("%YAML 1.2", "%YAML:1.0", 1))
    assert detect_format(old) == "opencv"
    one = tmp_path / "one.cameramodel"
    write_rig(rig14.subset(["cam00"]), one, "mrcal")
    assert detect_format(one) == "mrcal"
    from rig.formats.colmap import write_colmap

    write_colmap(rig14, tmp_path / "bin", binary=True)
    assert detect_format(tmp_path / "bin") == "colmap"


@pytest.mark.parametrize("make, message", [
    (lambda p: p.write_text("a: 1\n"), "cannot tell the format"),
    (lambda p: p.mkdir(), "cannot tell the format of this folder"),
    (lambda p: None, "file not found"),
])
def test_detect_format_fails_clearly(tmp_path, make, message):
    path = tmp_path / "thing.yaml"
    make(path)
    with pytest.raises(FileFormatError, match=message) as info:
        detect_format(path)
    assert str(path) in str(info.value)


def test_registry_errors(tmp_path, rig14):
    with pytest.raises(FileFormatError, match="unknown format 'fbx'") as info:
        write_rig(rig14, tmp_path / "x", "fbx")
    assert info.value.field == "format"
    write_rig(rig14, tmp_path / "c.yaml", "studio")
    with pytest.raises(FileFormatError, match="unknown format"):
        read_rig(tmp_path / "c.yaml", "fbx")
    with pytest.raises(StudioError, match="already exists"):
        write_rig(rig14, tmp_path / "c.yaml", "studio", overwrite=False)
    (tmp_path / "folder").mkdir()
    with pytest.raises(StudioError, match="is a folder"):
        write_rig(rig14, tmp_path / "folder", "skeletool")
    assert list((tmp_path / "folder").iterdir()) == []


def test_missing_sub_command_module_is_skipped_with_a_warning(capsys, monkeypatch, calib):
    import rig.cli.main as cli_main

    real = cli_main.entry_points(group="studio.commands")
    fake = EntryPoint(name="ghost", value="rig.cli.no_such_module:app", group="studio.commands")
    monkeypatch.setattr(cli_main, "entry_points", lambda group: [*real, fake])
    assert main(["rig", "validate", str(calib)]) == 0
    out, err = capsys.readouterr()
    assert out.startswith("ok: 14 cameras")
    assert "warning: sub-command 'ghost' unavailable" in err


def test_missing_dependency_inside_a_sub_command_is_not_hidden(monkeypatch, tmp_path):
    import rig.cli.main as cli_main

    (tmp_path / "broken_cmd_mod.py").write_text("import no_such_dependency_xyz\n")
    monkeypatch.syspath_prepend(str(tmp_path))
    fake = EntryPoint(name="broken", value="broken_cmd_mod:app", group="studio.commands")
    monkeypatch.setattr(cli_main, "entry_points", lambda group: [fake])
    with pytest.raises(ModuleNotFoundError, match="no_such_dependency_xyz"):
        cli_main.build_app()
