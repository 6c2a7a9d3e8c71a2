"""The simulated cameras' test pattern: an image whose top band encodes the trigger index, so a
test can tell which trigger pulse a recorded frame belongs to (:func:`decode_test_pattern`).

Bit ``j`` of the index (least significant first) is a ``cell x cell`` square at column
``j * cell`` of the top rows, full scale for 1 and zero for 0; under it lies a per-camera
gradient (:func:`pattern_background`). 32 bits; images of at least 32 x 8 pixels.
"""

from __future__ import annotations

import functools

import numpy as np

from rig.drivers.base import PIXEL_FORMATS
from rig.errors import ConfigError

CODE_BITS = 32

def _code_cell(image_size: tuple[int, int]) -> int:
    w, h = image_size
    cell = min(w // CODE_BITS, h // 8, 8)
    if cell < 1:
        raise ConfigError(f"the test pattern needs images of at least {CODE_BITS} x 8 pixels, "
                          f"got {w} x {h}")
    return cell


@functools.lru_cache(maxsize=64)
def pattern_background(image_size: tuple[int, int], pixel_format: str,
                       camera_index: int) -> np.ndarray:
    """The read-only per-camera gradient under the code band ((H, W), (H, W, 3) or (H, W, 2))."""
    dtype, channels = PIXEL_FORMATS[pixel_format]
    w, h = image_size
    ramp = (np.arange(w, dtype=np.uint32)[None, :] + 2 * np.arange(h, dtype=np.uint32)[:, None]
            + 37 * camera_index) % 256 // 2 + 32  # mid-grey gradient, (H, W)
    img = (ramp * (257 if dtype == np.uint16 else 1)).astype(dtype)
    if channels == 3:
        img = np.stack([img, img[:, ::-1], img[::-1, :]], axis=-1)
    elif channels == 2:  # packed 4:2:2: the gradient as luma, grey chroma (128)
        img = np.stack([img, np.full_like(img, 128)], axis=-1)
    img.setflags(write=False)
    return img


def render_test_pattern(trigger_index: int, image_size: tuple[int, int],
                        pixel_format: str = "Mono8", camera_index: int = 0) -> np.ndarray:
    """A (H, W), (H, W, 3) or (H, W, 2) image whose top band encodes ``trigger_index`` in 32
    bit cells.

    Bit ``j`` (least significant first) is the ``cell x cell`` square at column ``j * cell`` of
    the top rows: full scale for 1, zero for 0. The rest is a per-camera gradient.
    """
    if not 0 <= trigger_index < 2**CODE_BITS:
        raise ConfigError(f"trigger index {trigger_index} does not fit the test pattern's "
                          f"{CODE_BITS} bits")
    img = pattern_background(image_size, pixel_format, camera_index).copy()
    write_test_code(img, trigger_index)
    return img


def write_test_code(image: np.ndarray, trigger_index: int) -> None:
    """Write the code band of :func:`render_test_pattern` for ``trigger_index`` into
    ``image`` ((H, W), (H, W, 3) or (H, W, 2)) in place; the rest of the image is left as it is."""
    h, w = image.shape[:2]
    cell = _code_cell((w, h))
    bits = (int(trigger_index) >> _BIT_SHIFTS) & 1  # (32,) least significant first
    cells = image[:cell, :CODE_BITS * cell].reshape(cell, CODE_BITS, cell, *image.shape[2:])
    cells[...] = (bits * np.iinfo(image.dtype).max).astype(image.dtype).reshape(
        1, CODE_BITS, 1, *([1] * (image.ndim - 2)))


_BIT_SHIFTS = np.arange(CODE_BITS)


def decode_test_pattern(image: np.ndarray) -> int:
    """The trigger index :func:`render_test_pattern` wrote into ``image`` (any of its
    shapes)."""
    h, w = image.shape[:2]
    cell = _code_cell((w, h))
    half = np.iinfo(image.dtype).max / 2.0
    value = 0
    for j in range(CODE_BITS):
        if image[:cell, j * cell:(j + 1) * cell].mean() > half:
            value |= 1 << j
    return value


__all__ = ["CODE_BITS", "decode_test_pattern", "pattern_background", "render_test_pattern",
           "write_test_code"]
