"""The real pyusb trigger-box driver against the simulated box on a simulated USB bus.

Pulse timestamps are compared with the simulated box's ground truth (``device.pulses``) and
with the schedule of docs/trigger-box-protocol.md; only pulse *counts* depend on wall-clock
time, and those get a margin for the time the requests themselves take.
"""

from __future__ import annotations

import errno
import struct
import time

import numpy as np
import pytest
import usb.core
import usb.util

from rig.drivers.base import (
    DeviceDisconnected,
    DeviceError,
    DeviceNotFound,
    DeviceTimeout,
    TriggerBox,
)
from rig.drivers.simulated.usb_triggerbox import (
    SimTriggerBoxConfig,
    SimTriggerBoxDevice,
    SimUsbBackend,
)
from rig.drivers.triggerbox_usb import PRODUCT_ID, VENDOR_ID, UsbTriggerBox

RATE_HZ = 200.0
PERIOD_NS = 5_000_000
JITTER_NS = 20_000.0
#: Pulse-count margin: START and STOP each take up to ~1 ms, a loaded machine more.
COUNT_MARGIN = 3
#: Clock slopes are exact up to 1 ns rounding per timestamp: < 0.01 ppm over 0.4 s.
SLOPE_TOL = 0.01e-6


def make_box(serial="TB0001", seed=0, **kw) -> SimTriggerBoxDevice:
    return SimTriggerBoxDevice(SimTriggerBoxConfig(serial=serial, **kw),
                               rng=np.random.default_rng(seed))


@pytest.fixture
def boxes():
    made: list[SimTriggerBoxDevice] = []

    def factory(*serials, **kw):
        devs = [make_box(s, seed=i, **kw) for i, s in enumerate(serials)]
        made.extend(devs)
        return devs, SimUsbBackend(devs)
    yield factory
    for dev in made:
        dev.shutdown()


def test_raw_pyusb_sees_descriptors_and_strings(boxes):
    (dev,), backend = boxes("TB0001", firmware_version=(1, 2, 3))
    found = list(usb.core.find(find_all=True, idVendor=VENDOR_ID, idProduct=PRODUCT_ID,
                               backend=backend))
    assert len(found) == 1
    d = found[0]
    assert (d.bcdUSB, d.bcdDevice, d.bNumConfigurations) == (0x0200, 0x0102, 1)
    assert d.langids == (0x0409,)
    assert usb.util.get_string(d, d.iSerialNumber) == "TB0001"
    assert usb.util.get_string(d, d.iProduct) == "Studio Trigger Box"
    cfg = d.get_active_configuration()
    intf = cfg[(0, 0)]
    assert intf.bInterfaceClass == 0xFF
    (ep,) = intf.endpoints()
    assert (ep.bEndpointAddress, ep.bmAttributes, ep.wMaxPacketSize) == (0x81, 0x02, 64)
    # the wire form of the device descriptor matches the attributes pyusb copied
    raw = usb.control.get_descriptor(d, 18, usb.util.DESC_TYPE_DEVICE, 0)
    assert struct.unpack("<HH", bytes(raw[8:12])) == (VENDOR_ID, PRODUCT_ID)
    usb.util.dispose_resources(d)


def test_unknown_request_stalls(boxes):
    (dev,), backend = boxes("TB0001")
    d = usb.core.find(idVendor=VENDOR_ID, idProduct=PRODUCT_ID, backend=backend)
    with pytest.raises(usb.core.USBError) as err:
        d.ctrl_transfer(0xC0, 0x7F, 0, 0, 8)
    assert err.value.errno == errno.EPIPE
    with pytest.raises(usb.core.USBError):  # known request, non-zero wIndex
        d.ctrl_transfer(0xC0, 0x03, 0, 1, 8)
    usb.util.dispose_resources(d)
    with UsbTriggerBox(backend=backend) as box:
        with pytest.raises(DeviceError, match=r"TB0001.*vendor request 0x7f \(USB STALL\)"):
            box._control_in(0x7F, 8)
        with pytest.raises(DeviceError, match=r"SET_RATE \(USB STALL\): the rate must be 0.1"):
            box.set_rate(0.01)


def test_find_by_serial_among_two(boxes):
    devs, backend = boxes("TB0001", "TB0002")
    with UsbTriggerBox("TB0002", backend) as box:
        assert box.serial == "TB0002" and box.name == "trigger box TB0002"
        assert box.manufacturer == "Studio Suite"
        assert box.firmware_version == (1, 0, 0) and box.protocol_version == (1, 0)
        assert box.n_outputs == 4 and box.is_connected
        assert isinstance(box, TriggerBox)
        box.set_rate(100)
        assert box.status()["rate_mhz"] == 100_000
    with UsbTriggerBox("TB0001", backend) as other:
        assert other.rate_hz is None  # the first box was not touched


def test_two_boxes_need_a_serial(boxes):
    _, backend = boxes("TB0001", "TB0002")
    with pytest.raises(DeviceError, match=r"2 trigger boxes.*TB0001, TB0002.*serial="):
        UsbTriggerBox(backend=backend).open()


def test_not_found_lists_what_is_there(boxes):
    _, backend = boxes("TB0001")
    with pytest.raises(DeviceNotFound, match=r"'TB9999'.*boxes present: TB0001"):
        UsbTriggerBox("TB9999", backend).open()
    with pytest.raises(DeviceNotFound, match="none present"):
        UsbTriggerBox(backend=SimUsbBackend()).open()


def test_pulses_follow_the_rate(boxes):
    drift_ppm = 50.0
    (dev,), backend = boxes("TB0001", jitter_ns=JITTER_NS, clock_drift_ppm=drift_ppm)
    with UsbTriggerBox(backend=backend) as box:
        box.set_rate(RATE_HZ)
        h0 = time.monotonic_ns()
        c0 = box.clock_ns()
        h1 = time.monotonic_ns()
        assert dev.clock_ns(h0) <= c0 <= dev.clock_ns(h1)
        t_a = time.monotonic_ns()
        box.start()
        t_b = time.monotonic_ns()
        time.sleep(0.4)
        t_c = time.monotonic_ns()
        box.stop()
        t_d = time.monotonic_ns()
        count = box.pulse_count()
        pulses = box.pulse_timestamps()
        assert box.lost_records == 0
    assert [i for i, _ in pulses] == list(range(count))
    assert [(p.index, p.box_timestamp_ns) for p in dev.pulses] == pulses
    rate = RATE_HZ * (1 + drift_ppm * 1e-6)
    assert (t_c - t_b) * 1e-9 * rate - COUNT_MARGIN <= count <= (t_d - t_a) * 1e-9 * rate + 1
    ts = np.array([t for _, t in pulses], dtype=np.int64)
    ideal = np.arange(count, dtype=np.int64) * PERIOD_NS
    t0 = int(np.median(ts - ideal))
    residual = (ts - ideal - t0).astype(np.float64)
    # sample std of ~80 normal draws is within 30 % of sigma with > 99.9 % probability
    assert 0.7 * JITTER_NS < residual.std() < 1.3 * JITTER_NS
    assert np.abs(residual).max() <= PERIOD_NS / 4 + JITTER_NS  # edges clipped to P/4
    # the box clock runs fast by drift_ppm against true (host) time
    host = np.array([p.host_monotonic_ns for p in dev.pulses], dtype=np.int64)
    slope = np.polyfit((host - host[0]).astype(np.float64), (ts - ts[0]).astype(np.float64), 1)[0]
    assert abs(slope - (1 + drift_ppm * 1e-6)) < SLOPE_TOL


def test_same_seed_same_jitter(boxes):
    runs = []
    for _ in range(2):
        (dev,), backend = boxes("TB0001", jitter_ns=JITTER_NS)  # each call: seed 0
        with UsbTriggerBox(backend=backend) as box:
            box.set_rate(1000)
            box.start()
            time.sleep(0.05)
            box.stop()
            ts = np.array([t for _, t in box.pulse_timestamps()[:40]])
        runs.append(ts - ts[0])
    np.testing.assert_array_equal(runs[0], runs[1])


def test_rate_change_while_running_is_refused(boxes):
    _, backend = boxes("TB0001")
    with UsbTriggerBox(backend=backend) as box:
        with pytest.raises(DeviceError, match=r"START.*a rate set"):
            box.start()
        box.set_rate(500)
        box.start()
        with pytest.raises(DeviceError, match=r"SET_RATE \(USB STALL\).*stopped"):
            box.set_rate(50)
        with pytest.raises(DeviceError, match="already started"):
            box.start()
        box.stop()
        box.set_rate(50)
        assert box.rate_hz == 50.0


def test_output_mask_selects_camera_groups(boxes):
    (dev,), backend = boxes("TB0001")
    seen: dict[int, list[int]] = {0: [], 2: []}
    dev.subscribe(lambda p: seen[0].append(p.index), output=0)
    dev.subscribe(lambda p: seen[2].append(p.index), output=2)
    with UsbTriggerBox(backend=backend) as box:
        box.set_rate(500)
        box.set_output_mask(0b0001)
        box.start()
        time.sleep(0.05)
        box.stop()
        assert seen[0] == [i for i, _ in box.pulse_timestamps()] and len(seen[0]) > 10
        assert seen[2] == []
        with pytest.raises(DeviceError, match="SET_OUTPUT_MASK"):
            box.set_output_mask(0b10000)  # the box has 4 outputs


def test_fifo_overflow_drops_new_records(boxes):
    (dev,), backend = boxes("TB0001", fifo_records=8)
    d = usb.core.find(idVendor=VENDOR_ID, idProduct=PRODUCT_ID, backend=backend)
    d.ctrl_transfer(0x40, 0x10, 0, 0, struct.pack("<I", 1_000_000))  # 1 kHz
    d.ctrl_transfer(0x40, 0x20, 0, 0)
    time.sleep(0.03)
    d.ctrl_transfer(0x40, 0x21, 0, 0)
    count = struct.unpack("<Q", bytes(d.ctrl_transfer(0xC0, 0x03, 0, 0, 8)))[0]
    status = struct.unpack("<BBHIIIII", bytes(d.ctrl_transfer(0xC0, 0x02, 0, 0, 24)))
    data = bytes(d.read(0x81, 1024, timeout=100))
    records = list(struct.iter_unpack("<QQ", data))
    assert [i for i, _ in records] == list(range(8))
    assert count > 8 and status[6] == count - 8  # FIFO dropped counter
    with pytest.raises(usb.core.USBTimeoutError):
        d.read(0x81, 1024, timeout=10)  # drained: the endpoint NAKs
    usb.util.dispose_resources(d)


def test_timeout_unplug_and_busy_become_device_errors(boxes):
    (dev,), backend = boxes("TB0001")
    box = UsbTriggerBox(backend=backend, timeout_ms=20)
    box.open()
    with pytest.raises(DeviceError, match="in use by another program"):
        UsbTriggerBox(backend=backend).open()
    dev.unresponsive = True
    with pytest.raises(DeviceTimeout, match=r"TB0001: GET_PULSE_COUNT timed out after 20 ms"):
        box.pulse_count()
    dev.unresponsive = False
    box.set_rate(500)
    box.start()
    time.sleep(0.02)
    dev.unplug()
    time.sleep(0.15)  # the reader thread notices
    assert not box.is_connected
    with pytest.raises(DeviceDisconnected, match="TB0001"):
        box.pulse_timestamps()
    with pytest.raises(DeviceDisconnected):
        box.pulse_count()
    box.close()
    dev.replug()
    with UsbTriggerBox(backend=backend) as again:
        assert again.pulse_count() == 0 and again.rate_hz is None
