"""Session, subject and camera names cannot escape their folders: hostile names (``..``,
``../x``, absolute paths, NUL, separators, newlines, 300 characters) in every file and option
whose names become paths; each is one ``error:`` line naming the value, and nothing appears
outside the test's folder."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from rig.cli.main import main
from rig.errors import FileFormatError
from rig.formats.yamlio import dump_yaml, load_yaml
from tests.one_line import one_line_error


def hostile_names(root: Path) -> list[str]:
    """Names that would leave their folder (or break a one-line message) if used as paths;
    the absolute ones point into ``root``, so an escape would be seen there."""
    return ["", ".", "..", "../escaped", "../../escaped", "a/b", "a\\b", str(root / "abs"),
            "/", "nul\x00x", "new\nline", "x" * 300]


def tree(root: Path) -> set[str]:
    """Every path below ``root``, relative to it."""
    return {str(p.relative_to(root)) for p in root.rglob("*")}


def test_the_model_copies_a_hostile_named_subject_into_its_own_folder(pipeline):
    model = pipeline["model"]
    assert load_yaml(model / "model.yaml")["subject"]["name"] == "../../escaped"
    assert (model / "subject" / "subject.yaml").is_file()
    assert tree(model.parent) == {"model"} | {f"model/{p}" for p in tree(model)}
    assert not list(pipeline["root"].parent.rglob("escaped"))


def _calibration(path: Path, n: int = 2) -> Path:
    from rig.drivers.simulated.studio_rig import StudioRigConfig, make_studio_rig
    from rig.formats.studio import write_calibration

    rig = make_studio_rig(StudioRigConfig(n_cameras=n, image_size=(64, 48)),
                          rng=np.random.default_rng(0))
    write_calibration(rig, path)
    return path


def _rename_first_camera(src: Path, dst: Path, name: str) -> Path:
    d = load_yaml(src)
    d["cameras"][0]["name"] = name
    dst.write_text(dump_yaml(d))
    return dst


def test_hostile_camera_names_in_a_calibration_file(tmp_path, capsys):
    """Camera names become OUT/<camera>/ (studio sim session --rig, key, dataset, template)
    and <i>-<camera>.cameramodel (studio rig convert --to mrcal): refused when the file is
    read, and by the mrcal writer."""
    from rig.camera import Camera
    from rig.errors import StudioError
    from rig.formats.mrcal_model import write_mrcal
    from rig.formats.studio import read_calibration
    from rig.rig import Rig

    work = tmp_path / "work"
    work.mkdir()
    good = _calibration(tmp_path / "good.yaml")
    before = tree(tmp_path)
    for name in hostile_names(tmp_path):
        bad = _rename_first_camera(good, work / "cal.yaml", name)
        with pytest.raises(FileFormatError, match="field 'name'") as err:
            read_calibration(bad)
        assert repr(name)[:40] in str(err.value) and "\n" not in str(err.value)
        one_line_error(capsys, main(["rig", "convert", str(bad), "-o", str(work / "models"),
                                     "--to", "mrcal"]), str(bad), repr(name)[:40])
        # PNG folders OUT/<camera>/: '../escaped' wrote OUT/../escaped/000000.png before
        one_line_error(capsys, main(["sim", "session", str(work / "out"), "--rig", str(bad),
                                     "--frames", "1", "--format", "images"]),
                       str(bad), repr(name)[:40])
        # the other rig formats may name cameras by paths (COLMAP: an image's name minus its
        # extension, 'cam00/000000'); the one writer of per-camera files refuses them
        with pytest.raises(StudioError, match="usable in a file name"):
            write_mrcal(Rig([Camera(name, (64, 48), np.eye(3))]), work / "models")
    assert tree(tmp_path) == before | {"work/cal.yaml"}


def test_hostile_camera_names_in_a_studio_config_and_hostile_hosts(tmp_path, capsys):
    from tests.capture.simstudio import write_studio_yaml

    work = tmp_path / "work"
    work.mkdir()
    studio = write_studio_yaml(tmp_path / "STUDIO.yaml", 2)
    before = tree(tmp_path)
    for name in hostile_names(tmp_path):
        bad = _rename_first_camera(studio, work / "studio.yaml", name)
        code = main(["record", str(bad), "--session", str(work / "S"), "--frames", "2",
                     "--host", "h"])
        one_line_error(capsys, code, str(bad), repr(name)[:40])
        if name:  # an empty --host is no --host: this machine's name
            code = main(["record", str(studio), "--session", str(work / "S"), "--frames", "2",
                         "--host", name])
            one_line_error(capsys, code, "host")
    assert tree(tmp_path) == before | {"work/studio.yaml"}


def test_hostile_camera_names_in_a_session_manifest(tmp_path, capsys):
    from tests.capture.simstudio import write_studio_yaml

    studio = write_studio_yaml(tmp_path / "STUDIO.yaml", 2)
    session = tmp_path / "S"
    assert main(["record", str(studio), "--session", str(session), "--frames", "3",
                 "--host", "h"]) == 0
    capsys.readouterr()
    manifest = session / "parts" / "h" / "manifest.json"
    good = json.loads(manifest.read_text())
    before = tree(tmp_path)
    for name in hostile_names(tmp_path):
        for key in ("cameras", "rig_cameras"):
            m = json.loads(json.dumps(good))
            m[key][0] = name
            manifest.write_text(json.dumps(m))
            for argv in (["info"], ["verify"], ["verify", "--repair"],
                         ["export", "--images", str(tmp_path / "png")]):
                code = main(["session", argv[0], str(session), *argv[1:]])
                one_line_error(capsys, code, str(manifest), key)
    assert tree(tmp_path) == before


def test_hostile_camera_names_in_keypoints_and_datasets(pipeline, tmp_path, capsys):
    """keypoints.npz's ``cameras`` (the OpenPose export writes FOLDER/<camera>/) and
    dataset.yaml's ``cameras``: refused by their readers, through `studio dataset` and
    `studio track`."""
    from rig.formats.keypoints import read_keypoints

    session, gt = pipeline["session"], pipeline["session"] / "ground_truth"
    dataset = tmp_path / "dataset"
    shutil.copytree(pipeline["dataset"], dataset)
    good_manifest = load_yaml(dataset / "dataset.yaml")
    with np.load(pipeline["keypoints"], allow_pickle=False) as z:
        arrays = dict(z)
    before = tree(tmp_path)
    for name in hostile_names(tmp_path):
        kp = tmp_path / "kp.npz"
        cams = [str(c) for c in arrays["cameras"]]
        np.savez(kp, **{**arrays, "cameras": np.array([name, *cams[1:]])})
        with pytest.raises(FileFormatError, match="camera name"):
            read_keypoints(kp)
        code = main(["dataset", str(session), "-o", str(tmp_path / "ds"), "--keypoints",
                     str(kp), "--masks", str(gt / "masks"), "--subject", str(gt / "subject"),
                     "--calibration", str(gt / "calibration.yaml")])
        one_line_error(capsys, code, str(kp), repr(name)[:40])
        kp.unlink()
        m = json.loads(json.dumps(good_manifest))
        m["cameras"][0] = name
        (dataset / "dataset.yaml").write_text(dump_yaml(m))
        code = main(["track", str(dataset), "-o", str(tmp_path / "result"), "--frames", "0:1",
                     "--device", "cpu"])
        one_line_error(capsys, code, str(dataset / "dataset.yaml"), "cameras")
    (dataset / "dataset.yaml").write_text(dump_yaml(good_manifest))
    assert tree(tmp_path) == before


def test_a_hostile_subject_name(sim_session, tmp_path, capsys):
    """`studio template --name` is refused before any work; the subject reader and writer
    refuse a name that is not one plain name."""
    from rig.formats.subject import read_subject, write_subject

    work = tmp_path / "work"
    work.mkdir()
    shutil.copytree(sim_session / "ground_truth" / "subject", tmp_path / "subject")
    subject = read_subject(tmp_path / "subject")
    before = tree(tmp_path)
    for name in hostile_names(tmp_path):
        code = main(["template", str(work / "tpose"), "--calibration", str(work / "cal.yaml"),
                     "-o", str(work / "subject"), "--name", name])
        one_line_error(capsys, code, "--name", repr(name)[:40])
        subject.name = name
        with pytest.raises(FileFormatError, match="subject.yaml: field 'name'"):
            write_subject(subject, work / "subject")
        head = load_yaml(tmp_path / "subject" / "subject.yaml")
        shutil.copytree(tmp_path / "subject", work / "copy")
        (work / "copy" / "subject.yaml").write_text(dump_yaml({**head, "name": name}))
        with pytest.raises(FileFormatError, match="field 'name'"):
            read_subject(work / "copy")
        shutil.rmtree(work / "copy")
    assert tree(tmp_path) == before


def test_hostile_names_in_a_model_manifest(pipeline, tmp_path, capsys):
    """model.yaml's subject folder and weights files (`studio infer`, `finetune` and
    `export` read them, finetune copies the subject folder): names inside the model folder."""
    from deepcap.networks.model import load_model

    model = tmp_path / "model"
    shutil.copytree(pipeline["model"], model)
    good = load_yaml(model / "model.yaml")
    before = tree(tmp_path)
    for name in [*hostile_names(tmp_path), None, 3]:
        for key in ("subject.folder", "networks.posenet.file"):
            m = json.loads(json.dumps(good))
            outer, inner = key.rsplit(".", 1)
            target = m
            for k in outer.split("."):
                target = target[k]
            target[inner] = name
            (model / "model.yaml").write_text(dump_yaml(m))
            with pytest.raises(FileFormatError, match=f"field '{key}'"):
                load_model(model)
            code = main(["export", str(model), "--to", "onnx", "-o", str(tmp_path / "onnx")])
            one_line_error(capsys, code, str(model / "model.yaml"), key)
    (model / "model.yaml").write_text(dump_yaml(good))
    assert tree(tmp_path) == before
