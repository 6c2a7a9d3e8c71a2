"""The RAM ring: FIFO slots, high-water mark, overflow kept as metadata and counted."""

from __future__ import annotations

import threading

import numpy as np

from capture.record.ringbuffer import FrameRing
from rig.drivers.base import Frame


def frame(i: int, shape=(4, 6)) -> Frame:
    return Frame(image=np.full(shape, i % 256, np.uint8), camera="c", device_frame_id=i,
                 device_timestamp_ns=10 * i, host_monotonic_ns=100 * i)


def test_fifo_overflow_and_high_water():
    ring = FrameRing(3, (4, 6), np.uint8, name="c")
    assert all(ring.put_frame(frame(i), 0) for i in range(3))
    assert not ring.put_frame(frame(3), 0)  # full: metadata only, counted
    ring.put_event("disconnect", 0, host_ns=5)
    got = [ring.get(0.0) for _ in range(5)]
    assert [e.device_frame_id for e in got[:4]] == [0, 1, 2, 3]
    assert [e.overflow for e in got[:4]] == [False, False, False, True]
    assert got[3].slot is None and ring.pixels(got[3]) is None
    assert got[4].kind == "event" and got[4].data == {"host_ns": 5}
    assert (ring.pixels(got[1]) == 1).all()
    for e in got[:3]:
        ring.release(e)
    assert ring.put_frame(frame(4), 0)
    assert ring.stats() == {"slots": 3, "slot_bytes": 24, "high_water": 3,
                            "high_water_fraction": 1.0, "overflows": 1}


def test_odd_shapes_are_kept_as_copies():
    ring = FrameRing(2, (4, 6), np.uint8)
    f = frame(7, shape=(5, 6))
    ring.put_frame(f, 1)
    e = ring.get(0.0)
    assert e.slot is None and not e.overflow and e.segment == 1
    np.testing.assert_array_equal(ring.pixels(e), f.image)


def test_producer_and_consumer_threads_keep_order():
    ring = FrameRing(8, (4, 6), np.uint8)
    n = 2000
    seen = []

    def consume():
        while True:
            e = ring.get(0.05)
            if e is None:
                if ring.drained:
                    return
                continue
            if e.slot is not None:
                assert (ring.pixels(e) == e.device_frame_id % 256).all()
            seen.append(e.device_frame_id)
            ring.release(e)

    t = threading.Thread(target=consume)
    t.start()
    for i in range(n):
        ring.put_frame(frame(i), 0)
    ring.close()
    t.join(10)
    assert seen == list(range(n))
    assert ring.high_water <= 8


def test_a_slot_given_back_early_is_reused_only_after_the_older_ones():
    ring = FrameRing(3, (4, 6), np.uint8)
    for i in range(3):
        ring.put_frame(frame(i), 0)
    a, b, c = ring.get_batch(0.0, 10)
    ring.release(c)  # e.g. a frame past --frames, dropped while a and b wait for the disk
    assert ring.in_use == 3 and not ring.put_frame(frame(3), 0)  # no slot of a or b is reused
    ring.release_many([a, b])
    assert ring.in_use == 0
    assert ring.put_frame(frame(4), 0)
    overflow, e4 = ring.get_batch(0.0, 10)
    assert overflow.overflow and (ring.pixels(e4) == 4).all()
    assert e4.slot == 0  # slots still go round in order


def test_batches_keep_order_with_events_and_host_timestamps():
    ring = FrameRing(8, (4, 6), np.uint8)
    f = frame(1)
    f.extra["host_timestamp_ns"] = 123
    ring.put_frame(f, 0)
    ring.put_event("disconnect", 0)
    ring.put_frame(frame(2), 1)
    assert ring.queued == 3
    first = ring.get_batch(0.0, 2)
    assert [e.kind for e in first] == ["frame", "event"] and first[0].host_timestamp_ns == 123
    rest = ring.get_batch(0.0, 2)
    assert [(e.device_frame_id, e.segment, e.host_timestamp_ns) for e in rest] == [(2, 1, None)]
    ring.close()
    assert ring.get_batch(0.01, 2) == [] and ring.drained


def test_a_reserved_slot_filled_in_place_is_queued_without_a_copy():
    ring = FrameRing(2, (4, 6), np.uint8)
    k = ring.reserve()
    assert k == ring.reserve() == 0 and ring.in_use == 1  # asking again: the same slot
    f = frame(5)
    f.image = ring.slots[k]
    ring.slots[k] = 5  # the driver's write
    assert ring.holds(f.image, k) and not ring.holds(frame(5).image, k)
    ring.put_frame(f, 0, in_slot=k)
    other = frame(6)  # a frame the driver could not write in place: copied into the reserve
    assert ring.reserve() == 1
    ring.put_frame(other, 0)
    assert ring.reserve() is None and not ring.put_frame(frame(7), 0)  # full: overflow
    a, b, c = ring.get_batch(0.0, 5)
    assert (a.slot, b.slot, c.overflow) == (0, 1, True)
    assert (ring.pixels(a) == 5).all() and (ring.pixels(b) == 6).all()
