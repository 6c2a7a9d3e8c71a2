"""Simulated cameras and studio hardware: one frame per pulse, planned faults, frame-id wraps.

Ground truth: the box's pulse list (``box_device.pulses``), the trigger index each test-pattern
image encodes, each camera's ``log`` and the fault plan's explicit indices. Timestamps are
deterministic (scheduled edge times), so they are compared exactly or to clock-rounding
tolerances; only arrival times depend on the machine, and those are checked one-sided.
"""

from __future__ import annotations

import threading
import time
from collections import Counter

import numpy as np
import pytest

from rig.drivers.base import (
    CameraDriver,
    CameraSettings,
    DeviceDisconnected,
    DeviceError,
    Frame,
    FrameIdUnwrapper,
    FrameStatus,
    wrap_frame_id,
)
from rig.drivers.simulated.faults import Fate, FaultPlan
from rig.drivers.simulated.hardware import (
    SimCameraConfig,
    SimulatedCamera,
    make_simulated_studio_hardware,
)
from rig.drivers.simulated.index_pattern import decode_test_pattern, render_test_pattern
from rig.drivers.simulated.studio_rig import StudioRigConfig, make_studio_rig
from rig.drivers.simulated.usb_triggerbox import SimTriggerBoxConfig, SimTriggerBoxDevice
from rig.errors import ConfigError, ShapeError

RATE_HZ = 200.0
IMAGE_SIZE = (64, 48)
#: Device-vs-box timestamp differences are exact up to 1 ns rounding in each clock.
CLOCK_ROUNDING_NS = 2
#: Fitted clock-rate ratios: rounding only, < 0.01 ppm over 0.5 s.
SLOPE_TOL = 0.01e-6


def small_rig(n: int):
    return make_studio_rig(StudioRigConfig(n_cameras=n), rng=np.random.default_rng(3))


def run_studio(hw, seconds: float, *, manual_reconnect: bool = False):
    """Start every camera, run the box for ``seconds``, read in one thread per camera
    (re-opening cameras without auto-reconnect after a disconnect if ``manual_reconnect``).

    Returns the box's ``pulse_timestamps()``, frames per camera, and per camera the number of
    DeviceDisconnected errors, failed re-opens and whether ``is_connected`` was false then.
    """
    frames = {c.name: [] for c in hw.cameras}
    events = {c.name: {"errors": 0, "failed_opens": 0, "connected_when_raised": []}
              for c in hw.cameras}
    done = threading.Event()

    def reader(cam):
        while True:
            try:
                frame = cam.read(0.02)
            except DeviceDisconnected:
                ev = events[cam.name]
                ev["errors"] += 1
                ev["connected_when_raised"].append(cam.is_connected)
                if done.is_set():
                    return
                if manual_reconnect and not cam.auto_reconnect:
                    try:
                        cam.open()
                        cam.start()
                    except DeviceDisconnected:
                        ev["failed_opens"] += 1
                time.sleep(0.005)
                continue
            if frame is not None:
                frames[cam.name].append(frame)
            elif done.is_set():
                return

    for cam in hw.cameras:
        cam.open()
        cam.start()
    threads = [threading.Thread(target=reader, args=(c,), daemon=True) for c in hw.cameras]
    for t in threads:
        t.start()
    box = hw.trigger_box
    box.open()
    box.set_rate(RATE_HZ)
    box.start()
    time.sleep(seconds)
    box.stop()
    for cam in hw.cameras:
        cam.stop()  # frames in flight still arrive
    done.set()
    for t in threads:
        t.join(timeout=5.0)
    return box.pulse_timestamps(), frames, events


def decoded(frames: list[Frame]) -> list[int]:
    return [decode_test_pattern(f.image) for f in frames]


# --------------------------------------------------------------------------------- frame ids


def gige_raw(counter: int) -> int:
    """Independent statement of GigE block ids: 1..65535, then 1 again."""
    return (counter - 1) % 65535 + 1


def test_unwrapper_at_the_gige_wrap():
    u = FrameIdUnwrapper(16, skips_zero=True)
    steps = [u.update(r) for r in (65533, 65534, 65535, 1, 2)]
    assert [s.frame_id for s in steps] == [65533, 65534, 65535, 65536, 65537]
    assert [s.wrapped for s in steps] == [False, False, False, True, False]
    assert all(s.skipped == 0 for s in steps)
    u.reset()
    u.update(65534)
    gap = u.update(2)  # 65535 and 1 lost: 0 is not a gap
    assert (gap.frame_id, gap.skipped, gap.wrapped) == (65537, 2, True)
    with pytest.raises(DeviceError, match="frame id 0 is outside"):
        u.update(0)


def test_unwrapper_at_the_32_bit_wrap():
    u = FrameIdUnwrapper(32, skips_zero=False)
    ids = u.unwrap([2**32 - 2, 2**32 - 1, 0, 1])
    np.testing.assert_array_equal(ids, 2**32 - 2 + np.arange(4))
    step = u.update(4)
    assert (step.skipped, u.total_skipped) == (2, 2)


def test_unwrapper_repeats_and_steps_back():
    u = FrameIdUnwrapper(16)
    u.update(10)
    u.update(11)
    assert u.update(11).repeated
    back = u.update(5)  # e.g. a restarted counter
    assert back.backwards and back.frame_id == 5
    assert u.update(12).frame_id == 12  # state was not advanced by the backward step


@pytest.mark.parametrize("bits, skips_zero", [(16, True), (32, False)])
def test_unwrapper_recovers_a_random_counter(bits, skips_zero):
    rng = np.random.default_rng(bits)
    steps = rng.integers(1, 6, 10_000)  # gaps of 0..4 frames
    start = 65000 if bits == 16 else 2**32 - 5000
    counter = start + np.concatenate([[0], np.cumsum(steps)])
    raw = [gige_raw(c) if skips_zero else c % 2**32 for c in counter]
    u = FrameIdUnwrapper(bits, skips_zero)
    out = [u.update(r) for r in raw]
    np.testing.assert_array_equal([o.frame_id for o in out], counter)
    np.testing.assert_array_equal([o.skipped for o in out[1:]], steps - 1)
    assert sum(o.wrapped for o in out) >= 1
    assert [wrap_frame_id(int(c), bits, skips_zero) for c in counter] == raw


# ------------------------------------------------------------------------------- test pattern


@pytest.mark.parametrize("fmt", ["Mono8", "Mono16", "RGB8", "BayerRG8"])
def test_test_pattern_round_trip(fmt):
    for index in (0, 1, 12345, 2**31 + 7, 2**32 - 1):
        img = render_test_pattern(index, (40, 30), fmt, camera_index=3)
        assert img.shape[:2] == (30, 40)
        assert decode_test_pattern(img) == index
    with pytest.raises(ConfigError):
        render_test_pattern(0, (16, 16))


# --------------------------------------------------------------------------- one per pulse


@pytest.mark.parametrize("bits", [16, 32])
def test_one_frame_per_pulse(bits):
    start = 65500 if bits == 16 else 2**32 - 20  # both wrap within the run
    rig = small_rig(3)
    hw = make_simulated_studio_hardware(rig, rng=np.random.default_rng(0), image_size=IMAGE_SIZE,
                                        frame_id_bits=bits, frame_id_start=start,
                                        buffer_frames=256)
    with hw:
        pulses, frames, events = run_studio(hw, 0.4)
    n = len(pulses)
    assert n >= 60
    box_ts = np.array([t for _, t in pulses], dtype=np.int64)
    edge_host = {p.index: p.host_monotonic_ns for p in hw.box_device.pulses}
    for cam in hw.cameras:
        got = frames[cam.name]
        assert isinstance(cam, CameraDriver)
        assert decoded(got) == list(range(n)), cam.name
        assert events[cam.name]["errors"] == 0
        assert got[0].device_frame_id == start
        u = FrameIdUnwrapper.for_camera(cam)
        steps = [u.update(f.device_frame_id) for f in got]
        np.testing.assert_array_equal([s.frame_id for s in steps], start + np.arange(n))
        assert sum(s.wrapped for s in steps) == 1 and u.total_skipped == 0
        ts = np.array([f.device_timestamp_ns for f in got], dtype=np.int64)
        assert np.abs((ts - ts[0]) - (box_ts - box_ts[0])).max() <= CLOCK_ROUNDING_NS
        assert ts[0] != box_ts[0]  # each device has its own clock
        min_latency_ns = (cam.settings.exposure_us * 1e3
                          + cam.config.transfer_latency_s * 1e9)
        latency = np.array([f.host_monotonic_ns - edge_host[i]
                            for f, i in zip(got, decoded(got), strict=True)])
        assert latency.min() >= min_latency_ns
        assert all(f.status is FrameStatus.OK and f.camera == cam.name
                   and f.image.shape == (48, 64) and f.trigger_index is None for f in got)


# -------------------------------------------------------------------------------- faults


def test_faults_show_up_exactly_as_planned():
    plans = {
        "cam00": FaultPlan(seed=11, drop_trigger_indices=(3, 17), drop_probability=0.05,
                           missed_trigger_indices=(25,), late_trigger_indices=(40,),
                           late_delay_s=0.08, incomplete_trigger_indices=(50,),
                           incomplete_probability=0.03),
        "cam02": FaultPlan(clock_drift_ppm=150.0),
        "cam03": FaultPlan(seed=5, drop_probability=0.2, incomplete_probability=0.1),
        "cam04": FaultPlan(seed=5, drop_probability=0.2, incomplete_probability=0.1),
    }
    box_drift_ppm = -20.0
    hw = make_simulated_studio_hardware(
        small_rig(5), plans, rng=np.random.default_rng(1), image_size=IMAGE_SIZE,
        box_config=SimTriggerBoxConfig(clock_drift_ppm=box_drift_ppm, jitter_ns=10_000.0),
        buffer_frames=256)
    with hw:
        pulses, frames, _ = run_studio(hw, 0.5)
    n = len(pulses)
    assert n >= 80
    edge_host = {p.index: p.host_monotonic_ns for p in hw.box_device.pulses}

    # cam00: which triggers arrive, and how the ids show the drops
    plan = plans["cam00"]
    got = frames["cam00"]
    idx = decoded(got)
    faults = [plan.decisions(i) for i in range(n)]
    assert idx == [i for i in range(n) if not (faults[i].dropped or faults[i].missed)]
    assert {3, 17, 25}.isdisjoint(idx) and {40, 50} <= set(idx)
    u = FrameIdUnwrapper.for_camera(hw.camera("cam00"))
    u.update(got[0].device_frame_id)
    for prev, cur, frame in zip(idx, idx[1:], got[1:], strict=False):
        step = u.update(frame.device_frame_id)
        dropped_between = sum(faults[i].dropped for i in range(prev + 1, cur))
        assert step.skipped == dropped_between, (prev, cur)  # missed triggers leave no id gap
    log = {r.trigger_index: r.fate for r in hw.camera("cam00").log}
    assert log[17] is Fate.DROPPED and log[25] is Fate.MISSED and log[40] is Fate.DELIVERED

    by_index = dict(zip(idx, got, strict=True))
    late_s = (by_index[40].host_monotonic_ns - edge_host[40]) / 1e9
    assert late_s >= plan.late_delay_s
    assert by_index[39].host_monotonic_ns < by_index[40].host_monotonic_ns
    assert by_index[41].host_monotonic_ns >= by_index[40].host_monotonic_ns  # in order

    incomplete = [i for i in idx if faults[i].incomplete]
    assert 50 in incomplete
    assert [i for i in idx if by_index[i].status is FrameStatus.INCOMPLETE] == incomplete
    for i in incomplete:
        rows_zero = np.flatnonzero((by_index[i].image == 0).all(axis=1))
        assert rows_zero.size >= 48 // 8 and rows_zero.min() >= 48 // 4

    # the control camera sees every pulse; the drifting one's clock runs fast
    assert decoded(frames["cam01"]) == list(range(n))
    box_ts = np.array([t for _, t in pulses], dtype=np.float64)
    cam_ts = np.array([f.device_timestamp_ns for f in frames["cam02"]], dtype=np.float64)
    slope = np.polyfit(box_ts - box_ts[0], cam_ts - cam_ts[0], 1)[0]
    assert abs(slope - (1 + 150e-6) / (1 + box_drift_ppm * 1e-6)) < SLOPE_TOL

    # same seed, same fault pattern, in two cameras fed by different threads
    assert decoded(frames["cam03"]) == decoded(frames["cam04"])
    assert [f.status for f in frames["cam03"]] == [f.status for f in frames["cam04"]]
    assert len(frames["cam03"]) < n


def test_same_seed_same_fault_pattern():
    kw = dict(drop_probability=0.2, late_probability=0.1, incomplete_probability=0.1)
    a, b, c = FaultPlan(seed=5, **kw), FaultPlan(seed=5, **kw), FaultPlan(seed=6, **kw)
    da = [a.decisions(i) for i in range(3000)]
    assert da == [b.decisions(i) for i in range(3000)]
    assert da != [c.decisions(i) for i in range(3000)]
    assert [a.decisions(i) for i in range(2999, -1, -1)] == da[::-1]  # order does not matter
    drops = sum(d.dropped for d in da)
    assert abs(drops - 600) < 4 * np.sqrt(3000 * 0.2 * 0.8)  # binomial, 4 sigma
    r1 = make_simulated_studio_hardware(small_rig(3), rng=np.random.default_rng(9))
    r2 = make_simulated_studio_hardware(small_rig(3), rng=np.random.default_rng(9))
    assert [c.config for c in r1.cameras] == [c.config for c in r2.cameras]


def test_disconnect_raises_and_recovers():
    at, down_s = 20, 0.15
    plan = FaultPlan(disconnect_at_trigger=at, disconnect_duration_s=down_s)
    hw = make_simulated_studio_hardware(small_rig(3), {"cam00": plan, "cam01": plan},
                                        rng=np.random.default_rng(2), image_size=IMAGE_SIZE,
                                        frame_id_start=100, buffer_frames=256)
    hw.camera("cam01").auto_reconnect = True
    with hw:
        pulses, frames, events = run_studio(hw, 0.5, manual_reconnect=True)
    n = len(pulses)
    host = [p.host_monotonic_ns for p in hw.box_device.pulses]
    back = next(i for i in range(n) if host[i] >= host[at] + down_s * 1e9)
    assert events["cam01"]["errors"] == 1  # auto: raised once, between the two streams
    assert events["cam00"]["errors"] >= 1 and events["cam00"]["connected_when_raised"][0] is False
    for name in ("cam00", "cam01"):
        cam, idx = hw.camera(name), decoded(frames[name])
        assert idx[:at] == list(range(at))
        resumed = idx[at:]
        assert resumed == list(range(resumed[0], n))
        gap = [r.trigger_index for r in cam.log if r.fate is Fate.DISCONNECTED]
        assert gap == list(range(at, resumed[0]))
        # ids restart after the reconnect: the recorder resets its unwrapper on the error
        assert frames[name][at].device_frame_id == 100
        assert frames[name][at - 1].device_frame_id == 100 + at - 1
    # auto: resumes at the first pulse after the link is back; manual: once open() works
    assert decoded(frames["cam01"])[at] == back
    assert decoded(frames["cam00"])[at] >= back
    assert decoded(frames["cam02"]) == list(range(n))


def test_disconnect_step_by_step():
    down_s = 0.2
    cam = SimulatedCamera(SimCameraConfig("camD", image_size=IMAGE_SIZE, frame_id_start=7,
                                          transfer_latency_s=0.0, exposure_us=1.0),
                          fault_plan=FaultPlan(disconnect_at_trigger=2,
                                               disconnect_duration_s=down_s))
    cam.open()
    cam.configure(CameraSettings(trigger_source="software"))
    cam.start()
    cam.trigger_software()
    cam.trigger_software()
    time.sleep(0.001)
    cam.trigger_software()  # trigger 2: the link drops; frames 0 and 1 are already on the host
    t_down = time.monotonic()
    assert [f.device_frame_id for f in (cam.read(0.1), cam.read(0.1))] == [7, 8]
    with pytest.raises(DeviceDisconnected, match=r"camD: link lost.*unreachable"):
        cam.read(0.1)
    assert not cam.is_connected
    with pytest.raises(DeviceDisconnected, match="camD: not reachable"):
        cam.open()
    with pytest.raises(DeviceDisconnected):
        cam.trigger_software()
    time.sleep(max(0.0, down_s - (time.monotonic() - t_down)) + 0.01)
    with pytest.raises(DeviceDisconnected, match="call open"):
        cam.read(0.01)  # the link is back, the connection is not
    cam.open()
    cam.configure(CameraSettings(trigger_source="software"))
    cam.start()
    assert cam.is_connected
    cam.trigger_software()
    frame = cam.read(0.5)
    assert decode_test_pattern(frame.image) == 3 and frame.device_frame_id == 7  # ids restart
    assert [r.fate for r in cam.log] == [Fate.DELIVERED, Fate.DELIVERED, Fate.DISCONNECTED,
                                         Fate.DELIVERED]
    cam.close()


def test_device_buffer_overflow_uses_up_ids():
    box = SimTriggerBoxDevice(rng=np.random.default_rng(0))
    cam = SimulatedCamera(SimCameraConfig("cam", image_size=IMAGE_SIZE, buffer_frames=4),
                          trigger_box=box)
    from rig.drivers.simulated.usb_triggerbox import SimUsbBackend
    from rig.drivers.triggerbox_usb import UsbTriggerBox
    with cam, UsbTriggerBox(backend=SimUsbBackend([box])) as tb:
        cam.start()
        tb.set_rate(RATE_HZ)
        tb.start()
        time.sleep(0.1)  # nobody reads
        tb.stop()
        got = []
        while (f := cam.read(0.05)) is not None:
            got.append(f)
    box.shutdown()
    assert decoded(got) == [0, 1, 2, 3] and [f.device_frame_id for f in got] == [1, 2, 3, 4]
    fates = Counter(r.fate for r in cam.log)
    assert fates[Fate.OVERFLOW] == len(cam.log) - 4 > 0
    assert [r.device_frame_id for r in cam.log] == list(range(1, len(cam.log) + 1))


# ---------------------------------------------------------------- other triggers and misuse


def test_free_run_and_software_trigger():
    drift = 100.0
    cam = SimulatedCamera(SimCameraConfig("fr", image_size=IMAGE_SIZE, frame_id_bits=32,
                                          frame_id_skips_zero=False, frame_id_start=0),
                          fault_plan=FaultPlan(clock_drift_ppm=drift))
    with cam:
        cam.configure(CameraSettings(trigger_source="free-run", frame_rate_hz=RATE_HZ))
        cam.start()
        got = []
        t_end = time.monotonic() + 0.1
        while time.monotonic() < t_end:
            if (f := cam.read(0.05)) is not None:
                got.append(f)
        cam.stop()
        while (f := cam.read(0.05)) is not None:  # captured before stop(), still in flight
            got.append(f)
        assert len(got) >= 10
        assert decoded(got) == list(range(len(got)))
        assert [f.device_frame_id for f in got] == list(range(len(got)))
        # the camera's own oscillator sets the period in its own clock
        dts = np.diff([f.device_timestamp_ns for f in got])
        assert np.abs(dts - 1e9 / RATE_HZ).max() <= CLOCK_ROUNDING_NS

        cam.configure(CameraSettings(trigger_source="software"))
        cam.start()
        for _ in range(3):
            cam.trigger_software()
        soft = [cam.read(0.5) for _ in range(3)]
        assert decoded(soft) == [0, 1, 2]
        assert cam.read(0.01) is None


def test_misuse_gives_clear_errors():
    cam = SimulatedCamera(SimCameraConfig("camX", image_size=IMAGE_SIZE),
                          render=lambda i: np.zeros((10, 10), np.uint8))
    with pytest.raises(DeviceError, match="camX: read"):
        cam.read(0.01)
    cam.open()
    with pytest.raises(DeviceError, match=r"camX: read\(\) before start"):
        cam.read(0.01)
    cam.configure(CameraSettings(trigger_source="software"))
    cam.start()
    with pytest.raises(DeviceError, match="stop"):
        cam.configure(CameraSettings(exposure_us=100))
    cam.trigger_software()
    with pytest.raises(ShapeError, match=r"camX.*render\(\) must return a uint8 array of shape "
                                         r"\(48, 64\)"):
        cam.read(0.5)
    cam.close()
    with pytest.raises(ConfigError):
        CameraSettings(trigger_source="free-run")
    with pytest.raises(ConfigError):
        SimCameraConfig("bad", frame_id_start=0) and SimulatedCamera(
            SimCameraConfig("bad", frame_id_start=0))
    with pytest.raises(ShapeError, match="cam7"):
        Frame(np.zeros((4, 4), np.float32), "cam7", 1, 0, 0)
    rig = small_rig(2)
    settings = CameraSettings.from_device_settings(rig[0].device)
    assert (settings.trigger_source, settings.pixel_format) == ("line", "BayerRG8")
    with pytest.raises(ConfigError, match="unknown cameras"):
        make_simulated_studio_hardware(rig, {"nope": FaultPlan()}, rng=np.random.default_rng(0))
