"""DepthAICamera through depthai 3.x without a device: host-only pipelines (``dai.Pipeline(False)``
+ ``ReplayVideo``) replay a small video the test writes with cv2.VideoWriter, so sequence
numbers and timestamps come out of real ``dai.ImgFrame`` objects. Frame ``i`` of the video
carries ``i`` in the simulated studio's test pattern
(:func:`rig.drivers.simulated.index_pattern.render_test_pattern`: 8-pixel black/white cells that
survive MJPG), so every delivered image tells which frame it is.
The FSYNC plan is checked on real ``dai.CameraControl`` objects; a hardware tier runs where an
OAK is connected."""

from __future__ import annotations

import datetime
import sys
import time

import numpy as np
import pytest

from rig.drivers.base import CameraDriver, CameraSettings, DeviceError, DeviceNotFound
from rig.drivers.simulated.index_pattern import decode_test_pattern, render_test_pattern
from rig.errors import ConfigError

dai = pytest.importorskip("depthai", reason="depthai not installed")
cv2 = pytest.importorskip("cv2")

from rig.drivers.depthai_driver import (  # noqa: E402
    DepthAICamera,
    DepthAIOptions,
    apply_initial_control,
    sync_plan,
)

SIZE = (128, 64)
"""(width, height) of the replayed video."""
HOST_CLOCK_SLACK_NS = 1_000_000_000
"""A host-synced timestamp must lie within 1 s before the host read it (2 loaded cores)."""
CLOCK_OFFSET_JITTER_NS = 5_000_000
"""Spread allowed in (host-synced - device) timestamps of one stream: depthai derives both
from one event, its timesync corrects drift slowly; 5 ms is far below a frame period."""


def write_video(path, n_frames: int) -> None:
    writer = cv2.VideoWriter(str(path), cv2.VideoWriter_fourcc(*"MJPG"), 30.0, SIZE,
                             isColor=False)
    assert writer.isOpened(), "OpenCV cannot write MJPG here"
    for i in range(n_frames):
        writer.write(render_test_pattern(i, SIZE))
    writer.release()


def frame_index(image: np.ndarray) -> int:
    return decode_test_pattern(image if image.ndim == 2 else image[:, :, 0])


@pytest.fixture
def video(tmp_path):
    path = tmp_path / "replay.avi"
    write_video(path, 30)
    return path


def read_all(cam, limit: int, delay_s: float = 0.0) -> list:
    frames = []
    while len(frames) < limit and (f := cam.read(2.0)) is not None:
        frames.append(f)
        time.sleep(delay_s)
    return frames


@pytest.mark.parametrize("fmt", ["Mono8", "RGB8"])
def test_replay_sequence_numbers_and_timestamps(video, fmt):
    cam = DepthAICamera("cam00", f"replay:{video}", queue_size=32)  # room for every frame
    assert isinstance(cam, CameraDriver) and cam.is_replay
    with cam:
        cam.configure(CameraSettings(pixel_format=fmt, trigger_source="free-run",
                                     frame_rate_hz=100.0))
        t_start = time.monotonic_ns()
        cam.start()
        frames = read_all(cam, 100)
        assert cam.read(0.2) is None and cam.replay_finished
    assert [f.device_frame_id for f in frames] == list(range(30))
    assert [frame_index(f.image) for f in frames] == list(range(30))
    assert cam.image_size == SIZE and cam.pixel_format == fmt
    want_shape = (64, 128) if fmt == "Mono8" else (64, 128, 3)
    assert all(f.image.shape == want_shape and f.image.dtype == np.uint8 for f in frames)
    dev = np.array([f.device_timestamp_ns for f in frames])
    host = np.array([f.extra["host_timestamp_ns"] for f in frames])
    read = np.array([f.host_monotonic_ns for f in frames])
    assert np.all(np.diff(dev) > 0) and np.all(np.diff(host) > 0)
    # getTimestamp() is in the host's steady clock, the clock of time.monotonic_ns()
    assert np.all(host >= t_start) and np.all(host <= read)
    assert np.all(read - host < HOST_CLOCK_SLACK_NS)
    offset = host - dev
    assert offset.max() - offset.min() < CLOCK_OFFSET_JITTER_NS
    assert all(f.extra["frames_skipped"] == 0 for f in frames)
    assert cam.stats() == {"frames_delivered": 30, "frames_skipped": 0}


def test_queue_overflow_shows_as_sequence_gaps(video):
    # a 2-frame queue at 100 fps and a reader taking 30 ms per frame: the queue drops frames
    cam = DepthAICamera("cam00", "oak-ignored", replay_video=str(video), replay_loop=True,
                        queue_size=2)
    with cam:
        cam.configure(CameraSettings(pixel_format="Mono8", trigger_source="free-run",
                                     frame_rate_hz=100.0))
        cam.start()
        frames = read_all(cam, 25, delay_s=0.03)
        stats = cam.stats()
    seqs = [f.device_frame_id for f in frames]
    # the image says which frame of the (looping) file it is: the sequence number is right
    assert [frame_index(f.image) for f in frames] == [s % 30 for s in seqs]
    assert np.all(np.diff(seqs) >= 1)
    lost = seqs[-1] - seqs[0] + 1 - len(frames)
    assert lost > 10
    assert stats["frames_skipped"] == lost == sum(f.extra["frames_skipped"] for f in frames)
    for prev, cur in zip(frames, frames[1:]):
        assert cur.extra["frames_skipped"] == cur.device_frame_id - prev.device_frame_id - 1


def test_fsync_plan_on_real_camera_controls():
    opts = DepthAIOptions()
    line = CameraSettings(trigger_source="line", trigger_line="FSYNC", exposure_us=5000.0,
                          gain_db=6.0)
    assert sync_plan(line, opts) == ("SLAVE", "INPUT", False)  # the trigger box is the master
    ctrl = dai.CameraControl()
    apply_initial_control(ctrl, line, opts, dai)
    assert ctrl.frameSyncMode == dai.CameraControl.FrameSyncMode.INPUT
    assert ctrl.getExposureTime() == datetime.timedelta(microseconds=5000)
    assert ctrl.getSensitivity() == round(100 * 10 ** (6 / 20))  # ISO 200 for +6 dB
    snap = DepthAIOptions(snapshot_trigger=True)
    ctrl = dai.CameraControl()
    apply_initial_control(ctrl, line, snap, dai)
    assert (ctrl.lowPowerNumFramesBurst, ctrl.lowPowerNumFramesDiscard) == (1, 0)
    free = CameraSettings(trigger_source="free-run", frame_rate_hz=30.0)
    assert sync_plan(free, DepthAIOptions(fsync_role="master")) == ("MASTER", "OUTPUT", False)
    assert sync_plan(free, DepthAIOptions(fsync_role="slave")) == ("SLAVE", "INPUT", False)
    assert sync_plan(free, opts) == (None, "OFF", False)
    ctrl = dai.CameraControl()
    apply_initial_control(ctrl, free, opts, dai)
    assert ctrl.frameSyncMode == dai.CameraControl.FrameSyncMode.OFF


def test_refusals_name_the_fix(video, tmp_path):
    with pytest.raises(ConfigError, match="queue_sise"):
        DepthAICamera("cam00", "x", queue_sise=3)
    with pytest.raises(ConfigError, match="fsync_role"):
        DepthAICamera("cam00", "x", fsync_role="boss")
    with pytest.raises(DeviceNotFound, match="does not exist"):
        DepthAICamera("cam00", f"replay:{tmp_path / 'none.avi'}").open()
    cam = DepthAICamera("cam00", f"replay:{video}")
    with pytest.raises(DeviceError, match="call open"):
        cam.read(0.1)
    with cam:
        with pytest.raises(DeviceError, match="before start"):
            cam.read(0.1)
        with pytest.raises(ConfigError, match="no software trigger"):
            cam.configure(CameraSettings(trigger_source="software"))
        with pytest.raises(ConfigError, match="BayerRG8"):
            cam.configure(CameraSettings(pixel_format="BayerRG8", trigger_source="free-run",
                                         frame_rate_hz=30.0))
        with pytest.raises(ConfigError, match="exposure_us"):
            cam.configure(CameraSettings(exposure_us=1e6, trigger_source="free-run",
                                         frame_rate_hz=30.0))
        with pytest.raises(DeviceError, match="no software trigger"):
            cam.trigger_software()


def test_unknown_device_lists_what_is_there():
    if dai.Device.getAllAvailableDevices():
        pytest.skip("an OAK is connected: the 'not found' path is not reachable")
    with pytest.raises(DeviceNotFound, match=r"'14442C10D13EABCE00'.*devices seen: none"):
        DepthAICamera("cam00", "14442C10D13EABCE00").open()


def test_missing_depthai_names_the_install(monkeypatch):
    monkeypatch.setitem(sys.modules, "depthai", None)
    with pytest.raises(DeviceError, match="pip install"):
        DepthAICamera("cam00", "14442C10D13EABCE00").open()


@pytest.mark.hardware
def test_real_oak_streams():
    devices = dai.Device.getAllAvailableDevices()
    if not devices:
        pytest.skip("no OAK device connected")
    cam = DepthAICamera("hw", devices[0].getDeviceId(), image_size=(640, 400))
    with cam:
        cam.configure(CameraSettings(pixel_format="Mono8", trigger_source="free-run",
                                     frame_rate_hz=30.0))
        cam.start()
        frames = read_all(cam, 20)
    assert len(frames) == 20
    seqs = np.array([f.device_frame_id for f in frames])
    assert np.all(np.diff(seqs) >= 1)
    host = np.array([f.extra["host_timestamp_ns"] for f in frames])
    read = np.array([f.host_monotonic_ns for f in frames])
    assert np.all(host <= read) and np.all(read - host < HOST_CLOCK_SLACK_NS)
