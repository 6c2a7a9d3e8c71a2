"""Shared pieces of the readers' fuzz tests (docs/reliability.md).

Every fuzz test feeds a reader broken versions of a file it could meet (truncated at any length,
flipped bytes, spliced junk, wrong dtypes and shapes, missing and extra keys, huge sizes,
hostile names) and asserts that

- the reader returns or raises a :class:`rig.errors.StudioError` with a one-line message:
  any other exception fails the test with its traceback;
- nothing is written anywhere: no file is opened for writing and nothing is created, renamed
  or removed while the reader runs (Python audit events, :func:`no_writes`), and no stray file
  appears beside the case's folder.

Each case labels its outcome with ``hypothesis.event`` (``read``, or the error class), so
``pytest --hypothesis-show-statistics`` prints how many inputs were tried and how they ended.
The default tier runs :data:`DEFAULT` cases per test, ``-m slow`` :data:`SLOW`; :func:`tiers`
makes both tests of one fuzz body.
"""

from __future__ import annotations

import os
import shutil
import sys
import tempfile
from collections.abc import Callable, Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import Any

import pytest
from hypothesis import HealthCheck, event, given, settings
from hypothesis import strategies as st
from hypothesis.errors import InvalidArgument

from rig.errors import StudioError

DEFAULT = settings(max_examples=150, deadline=None, database=None, derandomize=True,
                   suppress_health_check=[HealthCheck.too_slow, HealthCheck.data_too_large,
                                          HealthCheck.filter_too_much])
"""A few hundred cases per reader in the default tier; derandomized (the same cases every run,
no example database written into the checkout)."""
SLOW = settings(DEFAULT, max_examples=2500, derandomize=False)
"""Thousands of cases, new ones every run (``make test-slow``)."""


def tiers(body: Callable[..., None], **strategies: st.SearchStrategy) -> tuple[Any, Any]:
    """The two tests of one fuzz ``body``: ``given(**strategies)`` under :data:`DEFAULT`, and
    under :data:`SLOW` marked ``slow``. The other parameters of ``body`` are fixtures::

        test_fuzz_x, test_fuzz_x_slow = tiers(fuzz_x, data=st.data())
    """
    return (DEFAULT(given(**strategies)(body)),
            pytest.mark.slow(SLOW(given(**strategies)(body))))

HOSTILE_NAMES = ["..", "../..", "../../etc/passwd", "/etc/passwd", "/", ".", "a/../../b",
                 "nul\x00byte", "x" * 300, "", " ", "cam00/../cam01", "~root", "\\..\\..",
                 "ünïcødé", "a\nb", "$(touch pwned)", "-rf"]
"""Names that would escape a folder, break a path or a terminal if a reader trusted them."""


def hostile_text() -> st.SearchStrategy[str]:
    return st.one_of(st.sampled_from(HOSTILE_NAMES), st.text(max_size=20))


def scalars() -> st.SearchStrategy[Any]:
    """What a YAML or JSON value can be, huge and negative numbers included."""
    return st.one_of(st.none(), st.booleans(), st.integers(-2**70, 2**70),
                     st.sampled_from([0, -1, 2**31, 2**63 - 1, 10**18]),
                     st.floats(allow_nan=True), hostile_text())


def values() -> st.SearchStrategy[Any]:
    return st.recursive(scalars(), lambda inner: st.one_of(
        st.lists(inner, max_size=4), st.dictionaries(st.text(max_size=8), inner, max_size=4)),
        max_leaves=10)


@st.composite
def broken_bytes(draw, data: bytes, boundaries: tuple[int, ...] = ()) -> bytes:
    """``data`` truncated (at any length, favouring small lengths and ``boundaries`` +- 1),
    with flipped bytes, a spliced-in run of junk, a zeroed run, or junk appended."""
    kind = draw(st.sampled_from(["truncate", "flip", "splice", "zero", "append"]))
    n = len(data)
    if kind == "truncate" or n == 0:
        cut = draw(st.one_of(st.integers(0, 16), st.integers(0, max(n - 1, 0)),
                             st.sampled_from([max(0, min(n - 1, b + d))
                                              for b in (*boundaries, n) for d in (-1, 0, 1)])))
        return data[:min(cut, max(n - 1, 0))]
    if kind == "flip":
        out = bytearray(data)
        for pos in draw(st.lists(st.integers(0, n - 1), min_size=1, max_size=8)):
            out[pos] ^= draw(st.integers(1, 255))
        return bytes(out)
    if kind == "splice":
        at = draw(st.integers(0, n))
        junk = draw(st.binary(min_size=1, max_size=64))
        return data[:at] + junk + data[at + draw(st.integers(0, 64)):]
    if kind == "zero":
        at = draw(st.integers(0, n - 1))
        length = draw(st.integers(1, 256))
        return data[:at] + b"\0" * min(length, n - at) + data[at + length:]
    return data + draw(st.binary(min_size=1, max_size=64))


def expect_one_line(call: Callable[[], Any]) -> str | None:
    """Run ``call``: ``None`` when it returns, the message of the :class:`StudioError` it
    raises (asserted to be one non-empty line); any other exception propagates."""
    try:
        call()
    except StudioError as err:
        msg = str(err)
        assert msg.strip() and "\n" not in msg and "\r" not in msg, repr(msg)
        _label(f"one-line {type(err).__name__}")
        return msg
    _label("read")
    return None


def _label(outcome: str) -> None:
    try:
        event(outcome)
    except InvalidArgument:  # called outside a hypothesis test (an exhaustive loop)
        pass


_WRITE_FLAGS = os.O_WRONLY | os.O_RDWR | os.O_CREAT | os.O_TRUNC | os.O_APPEND
_WRITE_EVENTS = {"os.mkdir", "os.rename", "os.replace", "os.remove", "os.rmdir", "os.truncate",
                 "os.symlink", "os.link", "os.chmod", "os.chown", "os.utime", "shutil.copyfile",
                 "shutil.copytree", "shutil.rmtree", "shutil.move", "os.mkfifo", "os.mknod"}
_watch: list[list[str]] = []
"""Open recorders of :func:`no_writes` (the audit hook below is installed once, never removed)."""


def _audit(name: str, args: tuple) -> None:
    if not _watch:
        return
    if name == "open":
        path, mode, flags = args
        writing = (any(c in mode for c in "wax+") if isinstance(mode, str)
                   else bool((flags or 0) & _WRITE_FLAGS))
        if writing and "__pycache__" not in str(path):  # imports may cache bytecode
            _watch[-1].append(f"open({path!r}, {mode or flags!r})")
    elif name == "mmap.__new__" and args[2] == 2:  # mmap.ACCESS_WRITE
        _watch[-1].append(f"writable mmap of fd {args[0]}")
    elif name in _WRITE_EVENTS:
        _watch[-1].append(f"{name}{args!r}")


sys.addaudithook(_audit)


@contextmanager
def no_writes() -> Iterator[None]:
    """Assert that the block opens no file for writing and creates, renames, removes or
    changes nothing anywhere (Python's audit events: ``open`` with a write mode, ``os.*``,
    ``shutil.*``, writable memory maps)."""
    seen: list[str] = []
    _watch.append(seen)
    try:
        yield
    finally:
        _watch.pop()
    assert not seen, f"the reader wrote: {seen}"


@contextmanager
def case_folder(root: Path) -> Iterator[Path]:
    """A fresh folder under ``root`` for one case, removed afterwards; asserts that nothing
    else appeared in ``root``."""
    root.mkdir(parents=True, exist_ok=True)
    before = set(os.listdir(root))
    folder = Path(tempfile.mkdtemp(dir=root))
    try:
        yield folder
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    assert set(os.listdir(root)) == before, sorted(set(os.listdir(root)) ^ before)


def run_reader(call: Callable[[], Any]) -> str | None:
    """:func:`expect_one_line` of ``call`` under :func:`no_writes`."""
    with no_writes():
        return expect_one_line(call)
