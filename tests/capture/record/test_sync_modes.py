"""Rigs without a trigger box (the host software trigger) and cameras nothing triggers
(free-run): every frame gets the trigger index the simulator's ground truth says, and the
session says plainly that it is not hardware-synchronized.

Ground truth: ``HostTrigger.trigger_log`` (which pulse each software trigger of a camera
belonged to), the simulated cameras' logs (the true host time of every exposure) and the pulse
records (their host times).
"""

from __future__ import annotations

import json
import time

import numpy as np
import pytest

from capture.record.drivers import build_studio_hardware, camera_trigger, driver_options
from capture.record.recorder import RecordConfig, Recorder
from capture.record.softtrigger import SYNCHRONIZATION, HostTrigger
from capture.session.verify import verify_session
from rig.drivers.base import CameraSettings, DeviceError
from rig.drivers.simulated.hardware import Fate, FaultPlan, decode_test_pattern
from rig.drivers.simulated.usb_triggerbox import SimTriggerBoxConfig
from rig.errors import ConfigError
from rig.formats.session import FLAG_DUPLICATE, FLAG_HOST_ANCHORED, FrameRecord, open_session
from rig.formats.yamlio import dump_yaml, load_yaml
from rig.studio_config import CameraEntry, read_studio_config
from tests.capture.simstudio import sim_studio, write_studio_yaml

#: Software triggering is host-timed: at 50 Hz a quarter period (the device-clock matcher's
#: tolerance) is 5 ms, far above the 0.1-1 ms of thread wake-up jitter on a loaded host.
RATE_HZ = 50.0
#: A pulse can be released late on a shared 2-core machine (a thread waits for a core); the
#: schedule is absolute, so only the last pulse's lateness enters the mean period.
MEAN_PERIOD_TOL = 0.25
#: The box-to-host clock offset is measured over simulated USB round trips, good to half a
#: round trip (well under 1 ms): frames whose true distance to the midpoint between two pulses
#: is below this may go either way.
OFFSET_TOL_NS = 1_000_000


class CountingCamera:
    """Records every ``trigger_software()`` call; optionally slow, or failing from call n."""

    def __init__(self, name: str, delay_s: float = 0.0, fail_from: int | None = None) -> None:
        self.name, self.delay_s, self.fail_from = name, delay_s, fail_from
        self.calls = 0

    def trigger_software(self) -> None:
        self.calls += 1
        if self.fail_from is not None and self.calls > self.fail_from:
            raise DeviceError(self.name, "unplugged")
        time.sleep(self.delay_s)


def test_host_trigger_pulses_and_accounts_for_every_pulse_and_camera():
    cams = [CountingCamera("fast"), CountingCamera("slow", delay_s=0.012),
            CountingCamera("gone", fail_from=5)]
    box = HostTrigger(cams)
    box.open()
    box.set_rate(200.0)
    box.start()
    time.sleep(0.4)
    box.stop()
    pulses = box.pulse_timestamps()
    n = len(pulses)
    assert [i for i, _ in pulses] == list(range(n)) and n > 20
    t = np.array([ts for _, ts in pulses], dtype=np.float64)
    assert (np.diff(t) > 0).all()
    assert (t[-1] - t[0]) / (n - 1) == pytest.approx(5e6, rel=MEAN_PERIOD_TOL)
    assert box.pulse_timestamps(n - 3) == pulses[-3:] and box.pulse_count() == n
    st = box.stats()
    for cam in cams:
        log, c = box.trigger_log[cam.name], st["cameras"][cam.name]
        assert log == sorted(set(log)) and set(log) <= set(range(n))
        assert c["triggered"] + c["errors"] == cam.calls
        # every pulse up to the last one the camera's thread took is accounted for once
        assert c["triggered"] + c["errors"] + c["skipped"] == c["last_pulse"] + 1
        assert c["last_pulse"] <= n - 1
    assert st["cameras"]["slow"]["skipped"] > 0  # 12 ms calls at a 5 ms period
    assert st["cameras"]["gone"]["errors"] == cams[2].calls - 5 > 0
    assert "unplugged" in st["cameras"]["gone"]["last_error"]
    assert st["synchronization"] == SYNCHRONIZATION and st["trigger_spread_ms"]["max"] > 0


def expected_software(cam, box: HostTrigger, n: int) -> set[int]:
    """Pulses < n whose software trigger gave a delivered frame (ground truth)."""
    log = box.trigger_log[cam.name]
    return {log[r.trigger_index] for r in cam.log
            if r.fate == Fate.DELIVERED and log[r.trigger_index] < n}


def test_software_trigger_rig_records_what_was_triggered_and_says_so(tmp_path):
    n = 60
    plans = {"cam01": FaultPlan(drop_trigger_indices=(5, 6)),
             "cam02": FaultPlan(missed_trigger_indices=(10,)),
             "cam03": FaultPlan(disconnect_at_trigger=20, disconnect_duration_s=0.1)}
    with sim_studio(4, plans) as hw:
        box = HostTrigger()
        rec = Recorder(tmp_path / "s", hw.cameras, box, rate_hz=RATE_HZ,
                       config=RecordConfig(host="h1"))
        res = rec.run(frames=n)
        assert res.state == "complete", res.reason
        truth = {c.name: expected_software(c, box, n) for c in hw.cameras}
        report = {c["camera"]: c for c in res.report["cameras"]}
        with open_session(tmp_path / "s") as s:
            for cam in hw.cameras:
                got = set(s.trigger_indices(cam.name).tolist())
                # never a wrong number; a frame whose exposure lagged its trigger call by more
                # than the window (a thread preempted inside the call, on a loaded host) is
                # kept as unmatched: nothing is lost silently
                assert got <= truth[cam.name], cam.name
                assert len(truth[cam.name] - got) <= report[cam.name]["unmatched"], cam.name
                log = box.trigger_log[cam.name]
                for ti in got:  # every image is the frame triggered for its pulse
                    assert log[decode_test_pattern(s.read(cam.name, ti))] == ti, (cam.name, ti)
            assert s.camera_info("cam00").settings["trigger_source"] == "software"
    assert len(truth["cam01"]) <= n - 2 and len(truth["cam03"]) < n - 2
    m = json.loads((tmp_path / "s" / "parts" / "h1" / "manifest.json").read_text())
    assert m["trigger"]["synchronization"] == SYNCHRONIZATION
    assert m["trigger"]["hardware_synchronized"] is False
    assert set(m["trigger"]["camera_sync"].values()) == {"software"}
    sync = res.report["synchronization"]
    assert not sync["hardware_synchronized"] and sync["software_trigger"]["pulses"] >= n
    assert "not hardware-synchronized" in res.text.splitlines()[1]
    assert {c["sync"] for c in res.report["cameras"]} == {"software"}
    assert report["cam03"]["acquisition"]["reconnects"] == 1
    assert verify_session(tmp_path / "s").ok


def nearest_pulse_truth(cam, pulse_host_ns: np.ndarray, period_ns: float,
                        tolerance: float = 0.5) -> dict[int, tuple[int, float]]:
    """Free-run frame k -> (trigger index the rule gives, true residual ns), from the
    simulator's exact exposure times: the nearest pulse within ``tolerance`` periods, -1 for
    a second frame on one pulse or none in reach."""
    out, last = {}, -1
    for r in cam.log:
        if r.fate != Fate.DELIVERED:
            continue
        j = int(np.argmin(np.abs(pulse_host_ns - r.trigger_host_ns)))
        res = float(r.trigger_host_ns - pulse_host_ns[j])
        ti = j if abs(res) <= tolerance * period_ns and j > last else -1
        last = max(last, ti)
        out[r.trigger_index] = (ti, res)
    return out


def recorded_free_run(session, camera: str) -> dict[int, tuple[int, int]]:
    """Free-run frame k (decoded from the image) -> (recorded trigger index, flags)."""
    out = {}
    for row in session.index(camera):
        rec = FrameRecord.from_index_row(row)
        if rec.status == "host-overflow":
            continue
        payload = session.read_payload(camera, rec)
        img = np.frombuffer(payload, np.uint8).reshape(rec.height, rec.width)
        out[decode_test_pattern(img)] = (rec.trigger_index, rec.flags)
    return out


def check_free_run(session, cam, truth, n, ambiguous_ns: float):
    got = recorded_free_run(session, cam.name)
    decided = 0
    for k, (ti, flags) in got.items():
        want, res = truth[k]
        assert flags & FLAG_HOST_ANCHORED, (cam.name, k)
        if want >= n:
            continue  # beyond --frames: not written
        if abs(abs(res) - session_period_ns(session) / 2) < ambiguous_ns:
            continue  # on the midpoint between two pulses within the clock-offset error
        decided += 1
        assert ti == want, (cam.name, k, ti, want, res)
        if want == -1 and abs(res) <= session_period_ns(session) / 2:
            assert flags & FLAG_DUPLICATE
    delivered = {k for k, (want, _) in truth.items() if 0 <= want < n}
    assert delivered <= set(got)  # every frame that belongs to a pulse was written
    return decided, got


def session_period_ns(session) -> float:
    return 1e9 / next(iter(session.parts.values()))["trigger"]["rate_hz"]


def test_free_running_cameras_get_the_pulse_nearest_their_exposure(tmp_path):
    """Software-trigger rig, two cameras free-running 2 % fast and 2 % slow: their phase walks
    through whole periods, giving duplicates (fast) and gaps (slow) exactly where the
    simulator's exposure times say."""
    n = 100
    plans = {"cam02": FaultPlan(clock_drift_ppm=20_000.0),
             "cam03": FaultPlan(clock_drift_ppm=-20_000.0)}
    with sim_studio(4, plans) as hw:
        box = HostTrigger()
        settings = {"cam02": CameraSettings(trigger_source="free-run", frame_rate_hz=RATE_HZ),
                    "cam03": CameraSettings(trigger_source="free-run", frame_rate_hz=RATE_HZ)}
        rec = Recorder(tmp_path / "s", hw.cameras, box, rate_hz=RATE_HZ, settings=settings,
                       config=RecordConfig(host="h1"))
        res = rec.run(frames=n)
        assert res.state == "complete", res.reason
        pulses = np.array([t for _, t in box.pulse_timestamps()], dtype=np.int64)
        with open_session(tmp_path / "s") as s:
            for name in ("cam02", "cam03"):
                cam = hw.camera(name)
                truth = nearest_pulse_truth(cam, pulses, 1e9 / RATE_HZ)
                decided, got = check_free_run(s, cam, truth, n, ambiguous_ns=0.0)
                assert decided >= n - 5
                # the phase walked through a whole period: two frames on one pulse (fast
                # camera) or a pulse with none (slow one), each exactly as the truth has it
                slips = sum(1 for k, (want, _) in truth.items() if want == -1 and k in got)
                gaps = n - len({w for w, _ in truth.values() if 0 <= w < n})
                assert slips + gaps >= 1, name
            assert set(s.trigger_indices("cam00").tolist()) <= expected_software(
                hw.camera("cam00"), box, n)
    report = {c["camera"]: c for c in res.report["cameras"]}
    assert report["cam02"]["sync"] == "free-run" and report["cam00"]["sync"] == "software"
    assert report["cam02"]["match_residual_ms"]["max"] <= 1e3 / RATE_HZ / 2
    assert res.report["synchronization"]["cameras"]["cam03"] == "free-run"


def test_a_free_running_camera_beside_the_trigger_box(tmp_path):
    """Box rig (box clock offset and drifting against the host): the line cameras stay
    hardware-synchronized, the free-running one is placed by the measured box offset."""
    n = 80
    box_cfg = SimTriggerBoxConfig(serial="TBOFF", clock_offset_ns=7_000_000_123,
                                  clock_drift_ppm=40.0)
    with sim_studio(3, {"cam02": FaultPlan(clock_drift_ppm=15_000.0)},
                    box_config=box_cfg) as hw:
        settings = {"cam02": CameraSettings(trigger_source="free-run", frame_rate_hz=RATE_HZ)}
        rec = Recorder(tmp_path / "s", hw.cameras, hw.trigger_box, rate_hz=RATE_HZ,
                       settings=settings, config=RecordConfig(host="h1"))
        res = rec.run(frames=n)
        assert res.state == "complete", res.reason
        pulses = np.array([p.host_monotonic_ns for p in hw.box_device.pulses], dtype=np.int64)
        with open_session(tmp_path / "s") as s:
            truth = nearest_pulse_truth(hw.camera("cam02"), pulses, 1e9 / RATE_HZ)
            decided, _ = check_free_run(s, hw.camera("cam02"), truth, n, OFFSET_TOL_NS)
            assert decided >= 0.8 * n  # 2 x 1 ms of a 20 ms period may go either way
            for name in ("cam00", "cam01"):
                assert s.trigger_indices(name).tolist() == list(range(n))
    sync = res.report["synchronization"]
    assert sync["cameras"] == {"cam00": "line", "cam01": "line", "cam02": "free-run"}
    assert not sync["hardware_synchronized"] and "cam02 free-run" in sync["summary"]
    assert sync["box_offset_measurements"] >= 2  # re-measured every second, at the start too


def test_trigger_choices_are_checked(tmp_path):
    with sim_studio(2) as hw:
        with pytest.raises(ConfigError, match="software trigger, which needs"):
            Recorder(tmp_path / "a", hw.cameras, hw.trigger_box, rate_hz=RATE_HZ,
                     settings={"cam00": CameraSettings(trigger_source="software")})
        with pytest.raises(ConfigError, match="line trigger but the rig has no trigger box"):
            Recorder(tmp_path / "b", hw.cameras, HostTrigger(), rate_hz=RATE_HZ,
                     settings={"cam00": CameraSettings(trigger_source="line")})


def entry(driver: str, **extra) -> CameraEntry:
    return CameraEntry(name="cam07", driver=driver, device="dev", extra=extra)


def test_the_factory_picks_each_cameras_trigger():
    assert camera_trigger(entry("aravis"), "usb") == "line"
    assert camera_trigger(entry("aravis"), "none") == "software"
    assert camera_trigger(entry("depthai"), "usb") == "line"
    assert camera_trigger(entry("depthai"), "none") == "free-run"
    assert camera_trigger(entry("v4l2"), "usb") == "free-run"  # not wired: not the box's
    assert camera_trigger(entry("v4l2", externally_triggered=True), "usb") == "line"
    assert camera_trigger(entry("v4l2"), "none") == "free-run"
    assert camera_trigger(entry("simulated", trigger="free-run"), "simulated") == "free-run"
    for bad, box, msg in [
            (entry("v4l2", externally_triggered=True), "none", "externally_triggered"),
            (entry("v4l2", trigger="line"), "usb", "externally_triggered: true"),
            (entry("aravis", trigger="software"), "usb", "replaces a trigger box"),
            (entry("depthai", trigger="software"), "none", "has no software trigger"),
            (entry("aravis", trigger="line"), "none", "needs a trigger box"),
            (entry("aravis", trigger="hdmi"), "usb", "trigger must be one of")]:
        with pytest.raises(ConfigError, match=msg):
            camera_trigger(bad, box)


def test_depthai_cameras_get_the_box_rate_for_fsync():
    assert driver_options(entry("depthai", socket="CAM_B"), "line", 60.0) == {
        "socket": "CAM_B", "line_rate_hz": 60.0}
    assert driver_options(entry("depthai"), "free-run", 60.0) == {}
    assert driver_options(entry("depthai", line_rate_hz=60.0), "line", 60.0)["line_rate_hz"] == 60
    with pytest.raises(ConfigError, match="line_rate_hz 30.0 differs from the trigger box"):
        driver_options(entry("depthai", line_rate_hz=30.0), "line", 60.0)
    snap = driver_options(entry("depthai", line_rate_hz=30.0, snapshot_trigger=True), "line", 60)
    assert snap["line_rate_hz"] == 30.0  # one frame per edge: the sensor rate is a ceiling
    assert driver_options(entry("v4l2", trigger="free-run", n_buffers=4), "free-run", 60) == {
        "n_buffers": 4}  # the factory's key is not passed to the driver


def test_studio_yaml_without_a_trigger_box_records_with_the_software_trigger(tmp_path):
    path = write_studio_yaml(tmp_path / "S.yaml", 3, rate_hz=RATE_HZ)
    d = load_yaml(path)
    d["trigger_box"]["driver"] = "none"
    d["cameras"][2]["trigger"] = "free-run"
    path.write_text(dump_yaml(d), encoding="utf-8")
    cfg = read_studio_config(path)
    assert cfg.trigger_box.driver == "none" and cfg.cameras[2].extra == {"trigger": "free-run"}
    hw = build_studio_hardware(cfg)
    try:
        assert isinstance(hw.trigger_box, HostTrigger)
        assert [hw.settings[c].trigger_source for c in ("cam00", "cam01", "cam02")] == [
            "software", "software", "free-run"]
        assert hw.settings["cam02"].frame_rate_hz == RATE_HZ
        assert hw.simulated.cameras[0].config.image_pool == 4
        res = Recorder(tmp_path / "s", hw.cameras, hw.trigger_box, rate_hz=hw.rate_hz,
                       settings=hw.settings, config=RecordConfig(host="h1")).run(frames=20)
    finally:
        hw.close()
    assert res.state == "complete", res.reason
    t = res.report["totals"]
    # every frame is accounted for; how many arrive depends on the host's load (a software
    # trigger skips pulses when the host is starved, and the free-running camera is matched
    # against those host times: on a quiet host 59 of 60, on a loaded 2-core CI host 52 of 60)
    assert t["frames"] + t["missing"] == t["expected"] == 3 * 20
    assert t["frames"] >= 0.75 * t["expected"]
    assert res.report["synchronization"]["summary"] == SYNCHRONIZATION
