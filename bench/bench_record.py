"""Recorder benchmark: 14 simulated cameras at 1024 x 1024, Mono8, against this disk's ceiling.

What is measured, and why the comparison is fair:

* **raw baseline** (the ceiling): the write pattern a recorder must have, without the recorder.
  One writer thread per camera appends frame-sized records (an 80-byte header + the frame,
  ``--batch`` records per ``writev``, as the recorder's writers batch them) to chunk files of
  ``--chunk-mib`` and one 96-byte index record per frame to an index file; one sync thread per
  camera fsyncs chunk and index every ``fsync_interval_s`` (1 s) and drops the synced pages:
  the recorder's durability guarantee (docs/session-format.md). No checksums, no matching, no
  acquisition: only what the disk and the kernel cost. Run for ``--raw-seconds`` (20 s: long
  enough that the page cache's dirty limit no longer flatters it) right before every
  recording, since the disk is shared and its bandwidth moves with the other work (by a
  factor of two within one run here): each step's ratio is against the baseline measured just
  before it, and the conservative ratio against the best baseline of the whole run.
* **saturated recorder**: the recorder driven faster than the disk can take (an offered load
  of 1.25 x the raw baseline): its write rate "as fast as possible" (drops are expected there).
* **zero-drop steps**: the trigger rate stepped up 5 Hz at a time, from about 70 % of the
  saturated rate, each step ``--duration`` seconds (60), until a step drops. Zero drops: state
  complete, no missing trigger index in any camera (ground truth: the simulated cameras'
  logs), no ring overflow, no unmatched frame. The **write ratio** is the recorder's MB/s at the
  highest zero-drop rate over the raw baseline measured just before that step. At a zero-drop rate the recorder writes only
  what the cameras deliver, so the ratio cannot exceed rate x frame size x cameras / raw.
* **CPU per camera**: process CPU time (user + system) / wall / cameras, split into the
  simulator's part (the box's pulse thread, and the thread CPU time spent inside the simulated
  cameras' ``read`` / ``read_into``: timing the triggers and writing pixels, which real
  hardware does not cost) and the recorder's (the rest, minus this benchmark's own helper
  threads). The simulated cameras write each frame straight into its ring slot
  (``read_into``, as a DMA driver with preallocated buffers would; into a slot they filled
  before, only the code band changes), so the recorder itself copies no pixel before the
  kernel's copy into the page cache.

The machine is shared with other work: the load average before and after each step is in the
JSON, next to each figure. Disk footprint: at 80 Hz 14 cameras write 70 GB a minute, more than
the disk holds, so closed chunks are deleted while a step runs (a janitor thread, in the raw
baseline too; ``--keep-chunks`` keeps them); at most two chunks per camera exist at a time.
Writes bench/results/record.json and prints a table; asserts nothing. ``--quick``: 10 s steps.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import resource
import shutil
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

from capture.record.recorder import RecordConfig, Recorder
from rig.drivers.simulated.hardware import make_simulated_studio_hardware
from rig.drivers.simulated.studio_rig import StudioRigConfig, make_studio_rig
from rig.formats.session import FRAME_HEADER_SIZE, INDEX_RECORD_SIZE

RESULTS = Path(__file__).resolve().parent / "results" / "record.json"
STEP_HZ = 5.0
OFFERED_LOAD = 1.25
"""Saturation run: trigger rate = this x the raw baseline's frame rate."""
BENCH_THREADS = ("janitor", "cpu sampler")
MAX_RATE_HZ = 500.0
"""Highest trigger rate the benchmark asks for (the box takes up to 1 kHz)."""


# ------------------------------------------------------------------------------ helpers

def cpu_seconds() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def load_average() -> list[float]:
    return [round(v, 2) for v in os.getloadavg()]


class Janitor(threading.Thread):
    """Deletes every chunk file but the newest of each camera folder under ``root``."""

    def __init__(self, root: Path, pattern: str) -> None:
        super().__init__(name="janitor", daemon=True)
        self.root, self.pattern = root, pattern
        self.halt = threading.Event()
        self.deleted = 0

    def run(self) -> None:
        while not self.halt.wait(0.25):
            for folder in [p for p in self.root.rglob("*") if p.is_dir()]:
                for old in sorted(folder.glob(self.pattern))[:-1]:
                    try:
                        old.unlink()
                        self.deleted += 1
                    except FileNotFoundError:
                        pass

    def stop(self) -> None:
        self.halt.set()
        self.join()


class ThreadCpu(threading.Thread):
    """Samples the CPU seconds of named threads (Linux /proc), keeping each thread's last."""

    def __init__(self) -> None:
        super().__init__(name="cpu sampler", daemon=True)
        self.halt = threading.Event()
        self.last: dict[int, tuple[str, float]] = {}
        self.tick = os.sysconf("SC_CLK_TCK") if hasattr(os, "sysconf") else 100

    def sample(self) -> None:
        names = {t.native_id: t.name for t in threading.enumerate()}
        for tid in os.listdir("/proc/self/task"):
            try:
                with open(f"/proc/self/task/{tid}/stat") as fh:
                    f = fh.read().rsplit(")", 1)[1].split()
            except OSError:
                continue
            prev = self.last.get(int(tid))
            name = names.get(int(tid)) or (prev[0] if prev else "?")
            self.last[int(tid)] = (name, (int(f[11]) + int(f[12])) / self.tick)

    def run(self) -> None:
        while not self.halt.wait(0.2):
            self.sample()

    def stop(self) -> dict[str, float]:
        self.halt.set()
        self.join()
        self.sample()
        out: dict[str, float] = {}
        for name, cpu in self.last.values():
            out[name] = out.get(name, 0.0) + cpu
        return out


# ------------------------------------------------------------------------- raw baseline

def raw_baseline(folder: Path, n_cameras: int, frame_bytes: int, seconds: float, *,
                 batch: int, chunk_bytes: int, fsync_interval_s: float,
                 keep_chunks: bool) -> dict:
    """MB/s (10^6) of the recorder's write pattern without the recorder (module docstring)."""
    payload = np.random.default_rng(0).integers(0, 256, frame_bytes, dtype=np.uint8)
    header = bytes(FRAME_HEADER_SIZE)
    index_block = bytes(INDEX_RECORD_SIZE * batch)
    record = FRAME_HEADER_SIZE + frame_bytes
    written = [0] * n_cameras
    stop_at = time.monotonic() + seconds
    halt = threading.Event()

    class Stream:
        def __init__(self, i: int) -> None:
            self.dir = folder / f"cam{i:02d}"
            self.dir.mkdir(parents=True)
            self.index = os.open(self.dir / "index.bin", os.O_WRONLY | os.O_CREAT | os.O_APPEND,
                                 0o644)
            self.chunk, self.number, self.size, self.dropped = -1, -1, 0, 0
            self.retired: list[int] = []
            self.lock = threading.Lock()

        def roll(self) -> None:
            fd = os.open(self.dir / f"chunk-{self.number + 1:06d}.sfr",
                         os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
            with self.lock:
                if self.chunk >= 0:
                    self.retired.append(self.chunk)
                self.chunk, self.number, self.size, self.dropped = fd, self.number + 1, 0, 0

        def sync(self) -> None:
            with self.lock:
                retired, self.retired = self.retired, []
                fd, number = os.dup(self.chunk), self.number
                size, dropped = self.size, self.dropped
            for old in retired:
                os.fsync(old)
                os.posix_fadvise(old, 0, 0, os.POSIX_FADV_DONTNEED)
                os.close(old)
            os.fsync(fd)
            os.posix_fadvise(fd, dropped, size - dropped, os.POSIX_FADV_DONTNEED)
            os.close(fd)
            with self.lock:
                if self.number == number:
                    self.dropped = size
            os.fsync(self.index)

    streams = [Stream(i) for i in range(n_cameras)]

    def write(i: int) -> None:
        s = streams[i]
        iov = [header, payload] * batch
        while time.monotonic() < stop_at:
            if s.chunk < 0 or s.size + batch * record > chunk_bytes:
                s.roll()
            n = os.writev(s.chunk, iov)
            s.size += n
            os.write(s.index, index_block)
            written[i] += n

    def sync(i: int) -> None:
        while not halt.wait(fsync_interval_s):
            if streams[i].chunk >= 0:
                streams[i].sync()

    janitor = None if keep_chunks else Janitor(folder, "chunk-*.sfr")
    threads = [threading.Thread(target=write, args=(i,)) for i in range(n_cameras)]
    syncers = [threading.Thread(target=sync, args=(i,)) for i in range(n_cameras)]
    load0, cpu0, t0 = load_average(), cpu_seconds(), time.perf_counter()
    for t in [*threads, *syncers, *([janitor] if janitor else [])]:
        t.start()
    for t in threads:
        t.join()
    for s in streams:
        s.sync()
    elapsed = time.perf_counter() - t0
    halt.set()
    for t in syncers:
        t.join()
    cpu = cpu_seconds() - cpu0
    if janitor:
        janitor.stop()
    for s in streams:
        os.close(s.chunk)
        os.close(s.index)
    shutil.rmtree(folder, ignore_errors=True)
    return {"mb_s": round(sum(written) / elapsed / 1e6, 1), "seconds": round(elapsed, 2),
            "bytes": sum(written), "writer_threads": n_cameras, "sync_threads": n_cameras,
            "records_per_writev": batch, "chunk_bytes": chunk_bytes,
            "fsync_interval_s": fsync_interval_s,
            "cpu_per_camera_percent": round(100 * cpu / elapsed / n_cameras, 2),
            "load_average_before": load0, "load_average_after": load_average()}


# ----------------------------------------------------------------------------- recorder

def record_step(folder: Path, rate_hz: float, duration_s: float, a) -> dict:
    """One recording of ``duration_s`` at ``rate_hz``; ground truth from the simulator."""
    rig = make_studio_rig(StudioRigConfig(n_cameras=a.cameras, image_size=(a.size, a.size)),
                          rng=np.random.default_rng(0))
    hw = make_simulated_studio_hardware(rig, rng=np.random.default_rng(1), pixel_format="Mono8",
                                        buffer_frames=64, image_pool=4)
    sim_ns = [0] * a.cameras

    def timed(i, read):
        def read_timed(*args):
            t = time.thread_time_ns()
            try:
                return read(*args)
            finally:
                sim_ns[i] += time.thread_time_ns() - t
        return read_timed

    for i, cam in enumerate(hw.cameras):
        cam.read, cam.read_into = timed(i, cam.read), timed(i, cam.read_into)
    session = folder / f"rate{rate_hz:g}"
    cfg = RecordConfig(compress=a.compress, ring_seconds=a.ring_seconds, host="bench",
                       chunk_bytes=a.chunk_mib << 20)
    janitor = None if a.keep_chunks else Janitor(session / "cameras", "chunk-*.sfr")
    threads = ThreadCpu()
    load0 = load_average()
    try:
        rec = Recorder(session, hw.cameras, hw.trigger_box, rate_hz=rate_hz, config=cfg)
        threads.start()
        if janitor:
            janitor.start()
        cpu0, t0 = cpu_seconds(), time.perf_counter()
        res = rec.run(seconds=duration_s)
        wall, cpu = time.perf_counter() - t0, cpu_seconds() - cpu0
    finally:
        if janitor and janitor.is_alive():
            janitor.stop()
        by_thread = threads.stop() if threads.is_alive() else {}
        n_pulses = len(hw.box_device.pulses)
        truth = sum(sum(1 for r in c.log if r.fate == "delivered" and r.trigger_index < n_pulses)
                    for c in hw.cameras)
        hw.close()
    cams = res.report["cameras"]
    overflows = sum(c["ring"]["overflows"] for c in cams)
    box_cpu = sum(v for k, v in by_thread.items() if k.endswith(" pulses"))
    bench_cpu = sum(v for k, v in by_thread.items() if k in BENCH_THREADS)
    sim_cpu = sum(sim_ns) / 1e9 + box_cpu
    n = a.cameras
    out = {
        "rate_hz": rate_hz, "duration_s": res.report["duration_s"], "state": res.state,
        "frames": res.report["totals"]["frames"], "expected": res.report["totals"]["expected"],
        "frames_delivered_by_simulator": truth,
        "missing": res.report["totals"]["missing"],
        "missing_by_cause": {k: sum(c["missing_by_cause"][k] for c in cams)
                             for k in cams[0]["missing_by_cause"]},
        "ring_overflows": overflows,
        "ring_high_water_max": max(c["ring"]["high_water_fraction"] for c in cams),
        "unmatched": sum(c["unmatched"] + c["duplicates"] for c in cams),
        "write_mb_s": res.report["totals"]["write_mb_s"],
        "frames_per_batch": round(sum(c["writer"]["frames_written"] for c in cams)
                                  / max(1, sum(c["writer"]["batches"] for c in cams)), 2),
        "sync_round_max_s": max(c["writer"]["sync_seconds_max"] for c in cams),
        "cpu_per_camera_percent": round(100 * cpu / wall / n, 2),
        "cpu_per_camera_percent_recorder": round(100 * (cpu - sim_cpu - bench_cpu) / wall / n,
                                                 2),
        "cpu_per_camera_percent_simulator": round(100 * sim_cpu / wall / n, 2),
        "cpu_seconds_per_camera": round(cpu / n, 3),
        "latency_p95_ms_max": max((c["latency_ms"] or {}).get("p95", 0) for c in cams),
        "load_average_before": load0, "load_average_after": load_average(),
    }
    out["zero_drops"] = (res.state == "complete" and out["missing"] == 0 and overflows == 0
                         and out["unmatched"] == 0)
    shutil.rmtree(session, ignore_errors=True)
    return out


def print_step(label: str, s: dict) -> None:
    print(f"  {label:>10} {s['rate_hz']:6.1f} Hz: {s['frames']}/{s['expected']} frames, "
          f"{s['missing']} missing, {s['ring_overflows']} overflows, ring max "
          f"{100 * s['ring_high_water_max']:.0f}%, {s['write_mb_s']} MB/s, CPU/camera "
          f"{s['cpu_per_camera_percent']}% (recorder {s['cpu_per_camera_percent_recorder']}%), "
          f"load {s['load_average_after'][0]}", flush=True)


def parse_args(argv: list[str] | None) -> argparse.Namespace:
    """The command line (``--quick`` shortens every step)."""
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--duration", type=float, default=60.0, help="seconds per zero-drop step")
    p.add_argument("--raw-seconds", type=float, default=20.0, help="seconds of each raw "
                   "baseline (one before every recording)")
    p.add_argument("--saturate-seconds", type=float, default=20.0,
                   help="seconds of the saturated recording")
    p.add_argument("--quick", action="store_true", help="10 s steps and baseline, 6 s "
                   "saturation")
    p.add_argument("--cameras", type=int, default=14)
    p.add_argument("--size", type=int, default=1024, help="image width = height, pixels")
    p.add_argument("--rates", type=str, default=None, help="comma-separated zero-drop step "
                   "rates, Hz (default: 5 Hz steps from 70%% of the saturated rate)")
    p.add_argument("--max-steps", type=int, default=12, help="most zero-drop steps")
    p.add_argument("--compress", default="none", choices=["none", "zstd"])
    p.add_argument("--ring-seconds", type=float, default=RecordConfig.ring_seconds,
                   help="RAM ring per camera, seconds (the recorder's default)")
    p.add_argument("--chunk-mib", type=int, default=128, help="chunk size, MiB (recorder and "
                   "baseline)")
    p.add_argument("--batch", type=int, default=16, help="records per writev in the baseline "
                   "(the recorder's writers batch up to 16)")
    p.add_argument("--keep-chunks", action="store_true", help="keep closed chunks (needs "
                   "about 1 GB of disk per second of recording at 70 Hz)")
    p.add_argument("--dir", type=Path, default=None, help="scratch folder (default: a temp "
                   "folder; put it on the disk you record to)")
    p.add_argument("--out", type=Path, default=RESULTS)
    a = p.parse_args(argv)
    if a.quick:
        a.duration, a.raw_seconds, a.saturate_seconds = 10.0, 10.0, 6.0
    return a


def baseline(scratch: Path, a: argparse.Namespace, raws: list[dict]) -> float:
    """One raw baseline before a recording, appended to ``raws``; its MB/s."""
    raw = raw_baseline(scratch / "raw", a.cameras, a.size * a.size, a.raw_seconds,
                       batch=a.batch, chunk_bytes=a.chunk_mib << 20, fsync_interval_s=1.0,
                       keep_chunks=a.keep_chunks)
    raws.append(raw)
    print(f"  raw baseline: {raw['mb_s']} MB/s ({a.cameras} writer + sync threads, "
          f"load {raw['load_average_after'][0]})", flush=True)
    return raw["mb_s"]


def set_ratio(step: dict, raw_mb_s: float) -> None:
    """The step's write rate against the raw baseline run just before it."""
    step["raw_mb_s_before"] = raw_mb_s
    step["write_ratio_to_raw_before"] = round(step["write_mb_s"] / raw_mb_s, 3)


def measure(a: argparse.Namespace) -> tuple[list[dict], dict, list[dict]]:
    """The raw baselines, the saturated recording and the zero-drop steps (each after its own
    baseline, up the rates until one drops), in a scratch folder removed after."""
    frame_bytes = a.size * a.size
    scratch = Path(tempfile.mkdtemp(prefix="bench_record_", dir=a.dir))
    raws: list[dict] = []
    try:
        raw0 = baseline(scratch, a, raws)
        raw_rate = raw0 * 1e6 / (a.cameras * (frame_bytes + FRAME_HEADER_SIZE))
        sat = record_step(scratch, min(round(OFFERED_LOAD * raw_rate, 1), MAX_RATE_HZ),
                          a.saturate_seconds, a)
        set_ratio(sat, raw0)
        print_step("saturated", sat)
        sat_rate = sat["write_mb_s"] * 1e6 / (a.cameras * (frame_bytes + FRAME_HEADER_SIZE))
        if a.rates:
            rates = [float(r) for r in a.rates.split(",")]
        else:
            first = max(STEP_HZ, math.floor(0.7 * sat_rate / STEP_HZ) * STEP_HZ)
            rates = [first + k * STEP_HZ for k in range(a.max_steps)]
        steps = []
        for rate in rates:
            raw_now = baseline(scratch, a, raws)
            step = record_step(scratch, rate, a.duration, a)
            set_ratio(step, raw_now)
            steps.append(step)
            print_step("step", step)
            if not step["zero_drops"]:
                break
    finally:
        shutil.rmtree(scratch, ignore_errors=True)
    return raws, sat, steps


def summarise(a: argparse.Namespace, raws: list[dict], sat: dict, steps: list[dict],
              load_start: list[float]) -> dict:
    """The JSON result: the machine, the baselines, the saturated recording, the fastest
    zero-drop step and every step."""
    raw_best = max(r["mb_s"] for r in raws)
    good = [s for s in steps if s["zero_drops"]]
    best = good[-1] if good else None
    result = {
        "benchmark": "record", "cameras": a.cameras, "image_size": [a.size, a.size],
        "pixel_format": "Mono8", "compress": a.compress, "duration_s_per_step": a.duration,
        "machine": {"cpus": os.cpu_count(), "platform": platform.platform(),
                    "load_average_at_start": load_start, "load_average_at_end": load_average(),
                    "shared": "other work ran on the same cores and disk; see each step's "
                              "load averages and the spread of the raw baselines"},
        "raw_baselines_mb_s": [r["mb_s"] for r in raws],
        "raw_parallel_write_mb_s": best["raw_mb_s_before"] if best else raw_best,
        "raw_parallel_write_mb_s_best": raw_best,
        "raw_baseline": raws[0],
        "saturated": sat,
        "recorder_max_write_mb_s": sat["write_mb_s"],
        "recorder_max_write_ratio_to_raw": sat["write_ratio_to_raw_before"],
        "max_zero_drop_rate_hz": best["rate_hz"] if best else None,
        "write_mb_s_at_max_rate": best["write_mb_s"] if best else None,
        "write_ratio_to_raw": best["write_ratio_to_raw_before"] if best else None,
        "write_ratio_to_best_raw": round(best["write_mb_s"] / raw_best, 3) if best else None,
        "cpu_per_camera_percent_at_max_rate": best["cpu_per_camera_percent"] if best else None,
        "cpu_per_camera_percent_recorder_at_max_rate": (
            best["cpu_per_camera_percent_recorder"] if best else None),
        "cpu_per_camera_percent_simulator_at_max_rate": (
            best["cpu_per_camera_percent_simulator"] if best else None),
        "cpu_seconds_per_camera_at_max_rate": best["cpu_seconds_per_camera"] if best else None,
        "steps": steps,
    }
    result["summary"] = {
        "record: max zero-drop rate Hz (14 cams)": result["max_zero_drop_rate_hz"],
        "record: write MB/s at that rate": result["write_mb_s_at_max_rate"],
        "record: ratio to raw parallel write": result["write_ratio_to_raw"],
    }
    return result


def print_table(result: dict) -> None:
    """The headline figures, one a line."""
    print(f"\n{'metric':<46} value")
    for k in ("raw_baselines_mb_s", "raw_parallel_write_mb_s", "recorder_max_write_mb_s",
              "recorder_max_write_ratio_to_raw", "max_zero_drop_rate_hz",
              "write_mb_s_at_max_rate", "write_ratio_to_raw", "write_ratio_to_best_raw",
              "cpu_per_camera_percent_at_max_rate",
              "cpu_per_camera_percent_recorder_at_max_rate",
              "cpu_per_camera_percent_simulator_at_max_rate"):
        print(f"{k:<46} {result[k]}")
    machine = result["machine"]
    print(f"load average start {machine['load_average_at_start']}, end "
          f"{machine['load_average_at_end']}")


def main(argv: list[str] | None = None) -> dict:
    a = parse_args(argv)
    load_start = load_average()
    raws, sat, steps = measure(a)
    result = summarise(a, raws, sat, steps, load_start)
    a.out.parent.mkdir(parents=True, exist_ok=True)
    a.out.write_text(json.dumps(result, indent=2))
    print_table(result)
    print(f"wrote {a.out}")
    return result


def bench(out_dir: Path | str, quick: bool = False) -> dict:
    """``make bench``'s entry (bench/run_all.py): writes OUT_DIR/record.json."""
    return main(["--out", str(Path(out_dir) / "record.json"), *(["--quick"] if quick else [])])


if __name__ == "__main__":
    main()
