"""``studio calibrate SESSION``: a recorded session read in place, against the same capture as
an image folder and against the truth. Mono8 frames give exactly the image folder's
detections; Bayer frames (raw red and blue gains of a colour sensor, zstd on the split planes)
calibrate as well as grey ones; frames are matched by trigger index; unreadable or
not-ok frames are skipped with a warning each."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from calibrate.capture_io import (
    SessionFrame,
    bayer_plane_gains,
    find_session_capture,
    is_session,
    open_capture,
    read_session_frame,
    to_gray,
    white_balanced_mosaic,
)
from calibrate.detect import DetectionConfig, detect_capture
from calibrate.evaluate import compare_to_truth
from rig.boards import read_board
from rig.cli.main import main
from rig.errors import ConfigError
from rig.formats.session import CameraInfo, SessionWriter, demosaic, open_session
from rig.formats.studio import read_calibration

#: raw response of a colour sensor's red and blue sites to white light, relative to green
RAW_GAINS = {(0, 0): 0.55, (1, 1): 0.75}  # BayerRG8: R at (0, 0), B at (1, 1)
#: the trigger index of image frame f: sessions number frames by pulse, not from 0
TRIGGER_OFFSET = 100
#: the loose whole-chain bounds of tests/calibrate/test_cli.py (512 px, 6-7 views a camera)
CLI_TRI_MM, CLI_CENTRE_MM = 1.0, 30.0
#: Bayer corners against the truth: the white-balanced mosaic is the grey image up to the
#: rounding of the gains (measured ratio to the grey corners' RMS: 1.00-1.01 at 1024 px)
BAYER_RMS_RATIO = 1.25
#: gains from the 99th percentile of a small random scene: within 3 % of the true ones
GAIN_RTOL = 0.03


def mosaic(gray: np.ndarray) -> np.ndarray:
    """An RG/GB mosaic of a grey scene as a colour sensor records it (RAW_GAINS)."""
    raw = gray.astype(np.float64)
    for (dy, dx), g in RAW_GAINS.items():
        raw[dy::2, dx::2] *= g
    return np.clip(np.rint(raw), 0, 255).astype(np.uint8)


def write_session(capture, path, pixel_format: str, skip: dict | None = None,
                  status: dict | None = None):
    """The image folder as a session: frame f of every camera at trigger index f + 100, one
    host, zstd. ``skip``: camera -> frames it did not deliver; ``status``: (camera, frame) ->
    a recorded status other than ok."""
    truth = read_calibration(capture / "ground_truth" / "calibration.yaml")
    infos = [CameraInfo(c.name, c.image_size, pixel_format) for c in truth.cameras]
    with SessionWriter(path, infos, compress="zstd", rig_cameras=truth.names,
                       frame_rate_hz=50.0) as w:
        for c in truth.names:
            for png in sorted((capture / c).glob("*.png")):
                f = int(png.stem)
                if f in (skip or {}).get(c, ()):
                    continue
                img = cv2.imread(str(png), cv2.IMREAD_GRAYSCALE)
                w.write(c, f + TRIGGER_OFFSET, mosaic(img) if pixel_format != "Mono8" else img,
                        status=(status or {}).get((c, f), "ok"))
    return path


@pytest.fixture(scope="module")
def mono_session(capture512, tmp_path_factory):
    return write_session(capture512, tmp_path_factory.mktemp("s") / "mono", "Mono8",
                         skip={"cam04": (7,)})


@pytest.fixture(scope="module")
def bayer_session(capture512, tmp_path_factory):
    return write_session(capture512, tmp_path_factory.mktemp("s") / "bayer", "BayerRG8")


def _detect(capture, **kw):
    cap = open_capture(capture)
    items = [(p, c, f) for (c, f), p in cap.images.items()]
    dets, warnings, sizes = detect_capture(items, read_board(kw.pop("board")),
                                           DetectionConfig(**kw), workers=1, progress=False)
    return {(d.camera, d.frame): d for d in dets}, warnings, sizes


def test_a_mono_session_gives_the_image_folders_detections(capture512, mono_session):
    assert is_session(mono_session) and not is_session(capture512)
    cap = find_session_capture(mono_session)
    assert cap.kind == "session" and cap.cameras == [f"cam{i:02d}" for i in range(6)]
    assert cap.frames[0] == f"{TRIGGER_OFFSET:06d}" and len(cap.frames) == 20
    assert ("cam04", f"{TRIGGER_OFFSET + 7:06d}") not in cap.images  # the frame it never sent
    assert cap.image_sizes["cam00"] == (512, 512)
    board = capture512 / "board.yaml"
    from_images, _w, sizes_i = _detect(capture512, board=board)
    from_session, warnings, sizes_s = _detect(mono_session, board=board)
    assert warnings == [] and sizes_s == sizes_i
    # same pixels, same corners: each session frame is the image frame of its trigger index
    expected = {(c, f"{int(f) + TRIGGER_OFFSET:06d}"): d for (c, f), d in from_images.items()
                if (c, int(f)) != ("cam04", 7)}
    assert set(from_session) == set(expected)
    for key, d in from_session.items():
        assert np.array_equal(d.ids, expected[key].ids)
        assert np.array_equal(d.uv, expected[key].uv)


def test_a_bayer_session_calibrates_against_the_truth(capture512, bayer_session, tmp_path,
                                                      capsys):
    out = tmp_path / "calibration.yaml"
    code = main(["calibrate", str(bayer_session), "--board", str(capture512 / "board.yaml"),
                 "-o", str(out), "--workers", "2"])
    stdout, err = capsys.readouterr()
    assert code == 0, err
    assert "calibrated 6 cameras" in stdout and "warning" not in err
    truth = read_calibration(capture512 / "ground_truth" / "calibration.yaml")
    rig = read_calibration(out)
    assert rig.names == truth.names and rig[0].image_size == (512, 512)
    acc = compare_to_truth(rig, truth)
    assert acc.triangulation_rms_mm < CLI_TRI_MM and acc.center_error_max_mm < CLI_CENTRE_MM


def _corner_rms(dets: dict, capture, offset: int) -> tuple[float, int]:
    with np.load(capture / "ground_truth" / "corners.npz") as z:
        names, gt = list(z["camera_names"]), z["corners_px"]
    e = np.concatenate([d.uv - gt[names.index(c), int(f) - offset][d.ids]
                        for (c, f), d in dets.items()])
    return float(np.sqrt(np.mean(e**2))), len(e)


def test_bayer_corners_are_as_accurate_as_grey_ones(capture512, bayer_session):
    board = capture512 / "board.yaml"
    grey, _w, _s = _detect(capture512, board=board)
    bayer, _w, _s = _detect(bayer_session, board=board)
    rms_grey, n_grey = _corner_rms(grey, capture512, 0)
    rms_bayer, n_bayer = _corner_rms(bayer, capture512, TRIGGER_OFFSET)
    assert len(bayer) == len(grey) and n_bayer >= 0.98 * n_grey
    assert rms_bayer < BAYER_RMS_RATIO * rms_grey


def test_unreadable_and_incomplete_frames_are_skipped_with_a_warning(capture512, tmp_path):
    path = write_session(capture512, tmp_path / "s", "Mono8",
                         status={("cam01", 3): "incomplete"})
    with open_session(path) as s:
        rec = s.record("cam02", TRIGGER_OFFSET + 5)
    chunk = path / "cameras" / "cam02" / f"chunk-{rec.chunk:06d}.sfr"
    with open(chunk, "r+b") as fh:  # flip payload bytes: the frame's checksum fails
        fh.seek(rec.offset + 80 + 10)
        fh.write(b"\xff" * 16)
    dets, warnings, _sizes = _detect(path, board=capture512 / "board.yaml")
    assert len(warnings) == 2
    assert any("cam02" in w and f"frame {TRIGGER_OFFSET + 5}" in w and "checksum" in w
               for w in warnings)
    assert any("cam01" in w and "'incomplete'" in w for w in warnings)
    assert len(dets) > 0  # the run goes on


def test_bayer_grey_conversions():
    rng = np.random.default_rng(0)
    rgb = rng.integers(0, 256, (64, 48, 3), dtype=np.uint8)
    for fmt, (oy, ox) in {"BayerRG8": (0, 0), "BayerGR8": (0, 1), "BayerGB8": (1, 0),
                          "BayerBG8": (1, 1)}.items():
        raw = np.empty((64, 48), np.uint8)  # red at (oy, ox), blue diagonally opposite
        raw[:] = rgb[..., 1]
        raw[oy::2, ox::2] = rgb[oy::2, ox::2, 0]
        raw[1 - oy::2, 1 - ox::2] = rgb[1 - oy::2, 1 - ox::2, 2]
        # demosaicing to grey = rig.formats.session's RGB demosaic, then grey (+-1 rounding)
        ours = to_gray(raw, fmt, bayer="demosaic").astype(int)
        theirs = cv2.cvtColor(demosaic(raw, fmt), cv2.COLOR_RGB2GRAY).astype(int)
        assert np.abs(ours - theirs).max() <= 1, fmt
    # a grey scene through the sensor's gains: white balance gives the scene back, up to the
    # gains' estimation error (from the 99th percentile of 192 sites a plane here)
    scene = np.clip(rng.normal(128, 60, (64, 48)), 0, 255).astype(np.uint8)
    scene[:8, :8] = 250  # something white
    raw = mosaic(scene)
    g = bayer_plane_gains(raw)
    assert np.allclose(g, [[1 / 0.55, 1.0], [1.0, 1 / 0.75]], rtol=GAIN_RTOL)
    bound = GAIN_RTOL * scene + 1.5  # + rounding
    assert np.all(np.abs(white_balanced_mosaic(raw).astype(int) - scene) <= bound)
    raw16 = raw.astype(np.uint16) * 256  # 16-bit mosaics too
    assert np.all(np.abs(white_balanced_mosaic(raw16) / 256.0 - scene) <= bound)
    # colour sessions: RGB frames through COLOR_RGB2GRAY
    assert np.array_equal(to_gray(rgb, "RGB8"), cv2.cvtColor(rgb, cv2.COLOR_RGB2GRAY))
    # packed 4:2:2 sessions: the luma bytes, expanded from 16-235 to 0-255 (grey chroma: the
    # same as the RGB conversion's green)
    yuv = np.stack([rng.integers(16, 236, (64, 48)), np.full((64, 48), 128)], -1).astype(np.uint8)
    grey = to_gray(yuv, "YUV422_8").astype(int)
    assert grey.shape == (64, 48)
    assert np.abs(grey - cv2.cvtColor(yuv, cv2.COLOR_YUV2RGB_YUYV)[..., 1]).max() <= 1


def test_a_bad_bayer_mode_and_a_missing_camera_fail_cleanly(capture512, mono_session):
    frame = SessionFrame(mono_session, "cam00", TRIGGER_OFFSET)
    assert read_session_frame(frame).shape == (512, 512)
    with pytest.raises(ConfigError, match="bayer"):
        detect_capture([(frame, "cam00", "000100")], read_board(capture512 / "board.yaml"),
                       DetectionConfig(bayer="nearest"), workers=1, progress=False)
    with pytest.raises(Exception, match="cam09"):
        find_session_capture(mono_session, camera_order=["cam00", "cam09"])
