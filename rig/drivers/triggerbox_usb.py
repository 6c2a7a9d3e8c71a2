"""Driver for the studio's USB trigger box (wire protocol: docs/trigger-box-protocol.md).

Uses pyusb's public API only, so the same code runs against a real box through libusb and
against :class:`rig.drivers.simulated.usb_triggerbox.SimUsbBackend` in tests. A background
thread drains the bulk IN endpoint into a host-side list of ``(pulse index, box timestamp ns)``
records so that the box's FIFO never overflows while the recorder is busy.
"""

from __future__ import annotations

import bisect
import errno
import struct
import threading
from typing import Any

from rig.drivers.base import (
    DeviceDisconnected,
    DeviceError,
    DeviceNotFound,
    DeviceTimeout,
    OpenCloseContext,
)

# ----------------------------------------------------------------------- protocol (version 1.0)

#: pid.codes' test VID/PID: fine for a lab, get your own PID before shipping boxes.
VENDOR_ID = 0x1209
PRODUCT_ID = 0x0001
PROTOCOL_MAJOR = 1
PROTOCOL_MINOR = 0

INTERFACE = 0
EP_PULSES = 0x81
"""Bulk IN endpoint streaming pulse records."""
RECORD = struct.Struct("<QQ")
"""Pulse record: pulse index (u64), rising-edge time in the box clock (u64 ns), little-endian."""
READ_CHUNK_BYTES = 1024
"""Bytes asked for per bulk read: a multiple of the 64-byte packet and of the 16-byte record."""

REQ_OUT = 0x40  # vendor | device | host-to-device
REQ_IN = 0xC0   # vendor | device | device-to-host

GET_VERSION = 0x01
GET_STATUS = 0x02
GET_PULSE_COUNT = 0x03
GET_CLOCK = 0x04
SET_RATE = 0x10
SET_PULSE_WIDTH = 0x11
SET_OUTPUT_MASK = 0x12
START = 0x20
STOP = 0x21

VERSION = struct.Struct("<BBBBBBH")
"""GET_VERSION reply: protocol major, minor, firmware major, minor, patch, n_outputs, reserved."""
STATUS = struct.Struct("<BBHIIIII")
"""GET_STATUS reply: flags (bit 0 running), n_outputs, output mask, rate mHz, pulse width us,
FIFO level (records), FIFO dropped (records since START), reserved."""
U64 = struct.Struct("<Q")
U32 = struct.Struct("<I")

RATE_MIN_MHZ = 100            # 0.1 Hz
RATE_MAX_MHZ = 1_000_000      # 1 kHz
LEAD_MAX_MS = 10_000

#: Why the box stalls each request (used in error messages).
STALL_HINTS: dict[int, str] = {
    GET_VERSION: "wLength must be >= 8",
    GET_STATUS: "wLength must be >= 24",
    GET_PULSE_COUNT: "wLength must be >= 8",
    GET_CLOCK: "wLength must be >= 8",
    SET_RATE: "the rate must be 0.1..1000 Hz (4-byte milli-Hz payload) and the box stopped",
    SET_PULSE_WIDTH: "the width must be 1..65535 us and the box stopped",
    SET_OUTPUT_MASK: "the mask may only name existing outputs and the box must be stopped",
    START: "the box must be stopped, a rate set, the lead <= 10 s and the pulse width at most "
           "half the period",
    STOP: "STOP takes no data",
}
REQUEST_NAMES: dict[int, str] = {
    GET_VERSION: "GET_VERSION", GET_STATUS: "GET_STATUS", GET_PULSE_COUNT: "GET_PULSE_COUNT",
    GET_CLOCK: "GET_CLOCK", SET_RATE: "SET_RATE", SET_PULSE_WIDTH: "SET_PULSE_WIDTH",
    SET_OUTPUT_MASK: "SET_OUTPUT_MASK", START: "START", STOP: "STOP",
}


def _usb():
    """Import pyusb lazily: rig.drivers is importable without it."""
    import usb.core
    import usb.util
    return usb


class UsbTriggerBox(OpenCloseContext):
    """The trigger box over USB; implements :class:`rig.drivers.base.TriggerBox`.

    ``serial``: pick the box with this USB serial string (required when several are plugged
    in). ``backend``: a pyusb backend (``None``: libusb). ``timeout_ms``: control-request
    timeout. ``start(lead_ms)`` fires pulse 0 ``lead_ms`` after the request.
    """

    def __init__(self, serial: str | None = None, backend: Any = None, *,
                 timeout_ms: int = 1000) -> None:
        self._want_serial = serial
        self._backend = backend
        self.timeout_ms = int(timeout_ms)
        self._dev: Any = None
        self._serial: str | None = serial
        self.manufacturer: str | None = None
        self.product: str | None = None
        self.protocol_version: tuple[int, int] | None = None
        self.firmware_version: tuple[int, int, int] | None = None
        self.n_outputs = 0
        self._rate_hz: float | None = None
        self._lock = threading.Lock()
        self._indices: list[int] = []
        self._timestamps: list[int] = []
        self.lost_records = 0
        """Pulse records that never reached the host (box FIFO overflow), since ``start()``."""
        self._reader: threading.Thread | None = None
        self._stopping = threading.Event()
        self._reader_error: DeviceError | None = None

    # ------------------------------------------------------------------ identity and state
    @property
    def name(self) -> str:
        if self._serial:
            return f"trigger box {self._serial}"
        return f"trigger box (USB {VENDOR_ID:04x}:{PRODUCT_ID:04x})"

    @property
    def serial(self) -> str | None:
        return self._serial

    @property
    def is_connected(self) -> bool:
        return self._dev is not None and not isinstance(self._reader_error, DeviceDisconnected)

    @property
    def rate_hz(self) -> float | None:
        """The rate last set with :meth:`set_rate` (``None`` before)."""
        return self._rate_hz

    @property
    def running(self) -> bool:
        return self._reader is not None


    # ---------------------------------------------------------------------------- opening
    def _read_serial(self, dev: Any) -> str | None:
        usb = _usb()
        try:
            return usb.util.get_string(dev, dev.iSerialNumber)
        except (usb.core.USBError, ValueError):
            return None  # no permission or no strings: cannot be the box asked for

    def _find(self) -> Any:
        usb = _usb()
        try:
            def find(**match: Any) -> list[Any]:
                return list(usb.core.find(find_all=True, idVendor=VENDOR_ID,
                                          idProduct=PRODUCT_ID, backend=self._backend, **match))
            if self._want_serial is None:
                found = find()
            else:
                want = self._want_serial
                found = find(custom_match=lambda d: self._read_serial(d) == want)
            if len(found) == 1:
                return found[0]
            others = find()
            present = [self._read_serial(d) or "<unreadable serial>" for d in others]
            for d in found + others:  # close the handles opened to read serials
                usb.util.dispose_resources(d)
        except usb.core.NoBackendError as err:
            raise DeviceError(self.name, "pyusb found no libusb backend; install libusb-1.0 "
                                         "(e.g. apt install libusb-1.0-0)") from err
        if not found:
            where = (f"no trigger box with serial {self._want_serial!r}"
                     if self._want_serial else "no trigger box")
            seen = f"boxes present: {', '.join(present)}" if present else "none present"
            raise DeviceNotFound(self.name, f"{where} on USB {VENDOR_ID:04x}:{PRODUCT_ID:04x} "
                                            f"({seen}); check the cable and the udev rule in "
                                            f"docs/trigger-box-protocol.md")
        raise DeviceError(self.name, f"{len(found)} trigger boxes are plugged in (serials "
                                     f"{', '.join(present)}); pass serial= to pick one")

    def open(self) -> None:
        """Find the box, claim its interface and check that it speaks protocol 1.x."""
        if self._dev is not None:
            return
        usb = _usb()
        dev = self._find()
        try:
            try:
                dev.get_active_configuration()
            except usb.core.USBError:
                dev.set_configuration()
            usb.util.claim_interface(dev, INTERFACE)
            self.manufacturer = usb.util.get_string(dev, dev.iManufacturer)
            self.product = usb.util.get_string(dev, dev.iProduct)
            self._serial = usb.util.get_string(dev, dev.iSerialNumber)
        except usb.core.USBError as err:
            usb.util.dispose_resources(dev)
            raise self._translate(err, "opening the box") from err
        self._dev = dev
        self._reader_error = None
        try:
            pmaj, pmin, fmaj, fmin, fpatch, n_out, _ = VERSION.unpack(
                self._control_in(GET_VERSION, VERSION.size))
        except DeviceError:
            self.close()
            raise
        if pmaj != PROTOCOL_MAJOR:
            self.close()
            raise DeviceError(self.name, f"firmware speaks trigger-box protocol {pmaj}.{pmin}; "
                                         f"this driver speaks {PROTOCOL_MAJOR}.x: update one")
        self.protocol_version = (pmaj, pmin)
        self.firmware_version = (fmaj, fmin, fpatch)
        self.n_outputs = n_out
        rate_mhz = self.status()["rate_mhz"]
        self._rate_hz = rate_mhz / 1000.0 if rate_mhz else None

    def close(self) -> None:
        """Stop the pulse train if this driver started it, release the interface."""
        if self._dev is None:
            return
        usb = _usb()
        try:
            if self._reader is not None and self.is_connected:
                self.stop()
        finally:
            self._stop_reader()
            try:
                usb.util.release_interface(self._dev, INTERFACE)
            except usb.core.USBError:
                pass  # unplugged: nothing left to release
            usb.util.dispose_resources(self._dev)
            self._dev = None

    # ------------------------------------------------------------------ control requests
    def _require_open(self) -> Any:
        if self._dev is None:
            raise DeviceError(self.name, "not open; call open() first")
        if isinstance(self._reader_error, DeviceDisconnected):
            raise self._reader_error
        return self._dev

    def _translate(self, err: Exception, what: str, request: int | None = None) -> DeviceError:
        usb = _usb()
        if isinstance(err, usb.core.USBTimeoutError):
            return DeviceTimeout(self.name, f"{what} timed out after {self.timeout_ms} ms; the "
                                            f"box firmware may be hung: replug it")
        code = getattr(err, "errno", None)
        if code == errno.ENODEV:
            return DeviceDisconnected(self.name, f"{what} failed: the box was unplugged or lost "
                                                 f"power")
        if code == errno.EPIPE:
            hint = STALL_HINTS.get(request, "the box does not know this request") \
                if request is not None else "the endpoint is halted"
            return DeviceError(self.name, f"the box rejected {what} (USB STALL): {hint}")
        if code == errno.EBUSY:
            return DeviceError(self.name, "is in use by another program (interface 0 claimed)")
        if code == errno.EACCES:
            return DeviceError(self.name, "permission denied; install the udev rule in "
                                          "docs/trigger-box-protocol.md")
        return DeviceError(self.name, f"{what} failed: {err}")

    def _control_in(self, request: int, length: int, value: int = 0, index: int = 0) -> bytes:
        """Vendor IN request; the reply must be exactly ``length`` bytes."""
        usb = _usb()
        dev = self._require_open()
        what = REQUEST_NAMES.get(request, f"vendor request 0x{request:02x}")
        try:
            data = bytes(dev.ctrl_transfer(REQ_IN, request, value, index, length,
                                           timeout=self.timeout_ms))
        except usb.core.USBError as err:
            raise self._translate(err, what, request) from err
        if len(data) != length:
            raise DeviceError(self.name, f"{what} returned {len(data)} bytes, expected {length}: "
                                         f"firmware and driver disagree on the protocol")
        return data

    def _control_out(self, request: int, value: int = 0, index: int = 0,
                     data: bytes = b"") -> None:
        usb = _usb()
        dev = self._require_open()
        what = REQUEST_NAMES.get(request, f"vendor request 0x{request:02x}")
        try:
            dev.ctrl_transfer(REQ_OUT, request, value, index, data or None,
                              timeout=self.timeout_ms)
        except usb.core.USBError as err:
            raise self._translate(err, what, request) from err

    def status(self) -> dict[str, int | bool]:
        """The box's GET_STATUS reply as a dict (running, output_mask, rate_mhz, ...)."""
        flags, n_out, mask, rate, width, level, dropped, _ = STATUS.unpack(
            self._control_in(GET_STATUS, STATUS.size))
        return {"running": bool(flags & 1), "n_outputs": n_out, "output_mask": mask,
                "rate_mhz": rate, "pulse_width_us": width, "fifo_level": level,
                "fifo_dropped": dropped}

    def clock_ns(self) -> int:
        """The box clock now (ns since box power-up); pair with host time to map clocks."""
        return U64.unpack(self._control_in(GET_CLOCK, U64.size))[0]

    def set_rate(self, hz: float) -> None:
        """Pulse rate in Hz (sent as milli-Hz, 0.1 .. 1000 Hz). The box must be stopped."""
        mhz = round(float(hz) * 1000.0)
        if not 0 < mhz < 2**32:
            raise DeviceError(self.name, f"rate {hz} Hz cannot be sent (0 < milli-Hz < 2**32)")
        self._control_out(SET_RATE, data=U32.pack(mhz))
        self._rate_hz = mhz / 1000.0

    def set_pulse_width(self, width_us: int) -> None:
        self._control_out(SET_PULSE_WIDTH, value=int(width_us))

    def set_output_mask(self, mask: int) -> None:
        """Enable outputs: bit i drives output line i (camera group i)."""
        self._control_out(SET_OUTPUT_MASK, value=int(mask))

    def pulse_count(self) -> int:
        """Pulses fired since the last START (read from the box, not from the records)."""
        return U64.unpack(self._control_in(GET_PULSE_COUNT, U64.size))[0]

    # --------------------------------------------------------------------- pulse train
    def start(self, lead_ms: int = 0) -> None:
        """Start the pulse train; pulse 0 fires ``lead_ms`` after the request."""
        if self._reader is not None:
            raise DeviceError(self.name, "already started; stop() first")
        with self._lock:
            self._indices, self._timestamps = [], []
            self.lost_records = 0
        self._control_out(START, value=int(lead_ms))
        self._stopping.clear()
        self._reader = threading.Thread(target=self._read_records, name=f"{self.name} reader",
                                        daemon=True)
        self._reader.start()

    def stop(self) -> None:
        """Stop the pulse train and wait until every fired pulse's record has arrived."""
        if self._reader is None:
            self._control_out(STOP)
            return
        try:
            self._control_out(STOP)
        finally:
            self._stop_reader()
        if self._reader_error is not None:
            raise self._reader_error
        count = self.pulse_count()
        with self._lock:  # records lost at the tail leave no gap for _ingest to see
            self.lost_records += max(0, count - (self._indices[-1] + 1 if self._indices else 0))

    def _stop_reader(self) -> None:
        reader, self._reader = self._reader, None
        if reader is not None:
            self._stopping.set()
            reader.join(timeout=5.0)

    def _read_records(self) -> None:
        usb = _usb()
        dev = self._dev
        while True:
            try:
                data = bytes(dev.read(EP_PULSES, READ_CHUNK_BYTES, timeout=50))
            except usb.core.USBTimeoutError:
                if self._stopping.is_set():
                    return  # the box adds a record within 1 ms of a pulse: 50 ms idle = drained
                continue
            except usb.core.USBError as err:
                self._reader_error = self._translate(err, "reading pulse records")
                return
            if len(data) % RECORD.size:
                self._reader_error = DeviceError(
                    self.name, f"bulk transfer of {len(data)} bytes is not a whole number of "
                               f"{RECORD.size}-byte pulse records")
                return
            self._ingest(data)

    def _ingest(self, data: bytes) -> None:
        with self._lock:
            for index, ts in RECORD.iter_unpack(data):
                expected = self._indices[-1] + 1 if self._indices else 0
                if index > expected:
                    self.lost_records += index - expected
                self._indices.append(index)
                self._timestamps.append(ts)

    def pulse_timestamps(self, since_index: int = 0) -> list[tuple[int, int]]:
        """``[(index, box timestamp ns), ...]`` received so far with ``index >= since_index``."""
        if isinstance(self._reader_error, DeviceDisconnected):
            raise self._reader_error
        with self._lock:
            k = bisect.bisect_left(self._indices, since_index)
            return list(zip(self._indices[k:], self._timestamps[k:], strict=True))
