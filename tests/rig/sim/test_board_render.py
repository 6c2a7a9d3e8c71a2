"""The board renderer: exact pattern and geometry, truth against OpenCV, detection accuracy of
OpenCV's detectors on the renders, scale by triangulation, reproducibility, and board poses."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import cv2
import numpy as np
import pytest

from rig.boards import Board
from rig.camera import Camera
from rig.geometry.alignment import align_points
from rig.geometry.projection import unproject
from rig.geometry.rotations import matrix_to_rodrigues
from rig.geometry.triangulation import triangulate
from rig.sim.boards import (
    BoardLighting,
    BoardRenderConfig,
    board_pose_sequence,
    camera_rays,
    corner_visibility,
    face_albedo,
    facing_rotation,
    render_board,
    subsample_offsets,
)
from tests.rig.sim.board_poses import facing_pose

REPO = Path(__file__).resolve().parents[3]
# the pure geometry and pattern (no blur, noise, vignetting) for exactness tests
CLEAN = BoardRenderConfig(supersample=1, blur_sigma_px=0.0, noise_sigma_grey=0.0, vignetting=0.0)
# unprojection agrees with projection.unproject to float64 rounding (normalised units, ~1e-13 px)
RAYS_ATOL = 1e-13
# the truth is the projection itself: agreement with cv2.projectPoints to float rounding
TRUTH_ATOL_PX = 1e-9


def _grey(cfg: BoardRenderConfig, albedo: np.ndarray) -> np.ndarray:
    return cfg.black_grey + (cfg.white_grey - cfg.black_grey) * albedo


# ----------------------------------------------------------------------------------------------
# exactness
@pytest.mark.parametrize("board", [
    Board.charuco((9, 7), 0.1, 0.07),
    Board.charuco((6, 4), 0.1, 0.072, "DICT_4X4_50", legacy_pattern=True),  # 12 px cells
    Board.aprilgrid((4, 3), 0.08, 0.3),
], ids=["charuco", "charuco-legacy-even-rows", "aprilgrid"])
def test_albedo_equals_opencv_board_image(board):
    # 1 mm per pixel: every cell edge of OpenCV's generateImage falls on a pixel boundary there
    w, h = (round(v * 1000) for v in board.pattern_size_m)
    ref = board.cv2_board().generateImage((w, h), marginSize=0, borderBits=1) / 255.0
    v, u = np.mgrid[0:h, 0:w]
    albedo = face_albedo(board, (u.ravel() + 0.5) / 1000, (v.ravel() + 0.5) / 1000)
    np.testing.assert_array_equal(albedo.reshape(h, w), ref)
    inverted = Board(**{**board.__dict__, "inverted": True})
    np.testing.assert_array_equal(face_albedo(inverted, (u.ravel() + 0.5) / 1000,
                                              (v.ravel() + 0.5) / 1000).reshape(h, w), 1 - ref)


def test_chessboard_albedo_and_margin():
    board = Board.chessboard((4, 3), 0.1)
    x = np.array([0.05, 0.15, 0.05, 0.35, 0.25, -0.05, 0.45])
    y = np.array([0.05, 0.05, 0.15, 0.25, 0.25, 0.05, 0.05])
    np.testing.assert_array_equal(face_albedo(board, x, y), [0, 1, 1, 1, 0, 1, 1])


def _pinhole_over_board(board: Board, mm_per_px: float = 1.0):
    """A distortion-free camera 1 m in front of the face, 1 px = 1 mm, pixel u sampling board
    x = (u + 0.5) mm (so OpenCV's 1 px/mm board image is the expected render)."""
    w, h = (round(v * 1000 / mm_per_px) for v in board.pattern_size_m)
    f = 1000.0 / mm_per_px
    cam = Camera("pinhole", (w, h), [[f, 0, -0.5], [0, f, -0.5], [0, 0, 1]], np.zeros(5))
    return cam, np.eye(3), np.array([0.0, 0.0, 1.0])


def test_render_is_the_exact_box_filtered_board():
    board = Board.charuco((9, 7), 0.1, 0.07)
    cam, R, t = _pinhole_over_board(board)
    ref = board.cv2_board().generateImage(cam.image_size, marginSize=0, borderBits=1) / 255.0
    rng = np.random.default_rng(0)
    out = render_board(cam, board, R, t, rng=rng, config=CLEAN)
    np.testing.assert_array_equal(out.image, np.rint(_grey(CLEAN, ref)).astype(np.uint8))
    assert out.face == 0 and out.visible.all()
    # half a pixel to the right, 2x2 sub-samples: each pixel averages two OpenCV pixels' columns
    cfg2 = BoardRenderConfig(supersample=2, blur_sigma_px=0.0, noise_sigma_grey=0.0,
                             vignetting=0.0)
    out2 = render_board(cam, board, R, t + [0.0005, 0.0, 0.0], rng=rng, config=cfg2)
    left = np.concatenate([np.ones((ref.shape[0], 1)), ref[:, :-1]], axis=1)  # margin is white
    want = np.rint(_grey(cfg2, 0.5 * (left + ref))).astype(np.uint8)
    np.testing.assert_array_equal(out2.image, want)
    # the truth moved by exactly half a pixel
    np.testing.assert_allclose(out2.corners_px - out.corners_px, np.tile([0.5, 0.0], (48, 1)),
                               atol=1e-12)


def test_camera_rays_equal_unproject(rig14, distorted):
    rig = distorted(rig14, 14, np.random.default_rng(3))  # thin prism and tilted sensor too
    for cam in (rig[0], rig[5]):
        for s in (1, 2, 3):
            rays = camera_rays(cam, s)
            x0, x1, y0, y1 = 0, 70, 950, 1024  # across tile borders, at the image corner
            block = rays.block(x0, x1, y0, y1)
            uv = rays.sample_pixels(x0, x1, y0, y1)
            ref = unproject(uv, cam)[..., :2]
            np.testing.assert_allclose(block, ref, rtol=0, atol=RAYS_ATOL)
            # pixel (x0 + 1, y0 + 2), sub-sample [j, i] = [1, 0] sits where the offsets say
            np.testing.assert_allclose(uv[2 * s + 1 if s > 1 else 2, s],
                                       [x0 + 1, y0 + 2] + subsample_offsets(s)[min(1, s - 1), 0])


def test_subsample_patterns():
    grid = subsample_offsets(2, "grid")
    np.testing.assert_allclose(np.sort(grid[..., 0].ravel()), [-0.25, -0.25, 0.25, 0.25])
    rotated = subsample_offsets(2, "rotated")  # the classic rotated grid (+-1/8, +-3/8)
    np.testing.assert_allclose(np.sort(rotated[..., 0].ravel()), [-3 / 8, -1 / 8, 1 / 8, 3 / 8])
    np.testing.assert_allclose(np.sort(rotated[..., 1].ravel()), [-3 / 8, -1 / 8, 1 / 8, 3 / 8])
    for s in (1, 2, 3, 4, 5):
        off = subsample_offsets(s).reshape(-1, 2)
        assert np.abs(off).max() < 0.5  # inside the pixel
        np.testing.assert_allclose(off.mean(axis=0), 0.0, atol=1e-15)  # centred: no shift
        assert len(np.unique(np.round(off[:, 0], 12))) == s * s  # no shared column


def test_truth_equals_cv2_projectPoints(rig14):
    cam, board = rig14[3], Board.charuco((9, 7), 0.11, 0.085)
    R, t = facing_pose(cam, board, 3.0, np.random.default_rng(1))
    px, vis = corner_visibility(cam, board, R, t)
    R_cb, t_cb = cam.R_cam_world @ R, cam.R_cam_world @ t + cam.t_cam_world
    ref = cv2.projectPoints(board.corner_points(), matrix_to_rodrigues(R_cb), t_cb, cam.K,
                            cam.dist)[0].reshape(-1, 2)
    np.testing.assert_allclose(px, ref, atol=TRUTH_ATOL_PX)
    assert vis.all()


def test_visibility_flags(rig14):
    cam, board = rig14[0], Board.charuco((9, 7), 0.11, 0.085)
    rng = np.random.default_rng(2)
    R, t = facing_pose(cam, board, 3.0, rng, tilt_rad=0.0, off_axis=0.0)
    # the back of a one-sided board: plain plate, no corner visible
    flip = np.diag([-1.0, 1.0, -1.0])
    back = render_board(cam, board, R @ flip, t + R @ [board.pattern_size_m[0], 0, 0], rng=rng)
    assert back.face == -1 and not back.visible.any()
    assert np.isfinite(back.corners_px).all()
    # slid sideways half out of the image: flags follow the image bounds
    shifted = t + cam.R_cam_world.T @ [0.95, 0.0, 0.0]
    px, vis = corner_visibility(cam, board, R, shifted)
    inside = (px[:, 0] >= 0) & (px[:, 0] <= cam.width - 1) & (px[:, 1] >= 0) \
        & (px[:, 1] <= cam.height - 1)
    np.testing.assert_array_equal(vis, inside)
    assert 0 < vis.sum() < board.n_corners
    # behind the camera: NaN pixels, nothing visible, background-only image
    behind = cam.center_world - 3.0 * cam.R_cam_world[2] - R @ board.center_board
    out = render_board(cam, board, R, behind, rng=rng)
    assert out.face is None and not out.visible.any() and np.isnan(out.corners_px).all()
    # seen 85 deg from the normal: past max_obliquity_deg (80)
    normal = -R[:, 2]
    side = np.cross(normal, [0.0, 0.0, 1.0])
    R_oblique = facing_rotation(np.cos(np.radians(85)) * normal + np.sin(np.radians(85)) * side)
    c = board.center_board
    _, vis = corner_visibility(cam, board, R_oblique, (R @ c + t) - R_oblique @ c)
    assert not vis.any()


def test_same_seed_same_bytes(rig14):
    cam, board = rig14[1], Board.charuco((9, 7), 0.11, 0.085)
    R, t = facing_pose(cam, board, 3.0, np.random.default_rng(4))
    light = BoardLighting.random(np.random.default_rng(5))
    cfg = BoardRenderConfig(poisson_noise=True)
    rays = camera_rays(cam, cfg.supersample)
    a = render_board(cam, board, R, t, rng=np.random.default_rng(9), config=cfg, lighting=light,
                     rays=rays)
    b = render_board(cam, board, R, t, rng=np.random.default_rng(9), config=cfg, lighting=light)
    c = render_board(cam, board, R, t, rng=np.random.default_rng(10), config=cfg, lighting=light,
                     rays=rays)
    assert a.image.tobytes() == b.image.tobytes()
    assert a.image.tobytes() != c.image.tobytes()
    noise = a.image.astype(float) - c.image.astype(float)
    # two noise draws: difference std = sqrt(2) * (read noise (+) shot noise)
    assert 2.5 < noise.std() < 6.0


# ----------------------------------------------------------------------------------------------
# OpenCV detection on the renders
def detect(board: Board, image: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(ids (N,), pixels (N, 2)) found by OpenCV: CharucoDetector, findChessboardCorners +
    cornerSubPix (11x11), ArucoDetector (DICT_APRILTAG_36h11, CORNER_REFINE_SUBPIX)."""
    none = (np.zeros(0, dtype=int), np.zeros((0, 2)))
    if board.kind == "charuco":
        corners, ids, _, _ = cv2.aruco.CharucoDetector(board.cv2_board()).detectBoard(image)
        return none if ids is None else (ids.ravel(), corners.reshape(-1, 2))
    if board.kind == "chessboard":
        ok, corners = cv2.findChessboardCorners(image, board.chessboard_pattern_size)
        if not ok:
            return none
        criteria = (cv2.TERM_CRITERIA_EPS + cv2.TERM_CRITERIA_COUNT, 100, 1e-5)
        corners = cv2.cornerSubPix(image, corners, (11, 11), (-1, -1), criteria)
        return np.arange(len(corners)), corners.reshape(-1, 2)
    params = cv2.aruco.DetectorParameters()
    params.cornerRefinementMethod = cv2.aruco.CORNER_REFINE_SUBPIX
    corners, ids, _ = cv2.aruco.ArucoDetector(board.cv2_dictionary(), params).detectMarkers(image)
    if ids is None:
        return none
    keep = ids.ravel() < board.n_markers_per_face
    tag_ids = ids.ravel()[keep]
    uv = np.concatenate([c.reshape(4, 2) for c, k in zip(corners, keep, strict=True) if k])
    return (4 * tag_ids[:, None] + np.arange(4)).ravel(), uv


def corner_errors(board: Board, image: np.ndarray, truth: np.ndarray) -> np.ndarray:
    """(N, 2) detected minus true pixels (a chessboard may come back reversed: take the order
    that fits)."""
    ids, uv = detect(board, image)
    if len(ids) == 0:
        return np.zeros((0, 2))
    err = uv - truth[ids]
    if board.kind == "chessboard":
        flipped = uv[::-1] - truth[ids]
        err = err if np.abs(err).max() < np.abs(flipped).max() else flipped
    return err


BOARDS = {
    "charuco": Board.charuco((9, 7), 0.11, 0.085),
    "chessboard": Board.chessboard((9, 7), 0.11),
    "aprilgrid": Board.aprilgrid((6, 6), 0.12, 0.3),
}
# RMS per axis on default renders (2x2 rotated grid, blur 0.6 px, noise 2 grey levels) at 3 m,
# where squares are ~52 px (tag cells ~7 px), over 10 poses: charuco 0.067 / 0.063, chessboard
# 0.049 / 0.044 (single poses up to 0.08 and 0.071); aprilgrid 0.21 / 0.19 (cornerSubPix on the
# tags' L-shaped outer corners is biased by blur and box filter; pupil-apriltags: 0.065).
# Bounds leave 1.3-1.8x over the worst single pose, for the two poses drawn here.
RMS_BOUND_PX = {"charuco": 0.12, "chessboard": 0.09, "aprilgrid": 0.35}
MIN_FOUND_FRACTION = 0.9


def _measure(cam, board, distances, n_poses, rays, seed=5):
    rng = np.random.default_rng(seed)
    rows = []
    for distance in distances:
        errs, visible = [], 0
        for k in range(n_poses):
            R, t = facing_pose(cam, board, distance, rng)
            out = render_board(cam, board, R, t, rng=np.random.default_rng(k), rays=rays,
                               lighting=BoardLighting.random(rng))
            visible += int(out.visible.sum())
            errs.append(corner_errors(board, out.image, out.corners_px))
        E = np.concatenate(errs)
        rows.append((distance, len(E), visible, np.sqrt((E ** 2).mean(axis=0)),
                     np.percentile(np.abs(E), 99)))
    return rows


@pytest.mark.parametrize("kind", list(BOARDS))
def test_opencv_finds_rendered_corners_within_subpixel(rig14, kind):
    cam, board = rig14[0], BOARDS[kind]
    rays = camera_rays(cam, 2)
    ((_, found, visible, rms, p99),) = _measure(cam, board, [3.0], 2, rays)
    assert found >= MIN_FOUND_FRACTION * visible
    assert np.all(rms < RMS_BOUND_PX[kind]), (rms, p99)
    assert p99 < 4 * RMS_BOUND_PX[kind]


@pytest.mark.slow
def test_detection_accuracy_table(rig14, capsys):
    """The per-board, per-distance table for docs and the calibration issue (printed)."""
    cam = rig14[0]
    rays = camera_rays(cam, 2)
    lines = ["board       dist   px/square or tag  found/visible  rms_x   rms_y   p99 (px)"]
    for kind, board in BOARDS.items():
        for distance, found, visible, rms, p99 in _measure(cam, board, [2.0, 3.0, 4.5], 6, rays):
            feature = board.square_size_m or board.tag_size_m
            px = feature * cam.fx / distance
            lines.append(f"{kind:10s}  {distance:.1f} m  {px:6.1f}           "
                         f"{found:4d}/{visible:4d}     {rms[0]:.3f}   {rms[1]:.3f}   {p99:.3f}")
            assert found >= MIN_FOUND_FRACTION * visible
            assert np.all(rms < 2.5 * RMS_BOUND_PX[kind])  # far boards: fewer px per square
    with capsys.disabled():
        print("\n" + "\n".join(lines))


_PUPIL_SCRIPT = """
import sys
import numpy as np
import pupil_apriltags
sys.path.insert(0, sys.argv[1])
from tests.rig.sim.board_poses import facing_pose
from tests.rig.sim.test_board_render import BOARDS
from rig.sim.boards import render_board
from rig.drivers.simulated.studio_rig import make_studio_rig

cam, board = make_studio_rig(rng=np.random.default_rng(1))[0], BOARDS["aprilgrid"]
detector = pupil_apriltags.Detector(families="tag36h11", quad_decimate=1.0, refine_edges=True)
rng = np.random.default_rng(6)
errs = []
for k in range(2):
    R, t = facing_pose(cam, board, 3.0, rng)
    out = render_board(cam, board, R, t, rng=np.random.default_rng(k))
    for det in detector.detect(out.image):
        truth = out.corners_px[4 * det.tag_id: 4 * det.tag_id + 4]
        for c in det.corners - 0.5:  # pupil-apriltags: pixel centres at +0.5
            errs.append(c - truth[np.argmin(np.linalg.norm(truth - c, axis=1))])
np.save(sys.argv[2], np.array(errs))
"""


def test_pupil_apriltags_corners_on_aprilgrid(tmp_path):
    """An independent AprilTag detector finds the rendered tag corners without offset.

    Runs in a child process: pupil-apriltags segfaults at random (pupil-labs/apriltags#52, #46),
    which must not take the test session down.
    """
    pytest.importorskip("pupil_apriltags")
    out = tmp_path / "errors.npy"
    run = subprocess.run([sys.executable, "-c", _PUPIL_SCRIPT, str(REPO), str(out)],
                         capture_output=True, text=True, timeout=120)
    if run.returncode < 0:
        pytest.skip(f"pupil-apriltags crashed with signal {-run.returncode} (upstream issue)")
    assert run.returncode == 0, run.stderr
    E = np.load(out)
    assert len(E) >= MIN_FOUND_FRACTION * 4 * 36 * 2
    # measured 0.061-0.068 px per axis (docs/implementation-notes.md Sec. 1: AprilTag outline
    # corners 0.044-0.081 px)
    assert np.all(np.sqrt((E ** 2).mean(axis=0)) < 0.1)
    assert np.all(np.abs(E.mean(axis=0)) < 0.02)  # no offset: the renderer's convention is exact


def test_back_print_of_double_sided_board(rig14):
    board = Board.charuco((9, 7), 0.11, 0.085, double_sided=True, thickness_m=0.005)
    cam = rig14[2]
    R, t = facing_pose(cam, board, 3.0, np.random.default_rng(7), back=True)
    out = render_board(cam, board, R, t, rng=np.random.default_rng(0))
    P = board.corners_per_face
    assert out.face == 1
    assert not out.visible[:P].any() and out.visible[P:].all()
    corners, ids, _, _ = cv2.aruco.CharucoDetector(board.cv2_board(face=1)).detectBoard(out.image)
    assert ids is not None and len(ids) >= MIN_FOUND_FRACTION * P
    err = corners.reshape(-1, 2) - out.corners_px[P + ids.ravel()]  # back ids continue at P
    assert np.sqrt((err ** 2).mean()) < RMS_BOUND_PX["charuco"]
    # the front board's detector finds none of the back print's markers
    _, ids_front, _, _ = cv2.aruco.CharucoDetector(board.cv2_board(face=0)).detectBoard(out.image)
    assert ids_front is None or len(ids_front) == 0


# A renderer scale error (docs/implementation-notes.md Sec. 1: a truncated texture size gave
# 400 ppm) shows up here; the
# detector's own error (~0.025 px at 4x4 sub-samples) leaves 1-35 ppm per pose (measured over 4
# poses: 15, -1, 35, 1 ppm), so the mean of two poses stays within 50 ppm.
SCALE_TOL_PPM = 50.0


def test_triangulated_square_size_matches_board(rig14):
    board = BOARDS["chessboard"]
    cams = [rig14[0], rig14[1]]
    cfg = BoardRenderConfig(supersample=4)
    rays = [camera_rays(c, 4) for c in cams]
    rng = np.random.default_rng(3)
    between = 0.5 * (cams[0].center_world + cams[1].center_world)
    errors_ppm = []
    for k in range(2):
        centre = 0.2 * between * [1, 1, 0] + [0.0, 0.0, 1.1] + rng.normal(0.0, 0.1, 3)
        normal = (between - centre) * [1, 1, 0]
        R = facing_rotation(normal / np.linalg.norm(normal), rng.uniform(-0.3, 0.3))
        t = centre - R @ board.center_board
        uv = []
        for cam, ry in zip(cams, rays, strict=True):
            out = render_board(cam, board, R, t, rng=np.random.default_rng(k), config=cfg,
                               rays=ry)
            err = corner_errors(board, out.image, out.corners_px)
            assert len(err) == board.n_corners
            uv.append(out.corners_px + err)
        X = triangulate(np.stack(uv), cams)
        # the scale of the best similarity X ~ s R X_board + t (Umeyama)
        errors_ppm.append(1e6 * (align_points(board.corner_points(), X, scale=True)[2] - 1.0))
    assert abs(np.mean(errors_ppm)) < SCALE_TOL_PPM, errors_ppm
    assert np.all(np.abs(errors_ppm) < 2 * SCALE_TOL_PPM), errors_ppm


# ----------------------------------------------------------------------------------------------
# board poses of a capture
def _azimuth(p: np.ndarray) -> float:
    return float(np.arctan2(p[1], p[0]))


def test_board_pose_sequence_covers_the_ring(rig14):
    board = BOARDS["charuco"]
    poses = board_pose_sequence(rig14, board, 40, np.random.default_rng(11), floor_pose=True)
    assert len(poses) == 40
    floor, rest = poses[0], poses[1:]
    assert floor.floor and not any(p.floor for p in rest)
    np.testing.assert_allclose(floor.R_world_board @ board.center_board + floor.t_world_board,
                               0.0, atol=1e-12)
    np.testing.assert_allclose(-floor.R_world_board[:, 2], [0, 0, 1])  # printed face up
    counts = np.array([len(p.cameras) for p in rest])
    assert np.mean((counts >= 4) & (counts <= 6)) >= 0.9, counts
    per_camera = {n: sum(n in p.cameras for p in poses) for n in rig14.names}
    assert min(per_camera.values()) >= 6, per_camera
    # cameras sharing a one-sided board are never far apart on the ring (never opposite)
    az = {c.name: _azimuth(c.center_world) for c in rig14}
    for p in rest:
        for a in p.cameras:
            for b in p.cameras:
                gap = abs((az[a] - az[b] + np.pi) % (2 * np.pi) - np.pi)
                assert gap < np.radians(150), (a, b)
    # the camera graph over shared views is connected
    reached, frontier = {rig14.names[0]}, [rig14.names[0]]
    while frontier:
        n = frontier.pop()
        for p in poses:
            if n in p.cameras:
                new = set(p.cameras) - reached
                reached |= new
                frontier += list(new)
    assert reached == set(rig14.names)
    # whole plate above the floor and below 2.3 m
    x0, x1, y0, y1 = board.plate_bounds_m
    plate = np.array([[x0, y0, 0], [x1, y0, 0], [x1, y1, 0], [x0, y1, 0]])
    for p in rest:
        z = (plate @ p.R_world_board.T + p.t_world_board)[:, 2]
        assert z.min() >= 0.05 and z.max() <= 2.3
    again = board_pose_sequence(rig14, board, 40, np.random.default_rng(11), floor_pose=True)
    assert all(np.array_equal(a.t_world_board, b.t_world_board) for a, b in zip(poses, again,
                                                                                 strict=True))


def test_cameras_listed_by_the_sequence_see_the_whole_board(rig14):
    board = BOARDS["charuco"]
    poses = board_pose_sequence(rig14, board, 6, np.random.default_rng(12))
    for p in poses:
        for cam in rig14:
            vis = corner_visibility(cam, board, p.R_world_board, p.t_world_board,
                                    max_obliquity_deg=65.0)[1]
            assert vis.all() == (cam.name in p.cameras)
