"""The simulated driver: studio hardware with no devices attached, for ``driver: simulated``.

Cameras (:mod:`.hardware`) triggered by a trigger box emulated on a simulated USB bus
(:mod:`.usb_triggerbox`, driven by the real pyusb driver), with seeded faults (:mod:`.faults`),
a test pattern that encodes each frame's trigger index (:mod:`.index_pattern`) and the ring rig
they stand on (:mod:`.studio_rig`). The recorder builds it for ``driver: simulated``
(``studio demo``, tests); the simulator (:mod:`rig.sim`) builds on it, never the other way round.
"""
