"""Frame payload codecs of a session (docs/session-format.md): none, zstd, zstd on the four Bayer
planes; and the demosaicing of Bayer frames (GenICam pattern names to OpenCV's)."""

from __future__ import annotations

import threading

import numpy as np

from rig.errors import ConfigError, ShapeError
from rig.formats.session.layout import FrameRecord

_local = threading.local()


def _zstd_compressor(level: int):
    import zstandard  # compressor objects are not thread-safe: one per thread and level

    cache = getattr(_local, "compressors", None)
    if cache is None:
        cache = _local.compressors = {}
    if level not in cache:
        cache[level] = zstandard.ZstdCompressor(level=level)
    return cache[level]


def _zstd_decompressor():
    import zstandard

    d = getattr(_local, "decompressor", None)
    if d is None:
        d = _local.decompressor = zstandard.ZstdDecompressor()
    return d


def is_bayer(pixel_format: str) -> bool:
    return pixel_format.startswith("Bayer")


def codec_for(compress: str, pixel_format: str, image_size: tuple[int, int]) -> str:
    """The codec ``compress`` ('none' | 'zstd') means for a stream: zstd on the 4 Bayer planes
    (split first: measured fastest and smallest, docs/implementation-notes.md Sec. 3) when the frame is Bayer
    with even width and height, plain zstd otherwise."""
    if compress == "none":
        return "none"
    if compress != "zstd":
        raise ConfigError(f"compress must be 'none' or 'zstd', got {compress!r}")
    w, h = image_size
    return "zstd-bayer4" if is_bayer(pixel_format) and w % 2 == 0 and h % 2 == 0 else "zstd"


def bayer_split(image: np.ndarray) -> np.ndarray:
    """(4, H/2, W/2) planes (0,0), (0,1), (1,0), (1,1) of an (H, W) mosaic."""
    return np.stack([image[0::2, 0::2], image[0::2, 1::2], image[1::2, 0::2], image[1::2, 1::2]])


def bayer_merge(planes: np.ndarray) -> np.ndarray:
    """Inverse of :func:`bayer_split`: (4, H/2, W/2) -> (H, W)."""
    _, h2, w2 = planes.shape
    out = np.empty((2 * h2, 2 * w2), planes.dtype)
    out[0::2, 0::2], out[0::2, 1::2], out[1::2, 0::2], out[1::2, 1::2] = planes
    return out


def encode(image: np.ndarray, codec: str, level: int = 1) -> bytes | memoryview:
    """Payload bytes of ``image`` ((H, W) or (H, W, 3), C order) under ``codec``."""
    if codec == "none":
        return memoryview(np.ascontiguousarray(image)).cast("B")
    if codec == "zstd":
        return _zstd_compressor(level).compress(np.ascontiguousarray(image).data)
    if codec == "zstd-bayer4":
        return _zstd_compressor(level).compress(bayer_split(image).data)
    raise ConfigError(f"unknown codec {codec!r}")


def decode(payload: bytes, record: FrameRecord) -> np.ndarray:
    """The image of a frame record from its payload (exact inverse of :func:`encode`)."""
    dtype = np.dtype(record.dtype).newbyteorder("<")
    shape = ((record.height, record.width) if record.channels == 1
             else (record.height, record.width, record.channels))
    nbytes = int(np.prod(shape)) * dtype.itemsize
    if record.codec == "none":
        raw = payload
    else:
        raw = _zstd_decompressor().decompress(payload, max_output_size=nbytes)
    if len(raw) != nbytes:
        raise ValueError(f"payload decodes to {len(raw)} bytes, expected {nbytes}")
    arr = np.frombuffer(raw, dtype=dtype)
    if record.codec == "zstd-bayer4":
        return bayer_merge(arr.reshape(4, record.height // 2, record.width // 2)).astype(
            np.dtype(record.dtype), copy=False)
    return arr.reshape(shape).astype(np.dtype(record.dtype), copy=True)


#: GenICam Bayer names (the pattern's top-left 2 x 2, row by row) -> OpenCV's name of the same
#: pattern: OpenCV names a pattern after its second row (COLOR_BayerBG2RGB converts R G / G B);
#: checked in tests.
_CV_BAYER = {"BayerRG": "BayerBG", "BayerGR": "BayerGB", "BayerGB": "BayerGR", "BayerBG": "BayerRG"}


def bayer_conversion(pixel_format: str, to: str = "RGB") -> int | None:
    """OpenCV's ``cvtColor`` code from a GenICam Bayer format (``BayerRG8``, ``BayerGB12``, ...)
    to ``'RGB'`` or ``'GRAY'`` (bilinear demosaicing); None for a format that is not Bayer."""
    import cv2

    name = _CV_BAYER.get(pixel_format[:7])
    return None if name is None else int(getattr(cv2, f"COLOR_{name}2{to}"))


def demosaic(image: np.ndarray, pixel_format: str, to: str = "RGB") -> np.ndarray:
    """(H, W, 3) RGB (or (H, W) grey with ``to='GRAY'``) from an (H, W) Bayer mosaic of a
    GenICam ``pixel_format`` (OpenCV bilinear demosaicing: each photosite keeps its value)."""
    import cv2

    code = bayer_conversion(pixel_format, to)
    if code is None or image.ndim != 2:
        raise ShapeError(f"cannot demosaic a {pixel_format} image of shape {image.shape}")
    return cv2.cvtColor(np.ascontiguousarray(image), code)
