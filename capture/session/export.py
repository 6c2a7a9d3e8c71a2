"""``studio session export``: a session's frames as ``OUT/<camera>/<frame:06d>.png`` (frame =
trigger index), the layout the calibration and training stages read. Missing frames stay
missing files; Bayer mosaics are demosaiced to RGB unless ``raw``; packed 4:2:2 (``YUV422_8``)
is converted to RGB either way. Cameras that never started
(:attr:`rig.formats.session.Session.not_started`) have no frames and get no folder."""

from __future__ import annotations

from collections.abc import Callable, Sequence
from pathlib import Path

import numpy as np

from rig.errors import ConfigError
from rig.fileio import atomic_write_image
from rig.formats.session import Session, is_yuv422


def parse_frame_range(text: str | None) -> tuple[int | None, int | None]:
    """``"A:B"`` -> (A, B), start inclusive, stop exclusive (Python slices); ``"A:"``, ``":B"``;
    ``"N"`` -> (N, N + 1); ``None`` -> everything."""
    if text is None or text.strip() in ("", ":"):
        return None, None
    try:
        if ":" not in text:
            n = int(text)
            return n, n + 1
        a, b = text.split(":", 1)
        return (int(a) if a.strip() else None), (int(b) if b.strip() else None)
    except ValueError:
        raise ConfigError(f"--frames must look like A:B, A:, :B or N (trigger indices), got "
                          f"{text!r}") from None


def _write_png(path: Path, image: np.ndarray) -> None:
    bgr = image[..., ::-1] if image.ndim == 3 else image  # OpenCV writes BGR
    atomic_write_image(path, np.ascontiguousarray(bgr))


def export_images(session: Session, out: str | Path, *, cameras: Sequence[str] | None = None,
                  frames: tuple[int | None, int | None] = (None, None), raw: bool = False,
                  overwrite: bool = False,
                  on_progress: Callable[[str, int], None] | None = None) -> dict[str, int]:
    """Write the selected frames; returns the number of images written per camera."""
    out = Path(out)
    names = list(cameras) if cameras else list(session.cameras)
    idle = [c for c in names if c in session.not_started]
    if idle:
        raise ConfigError(f"{session.path}: cameras {idle} never started (no frames; "
                          f"{session.not_started[idle[0]]}); recorded cameras: "
                          f"{', '.join(session.cameras)}")
    unknown = [c for c in names if c not in session.cameras]
    if unknown:
        raise ConfigError(f"{session.path}: no cameras {unknown} (cameras: "
                          f"{', '.join(session.cameras)})")
    if out.exists() and any(out.iterdir()) and not overwrite:
        raise ConfigError(f"{out} exists and is not empty; choose another folder or pass --force")
    start, stop = frames
    counts = {}
    for cam in names:
        tis = session.trigger_indices(cam)
        if start is not None:
            tis = tis[tis >= start]
        if stop is not None:
            tis = tis[tis < stop]
        (out / cam).mkdir(parents=True, exist_ok=True)
        fmt = session.camera_info(cam).pixel_format
        for ti in tis:
            # --raw keeps a Bayer mosaic; packed 4:2:2 has no image file of its own: RGB
            img = session.read(cam, int(ti), demosaic=not raw or is_yuv422(fmt))
            _write_png(out / cam / f"{int(ti):06d}.png", img)
        counts[cam] = int(tis.size)
        if on_progress is not None:
            on_progress(cam, counts[cam])
    return counts
