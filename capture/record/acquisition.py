"""One camera's acquisition thread: reads the driver into the camera's RAM ring, and rides
out disconnects and errors without dropping anything silently.

Every outcome is a record in the ring, in acquisition order, for the camera's writer:
a frame (``put_frame``; in place where the driver fills ring slots itself, ``read_into``), a
``disconnect`` event, then a ``reconnect`` event with the outage and the attempts (the frames
after it are a new *segment*: the device may have restarted its frame counter), an ``error``
event per failed read, and ``failed`` after ``max_consecutive_errors`` errors in a row. The
drivers never reconnect by themselves (docs/drivers.md): this thread re-opens, re-configures
and re-starts the camera, unless the driver reports it reconnected on its own. On a stop it
stops the camera and takes the frames the driver still holds (at most 1 s).
"""

from __future__ import annotations

import contextlib
import threading
import time

from capture.record.ringbuffer import FrameRing
from rig.drivers.base import CameraDriver, CameraSettings, DeviceDisconnected, DeviceError


class AcquisitionThread(threading.Thread):
    """Reads one camera into its ring; reconnects after a disconnect, logging both."""

    def __init__(self, camera: CameraDriver, ring: FrameRing, settings: CameraSettings, *,
                 read_timeout_s: float, reconnect_interval_s: float,
                 max_consecutive_errors: int = 20) -> None:
        super().__init__(name=f"acquire {camera.name}", daemon=True)
        self.camera = camera
        self.ring = ring
        self.settings = settings
        self.read_timeout_s = read_timeout_s
        self.reconnect_interval_s = reconnect_interval_s
        self.max_consecutive_errors = max_consecutive_errors
        self.stop_acquiring = threading.Event()
        self.segment = 0
        self.frames = 0
        self.disconnects = 0
        self.reconnects = 0
        self.errors = 0
        self.connected = True
        self.failed: str | None = None
        self.exception: BaseException | None = None

    def _read(self, timeout_s: float):
        """The next frame and the ring slot it was written into (``None``: it was not). A
        driver with ``read_into`` fills the next free slot in place; no copy, no allocation."""
        read_into = getattr(self.camera, "read_into", None)
        slot = self.ring.reserve() if read_into is not None else None
        if read_into is None or slot is None:
            return self.camera.read(timeout_s), None
        frame = read_into(self.ring.slots[slot], timeout_s)
        filled = frame is not None and self.ring.holds(frame.image, slot)
        return frame, (slot if filled else None)

    def run(self) -> None:
        try:
            consecutive = 0
            while not self.stop_acquiring.is_set():
                try:
                    frame, slot = self._read(self.read_timeout_s)
                    consecutive = 0
                except DeviceDisconnected as err:
                    self._disconnected(err)
                    continue
                except DeviceError as err:
                    consecutive += 1
                    self.errors += 1
                    self.ring.put_event("error", self.segment, host_ns=time.monotonic_ns(),
                                        message=str(err))
                    if consecutive >= self.max_consecutive_errors:
                        self.failed = f"{consecutive} errors in a row, last: {err}"
                        self.ring.put_event("failed", self.segment, host_ns=time.monotonic_ns(),
                                            message=self.failed)
                        return
                    self.stop_acquiring.wait(self.read_timeout_s)
                    continue
                if frame is not None:
                    self.frames += 1
                    self.ring.put_frame(frame, self.segment, in_slot=slot)
            self._drain()
        except BaseException as err:  # noqa: BLE001 - reported by the recorder
            self.exception = err
        finally:
            self.ring.close()

    def _drain(self) -> None:
        """Stop the camera, then take the frames it still holds."""
        with contextlib.suppress(DeviceError):
            self.camera.stop()
        deadline = time.monotonic() + 1.0
        while time.monotonic() < deadline:
            try:
                frame, slot = self._read(0.02)
            except DeviceError:
                return
            if frame is None:
                return
            self.frames += 1
            self.ring.put_frame(frame, self.segment, in_slot=slot)

    def _disconnected(self, err: DeviceDisconnected) -> None:
        lost_ns = time.monotonic_ns()
        self.disconnects += 1
        self.connected = False
        self.ring.put_event("disconnect", self.segment, host_ns=lost_ns, message=str(err))
        attempts = 0
        while not self.stop_acquiring.is_set():
            if self.camera.is_connected:  # the driver reconnected by itself
                break
            attempts += 1
            try:
                self.camera.open()
                self.camera.configure(self.settings)
                self.camera.start()
                break
            except DeviceDisconnected:
                pass
            except DeviceError:
                if self.camera.is_connected:
                    break
            self.stop_acquiring.wait(self.reconnect_interval_s)
        else:
            return
        now = time.monotonic_ns()
        self.segment += 1
        self.reconnects += 1
        self.connected = True
        self.ring.put_event("reconnect", self.segment, host_ns=now,
                            outage_s=round((now - lost_ns) / 1e9, 4), attempts=attempts)
