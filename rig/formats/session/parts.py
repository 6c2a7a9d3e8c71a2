"""The host parts of a session: ``parts/<host>/`` with its ``manifest.json`` (written at start
and at stop, checked field by field on reading), its copies of the calibration and studio
configuration, and the trigger box's pulse log ``pulses.bin``; and how the parts of several hosts
merge into one camera order."""

from __future__ import annotations

import contextlib
import datetime as _dt
import json
import math
import os
import shutil
import time
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from rig.errors import ConfigError, FileFormatError
from rig.fileio import atomic_path, atomic_write_text, sha256_file
from rig.formats.session.layout import _NAME_RE, PULSE_RECORD, SESSION_FORMAT, check_name


def software_version() -> str:
    from importlib.metadata import PackageNotFoundError, version

    try:
        return version("studio-suite")
    except PackageNotFoundError:
        return "unknown"


def utc_now() -> str:
    return _dt.datetime.now(_dt.UTC).isoformat(timespec="milliseconds")


def part_dir(session: Path, host: str) -> Path:
    return Path(session) / "parts" / host


def _copy_atomic(src: Path, dst: Path) -> None:
    """Copy ``src`` to ``dst`` so that a crash leaves either the whole copy or none."""
    with atomic_path(dst) as tmp:
        shutil.copyfile(src, tmp)


def create_part(session: Path, host: str, cameras: Sequence[str], *, take: str | None,
                subject: str | None, rig_cameras: Sequence[str] | None,
                studio_config: Path | None = None, calibration: Path | None = None,
                settings: dict[str, Any] | None = None,
                trigger: dict[str, Any] | None = None) -> dict[str, Any]:
    """Create ``parts/<host>/`` with its manifest (status ``recording``) and copies of the
    studio config and calibration. Refuses when the part or one of the camera folders exists."""
    session = Path(session)
    check_name(host, "host")
    for cam in cameras:
        check_name(cam, "camera")
    pdir = part_dir(session, host)
    if pdir.exists():
        raise ConfigError(f"{session}: the session already has a part for host {host!r} "
                          f"({pdir}); record into a new --session folder")
    for cam in cameras:
        if (session / "cameras" / cam).exists():
            raise ConfigError(f"{session}: camera folder {session / 'cameras' / cam} exists; "
                              f"record into a new --session folder")
    if calibration is not None and not Path(calibration).is_file():
        raise FileFormatError(calibration, "calibration file not found")
    if studio_config is not None and not Path(studio_config).is_file():
        raise FileFormatError(studio_config, "studio configuration not found")
    pdir.mkdir(parents=True)
    (session / "cameras").mkdir(exist_ok=True)
    cal = None
    if calibration is not None:
        calibration = Path(calibration)
        _copy_atomic(calibration, pdir / "calibration.yaml")
        cal = {"file": "calibration.yaml", "source": str(calibration.resolve()),
               "sha256": sha256_file(calibration)}
    config_copy = None
    if studio_config is not None:
        _copy_atomic(Path(studio_config), pdir / "studio.yaml")
        config_copy = {"file": "studio.yaml", "source": str(Path(studio_config).resolve())}
    manifest = {
        "format": SESSION_FORMAT, "host": host, "status": "recording",
        "take": take, "subject": subject,
        "start_time_utc": utc_now(), "start_host_ns": time.monotonic_ns(),
        "software": {"name": "studio-suite", "version": software_version()},
        "rig_cameras": list(rig_cameras) if rig_cameras is not None else list(cameras),
        "cameras": list(cameras), "studio_config": config_copy, "calibration": cal,
        "trigger": trigger or {}, "settings": settings or {},
    }
    write_part_manifest(session, host, manifest)
    return manifest


def write_part_manifest(session: Path, host: str, manifest: dict[str, Any]) -> None:
    atomic_write_text(part_dir(session, host) / "manifest.json",
                      json.dumps(manifest, indent=2, default=str))


class PulseLogWriter:
    """Append-only ``parts/<host>/pulses.bin``: the trigger box's (index, timestamp) records."""

    def __init__(self, path: Path) -> None:
        self.path = Path(path)
        self._fd = os.open(self.path, os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)

    def append(self, pulses: Sequence[tuple[int, int]]) -> None:
        if pulses:
            os.write(self._fd, b"".join(PULSE_RECORD.pack(int(i), int(t)) for i, t in pulses))

    def sync(self) -> None:
        os.fsync(self._fd)

    def close(self) -> None:
        if self._fd >= 0:
            with contextlib.suppress(OSError):
                os.fsync(self._fd)
            os.close(self._fd)
            self._fd = -1


def read_pulses(path: Path) -> np.ndarray:
    """(P, 2) int64 (pulse index, box timestamp ns) of a pulse log; a torn tail is ignored."""
    data = Path(path).read_bytes()
    n = len(data) // PULSE_RECORD.size
    return np.frombuffer(data[:n * PULSE_RECORD.size], dtype="<u8").reshape(n, 2).astype(
        np.int64)


# --------------------------------------------------------------------------------- reading


def read_json(path: Path) -> Any:
    try:
        return json.loads(Path(path).read_text(encoding="utf-8"))
    except FileNotFoundError as err:
        raise FileFormatError(path, "file not found") from err
    except (OSError, json.JSONDecodeError, UnicodeDecodeError) as err:
        raise FileFormatError(path, f"unreadable JSON ({err})") from err


_PART_FIELDS: dict[str, tuple[type, ...]] = {
    "host": (str,), "status": (str,), "take": (str, type(None)), "subject": (str, type(None)),
    "start_time_utc": (str, type(None)), "stop_time_utc": (str, type(None)),
    "recovered_utc": (str, type(None)), "stop_reason": (str, type(None)),
    "start_host_ns": (int, type(None)), "software": (dict, type(None)),
    "studio_config": (dict, type(None)), "calibration": (dict, type(None)),
    "trigger": (dict, type(None)), "settings": (dict, type(None)),
    "pulses": (int, type(None)), "frames_expected": (int, type(None)),
    "frames_written": (int, type(None)),
}
"""Types of the manifest part's fields (docs/session-format.md); unknown fields are kept."""


def check_part_manifest(path: Path, m: Any) -> dict[str, Any]:
    """``m`` (a parsed ``parts/<host>/manifest.json``) if every field the readers use has its
    documented type; otherwise :class:`FileFormatError` naming the file and the field. Camera
    names and the calibration copy's file name must stay inside the session folder."""
    if not isinstance(m, dict) or m.get("format") != SESSION_FORMAT:
        raise FileFormatError(path, f"expected format {SESSION_FORMAT!r}", field="format")
    for key, types in _PART_FIELDS.items():
        v = m.get(key)
        if not isinstance(v, types) or isinstance(v, bool):
            want = " or ".join("null" if t is type(None) else t.__name__ for t in types)
            raise FileFormatError(path, f"expected {want}, got {v!r}", field=key)
        if isinstance(v, int) and v < 0 and key != "start_host_ns":
            raise FileFormatError(path, f"expected a count >= 0, got {v}", field=key)
    if "cameras" not in m:
        raise FileFormatError(path, "missing: the cameras this host records", field="cameras")
    for key in ("cameras", "rig_cameras"):
        names = m.get(key, [])
        if not isinstance(names, list) or not all(isinstance(n, str) and _NAME_RE.match(n)
                                                  for n in names):
            raise FileFormatError(path, "expected a list of camera names (letters, digits, '.', "
                                        f"'_', '-'), got {names!r}", field=key)
    for key in ("calibration", "studio_config"):
        name = (m.get(key) or {}).get("file")
        if name is not None and (not isinstance(name, str) or not _NAME_RE.match(name)):
            raise FileFormatError(path, f"expected a file name inside the part folder, got "
                                        f"{name!r}", field=f"{key}.file")
    rate = (m.get("trigger") or {}).get("rate_hz")
    if rate is not None and (isinstance(rate, bool) or not isinstance(rate, int | float)
                             or not math.isfinite(rate) or rate <= 0):
        raise FileFormatError(path, f"expected a trigger rate in Hz > 0 or null, got {rate!r}",
                              field="trigger.rate_hz")
    return m


def parts_without_manifest(session: Path) -> list[str]:
    """Hosts whose ``parts/<host>/`` folder has no ``manifest.json``: their recorder was stopped
    between creating the folder and writing the manifest, before any camera folder existed,
    so nothing of theirs was recorded."""
    parts = Path(session) / "parts"
    if not parts.is_dir():
        return []
    return sorted(p.name for p in parts.iterdir()
                  if p.is_dir() and not (p / "manifest.json").is_file())


def read_parts(session: Path) -> dict[str, dict[str, Any]]:
    """Manifests of every host part, by host name (sorted). Part folders without a manifest
    (:func:`parts_without_manifest`) hold nothing and are left out."""
    session = Path(session)
    if not session.is_dir():
        raise FileFormatError(session, "session folder not found")
    files = sorted((session / "parts").glob("*/manifest.json"))
    if not files:
        empty = parts_without_manifest(session)
        if empty:
            raise FileFormatError(session, f"nothing was recorded: parts/{empty[0]}/ has no "
                                           f"manifest.json (the recorder was stopped before it "
                                           f"started recording)")
        raise FileFormatError(session, "not a session folder: no parts/<host>/manifest.json")
    parts = {}
    for f in files:
        parts[f.parent.name] = check_part_manifest(f, read_json(f))
    return parts


def merged_camera_order(parts: dict[str, dict[str, Any]], session: Path) -> list[str]:
    """Cameras of all parts in rig order; parts must agree on the rig and not overlap."""
    owner: dict[str, str] = {}
    for host, m in parts.items():
        for cam in m.get("cameras", []):
            if cam in owner:
                raise FileFormatError(session, f"camera {cam!r} is recorded by two hosts "
                                               f"({owner[cam]!r} and {host!r})", camera=cam)
            owner[cam] = host
    rigs = {tuple(m.get("rig_cameras") or m.get("cameras", [])) for m in parts.values()}
    if len(rigs) == 1:
        order = list(next(iter(rigs)))
    else:  # parts written without the full rig list: concatenate, each in its own order
        order = []
        for r in rigs:
            if not set(r) <= set(owner):
                raise FileFormatError(session, f"the parts disagree on the rig's cameras: "
                                               f"{sorted(rigs)}")
        for m in parts.values():
            order += [c for c in m.get("cameras", []) if c not in order]
    missing = [c for c in owner if c not in order]
    if missing:
        raise FileFormatError(session, f"cameras {missing} are recorded but not in the rig")
    return [c for c in order if c in owner]
