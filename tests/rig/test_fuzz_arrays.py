"""Fuzzing rig.formats.arrays (tests/fuzzing.py): random arrays of every dtype kind and shape,
saved by numpy, then truncated, flipped, spliced; hand-made headers with wrong dtypes, shapes
and huge sizes; archives with hostile member names, extra and missing members, foreign
compression and lying sizes. Only one-line FileFormatErrors come out; intact files read back."""

from __future__ import annotations

import io
import struct
import warnings
import zipfile
from pathlib import Path

import numpy as np
import pytest
from hypothesis import assume
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from rig.formats.arrays import ArraySpec, check_array, read_npy, read_npz
from tests.fuzzing import HOSTILE_NAMES, broken_bytes, case_folder, run_reader, tiers, values

DTYPES = st.one_of(hnp.scalar_dtypes(), hnp.unicode_string_dtypes(max_len=4),
                   hnp.byte_string_dtypes(max_len=4),
                   hnp.array_dtypes(hnp.scalar_dtypes(), max_size=2, allow_subarrays=True))
SHAPES = hnp.array_shapes(min_dims=0, max_dims=4, min_side=0, max_side=4)
ARRAYS = DTYPES.flatmap(lambda dt: hnp.arrays(dt, SHAPES))
DESCRS = ["<f8", "|u1", "<i8", ">f4", "|O", "O", "<U3", "|S2", "|V8", "<m8[s]", "<M8[D]",
          "[('a', '<f4'), ('b', '|O')]", "[('a', '<f4', (2,))]", "{'x': 1}", "<f16", "<c16",
          "nonsense", "<f8)", "", "<" + "f" * 100]


@st.composite
def specs(draw) -> ArraySpec | None:
    if draw(st.booleans()):
        return None
    shape = draw(st.one_of(st.none(), st.lists(st.one_of(st.none(), st.integers(0, 4)),
                                                max_size=4).map(tuple),
                           st.lists(st.one_of(st.none(), st.integers(0, 4)),
                                    max_size=2).map(lambda s: (..., *s))))
    kind = draw(st.one_of(st.none(), st.sampled_from(["f", "iu", "U", "b", "u", "S"])))
    dtype = draw(st.one_of(st.none(), st.sampled_from(["float64", "uint8", "int64", "<U3"])))
    return ArraySpec(shape, kind, dtype, finite=draw(st.booleans()))


def npy_bytes(a: np.ndarray, fortran: bool = False) -> bytes:
    buf = io.BytesIO()
    # (asfortranarray would turn a 0-d array into a 1-d one)
    np.lib.format.write_array(buf, np.asfortranarray(a) if fortran and a.ndim > 1 else a,
                              allow_pickle=False)
    return buf.getvalue()


@st.composite
def header_files(draw) -> bytes:
    """A hand-made header: any descr, shape and order, then some data bytes."""
    shape = draw(st.one_of(
        st.lists(st.one_of(st.integers(0, 4), st.integers(-3, 2**62)), max_size=4).map(tuple),
        values()))
    header = {"descr": draw(st.one_of(st.sampled_from(DESCRS), st.text(max_size=12))),
              "fortran_order": draw(st.one_of(st.booleans(), values())), "shape": shape}
    if draw(st.booleans()):
        header = {k: v for k, v in header.items() if draw(st.booleans())}
    text = repr(header).encode("latin1", "replace")
    text += b" " * ((-(len(text) + 11)) % 64) + b"\n"  # numpy pads the header to 64 bytes
    raw = b"\x93NUMPY\x01\x00" + struct.pack("<H", len(text)) + text
    return raw + draw(st.binary(max_size=96))


@st.composite
def npy_cases(draw) -> tuple[bytes, np.ndarray | None]:
    """(file bytes, the array they hold when intact, else None)."""
    if draw(st.integers(0, 4)) == 0:
        return draw(header_files()), None
    a = draw(ARRAYS)
    assume(not a.dtype.hasobject)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # .npy format 3.0 (unicode field names)
        data = npy_bytes(a, fortran=draw(st.booleans()))
    if draw(st.integers(0, 3)) == 0:
        return data, a
    header_len = len(data) - a.nbytes
    return draw(broken_bytes(data, (6, 8, 10, 12, header_len))), None


def _same(a: np.ndarray, b: np.ndarray) -> bool:
    return a.dtype == b.dtype and a.shape == b.shape and a.tobytes() == b.tobytes()


def _check_npy(root: Path, case, spec, mmap_mode) -> None:
    data, intact = case
    with case_folder(root) as folder:
        path = folder / "a.npy"
        path.write_bytes(data)
        got: list[np.ndarray] = []
        msg = run_reader(lambda: got.append(read_npy(path, spec, mmap_mode=mmap_mode)))
        if msg is not None:
            assert str(path) in msg, msg
            return
        a = np.asarray(got.pop())
        check_array(path, None, a, spec)  # what came back satisfies the spec
        assert not a.dtype.hasobject
        if intact is not None:
            assert _same(a, intact)


@pytest.fixture(scope="module")
def root(tmp_path_factory) -> Path:
    return tmp_path_factory.mktemp("fuzz_arrays")


test_fuzz_npy, test_fuzz_npy_slow = tiers(_check_npy, case=npy_cases(), spec=specs(),
                                          mmap_mode=st.sampled_from([None, "r", "c"]))


# ---------------------------------------------------------------------------------- .npz
MEMBER_NAMES = st.one_of(st.sampled_from(["a", "b", "uv", "K", "frames"]),
                         st.sampled_from(HOSTILE_NAMES), st.text(max_size=8))


@st.composite
def npz_cases(draw) -> tuple[bytes, dict[str, np.ndarray] | None]:
    """(archive bytes, its arrays when intact and plain, else None)."""
    arrays = draw(st.dictionaries(MEMBER_NAMES, ARRAYS, max_size=4))
    assume(not any(a.dtype.hasobject for a in arrays.values()))
    method = draw(st.sampled_from([zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED, zipfile.ZIP_STORED,
                                   zipfile.ZIP_BZIP2, zipfile.ZIP_LZMA]))
    buf = io.BytesIO()
    extras = draw(st.lists(st.sampled_from(["README", "x.txt", "a.npy", "../up.npy", "/abs.npy",
                                            "d/"]), max_size=2))
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)  # duplicate names, .npy format 3.0
        with zipfile.ZipFile(buf, "w", compression=method) as zf:
            for name, a in arrays.items():
                zf.writestr(zipfile.ZipInfo(f"{name}.npy"), npy_bytes(a), compress_type=method)
            for extra in extras:
                zf.writestr(extra, draw(st.binary(max_size=32)))
            stored = [i.filename for i in zf.infolist()]
    data = buf.getvalue()
    # what a reader must find: members stored under their own name (zip cuts a name at NUL),
    # once, with numpy's compression methods
    plain = (method in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED)
             and len(set(stored)) == len(stored))
    intact = {n: a for n, a in arrays.items() if f"{n}.npy" in stored}
    how = draw(st.integers(0, 4))
    if how == 0:
        # a lying size field in the central directory (compressed or uncompressed size, offset)
        cd = data.rfind(b"PK\x01\x02")
        assume(cd >= 0)
        at = cd + draw(st.sampled_from([20, 24, 42]))
        value = draw(st.sampled_from([0, 1, 2**31, 2**32 - 1, len(data) * 2]))
        return data[:at] + struct.pack("<I", value) + data[at + 4:], None
    if how == 1:
        return draw(broken_bytes(data, (4, 26, 30, data.rfind(b"PK\x01\x02"),
                                        data.rfind(b"PK\x05\x06")))), None
    return data, (intact if plain else None)


@st.composite
def npz_requests(draw):
    names = st.one_of(MEMBER_NAMES, st.just("missing"))
    required = draw(st.lists(names, max_size=3, unique=True))
    optional = draw(st.lists(names, max_size=2, unique=True))
    if draw(st.booleans()):
        return ({n: draw(specs()) for n in required}, {n: draw(specs()) for n in optional})
    return required, optional


def _check_npz(root: Path, case, request) -> None:
    data, intact = case
    required, optional = request
    with case_folder(root) as folder:
        path = folder / "z.npz"
        path.write_bytes(data)
        out = {}
        msg = run_reader(lambda: out.update(read_npz(path, required, optional)))
        if msg is not None:
            assert str(path) in msg, msg
            return
        assert set(required) <= set(out)
        for name, a in out.items():
            spec = (required.get(name) if isinstance(required, dict) else None) or (
                optional.get(name) if isinstance(optional, dict) else None)
            check_array(path, name, a, spec)
            if intact is not None and name in intact:
                assert _same(a, intact[name])
        if intact is not None and not required and not optional:
            assert set(out) == set(intact)


test_fuzz_npz, test_fuzz_npz_slow = tiers(_check_npz, case=npz_cases(), request=npz_requests())


@pytest.mark.parametrize("reader", ["npy", "npz"])
def test_truncation_at_every_length(root, reader):
    """Not sampled: every prefix of a small file is one FileFormatError."""
    a = np.arange(12, dtype=np.float32).reshape(3, 4)
    if reader == "npy":
        data = npy_bytes(a)
    else:
        buf = io.BytesIO()
        np.savez(buf, a=a, names=np.array(["cam00", "cam01"]))
        data = buf.getvalue()
    with case_folder(root) as folder:
        path = folder / f"t.{reader}"
        modes = (None, "r") if reader == "npy" else (None,)
        for n in range(len(data)):
            path.write_bytes(data[:n])
            for mode in modes:
                msg = run_reader(lambda m=mode: read_npy(path, mmap_mode=m) if reader == "npy"
                                 else read_npz(path))
                assert msg is not None and str(path) in msg, (n, msg)
