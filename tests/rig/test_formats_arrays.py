"""rig.formats.arrays: the suite's one .npy / .npz reader (fuzzed in tests/rig/test_fuzz_arrays.py)."""

from __future__ import annotations

import struct
import zipfile
from pathlib import Path

import numpy as np
import pytest

from rig.errors import FileFormatError
from rig.formats.arrays import ArraySpec, read_npy, read_npz


@pytest.fixture
def npy(tmp_path) -> Path:
    path = tmp_path / "a.npy"
    np.save(path, np.arange(24, dtype=np.float32).reshape(6, 4))
    return path


@pytest.fixture
def npz(tmp_path) -> Path:
    path = tmp_path / "z.npz"
    np.savez(path, a=np.arange(6.0).reshape(2, 3), name=np.array("cam00"),
             idx=np.array([3, 1], np.int64))
    return path


def test_reads_what_numpy_writes(npy, npz, tmp_path):
    a = read_npy(npy, ArraySpec((None, 4), kind="f"))
    assert a.shape == (6, 4) and a.dtype == np.float32
    m = read_npy(npy, mmap_mode="r")
    assert isinstance(m, np.memmap) and np.array_equal(m, a)
    z = read_npz(npz)
    assert sorted(z) == ["a", "idx", "name"] and str(z["name"]) == "cam00"
    assert list(read_npz(npz, ["a"], ["nope"])) == ["a"]
    np.savez_compressed(tmp_path / "c.npz", a=a)
    assert np.array_equal(read_npz(tmp_path / "c.npz", {"a": ArraySpec(dtype="float32")})["a"], a)
    np.save(tmp_path / "f.npy", np.asfortranarray(a))
    assert np.array_equal(read_npy(tmp_path / "f.npy", mmap_mode="r"), a)
    np.save(tmp_path / "e.npy", np.zeros((0, 4)))
    assert read_npy(tmp_path / "e.npy", mmap_mode="r").shape == (0, 4)


@pytest.mark.parametrize("mmap_mode", [None, "r"])
def test_a_truncated_npy_fails_before_mapping(npy, mmap_mode):
    data = npy.read_bytes()
    for n in (0, 5, 60, 128, len(data) - 1):
        npy.write_bytes(data[:n])
        with pytest.raises(FileFormatError, match=str(npy)) as info:
            read_npy(npy, mmap_mode=mmap_mode)
        assert "\n" not in str(info.value)
    npy.write_bytes(data[:128 + 10])
    with pytest.raises(FileFormatError, match="truncated.*96 bytes of data.*holds 10"):
        read_npy(npy, mmap_mode=mmap_mode)
    npy.write_bytes(data + b"junk")
    with pytest.raises(FileFormatError, match="4 bytes after the array"):
        read_npy(npy, mmap_mode=mmap_mode)


def test_a_huge_header_allocates_nothing(tmp_path):
    path = tmp_path / "huge.npy"
    header = {"descr": "<f8", "fortran_order": False, "shape": (10**12, 10**6)}
    with open(path, "wb") as fh:
        np.lib.format.write_array_header_1_0(fh, header)
        fh.write(b"\0" * 64)
    with pytest.raises(FileFormatError, match="truncated"):
        read_npy(path)


def test_spec_and_pickles(npy, tmp_path):
    with pytest.raises(FileFormatError, match=r"expected shape \(\?, 3\), got \(6, 4\)"):
        read_npy(npy, ArraySpec((None, 3)))
    with pytest.raises(FileFormatError, match="expected a integer array|expected an? integer"):
        read_npy(npy, ArraySpec(kind="iu"))
    with pytest.raises(FileFormatError, match="expected dtype float64"):
        read_npy(npy, ArraySpec(dtype="float64"))
    assert read_npy(npy, ArraySpec((..., 4))).shape == (6, 4)
    nan = tmp_path / "nan.npy"
    np.save(nan, np.array([1.0, np.nan]))
    with pytest.raises(FileFormatError, match="NaN"):
        read_npy(nan, ArraySpec(finite=True))
    pickled = tmp_path / "o.npy"
    np.save(pickled, np.array([{"x": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(FileFormatError, match="never unpickles"):
        read_npy(pickled)
    np.savez(tmp_path / "o.npz", o=np.array([{"x": 1}], dtype=object), allow_pickle=True)
    with pytest.raises(FileFormatError, match="field 'o'.*never unpickles"):
        read_npz(tmp_path / "o.npz")


def test_missing_and_unreadable_files(tmp_path, npz):
    for reader in (read_npy, read_npz):
        with pytest.raises(FileFormatError, match="file not found"):
            reader(tmp_path / "missing")
        with pytest.raises(FileFormatError, match="Is a directory"):
            reader(tmp_path)
    with pytest.raises(FileFormatError, match="field 'q': missing array"):
        read_npz(npz, ["a", "q"])
    with pytest.raises(FileFormatError, match="field 'a': expected shape"):
        read_npz(npz, {"a": ArraySpec((3, 2))})


def test_a_broken_npz_is_one_error(npz, tmp_path):
    data = npz.read_bytes()
    for n in (0, 4, 100, len(data) // 2, len(data) - 22, len(data) - 1):
        npz.write_bytes(data[:n])
        with pytest.raises(FileFormatError, match=str(npz)) as info:
            read_npz(npz)
        assert "\n" not in str(info.value)
    # a flipped data byte: the member's CRC no longer matches
    with zipfile.ZipFile(tmp_path / "ref.npz", "w") as zf:
        zf.writestr("a.npy", _npy_bytes(np.arange(100.0)))
    raw = bytearray((tmp_path / "ref.npz").read_bytes())
    raw[200] ^= 0xFF
    npz.write_bytes(bytes(raw))
    with pytest.raises(FileFormatError, match="CRC"):
        read_npz(npz)


def test_npz_members_cannot_claim_more_than_they_hold(tmp_path):
    path = tmp_path / "z.npz"
    with zipfile.ZipFile(path, "w", compression=zipfile.ZIP_BZIP2) as zf:
        zf.writestr("a.npy", _npy_bytes(np.arange(4.0)))
    with pytest.raises(FileFormatError, match="compression method 12"):
        read_npz(path)
    with zipfile.ZipFile(path, "w") as zf:
        zf.writestr("a.npy", _npy_bytes(np.arange(4.0)))
    raw = bytearray(path.read_bytes())
    # the central directory's uncompressed size (offset 24 of the entry) says 1 GB
    cd = raw.rfind(b"PK\x01\x02")
    raw[cd + 24:cd + 28] = struct.pack("<I", 1 << 30)
    path.write_bytes(bytes(raw))
    with pytest.raises(FileFormatError, match="field 'a'"):
        read_npz(path)


def _npy_bytes(a: np.ndarray) -> bytes:
    import io

    buf = io.BytesIO()
    np.lib.format.write_array(buf, a)
    return buf.getvalue()


def test_a_name_both_required_and_optional_keeps_the_required_spec(tmp_path):
    """The fuzz tier found it: the optional entry's None replaced the required spec."""
    path = tmp_path / "z.npz"
    np.savez(path, a=np.zeros(3, dtype=bool))
    with pytest.raises(FileFormatError, match="a"):
        read_npz(path, {"a": ArraySpec(dtype="float64")}, {"a": None})
    with pytest.raises(FileFormatError, match="a"):
        read_npz(path, {"a": None}, {"a": ArraySpec(dtype="float64")})
    assert read_npz(path, ["a"], ["a"])["a"].dtype == bool
