"""Resuming an interrupted calibration (calibrate.resume): the detections saved in chunks come
back bit for bit, an image changed since is detected again, a broken chunk is ignored. The
command killed part-way is tests/test_rerun_equality.py."""

from __future__ import annotations

import os
import shutil

import numpy as np
import pytest

from calibrate import detect as detect_mod
from calibrate import resume
from calibrate.detect import DetectionConfig, detect_capture
from rig.boards import read_board


@pytest.fixture(scope="module")
def items(capture512):
    """The first 40 images of the capture (CHUNK is 32: one full chunk and one partial)."""
    paths = sorted(capture512.glob("cam0[0-1]/*.png"))[:40]
    return [(p, p.parent.name, p.stem) for p in paths]


def _same(a, b) -> None:
    (da, wa, sa), (db, wb, sb) = a, b
    assert wa == wb and sa == sb and len(da) == len(db)
    for x, y in zip(da, db):
        assert (x.camera, x.frame, x.image_size, x.rejected, x.unrefined) == (
            y.camera, y.frame, y.image_size, y.rejected, y.unrefined)
        for f in ("ids", "uv", "sigma_px"):
            u, v = getattr(x, f), getattr(y, f)
            assert u.dtype == v.dtype and np.array_equal(u, v), f


def test_saved_detections_come_back_bit_for_bit_without_detecting(items, capture512, tmp_path,
                                                                  monkeypatch):
    board = read_board(capture512 / "board.yaml")
    cfg = DetectionConfig()
    fresh = detect_capture(items, board, cfg, workers=1, progress=False)
    assert fresh[0], "no board found in the first images"
    state = tmp_path / ".calibration.yaml.partial"
    resume.begin(state, {"x": 1})
    first = detect_capture(items, board, cfg, workers=1, progress=False,
                           cache=resume.DetectionCache(state))
    _same(first, fresh)
    assert len(list(state.glob("detections-*.npz"))) == 2  # 32 + 8

    def no_detection(_job):
        raise AssertionError("detected again")

    monkeypatch.setattr(detect_mod, "_detect_item", no_detection)
    again = detect_capture(items, board, cfg, workers=1, progress=False,
                           cache=resume.DetectionCache(state))
    _same(again, fresh)


def test_a_changed_image_and_a_broken_chunk_are_detected_again(items, capture512, tmp_path,
                                                               monkeypatch):
    board = read_board(capture512 / "board.yaml")
    copies = []
    for p, cam, frame in items:  # the shared capture stays untouched
        (tmp_path / cam).mkdir(exist_ok=True)
        shutil.copy2(p, tmp_path / cam / p.name)
        copies.append((tmp_path / cam / p.name, cam, frame))
    items = copies
    state = tmp_path / ".calibration.yaml.partial"
    assert resume.begin(state, {"x": 1}) is False
    detect_capture(items, board, workers=1, progress=False, cache=resume.DetectionCache(state))
    assert resume.begin(state, {"x": 1}) is True  # same settings: the chunks stay
    assert len(list(state.glob("detections-*.npz"))) == 2
    chunks = sorted(state.glob("detections-*.npz"))
    chunks[1].write_bytes(chunks[1].read_bytes()[:100])  # torn: its 8 images again
    touched = items[3][0]
    st = os.stat(touched)
    os.utime(touched, ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))  # "changed"
    seen = []
    real = detect_mod._detect_item

    def counting(job):
        seen.append(job[0])
        return real(job)

    monkeypatch.setattr(detect_mod, "_detect_item", counting)
    detect_capture(items, board, workers=1, progress=False, cache=resume.DetectionCache(state))
    assert seen == [touched] + [p for p, _, _ in items[32:]]
    assert resume.begin(state, {"x": 2}) is False  # other settings start over
    assert not list(state.glob("detections-*.npz"))


@pytest.fixture(scope="module")
def videos(capture512, tmp_path_factory):
    """Two cameras of the capture as videos (20 frames each, the board moving in every one)."""
    pytest.importorskip("av")
    from tests.calibrate.test_video_input import capture_frames, write_video

    root = tmp_path_factory.mktemp("resume-video")
    for cam in ("cam00", "cam01"):
        write_video(root / f"{cam}.mp4", capture_frames(capture512, cam))
    return root


def test_video_detections_come_back_bit_for_bit_without_detecting(videos, capture512,
                                                                  tmp_path, monkeypatch):
    from calibrate import video as video_mod
    from rig.formats.frames import VideoSource

    board = read_board(capture512 / "board.yaml")
    copy = tmp_path / "videos"  # the shared videos stay untouched
    shutil.copytree(videos, copy)

    def detect(cache=None, workers=1):
        src = VideoSource(copy)
        try:
            vd = video_mod.detect_video(src, board, workers=workers, progress=False, cache=cache)
        finally:
            src.close()
        return vd.detections, vd.warnings, vd.image_sizes

    fresh = detect()
    assert fresh[0], "no board found in the videos"
    state = tmp_path / ".calibration.yaml.partial"
    resume.begin(state, {"x": 1})
    _same(detect(resume.DetectionCache(state), workers=2), fresh)  # the pool's order too
    assert len(list(state.glob("detections-*.npz"))) == 2  # 40 frames: 32 + 8

    def no_detection(_job):
        raise AssertionError("detected again")

    real = video_mod._detect_job
    monkeypatch.setattr(video_mod, "_detect_job", no_detection)
    _same(detect(resume.DetectionCache(state)), fresh)
    # a video changed since (its modification time) is detected again, the other not
    st = os.stat(copy / "cam01.mp4")
    os.utime(copy / "cam01.mp4", ns=(st.st_atime_ns, st.st_mtime_ns + 1_000_000))
    seen = []
    monkeypatch.setattr(video_mod, "_detect_job", lambda job: seen.append(job[1]) or real(job))
    _same(detect(resume.DetectionCache(state)), fresh)
    assert seen == ["cam01"] * 20
