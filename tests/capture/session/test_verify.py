"""``verify``: the index rebuilt from self-describing chunks, exact per-camera reports, torn
tails, index lag, corruption with resynchronisation, repair; and the PNG export."""

from __future__ import annotations

import json

import cv2
import numpy as np
import pytest

from capture.session.export import export_images, parse_frame_range
from capture.session.verify import verify_session
from rig.errors import ConfigError
from rig.formats.session import (
    FRAME_HEADER_SIZE,
    INDEX_RECORD_SIZE,
    CameraInfo,
    SessionWriter,
    open_session,
)

H, W = 24, 32


def write_session(path, n=20, gaps=(7, 8), cams=("cam00", "cam01")):
    rng = np.random.default_rng(2)
    imgs = {}
    with SessionWriter(path, list(cams), host="h", frame_rate_hz=100.0) as w:
        for cam in cams:
            for ti in range(n):
                if ti in gaps and cam == "cam01":
                    continue
                imgs[(cam, ti)] = rng.integers(0, 256, (H, W), dtype=np.uint8)
                w.write(cam, ti, imgs[(cam, ti)])
    man = path / "parts" / "h" / "manifest.json"
    m = json.loads(man.read_text())
    m["frames_expected"] = n
    man.write_text(json.dumps(m))
    return imgs


def test_consistent_session_reports_exactly_what_exists(tmp_path):
    write_session(tmp_path / "s")
    r = verify_session(tmp_path / "s")
    assert r.ok, r.problems
    by = {c.camera: c for c in r.cameras}
    assert (by["cam00"].frames, by["cam00"].trigger_ranges, by["cam00"].missing_ranges) == (
        20, [[0, 19]], [])
    assert (by["cam01"].frames, by["cam01"].trigger_ranges, by["cam01"].missing_ranges) == (
        18, [[0, 6], [9, 19]], [[7, 8]])
    assert r.expected == 20
    assert "consistent" in r.text() and "cam01: 7-8" in r.text()


def test_torn_tail_and_index_lag_are_detected_and_repaired(tmp_path):
    imgs = write_session(tmp_path / "s")
    folder = tmp_path / "s" / "cameras" / "cam00"
    chunk, index = folder / "chunk-000000.sfr", folder / "index.bin"
    # a crash: the last record is torn, the index lags by one more record
    chunk.write_bytes(chunk.read_bytes()[:-(W * H // 2)])
    index.write_bytes(index.read_bytes()[:-2 * INDEX_RECORD_SIZE])
    r = verify_session(tmp_path / "s")
    assert not r.ok
    text = "\n".join(r.problems)
    assert "torn tail" in text and "lags the chunks by 1 record" in text
    assert {c.camera: c.frames for c in r.cameras}["cam00"] == 19  # frame 19 is torn
    fixed = verify_session(tmp_path / "s", repair=True)
    assert fixed.ok, fixed.problems
    assert any("cut" in x for x in fixed.repaired)
    assert chunk.stat().st_size == 160 + 19 * (FRAME_HEADER_SIZE + W * H)
    with open_session(tmp_path / "s") as s:
        assert s.trigger_indices("cam00").tolist() == list(range(19))
        np.testing.assert_array_equal(s.read("cam00", 18), imgs[("cam00", 18)])


@pytest.mark.parametrize("kept", [0, 1, 100, 159])
@pytest.mark.parametrize("chunk_no", [0, 1])
def test_killed_while_creating_a_chunk(tmp_path, kept, chunk_no):
    """The recorder died between creating a chunk file and finishing its 160-byte header."""
    imgs = write_session(tmp_path / "s")
    folder = tmp_path / "s" / "cameras" / "cam00"
    first = folder / "chunk-000000.sfr"
    if chunk_no == 0:  # the camera's first chunk: no record was written, none indexed
        first.write_bytes(first.read_bytes()[:kept])
        (folder / "index.bin").write_bytes(b"")
    else:  # a rollover
        (folder / "chunk-000001.sfr").write_bytes(first.read_bytes()[:kept])
    r = verify_session(tmp_path / "s")
    assert any("no valid chunk header" in p for p in r.problems), r.problems
    fixed = verify_session(tmp_path / "s", repair=True)
    assert fixed.ok, fixed.problems
    assert any("removed (no whole chunk header)" in x for x in fixed.repaired)
    with open_session(tmp_path / "s") as s:
        want = [] if chunk_no == 0 else list(range(20))
        assert s.trigger_indices("cam00").tolist() == want
        if want:
            np.testing.assert_array_equal(s.read("cam00", 19), imgs[("cam00", 19)])


def test_corruption_in_the_middle_resynchronises(tmp_path):
    write_session(tmp_path / "s")
    chunk = tmp_path / "s" / "cameras" / "cam00" / "chunk-000000.sfr"
    data = bytearray(chunk.read_bytes())
    rec = FRAME_HEADER_SIZE + W * H
    data[160 + 5 * rec + 30] ^= 0xFF          # header of frame 5: record lost, rest found
    data[160 + 9 * rec + FRAME_HEADER_SIZE + 3] ^= 0xFF  # a pixel of frame 9: checksum
    chunk.write_bytes(bytes(data))
    r = verify_session(tmp_path / "s")
    text = "\n".join(r.problems)
    assert "corrupt bytes at offset" in text and "checksum mismatch" in text
    c0 = {c.camera: c for c in r.cameras}["cam00"]
    assert c0.trigger_ranges == [[0, 4], [6, 8], [10, 19]]
    fixed = verify_session(tmp_path / "s", repair=True)
    # corruption cannot be repaired away: still reported, but the index no longer serves it
    assert not fixed.ok and all("corrupt" in p or "checksum" in p for p in fixed.problems)
    with open_session(tmp_path / "s") as s:
        assert s.trigger_indices("cam00").tolist() == [0, 1, 2, 3, 4, 6, 7, 8, *range(10, 20)]


def test_crashed_part_is_reported_and_marked_recovered(tmp_path):
    write_session(tmp_path / "s")
    man = tmp_path / "s" / "parts" / "h" / "manifest.json"
    m = json.loads(man.read_text())
    m.update(status="recording", trigger={"rate_hz": 100.0})
    man.write_text(json.dumps(m))
    r = verify_session(tmp_path / "s")
    assert r.problems == ["part 'h' is still marked 'recording': the recorder was killed or "
                          "crashed (verify --repair marks it 'recovered')"]
    fixed = verify_session(tmp_path / "s", repair=True)
    assert fixed.ok and fixed.parts == {"h": "recovered"}
    assert (tmp_path / "s" / "parts" / "h" / "diagnostics.txt").is_file()


def test_export_writes_pngs_named_by_trigger_index(tmp_path):
    rng = np.random.default_rng(3)
    bayer = rng.integers(0, 256, (H, W), dtype=np.uint8)
    rgb = rng.integers(0, 256, (H, W, 3), dtype=np.uint8)
    with SessionWriter(tmp_path / "s", [CameraInfo("b", (W, H), "BayerRG8"), "c"],
                       host="h") as w:
        for ti in (0, 2, 3, 10):
            w.write("b", ti, bayer)
            w.write("c", ti, rgb)
    with open_session(tmp_path / "s") as s:
        counts = export_images(s, tmp_path / "out", frames=parse_frame_range("1:10"))
        assert counts == {"b": 2, "c": 2}
        assert sorted(p.name for p in (tmp_path / "out" / "c").iterdir()) == [
            "000002.png", "000003.png"]
        back = cv2.imread(str(tmp_path / "out" / "c" / "000002.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(back[..., ::-1], rgb)  # RGB order kept
        assert cv2.imread(str(tmp_path / "out" / "b" / "000003.png")).shape == (H, W, 3)
        with pytest.raises(ConfigError, match="not empty"):
            export_images(s, tmp_path / "out")
        raw = export_images(s, tmp_path / "raw", cameras=["b"], raw=True)
        assert raw == {"b": 4}
        back = cv2.imread(str(tmp_path / "raw" / "b" / "000010.png"), cv2.IMREAD_UNCHANGED)
        np.testing.assert_array_equal(back, bayer)
        with pytest.raises(ConfigError, match="no cameras"):
            export_images(s, tmp_path / "x", cameras=["zz"])


@pytest.mark.parametrize("text, want", [("3:7", (3, 7)), ("5:", (5, None)), (":4", (None, 4)),
                                        ("9", (9, 10)), (None, (None, None))])
def test_frame_ranges(text, want):
    assert parse_frame_range(text) == want


def test_bad_frame_range():
    with pytest.raises(ConfigError, match="--frames"):
        parse_frame_range("a:b")
