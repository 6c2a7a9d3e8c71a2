"""The shared acquisition loop (rig/drivers/streaming.py) on a scripted fake device: buffers
in order, timeouts, buffers without a frame, a decode that fails, a lost link; every buffer is
handed back, every frame the device counted is delivered or counted as skipped."""

from __future__ import annotations

import time
from collections import deque
from dataclasses import dataclass

import numpy as np
import pytest

from rig.drivers.aravis import AravisCamera
from rig.drivers.base import (
    CameraDriver,
    DeviceDisconnected,
    DeviceError,
    FrameStatus,
    wrap_frame_id,
)
from rig.drivers.depthai_driver import DepthAICamera
from rig.drivers.streaming import StreamingCamera, int_tuple, parse_options
from rig.drivers.v4l2 import V4L2Camera
from rig.errors import ConfigError

DEADLINE_SLACK_S = 0.5
"""How late a timed-out read may return on 2 loaded cores (it must never return early)."""
DECODE_S = 0.005
"""What the fake's decode takes in the timestamp test: the host time must be taken before it."""


@dataclass(frozen=True)
class FakeOptions:
    image_size: tuple[int, int] = (8, 4)
    n_buffers: int = 4


@dataclass
class Buffer:
    """One raw buffer on the host: ``frame_id`` None when it holds no frame (a GigE frame
    whose leader was lost); ``bad`` when decoding it fails."""

    frame_id: int | None
    status: FrameStatus = FrameStatus.OK
    bad: bool = False


class FakeStream:
    """The device's output queue: buffers already on the host, and whether the link is up."""

    def __init__(self) -> None:
        self.on_host: deque[Buffer] = deque()
        self.requeued: list[Buffer] = []
        self.lost = False


class FakeCamera(StreamingCamera):
    """The smallest driver: 16-bit GigE-style ids; buffers without a frame are counted in
    ``frames_empty``; frames on the host survive a link loss."""

    frame_id_bits = 16
    frame_id_skips_zero = True
    options_type = FakeOptions
    driver_label = "Fake"
    option_converters = {"image_size": int_tuple}
    counter_names = ("frames_delivered", "frames_incomplete", "frames_skipped", "frames_empty")
    frames_survive_link_loss = True

    def __init__(self, name: str = "fake0", device: str = "fake", **options) -> None:
        super().__init__(name, device, options)
        self.device_stream: FakeStream | None = None
        self._opened = False
        self._streaming: FakeStream | None = None
        self.started = 0
        self.decode_s = 0.0
        self.decoded_at_ns: list[int] = []

    # driver life cycle (device calls)
    def open(self) -> None:
        self._opened = True
        self.device_stream = FakeStream()

    def stop(self) -> None:
        self._streaming = None

    def close(self) -> None:
        self.stop()
        self._opened = False

    # the hooks
    def _is_open(self) -> bool:
        return self._opened

    def _link_lost(self) -> bool:
        return self.device_stream is not None and self.device_stream.lost

    def _active_stream(self):
        return self._streaming

    def _open_stream(self) -> None:
        self._streaming = self.device_stream

    def _begin_streaming(self) -> None:
        self.started += 1

    def _wait_for_buffer(self, stream: FakeStream, deadline: float):
        while True:
            if stream.on_host:
                return stream.on_host.popleft()
            if stream.lost:
                raise DeviceDisconnected(self.name, "link lost (fake)")
            left = deadline - time.monotonic()
            if left <= 0:
                return None
            time.sleep(min(left, 0.002))

    def _to_frame(self, buf: Buffer, host_ns: int):
        time.sleep(self.decode_s)
        self.decoded_at_ns.append(time.monotonic_ns())
        if buf.bad:
            raise DeviceError(self.name, "cannot decode (fake)")
        if buf.frame_id is None:
            self._counts["frames_empty"] += 1
            return None
        step = self._ids.update(buf.frame_id)
        w, h = self.options.image_size
        image = np.full((h, w), buf.frame_id % 256, np.uint8)
        return self._frame(buf.frame_id, step, image, device_timestamp_ns=buf.frame_id * 1000,
                           host_ns=host_ns, status=buf.status, fake=True)

    def _requeue(self, stream: FakeStream, buf: Buffer) -> None:
        stream.requeued.append(buf)


class NoDrainCamera(FakeCamera):
    """A driver whose buffers die with the link (V4L2, DepthAI)."""

    frames_survive_link_loss = False


def _started(cls=FakeCamera, **options) -> FakeCamera:
    cam = cls(**options)
    cam.open()
    cam.start()
    return cam


def _push(cam: FakeCamera, *buffers: Buffer) -> None:
    cam.device_stream.on_host.extend(buffers)


def _read_all(cam: FakeCamera, timeout_s: float = 0.02) -> list:
    out = []
    while (frame := cam.read(timeout_s)) is not None:
        out.append(frame)
    return out


# ---------------------------------------------------------------------------- the drivers


@pytest.mark.parametrize("cls", [AravisCamera, V4L2Camera, DepthAICamera])
def test_every_driver_runs_the_shared_loop(cls):
    cam = cls("cam00", "device")  # no vendor library needed before open()
    assert isinstance(cam, StreamingCamera) and isinstance(cam, CameraDriver)
    assert cam.name == "cam00" and cam.image_size == (0, 0) and cam.stats()["frames_delivered"] == 0
    assert repr(cam) == f"{cls.__name__}('cam00', 'device')"
    with pytest.raises(DeviceError, match="read\\(\\) needs an open camera"):
        cam.read(0.0)
    with pytest.raises(ConfigError, match=f"unknown {cls.driver_label} options \\['nope'\\]"):
        cls("cam00", "device", nope=1)


def test_options_are_checked_and_converted():
    cam = FakeCamera(image_size=[16, 8])
    assert cam.options == FakeOptions(image_size=(16, 8))
    with pytest.raises(ConfigError, match="camera 'x': unknown Fake options \\['size'\\]; "
                                          "valid: \\['image_size', 'n_buffers'\\]"):
        parse_options(FakeOptions, "Fake", "x", {"size": 1})


# ------------------------------------------------------------------------------- the loop


def test_frames_come_in_device_order_with_gaps_counted():
    cam = _started()
    sent = [65530, 65531, 65533, 65535, 1, 2, 5]  # wraps 65535 -> 1 (0 skipped)
    _push(cam, *(Buffer(i) for i in sent))
    frames = _read_all(cam)
    assert [f.device_frame_id for f in frames] == sent
    assert [f.extra["frames_skipped"] for f in frames] == [0, 0, 1, 1, 0, 0, 2]
    assert all(list(f.extra)[0] == "frames_skipped" and f.extra["fake"] for f in frames)
    stats = cam.stats()
    span = 65535 - 65530 + 1 + 5  # raw ids 65530 .. 65535, 1 .. 5
    assert stats["frames_delivered"] + stats["frames_skipped"] == span
    assert [b.frame_id for b in cam.device_stream.requeued] == sent


def test_host_timestamp_is_taken_when_the_buffer_arrives():
    cam = _started()
    cam.decode_s = DECODE_S
    _push(cam, Buffer(7))
    t0 = time.monotonic_ns()
    frame = cam.read(1.0)
    t1 = time.monotonic_ns()
    assert t0 <= frame.host_monotonic_ns <= t1
    # before the decode, not after it
    assert cam.decoded_at_ns[0] - frame.host_monotonic_ns >= DECODE_S * 1e9 * 0.9


def test_a_timeout_returns_none_at_the_deadline_and_a_ready_frame_at_once():
    cam = _started()
    t0 = time.monotonic()
    assert cam.read(0.05) is None
    waited = time.monotonic() - t0
    assert 0.05 <= waited < 0.05 + DEADLINE_SLACK_S
    _push(cam, Buffer(3))
    assert cam.read(0.0).device_frame_id == 3  # a zero timeout still takes what is there


def test_buffers_without_a_frame_are_counted_and_do_not_end_the_wait():
    cam = _started()
    _push(cam, Buffer(None), Buffer(None), Buffer(10))
    assert cam.read(1.0).device_frame_id == 10
    _push(cam, Buffer(None))
    t0 = time.monotonic()
    assert cam.read(0.05) is None
    assert time.monotonic() - t0 >= 0.05
    assert cam.stats() == {"frames_delivered": 1, "frames_incomplete": 0, "frames_skipped": 0,
                           "frames_empty": 3}
    assert len(cam.device_stream.requeued) == 4


def test_a_failed_decode_still_hands_the_buffer_back():
    cam = _started()
    bad = Buffer(4, bad=True)
    _push(cam, bad, Buffer(5))
    with pytest.raises(DeviceError, match="cannot decode"):
        cam.read(1.0)
    assert cam.device_stream.requeued == [bad]
    assert cam.read(1.0).device_frame_id == 5
    assert cam.stats()["frames_delivered"] == 1


def test_incomplete_frames_are_delivered_and_counted():
    cam = _started()
    _push(cam, Buffer(1), Buffer(2, FrameStatus.INCOMPLETE), Buffer(3, FrameStatus.TIMEOUT))
    assert [f.status for f in _read_all(cam)] == [FrameStatus.OK, FrameStatus.INCOMPLETE,
                                                 FrameStatus.TIMEOUT]
    assert cam.stats()["frames_incomplete"] == 2


def test_backwards_and_repeated_ids_are_flagged_not_counted_as_gaps():
    cam = _started()
    _push(cam, Buffer(100), Buffer(100), Buffer(99), Buffer(101))
    frames = _read_all(cam)
    assert [f.extra.get("frame_id_repeated", False) for f in frames] == [False, True, False, False]
    assert [f.extra.get("frame_id_backwards", False) for f in frames] == [False, False, True, False]
    assert cam.stats()["frames_skipped"] == 0


def test_a_lost_link_delivers_the_frames_on_the_host_first():
    cam = _started()
    _push(cam, Buffer(1), Buffer(None), Buffer(2))
    cam.device_stream.lost = True
    time.sleep(0.01)
    got = [cam.read(0.0).device_frame_id, cam.read(0.0).device_frame_id]  # past the deadline
    assert got == [1, 2]
    with pytest.raises(DeviceDisconnected, match="link lost"):
        cam.read(0.0)
    assert cam.stats()["frames_empty"] == 1


def test_without_surviving_buffers_a_lost_link_fails_at_once():
    cam = _started(NoDrainCamera)
    _push(cam, Buffer(1))
    cam.device_stream.lost = True
    with pytest.raises(DeviceDisconnected, match="read\\(\\): the link to the device was lost"):
        cam.read(1.0)
    with pytest.raises(DeviceDisconnected, match="start\\(\\)"):
        cam.stop() or cam.start()


def test_start_is_idempotent_and_a_restart_resets_ids_and_counters():
    cam = FakeCamera()
    with pytest.raises(DeviceError, match="start\\(\\) needs an open camera"):
        cam.start()
    cam.open()
    with pytest.raises(DeviceError, match="read\\(\\) before start\\(\\)"):
        cam.read(0.0)
    cam.start()
    _push(cam, Buffer(10), Buffer(12))
    _read_all(cam)
    cam.start()  # still streaming: nothing happens
    assert cam.started == 1 and cam.stats()["frames_skipped"] == 1
    cam.stop()
    cam.start()
    assert cam.started == 2 and cam.stats()["frames_delivered"] == 0
    _push(cam, Buffer(500))  # the device restarted its counter: no gap across the restart
    assert cam.read(1.0).extra["frames_skipped"] == 0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_nothing_is_dropped_silently(seed):
    """A seeded device: frames lost on the way (id gaps), buffers without a frame, damaged
    frames, idle spells and a link loss at the end. Every frame the device counted is
    delivered or counted as skipped, every buffer is handed back exactly once."""
    rng = np.random.default_rng(seed)
    cam = _started()
    n_sent, first = 400, 65400  # across the 16-bit wrap
    n_lost = n_empty = n_damaged = 0
    delivered = []
    for k in range(n_sent):
        fate = ("ok" if k in (0, n_sent - 1) else  # the span is known: first to last sent
                rng.choice(["ok", "lost", "empty", "damaged"], p=[0.8, 0.08, 0.06, 0.06]))
        if fate == "lost":
            n_lost += 1
        elif fate == "empty":
            n_empty += 1
            _push(cam, Buffer(None))
        else:
            n_damaged += fate == "damaged"
            status = FrameStatus.INCOMPLETE if fate == "damaged" else FrameStatus.OK
            _push(cam, Buffer(wrap_frame_id(first + k, 16, True), status))
        if rng.random() < 0.05:  # the reader catches up and finds nothing for a while
            while cam.device_stream.on_host:  # (an empty buffer at the deadline ends a read)
                if (frame := cam.read(0.0)) is not None:
                    delivered.append(frame)
            assert cam.read(0.001) is None
    cam.device_stream.lost = True
    with pytest.raises(DeviceDisconnected):
        while True:
            if (frame := cam.read(0.0)) is not None:
                delivered.append(frame)
    stats = cam.stats()
    assert n_lost > 0 and n_empty > 0 and n_damaged > 0
    assert stats["frames_delivered"] == len(delivered) == n_sent - n_lost - n_empty
    assert stats["frames_skipped"] == n_lost + n_empty  # a frame without its id is a gap too
    assert stats["frames_delivered"] + stats["frames_skipped"] == n_sent
    assert stats["frames_empty"] == n_empty
    assert stats["frames_incomplete"] == n_damaged
    assert stats["frames_skipped"] == sum(f.extra["frames_skipped"] for f in delivered)
    assert len(cam.device_stream.requeued) == n_sent - n_lost
