"""Frame payload codecs of a session (docs/session-format.md): none, zstd, zstd on the four Bayer
planes; and the colour conversion of frames recorded as they arrive: the demosaicing of Bayer
frames (GenICam pattern names to OpenCV's) and the conversion of packed 4:2:2 (``YUV422_8``)."""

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


def is_yuv422(pixel_format: str) -> bool:
    return pixel_format == "YUV422_8"


def _check_yuv422(image: np.ndarray) -> None:
    if image.ndim != 3 or image.shape[2] != 2 or image.dtype != np.uint8 or image.shape[1] % 2:
        raise ShapeError(f"expected an (H, W, 2) uint8 YUV422_8 frame of even width, got "
                         f"{image.shape} {image.dtype}")


def yuv422_to_rgb(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) uint8 RGB of an (H, W, 2) ``YUV422_8`` frame (BT.601 limited range, each
    chroma sample repeated over its pair of pixels: OpenCV's ``COLOR_YUV2RGB_YUYV``)."""
    import cv2

    _check_yuv422(image)
    return cv2.cvtColor(np.ascontiguousarray(image), cv2.COLOR_YUV2RGB_YUYV)


def yuv422_luma(image: np.ndarray) -> np.ndarray:
    """(H, W) float32 luma of an (H, W, 2) ``YUV422_8`` frame in full-range 8-bit code values
    (limited range 16-235 expanded to 0-255, not rounded): the ``Y`` that
    :func:`yuv422_to_rgb` converts from, as :func:`rig.formats.frames.luma_codes` gives it
    for a decoded video frame."""
    _check_yuv422(image)
    return (image[..., 0].astype(np.float32) - np.float32(16.0)) * np.float32(255.0 / 219.0)


def to_rgb(image: np.ndarray, pixel_format: str) -> np.ndarray:
    """A frame as recorded in ``pixel_format`` as RGB: Bayer demosaiced (:func:`demosaic`),
    ``YUV422_8`` converted (:func:`yuv422_to_rgb`); other formats unchanged ((H, W) grey,
    (H, W, 3) RGB)."""
    if is_bayer(pixel_format):
        return demosaic(image, pixel_format)
    if is_yuv422(pixel_format):
        return yuv422_to_rgb(image)
    return image


def demosaic(image: np.ndarray, pixel_format: str, to: str = "RGB") -> np.ndarray:
    """(H, W, 3) RGB (or (H, W) grey with ``to='GRAY'``) from an (H, W) Bayer mosaic of a
    GenICam ``pixel_format`` (OpenCV bilinear demosaicing: each photosite keeps its value)."""
    import cv2

    code = bayer_conversion(pixel_format, to)
    if code is None or image.ndim != 2:
        raise ShapeError(f"cannot demosaic a {pixel_format} image of shape {image.shape}")
    return cv2.cvtColor(np.ascontiguousarray(image), code)
