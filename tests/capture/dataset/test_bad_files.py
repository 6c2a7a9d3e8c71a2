"""Broken training sets and keypoint files through the real commands (issue 17, "readers that
trace back"): `studio track` and `studio dataset` answer with one ``error:`` line naming the
file, exit code 2, and no traceback."""

from __future__ import annotations

import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml

from capture.dataset.build import DatasetConfig
from rig.cli.main import main
from rig.errors import FileFormatError
from tests.one_line import one_line_error

CFG = DatasetConfig(input_size_px=32, dt_size_px=32, frames_per_shard=3)
"""Small crops: each test copies the dataset."""


@pytest.fixture(scope="module")
def dataset(build_truth_dataset, tmp_path_factory) -> Path:
    return build_truth_dataset(tmp_path_factory.mktemp("bad_files") / "dataset", CFG)


@pytest.fixture
def copy(dataset, tmp_path) -> Path:
    out = tmp_path / "dataset"
    shutil.copytree(dataset, out)
    return out


def track(dataset: Path, tmp_path: Path, *extra: str) -> int:
    return main(["track", str(dataset), "-o", str(tmp_path / "result"), "--frames", "0:1",
                 "--iterations", "2", "--first-iterations", "2", "--device", "cpu", *extra])


def _rewrite_manifest(folder: Path, change) -> None:
    path = folder / "dataset.yaml"
    d = yaml.safe_load(path.read_text())
    change(d)
    path.write_text(yaml.safe_dump(d))


def test_a_corrupt_index(copy, tmp_path, capsys):
    path = copy / "index.npy"
    raw = bytearray(path.read_bytes())
    raw[20:40] = b"\xff" * 20  # inside the header: numpy's ValueError before this fix
    path.write_bytes(bytes(raw))
    one_line_error(capsys, track(copy, tmp_path), str(path))
    path.write_bytes(b"")
    one_line_error(capsys, track(copy, tmp_path), str(path))
    np.save(path, np.zeros((3, 2), np.int64))
    one_line_error(capsys, track(copy, tmp_path), str(path), "(?, 4)")
    np.save(path, np.array([[0, 99, 0, 0]], np.int64))
    one_line_error(capsys, track(copy, tmp_path), str(path))


def test_a_truncated_shard_array(copy, tmp_path, capsys):
    path = copy / "shards" / "shard_00000" / "dt.npy"
    raw = path.read_bytes()
    path.write_bytes(raw[:len(raw) // 2])  # "mmap length is greater than file size" before
    line = one_line_error(capsys, track(copy, tmp_path), str(path))
    assert "truncated" in line
    path.write_bytes(raw[:60])
    one_line_error(capsys, track(copy, tmp_path), str(path))
    path.unlink()
    one_line_error(capsys, track(copy, tmp_path), str(path), "missing")
    np.save(path, np.zeros((3, 32, 32), np.float64))  # the manifest says float16
    one_line_error(capsys, track(copy, tmp_path), str(path), "float16")


@pytest.mark.parametrize("change, field", [
    (lambda d: d.pop("fields"), "fields"),  # a KeyError before
    (lambda d: d.update(fields=[1, 2]), "fields"),
    (lambda d: d["fields"].pop("dt"), "fields.dt"),
    (lambda d: d["fields"]["dt"].update(shape="350"), "fields.dt.shape"),
    (lambda d: d["fields"]["dt"].update(dtype="object"), "fields.dt.dtype"),
    (lambda d: d["fields"]["dt"].update(dtype="no-such-type"), "fields.dt.dtype"),
    (lambda d: d.pop("cameras"), "cameras"),
    (lambda d: d.update(cameras="cam00"), "cameras"),
    (lambda d: d.pop("shards"), "shards"),
    (lambda d: d["shards"][0].update(name="../../elsewhere"), "shards[0].name"),
    (lambda d: d["shards"][0].update(name="/etc"), "shards[0].name"),
    (lambda d: d["shards"][0].update(samples="x"), "shards[0]"),
    (lambda d: d["counts"].update(samples="12"), "counts"),
    (lambda d: d.update(landmarks={"a": 1}), "landmarks"),
])
def test_a_manifest_with_missing_or_mistyped_keys(copy, tmp_path, capsys, change, field):
    _rewrite_manifest(copy, change)
    one_line_error(capsys, track(copy, tmp_path), str(copy / "dataset.yaml"), repr(field))


def test_a_manifest_that_is_not_yaml(copy, tmp_path, capsys):
    (copy / "dataset.yaml").write_bytes(b"format: [studio-dataset/1\n\xff\xfe")
    one_line_error(capsys, track(copy, tmp_path), str(copy / "dataset.yaml"))


def test_broken_cameras_npz(dataset, copy, tmp_path, capsys):
    path = copy / "cameras.npz"
    raw = path.read_bytes()
    path.write_bytes(raw[:len(raw) // 3])
    one_line_error(capsys, track(copy, tmp_path), str(path))
    with np.load(dataset / "cameras.npz", allow_pickle=False) as z:
        arrays = {k: z[k] for k in z.files}
    np.savez(path, **{**arrays, "K": arrays["K"][:, :2]})
    one_line_error(capsys, track(copy, tmp_path), str(path), "'K'")
    np.savez(path, **{**arrays, "names": arrays["names"][::-1]})
    one_line_error(capsys, track(copy, tmp_path), str(path), "'names'")


def test_a_truncated_keypoints_file(sim_session, sim_keypoints, tmp_path, capsys):
    bad = tmp_path / "kp.npz"
    raw = sim_keypoints.read_bytes()
    for n in (0, 10, len(raw) // 2, len(raw) - 1):
        bad.write_bytes(raw[:n])  # zipfile.BadZipFile before this fix
        code = main(["dataset", str(sim_session), "-o", str(tmp_path / "ds"),
                     "--masks", str(sim_session / "ground_truth" / "masks"),
                     "--subject", str(sim_session / "ground_truth" / "subject"),
                     "--calibration", str(sim_session / "ground_truth" / "calibration.yaml"),
                     "--keypoints", str(bad)])
        one_line_error(capsys, code, str(bad))
        assert not (tmp_path / "ds").exists()


def test_a_truncated_truth_file(copy, tmp_path):
    from deepcap.track.run import evaluate_against_truth

    truth = tmp_path / "motion.npz"
    np.savez(truth, frames=np.arange(3), joints=np.zeros((3, 23, 3)))
    raw = truth.read_bytes()
    truth.write_bytes(raw[:len(raw) - 30])
    arrays = {"frames": np.arange(3), "joints": np.zeros((3, 23, 3))}
    with pytest.raises(FileFormatError, match="motion.npz"):
        evaluate_against_truth(arrays, truth, [f"j{i}" for i in range(23)])
    np.savez(truth, frames=np.arange(3), joints=np.zeros((2, 23, 3)))
    with pytest.raises(FileFormatError, match="joints"):
        evaluate_against_truth(arrays, truth, [f"j{i}" for i in range(23)])
