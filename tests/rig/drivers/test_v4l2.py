"""V4L2Camera through linuxpy's real MMAP streaming loop, against a fake at the ioctl boundary
(tests/rig/drivers/fake_v4l2.py): only ``fcntl.ioctl`` is replaced; the buffers are a real
memfd that linuxpy mmaps. The fake's log of which sequence numbers it captured or lost is the
ground truth for the gap checks. A hardware tier runs against /dev/video* where present."""

from __future__ import annotations

import glob
import sys
import time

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

pytest.importorskip("linuxpy", reason="linuxpy not installed: pip install linuxpy (extra v4l2)")

from rig.drivers.v4l2 import V4L2Camera  # noqa: E402
from tests.rig.drivers.fake_v4l2 import (  # noqa: E402
    CID_EXPOSURE_ABSOLUTE,
    CID_EXPOSURE_AUTO,
    CID_GAIN,
    FakeV4L2,
    FakeV4L2Device,
    pattern,
)

FREE_RUN_200 = CameraSettings(trigger_source="free-run", frame_rate_hz=200.0)
TIMESTAMP_QUANTUM_NS = 1000
"""V4L2 buffer timestamps are a timeval: microseconds."""


@pytest.fixture
def fake(monkeypatch):
    f = FakeV4L2()
    f.install(monkeypatch)
    yield f
    f.close()


def _camera(fake, name="cam00", size=(96, 64), device_kw=None, **options):
    """A V4L2Camera on a new fake device at 200 fps. 32 buffers by default: a reader may stall
    0.16 s (2 loaded cores) before the driver loses a frame for want of a buffer."""
    options.setdefault("n_buffers", 32)
    dev = fake.add(FakeV4L2Device(fps=200.0, **(device_kw or {})))
    cam = V4L2Camera(name, dev.path, image_size=size, **options)
    return cam, dev


def _read(cam, n, timeout_s=1.0, delay_s=0.0):
    frames = []
    for _ in range(n):
        f = cam.read(timeout_s)
        assert f is not None, f"no frame within {timeout_s} s"
        frames.append(f)
        if delay_s:
            time.sleep(delay_s)
    return frames


def test_streams_every_frame_through_the_real_mmap_loop(fake):
    # 32 buffers at 100 fps: the reader may stall 0.3 s (2 loaded cores) before a frame drops
    cam, dev = _camera(fake, size=(320, 240), n_buffers=32)
    assert isinstance(cam, CameraDriver)
    with cam:
        cam.configure(CameraSettings(pixel_format="Mono8", trigger_source="free-run",
                                     frame_rate_hz=100.0))
        assert cam.image_size == (320, 240) and cam.pixel_format == "Mono8"
        cam.start()
        t0 = time.monotonic()
        frames = _read(cam, 100)
        fps = 100 / (time.monotonic() - t0)
        cam.stop()
    ids = [f.device_frame_id for f in frames]
    assert ids == dev.delivered[:100] == list(range(100)), dev.lost_no_buffer
    for f in frames:  # the bytes the fake wrote into the memfd, read back through linuxpy's mmap
        np.testing.assert_array_equal(f.image, pattern(f.device_frame_id, 320, 240, "GREY"))
        assert f.status is FrameStatus.OK and f.extra["frames_skipped"] == 0
        assert f.extra["timestamp_clock"] == "monotonic"
        assert f.extra["timestamp_source"] == "start-of-exposure"
        assert f.device_timestamp_ns <= f.host_monotonic_ns  # same clock: exposure, then host
    steps = np.diff([f.device_timestamp_ns for f in frames])
    assert np.all(np.abs(steps - dev.period_ns) <= TIMESTAMP_QUANTUM_NS)
    # linuxpy's own streaming path ran: buffers requested, queried, mmapped, queued, streamed
    calls = dev.calls
    assert calls.count("QUERYBUF") == 32 and "STREAMON" in calls and "STREAMOFF" in calls
    assert calls.index("REQBUFS") < calls.index("QBUF") < calls.index("STREAMON")
    assert calls.count("DQBUF") >= 100
    assert fps > 50  # the fake runs at 100 fps; slack for 2 loaded cores


def test_injected_sequence_gaps_are_reported(fake):
    cam, dev = _camera(fake, device_kw={"drop_sequences": {5, 6, 20}, "error_sequences": {9}})
    with cam:
        cam.configure(FREE_RUN_200)
        cam.start()
        frames = _read(cam, 27)
        stats = cam.stats()
    assert dev.lost_no_buffer == [], "the reader stalled: rerun on a less loaded machine"
    by_id = {f.device_frame_id: f for f in frames}
    assert sorted(by_id) == [i for i in range(30) if i not in (5, 6, 20)]
    assert by_id[7].extra["frames_skipped"] == 2 and by_id[21].extra["frames_skipped"] == 1
    assert sum(f.extra["frames_skipped"] for f in frames) == 3 == stats["frames_skipped"]
    assert dev.lost_injected == [5, 6, 20] and dev.lost_no_buffer == []
    assert by_id[9].status is FrameStatus.INCOMPLETE and stats["frames_incomplete"] == 1
    assert all(f.status is FrameStatus.OK for i, f in by_id.items() if i != 9)


def test_slow_reader_gaps_equal_the_frames_the_driver_dropped(fake):
    # 2 buffers at 200 fps and a reader taking 12 ms per frame: the driver runs out of buffers
    cam, dev = _camera(fake, n_buffers=2)
    with cam:
        cam.configure(FREE_RUN_200)
        cam.start()
        frames = _read(cam, 40, delay_s=0.012)
        stats = cam.stats()
    ids = [f.device_frame_id for f in frames]
    first, last = ids[0], ids[-1]
    lost = [s for s in dev.lost_no_buffer if first < s < last]  # ground truth from the fake
    assert len(lost) > 10
    assert sorted(set(range(first, last + 1)) - set(ids)) == lost
    assert stats["frames_skipped"] == len(lost) == sum(f.extra["frames_skipped"] for f in frames)
    for f in frames:
        np.testing.assert_array_equal(f.image, pattern(f.device_frame_id, 96, 64, "GREY"))


def test_sequence_wraps_at_32_bits(fake):
    cam, dev = _camera(fake, device_kw={"first_sequence": 2**32 - 5})
    assert (cam.frame_id_bits, cam.frame_id_skips_zero) == (32, False)
    with cam:
        cam.configure(FREE_RUN_200)
        cam.start()
        frames = _read(cam, 10)
    ids = [f.device_frame_id for f in frames]
    assert ids == [2**32 - 5 + k for k in range(5)] + list(range(5))
    assert all(f.extra["frames_skipped"] == 0 for f in frames)
    unwrapped = FrameIdUnwrapper(32, False).unwrap(ids)
    np.testing.assert_array_equal(np.diff(unwrapped), 1)


def test_settings_reach_the_driver_controls(fake):
    cam, dev = _camera(fake, gain_units_per_db=10.0)
    with cam:
        cam.configure(CameraSettings(exposure_us=5000.0, gain_db=3.0, trigger_source="free-run",
                                     frame_rate_hz=60.0))
        assert dev.controls[CID_EXPOSURE_AUTO].value == 1  # manual
        assert dev.controls[CID_EXPOSURE_ABSOLUTE].value == 50  # 100 us units
        assert dev.controls[CID_GAIN].value == 30
        assert cam.settings.exposure_us == 5000.0 and cam.settings.gain_db == 3.0
        # the driver rounds the interval to whole microseconds: 16667 us
        assert dev.period_ns == 16_667_000
        assert cam.settings.frame_rate_hz == pytest.approx(1e9 / 16_667_000, rel=1e-9)
        with pytest.raises(ConfigError, match="outside the driver's range 1 .. 10000"):
            cam.configure(CameraSettings(exposure_us=2e6, trigger_source="free-run",
                                         frame_rate_hz=60.0))
    cam2, _ = _camera(fake, name="cam01")
    with cam2, pytest.raises(ConfigError, match="gain_units_per_db"):
        cam2.configure(CameraSettings(gain_db=1.0, trigger_source="free-run",
                                      frame_rate_hz=30.0))


@pytest.mark.parametrize("settings, options, check", [
    (CameraSettings(pixel_format="Mono16"), {}, "Y16 "),
    (CameraSettings(pixel_format="RGB8"), {}, "RGB3"),
    (CameraSettings(pixel_format="BayerRG8"), {}, "RGGB"),
    (CameraSettings(), {"fourcc": "YUYV"}, "YUYV"),
    (CameraSettings(pixel_format="YUV422_8"), {}, "YUYV"),
], ids=["Y16", "RGB3", "RGGB", "YUYV", "YUV422_8"])
def test_pixel_formats(fake, settings, options, check):
    settings.trigger_source, settings.frame_rate_hz = "free-run", 200.0
    cam, _ = _camera(fake, **options)
    with cam:
        cam.configure(settings)
        assert cam.fourcc == check
        cam.start()
        (frame,) = _read(cam, 1)
    want = pattern(frame.device_frame_id, 96, 64, check)
    if check == "YUYV":  # delivered as it arrives: packed 4:2:2, (H, W, 2)
        assert cam.pixel_format == "YUV422_8"
        want = want.reshape(64, 96, 2)
    assert frame.image.dtype == want.dtype and frame.image.shape == want.shape
    np.testing.assert_array_equal(frame.image, want)


def test_mjpg_is_decoded_and_says_so(fake):
    """A webcam's MJPG: decoded by FFmpeg to YUV422_8 (the JPEG's luma, limited range), the
    camera telling the recorder its frames came compressed (``delivered_codec``, recorded in
    camera.json for the keyer's coding error). Checked against libjpeg's decode (OpenCV): the
    luma of its RGB by the JFIF equation within 2 codes, and a corrupt JPEG is a
    size-mismatch frame."""
    import cv2

    from rig.drivers.v4l2 import mjpeg_to_yuv422

    cam, _ = _camera(fake, fourcc="MJPG")
    with cam:
        cam.configure(CameraSettings(trigger_source="free-run", frame_rate_hz=200.0))
        assert (cam.fourcc, cam.pixel_format, cam.delivered_codec) == (
            "MJPG", "YUV422_8", "mjpeg")
        cam.start()
        (frame,) = _read(cam, 1)
    assert frame.image.shape == (64, 96, 2) and frame.image.dtype == np.uint8
    jpeg = pattern(frame.device_frame_id, 96, 64, "MJPG")
    rgb = cv2.imdecode(jpeg, cv2.IMREAD_COLOR)[..., ::-1].astype(float)
    y_full = rgb @ np.array([0.299, 0.587, 0.114])  # JFIF: full range
    y_limited = 16.0 + y_full * 219.0 / 255.0
    assert np.abs(frame.image[..., 0] - y_limited).max() <= 2.0
    assert mjpeg_to_yuv422(b"\xff\xd8 not a jpeg") is None
    cam2, _ = _camera(fake, name="cam01", fourcc="YUYV")
    with cam2:
        cam2.configure(CameraSettings(trigger_source="free-run", frame_rate_hz=200.0))
        assert cam2.delivered_codec is None


def test_refusals_name_the_fix(fake):
    cam, _ = _camera(fake)
    with cam:
        with pytest.raises(ConfigError, match="'GRBG' not offered.*GREY"):
            cam.configure(CameraSettings(pixel_format="BayerGR8", trigger_source="free-run",
                                         frame_rate_hz=30.0))
        with pytest.raises(ConfigError, match="no software trigger"):
            cam.configure(CameraSettings(trigger_source="software"))
        with pytest.raises(ConfigError, match="externally_triggered=True"):
            cam.configure(CameraSettings(trigger_source="line", trigger_line="Line0"))
        with pytest.raises(DeviceError, match="before start"):
            cam.read(0.1)
        with pytest.raises(DeviceError, match="no software trigger"):
            cam.trigger_software()
    with pytest.raises(DeviceNotFound, match="/dev/video-none does not exist"):
        V4L2Camera("cam09", "/dev/video-none").open()
    with pytest.raises(ConfigError, match="n_bufers"):
        V4L2Camera("cam09", "/dev/video0", n_bufers=3)


def test_externally_triggered_camera_streams(fake):
    cam, _ = _camera(fake, externally_triggered=True)
    with cam:
        cam.configure(CameraSettings(trigger_source="line", trigger_line="Line0"))
        assert cam.settings.trigger_source == "line" and cam.settings.frame_rate_hz is None
        cam.start()
        assert cam.read(1.0) is not None


def test_unplug_raises_disconnected(fake):
    cam, dev = _camera(fake)
    cam.open()
    cam.configure(FREE_RUN_200)
    cam.start()
    _read(cam, 5)
    dev.unplug()
    with pytest.raises(DeviceDisconnected, match="No such device"):
        cam.read(1.0)
    assert not cam.is_connected
    cam.close()  # no error: the buffers are unmapped without STREAMOFF
    with pytest.raises(DeviceError, match="call open"):
        cam.read(0.1)


def test_read_times_out_without_frames(fake):
    cam, dev = _camera(fake)
    with cam:
        cam.configure(CameraSettings(trigger_source="free-run", frame_rate_hz=2.0))
        cam.start()
        t0 = time.monotonic()
        assert cam.read(0.1) is None  # the first frame is due after 0.5 s
        assert 0.09 < time.monotonic() - t0 < 0.4


def test_missing_linuxpy_names_the_install(monkeypatch):
    for mod in ("linuxpy", "linuxpy.video", "linuxpy.video.device"):
        monkeypatch.setitem(sys.modules, mod, None)
    with pytest.raises(DeviceError, match="pip install linuxpy"):
        V4L2Camera("cam00", "/dev/video0").open()


@pytest.mark.hardware
def test_real_v4l2_device_streams():
    nodes = sorted(glob.glob("/dev/video*"))
    if not nodes:
        pytest.skip("no /dev/video* device on this machine")
    errors = []
    for node in nodes:  # the first node that is a streaming capture device
        cam = V4L2Camera("hw", node)
        try:
            cam.open()
        except DeviceError as err:
            errors.append(str(err))
            continue
        with cam:
            cam.configure(CameraSettings(trigger_source="free-run", frame_rate_hz=30.0))
            cam.start()
            frames = _read(cam, 10, timeout_s=3.0)
        ids = FrameIdUnwrapper(32, False).unwrap([f.device_frame_id for f in frames])
        assert np.all(np.diff(ids) >= 1)
        ts = np.array([f.device_timestamp_ns for f in frames])
        assert np.all(np.diff(ts) > 0)
        if frames[0].extra["timestamp_clock"] == "monotonic":  # same clock as the host
            assert abs(frames[-1].host_monotonic_ns - ts[-1]) < 1e9
        return
    pytest.skip(f"no streaming capture device among {nodes}: {errors}")
