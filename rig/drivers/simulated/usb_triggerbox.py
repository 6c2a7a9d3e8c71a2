"""A simulated USB trigger box and a pyusb backend that plugs it in.

:class:`SimTriggerBoxDevice` is the box's firmware: it answers the control requests of
docs/trigger-box-protocol.md, fires pulses in real time on a background thread (box clock with
drift and seeded edge jitter) and tells its subscribers (the simulated cameras) about every
pulse. :class:`SimUsbBackend` is a ``usb.backend.IBackend`` that exposes such devices to pyusb,
so :class:`rig.drivers.triggerbox_usb.UsbTriggerBox` runs its real pyusb code path end to end.

Timing is deterministic even when the thread runs late: pulse ``i`` fires at
``t0 + floor(i * 1e12 / rate_mhz) + jitter_i`` ns of box clock, and a late thread reports and
notifies the scheduled time, as hardware whose timer fired on time would.
"""

from __future__ import annotations

import array
import collections
import errno
import struct
import threading
import time
from collections.abc import Callable, Iterator, Sequence
from dataclasses import dataclass, field

import numpy as np
import usb.backend
import usb.core

from rig.drivers import triggerbox_usb as proto
from rig.errors import ConfigError

LANGID_EN_US = 0x0409
STRING_MANUFACTURER, STRING_PRODUCT, STRING_SERIAL = 1, 2, 3


@dataclass(frozen=True)
class SimTriggerBoxConfig:
    """One simulated box."""

    serial: str = "TB-SIM-0001"
    """USB serial string (string descriptor 3)."""
    n_outputs: int = 4
    """Output lines, one per camera group."""
    clock_offset_ns: int = 0
    """Box clock at power-up (construction); real boxes start at 0."""
    clock_drift_ppm: float = 0.0
    """Box oscillator error: box ns = (1 + drift * 1e-6) * host ns."""
    jitter_ns: float = 0.0
    """Standard deviation of each edge around its schedule (clipped to a quarter period)."""
    fifo_records: int = 4096
    """Pulse records the bulk endpoint buffers before dropping new ones."""
    firmware_version: tuple[int, int, int] = (1, 0, 0)
    manufacturer: str = "Studio Suite"
    product: str = "Studio Trigger Box"


@dataclass(frozen=True)
class TriggerPulse:
    """What a subscriber learns about one pulse."""

    index: int
    """Pulse index since START."""
    box_timestamp_ns: int
    """Rising edge in the box clock (what the pulse record reports)."""
    host_monotonic_ns: int
    """The same instant in ``time.monotonic_ns()`` time (the simulation's true time)."""


class UsbStall(Exception):
    """The firmware stalls endpoint 0 (the backend turns this into libusb's pipe error)."""


@dataclass
class _Run:
    t0_box_ns: int
    rate_mhz: int
    stop_host_ns: int | None = None
    thread: threading.Thread | None = None


@dataclass
class _Subscriber:
    callback: Callable[[TriggerPulse], None]
    output: int


class SimTriggerBoxDevice:
    """The box's firmware and pulse generator. ``rng`` draws the edge jitter."""

    def __init__(self, config: SimTriggerBoxConfig | None = None, *,
                 rng: np.random.Generator) -> None:
        self.config = cfg = config or SimTriggerBoxConfig()
        if not 1 <= cfg.n_outputs <= 16:
            raise ConfigError(f"n_outputs must be 1..16, got {cfg.n_outputs}")
        self._rng = rng
        self._host_boot_ns = time.monotonic_ns()
        self._cond = threading.Condition()
        self._rate_mhz = 0
        self._pulse_width_us = 100
        self._output_mask = (1 << cfg.n_outputs) - 1
        self._count = 0
        self._fifo: collections.deque[bytes] = collections.deque()
        self._fifo_dropped = 0
        self._run: _Run | None = None
        self._subscribers: list[_Subscriber] = []
        self.plugged = True
        """False after :meth:`unplug`: every USB request fails with 'no such device'."""
        self.unresponsive = False
        """True makes control requests time out (a hung firmware)."""
        self.claimed_by: object | None = None
        """Handle holding interface 0 (managed by :class:`SimUsbBackend`)."""
        self.pulses: list[TriggerPulse] = []
        """Ground truth: every pulse fired since the last START."""

    @property
    def serial(self) -> str:
        return self.config.serial

    @property
    def running(self) -> bool:
        return self._run is not None

    # -------------------------------------------------------------------------- clocks
    def clock_ns(self, host_ns: int | None = None) -> int:
        """Box clock at host monotonic time ``host_ns`` (now by default)."""
        host = time.monotonic_ns() if host_ns is None else host_ns
        rate = 1.0 + self.config.clock_drift_ppm * 1e-6
        return self.config.clock_offset_ns + round((host - self._host_boot_ns) * rate)

    def host_ns_from_box(self, box_ns: int) -> int:
        rate = 1.0 + self.config.clock_drift_ppm * 1e-6
        return self._host_boot_ns + round((box_ns - self.config.clock_offset_ns) / rate)

    # ----------------------------------------------------------------------- subscribers
    def subscribe(self, callback: Callable[[TriggerPulse], None],
                  output: int = 0) -> Callable[[], None]:
        """Call ``callback(pulse)`` on the pulse thread for every pulse on ``output``; keep it
        short (queue work, do not render). Returns a function that unsubscribes."""
        if not 0 <= output < self.config.n_outputs:
            raise ConfigError(f"{self.serial}: output {output} does not exist "
                              f"(0..{self.config.n_outputs - 1})")
        sub = _Subscriber(callback, output)
        with self._cond:
            self._subscribers.append(sub)

        def unsubscribe() -> None:
            with self._cond:
                if sub in self._subscribers:
                    self._subscribers.remove(sub)
        return unsubscribe

    # ---------------------------------------------------------------------- plug state
    def unplug(self) -> None:
        """Pull the cable: the pulse train stops, USB requests fail, state resets on replug."""
        self._stop_run()
        with self._cond:
            self.plugged = False
            self.claimed_by = None
            self._cond.notify_all()

    def replug(self) -> None:
        with self._cond:
            self.plugged = True
            self._rate_mhz, self._count, self._fifo_dropped = 0, 0, 0
            self._fifo.clear()

    def shutdown(self) -> None:
        """Stop the pulse thread (test teardown)."""
        self._stop_run()

    # ------------------------------------------------------------------- pulse generation
    def _start_run(self, lead_ms: int) -> None:
        with self._cond:
            if self._run is not None or not self._rate_mhz or lead_ms > proto.LEAD_MAX_MS:
                raise UsbStall
            if 2 * self._pulse_width_us * self._rate_mhz > 10**9:  # width > period / 2
                raise UsbStall
            run = _Run(self.clock_ns() + lead_ms * 1_000_000, self._rate_mhz)
            self._count, self._fifo_dropped = 0, 0
            self._fifo.clear()
            self.pulses = []
            run.thread = threading.Thread(target=self._pulse_loop, args=(run,), daemon=True,
                                          name=f"{self.serial} pulses")
            self._run = run
        run.thread.start()

    def _stop_run(self) -> None:
        with self._cond:
            run = self._run
            if run is None:
                return
            run.stop_host_ns = time.monotonic_ns()
            self._cond.notify_all()
        if run.thread is not None and run.thread is not threading.current_thread():
            run.thread.join()
        with self._cond:
            if self._run is run:
                self._run = None

    def _pulse_loop(self, run: _Run) -> None:
        period_ns = 10**12 / run.rate_mhz
        max_jitter = period_ns / 4.0
        i = 0
        while True:
            ideal = run.t0_box_ns + (i * 10**12) // run.rate_mhz
            jitter = 0
            if self.config.jitter_ns > 0:
                jitter = round(float(np.clip(self._rng.normal(0.0, self.config.jitter_ns),
                                             -max_jitter, max_jitter)))
            edge_box = ideal + jitter
            edge_host = self.host_ns_from_box(edge_box)
            with self._cond:
                while True:
                    if run.stop_host_ns is not None and edge_host > run.stop_host_ns:
                        return
                    wait_ns = edge_host - time.monotonic_ns()
                    if wait_ns <= 0:
                        break
                    self._cond.wait(wait_ns / 1e9)
                pulse = TriggerPulse(i, edge_box, edge_host)
                self._count = i + 1
                self.pulses.append(pulse)
                if len(self._fifo) < self.config.fifo_records:
                    self._fifo.append(proto.RECORD.pack(i, edge_box))
                else:
                    self._fifo_dropped += 1
                self._cond.notify_all()
                subscribers = [s for s in self._subscribers if self._output_mask >> s.output & 1]
            for sub in subscribers:
                sub.callback(pulse)
            i += 1

    def read_records(self, max_bytes: int, timeout_s: float | None) -> bytes | None:
        """Bulk IN: whole pulse records, up to ``max_bytes``; ``None`` on timeout (NAK)."""
        deadline = None if timeout_s is None else time.monotonic() + timeout_s
        with self._cond:
            while not self._fifo:
                if not self.plugged:
                    raise ConnectionError
                remaining = None if deadline is None else deadline - time.monotonic()
                if remaining is not None and remaining <= 0:
                    return None
                self._cond.wait(0.1 if remaining is None else min(remaining, 0.1))
            n = min(len(self._fifo), max_bytes // proto.RECORD.size)
            return b"".join(self._fifo.popleft() for _ in range(n))

    # ---------------------------------------------------------------------- firmware
    def control_in(self, bm_request_type: int, request: int, value: int, index: int,
                   length: int) -> bytes:
        """Answer an IN control request (standard GET_DESCRIPTOR or vendor); may stall."""
        kind = bm_request_type & 0x60
        if kind == 0x00 and request == 0x06:
            return self._descriptor(value >> 8, value & 0xFF, index)[:length]
        if bm_request_type != proto.REQ_IN or index != 0:
            raise UsbStall
        reply = self._vendor_in(request)
        if length < len(reply):
            raise UsbStall
        return reply

    def _vendor_in(self, request: int) -> bytes:
        cfg = self.config
        with self._cond:
            if request == proto.GET_VERSION:
                return proto.VERSION.pack(proto.PROTOCOL_MAJOR, proto.PROTOCOL_MINOR,
                                          *cfg.firmware_version, cfg.n_outputs, 0)
            if request == proto.GET_STATUS:
                return proto.STATUS.pack(int(self._run is not None), cfg.n_outputs,
                                         self._output_mask, self._rate_mhz, self._pulse_width_us,
                                         len(self._fifo), self._fifo_dropped, 0)
            if request == proto.GET_PULSE_COUNT:
                return proto.U64.pack(self._count)
            if request == proto.GET_CLOCK:
                return proto.U64.pack(self.clock_ns())
        raise UsbStall

    def control_out(self, bm_request_type: int, request: int, value: int, index: int,
                    data: bytes) -> None:
        """Answer an OUT vendor request; may stall."""
        if bm_request_type != proto.REQ_OUT or index != 0:
            raise UsbStall
        if request == proto.SET_RATE:
            if len(data) != 4 or value != 0:
                raise UsbStall
            mhz = proto.U32.unpack(data)[0]
            with self._cond:
                if self._run is not None or not proto.RATE_MIN_MHZ <= mhz <= proto.RATE_MAX_MHZ:
                    raise UsbStall
                self._rate_mhz = mhz
            return
        if data:
            raise UsbStall  # every other OUT request carries its argument in wValue
        if request == proto.START:
            self._start_run(value)
        elif request == proto.STOP:
            self._stop_run()
        elif request in (proto.SET_PULSE_WIDTH, proto.SET_OUTPUT_MASK):
            with self._cond:
                if self._run is not None:
                    raise UsbStall
                if request == proto.SET_PULSE_WIDTH:
                    if not 1 <= value <= 0xFFFF:
                        raise UsbStall
                    self._pulse_width_us = value
                else:
                    if value >> self.config.n_outputs:
                        raise UsbStall
                    self._output_mask = value
        else:
            raise UsbStall

    # ------------------------------------------------------------------------ descriptors
    def strings(self) -> dict[int, str]:
        return {STRING_MANUFACTURER: self.config.manufacturer,
                STRING_PRODUCT: self.config.product, STRING_SERIAL: self.config.serial}

    def device_descriptor(self) -> DeviceDescriptor:
        major, minor, _ = self.config.firmware_version
        bcd = ((major // 10 % 10) << 12 | (major % 10) << 8 | (minor // 10 % 10) << 4
               | minor % 10)
        return DeviceDescriptor(idVendor=proto.VENDOR_ID, idProduct=proto.PRODUCT_ID,
                                bcdDevice=bcd,
                                iManufacturer=STRING_MANUFACTURER, iProduct=STRING_PRODUCT,
                                iSerialNumber=STRING_SERIAL)

    def _descriptor(self, kind: int, idx: int, langid: int) -> bytes:
        if kind == 0x01 and idx == 0:
            return self.device_descriptor().pack()
        if kind == 0x02 and idx == 0:
            return (CONFIGURATION.pack() + INTERFACE_DESC.pack()
                    + b"".join(ep.pack() for ep in ENDPOINTS))
        if kind == 0x03:
            if idx == 0:
                return struct.pack("<BBH", 4, 3, LANGID_EN_US)
            text = self.strings().get(idx)
            if text is None or langid != LANGID_EN_US:
                raise UsbStall
            body = text.encode("utf-16-le")
            return bytes([2 + len(body), 3]) + body
        raise UsbStall


# ---------------------------------------------------------------------------- descriptors
# Attribute names are the USB specification's, which is what pyusb copies from a backend.

@dataclass
class DeviceDescriptor:
    idVendor: int
    idProduct: int
    bcdDevice: int
    iManufacturer: int
    iProduct: int
    iSerialNumber: int
    bLength: int = 18
    bDescriptorType: int = 0x01
    bcdUSB: int = 0x0200
    bDeviceClass: int = 0x00        # class defined per interface
    bDeviceSubClass: int = 0x00
    bDeviceProtocol: int = 0x00
    bMaxPacketSize0: int = 64
    bNumConfigurations: int = 1
    bus: int | None = None
    address: int | None = None
    port_number: int | None = None
    port_numbers: tuple[int, ...] | None = None
    speed: int | None = 2           # libusb's LIBUSB_SPEED_FULL (12 Mbit/s)

    def pack(self) -> bytes:
        return struct.pack("<BBHBBBBHHHBBBB", self.bLength, self.bDescriptorType, self.bcdUSB,
                           self.bDeviceClass, self.bDeviceSubClass, self.bDeviceProtocol,
                           self.bMaxPacketSize0, self.idVendor, self.idProduct, self.bcdDevice,
                           self.iManufacturer, self.iProduct, self.iSerialNumber,
                           self.bNumConfigurations)


@dataclass(frozen=True)
class ConfigurationDescriptor:
    bLength: int = 9
    bDescriptorType: int = 0x02
    wTotalLength: int = 9 + 9 + 7
    bNumInterfaces: int = 1
    bConfigurationValue: int = 1
    iConfiguration: int = 0
    bmAttributes: int = 0x80        # bus powered
    bMaxPower: int = 50             # 100 mA in 2 mA units
    extra_descriptors: list[int] = field(default_factory=list)

    def pack(self) -> bytes:
        return struct.pack("<BBHBBBBB", self.bLength, self.bDescriptorType, self.wTotalLength,
                           self.bNumInterfaces, self.bConfigurationValue, self.iConfiguration,
                           self.bmAttributes, self.bMaxPower)


@dataclass(frozen=True)
class InterfaceDescriptor:
    bLength: int = 9
    bDescriptorType: int = 0x04
    bInterfaceNumber: int = proto.INTERFACE
    bAlternateSetting: int = 0
    bNumEndpoints: int = 1
    bInterfaceClass: int = 0xFF     # vendor specific
    bInterfaceSubClass: int = 0x00
    bInterfaceProtocol: int = 0x00
    iInterface: int = 0
    extra_descriptors: list[int] = field(default_factory=list)

    def pack(self) -> bytes:
        return struct.pack("<BBBBBBBBB", self.bLength, self.bDescriptorType,
                           self.bInterfaceNumber, self.bAlternateSetting, self.bNumEndpoints,
                           self.bInterfaceClass, self.bInterfaceSubClass,
                           self.bInterfaceProtocol, self.iInterface)


@dataclass(frozen=True)
class EndpointDescriptor:
    bEndpointAddress: int
    bmAttributes: int
    wMaxPacketSize: int
    bLength: int = 7
    bDescriptorType: int = 0x05
    bInterval: int = 0
    bRefresh: int = 0
    bSynchAddress: int = 0
    extra_descriptors: list[int] = field(default_factory=list)

    def pack(self) -> bytes:
        return struct.pack("<BBBBHB", self.bLength, self.bDescriptorType, self.bEndpointAddress,
                           self.bmAttributes, self.wMaxPacketSize, self.bInterval)


CONFIGURATION = ConfigurationDescriptor()
INTERFACE_DESC = InterfaceDescriptor()
ENDPOINTS = (EndpointDescriptor(proto.EP_PULSES, 0x02, 64),)  # bulk IN, full-speed packets


# ------------------------------------------------------------------------------- backend

def _usb_error(kind: str) -> usb.core.USBError:
    """The exceptions pyusb's libusb1 backend raises for the same conditions."""
    table = {
        "pipe": ("Pipe error", -9, errno.EPIPE),
        "no-device": ("No such device (it may have been disconnected)", -4, errno.ENODEV),
        "busy": ("Resource busy", -6, errno.EBUSY),
        "not-found": ("Entity not found", -5, errno.ENOENT),
        "overflow": ("Overflow", -8, errno.EOVERFLOW),
        "invalid": ("Invalid parameter", -2, errno.EINVAL),
    }
    if kind == "timeout":
        return usb.core.USBTimeoutError("Operation timed out", -7, errno.ETIMEDOUT)
    return usb.core.USBError(*table[kind])


@dataclass(eq=False)
class _DevId:
    device: SimTriggerBoxDevice
    bus: int
    address: int


@dataclass(eq=False)
class _Handle:
    dev: _DevId
    configuration: int = 1          # the kernel configured it on enumeration
    closed: bool = False


class SimUsbBackend(usb.backend.IBackend):
    """A pyusb backend whose bus holds simulated trigger boxes: pass it as ``backend=``."""

    def __init__(self, devices: Sequence[SimTriggerBoxDevice] = ()) -> None:
        super().__init__()
        self._devs: list[_DevId] = []
        for dev in devices:
            self.add_device(dev)

    def add_device(self, device: SimTriggerBoxDevice) -> None:
        self._devs.append(_DevId(device, bus=1, address=len(self._devs) + 2))

    def _live(self, handle: _Handle) -> SimTriggerBoxDevice:
        if handle.closed or not handle.dev.device.plugged:
            raise _usb_error("no-device")
        return handle.dev.device

    # enumeration and descriptors
    def enumerate_devices(self) -> Iterator[_DevId]:
        return iter([d for d in self._devs if d.device.plugged])

    def get_parent(self, dev: _DevId) -> None:
        return None

    def get_device_descriptor(self, dev: _DevId) -> DeviceDescriptor:
        desc = dev.device.device_descriptor()
        desc.bus, desc.address = dev.bus, dev.address
        desc.port_number, desc.port_numbers = dev.address - 1, (dev.address - 1,)
        return desc

    def get_configuration_descriptor(self, dev: _DevId, config: int) -> ConfigurationDescriptor:
        if config != 0:
            raise IndexError(f"configuration index {config} out of range")
        return CONFIGURATION

    def get_interface_descriptor(self, dev: _DevId, intf: int, alt: int,
                                 config: int) -> InterfaceDescriptor:
        if config != 0 or intf != 0 or alt != 0:
            raise IndexError(f"interface ({intf}, {alt}) out of range")
        return INTERFACE_DESC

    def get_endpoint_descriptor(self, dev: _DevId, ep: int, intf: int, alt: int,
                                config: int) -> EndpointDescriptor:
        if config != 0 or intf != 0 or alt != 0 or not 0 <= ep < len(ENDPOINTS):
            raise IndexError(f"endpoint {ep} out of range")
        return ENDPOINTS[ep]

    # handles, configuration, interfaces
    def open_device(self, dev: _DevId) -> _Handle:
        if not dev.device.plugged:
            raise _usb_error("no-device")
        return _Handle(dev)

    def close_device(self, dev_handle: _Handle) -> None:
        device = dev_handle.dev.device
        if device.claimed_by is dev_handle:
            device.claimed_by = None
        dev_handle.closed = True

    def set_configuration(self, dev_handle: _Handle, config_value: int) -> None:
        self._live(dev_handle)
        if config_value not in (0, CONFIGURATION.bConfigurationValue):
            raise _usb_error("not-found")
        dev_handle.configuration = config_value

    def get_configuration(self, dev_handle: _Handle) -> int:
        self._live(dev_handle)
        return dev_handle.configuration

    def set_interface_altsetting(self, dev_handle: _Handle, intf: int, altsetting: int) -> None:
        self._live(dev_handle)
        if intf != proto.INTERFACE or altsetting != 0:
            raise _usb_error("not-found")

    def claim_interface(self, dev_handle: _Handle, intf: int) -> None:
        device = self._live(dev_handle)
        if intf != proto.INTERFACE:
            raise _usb_error("not-found")
        if device.claimed_by not in (None, dev_handle):
            raise _usb_error("busy")
        device.claimed_by = dev_handle

    def release_interface(self, dev_handle: _Handle, intf: int) -> None:
        device = self._live(dev_handle)
        if device.claimed_by is dev_handle:
            device.claimed_by = None

    # transfers
    def ctrl_transfer(self, dev_handle: _Handle, bmRequestType: int, bRequest: int,
                      wValue: int, wIndex: int, data: array.array, timeout: int) -> int:
        device = self._live(dev_handle)
        if device.unresponsive:
            time.sleep(timeout / 1000.0 if timeout else 0.0)
            raise _usb_error("timeout")
        try:
            if bmRequestType & 0x80:
                reply = device.control_in(bmRequestType, bRequest, wValue, wIndex,
                                          len(data) * data.itemsize)
                data[:len(reply)] = array.array("B", reply)
                return len(reply)
            device.control_out(bmRequestType, bRequest, wValue, wIndex, data.tobytes())
            return len(data) * data.itemsize
        except UsbStall:
            raise _usb_error("pipe") from None

    def bulk_read(self, dev_handle: _Handle, ep: int, intf: int, buff: array.array,
                  timeout: int) -> int:
        device = self._live(dev_handle)
        if ep != proto.EP_PULSES or intf != proto.INTERFACE:
            raise _usb_error("not-found")
        if device.claimed_by is not dev_handle:
            raise _usb_error("busy")  # libusb requires the interface to be claimed
        size = len(buff) * buff.itemsize
        if size < proto.RECORD.size:
            raise _usb_error("overflow")
        try:
            data = device.read_records(size, timeout / 1000.0 if timeout else None)
        except ConnectionError:
            raise _usb_error("no-device") from None
        if data is None:
            raise _usb_error("timeout")
        buff[:len(data)] = array.array("B", data)
        return len(data)

    def bulk_write(self, dev_handle: _Handle, ep: int, intf: int, data: array.array,
                   timeout: int) -> int:
        self._live(dev_handle)
        raise _usb_error("not-found")  # the box has no OUT endpoint

    def clear_halt(self, dev_handle: _Handle, ep: int) -> None:
        self._live(dev_handle)

    def reset_device(self, dev_handle: _Handle) -> None:
        self._live(dev_handle)

    def is_kernel_driver_active(self, dev_handle: _Handle, intf: int) -> bool:
        self._live(dev_handle)
        return False

    def detach_kernel_driver(self, dev_handle: _Handle, intf: int) -> None:
        self._live(dev_handle)

    def attach_kernel_driver(self, dev_handle: _Handle, intf: int) -> None:
        self._live(dev_handle)
