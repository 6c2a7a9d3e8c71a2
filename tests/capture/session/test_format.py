"""The session format: writer/reader round trips (bytes identical, Bayer split + zstd lossless),
multi-host merge by trigger index, demosaicing against an independent mosaic, bad input."""

from __future__ import annotations

import json

import numpy as np
import pytest

from rig.errors import ConfigError, FileFormatError, ShapeError
from rig.formats.session import (
    FRAME_HEADER_SIZE,
    CameraInfo,
    FrameRecord,
    SessionWriter,
    bayer_merge,
    bayer_split,
    codec_for,
    demosaic,
    open_session,
    to_rgb,
    yuv422_luma,
    yuv422_to_rgb,
)

SIZE = (40, 30)  # (width, height)


def random_image(rng, fmt: str) -> np.ndarray:
    w, h = SIZE
    if fmt in ("Mono16", "BayerRG16"):
        return rng.integers(0, 2**16, (h, w), dtype=np.uint16)
    if fmt == "RGB8":
        return rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    if fmt == "YUV422_8":
        return rng.integers(0, 256, (h, w, 2), dtype=np.uint8)
    return rng.integers(0, 256, (h, w), dtype=np.uint8)


@pytest.mark.parametrize("compress", ["none", "zstd"])
def test_round_trip_is_bytes_identical(tmp_path, compress):
    rng = np.random.default_rng(0)
    fmts = ["Mono8", "Mono16", "RGB8", "BayerRG8", "BayerGB8", "BayerRG16", "YUV422_8"]
    cams = [f"c{i}" if not f.startswith(("Bayer", "YUV")) else CameraInfo(f"c{i}", SIZE, f)
            for i, f in enumerate(fmts)]
    written = {}
    with SessionWriter(tmp_path / "s", cams, host="h", compress=compress, take="t1",
                       subject="anna", frame_rate_hz=50.0) as w:
        for i, fmt in enumerate(fmts):
            for ti in (0, 1, 2, 5, 9):  # a gap stays a gap
                img = random_image(rng, fmt)
                written[(f"c{i}", ti)] = img
                w.write(f"c{i}", ti, img, device_frame_id=1000 + ti,
                        device_timestamp_ns=7 * ti + 3, host_ns=11 * ti,
                        status="incomplete" if ti == 5 else "ok")
    with open_session(tmp_path / "s") as s:
        assert s.cameras == [f"c{i}" for i in range(len(fmts))]
        assert s.frames().tolist() == [0, 1, 2, 5, 9]
        for (cam, ti), img in written.items():
            got = s.read(cam, ti)
            assert got.dtype == img.dtype and got.shape == img.shape
            assert got.tobytes() == img.tobytes()
            rec = s.record(cam, ti)
            assert (rec.device_frame_id, rec.device_timestamp_ns, rec.host_ns) == (
                1000 + ti, 7 * ti + 3, 11 * ti)
            assert rec.status == ("incomplete" if ti == 5 else "ok")
        yuv = written[("c6", 0)]
        assert s.camera_info("c6").pixel_format == "YUV422_8"
        np.testing.assert_array_equal(s.read("c6", 0, demosaic=True), yuv422_to_rgb(yuv))
        codecs = {c: s.camera_info(c).codec for c in s.cameras}
        assert s.manifest["take"] == "t1" and s.manifest["subject"] == "anna"
        assert s.manifest["parts"]["h"]["software"]["name"] == "studio-suite"
        assert s.manifest["start_time_utc"]
    if compress == "zstd":
        assert codecs["c3"] == codecs["c4"] == codecs["c5"] == "zstd-bayer4"
        assert codecs["c0"] == "zstd"
    else:
        assert set(codecs.values()) == {"none"}


def test_bayer_split_is_an_exact_inverse_and_odd_sizes_fall_back():
    img = np.arange(6 * 8, dtype=np.uint16).reshape(6, 8)
    planes = bayer_split(img)
    assert planes.shape == (4, 3, 4)
    np.testing.assert_array_equal(planes[1], img[0::2, 1::2])
    np.testing.assert_array_equal(bayer_merge(planes), img)
    assert codec_for("zstd", "BayerRG8", (8, 6)) == "zstd-bayer4"
    assert codec_for("zstd", "BayerRG8", (7, 6)) == "zstd"
    with pytest.raises(ConfigError, match="compress"):
        codec_for("lz4", "Mono8", (8, 6))


def mosaic(rgb: np.ndarray, pattern: str) -> np.ndarray:
    """Independent statement of the GenICam naming: the 2x2 tile read row by row."""
    out = np.zeros(rgb.shape[:2], rgb.dtype)
    for (dy, dx), ch in zip([(0, 0), (0, 1), (1, 0), (1, 1)], pattern):
        out[dy::2, dx::2] = rgb[dy::2, dx::2, "RGB".index(ch)]
    return out


@pytest.mark.parametrize("fmt, pattern", [("BayerRG8", "RGGB"), ("BayerGR8", "GRBG"),
                                          ("BayerGB8", "GBRG"), ("BayerBG8", "BGGR")])
def test_demosaic_follows_the_genicam_pattern(fmt, pattern):
    rgb = np.empty((16, 16, 3), np.uint8)
    rgb[...] = (200, 100, 30)  # a flat colour demosaics exactly away from the border
    out = demosaic(mosaic(rgb, pattern), fmt)
    np.testing.assert_array_equal(out[4:12, 4:12], rgb[4:12, 4:12])


def test_two_hosts_merge_into_one_session_by_trigger_index(tmp_path):
    rig = ["cam00", "cam01", "cam02", "cam03"]
    rng = np.random.default_rng(1)
    imgs = {}
    # host B writes first; each host writes only its own files
    for host, cams, tis in (("hostB", ["cam03", "cam02"], range(1, 6)),
                            ("hostA", ["cam00", "cam01"], range(0, 5))):
        with SessionWriter(tmp_path / "s", cams, host=host, rig_cameras=rig, take="t",
                           compress="zstd") as w:
            for cam in cams:
                for ti in tis:
                    imgs[(cam, ti)] = rng.integers(0, 256, (30, 40), dtype=np.uint8)
                    w.write(cam, ti, imgs[(cam, ti)])
    with open_session(tmp_path / "s") as s:
        assert s.cameras == rig  # rig order, not write order
        assert sorted(s.parts) == ["hostA", "hostB"]
        assert s.frames().tolist() == [0, 1, 2, 3, 4, 5]
        assert s.trigger_indices("cam02").tolist() == [1, 2, 3, 4, 5]
        for (cam, ti), img in imgs.items():
            np.testing.assert_array_equal(s.read(cam, ti), img)
        assert not s.has("cam00", 5) and s.has("cam03", 5)


def test_merge_conflicts_are_refused(tmp_path):
    img = np.zeros((30, 40), np.uint8)
    for host in ("a", "b"):
        with SessionWriter(tmp_path / "s", [f"x{host}"], host=host, take=host) as w:
            w.write(f"x{host}", 0, img)
    with pytest.raises(FileFormatError, match="disagree on take"):
        open_session(tmp_path / "s")
    with SessionWriter(tmp_path / "t", ["cam00"], host="a") as w:
        w.write("cam00", 0, img)
    (tmp_path / "t" / "parts" / "b").mkdir()
    m = json.loads((tmp_path / "t" / "parts" / "a" / "manifest.json").read_text())
    m["host"] = "b"
    (tmp_path / "t" / "parts" / "b" / "manifest.json").write_text(json.dumps(m))
    with pytest.raises(FileFormatError, match="recorded by two hosts"):
        open_session(tmp_path / "t")


def test_bad_input_names_file_and_camera(tmp_path):
    with pytest.raises(FileFormatError, match="not a session folder"):
        open_session(tmp_path)
    with pytest.raises(FileFormatError, match="not found"):
        open_session(tmp_path / "nope")
    w = SessionWriter(tmp_path / "s", ["cam00"], host="h")
    w.write("cam00", 3, np.zeros((30, 40), np.uint8))
    with pytest.raises(ConfigError, match="does not follow 3"):
        w.write("cam00", 3, np.zeros((30, 40), np.uint8))
    with pytest.raises(ShapeError, match="cam00"):
        w.write("cam00", 4, np.zeros((30, 41), np.uint8))
    with pytest.raises(ConfigError, match="not one of this writer's cameras"):
        w.write("cam09", 4, np.zeros((30, 40), np.uint8))
    w.close()
    with pytest.raises(ConfigError, match="already has a part for host 'h'"):
        SessionWriter(tmp_path / "s", ["cam01"], host="h")
    with pytest.raises(ConfigError, match="folder name"):
        SessionWriter(tmp_path / "u", ["../evil"], host="h")
    with open_session(tmp_path / "s") as s:
        with pytest.raises(ConfigError, match="no camera 'camX'"):
            s.read("camX", 3)
        with pytest.raises(KeyError, match="no frame for trigger index 2"):
            s.read("cam00", 2)


def test_reader_ignores_a_torn_index_tail_and_detects_corrupt_payloads(tmp_path):
    img = np.arange(30 * 40, dtype=np.uint8).reshape(30, 40)
    with SessionWriter(tmp_path / "s", ["cam00"], host="h") as w:
        for ti in range(3):
            rec = w.write("cam00", ti, img)
    index = tmp_path / "s" / "cameras" / "cam00" / "index.bin"
    with open(index, "ab") as fh:
        fh.write(b"\x01" * 17)  # a crash in the middle of an index record
    chunk = tmp_path / "s" / "cameras" / "cam00" / "chunk-000000.sfr"
    data = bytearray(chunk.read_bytes())
    data[rec.offset + FRAME_HEADER_SIZE + 5] ^= 0xFF  # flip a pixel of frame 2
    chunk.write_bytes(bytes(data))
    with open_session(tmp_path / "s") as s:
        assert s.trigger_indices("cam00").tolist() == [0, 1, 2]
        np.testing.assert_array_equal(s.read("cam00", 1), img)
        with pytest.raises(FileFormatError, match="checksum mismatch.*trigger index 2"):
            s.read("cam00", 2)


def test_frame_header_round_trip_and_rejects_damage():
    rec = FrameRecord(12, 65535, 131070, 10**15, 42, "incomplete", 4, 2, 64, 48, 1, "uint8",
                      "zstd", 99, 0xDEADBEEF)
    raw = rec.pack_header()
    assert len(raw) == FRAME_HEADER_SIZE
    back = FrameRecord.unpack_header(raw)
    assert back == rec
    bad = bytearray(raw)
    bad[20] ^= 1
    assert FrameRecord.unpack_header(bytes(bad)) is None
    assert FrameRecord.unpack_header(raw[:40]) is None


def test_calibration_and_studio_config_are_copied(tmp_path):
    cal = tmp_path / "calibration.yaml"
    cal.write_text("format: studio-calibration/1\n")
    cfg = tmp_path / "STUDIO.yaml"
    cfg.write_text("format: studio-config/1\n")
    with SessionWriter(tmp_path / "s", ["cam00"], host="h", calibration=cal,
                       studio_config=cfg) as w:
        w.write("cam00", 0, np.zeros((4, 4), np.uint8))
    with open_session(tmp_path / "s") as s:
        assert s.calibration_path.read_text() == cal.read_text()
        part = s.parts["h"]
        assert part["calibration"]["source"] == str(cal.resolve())
        assert len(part["calibration"]["sha256"]) == 64
        assert (s.path / "parts" / "h" / part["studio_config"]["file"]).is_file()
    with pytest.raises(FileFormatError, match="calibration file not found"):
        SessionWriter(tmp_path / "t", ["cam00"], host="h", calibration=tmp_path / "none.yaml")


def test_yuv422_converts_by_bt601_limited_range_with_each_pair_sharing_its_chroma():
    """Packed 4:2:2 (``YUV422_8``: Y0 Cb Y1 Cr) against the BT.601 equations written out
    (limited range: Y 16-235, chroma 16-240 about 128)."""
    rng = np.random.default_rng(3)
    h, w = 6, 8
    y = rng.integers(16, 236, (h, w)).astype(np.uint8)
    cb = rng.integers(16, 241, (h, w // 2)).astype(np.uint8)
    cr = rng.integers(16, 241, (h, w // 2)).astype(np.uint8)
    packed = np.empty((h, w, 2), np.uint8)
    packed[..., 0] = y
    packed[:, 0::2, 1], packed[:, 1::2, 1] = cb, cr
    yl = (y.astype(float) - 16.0) * 255.0 / 219.0
    u = np.repeat(cb.astype(float) - 128.0, 2, axis=1) * 255.0 / 224.0
    v = np.repeat(cr.astype(float) - 128.0, 2, axis=1) * 255.0 / 224.0
    kr, kb = 0.299, 0.114
    want = np.stack([yl + 2 * (1 - kr) * v,
                     yl - 2 * (1 - kb) * kb / (1 - kr - kb) * u
                     - 2 * (1 - kr) * kr / (1 - kr - kb) * v,
                     yl + 2 * (1 - kb) * u], axis=-1)
    got = yuv422_to_rgb(packed).astype(float)
    assert np.abs(got - np.clip(want, 0, 255)).max() <= 1.0
    np.testing.assert_allclose(yuv422_luma(packed), yl, atol=1e-4)
    np.testing.assert_array_equal(to_rgb(packed, "YUV422_8"), yuv422_to_rgb(packed))
    with pytest.raises(ShapeError, match="even width"):
        yuv422_to_rgb(packed[:, :7])
