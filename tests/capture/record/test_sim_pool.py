"""The simulated cameras' cheap frames: a buffer pool for ``read`` and ``read_into`` the
caller's buffer (what the recorder uses: its ring slots), both with the same pixels as a fresh
test pattern for every frame, incomplete frames included; and a recording whose ring slots the
cameras fill in place holds exactly the simulator's frames."""

from __future__ import annotations

import numpy as np
import pytest

from capture.record.recorder import RecordConfig, Recorder
from rig.drivers.simulated.hardware import (
    FaultPlan,
    SimCameraConfig,
    SimulatedCamera,
    decode_test_pattern,
    render_test_pattern,
)
from rig.errors import ConfigError
from rig.formats.session import open_session
from tests.capture.simstudio import RATE_HZ, delivered, sim_studio


def free_run_frames(pool: int, n: int, plan: FaultPlan | None = None, buffers=None):
    """n frames of a free-running camera: (frame id, pixels copied, image, status); with
    ``buffers``, read into them in turn."""
    from rig.drivers.base import CameraSettings

    cam = SimulatedCamera(SimCameraConfig("c", image_size=(64, 48), image_pool=pool,
                                          buffer_frames=n + 1, exposure_us=10.0),
                          fault_plan=plan)
    cam.open()
    cam.configure(CameraSettings(trigger_source="free-run", frame_rate_hz=2000.0))
    cam.start()
    frames = []
    while len(frames) < n:
        f = (cam.read(0.5) if buffers is None
             else cam.read_into(buffers[len(frames) % len(buffers)], 0.5))
        if f is None:
            break
        frames.append((f.device_frame_id, f.image.copy(), f.image, f.status))
    cam.close()
    return frames


def test_read_into_fills_the_callers_buffer_with_the_same_pixels():
    plan = FaultPlan(incomplete_trigger_indices=(2, 3, 7))
    fresh = free_run_frames(0, 12, plan)
    slots = np.full((3, 48, 64), 7, np.uint8)  # stale content the first write must replace
    into = free_run_frames(0, 12, plan, buffers=slots)
    assert len(into) == 12
    for k, ((_, a, _, sa), (_, b, view, sb)) in enumerate(zip(fresh, into)):
        np.testing.assert_array_equal(a, b, err_msg=f"frame {k}")  # incl. after frame 3, 7
        assert sa == sb and np.shares_memory(view, slots[k % 3])
    other = free_run_frames(0, 2, buffers=[np.zeros((10, 10), np.uint8)])  # not its format
    assert other[0][2].shape == (48, 64)


def test_pooled_frames_equal_fresh_test_patterns_incomplete_ones_too():
    plan = FaultPlan(incomplete_trigger_indices=(2, 3, 7))
    fresh = free_run_frames(0, 12, plan)
    pooled = free_run_frames(3, 12, plan)
    assert len(fresh) == len(pooled) == 12
    for k, ((_, a, _, sa), (_, b, _, sb)) in enumerate(zip(fresh, pooled)):
        np.testing.assert_array_equal(a, b, err_msg=f"frame {k}")
        assert sa == sb and decode_test_pattern(b) == k
        if sa == "ok":
            np.testing.assert_array_equal(b, render_test_pattern(k, (64, 48)))
    views = [v for _, _, v, _ in pooled]
    assert views[0] is views[3] and views[0] is not views[1]  # 3 buffers, handed out in turn
    assert not any(np.shares_memory(v, w) for v in views[:3] for w in views[:3] if v is not w)


def test_a_pool_of_one_buffer_is_refused():
    with pytest.raises(ConfigError, match="image_pool must be 0 or >= 2"):
        SimulatedCamera(SimCameraConfig("c", image_pool=1))


def test_recording_into_the_ring_slots_keeps_every_frame_intact(tmp_path):
    n = 150
    plans = {"cam01": FaultPlan(incomplete_trigger_indices=(4, 5, 60), drop_trigger_indices=(9,))}
    with sim_studio(3, plans) as hw:  # ring_seconds 0.05: 10 slots, each reused 15 times
        res = Recorder(tmp_path / "s", hw.cameras, hw.trigger_box, rate_hz=RATE_HZ,
                       config=RecordConfig(host="h1", ring_seconds=0.05)).run(frames=n)
        assert res.state == "complete", res.reason
        report = {c["camera"]: c for c in res.report["cameras"]}
        with open_session(tmp_path / "s") as s:
            for cam in hw.cameras:
                got = s.trigger_indices(cam.name)
                # a starved host (a loaded CI machine) can overflow so small a ring, or start
                # reading a camera after its first frames: those frames are counted (ring
                # overflows, or missing at the start of the take), never stored wrong
                lost = delivered(cam, n) - set(got.tolist())
                assert set(got.tolist()) <= delivered(cam, n)
                r = report[cam.name]
                counted = r["ring"]["overflows"] + r["missing_by_cause"]["start"]
                assert len(lost) <= counted, (cam.name, sorted(lost), r["missing_by_cause"])
                for ti in got:  # every image, not a sample: a reused buffer must not leak
                    img = s.read(cam.name, int(ti))
                    assert decode_test_pattern(img) == ti
                    if s.record(cam.name, int(ti)).status == "ok":
                        np.testing.assert_array_equal(img, render_test_pattern(
                            int(ti), (64, 48), camera_index=int(cam.name[3:])))
            assert s.record("cam01", 60).status == "incomplete"
