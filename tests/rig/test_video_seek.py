"""rig.formats.frames.VideoSource reads any frame in any order: the same pixels as decoding the
video from its start, by seeking to the key frame before far jumps (and by decoding from the
start where the stream's timestamps cannot address its frames)."""

from __future__ import annotations

from pathlib import Path

import av
import numpy as np
import pytest

from rig.formats.frames import VideoSource

N = 150


def _frames(seed: int = 0) -> list[np.ndarray]:
    """(48, 64, 3) frames that differ from each other everywhere (noise and a frame counter)."""
    rng = np.random.default_rng(seed)
    out = []
    for i in range(N):
        img = rng.integers(0, 255, (48, 64, 3), dtype=np.uint8)
        img[:8] = i
        out.append(img)
    return out


def _write(path: Path, codec: str, options: dict[str, str], fmt: str | None = None) -> None:
    with av.open(str(path), "w", format=fmt) as out:
        st = out.add_stream(codec, rate=25)
        cc = st.codec_context
        cc.width, cc.height, cc.pix_fmt = 64, 48, "yuv420p"
        cc.options = options
        for img in _frames():
            for packet in st.encode(av.VideoFrame.from_ndarray(img, format="rgb24")
                                    .reformat(format="yuv420p")):
                out.mux(packet)
        for packet in st.encode():
            out.mux(packet)


def _decoded(path: Path) -> list[np.ndarray]:
    with av.open(str(path)) as c:
        return [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]


@pytest.mark.parametrize("name, codec, options, fmt, seekable", [
    ("gop12_bframes.mp4", "libx264", {"g": "12", "bf": "3", "crf": "20"}, None, True),
    ("gop30.mkv", "libx264", {"g": "30", "bf": "0", "crf": "20"}, None, True),
    ("mpeg4.avi", "mpeg4", {"g": "10"}, None, True),
    # an elementary stream has no timestamps to seek by: decoded from its start instead
    ("raw.h264", "libx264", {"g": "12", "bf": "2"}, "h264", False),
])
def test_random_access_equals_decoding_in_order(tmp_path, name, codec, options, fmt, seekable
                                                ) -> None:
    path = tmp_path / name
    _write(path, codec, options, fmt)
    truth = _decoded(path)
    assert len(truth) == N
    video = VideoSource(path)
    cam = video.cameras[0]
    if video.frames().size != N:  # the elementary stream's frame count is decoded, not stored
        pytest.fail(f"{name}: {video.frames().size} frames")
    order = np.random.default_rng(1).permutation(N)
    for i in [*order[:40], 0, N - 1, 5, 6, 7, 140, 3, 100, 101]:
        assert np.array_equal(video.read_rgb(cam, int(i)), truth[int(i)]), (name, i)
    assert video.seekable(cam) is seekable
    video.close()
