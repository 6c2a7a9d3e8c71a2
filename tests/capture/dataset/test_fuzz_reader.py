"""Fuzzing the training-set reader (deepcap.data.loader.DatasetReader, tests/fuzzing.py): a
small real dataset with its manifest's keys deleted, retyped or given hostile names, and its
index, cameras and shard arrays broken or replaced by arrays of the wrong dtype and shape.
Opening it, reading every sample and every frame's views gives data or one-line errors."""

from __future__ import annotations

import copy
import functools
import io
import shutil
from pathlib import Path

import numpy as np
import pytest
import yaml
from hypothesis import strategies as st

from capture.dataset.build import DatasetConfig
from deepcap.data.loader import DatasetReader, frame_views
from tests.fuzzing import HOSTILE_NAMES, broken_bytes, case_folder, run_reader, tiers, values

CFG = DatasetConfig(input_size_px=16, dt_size_px=16, frames_per_shard=2)
"""Tiny crops and three shards: every case copies the dataset."""
READER_FILES = ("dataset.yaml", "index.npy", "cameras.npz", "shards")
"""What the reader opens (the subject and calibration copies are other readers' business)."""


@pytest.fixture(scope="module")
def dataset(build_truth_dataset, tmp_path_factory) -> Path:
    return build_truth_dataset(tmp_path_factory.mktemp("fuzz_dataset") / "dataset", CFG)


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz_dataset_cases")


@functools.cache
def _parts(dataset: Path) -> dict:
    """The dataset's manifest, the names of its shards and fields, the bytes of its arrays."""
    manifest = yaml.safe_load((dataset / "dataset.yaml").read_text())
    files = ["index.npy", "cameras.npz"] + [str(p.relative_to(dataset))
                                            for p in sorted((dataset / "shards").rglob("*.npy"))]
    return {"manifest": manifest, "shards": [s["name"] for s in manifest["shards"]],
            "fields": list(manifest["fields"]),
            "bytes": {rel: (dataset / rel).read_bytes() for rel in files}}


def _npy(a: np.ndarray) -> bytes:
    buf = io.BytesIO()
    np.save(buf, a)
    return buf.getvalue()


def random_arrays() -> st.SearchStrategy[np.ndarray]:
    """Arrays of the wrong (or, sometimes, the right) dtype and shape."""
    dtype = st.sampled_from([np.int64, np.int32, np.uint8, np.float16, np.float32, np.float64,
                             np.bool_, "<U3"])
    shape = st.lists(st.integers(0, 5), max_size=4).map(tuple)
    return st.tuples(dtype, shape, st.integers(-3, 30)).map(
        lambda t: np.full(t[1], t[2]).astype(t[0]) if t[0] != "<U3" else np.full(t[1], "ab"))


@st.composite
def manifest_edits(draw, manifest: dict) -> bytes:
    """The manifest with 1-3 keys the reader uses deleted or retyped, or an extra key."""
    m = copy.deepcopy(manifest)
    paths = [("cameras",), ("fields",), ("shards",), ("counts",), ("counts", "samples"),
             ("landmarks",), ("format",), ("index",)]
    paths += [("fields", f) for f in m["fields"]] + [("fields", f, k) for f in m["fields"]
                                                    for k in ("shape", "dtype")]
    paths += [("shards", i) for i in range(len(m["shards"]))]
    paths += [("shards", i, k) for i in range(len(m["shards"])) for k in ("name", "samples")]
    for _ in range(draw(st.integers(1, 3))):
        path = draw(st.sampled_from(paths))
        parent = m
        try:
            for key in path[:-1]:
                parent = parent[key]
            op = draw(st.sampled_from(["delete", "value", "name", "huge", "extra"]))
            if op == "delete":
                del parent[path[-1]]
            elif op == "value":
                parent[path[-1]] = draw(values())
            elif op == "name":
                parent[path[-1]] = draw(st.sampled_from(HOSTILE_NAMES))
            elif op == "huge":
                parent[path[-1]] = draw(st.sampled_from([10**18, -1, 2**63, [10**12, 3]]))
            else:
                name = draw(st.sampled_from(HOSTILE_NAMES))
                if isinstance(parent, dict):
                    parent[name] = draw(values())
                elif isinstance(parent, list):
                    parent.append(draw(values()))
        except (KeyError, IndexError, TypeError):
            pass  # an earlier edit already removed or retyped the parent
    return yaml.safe_dump(m, allow_unicode=True).encode()


@st.composite
def dataset_cases(draw, parts: dict) -> tuple[str, bytes | None]:
    """(relative file, its new bytes or None to delete it)."""
    target = draw(st.sampled_from(["manifest", "manifest-bytes", "index", "cameras", "shard"]))
    if target == "manifest":
        return "dataset.yaml", draw(manifest_edits(parts["manifest"]))
    if target == "manifest-bytes":
        text = yaml.safe_dump(parts["manifest"]).encode()
        return "dataset.yaml", draw(broken_bytes(text))
    if target == "shard":
        rel = (f"shards/{draw(st.sampled_from(parts['shards']))}/"
               f"{draw(st.sampled_from(parts['fields']))}.npy")
    else:
        rel = {"index": "index.npy", "cameras": "cameras.npz"}[target]
    how = draw(st.sampled_from(["bytes", "bytes", "array", "delete"]))
    if how == "delete":
        return rel, None
    if how == "array":
        if rel.endswith(".npz"):
            members = draw(st.dictionaries(st.sampled_from(
                ["names", "image_size", "K", "dist", "R_cam_world", "t_cam_world", "extra"]),
                random_arrays(), max_size=6))
            buf = io.BytesIO()
            np.savez(buf, **members)
            return rel, buf.getvalue()
        return rel, _npy(draw(random_arrays()))
    data = parts["bytes"][rel]
    header = len(data) - (np.load(io.BytesIO(data)).nbytes if rel.endswith(".npy") else 0)
    return rel, draw(broken_bytes(data, (8, 10, header)))


def _use(path: Path) -> None:
    """Everything the trainer and the tracker read."""
    reader = DatasetReader(path)
    reader.cameras()
    for i in range(len(reader)):
        reader.read(i)
    for row in range(len(reader.frames)):
        frame_views(reader, row)


def _check(dataset: Path, root: Path, case) -> None:
    rel, data = case
    with case_folder(root) as folder:
        copy_ = folder / "dataset"
        copy_.mkdir()
        for name in READER_FILES:
            src = dataset / name
            (shutil.copytree if src.is_dir() else shutil.copy)(src, copy_ / name)
        if data is None:
            (copy_ / rel).unlink()
        else:
            (copy_ / rel).write_bytes(data)
        msg = run_reader(lambda: _use(copy_))
        if msg is not None:
            assert str(copy_) in msg, msg


def fuzz_dataset_reader(dataset, root, data):
    _check(dataset, root, data.draw(dataset_cases(_parts(dataset)), label="case"))


test_fuzz_dataset_reader, test_fuzz_dataset_reader_slow = tiers(fuzz_dataset_reader,
                                                                data=st.data())


def test_the_intact_copy_reads(dataset, root):
    with case_folder(root) as folder:
        for name in READER_FILES:
            src = dataset / name
            (shutil.copytree if src.is_dir() else shutil.copy)(src, folder / name)
        assert run_reader(lambda: _use(folder)) is None
