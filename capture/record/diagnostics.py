"""The diagnostics report of a recording: per camera frames, gaps and their causes, latency,
timestamp jitter and drift against the trigger, ring-buffer high-water marks, disconnects and
reconnects; written as ``parts/<host>/diagnostics.json`` and ``diagnostics.txt``.

Gap causes come from the records on disk, between consecutive records of a camera (by trigger
index): within one connection segment, ``dropped`` = frames the device numbered but the host
never got (frame-id gap), ``missed`` = pulses with no frame id used (the camera did not
trigger); across a reconnect, ``disconnect``; ``host-overflow`` = the ring was full (metadata
kept); ``start`` / ``end`` = before the camera's first / after its last frame.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from rig.fileio import atomic_write_text
from rig.formats.session import (
    FLAG_DUPLICATE,
    FLAG_HOST_ANCHORED,
    FLAG_UNMATCHED,
    HOST_OVERFLOW,
    INDEX_DTYPE,
    STATUS_NAMES,
    read_index,
    read_pulses,
)

REPORT_FORMAT = "studio-session-diagnostics/1"
MAX_LISTED_RANGES = 1000


def ranges(indices: np.ndarray) -> list[list[int]]:
    """Sorted integers as inclusive ``[first, last]`` runs: [0, 5, 6] -> [[0, 0], [5, 6]]."""
    idx = np.asarray(indices, dtype=np.int64)
    if not idx.size:
        return []
    breaks = np.flatnonzero(np.diff(idx) != 1)
    starts = np.concatenate([[0], breaks + 1])
    ends = np.concatenate([breaks, [idx.size - 1]])
    return [[int(idx[s]), int(idx[e])] for s, e in zip(starts, ends)]


def ranges_text(runs: list[list[int]], limit: int = 12) -> str:
    parts = [f"{a}" if a == b else f"{a}-{b}" for a, b in runs[:limit]]
    return ", ".join(parts) + (f", ... ({len(runs) - limit} more runs)" if len(runs) > limit
                               else "")


def pulse_times(pulses: np.ndarray | None, indices: np.ndarray, period_ns: float) -> np.ndarray:
    """(F,) box timestamps of pulses ``indices``; records lost by the box are interpolated at
    the nominal period from the nearest record before them. NaN without a pulse log."""
    if pulses is None or not len(pulses):
        return np.full(len(indices), np.nan)
    idx, ts = pulses[:, 0], pulses[:, 1].astype(np.float64)
    j = np.clip(np.searchsorted(idx, indices, side="right") - 1, 0, len(idx) - 1)
    return ts[j] + (indices - idx[j]) * period_ns


def gap_causes(rows: np.ndarray, n_expected: int) -> dict[str, int]:
    """Missing pulses of one camera in 0..n_expected-1 by cause (see the module docstring)."""
    ti = rows["trigger_index"]
    known = (ti >= 0) & (ti < n_expected)
    k = rows[known]
    k = k[np.argsort(k["trigger_index"], kind="stable")]
    causes = {"dropped": 0, "missed": 0, "disconnect": 0, "host-overflow": 0, "start": 0,
              "end": 0}
    causes["host-overflow"] = int((k["status"] == HOST_OVERFLOW).sum())
    if not k.size:
        causes["start"] = n_expected
        return causes
    causes["start"] = int(k["trigger_index"][0])
    causes["end"] = int(n_expected - 1 - k["trigger_index"][-1])
    gap = np.diff(k["trigger_index"]) - 1
    same = np.diff(k["segment"].astype(np.int64)) == 0
    id_gap = np.clip(np.diff(k["unwrapped_frame_id"]) - 1, 0, None)
    dropped = np.minimum(id_gap, gap)
    causes["disconnect"] = int(gap[~same].sum())
    causes["dropped"] = int(dropped[same].sum())
    causes["missed"] = int((gap - dropped)[same].sum())
    return causes


def analyze_camera(name: str, rows: np.ndarray, n_expected: int, pulses: np.ndarray | None,
                   period_ns: float, box_offset_ns: float | None) -> dict[str, Any]:
    """The disk-derived part of one camera's report."""
    ti = rows["trigger_index"]
    pix = (ti >= 0) & (rows["status"] != HOST_OVERFLOW)
    in_range = pix & (ti < n_expected)
    present = np.unique(ti[in_range])
    missing = np.setdiff1d(np.arange(n_expected, dtype=np.int64), present)
    runs = ranges(missing)
    statuses: dict[str, int] = {}
    for code, count in zip(*np.unique(rows["status"][pix], return_counts=True)):
        statuses[STATUS_NAMES[int(code)]] = int(count)
    out: dict[str, Any] = {
        "camera": name, "frames": int(present.size), "expected": int(n_expected),
        "missing": int(missing.size), "missing_by_cause": gap_causes(rows, n_expected),
        "missing_ranges": runs[:MAX_LISTED_RANGES],
        "missing_ranges_truncated": len(runs) > MAX_LISTED_RANGES,
        "status_counts": statuses,
        "unmatched": int(((rows["flags"] & FLAG_UNMATCHED) != 0).sum()),
        "duplicates": int(((rows["flags"] & FLAG_DUPLICATE) != 0).sum()),
        "host_anchored_frames": int(((rows["flags"] & FLAG_HOST_ANCHORED) != 0).sum()),
        "first_trigger_index": int(present[0]) if present.size else None,
        "last_trigger_index": int(present[-1]) if present.size else None,
    }
    segs = []
    for s in np.unique(rows["segment"][pix & (ti >= 0)]):
        m = in_range & (rows["segment"] == s)
        if m.any():
            segs.append({"segment": int(s), "frames": int(m.sum()),
                         "first_trigger_index": int(ti[m].min()),
                         "last_trigger_index": int(ti[m].max())})
    out["segments"] = segs
    out.update(_timing(rows[in_range], pulses, period_ns, box_offset_ns))
    return out


def _timing(rows: np.ndarray, pulses: np.ndarray | None, period_ns: float,
            box_offset_ns: float | None) -> dict[str, Any]:
    """Latency (host arrival - pulse), and device-timestamp jitter and drift against the
    pulses: a line fitted per segment, device ts = a * box ts + b; drift = (a - 1) in ppm."""
    empty = {"latency_ms": None, "latency_reference": None, "timestamp_jitter_us": None,
             "clock_drift_ppm": None}
    if not rows.size or pulses is None:
        return empty
    b = pulse_times(pulses, rows["trigger_index"], period_ns)
    lat = rows["host_ns"].astype(np.float64) - b
    if box_offset_ns is not None:
        lat += box_offset_ns  # pulse host time = box ts - (box - host) offset
        ref = "trigger pulse (box clock mapped to host)"
    else:
        lat -= lat.min()
        ref = "above the camera's minimum (box clock offset unknown)"
    out: dict[str, Any] = {"latency_ms": {"min": round(float(lat.min()) / 1e6, 3),
                                          "p50": round(float(np.percentile(lat, 50)) / 1e6, 3),
                                          "p95": round(float(np.percentile(lat, 95)) / 1e6, 3),
                                          "max": round(float(lat.max()) / 1e6, 3)},
                           "latency_reference": ref}
    residuals: list[np.ndarray] = []
    best: tuple[int, float] | None = None
    for s in np.unique(rows["segment"]):
        m = rows["segment"] == s
        if m.sum() < 3:
            continue
        x = b[m] - b[m][0]
        y = (rows["device_timestamp_ns"][m] - rows["device_timestamp_ns"][m][0]).astype(
            np.float64)
        if x[-1] <= 0:
            continue
        slope, icpt = np.polyfit(x, y, 1)
        residuals.append(y - (slope * x + icpt))
        if best is None or m.sum() > best[0]:
            best = (int(m.sum()), slope)
    if residuals:
        assert best is not None  # set with the first residuals
        r = np.concatenate(residuals)
        out["timestamp_jitter_us"] = {"std": round(float(r.std()) / 1e3, 4),
                                      "max": round(float(np.abs(r).max()) / 1e3, 4)}
        out["clock_drift_ppm"] = round(float(best[1] - 1.0) * 1e6, 3)
    else:
        out["timestamp_jitter_us"] = out["clock_drift_ppm"] = None
    return out


def _disconnects(events: list[dict[str, Any]], segments: list[dict[str, Any]]) -> list[dict]:
    by_seg = {s["segment"]: s for s in segments}
    out, open_ = [], None
    for ev in events:
        if ev.get("event") == "disconnect":
            seg = int(ev.get("segment", 0))
            open_ = {"host_ns": ev.get("host_ns"), "message": ev.get("message"),
                     "segment_before": seg,
                     "last_trigger_before": by_seg.get(seg, {}).get("last_trigger_index"),
                     "outage_s": None, "first_trigger_after": None, "reconnected": False}
            out.append(open_)
        elif ev.get("event") == "reconnect" and open_ is not None:
            seg = int(ev.get("segment", 0))
            open_.update(outage_s=ev.get("outage_s"), reconnected=True,
                         first_trigger_after=by_seg.get(seg, {}).get("first_trigger_index"))
            open_ = None
    return out


def build_report(session: Path, *, host: str, cameras: list[str], n_expected: int,
                 rate_hz: float, box_offset_ns: float | None,
                 runtime: dict[str, dict[str, Any]] | None, state: str, reason: str | None,
                 started_utc: str | None, stopped_utc: str | None, duration_s: float | None,
                 box: dict[str, Any] | None,
                 sync: dict[str, Any] | None = None) -> dict[str, Any]:
    """The report of one host part, from its files on disk plus the recorder's counters.

    ``sync``: :meth:`capture.record.recorder.Recorder.synchronization` (plus the software
    trigger's statistics); ``None``: every camera on the trigger box's line."""
    session = Path(session)
    pfile = session / "parts" / host / "pulses.bin"
    pulses = read_pulses(pfile) if pfile.is_file() else None
    period = 1e9 / rate_hz
    cams = []
    for name in cameras:
        index = session / "cameras" / name / "index.bin"
        # a camera whose stream never opened (the recorder was killed first) has no frames
        rows = read_index(index) if index.exists() else np.zeros(0, INDEX_DTYPE)
        rep = analyze_camera(name, rows, n_expected, pulses, period, box_offset_ns)
        rt = (runtime or {}).get(name, {})
        rep["ring"] = rt.get("ring")
        rep["writer"] = rt.get("writer")
        rep["acquisition"] = rt.get("acquisition")
        rep["anchors"] = rt.get("anchors")
        rep["matcher_clock_rate_ppm"] = rt.get("clock_rate_ppm")
        rep["sync"] = ((sync or {}).get("cameras") or {}).get(name, "line")
        rep["match_residual_ms"] = (rt.get("writer") or {}).get("match_residual_ms")
        rep["disconnects"] = _disconnects(rt.get("events", []), rep["segments"])
        rep["events"] = rt.get("events", [])
        cams.append(rep)
    written = sum((c["writer"] or {}).get("bytes_written", 0) for c in cams)
    sync = dict(sync or {"summary": "hardware (trigger box)", "hardware_synchronized": True,
                         "cameras": dict.fromkeys(cameras, "line")})
    return {
        "format": REPORT_FORMAT, "host": host, "state": state, "reason": reason,
        "synchronization": sync,
        "started_utc": started_utc, "stopped_utc": stopped_utc, "duration_s": duration_s,
        "trigger": {"rate_hz": rate_hz, "frames_expected": n_expected,
                    "box_host_offset_ns": box_offset_ns, **(box or {})},
        "totals": {"frames": sum(c["frames"] for c in cams),
                   "expected": n_expected * len(cams),
                   "missing": sum(c["missing"] for c in cams),
                   "bytes_written": written,
                   "write_mb_s": (round(written / duration_s / 1e6, 2)
                                  if duration_s else None)},
        "cameras": cams,
    }


def _fmt(v: Any, spec: str = "") -> str:
    return "-" if v is None else format(v, spec)


def report_text(report: dict[str, Any]) -> str:
    """The human-readable report."""
    t, tot = report["trigger"], report["totals"]
    sync = report.get("synchronization") or {}
    lines = [f"host {report['host']}: {report['state']}"
             + (f" ({report['reason']})" if report.get("reason") else ""),
             f"synchronization: {sync.get('summary', 'hardware (trigger box)')}"
             + ("" if sync.get("hardware_synchronized", True) else
                " -- frames with one trigger index were not exposed together"),
             f"trigger: {t.get('pulses', '?')} pulses at {t['rate_hz']:g} Hz from "
             f"{t.get('name', 'the trigger box')}, records lost: {_fmt(t.get('records_lost'))};"
             f" {t['frames_expected']} frames expected per camera",
             f"totals: {tot['frames']} of {tot['expected']} frames, {tot['missing']} missing, "
             f"{tot['bytes_written'] / 1e6:.1f} MB written ({_fmt(tot['write_mb_s'])} MB/s)",
             "",
             f"{'camera':<10} {'frames':>7} {'miss':>5} {'drop':>5} {'missd':>5} {'disc':>5} "
             f"{'ovfl':>5} {'start':>5} {'end':>4} {'incpl':>5} {'unm':>4} "
             f"{'lat p50/p95 ms':>15} {'jit us':>7} {'drift ppm':>9} {'ring max':>8} "
             f"{'reconn':>6}"]
    for c in report["cameras"]:
        m = c["missing_by_cause"]
        lat = c.get("latency_ms")
        lat_s = f"{lat['p50']:.2f}/{lat['p95']:.2f}" if lat else "-"
        jit = c.get("timestamp_jitter_us")
        ring = c.get("ring") or {}
        acq = c.get("acquisition") or {}
        lines.append(
            f"{c['camera']:<10} {c['frames']:>7} {c['missing']:>5} {m['dropped']:>5} "
            f"{m['missed']:>5} {m['disconnect']:>5} {m['host-overflow']:>5} {m['start']:>5} "
            f"{m['end']:>4} {c['status_counts'].get('incomplete', 0):>5} "
            f"{c['unmatched'] + c['duplicates']:>4} {lat_s:>15} "
            f"{_fmt(jit['std'] if jit else None, '.3f'):>7} "
            f"{_fmt(c.get('clock_drift_ppm'), '.2f'):>9} "
            f"{_fmt(ring.get('high_water_fraction'), '.0%'):>8} "
            f"{_fmt(acq.get('reconnects')):>6}")
    loose = [c for c in report["cameras"] if c.get("sync", "line") != "line"]
    if loose:
        lines += ["", "not hardware-synchronized (|exposure or predicted time - pulse| ms):"]
        for c in loose:
            r = c.get("match_residual_ms")
            lines.append(f"  {c['camera']}: {c['sync']}, residual p50/p95/max "
                         + (f"{r['p50']:.3f}/{r['p95']:.3f}/{r['max']:.3f}" if r else "-"))
        st = sync.get("software_trigger") or {}
        if st.get("trigger_spread_ms"):
            sp = st["trigger_spread_ms"]
            lines.append(f"  software trigger: pulse release to the last camera's trigger, "
                         f"p50/p95/max {sp['p50']:.3f}/{sp['p95']:.3f}/{sp['max']:.3f} ms")
            for cam, cs in (st.get("cameras") or {}).items():
                if cs["skipped"] or cs["errors"]:
                    lines.append(f"  {cam}: {cs['skipped']} pulses skipped, {cs['errors']} "
                                 f"trigger errors ({cs['last_error']})")
    gaps = [c for c in report["cameras"] if c["missing_ranges"]]
    if gaps:
        lines += ["", "missing trigger indices:"]
        lines += [f"  {c['camera']}: {ranges_text(c['missing_ranges'])}" for c in gaps]
    disc = [(c["camera"], d) for c in report["cameras"] for d in c.get("disconnects", [])]
    if disc:
        lines += ["", "disconnects:"]
        for cam, d in disc:
            back = (f"back after {d['outage_s']:.2f} s, first frame at trigger "
                    f"{_fmt(d['first_trigger_after'])}" if d["reconnected"]
                    else "not reconnected")
            lines.append(f"  {cam}: lost after trigger {_fmt(d['last_trigger_before'])}; {back}")
    errors = [(c["camera"], e) for c in report["cameras"] for e in c.get("events", [])
              if e.get("event") in ("write-error", "failed")]
    if errors:
        lines += ["", "errors:"]
        lines += [f"  {cam}: {e['event']}: {e.get('message')}" for cam, e in errors]
    return "\n".join(lines) + "\n"


def write_report(part: Path, report: dict[str, Any], text: str) -> None:
    atomic_write_text(Path(part) / "diagnostics.json", json.dumps(report, indent=2,
                                                                  default=str))
    atomic_write_text(Path(part) / "diagnostics.txt", text)
