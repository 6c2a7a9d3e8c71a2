"""The simulated calibration capture: documented layout, exact truth, reproducible bytes."""

from __future__ import annotations

import cv2
import numpy as np
import pytest

from rig.boards import Board, read_board
from rig.drivers.simulated.studio_rig import StudioRigConfig, make_studio_rig
from rig.errors import ConfigError
from rig.formats.studio import read_calibration
from rig.formats.yamlio import load_yaml
from rig.geometry.projection import project
from rig.geometry.rotations import is_rotation
from rig.sim.calibration_capture import (
    CalibrationCaptureConfig,
    default_calibration_board,
    simulate_calibration_capture,
)

SMALL = CalibrationCaptureConfig(n_cameras=3, n_frames=3, image_size=(320, 256))


@pytest.fixture(scope="module")
def capture(tmp_path_factory):
    out = tmp_path_factory.mktemp("capture") / "calib"
    summary = simulate_calibration_capture(out, SMALL, np.random.default_rng(7), workers=1,
                                           progress=False)
    return out, summary


def test_layout(capture):
    out, summary = capture
    names = ["cam00", "cam01", "cam02"]
    assert summary.cameras == names and summary.n_images == 9
    for name in names:
        files = sorted(p.name for p in (out / name).iterdir())
        assert files == ["000000.png", "000001.png", "000002.png"]  # every camera, every frame
        image = cv2.imread(str(out / name / "000001.png"), cv2.IMREAD_UNCHANGED)
        assert image.shape == (256, 320) and image.dtype == np.uint8
    assert read_board(out / "board.yaml") == SMALL.board
    gt = out / "ground_truth"
    assert sorted(p.name for p in gt.iterdir()) == ["README.md", "board_poses.yaml",
                                                    "calibration.yaml", "corners.npz"]
    readme = (gt / "README.md").read_text()
    for item in ("board.yaml", "calibration.yaml", "board_poses.yaml", "corners_px", "visible",
                 "face_seen", "full_view", "R_world_board"):
        assert item in readme
    assert not any(p.name.startswith(".") for p in out.parent.iterdir())  # no temp left


def test_truth_is_consistent(capture):
    out, _ = capture
    gt = out / "ground_truth"
    rig = read_calibration(gt / "calibration.yaml")
    # the rig drawn from the same seed is the one written
    want = make_studio_rig(StudioRigConfig(n_cameras=3, image_size=(320, 256)),
                           rng=np.random.default_rng(7))
    assert rig.names == want.names
    for got, ref in zip(rig, want, strict=True):
        np.testing.assert_array_equal(got.K, ref.K)
        np.testing.assert_array_equal(got.R_cam_world, ref.R_cam_world)
    poses = load_yaml(gt / "board_poses.yaml")
    assert poses["format"] == "studio-board-poses/1"
    frames = poses["frames"]
    assert [f["frame"] for f in frames] == [0, 1, 2]
    assert frames[0]["floor"] and not frames[1]["floor"]
    board = SMALL.board
    with np.load(gt / "corners.npz", allow_pickle=False) as z:
        assert list(z["camera_names"]) == rig.names
        assert z["corners_px"].shape == (3, 3, board.n_corners, 2)
        assert z["visible"].shape == (3, 3, board.n_corners) and z["visible"].dtype == bool
        np.testing.assert_array_equal(z["board_points"], board.corner_points())
        for f, frame in enumerate(frames):
            R, t = np.array(frame["R_world_board"]), np.array(frame["t_world_board"])
            assert is_rotation(R)
            X = board.corner_points() @ R.T + t
            for c, cam in enumerate(rig):
                np.testing.assert_allclose(z["corners_px"][c, f], project(X, cam), atol=1e-9)
                full = z["visible"][c, f].all()
                assert z["full_view"][c, f] == full
        # the floor pose: board face centred on the world origin, printed face up
        R0, t0 = np.array(frames[0]["R_world_board"]), np.array(frames[0]["t_world_board"])
        np.testing.assert_allclose(R0 @ board.center_board + t0, 0.0, atol=1e-12)
        np.testing.assert_allclose(-R0[:, 2], [0.0, 0.0, 1.0])


def test_visible_corners_are_found_in_the_written_images(capture):
    """The images on disk are the renders the truth describes (detector on the PNGs)."""
    out, _ = capture
    board = SMALL.board
    detector = cv2.aruco.CharucoDetector(board.cv2_board())
    with np.load(out / "ground_truth" / "corners.npz", allow_pickle=False) as z:
        names, truth, visible = list(z["camera_names"]), z["corners_px"], z["visible"]
    found = 0
    for c, name in enumerate(names):
        for f in range(3):
            image = cv2.imread(str(out / name / f"{f:06d}.png"), cv2.IMREAD_GRAYSCALE)
            corners, ids, _, _ = detector.detectBoard(image)
            if ids is None or len(ids) == 0:
                continue
            ids = ids.ravel()
            assert visible[c, f, ids].all()
            # squares are ~17 px in these 320 px test images: a loose 0.5 px bound
            err = corners.reshape(-1, 2) - truth[c, f, ids]
            assert np.abs(err).max() < 0.5
            found += len(ids)
    assert found > 0


def test_same_bytes_for_any_number_of_workers(tmp_path, capture):
    out1, _ = capture
    out2 = tmp_path / "calib2"
    simulate_calibration_capture(out2, SMALL, np.random.default_rng(7), workers=2,
                                 progress=False)
    files1 = sorted(p.relative_to(out1) for p in out1.rglob("*") if p.is_file())
    files2 = sorted(p.relative_to(out2) for p in out2.rglob("*") if p.is_file())
    assert files1 == files2
    for rel in files1:
        assert (out1 / rel).read_bytes() == (out2 / rel).read_bytes(), rel


def test_existing_folder_and_config_errors(tmp_path, capture):
    out, _ = capture
    with pytest.raises(ConfigError, match="already exists"):
        simulate_calibration_capture(out, SMALL, np.random.default_rng(0), progress=False)
    with pytest.raises(ConfigError, match="rng"):
        simulate_calibration_capture(tmp_path / "x", SMALL, progress=False)
    with pytest.raises(ConfigError, match="does not fit"):
        CalibrationCaptureConfig(board=Board.charuco((12, 9), 0.2, 0.15))
    with pytest.raises(ConfigError, match="n_frames"):
        CalibrationCaptureConfig(n_frames=0)
    with pytest.raises(ConfigError, match="image_format"):
        CalibrationCaptureConfig(image_format="jpg")


def test_overwrite_and_given_rig(tmp_path):
    rig = make_studio_rig(StudioRigConfig(n_cameras=2, image_size=(160, 128)),
                          rng=np.random.default_rng(3))
    cfg = CalibrationCaptureConfig(n_frames=1, floor_board=False, image_format="tiff")
    out = tmp_path / "c"
    (out / "stale").mkdir(parents=True)
    summary = simulate_calibration_capture(out, cfg, np.random.default_rng(1), rig=rig,
                                           overwrite=True, workers=1, progress=False)
    assert not (out / "stale").exists()
    assert summary.cameras == ["cam00", "cam01"]
    assert (out / "cam01" / "000000.tiff").is_file()
    assert not load_yaml(out / "ground_truth" / "board_poses.yaml")["frames"][0]["floor"]
    assert "2 images" in str(summary)


def test_default_board_fits():
    board = default_calibration_board()
    assert board == Board.charuco((9, 7), 0.11, 0.085, "DICT_5X5_250")
    assert np.isclose(board.pattern_size_m[0], 0.99)  # 9 x 0.11 m
    assert max(board.size_m) <= 1.25


@pytest.mark.slow
def test_full_size_ring_capture_detects_like_the_implementation_notes(tmp_path, capsys):
    """14 cameras at 1024 px, 12 frames: OpenCV's ChArUco corners on the written images err by
    about 0.1-0.2 px RMS per axis (docs/implementation-notes.md Sec. 1: 0.11-0.14 px, p99 0.7 px on
    such renders);
    every camera gets full-board views; no corner is reported where the truth says invisible."""
    out = tmp_path / "ring"
    cfg = CalibrationCaptureConfig(n_frames=12)
    summary = simulate_calibration_capture(out, cfg, np.random.default_rng(0), progress=False)
    assert min(summary.full_views.values()) >= 1
    board = cfg.board
    detector = cv2.aruco.CharucoDetector(board.cv2_board())
    with np.load(out / "ground_truth" / "corners.npz", allow_pickle=False) as z:
        names, truth, visible = list(z["camera_names"]), z["corners_px"], z["visible"]
    errs = []
    for c, name in enumerate(names):
        for f in range(cfg.n_frames):
            image = cv2.imread(str(out / name / f"{f:06d}.png"), cv2.IMREAD_GRAYSCALE)
            corners, ids, _, _ = detector.detectBoard(image)
            if ids is None or len(ids) == 0:
                continue
            assert visible[c, f, ids.ravel()].all()
            errs.append(corners.reshape(-1, 2) - truth[c, f, ids.ravel()])
    E = np.concatenate(errs)
    rms, p99 = np.sqrt((E ** 2).mean(axis=0)), np.percentile(np.abs(E), 99)
    with capsys.disabled():
        print(f"\n{summary}\nChArUco corners found {len(E)} of {int(visible.sum())} visible; "
              f"error RMS per axis {rms.round(3)} px, p99 {p99:.3f} px")
    assert len(E) >= 0.7 * visible.sum()
    assert np.all(rms < 0.25) and p99 < 1.2
