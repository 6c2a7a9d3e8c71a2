"""Recording the simulated studio: every planned fault gives exactly the gaps of the simulated
hardware's ground-truth log, every image is the frame of its trigger index, nothing is lost
silently (ring overflow, disk full) and a disconnect leaves the other cameras recording.

Ground truth: ``SimulatedCamera.log`` (fate of every trigger at every camera) and the test
pattern, which encodes the trigger index in the image (``decode_test_pattern``).
"""

from __future__ import annotations

import json

import numpy as np
import pytest

from capture.record.chunkwriter import ChunkStreamWriter
from capture.record.recorder import RecordConfig, Recorder
from capture.session.export import export_images
from capture.session.verify import verify_session
from rig.drivers.simulated.hardware import Fate, FaultPlan, decode_test_pattern, render_test_pattern
from rig.errors import ConfigError
from rig.formats.images import read_rgb
from rig.formats.session import open_session
from tests.capture.simstudio import RATE_HZ, delivered, fates, sim_studio

#: Device timestamps are exact to the 1 ns rounding of each simulated clock: the fitted drift is
#: exact to 0.01 ppm over 0.8 s and the jitter below 0.01 us.
DRIFT_TOL_PPM = 0.01
JITTER_TOL_US = 0.01
#: Latency >= exposure (2 ms) + transfer (2 ms) in the simulation (more when the pulse thread
#: runs late on a busy machine); the box-to-host clock offset is measured over simulated USB
#: round trips, good to half a round trip (< 1 ms).
MIN_LATENCY_MS, OFFSET_TOL_MS = 4.0, 1.0


def record(hw, tmp_path, frames, **cfg):
    cfg.setdefault("host", "h1")
    rec = Recorder(tmp_path / "session", hw.cameras, hw.trigger_box, rate_hz=RATE_HZ,
                   config=RecordConfig(**cfg))
    return rec, rec.run(frames=frames)


def check_against_truth(session, hw, n):
    """Session frames == delivered frames, and each image is its trigger index's frame."""
    for cam in hw.cameras:
        got = session.trigger_indices(cam.name)
        assert set(got.tolist()) == delivered(cam, n), cam.name
        for ti in got[:: max(1, len(got) // 25)]:
            assert decode_test_pattern(session.read(cam.name, int(ti))) == ti, (cam.name, ti)


def test_every_fault_kind_gives_exactly_the_expected_gaps(tmp_path):
    n = 160
    plans = {
        "cam01": FaultPlan(drop_trigger_indices=(0, 5, 6, 77)),       # incl. the first pulse
        "cam02": FaultPlan(missed_trigger_indices=(3, 10, 11)),
        "cam03": FaultPlan(late_trigger_indices=(7, 8, 50), late_delay_s=0.05),
        "cam04": FaultPlan(incomplete_trigger_indices=(4, 90)),
        "cam05": FaultPlan(disconnect_at_trigger=40, disconnect_duration_s=0.1),
        "cam06": FaultPlan(seed=6, drop_probability=0.05, clock_drift_ppm=100.0),
        "cam07": FaultPlan(missed_trigger_indices=(0, 1), drop_trigger_indices=(2,)),
    }
    with sim_studio(8, plans) as hw:
        rec, res = record(hw, tmp_path, n)
        assert res.state == "complete", res.reason
        report = {c["camera"]: c for c in res.report["cameras"]}
        with open_session(tmp_path / "session") as s:
            check_against_truth(s, hw, n)
            assert s.record("cam04", 4).status == "incomplete"
            assert s.record("cam04", 90).status == "incomplete"
            assert s.record("cam04", 5).status == "ok"
        truth = {c.name: fates(c, n) for c in hw.cameras}
    assert res.report["trigger"]["pulses"] >= n
    for name, c in report.items():
        lost = {k for k, f in truth[name].items() if f != Fate.DELIVERED}
        assert c["missing"] == len(lost), name
        assert sorted(k for a, b in c["missing_ranges"] for k in range(a, b + 1)) == sorted(lost)
        assert c["unmatched"] == c["duplicates"] == 0, name
        assert c["ring"]["overflows"] == 0
        assert c["latency_ms"]["min"] > MIN_LATENCY_MS - OFFSET_TOL_MS, name
        assert c["timestamp_jitter_us"]["max"] < JITTER_TOL_US, name
    causes = {n_: c["missing_by_cause"] for n_, c in report.items()}
    assert causes["cam00"] == dict.fromkeys(causes["cam00"], 0)
    assert (causes["cam01"]["start"], causes["cam01"]["dropped"]) == (1, 3)
    assert causes["cam02"]["missed"] == 3 and causes["cam02"]["dropped"] == 0
    assert report["cam03"]["missing"] == 0 and report["cam03"]["latency_ms"]["max"] >= 50
    assert report["cam04"]["status_counts"] == {"ok": n - 2, "incomplete": 2}
    n_disc = sum(f in (Fate.DISCONNECTED, Fate.LOST_IN_DISCONNECT)
                 for f in truth["cam05"].values())
    assert causes["cam05"]["disconnect"] == n_disc > 0
    disc = report["cam05"]["disconnects"]
    assert len(disc) == 1 and disc[0]["reconnected"]
    assert disc[0]["last_trigger_before"] < 40 < disc[0]["first_trigger_after"]
    assert report["cam05"]["acquisition"]["reconnects"] == 1
    events = [json.loads(x) for x in (tmp_path / "session" / "cameras" / "cam05" /
                                      "events.jsonl").read_text().splitlines()]
    assert [e["event"] for e in events] == ["disconnect", "reconnect"]
    assert 0 < events[1]["outage_s"] < 5  # the planned outage is 0.1 s
    n_drop = sum(f == Fate.DROPPED for f in truth["cam06"].values())
    assert causes["cam06"]["dropped"] + causes["cam06"]["start"] == n_drop > 0
    assert report["cam06"]["clock_drift_ppm"] == pytest.approx(100.0, abs=DRIFT_TOL_PPM)
    assert report["cam00"]["clock_drift_ppm"] == pytest.approx(0.0, abs=DRIFT_TOL_PPM)
    assert causes["cam07"]["start"] == 3
    assert res.text.count("\n") > len(report)
    assert verify_session(tmp_path / "session").ok


def test_auto_reconnect_32_bit_wrapping_ids_and_zstd_bayer(tmp_path):
    n = 120
    plans = {"cam01": FaultPlan(disconnect_at_trigger=30, disconnect_duration_s=0.08)}
    with sim_studio(3, plans, auto_reconnect=True, frame_id_bits=32, frame_id_start=2**32 - 20,
                    pixel_format="BayerRG8", image_size=(64, 64)) as hw:
        _, res = record(hw, tmp_path, n, compress="zstd", compression_workers=2)
        assert res.state == "complete", res.reason
        with open_session(tmp_path / "session") as s:
            check_against_truth(s, hw, n)
            assert s.camera_info("cam00").codec == "zstd-bayer4"
            ti = int(s.trigger_indices("cam02")[7])
            want = render_test_pattern(ti, (64, 64), "BayerRG8", camera_index=2)
            np.testing.assert_array_equal(s.read("cam02", ti), want)  # lossless
            assert s.read("cam02", ti, demosaic=True).shape == (64, 64, 3)
            # frame ids wrapped and restarted on reconnect; unwrapped ids stay monotonic per
            # segment
            rows = s.index("cam00")
            assert (rows["device_frame_id"] < 100).any() and (np.diff(
                rows["unwrapped_frame_id"]) == 1).all()
    cam1 = {c["camera"]: c for c in res.report["cameras"]}["cam01"]
    assert cam1["acquisition"]["reconnects"] == 1 and cam1["missing_by_cause"]["disconnect"] > 0
    assert [a["method"] for a in cam1["anchors"]] == ["consensus", "continuity"]
    assert cam1["writer"]["compression_ratio"] > 1.0


def test_packed_422_is_recorded_as_it_arrives(tmp_path):
    """A webcam's YUYV (``YUV422_8``) is stored byte for byte, (H, W, 2); reading it with
    ``demosaic`` converts it to RGB."""
    n = 20
    with sim_studio(2, {}, pixel_format="YUV422_8", image_size=(64, 48)) as hw:
        _, res = record(hw, tmp_path, n, compress="zstd")
        assert res.state == "complete", res.reason
        with open_session(tmp_path / "session") as s:
            check_against_truth(s, hw, n)
            info = s.camera_info("cam01")
            assert (info.pixel_format, info.codec) == ("YUV422_8", "zstd")
            ti = int(s.trigger_indices("cam01")[5])
            want = render_test_pattern(ti, (64, 48), "YUV422_8", camera_index=1)
            assert want.shape == (48, 64, 2)
            np.testing.assert_array_equal(s.read("cam01", ti), want)
            rgb = s.read("cam01", ti, demosaic=True)
            assert rgb.shape == (48, 64, 3)
            grey = want[20:, :, 0].astype(float)  # below the code band: chroma 128, grey
            np.testing.assert_allclose(rgb[20:, :, 1], np.clip((grey - 16) * 255 / 219, 0, 255),
                                       atol=1.0)
            # exported as RGB images, with or without --raw (which keeps Bayer mosaics)
            export_images(s, tmp_path / "png", cameras=["cam01"], raw=True)
            png = read_rgb(tmp_path / "png" / "cam01" / f"{ti:06d}.png")
            np.testing.assert_array_equal(png, rgb)
    assert verify_session(tmp_path / "session").ok
    with sim_studio(1, {}, pixel_format="YUV422_8", image_size=(63, 48)) as hw:
        with pytest.raises(ConfigError, match="cam00.*YUV422_8 needs an even image width"):
            record(hw, tmp_path / "odd", 5)


class SlowStream(ChunkStreamWriter):
    """cam01's disk is slow: its ring (4 slots) overflows."""

    def write_batch(self, items):
        if self.info.name == "cam01":
            import time

            time.sleep(0.02 * sum(1 for _, payload in items if len(payload)))
        return super().write_batch(items)


def test_ring_overflow_is_recorded_and_counted(tmp_path, monkeypatch):
    monkeypatch.setattr("capture.record.recorder.ChunkStreamWriter", SlowStream)
    n = 100
    with sim_studio(2) as hw:
        _, res = record(hw, tmp_path, n, ring_seconds=0.02)  # 4 slots at 200 Hz
        truth = delivered(hw.camera("cam01"), n)
    c = {c["camera"]: c for c in res.report["cameras"]}["cam01"]
    assert c["ring"]["slots"] == 4 and c["ring"]["high_water"] == 4
    assert c["ring"]["overflows"] > 0
    with open_session(tmp_path / "session") as s:
        rows = s.index("cam01")
        over = set(rows["trigger_index"][rows["status"] == 16].tolist())
        have = set(s.trigger_indices("cam01").tolist())
    assert len(over) == c["missing_by_cause"]["host-overflow"] == c["writer"][
        "host_overflow_records"] > 0
    # overflow frames of pulses after --frames are counted, not written
    assert len(over) <= c["ring"]["overflows"] <= len(over) + c["writer"]["beyond_range"]
    assert over | have == truth and not over & have  # every delivered frame is accounted for


def test_disk_full_stops_cleanly_and_keeps_what_was_written(tmp_path):
    with sim_studio(3) as hw:
        _, res = record(hw, tmp_path, 2000, disk_budget_bytes=300_000)
    assert res.state == "disk-full" and "disk full" in res.reason
    kept = res.report["totals"]["frames"]
    assert 0 < kept < 3 * 2000
    v = verify_session(tmp_path / "session")
    assert v.ok, v.problems
    assert any("disk-full" in n for n in v.notes)
    with open_session(tmp_path / "session") as s:
        assert sum(len(s.trigger_indices(c)) for c in s.cameras) == kept
        for cam in s.cameras:
            for ti in s.trigger_indices(cam)[:: 10]:
                assert decode_test_pattern(s.read(cam, int(ti))) == ti
        assert s.parts["h1"]["status"] == "disk-full"


def test_existing_session_part_is_refused(tmp_path):
    with sim_studio(2) as hw:
        record(hw, tmp_path, 5)
        with pytest.raises(Exception, match="exists"):
            record(hw, tmp_path, 5)


def test_a_camera_that_fails_to_start_leaves_a_failed_part(tmp_path, monkeypatch):
    import threading

    from rig.drivers.base import DeviceError

    before = threading.active_count()
    with sim_studio(3) as hw:
        def broken_start():
            raise DeviceError("cam02", "trigger line not available")

        monkeypatch.setattr(hw.cameras[2], "start", broken_start)
        with pytest.raises(DeviceError, match="cam02: trigger line not available"):
            record(hw, tmp_path, 10)
    m = json.loads((tmp_path / "session" / "parts" / "h1" / "manifest.json").read_text())
    assert m["status"] == "failed" and "trigger line" in m["stop_reason"]
    assert threading.active_count() <= before + 1  # no recorder thread left behind
