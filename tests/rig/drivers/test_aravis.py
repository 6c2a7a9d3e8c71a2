"""AravisCamera through the real Aravis library, without hardware.

Two fakes that ship with Aravis stand in for cameras:

* the in-process ``Fake`` interface (device ``Fake_1``): formats, settings, frame ids, errors;
* ``arv-fake-gv-camera-0.8``, which speaks real GVCP/GVSP over UDP. Fourteen of them run on
  127.0.0.1-14 inside a private network namespace (``unshare -n``). The test starts a child
  Python under ``unshare -n``; the child brings up ``lo``, spawns the fakes (``-r N`` drops N per
  mille of packets), drives them through :class:`AravisCamera` and prints the per-frame records
  as JSON; the test asserts on them.

Ground truth: the fakes number frames with their GVSP block id (one per frame sent) and paint
pixel (x, y) of frame ``id`` with ``(x + y + id) % 255`` (Mono8, default exposure and gain), so
an image tells which frame it is. Software-trigger timing on the fakes skews by up to 100 ms:
trigger tests check logic only.
"""

from __future__ import annotations

import collections
import functools
import json
import math
import os
import shutil
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from rig.drivers.base import (
    CameraDriver,
    CameraSettings,
    DeviceDisconnected,
    DeviceError,
    DeviceNotFound,
    FrameIdUnwrapper,
    FrameStatus,
)
from rig.errors import ConfigError

REPO = Path(__file__).resolve().parents[3]
FAKE_GV = "arv-fake-gv-camera-0.8"
FAKE_FIRST_ID = 65401
"""The fake cameras' first frame id: their 16-bit ids wrap to 1 after 135 frames."""
REGION = (0, 0, 96, 64)
"""(x, y, width, height): small frames keep 14 cameras cheap on 2 cores; not square, so a
swapped (width, height) shows."""
SIGMA_BOUND = 4.5
"""Binomial counts must lie within this many standard deviations (+1 for discreteness) of
their expectation: a false failure about once in 150,000 runs per check."""


def _aravis_missing() -> str | None:
    try:
        import gi
        gi.require_version("Aravis", "0.8")
        from gi.repository import Aravis  # noqa: F401
    except (ImportError, ValueError) as err:
        return (f"Aravis/PyGObject not installed ({err}): STUDIO_ARAVIS=1 bash "
                "scripts/install_system_deps.sh; pip install 'PyGObject<3.51'")
    return None


_MISSING = _aravis_missing()
needs_aravis = pytest.mark.skipif(_MISSING is not None, reason=_MISSING or "")


def fake_pattern(frame_id: int, size: tuple[int, int]) -> np.ndarray:
    """(H, W) uint8: the image Aravis's fake cameras send as frame ``frame_id`` (Mono8)."""
    w, h = size
    y, x = np.mgrid[0:h, 0:w]
    return ((x + y + frame_id) % 255).astype(np.uint8)


def fake_camera(**options):
    from rig.drivers.aravis import AravisCamera

    opts = {"interfaces": ("Fake",), "region": REGION, "n_buffers": 8} | options
    return AravisCamera("cam00", "Fake_1", **opts)


# ----------------------------------------------------------------- without the library


def test_module_imports_without_pygobject():
    code = ("import sys; sys.modules['gi'] = None\n"
            "import rig.drivers.aravis, rig.drivers.v4l2, rig.drivers.depthai_driver\n"
            "assert 'gi.repository' not in sys.modules and 'linuxpy' not in sys.modules\n"
            "from rig.drivers.aravis import AravisCamera\n"
            "cam = AravisCamera('cam00', 'GV01')\n"
            "try:\n    cam.open()\nexcept Exception as err:\n"
            "    print(type(err).__name__, err)\n")
    out = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True, text=True,
                         timeout=60, check=True).stdout
    assert out.startswith("DeviceError cam00: Aravis is not installed")
    assert "STUDIO_ARAVIS=1" in out and "PyGObject<3.51" in out


def test_unknown_option_is_a_config_error():
    from rig.drivers.aravis import AravisCamera

    with pytest.raises(ConfigError, match="n_bufers"):
        AravisCamera("cam00", "GV01", n_bufers=4)
    with pytest.raises(ConfigError, match="n_buffers must be >= 2"):
        AravisCamera("cam00", "GV01", n_buffers=1)


# -------------------------------------------------------------- in-process Fake interface


@needs_aravis
def test_fake_free_run_ids_wrap_and_match_images():
    cam = fake_camera()
    assert isinstance(cam, CameraDriver)
    with cam:
        assert cam.image_size == (96, 64) and cam.pixel_format == "Mono8"
        assert (cam.frame_id_bits, cam.frame_id_skips_zero) == (16, True)
        cam.configure(CameraSettings(trigger_source="free-run", frame_rate_hz=400.0))
        cam.start()
        frames = [cam.read(2.0) for _ in range(150)]
        cam.stop()
        stats = cam.stats()
    assert all(f is not None for f in frames)
    ids = [f.device_frame_id for f in frames]
    assert ids[0] == FAKE_FIRST_ID and 65535 in ids and 1 in ids and 0 not in ids
    unwrapped = FrameIdUnwrapper(16, True).unwrap(ids)
    np.testing.assert_array_equal(np.diff(unwrapped), 1)  # no gap across the wrap
    for f in frames:  # each image is the frame its id names
        assert f.image.shape == (64, 96) and f.image.dtype == np.uint8
        np.testing.assert_array_equal(f.image, fake_pattern(f.device_frame_id, (96, 64)))
        assert f.status is FrameStatus.OK and f.extra["frames_skipped"] == 0
    ts = np.array([f.device_timestamp_ns for f in frames])
    assert np.all(np.diff(ts) > 0)
    host = np.array([f.host_monotonic_ns for f in frames])
    assert np.all(np.diff(host) >= 0)
    assert stats["frames_delivered"] == 150 and stats["frames_skipped"] == 0
    assert stats["n_completed_buffers"] >= 150 and stats["n_failures"] == 0


@needs_aravis
def test_fake_settings_reach_the_device():
    with fake_camera() as cam:
        dev = cam.aravis_camera
        cam.configure(CameraSettings(exposure_us=20000.0, gain_db=2.0, trigger_source="line",
                                     trigger_line="Line0"))
        assert dev.get_exposure_time() == 20000.0 and dev.get_gain() == 2.0
        assert cam.settings.exposure_us == 20000.0 and cam.settings.gain_db == 2.0
        assert [dev.get_string(f) for f in ("TriggerSelector", "TriggerMode", "TriggerSource",
                                            "TriggerActivation")] == [
            "FrameStart", "On", "Line0", "RisingEdge"]
        cam.configure(CameraSettings(trigger_source="software"))
        assert (dev.get_string("TriggerMode"), dev.get_string("TriggerSource")) == (
            "On", "Software")
        cam.configure(CameraSettings(trigger_source="free-run", frame_rate_hz=40.0))
        assert dev.get_string("TriggerMode") == "Off"
        assert cam.settings.frame_rate_hz == pytest.approx(40.0, rel=1e-3)
        # out-of-range values are refused with the device's range, not silently clamped
        with pytest.raises(ConfigError, match=r"exposure_us 1e\+09 is outside"):
            cam.configure(CameraSettings(exposure_us=1e9))
        with pytest.raises(ConfigError, match="Line7"):
            cam.configure(CameraSettings(trigger_source="line", trigger_line="Line7"))
        with pytest.raises(ConfigError, match="BayerRG16.*offers"):
            cam.configure(CameraSettings(pixel_format="BayerRG16"))


@needs_aravis
@pytest.mark.parametrize("fmt, dtype, shape", [
    ("Mono16", np.uint16, (64, 96)), ("BayerRG8", np.uint8, (64, 96)),
    ("RGB8", np.uint8, (64, 96, 3))])
def test_fake_pixel_formats(fmt, dtype, shape):
    with fake_camera() as cam:
        cam.configure(CameraSettings(pixel_format=fmt, trigger_source="free-run",
                                     frame_rate_hz=200.0))
        assert cam.pixel_format == fmt
        cam.start()
        frame = cam.read(2.0)
        cam.stop()
    assert frame.image.dtype == dtype and frame.image.shape == shape
    if fmt == "Mono16":  # the fake puts the Mono8 ramp in the high byte
        np.testing.assert_array_equal(frame.image >> 8,
                                      fake_pattern(frame.device_frame_id, (96, 64)))


@needs_aravis
def test_fake_errors_name_the_fix():
    from rig.drivers.aravis import AravisCamera

    with pytest.raises(DeviceNotFound, match=r"'GV99'.*devices seen: Fake_1"):
        AravisCamera("cam05", "GV99", interfaces=("Fake",)).open()
    cam = fake_camera()
    with pytest.raises(DeviceError, match="call open"):
        cam.read(0.1)
    with cam:
        with pytest.raises(DeviceError, match="before start"):
            cam.read(0.1)
        cam.configure(CameraSettings(trigger_source="free-run", frame_rate_hz=100.0))
        cam.start()
        with pytest.raises(DeviceError, match="trigger_source='software'"):
            cam.trigger_software()
        with pytest.raises(DeviceError, match="stop"):
            cam.configure(CameraSettings(exposure_us=1000.0))
    assert not cam.is_connected


@needs_aravis
def test_fake_restart_resets_the_gap_bookkeeping():
    with fake_camera() as cam:
        cam.configure(CameraSettings(trigger_source="free-run", frame_rate_hz=200.0))
        cam.start()
        first = cam.read(2.0)
        cam.stop()
        time.sleep(0.05)
        cam.start()  # the fake keeps counting while stopped: no gap across a restart
        again = cam.read(2.0)
        cam.stop()
        assert again.extra["frames_skipped"] == 0 and cam.stats()["frames_skipped"] == 0
        assert again.device_frame_id != first.device_frame_id


# ------------------------------------------------------ GigE fakes in a network namespace


@functools.cache
def _netns_prefix() -> list[str] | None:
    for prefix in (["unshare", "-n"], ["unshare", "-rn"]):
        try:
            ok = subprocess.run([*prefix, "true"], capture_output=True, timeout=10).returncode
        except (OSError, subprocess.TimeoutExpired):
            continue
        if ok == 0:
            return prefix
    return None


@functools.cache
def _netns_skip_reason() -> str | None:
    if _MISSING:
        return _MISSING
    for tool in (FAKE_GV, "ip", "unshare"):
        if shutil.which(tool) is None:
            return f"{tool} not found (apt: aravis-tools iproute2 util-linux)"
    if _netns_prefix() is None:
        return "cannot create a network namespace here (unshare -n and unshare -rn failed)"
    return None


def run_in_netns(spec: dict, timeout_s: float = 120.0) -> dict:
    """Run ``_netns_main`` in a child under ``unshare -n`` with ``spec``; its JSON result."""
    reason = _netns_skip_reason()
    if reason:
        pytest.skip(reason)
    cmd = [*(_netns_prefix() or []), sys.executable, "-c",
           "from tests.rig.drivers.test_aravis import _netns_main; _netns_main()"]
    env = dict(os.environ, PYTHONPATH=str(REPO))
    proc = subprocess.run(cmd, input=json.dumps(spec), capture_output=True, text=True,
                          timeout=timeout_s, cwd=REPO, env=env)
    if proc.returncode != 0:
        pytest.fail(f"namespace child failed ({proc.returncode}):\n{proc.stderr[-4000:]}")
    return json.loads(proc.stdout.strip().splitlines()[-1])


def _netns_main() -> None:
    """Child side: bring up lo, start the fakes, run the scenario, print JSON, stop the fakes."""
    spec = json.loads(sys.stdin.read())
    cams = spec["cameras"]
    subprocess.run(["ip", "link", "set", "lo", "up"], check=True)
    for c in cams:
        if c["address"] != "127.0.0.1":
            subprocess.run(["ip", "addr", "add", f"{c['address']}/8", "dev", "lo"], check=True)
    procs = {c["serial"]: subprocess.Popen(
        [FAKE_GV, "-i", c["address"], "-s", c["serial"], "-r", str(c.get("loss_per_mille", 0))],
        stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL) for c in cams}
    try:
        from rig.drivers.aravis import list_devices

        deadline = time.monotonic() + 15.0
        while True:  # wait until every fake answers discovery
            seen = {d["serial"] for d in list_devices(max_age_s=0.0)}
            if seen >= set(procs) or time.monotonic() > deadline:
                break
            time.sleep(0.2)
        missing = sorted(set(procs) - seen)
        if missing:
            raise RuntimeError(f"fake cameras not discovered: {missing}")
        result = SCENARIOS[spec["scenario"]](spec, procs)
    finally:
        for p in procs.values():
            p.kill()
            p.wait()
    print(json.dumps(result))


def _open_all(cams: list[dict]):
    from rig.drivers.aravis import AravisCamera

    out = []
    for c in cams:
        cam = AravisCamera(c["name"], c["device"], region=REGION, n_buffers=c.get("n_buffers", 16),
                           packet_resend=False, socket_buffer_bytes=1 << 20)
        cam.open()
        out.append(cam)
    return out


GVSP_OVERHEAD_BYTES = 36
"""IP (20) + UDP (8) + GVSP (8) header bytes in every GVSP data packet (standard ids)."""


def _packets_per_frame(cam) -> int:
    """GVSP packets per frame of ``cam``'s stream: leader, data packets, trailer."""
    dev = cam.aravis_camera
    data = dev.gv_get_packet_size() - GVSP_OVERHEAD_BYTES
    return -(-dev.get_payload() // data) + 2


def _record(frame, size: tuple[int, int]) -> list:
    pattern_ok = (-1 if frame.status is not FrameStatus.OK else
                  int(np.array_equal(frame.image, fake_pattern(frame.device_frame_id, size))))
    return [frame.device_frame_id, frame.device_timestamp_ns, frame.host_monotonic_ns,
            frame.status.value, frame.extra["frames_skipped"],
            frame.extra.get("frames_unidentified", 0), pattern_ok]


def _scenario_free_run(spec: dict, procs: dict) -> dict:
    """Every camera free-runs; each is read by its own thread (as the recorder does). A
    camera with ``read_delay_s`` reads slowly (stream under-runs); one with
    ``kill_after_frames`` loses its fake process (SIGKILL) once it has delivered that many
    frames (start-up of 14 streams on 2 loaded cores takes a varying time) and must report
    DeviceDisconnected."""
    cams = spec["cameras"]
    t_open = time.monotonic()
    drivers = _open_all(cams)
    results: dict[str, dict] = {}
    t_start = time.monotonic()
    streamed = threading.Event()  # the camera to be killed has delivered its frames
    killed_at: list[float] = []

    def reader(cam, c):
        res = results[c["name"]] = {"frames": [], "disconnect_s": None, "error": None}
        try:
            cam.start()  # read right away, or the first frames overflow the buffer pool
            res["packets_per_frame"] = _packets_per_frame(cam)
            end = t_start + spec["max_duration_s"]
            ids = FrameIdUnwrapper(16, True)
            span = 0
            while time.monotonic() < end and (span < spec["min_frames_sent"]
                                              or c.get("kill_after_frames") is not None):
                try:
                    frame = cam.read(0.5)
                except DeviceDisconnected:
                    res["disconnect_s"] = time.monotonic() - killed_at[0]
                    res["connected_after"] = cam.is_connected
                    break
                if frame is not None:
                    res["frames"].append(_record(frame, cam.image_size))
                    if len(res["frames"]) >= c.get("kill_after_frames", float("inf")):
                        streamed.set()
                    span = ids.update(frame.device_frame_id).frame_id - res["frames"][0][0] + 1
                    time.sleep(c.get("read_delay_s", 0.0))
            res["stats_before_stop"] = cam.stats()
            if res["disconnect_s"] is None:
                cam.stop()
                while (frame := cam.read(0.3)) is not None:  # drain what is on the host
                    res["frames"].append(_record(frame, cam.image_size))
            res["stats"] = cam.stats()
            res["frame_rate_hz"] = cam.settings.frame_rate_hz
        except Exception as err:  # reported to the parent test, which fails on it
            res["error"] = f"{type(err).__name__}: {err}"
        finally:
            cam.close()

    for cam in drivers:
        cam.configure(CameraSettings(trigger_source="free-run",
                                     frame_rate_hz=spec["frame_rate_hz"]))
    t_start = time.monotonic()
    threads = [threading.Thread(target=reader, args=(cam, c)) for cam, c in zip(drivers, cams)]
    for t in threads:
        t.start()
    for c in cams:
        if c.get("kill_after_frames") is not None:
            streamed.wait(spec["max_duration_s"])
            killed_at.append(time.monotonic())
            procs[c["serial"]].kill()
    for t in threads:
        t.join()
    return {"cameras": results, "wall_s": time.monotonic() - t_start,
            "open_s": t_start - t_open, "udp_receive_buffer_drops": _udp_rcvbuf_errors()}


def _udp_rcvbuf_errors() -> int:
    """UDP datagrams the kernel dropped for a full socket receive buffer, in this (fresh)
    network namespace: the host-side losses a starved stream thread causes."""
    rows = [line.split() for line in Path("/proc/net/snmp").read_text().splitlines()
            if line.startswith("Udp:")]
    return int(dict(zip(rows[0][1:], rows[1][1:], strict=True))["RcvbufErrors"])


def _scenario_software_trigger(spec: dict, procs: dict) -> dict:
    """Software triggers give one frame each and nothing in between; the line trigger waits."""
    (cam,) = _open_all(spec["cameras"])
    out: dict = {"triggered": [], "between": [], "line": None}
    with cam:
        cam.configure(CameraSettings(trigger_source="software"))
        cam.start()
        out["before_trigger"] = cam.read(0.3) is not None
        for _ in range(spec["n_triggers"]):
            cam.trigger_software()
            frame = cam.read(1.0)  # the fake answers at its next frame slot (< 100 ms)
            out["triggered"].append(None if frame is None else _record(frame, cam.image_size))
            out["between"].append(cam.read(0.15) is not None)
        cam.stop()
        cam.configure(CameraSettings(trigger_source="line", trigger_line="Line0"))
        cam.start()
        out["line"] = cam.read(0.5) is not None  # no pulses on Line0: no frames
        try:
            cam.trigger_software()
            out["software_in_line_mode"] = "accepted"
        except DeviceError as err:
            out["software_in_line_mode"] = str(err)
        cam.stop()
    return out


SCENARIOS = {"free_run": _scenario_free_run, "software_trigger": _scenario_software_trigger}

#: The 14-camera studio run: (loss per mille, role). Roles: lossless, lossy, slow reader
#: (2 buffers, 40 ms per frame at 50 fps: the stream under-runs), killed after 10 frames.
STUDIO = ([(0, "lossless")] * 9 + [(10, "lossy"), (50, "lossy"), (200, "lossy")]
          + [(0, "slow"), (0, "killed")])
FRAME_RATE_HZ = 50.0
MIN_FRAMES_SENT = 150
"""Each stream runs until the fake has sent this many frames: ids wrap after 135."""


def _studio_spec() -> dict:
    cams = []
    for i, (loss, role) in enumerate(STUDIO, start=1):
        serial, address = f"GV{i:02d}", f"127.0.0.{i}"
        device = [serial, f"Aravis-Fake-{serial}", address][i % 3]  # every way to name one
        c = {"name": f"cam{i - 1:02d}", "serial": serial, "address": address, "device": device,
             "loss_per_mille": loss, "role": role}
        if role == "slow":
            c |= {"n_buffers": 2, "read_delay_s": 0.04}
        if role == "killed":
            c |= {"kill_after_frames": 10}
        cams.append(c)
    return {"scenario": "free_run", "cameras": cams, "frame_rate_hz": FRAME_RATE_HZ,
            "min_frames_sent": MIN_FRAMES_SENT, "max_duration_s": 15.0}


@pytest.fixture(scope="module")
def studio_run():
    """One run of 14 GigE fakes (about 10 s); several tests assert on its records."""
    spec = _studio_spec()
    return _attach_specs(run_in_netns(spec), spec)


def _attach_specs(out: dict, spec: dict) -> dict:
    for c in spec["cameras"]:
        res = out["cameras"][c["name"]]
        assert res["error"] is None, (c["name"], res["error"])
        res["spec"] = c
    return out


def _accounting(res: dict) -> dict:
    """Per camera: frames sent (the fake's block-id span from the first to the last frame the
    host identified), delivered, skipped, unidentified, OK and damaged."""
    frames = res["frames"]
    ids = [f[0] for f in frames]
    unwrapped = FrameIdUnwrapper(16, True).unwrap(ids)
    sent = int(unwrapped[-1] - unwrapped[0] + 1)
    status = collections.Counter(f[3] for f in frames)
    return {"sent": sent, "delivered": len(frames), "skipped": sum(f[4] for f in frames[1:]),
            "unidentified": sum(f[5] for f in frames[1:]), "ok": status["ok"],
            "damaged": len(frames) - status["ok"], "unwrapped": unwrapped,
            "wrapped": bool(np.any(np.diff(np.array(ids)) < 0))}


def _within_binomial(count: int, n: int, p: float) -> bool:
    sd = math.sqrt(n * p * (1 - p))
    return abs(count - n * p) <= SIGMA_BOUND * sd + 1


def _cams(run: dict, role: str) -> list[dict]:
    return [r for r in run["cameras"].values() if r["spec"]["role"] == role]


@pytest.mark.skipif(_netns_skip_reason() is not None, reason=_netns_skip_reason() or "")
def test_studio_lossless_cameras_deliver_every_frame(studio_run):
    kernel_drops = studio_run["udp_receive_buffer_drops"]
    for res in _cams(studio_run, "lossless"):
        acc, stats, name = _accounting(res), res["stats"], res["spec"]["name"]
        # 150 frames from id 65401: the 16-bit ids wrap (65535 -> 1) in every stream
        assert acc["wrapped"] and 0 not in acc["unwrapped"], name
        assert acc["delivered"] + acc["skipped"] == acc["sent"], (name, acc)
        # every frame arrives whole, unless the kernel dropped datagrams of a starved stream
        # thread (counted for the namespace; 0 in a normal run)
        assert acc["skipped"] + acc["damaged"] <= kernel_drops, (name, acc, kernel_drops)
        assert all(f[6] == 1 for f in res["frames"] if f[3] == "ok"), f"{name}: an image is " \
                                                                      "not its frame id"
        assert stats["n_completed_buffers"] == acc["ok"], name
        assert acc["sent"] >= MIN_FRAMES_SENT and res["frame_rate_hz"] == pytest.approx(
            FRAME_RATE_HZ, rel=1e-3)
        # device timestamps step by the frame period; the fake never runs faster than the set
        # rate but falls behind it on a loaded machine (2 shared cores): one-sided bound
        period_ns = np.median(np.diff([f[1] for f in res["frames"]]))
        assert 0.95e9 / FRAME_RATE_HZ < period_ns < 4e9 / FRAME_RATE_HZ, (name, period_ns)


@pytest.mark.skipif(_netns_skip_reason() is not None, reason=_netns_skip_reason() or "")
def test_studio_packet_loss_gap_accounting(studio_run):
    lossless = _cams(studio_run, "lossless")[0]
    # packets per frame: leader + data packets + trailer, from the stream geometry. Every packet
    # a lossless stream received went into a completed buffer, into a frame cut short (a failure)
    # or was ignored (frames after the reader stopped find no buffer: underruns)
    n_pk, st = lossless["packets_per_frame"], lossless["stats"]
    used = st["n_received_packets"] - st["n_ignored_packets"]
    assert n_pk >= 3, n_pk
    assert n_pk * st["n_completed_buffers"] <= used <= n_pk * (
        st["n_completed_buffers"] + st["n_failures"]), (n_pk, st)
    for res in _cams(studio_run, "lossy"):
        acc, stats = _accounting(res), res["stats"]
        p = res["spec"]["loss_per_mille"] / 1000.0
        name = f"{res['spec']['name']} (-r {res['spec']['loss_per_mille']})"
        # exact: every frame the fake sent was delivered or shows as a frame-id gap
        assert acc["delivered"] + acc["skipped"] == acc["sent"], (name, acc)
        assert stats["frames_skipped"] == acc["skipped"]
        # a frame whose leader packet is lost has no id: counted, not delivered. Every other
        # frame that never arrived needs a datagram the kernel dropped (all n packets lost to
        # -r: p**n, below 1e-4 per frame), and there are none in a normal run
        lost_whole = acc["skipped"] - acc["unidentified"]
        assert 0 <= lost_whole <= studio_run["udp_receive_buffer_drops"], (name, acc)
        # Aravis's own buffer counters agree with the driver's classification (the driver's
        # unidentified count also holds any before the first and after the last frame)
        assert stats["n_completed_buffers"] == acc["ok"], name
        assert stats["n_failures"] == acc["damaged"] + stats["frames_unidentified"], name
        # the fake drops each packet with probability p, independently
        assert _within_binomial(acc["unidentified"], acc["sent"], p), (name, acc)
        assert _within_binomial(acc["ok"], acc["delivered"], (1 - p) ** (n_pk - 1)), (name, acc)
        assert all(f[6] == 1 for f in res["frames"] if f[3] == "ok"), name
        # ids and timestamps of damaged frames come from their own leader: a stale pair
        # (a buffer's previous frame, 16 frames back) would step the timestamps backwards
        ts = np.array([f[1] for f in res["frames"]], dtype=np.int64)
        assert np.all(np.diff(ts) > 0) and np.all(np.diff(acc["unwrapped"]) > 0), name


@pytest.mark.skipif(_netns_skip_reason() is not None, reason=_netns_skip_reason() or "")
def test_studio_slow_reader_gaps_are_lost_frames(studio_run):
    (res,) = _cams(studio_run, "slow")
    acc, stats = _accounting(res), res["stats"]
    # 2 buffers, 40 ms per frame at 50 fps: about half the frames find no buffer
    assert stats["n_underruns"] > 0 and acc["skipped"] > 0.25 * acc["sent"], acc
    assert acc["delivered"] + acc["skipped"] == acc["sent"]
    # a buffer freed in the middle of a frame gets that frame without its leader: unidentified
    assert acc["unidentified"] <= acc["skipped"] and stats["n_failures"] == \
        stats["frames_unidentified"]
    # the frames that did arrive carry their own ids: every image matches its id
    assert all(f[3] == "ok" and f[6] == 1 for f in res["frames"])
    gaps = [f[4] for f in res["frames"][1:]]
    steps = np.diff(acc["unwrapped"])
    np.testing.assert_array_equal(steps - 1, gaps)


@pytest.mark.skipif(_netns_skip_reason() is not None, reason=_netns_skip_reason() or "")
def test_studio_disconnect_is_reported(studio_run):
    (res,) = _cams(studio_run, "killed")
    assert res["disconnect_s"] is not None, "DeviceDisconnected never came"
    # Aravis declares control lost after its GVCP heartbeat retries, about 6 s here
    assert res["disconnect_s"] < 11.0 and res["connected_after"] is False
    assert len(res["frames"]) >= 10  # it streamed before the kill
    assert all(f[6] == 1 for f in res["frames"])
    # the other cameras were not disturbed by the loss of one
    assert all(r["disconnect_s"] is None for r in studio_run["cameras"].values()
               if r is not res)


@pytest.mark.skipif(_netns_skip_reason() is not None, reason=_netns_skip_reason() or "")
def test_gige_software_and_line_trigger():
    spec = {"scenario": "software_trigger", "n_triggers": 5, "cameras": [
        {"name": "cam00", "serial": "GV01", "address": "127.0.0.1", "device": "GV01"}]}
    out = run_in_netns(spec)
    assert out["before_trigger"] is False
    frames = out["triggered"]
    assert all(f is not None for f in frames) and not any(out["between"])
    ids = [f[0] for f in frames]
    assert ids == list(range(FAKE_FIRST_ID, FAKE_FIRST_ID + 5))
    assert all(f[6] == 1 for f in frames)
    assert out["line"] is False
    assert "trigger_source='software'" in out["software_in_line_mode"]


def studio_figures(run: dict) -> list[str]:
    """One line per camera (used for the report: ``python -m tests.rig.drivers.test_aravis``)."""
    lines = []
    for res in run["cameras"].values():
        s = res["spec"]
        if not res["frames"]:
            continue
        a = _accounting(res)
        lines.append(f"{s['name']} {s['role']:8s} -r {s['loss_per_mille']:3d}: sent {a['sent']:4d}"
                     f" delivered {a['delivered']:4d} ok {a['ok']:4d} damaged {a['damaged']:4d} "
                     f"skipped {a['skipped']:3d} unidentified {a['unidentified']:3d} "
                     f"underruns {res['stats_before_stop'].get('n_underruns', 0)}/"
                     f"{res['stats'].get('n_underruns', 0)} "
                     f"disconnect after {res['disconnect_s']}")
    return lines


if __name__ == "__main__":
    spec = _studio_spec()
    run = _attach_specs(run_in_netns(spec), spec)
    print("\n".join(studio_figures(run)))
    print(f"UDP datagrams dropped by the kernel (full socket buffers): "
          f"{run['udp_receive_buffer_drops']}")
    print(f"open {run['open_s']:.1f} s, acquisition {run['wall_s']:.1f} s")
