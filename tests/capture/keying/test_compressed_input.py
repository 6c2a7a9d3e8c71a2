"""``studio key`` on compressed frames: videos (the same masks as the image folder for a lossless
codec; 4:2:0 H.264 keyed with the chroma rebuilt from the luma and the coding error in the noise
model, capture.keying.codec) and JPEG images, scored against the simulator's truth."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import av
import cv2
import numpy as np
import pytest

from capture.keying.codec import chroma_repeated, code_noise, is_lossy, restore_chroma
from capture.keying.sensor import tone_to_linear_lut
from rig.cli.main import main
from rig.formats.frames import VideoSource, chroma_factors, luma_codes
from rig.formats.session import CameraInfo, SessionWriter, open_session
from tests.capture.keying.conftest import CAMERAS, iou, read_mask, read_rgb
from tests.capture.keying.test_matte import MIN_IOU

N_FRAMES = 6


def write_video(path: Path, frames: list[np.ndarray], codec: str, pix_fmt: str,
                options: dict[str, str] | None = None) -> None:
    """(H, W, 3) uint8 RGB frames as a video: ``codec`` (an FFmpeg encoder) in ``pix_fmt``."""
    h, w = frames[0].shape[:2]
    with av.open(str(path), "w") as out:
        st = out.add_stream(codec, rate=25)
        cc = st.codec_context
        cc.width, cc.height, cc.pix_fmt = w, h, pix_fmt
        cc.options = options or {}
        for rgb in frames:
            frame = av.VideoFrame.from_ndarray(rgb, format="rgb24").reformat(format=pix_fmt)
            for packet in st.encode(frame):
                out.mux(packet)
        for packet in st.encode():
            out.mux(packet)


def video_take(session: Path, root: Path, codec: str, pix_fmt: str, ext: str,
               options: dict[str, str] | None = None) -> Path:
    """The session's frames as ``root/<camera><ext>`` and its plates as
    ``root/background/<camera><ext>`` (no truth)."""
    (root / "background").mkdir(parents=True)
    for cam in CAMERAS:
        frames = [read_rgb(session / cam / f"{i:06d}.png") for i in range(N_FRAMES)]
        write_video(root / f"{cam}{ext}", frames, codec, pix_fmt, options)
        plates = [read_rgb(p) for p in sorted((session / "background" / cam).glob("*.png"))]
        write_video(root / "background" / f"{cam}{ext}", plates, codec, pix_fmt, options)
    return root


def mean_iou(keyed: Path, session: Path) -> float:
    return float(np.mean([iou(read_mask(keyed / cam / f"{i:06d}.png"),
                              read_mask(session / "ground_truth" / "masks" / cam
                                        / f"{i:06d}.png"))
                          for cam in CAMERAS for i in range(N_FRAMES)]))


@pytest.fixture(scope="module")
def h264_take(small_session, tmp_path_factory) -> Path:
    """4:2:0 H.264 at crf 18 (x264's "visually lossless"), as cameras and recorders write."""
    return video_take(small_session, tmp_path_factory.mktemp("h264") / "take", "libx264",
                      "yuv420p", ".mp4", {"crf": "18", "preset": "medium"})


def test_lossless_video_keys_like_its_images(small_session, keyed, tmp_path) -> None:
    """FFV1 in RGB carries the PNGs' bytes: the same masks, file for file."""
    take = video_take(small_session, tmp_path / "ffv1", "ffv1", "bgr0", ".mkv")
    out = tmp_path / "out"
    assert main(["key", str(take), "-o", str(out), "--workers", "2"]) == 0
    report = json.loads((out / "key.json").read_text())
    assert report["keyed"] == len(CAMERAS) * N_FRAMES and report["corrupt"] == []
    assert {b["source"] for b in report["backgrounds"]} == {"plates"}
    for cam in CAMERAS:
        names = sorted(p.name for p in (out / cam).iterdir())
        assert names == [f"{i:06d}.png" for i in range(N_FRAMES)]
        for name in names:
            assert np.array_equal(read_mask(out / cam / name), read_mask(keyed / cam / name))


def test_raw_yuyv_video_keyed_against_the_truth(small_session, keyed, tmp_path) -> None:
    """Packed 4:2:2 as a V4L2 webcam sends it, stored uncompressed (FFmpeg's ``rawvideo`` in
    AVI, what ``ffmpeg -f v4l2 -c copy`` writes): no coding error, the chroma rebuilt from the
    luma bytes. Measured: 0.977 mean IoU against the PNGs' 0.980 (as decoded, the chroma
    repeated over pixel pairs: 0.968)."""
    take = video_take(small_session, tmp_path / "yuyv", "rawvideo", "yuyv422", ".avi")
    out = tmp_path / "out"
    assert main(["key", str(take), "-o", str(out), "--workers", "2"]) == 0
    report = json.loads((out / "key.json").read_text())
    assert all(b["coding_error"] == 0.0 for b in report["backgrounds"])
    images, a = mean_iou(keyed, small_session), mean_iou(out, small_session)
    assert a >= MIN_IOU and a >= images - 0.01, (images, a)


def test_mjpeg_video_keyed_against_the_truth(small_session, keyed, tmp_path) -> None:
    """Motion JPEG in AVI, what a USB webcam's MJPG mode gives recorded as it comes
    (``ffmpeg -f v4l2 -input_format mjpeg -c copy``): 4:2:2 JPEG frames, taken as lossy and
    their chroma rebuilt. Measured at a fixed quantiser of 3: 0.9775 mean IoU, 0.9530 with
    ``--codec-noise off`` (the PNGs 0.980)."""
    take = video_take(small_session, tmp_path / "mjpeg", "mjpeg", "yuvj422p", ".avi",
                      {"qmin": "3", "qmax": "3"})
    auto, off = tmp_path / "auto", tmp_path / "off"
    assert main(["key", str(take), "-o", str(auto), "--workers", "2"]) == 0
    assert main(["key", str(take), "-o", str(off), "--workers", "2", "--codec-noise", "off"]) == 0
    report = json.loads((auto / "key.json").read_text())
    assert all(b["coding_error"] == 3.0 for b in report["backgrounds"])
    images, a, o = (mean_iou(k, small_session) for k in (keyed, auto, off))
    assert a >= MIN_IOU and a >= images - 0.01 and a > o + 0.015, (images, a, o)


def write_left_sited_video(path: Path, frames: list[np.ndarray]) -> None:
    """(H, W, 3) uint8 RGB frames as H.264 4:2:0 at qp 0 with the chroma made here, sited as
    MPEG-2 and H.264 define by default: each sample on its block's first column, filtered
    [1 2 1] / 4 along the row about it and averaged over the block's 2 rows (BT.601, limited
    range)."""
    m = np.array([[65.481, 128.553, 24.966], [-37.797, -74.203, 112.0],
                  [112.0, -93.786, -18.214]]) / 255.0
    h, w = frames[0].shape[:2]
    with av.open(str(path), "w") as out:
        st = out.add_stream("libx264", rate=25)
        cc = st.codec_context
        cc.width, cc.height, cc.pix_fmt = w, h, "yuv420p"
        cc.options = {"qp": "0", "preset": "ultrafast"}
        for rgb in frames:
            ycc = rgb.astype(np.float64) @ m.T
            planes = [np.clip(np.rint(ycc[..., 0] + 16), 0, 255)]
            for k in (1, 2):
                c = np.pad(ycc[..., k], ((0, 0), (1, 1)), mode="edge")
                row = (c[:, 0:-2:2] + 2 * c[:, 1:-1:2] + c[:, 2::2]) / 4  # (H, W / 2)
                planes.append(np.clip(np.rint(row.reshape(h // 2, 2, w // 2).mean(axis=1)
                                              + 128), 0, 255))
            frame = av.VideoFrame(w, h, "yuv420p")
            for plane, a in zip(frame.planes, planes, strict=True):
                buf = np.frombuffer(plane, np.uint8).reshape(-1, plane.line_size)
                buf[: a.shape[0], : a.shape[1]] = a.astype(np.uint8)
            for packet in st.encode(frame):
                out.mux(packet)
        for packet in st.encode():
            out.mux(packet)


@pytest.fixture(scope="module")
def left_take(small_session, tmp_path_factory) -> Path:
    """The session's frames and plates as left-sited 4:2:0 H.264 (:func:`write_left_sited_video`)."""
    take = tmp_path_factory.mktemp("left") / "take"
    (take / "background").mkdir(parents=True)
    for cam in CAMERAS:
        write_left_sited_video(take / f"{cam}.mp4", [read_rgb(small_session / cam / f"{i:06d}.png")
                                                     for i in range(N_FRAMES)])
        write_left_sited_video(take / "background" / f"{cam}.mp4", [
            read_rgb(p) for p in sorted((small_session / "background" / cam).glob("*.png"))])
    return take


def test_left_sited_chroma_found_and_rebuilt(small_session, left_take, tmp_path, capsys
                                             ) -> None:
    """Chroma sited on the left column (H.264's default) is told from the first frame and
    rebuilt with a guide sited there. Measured: 0.9735 mean IoU, 0.9712 with
    ``--chroma-siting centre`` (the PNGs 0.980). A resumed run with another siting is
    refused: the background models were decoded with the first."""
    found, centred = tmp_path / "found", tmp_path / "centred"
    assert main(["key", str(left_take), "-o", str(found), "--workers", "1"]) == 0
    report = json.loads((found / "key.json").read_text())
    assert [b["chroma_siting"] for b in report["backgrounds"]] == ["left"] * len(CAMERAS)
    assert report["chroma_siting"] == "auto"
    assert main(["key", str(left_take), "-o", str(centred), "--workers", "2",
                 "--chroma-siting", "center"]) == 0
    report = json.loads((centred / "key.json").read_text())
    assert [b["chroma_siting"] for b in report["backgrounds"]] == ["centre"] * len(CAMERAS)
    a, c = mean_iou(found, small_session), mean_iou(centred, small_session)
    assert a >= MIN_IOU and a > c + 0.0015, (a, c)
    capsys.readouterr()
    assert main(["key", str(left_take), "-o", str(centred), "--workers", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "sited centre, this run left" in err[0], err
    assert main(["key", str(left_take), "-o", str(centred), "--chroma-siting", "top"]) == 2
    frames = tmp_path / "frames" / "cam00"
    frames.mkdir(parents=True)
    shutil.copy(small_session / "cam00" / "000000.png", frames / "000000.png")
    capsys.readouterr()
    assert main(["key", str(frames.parent), "-o", str(tmp_path / "x"), "--chroma-siting",
                 "left"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "is not video" in err[0], err


def test_h264_420_keyed_against_the_truth(small_session, keyed, h264_take, tmp_path, capsys
                                          ) -> None:
    """Measured: the PNGs 0.980 mean IoU; the H.264 take 0.974 as keyed by default, 0.902
    with the coding error left out of the noise model (``--codec-noise off``)."""
    auto, off = tmp_path / "auto", tmp_path / "off"
    assert main(["key", str(h264_take), "-o", str(auto), "--workers", "2"]) == 0
    assert main(["key", str(h264_take), "-o", str(off), "--workers", "2",
                 "--codec-noise", "off"]) == 0
    images, a, o = (mean_iou(k, small_session) for k in (keyed, auto, off))
    assert a >= MIN_IOU and a >= images - 0.015, (images, a, o)
    assert a > o + 0.04, (a, o)
    report = json.loads((auto / "key.json").read_text())
    gain, floor = code_noise(3.0)
    assert all(b["noise"][0] >= gain and b["noise"][1] >= floor and b["coding_error"] == 3.0
               and b["chroma_siting"] == "centre" for b in report["backgrounds"])  # swscale's
    # a resumed run keeps its models: one built with another coding error is refused
    capsys.readouterr()
    assert main(["key", str(h264_take), "-o", str(off), "--workers", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "coding error of 0 codes, this run 3" in err[0], err
    assert main(["key", str(h264_take), "-o", str(off), "--workers", "1",
                 "--codec-noise", "0"]) == 0


def test_jpeg_frames_get_the_coding_error(small_session, keyed, tmp_path) -> None:
    """The session's frames and plates as JPEG at quality 90 (OpenCV's 4:2:0). Measured: the
    PNGs 0.980 mean IoU; the JPEGs 0.975 by default (FFmpeg's decode, the chroma rebuilt from
    the luma), 0.939 with ``--codec-noise off``; decoded by libjpeg (its interpolated chroma,
    the same coding error) 0.965."""
    root, libjpeg = tmp_path / "jpeg", tmp_path / "libjpeg"
    for sub in [*CAMERAS, *(f"background/{c}" for c in CAMERAS)]:
        (root / sub).mkdir(parents=True)
        (libjpeg / sub).mkdir(parents=True)
        for p in sorted((small_session / sub).glob("*.png")):
            jpg = root / sub / f"{p.stem}.jpg"
            cv2.imwrite(str(jpg), cv2.imread(str(p)), [cv2.IMWRITE_JPEG_QUALITY, 90])
            cv2.imwrite(str(libjpeg / sub / p.name), cv2.imread(str(jpg)))
    auto, off, lib = tmp_path / "auto", tmp_path / "off", tmp_path / "lib"
    assert main(["key", str(root), "-o", str(auto), "--workers", "2"]) == 0
    assert main(["key", str(root), "-o", str(off), "--workers", "2", "--codec-noise", "off"]) == 0
    assert main(["key", str(libjpeg), "-o", str(lib), "--workers", "2", "--codec-noise", "3"]) == 0
    images, a, o, b = (mean_iou(k, small_session) for k in (keyed, auto, off, lib))
    assert a >= MIN_IOU and a >= images - 0.01 and a > o + 0.03, (images, a, o)
    assert a > b + 0.005, (a, b)


def test_truncated_jpeg_is_listed_as_corrupt(small_session, tmp_path, capsys) -> None:
    """libjpeg and FFmpeg both decode a truncated JPEG without an error (its lost rows grey):
    the missing end-of-image marker lists it as corrupt instead of keying it; a file named
    .jpg that is no JPEG is listed as one."""
    root = tmp_path / "jpeg"
    for sub in (CAMERAS[0], f"background/{CAMERAS[0]}"):
        (root / sub).mkdir(parents=True)
        for p in sorted((small_session / sub).glob("*.png"))[:3]:
            cv2.imwrite(str(root / sub / f"{p.stem}.jpg"), cv2.imread(str(p)))
    bad, junk = sorted((root / CAMERAS[0]).glob("*.jpg"))[1:3]
    data = bad.read_bytes()
    bad.write_bytes(data[: len(data) // 2])
    junk.write_bytes(b"not an image")
    out = tmp_path / "out"
    assert main(["key", str(root), "-o", str(out), "--workers", "1"]) == 1
    report = json.loads((out / "key.json").read_text())
    errors = {c["frame"]: c["error"] for c in report["corrupt"]}
    assert set(errors) == {bad.name, junk.name}, report["corrupt"]
    assert "truncated" in errors[bad.name]
    assert "not a JPEG" in errors[junk.name]
    assert report["keyed"] == 1 and not (out / CAMERAS[0] / f"{bad.stem}.png").exists()


def _edge_scene(size: int = 96) -> np.ndarray:
    """(size, size, 3) uint8: an anti-aliased skin-coloured disc and a dark bar on green."""
    ss = 4
    yy, xx = (np.mgrid[0:size * ss, 0:size * ss] + 0.5) / ss
    disc = ((xx - 40.3) ** 2 + (yy - 47.1) ** 2 < 23.0 ** 2).astype(np.float64)
    bar = ((xx > 70.6) & (xx < 83.2) & (yy > 10.4) & (yy < 88.9)).astype(np.float64)
    a_disc = disc.reshape(size, ss, size, ss).mean(axis=(1, 3))[..., None]
    a_bar = bar.reshape(size, ss, size, ss).mean(axis=(1, 3))[..., None]
    green, skin, dark = np.array([40, 150, 60.]), np.array([200, 150, 120.]), np.array([30, 25, 35.])
    img = green * (1 - a_disc) + skin * a_disc
    img = img * (1 - a_bar) + dark * a_bar
    return np.round(img).astype(np.uint8)


def test_restore_chroma_puts_the_chroma_edge_on_the_luma_edge(tmp_path) -> None:
    """4:2:0 without coding error (x264 at qp 0): the decoded colour of the edge pixels is off
    the scene's by the chroma blocks; rebuilt from the luma it is within a third of that."""
    scene = _edge_scene()
    path = tmp_path / "edge.mp4"
    write_video(path, [scene], "libx264", "yuv420p", {"qp": "0", "preset": "ultrafast"})
    video = VideoSource(path)
    assert video.codec("edge") == "h264" and is_lossy("h264") and not is_lossy("ffv1")
    rgb, luma, factors = video.read_rgb_luma("edge", 0)
    video.close()
    assert factors == (2, 2) and luma is not None
    restored = restore_chroma(rgb, luma, factors).astype(np.float64) / 257.0
    g = cv2.morphologyEx(scene.astype(np.float32).mean(-1), cv2.MORPH_GRADIENT,
                         np.ones((3, 3), np.uint8)) > 10
    before = np.abs(rgb.astype(np.float64) - scene)[g].mean()
    after = np.abs(restored - scene)[g].mean()
    assert before > 3.0 and after < before / 3, (before, after)
    # away from edges the colour stays what the decoder gave (up to its 8-bit rounding)
    flat = ~cv2.dilate(g.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    assert np.abs(restored - rgb)[flat].max() < 2.0
    assert np.abs(restored - rgb)[flat].mean() < 0.5
    # no subsampling: unchanged
    assert np.array_equal(restore_chroma(scene, luma, (1, 1)), scene.astype(np.uint16) * 257)


def test_restore_chroma_when_the_decoder_interpolated_it() -> None:
    """A 4:2:0 round trip done by hand (BT.601 full range, chroma averaged over 2x2 blocks,
    brought back by bilinear interpolation as other decoders do): detected as interpolated,
    and the edge pixels' colour error at most half the decoded one."""
    scene = _edge_scene().astype(np.float64)
    m = np.array([[0.299, 0.587, 0.114], [-0.168736, -0.331264, 0.5],
                  [0.5, -0.418688, -0.081312]])
    ycc = scene @ m.T
    h, w = scene.shape[:2]
    low = ycc[..., 1:].reshape(h // 2, 2, w // 2, 2, 2).mean(axis=(1, 3)).astype(np.float32)
    ycc[..., 1:] = cv2.resize(low, (w, h), interpolation=cv2.INTER_LINEAR)
    rgb = np.clip(np.rint(ycc @ np.linalg.inv(m).T), 0, 255).astype(np.uint8)
    luma = ycc[..., 0].astype(np.float32)
    chroma = rgb.astype(np.float32) - luma[..., None]
    assert not chroma_repeated(chroma, 2, 2)
    blocky = np.repeat(np.repeat(chroma[::2, ::2], 2, axis=0), 2, axis=1)
    assert chroma_repeated(blocky, 2, 2)
    restored = restore_chroma(rgb, luma, (2, 2)).astype(np.float64) / 257.0
    g = cv2.morphologyEx(scene.astype(np.float32).mean(-1), cv2.MORPH_GRADIENT,
                         np.ones((3, 3), np.uint8)) > 10
    before = np.abs(rgb - scene)[g].mean()
    after = np.abs(restored - scene)[g].mean()
    assert before > 2.0 and after < before / 2, (before, after)


def test_luma_and_chroma_factors_of_decoded_frames() -> None:
    rgb = _edge_scene(64)
    for fmt, factors in (("yuv420p", (2, 2)), ("yuvj420p", (2, 2)), ("yuv422p", (2, 1)),
                         ("yuv444p", (1, 1)), ("nv12", (2, 2)), ("yuv420p10le", (2, 2)),
                         ("yuyv422", (2, 1)), ("uyvy422", (2, 1)), ("nv16", (2, 1)),
                         ("nv24", (1, 1))):
        frame = av.VideoFrame.from_ndarray(rgb, format="rgb24").reformat(format=fmt)
        assert chroma_factors(frame) == factors, fmt
        y = luma_codes(frame)
        assert y is not None and y.shape == (64, 64)
        grey = frame.reformat(format="gray").to_ndarray().astype(np.float64)
        assert np.abs(y - grey).max() <= 1.0, fmt  # swscale's own grey, rounded
    assert luma_codes(av.VideoFrame.from_ndarray(rgb, format="rgb24")) is None


def test_code_noise_against_the_tone_curve() -> None:
    lut = tone_to_linear_lut("srgb", 2.2, 16).astype(np.float64)
    slope = np.gradient(lut) * 65535.0 / 255.0
    gain, floor = code_noise(3.0)
    for v in (0.005, 0.02, 0.1, 0.3, 0.7, 1.0):
        i = int(np.searchsorted(lut, v))
        exact = (3.0 * slope[i]) ** 2
        assert 0.7 <= (gain * v + floor ** 2) / exact <= 2.0, v
    assert code_noise(0.0) == (0.0, 0.0)
    g1, f1 = code_noise(1.0)
    assert gain == pytest.approx(9 * g1) and floor == pytest.approx(3 * f1)


def test_video_usage_errors(h264_take, tmp_path, capsys) -> None:
    capsys.readouterr()
    assert main(["key", str(h264_take), "-o", str(tmp_path / "o"), "--codec-noise", "-1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "--codec-noise" in err[0]
    assert main(["key", str(h264_take), "-o", str(tmp_path / "o"), "--raw"]) == 2
    assert not (tmp_path / "o" / "key.json").exists()


def test_camera_folders_of_videos_beside_plate_videos(h264_take, tmp_path) -> None:
    """``CAPTURE/<camera>/<name>.mp4`` with ``CAPTURE/background/<camera>.mp4``: background/
    is not a camera."""
    root = tmp_path / "take"
    for cam in CAMERAS:
        (root / cam).mkdir(parents=True)
        shutil.copy(h264_take / f"{cam}.mp4", root / cam / "take.mp4")
    shutil.copytree(h264_take / "background", root / "background")
    assert VideoSource(root).cameras == list(CAMERAS)
    out = tmp_path / "out"
    assert main(["key", str(root), "-o", str(out), "--workers", "1", "--cameras", "cam01"]) == 0
    report = json.loads((out / "key.json").read_text())
    assert report["cameras"] == ["cam01"] and report["backgrounds"][0]["source"] == "plates"


def test_plates_of_another_size_are_refused(h264_take, tmp_path, capsys) -> None:
    """A plate video at another resolution: one line naming the camera, exit 2, no model."""
    root = tmp_path / "take"
    shutil.copytree(h264_take, root)
    plate = np.full((240, 320, 3), (40, 150, 60), np.uint8)
    write_video(root / "background" / "cam01.mp4", [plate, plate], "libx264", "yuv420p")
    out = tmp_path / "out"
    capsys.readouterr()
    assert main(["key", str(root), "-o", str(out), "--workers", "1"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "'cam01'" in err[0] and "320x240" in err[0], err
    assert not (out / "background" / "cam01.npz").exists()
    assert not (out / "key.json").exists()


def test_restore_chroma_on_real_h264_footage() -> None:
    """A frame of a real H.264 4:2:0 recording (Pose2Sim's multi-person demo, cam01, 1088 x
    1920; ../shared/data/real): PyAV gives its chroma repeated over 2x2 blocks; rebuilt, every
    block keeps its colour (measured: 0.25 codes mean, 1.7 p99) and more of the chroma's
    gradient sits on the luma's strongest edges (measured: 0.52 -> 0.69 of its energy within a
    pixel of the top 5 % of luma gradients)."""
    from bench.real_keypoints import find_data

    root = find_data()
    if root is None:
        pytest.skip("../shared/data/real/pose2sim_multiperson_4cam is not installed")
    video = VideoSource(root / "cam01.mp4")
    rgb, luma, factors = video.read_rgb_luma("cam01", 10)
    video.close()
    assert video.codec("cam01") == "h264" and factors == (2, 2) and luma is not None
    d = rgb.astype(np.float32) - luma[..., None]
    assert chroma_repeated(d, 2, 2)
    dr = restore_chroma(rgb, luma, factors).astype(np.float32) / 257.0 - luma[..., None]
    h, w = luma.shape

    def block_means(x: np.ndarray) -> np.ndarray:
        return x[: h // 2 * 2, : w // 2 * 2].reshape(h // 2, 2, w // 2, 2, 3).mean(axis=(1, 3))

    shift = np.abs(block_means(dr) - block_means(d))
    assert shift.mean() < 0.5 and np.percentile(shift, 99) < 3.0

    def grad(x: np.ndarray) -> np.ndarray:
        return np.hypot(cv2.Sobel(x, cv2.CV_32F, 1, 0), cv2.Sobel(x, cv2.CV_32F, 0, 1))

    gy = grad(luma)
    near = cv2.dilate((gy > np.percentile(gy, 95)).astype(np.uint8),
                      np.ones((3, 3), np.uint8)).astype(bool)

    def on_edges(c: np.ndarray) -> float:
        g2 = sum(grad(np.ascontiguousarray(c[..., k])) ** 2 for k in range(3))
        return float(g2[near].sum() / g2.sum())

    assert on_edges(dr) > on_edges(d) + 0.08


def test_background_option_with_plate_videos(h264_take, tmp_path) -> None:
    """``--background DIR`` holding the empty studio as ``<camera>.mp4``: its first frames
    are the plates (here the same plates as ``background/``: the same masks)."""
    take = tmp_path / "take"
    take.mkdir()
    for cam in CAMERAS:
        shutil.copy(h264_take / f"{cam}.mp4", take / f"{cam}.mp4")
    a, b = tmp_path / "a", tmp_path / "b"
    assert main(["key", str(take), "-o", str(a), "--workers", "1", "--cameras", "cam02",
                 "--background", str(h264_take / "background")]) == 0
    assert main(["key", str(h264_take), "-o", str(b), "--workers", "1", "--cameras",
                 "cam02"]) == 0
    assert json.loads((a / "key.json").read_text())["backgrounds"][0]["source"] == "plates"
    for i in range(N_FRAMES):
        name = f"{i:06d}.png"
        assert np.array_equal(read_mask(a / "cam02" / name), read_mask(b / "cam02" / name))


@pytest.mark.parametrize("sampling, factors", [
    (cv2.IMWRITE_JPEG_SAMPLING_FACTOR_420, (2, 2)), (cv2.IMWRITE_JPEG_SAMPLING_FACTOR_422, (2, 1)),
    (cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444, (1, 1))])
def test_jpeg_planes_against_libjpeg(tmp_path, sampling, factors) -> None:
    """FFmpeg's JPEG decode (rig.formats.images.read_jpeg_planes) against libjpeg's through
    Pillow: the same luma plane (the two IDCTs round apart by a code at most) and subsampling,
    and each chroma sample repeated over its block, which libjpeg interpolates."""
    from PIL import Image

    from rig.formats.images import read_jpeg_planes

    path = tmp_path / "edge.jpg"
    cv2.imwrite(str(path), _edge_scene(96)[..., ::-1],
                [cv2.IMWRITE_JPEG_QUALITY, 90, cv2.IMWRITE_JPEG_SAMPLING_FACTOR, sampling])
    rgb, luma, got = read_jpeg_planes(path)
    with Image.open(path) as im:
        im.draft("YCbCr", im.size)  # libjpeg's own output colour space: no conversion
        y = np.asarray(im.getchannel(0), dtype=np.float64)
    assert got == factors and rgb.shape == (96, 96, 3) and luma is not None
    assert np.abs(luma - y).max() <= 1.0 and np.abs(luma - y).mean() < 0.05
    chroma = rgb.astype(np.float32) - luma[..., None]
    assert chroma_repeated(chroma, *factors)
    if factors != (1, 1):
        assert not chroma_repeated(read_rgb(path).astype(np.float32) - y[..., None].astype(
            np.float32), *factors)


def test_chroma_repeated_on_a_mostly_flat_frame(small_session, tmp_path) -> None:
    """A green-screen frame is mostly flat screen, where repeated and interpolated chroma look
    alike, so the test looks where the chroma changes. The subject's frame in a corner of its
    plate tiled 2 x 2 (768 px, as a 1080p frame with a smaller subject): FFmpeg's decode of its
    JPEG repeats the chroma, libjpeg's interpolates it, and the mean spread within all blocks,
    the flat-frame rule, would call libjpeg's repeated (0.34 codes, measured)."""
    from rig.formats.images import read_jpeg_planes

    frame = cv2.imread(str(small_session / CAMERAS[0] / "000002.png"))
    plate = cv2.imread(str(sorted((small_session / "background" / CAMERAS[0]).glob("*.png"))[0]))
    big = np.tile(plate, (2, 2, 1))
    big[:frame.shape[0], :frame.shape[1]] = frame
    path = tmp_path / "frame.jpg"
    cv2.imwrite(str(path), big, [cv2.IMWRITE_JPEG_QUALITY, 90])
    rgb, luma, factors = read_jpeg_planes(path)
    assert luma is not None and factors == (2, 2)
    libjpeg = read_rgb(path).astype(np.float32) - luma[..., None]
    blocks = libjpeg.reshape(big.shape[0] // 2, 2, big.shape[1] // 2, 2, 3)
    assert np.mean(blocks.max(axis=(1, 3)) - blocks.min(axis=(1, 3))) < 0.5
    assert chroma_repeated(rgb.astype(np.float32) - luma[..., None], 2, 2)
    assert not chroma_repeated(libjpeg, 2, 2)


def test_chroma_siting_of_real_footage() -> None:
    """Pose2Sim's 4 real H.264 videos (../shared/data/real) are not called left-sited from
    their frame 0: the left guide's median residual is 0.98-1.07 times the centred one's
    (measured), short of the :data:`capture.keying.codec.SITING_MARGIN` (0.85) a left call
    needs; the simulator's centred videos give 1.15-1.19, its left-sited ones 0.79-0.92."""
    from bench.real_keypoints import find_data
    from capture.keying.codec import chroma_siting

    root = find_data()
    if root is None:
        pytest.skip("../shared/data/real/pose2sim_multiperson_4cam is not installed")
    for cam in ("cam01", "cam02", "cam03", "cam04"):
        video = VideoSource(root / f"{cam}.mp4")
        rgb, luma, factors = video.read_rgb_luma(cam, 0)
        video.close()
        assert chroma_siting(rgb, luma, factors) == "centre", cam


def as_yuyv(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 2) packed 4:2:2 (``YUV422_8``) of an RGB frame, as a webcam sends YUYV: converted
    by FFmpeg's swscale (the encoder side, independent of the suite's decoder)."""
    h, w = rgb.shape[:2]
    plane = av.VideoFrame.from_ndarray(rgb, format="rgb24").reformat(format="yuyv422").planes[0]
    data = np.frombuffer(plane, np.uint8).reshape(h, plane.line_size)[:, :2 * w]
    return np.ascontiguousarray(data).reshape(h, w, 2)


def as_mjpg(rgb: np.ndarray, libjpeg: bool = False) -> np.ndarray:
    """An RGB frame through a webcam's MJPG mode (JPEG at quality 90, 4:2:2, by OpenCV) and the
    V4L2 driver's decode (:func:`rig.drivers.v4l2.mjpeg_to_yuv422`: ``YUV422_8``), or with
    ``libjpeg`` as the driver decoded it before (OpenCV: RGB8, the chroma interpolated)."""
    from rig.drivers.v4l2 import mjpeg_to_yuv422

    ok, buf = cv2.imencode(".jpg", rgb[..., ::-1], [
        cv2.IMWRITE_JPEG_QUALITY, 90,
        cv2.IMWRITE_JPEG_SAMPLING_FACTOR, cv2.IMWRITE_JPEG_SAMPLING_FACTOR_422])
    assert ok
    if libjpeg:
        return cv2.imdecode(buf, cv2.IMREAD_COLOR)[..., ::-1].copy()
    packed = mjpeg_to_yuv422(buf.tobytes())
    assert packed is not None
    return packed


def recorded_sessions(small_session: Path, root: Path, pixel_format: str, convert,
                      delivered_codec: str | None = None) -> tuple[Path, Path]:
    """The test session's frames and its plates as two recorder sessions (``root/take``,
    ``root/plates``) whose cameras record ``pixel_format``, each RGB frame passed through
    ``convert`` as the camera and its driver would."""
    out = []
    for name, files in (
            ("take", {cam: [small_session / cam / f"{i:06d}.png" for i in range(N_FRAMES)]
                      for cam in CAMERAS}),
            ("plates", {cam: sorted((small_session / "background" / cam).glob("*.png"))
                        for cam in CAMERAS})):
        h, w = read_rgb(files[CAMERAS[0]][0]).shape[:2]
        infos = [CameraInfo(cam, (w, h), pixel_format, delivered_codec=delivered_codec)
                 for cam in files]
        with SessionWriter(root / name, infos, host="h", compress="zstd",
                           frame_rate_hz=50.0) as session:
            for cam, paths in files.items():
                for ti, path in enumerate(paths):
                    session.write(cam, ti, convert(read_rgb(path)), device_frame_id=ti + 1,
                                  device_timestamp_ns=20_000_000 * ti,
                                  host_ns=20_000_000 * ti)
        out.append(root / name)
    return out[0], out[1]


def test_yuyv_session_keyed_with_its_chroma_rebuilt(small_session, keyed, tmp_path, capsys
                                                     ) -> None:
    """A take recorded from YUYV webcams (``YUV422_8`` session cameras) and its plates recorded
    the same way (``--background PLATE_SESSION``): the chroma is rebuilt from the luma as for
    a packed 4:2:2 video. Measured: 0.977 mean IoU against the PNGs' 0.980; the same frames
    converted to RGB with the chroma repeated over each pair (what the suite stored before it
    kept YUYV as it arrives) 0.968."""
    take, plates = recorded_sessions(small_session, tmp_path, "YUV422_8", as_yuyv)
    out = tmp_path / "out"
    assert main(["key", str(take), "--background", str(plates), "-o", str(out),
                 "--workers", "2"]) == 0
    report = json.loads((out / "key.json").read_text())
    assert report["keyed"] == len(CAMERAS) * N_FRAMES and report["corrupt"] == []
    assert {b["chroma_siting"] for b in report["backgrounds"]} == {"centre"}
    assert all(b["coding_error"] == 0.0 for b in report["backgrounds"])
    # the same frames as RGB images, converted with the chroma repeated over pixel pairs
    converted = tmp_path / "converted"
    with open_session(take) as s, open_session(plates) as p:
        for cam in CAMERAS:
            (converted / cam).mkdir(parents=True)
            (converted / "background" / cam).mkdir(parents=True)
            for ti in range(N_FRAMES):
                cv2.imwrite(str(converted / cam / f"{ti:06d}.png"),
                            s.read(cam, ti, demosaic=True)[..., ::-1])
            for ti in p.trigger_indices(cam):
                cv2.imwrite(str(converted / "background" / cam / f"{int(ti):06d}.png"),
                            p.read(cam, int(ti), demosaic=True)[..., ::-1])
    out_rgb = tmp_path / "out_rgb"
    assert main(["key", str(converted), "-o", str(out_rgb), "--workers", "2"]) == 0
    images = mean_iou(keyed, small_session)
    a, as_rgb = mean_iou(out, small_session), mean_iou(out_rgb, small_session)
    print(f"PNGs {images:.4f}, YUYV session {a:.4f}, converted to RGB {as_rgb:.4f}")
    assert a >= MIN_IOU and a >= images - 0.01 and a > as_rgb + 0.004, (images, a, as_rgb)
    # a siting set by hand is used (and kept in the background model); a session without
    # subsampled chroma has none to set
    out_left = tmp_path / "out_left"
    assert main(["key", str(take), "--background", str(plates), "-o", str(out_left),
                 "--chroma-siting", "left", "--cameras", "cam00"]) == 0
    left = json.loads((out_left / "key.json").read_text())
    assert [b["chroma_siting"] for b in left["backgrounds"]] == ["left"]
    rgb8 = tmp_path / "rgb8"
    with SessionWriter(rgb8, ["cam00"], host="h") as w:
        w.write("cam00", 0, read_rgb(small_session / "cam00" / "000000.png"),
                device_frame_id=1, device_timestamp_ns=0, host_ns=0)
    capsys.readouterr()
    assert main(["key", str(rgb8), "-o", str(tmp_path / "o"), "--chroma-siting", "left"]) == 2
    err = capsys.readouterr().err.strip()
    assert "no camera of the session" in err and "YUV422_8" in err and "\n" not in err


def test_mjpg_webcam_session_gets_the_coding_error(small_session, tmp_path) -> None:
    """A session of webcams in MJPG mode: the V4L2 driver decodes each JPEG to ``YUV422_8``
    and records ``delivered_codec: mjpeg``, so the keyer rebuilds the chroma from the luma
    and adds the JPEG's coding error to its noise model, as for JPEG files. Frames and plates
    at quality 90, 4:2:2; measured: 0.9776 mean IoU, 0.9500 with ``--codec-noise off``; as the
    driver stored them before (libjpeg's RGB8, no coding error) 0.9397; the PNGs 0.980."""
    take, plates = recorded_sessions(small_session, tmp_path, "YUV422_8", as_mjpg, "mjpeg")
    with open_session(take) as s:
        assert s.camera_info("cam00").delivered_codec == "mjpeg"
    ious = {}
    for noise in ("auto", "off"):
        out = tmp_path / f"out_{noise}"
        assert main(["key", str(take), "--background", str(plates), "-o", str(out),
                     "--workers", "2", "--codec-noise", noise]) == 0
        report = json.loads((out / "key.json").read_text())
        assert {b["coding_error"] for b in report["backgrounds"]} == (
            {3.0} if noise == "auto" else {0.0})
        ious[noise] = mean_iou(out, small_session)
    before, before_plates = recorded_sessions(small_session, tmp_path / "before", "RGB8",
                                              lambda rgb: as_mjpg(rgb, libjpeg=True))
    out = tmp_path / "out_before"
    assert main(["key", str(before), "--background", str(before_plates), "-o", str(out),
                 "--workers", "2"]) == 0
    ious["before"] = mean_iou(out, small_session)
    print(ious)
    assert ious["auto"] >= MIN_IOU and ious["auto"] > ious["off"] + 0.01, ious
    assert ious["auto"] > ious["before"] + 0.02, ious
