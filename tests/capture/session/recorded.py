"""A small recorded session for the tests of the session readers: two cameras of random grey
frames written through the real :class:`rig.formats.session.SessionWriter` (host ``h``, 100 Hz),
so the part manifest is ``parts/h/manifest.json``."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from rig.formats.session import SessionWriter

CAMERAS = ("cam00", "cam01")


def write_two_camera_session(path: Path, n_frames: int, shape: tuple[int, int]) -> Path:
    """The session at ``path``: ``n_frames`` triggers, each a random uint8 image of ``shape``
    (rows, columns) per camera, drawn from seed 0 in trigger order."""
    rng = np.random.default_rng(0)
    with SessionWriter(path, list(CAMERAS), host="h", frame_rate_hz=100.0) as w:
        for ti in range(n_frames):
            for cam in CAMERAS:
                w.write(cam, ti, rng.integers(0, 256, shape, dtype=np.uint8))
    return path
