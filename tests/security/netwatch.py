"""The watch of the socket checks (tests/security/test_no_listening_socket.py): what a command
run in this process, and any process it starts, does with the network."""

from __future__ import annotations

import os
import socket
import sys
import threading
from pathlib import Path

from rig.cli.main import main

_TCP_LISTEN = "0A"
"""The LISTEN state in /proc/net/tcp (include/net/tcp_states.h)."""
_NET_TABLES = ("tcp", "tcp6", "udp", "udp6", "raw", "raw6")
_watches: list[list[str]] = []
"""Findings of the open :class:`NetWatch` es (the audit hook below is installed once)."""


def _audit_sockets(event: str, args: tuple) -> None:
    if not _watches:
        return
    if event == "socket.__new__" and args[1] in (socket.AF_INET, socket.AF_INET6):
        what = f"created an {socket.AddressFamily(args[1]).name} socket"
    elif event == "socket.bind" and isinstance(args[1], tuple):  # inet addresses are tuples
        what = f"bound a socket to {args[1]!r}"
    else:
        return
    for found in _watches:
        found.append(f"Python: {what}")


sys.addaudithook(_audit_sockets)


def _children(pid: int) -> list[int]:
    kids = []
    for f in Path(f"/proc/{pid}/task").glob("*/children"):
        try:
            kids += [int(k) for k in f.read_text().split()]
        except OSError:  # the thread or process ended
            continue
    return kids


def _descendants(pid: int) -> set[int]:
    """``pid`` and every live process below it."""
    out, todo = {pid}, [pid]
    while todo:
        for kid in _children(todo.pop()):
            if kid not in out:
                out.add(kid)
                todo.append(kid)
    return out


def _socket_inodes(pids: set[int]) -> dict[int, int]:
    """Socket inode -> pid, over the open file descriptors of ``pids``."""
    out = {}
    for pid in pids:
        try:
            fds = os.listdir(f"/proc/{pid}/fd")
        except OSError:
            continue
        for fd in fds:
            try:
                link = os.readlink(f"/proc/{pid}/fd/{fd}")
            except OSError:
                continue
            if link.startswith("socket:["):
                out[int(link[8:-1])] = pid
    return out


def _listeners() -> dict[int, tuple[str, str, str]]:
    """Inode -> (table, local address, state) of every inet socket of this network namespace
    that can receive from the network: TCP in LISTEN, any UDP or raw socket."""
    out = {}
    for table in _NET_TABLES:
        try:
            lines = Path(f"/proc/self/net/{table}").read_text().splitlines()[1:]
        except OSError:
            continue
        for line in lines:
            f = line.split()
            if not table.startswith("tcp") or f[3] == _TCP_LISTEN:
                out[int(f[9])] = (table, f[1], f[3])
    return out


class NetWatch:
    """What a command run in this process, and any process it starts, does with the network:
    Python's audit events (an AF_INET or AF_INET6 socket created, a socket bound to an inet
    address) and, for C code and child processes, a thread that reads ``/proc`` every
    ``interval_s`` for a listening TCP, or any UDP or raw, socket held by this process or a
    descendant. AF_UNIX sockets (multiprocessing's pipes and managers) are not network
    sockets and are not counted; neither are sockets open before the watch started."""

    def __init__(self, interval_s: float = 0.02) -> None:
        self.interval_s = interval_s
        self.findings: list[str] = []
        self.polls = 0
        self.processes: set[int] = set()
        self._stop = threading.Event()

    def _poll(self) -> None:
        me = os.getpid()
        while True:
            pids = _descendants(me)
            self.processes |= pids
            owned = _socket_inodes(pids)
            for inode, (table, local, state) in _listeners().items():
                if inode in owned and inode not in self._seen:
                    self.findings.append(f"/proc: pid {owned[inode]} holds a {table} socket "
                                         f"on {local} (state {state})")
                    self._seen.add(inode)
            self.polls += 1
            if self._stop.wait(self.interval_s):
                return

    def __enter__(self) -> NetWatch:
        self._seen = set(_socket_inodes({os.getpid()}))
        self._thread = threading.Thread(target=self._poll, daemon=True)
        self._thread.start()
        _watches.append(self.findings)
        return self

    def __exit__(self, *exc) -> None:
        _watches.remove(self.findings)
        self._stop.set()
        self._thread.join()


def watched(capsys, *argv) -> NetWatch:
    """``studio argv`` in this process under a :class:`NetWatch`; asserts exit code 0."""
    with NetWatch() as watch:
        code = main([str(a) for a in argv])
    err = capsys.readouterr().err
    assert code == 0, err
    assert watch.polls >= 1
    return watch
