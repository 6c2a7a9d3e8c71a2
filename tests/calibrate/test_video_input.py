"""``studio calibrate CAPTURE`` with ``CAPTURE/<camera>.mp4``: the rendered capture written as
videos (every frame twice, as a camera recording faster than the board moves) calibrates
against the truth with the repeated frames skipped; caliscope's ``timestamps.csv`` matches
frames by sync index; bad input is a one-line error naming the file."""

from __future__ import annotations

import re
from pathlib import Path

import cv2
import numpy as np
import pytest

from calibrate.evaluate import compare_to_truth
from calibrate.pipeline import CalibrationConfig, calibrate_capture
from calibrate.video import FrameSampling, motion, motion_image
from rig.boards import read_board
from rig.cli.main import main
from rig.formats.frames import VideoSource, open_frames
from rig.formats.studio import read_calibration

av = pytest.importorskip("av")

#: the loose whole-chain bounds of tests/calibrate/test_cli.py (512 px, 6-7 views a camera)
CLI_TRI_MM, CLI_CENTRE_MM = 1.0, 30.0
#: lossless luma through full -> limited range (encoder) -> full (decoder): +-1 grey level
ROUND_TRIP_GREY = 1
#: a board shifted by this much counts as moved (FrameSampling's default: about 0.5 px)
MOVED_PX = 1.0


def write_video(path: Path, frames: list[np.ndarray], codec: str = "libx264",
                rate: int = 30) -> None:
    """Grey frames (H, W) uint8 as a yuv420p video; libx264 at qp 0 keeps the luma exact up
    to the range conversion."""
    h, w = frames[0].shape
    with av.open(str(path), "w") as out:
        st = out.add_stream(codec, rate=rate)
        cc = st.codec_context
        cc.width, cc.height, cc.pix_fmt = w, h, "yuv420p"
        if codec == "libx264":
            cc.options = {"qp": "0", "preset": "ultrafast"}
        for g in frames:
            frame = av.VideoFrame.from_ndarray(g, format="gray").reformat(format="yuv420p")
            for packet in st.encode(frame):
                out.mux(packet)
        for packet in st.encode():
            out.mux(packet)


def capture_frames(capture: Path, camera: str) -> list[np.ndarray]:
    files = sorted((capture / camera).glob("*.png"))
    return [cv2.imread(str(f), cv2.IMREAD_GRAYSCALE) for f in files]


@pytest.fixture(scope="module")
def video_capture(capture512, tmp_path_factory):
    """capture512 as CAPTURE/<camera>.mp4, each of its 20 frames written twice."""
    root = tmp_path_factory.mktemp("video") / "capture"
    root.mkdir()
    for cam in read_calibration(capture512 / "ground_truth" / "calibration.yaml").names:
        frames = capture_frames(capture512, cam)
        write_video(root / f"{cam}.mp4", [g for g in frames for _ in range(2)])
    return root


def test_videos_calibrate_against_the_truth_with_repeated_frames_skipped(capture512,
                                                                         video_capture):
    board = read_board(capture512 / "board.yaml")
    res = calibrate_capture(video_capture, board, CalibrationConfig(), workers=2,
                            progress=False)
    truth = read_calibration(capture512 / "ground_truth" / "calibration.yaml")
    assert res.rig.names == truth.names
    acc = compare_to_truth(res.rig, truth)
    assert acc.triangulation_rms_mm < CLI_TRI_MM and acc.center_error_max_mm < CLI_CENTRE_MM
    # the second copy of each frame did not move: only the first is searched
    assert any("searched in 20 of 40 frame sets" in n for n in res.notes)
    assert {int(d.frame) % 2 for d in res.detections} == {0}
    # every frame decoded once, the kept sets' frames searched; frames without the board end
    # at the quick test, never one where the board was found
    (counts,) = [n for n in res.notes if n.startswith("video frames:")]
    decoded, searched, quick, views = map(int, re.findall(r"\d+", counts))
    assert (decoded, searched, views) == (6 * 40, 6 * 20, len(res.detections))
    assert 0 < quick <= searched - views
    every = calibrate_capture(video_capture, board, CalibrationConfig(
        sampling=FrameSampling(min_motion=0)), workers=1, progress=False)
    assert len(every.detections) == 2 * len(res.detections)


def test_luma_read_is_pyav_grey_and_the_round_trip_is_lossless(capture512, tmp_path):
    frames = capture_frames(capture512, "cam01")[:3]
    write_video(tmp_path / "cam01.mp4", frames)
    src = VideoSource(tmp_path / "cam01.mp4")
    assert src.cameras == ["cam01"] and list(src.frames()) == [0, 1, 2]
    assert src.image_size("cam01") == (512, 512)
    with av.open(str(tmp_path / "cam01.mp4")) as f:
        pyav = [fr.to_ndarray(format="gray") for fr in f.decode(video=0)]
    for i, g in enumerate(frames):
        y = src.read_gray("cam01", i)
        assert np.array_equal(y, pyav[i])  # the fast luma path is swscale's grey exactly
        assert np.abs(y.astype(int) - g).max() <= ROUND_TRIP_GREY
    assert np.abs(src.read_gray("cam01", 0).astype(int) - frames[0]).max() <= ROUND_TRIP_GREY
    src.close()


def test_timestamps_file_matches_frames_by_sync_index(capture512, tmp_path):
    """caliscope's layout: cam_id numbers, per-camera frame_index counting from when the
    camera started, a camera that dropped a frame."""
    frames = capture_frames(capture512, "cam01")[:4]
    for cam in ("cam_0", "cam_1"):
        write_video(tmp_path / f"{cam}.mp4", frames)
    rows = ["sync_index,cam_id,frame_index,frame_time"]
    for s in range(4):  # cam_0's frames are numbered from 10, cam_1's from 3
        rows.append(f"{s + 50},0,{s + 10},{s / 30:.4f}")
        if s != 2:  # cam_1 dropped sync index 52: its third decoded frame is sync index 53
            rows.append(f"{s + 50},1,{3 + (s if s < 2 else s - 1)},{s / 30:.4f}")
    (tmp_path / "timestamps.csv").write_text("\n".join(rows) + "\n")
    src = open_frames(tmp_path)
    assert isinstance(src, VideoSource) and src.cameras == ["cam_0", "cam_1"]
    assert list(src.frames()) == [50, 51, 52, 53]
    assert not src.has("cam_1", 52) and src.has("cam_0", 52)
    assert src.position("cam_0", 53) == 3 and src.position("cam_1", 53) == 2
    assert np.abs(src.read_gray("cam_1", 53).astype(int) - frames[2]).max() <= ROUND_TRIP_GREY
    src.close()


def test_a_still_frame_set_has_no_motion_and_a_moved_board_has(capture512):
    frames = capture_frames(capture512, "cam01")
    g = max(frames, key=lambda f: cv2.Laplacian(f, cv2.CV_32F).var())  # the fullest view
    samp = FrameSampling()
    moved = cv2.warpAffine(g, np.float32([[1, 0, MOVED_PX], [0, 1, 0]]), g.shape[::-1],
                           borderMode=cv2.BORDER_REPLICATE)
    assert motion(motion_image(g, samp), motion_image(g, samp), samp) == 0.0
    assert motion(motion_image(g, samp), motion_image(moved, samp), samp) >= samp.min_motion


def run(capsys, *args) -> tuple[int, str, str]:
    code = main(["calibrate", *map(str, args)])
    out, err = capsys.readouterr()
    return code, out, err


@pytest.mark.parametrize("case", ["unreadable video", "unknown camera id", "past the end",
                                  "missing column", "unlisted video"])
def test_bad_video_input_is_one_line_naming_the_file(capture512, tmp_path, capsys, case):
    frames = capture_frames(capture512, "cam01")[:2]
    for cam in ("cam_0", "cam_1"):
        write_video(tmp_path / f"{cam}.mp4", frames)
    ts = tmp_path / "timestamps.csv"
    rows = ["sync_index,cam_id,frame_index,frame_time", "0,0,0,0.0", "0,1,0,0.0",
            "1,0,1,0.1", "1,1,1,0.1"]
    named = ts
    if case == "unreadable video":
        named = tmp_path / "cam_1.mp4"
        named.write_bytes(b"\x00not a video at all" * 50)
    elif case == "unknown camera id":
        rows.append("2,7,2,0.2")
    elif case == "past the end":
        rows.append("2,1,5,0.2")
    elif case == "missing column":
        rows = [r.split(",", 1)[1] for r in rows]
    elif case == "unlisted video":
        write_video(tmp_path / "cam_2.mp4", frames)
    ts.write_text("\n".join(rows) + "\n")
    out = tmp_path / "calibration.yaml"
    code, _o, err = run(capsys, tmp_path, "--board", capture512 / "board.yaml", "-o", out,
                        "--workers", "1")
    assert code == 2, err
    assert str(named) in err and "Traceback" not in err
    assert len(err.strip().splitlines()) == 1 and not out.exists()


def test_camera_folders_of_one_video_each(capture512, tmp_path, capsys):
    """``CAPTURE/<camera>/<name>.mp4``: the folder names the camera; two videos in one camera
    folder are a one-line error naming the folder."""
    frames = capture_frames(capture512, "cam01")[:2]
    for cam in ("cam2", "cam10"):
        (tmp_path / cam).mkdir()
        write_video(tmp_path / cam / "take.mp4", frames)
    src = open_frames(tmp_path)
    assert isinstance(src, VideoSource) and src.cameras == ["cam2", "cam10"]
    assert list(src.frames()) == [0, 1]
    src.close()
    write_video(tmp_path / "cam10" / "take2.mp4", frames)
    code, _o, err = run(capsys, tmp_path, "--board", capture512 / "board.yaml", "-o",
                        tmp_path / "calibration.yaml", "--workers", "1")
    assert code == 2 and str(tmp_path / "cam10") in err and "one recording" in err
    assert len(err.strip().splitlines()) == 1
