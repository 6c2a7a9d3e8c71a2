"""The GL renderer (:mod:`rig.render`) against independent ground truth
(:mod:`tests.rig.render.references`: a numpy ray caster, a ``cv2.fillConvexPoly`` rasteriser,
``rig.geometry.projection``). Images are 256 px except one 1024 px check. The studio scene
rendered with it is tested in tests/rig/sim/test_studio_scene.py.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import trimesh

from rig.camera import Camera
from rig.drivers.simulated.studio_rig import make_studio_rig
from rig.errors import ConfigError, ShapeError
from rig.geometry.projection import project, unproject, world_to_camera
from rig.render import (
    Mesh,
    PinholeRenderer,
    Renderer,
    landmark_visibility,
    opencv_clip_from_camera,
    srgb_to_linear,
)
from rig.sim.studio_scene import StudioSceneConfig, render_studio_frame
from tests.rig.render.references import (
    SIZE,
    boundary_band,
    fillpoly_mask,
    marker_quads,
    person,
    raycast,
    rig_camera,
    scene,
    strong_k1,
    undistorted,
)

#: float32 depth at 3-6 m: a few micrometres; GL's perspective-correct interpolation adds ~1e-5
DEPTH_EXACT_M = 1e-4


@pytest.fixture(scope="module")
def renderer3():
    with Renderer(SIZE, SIZE, supersample=3) as r:
        yield r


# --- projection convention ---------------------------------------------------------------------
@pytest.mark.parametrize("skew", [0.0, 2.0])
def test_clip_matrix_maps_opencv_pixels_to_window_centres(skew):
    """Pixel (u, v) of OpenCV is GL window (u + 0.5, v + 0.5), read back as row v (no flip)."""
    K = np.array([[300.0, skew, 120.3], [0.0, 310.0, 90.7], [0, 0, 1]])
    size = (250, 200)
    P = opencv_clip_from_camera(K, size, 0.1, 50.0)
    rng = np.random.default_rng(0)
    X = np.concatenate([rng.uniform(-1, 1, (50, 2)), rng.uniform(1, 10, (50, 1))], axis=1)
    if skew == 0.0:
        uv = cv2.projectPoints(X, np.zeros(3), np.zeros(3), K, None)[0][:, 0]
    else:  # cv2.projectPoints ignores K[0, 1]; rig's project() honours it
        uv = project(X, Camera("c", size, K))
    clip = np.concatenate([X, np.ones((50, 1))], 1) @ P.T
    ndc = clip[:, :3] / clip[:, 3:]
    window = (ndc[:, :2] + 1) / 2 * np.array(size)  # GL window coordinates
    np.testing.assert_allclose(window - 0.5, uv, atol=1e-9)
    # z: near -> -1, far -> +1
    zn = (P[2] @ [0, 0, 0.1, 1]) / 0.1
    zf = (P[2] @ [0, 0, 50.0, 1]) / 50.0
    np.testing.assert_allclose([zn, zf], [-1.0, 1.0], atol=1e-12)


@pytest.mark.parametrize("camera_kind", ["undistorted", "rig", "strong_k1"])
def test_markers_land_on_the_projected_pixel(camera_kind, renderer1, renderer3):
    """A marker around a point lights exactly the pixel that cv2/project() puts the point in."""
    cam = rig_camera(2)
    if camera_kind == "undistorted":
        cam, r, half, jitter = undistorted(cam), renderer1, 0.45, 0.4
    else:
        # nearest pinhole sample within 0.5 / 3 px: the marker must be larger than that
        cam = cam if camera_kind == "rig" else strong_k1(cam)
        r, half, jitter = renderer3, 0.5, 0.15
    rng = np.random.default_rng(7)
    grid = np.stack(np.meshgrid(np.arange(6, SIZE - 6, 22), np.arange(6, SIZE - 6, 22)), -1)
    centres = grid.reshape(-1, 2) + rng.uniform(-jitter, jitter, (grid.size // 2, 2))
    depths = rng.uniform(2.0, 6.0, len(centres))
    verts, faces = marker_quads(cam, centres, depths, half)
    # the marker centre projects where it was placed (projection round trip)
    centre_world = (unproject(centres, cam) * depths[:, None] - cam.t_cam_world) @ cam.R_cam_world
    uv = project(centre_world, cam)
    np.testing.assert_allclose(uv, centres, atol=1e-8)
    res = r.render_mesh(cam, verts, faces)
    expected = np.zeros((SIZE, SIZE), bool)
    ij = np.rint(uv).astype(int)
    expected[ij[:, 1], ij[:, 0]] = True
    assert np.array_equal(res.mask, expected), (
        f"{np.sum(res.mask & ~expected)} extra, {np.sum(expected & ~res.mask)} missing pixels")
    # and the pixel carries the marker's faces and depth
    marker = res.face_id[ij[:, 1], ij[:, 0]] % len(centres)  # faces: all first halves, then
    # all second halves of the markers
    np.testing.assert_array_equal(marker, np.arange(len(centres)))
    np.testing.assert_allclose(res.depth[ij[:, 1], ij[:, 0]], depths, atol=DEPTH_EXACT_M)


# --- mask, depth and face ids against independent references -----------------------------------
def test_undistorted_odd_supersample_is_exact_against_raycasting(renderer3):
    """No distortion, odd supersample: every output centre is a GL sample: exact agreement."""
    cam = undistorted(rig_camera(5))
    mesh = scene()
    res = renderer3.render_mesh(cam, mesh.vertices, mesh.faces)
    mask, z, face = raycast(cam, mesh.vertices, mesh.faces)
    # ties (a centre exactly on an edge) are resolved differently; they are measure-zero
    assert np.sum(res.mask != mask) <= 3
    both = res.mask & mask
    same = both & (res.face_id == face)
    assert np.sum(both & ~same) <= 3  # a centre on an edge shared by two faces, likewise
    assert np.max(np.abs(res.depth[same] - z[same])) < DEPTH_EXACT_M
    assert np.all(np.isinf(res.depth[~res.mask])) and np.all(res.face_id[~res.mask] == -1)


def test_camera_depth_pass_is_exact_against_raycasting(renderer1):
    """The depth-only pass into a pinhole canvas (the template's visibility and silhouettes):
    at every pixel centre the nearest surface's camera z, inf where the ray misses."""
    cam = undistorted(rig_camera(5))
    mesh = scene()
    with PinholeRenderer() as r:
        depth = r.camera_depth(cam.K, cam.T_cam_world, cam.image_size,
                               [Mesh(mesh.vertices, mesh.faces)])
    mask, z, _ = raycast(cam, mesh.vertices, mesh.faces)
    assert depth.shape == (cam.height, cam.width) and depth.dtype == np.float32
    hit = np.isfinite(depth)
    assert np.sum(hit != mask) <= 3  # ties at centres exactly on an edge, as above
    err = np.abs(depth[hit & mask] - z[hit & mask])
    assert np.sum(err >= DEPTH_EXACT_M) <= 3  # a centre on an occluding edge, likewise
    # the same z as the shaded pass's geometry layer of the lens renderer
    res = renderer1.render_mesh(cam, mesh.vertices, mesh.faces)
    np.testing.assert_array_equal(np.isfinite(depth), res.mask)
    np.testing.assert_allclose(depth[res.mask], res.depth[res.mask], atol=DEPTH_EXACT_M)


@pytest.mark.parametrize("supersample", [1, 3])
def test_distorted_mask_and_depth_against_raycasting(supersample, renderer1, renderer3):
    """With lens distortion the nearest pinhole sample is within 0.5 / s px of the ray."""
    r = renderer1 if supersample == 1 else renderer3
    cam = rig_camera(5)
    assert abs(cam.dist[0]) > 0.01  # the rig camera is distorted
    mesh = scene()
    res = r.render_mesh(cam, mesh.vertices, mesh.faces)
    mask, z, face = raycast(cam, mesh.vertices, mesh.faces)
    wrong = res.mask != mask
    iou = np.sum(res.mask & mask) / np.sum(res.mask | mask)
    print(f"supersample {supersample}: IoU {iou:.5f}, {wrong.sum()} disagreeing pixels "
          f"of {mask.sum()}")
    assert iou > 0.99
    assert np.all(boundary_band(mask)[wrong]), "disagreements off the silhouette boundary"
    same = res.mask & mask & (res.face_id == face)
    err = np.abs(res.depth[same] - z[same])
    print(f"depth error median {np.median(err) * 1e3:.3f} mm, p99 "
          f"{np.percentile(err, 99) * 1e3:.3f} mm")
    assert np.median(err) < 1e-3
    # the error is the depth gradient times the sample offset (<= 0.5 / s pinhole pixels,
    # about 0.55 / s output pixels at this lens's corners): bound it by the exact gradient
    dz_dv, dz_du = np.gradient(np.where(mask, z, np.nan))
    slope = (np.abs(dz_du) + np.abs(dz_dv))[same]
    ok = np.isfinite(slope)
    assert ok.mean() > 0.9  # the gradient is undefined next to the silhouette
    assert np.all(err[ok] <= 0.6 / supersample * slope[ok] + DEPTH_EXACT_M)


def test_mask_against_fillconvexpoly_rasteriser(renderer1):
    cam = rig_camera(9)
    mesh = scene()
    res = renderer1.render_mesh(cam, mesh.vertices, mesh.faces)
    ref = fillpoly_mask(cam, mesh.vertices, mesh.faces)
    wrong = res.mask != ref
    iou = np.sum(res.mask & ref) / np.sum(res.mask | ref)
    print(f"vs fillConvexPoly at 8x: IoU {iou:.5f}, {wrong.sum()} disagreeing pixels")
    assert iou > 0.99
    assert np.all(boundary_band(ref)[wrong])


def test_full_size_rig_camera_mask_and_depth():
    """The one 1024 px check: a studio camera, its own distortion, a person-sized capsule."""
    cam = make_studio_rig(rng=np.random.default_rng(11))[4]
    body = person()
    with Renderer(*cam.image_size, supersample=1) as r:
        res = r.render_mesh(cam, body.vertices, body.faces)
    ref = fillpoly_mask(cam, body.vertices, body.faces, scale=4)
    wrong = res.mask != ref
    iou = np.sum(res.mask & ref) / np.sum(res.mask | ref)
    print(f"1024 px: IoU {iou:.5f}, {wrong.sum()} disagreeing of {ref.sum()} pixels")
    assert iou > 0.995
    assert np.all(boundary_band(ref)[wrong])
    # depth at the body's point nearest the camera against the analytic capsule: axis from
    # z = 0.22 to 1.42 m, radius 0.22 m (the 32-gon's sagitta is 1 mm; the surface faces the
    # camera there, so the sub-pixel sample offset adds nothing to first order)
    c = cam.center_world
    axis_point = np.array([0.0, 0.0, np.clip(c[2], 0.22, 1.42)])
    near = axis_point + 0.22 * (c - axis_point) / np.linalg.norm(c - axis_point)
    u, v = np.rint(project(near, cam)).astype(int)
    z_near = world_to_camera(near, cam)[2]
    assert abs(res.depth[v, u] - z_near) < 3e-3


# --- colour, texture and inputs ----------------------------------------------------------------
def test_texture_orientation_uv_v_up(renderer1):
    """uv (OBJ convention, v up) on a quad facing the camera: the texture's top row is on top."""
    cam = undistorted(rig_camera(0))
    ctr = np.array([SIZE / 2, SIZE / 2])
    verts, faces = marker_quads(cam, ctr[None], np.array([3.0]), 60.0)
    # marker corners: (-,-) (+,-) (+,+) (-,+) in pixels: top-left, top-right, bottom-right, ...
    uv = np.array([[0.0, 1.0], [1.0, 1.0], [1.0, 0.0], [0.0, 0.0]])
    tex = np.zeros((8, 8, 3), np.uint8)
    tex[:4, :, 0] = 255  # top half red
    tex[4:, :4, 2] = 255  # bottom-left blue
    tex[4:, 4:, 1] = 255  # bottom-right green
    res = renderer1.render_mesh(cam, verts, faces, uv=uv, texture=tex)
    top = res.rgb[int(ctr[1]) - 40, int(ctr[0])]
    bl = res.rgb[int(ctr[1]) + 40, int(ctr[0]) - 40]
    br = res.rgb[int(ctr[1]) + 40, int(ctr[0]) + 40]
    np.testing.assert_allclose(top, [1, 0, 0], atol=0.02)
    np.testing.assert_allclose(bl, [0, 0, 1], atol=0.02)
    np.testing.assert_allclose(br, [0, 1, 0], atol=0.02)
    # per-face-corner uv gives the same image as per-vertex uv
    res2 = renderer1.render_mesh(cam, verts, faces, uv=uv[faces], texture=tex)
    np.testing.assert_array_equal(res.rgb, res2.rgb)
    # the texture is sRGB-encoded: 8-bit 128 decodes to linear 0.2158 (GL's sRGB decode is
    # specified to within about 1 LSB of the 8-bit value)
    grey = renderer1.render_mesh(cam, verts, faces, uv=uv, texture=np.full_like(tex, 128))
    np.testing.assert_allclose(grey.rgb[128, 128], srgb_to_linear(128 / 255), atol=2e-3)


def test_vertex_colours_linear_and_srgb(renderer1):
    cam = undistorted(rig_camera(0))
    verts, faces = marker_quads(cam, np.array([[128.0, 128.0]]), np.array([3.0]), 50.0)
    lin = renderer1.render_mesh(cam, verts, faces, vertex_colors=np.full((4, 3), 0.25))
    np.testing.assert_allclose(lin.rgb[128, 128], 0.25, atol=1e-6)
    enc = renderer1.render_mesh(cam, verts, faces,
                                vertex_colors=np.full((4, 3), 128, np.uint8))
    np.testing.assert_allclose(enc.rgb[128, 128], srgb_to_linear(128 / 255), atol=1e-6)


@pytest.mark.parametrize("edge", [100.1, 100.4, 100.7])
def test_supersampled_colour_is_the_pixel_coverage(edge):
    """A white half plane ending at u = edge: the pixel it cuts gets its covered fraction."""
    s = 4
    cam = undistorted(rig_camera(0))
    with Renderer(SIZE, SIZE, supersample=s) as r:
        centres = np.array([[edge - 200.0, 128.0]])
        verts, faces = marker_quads(cam, centres, np.array([3.0]), 200.0)
        res = r.render_mesh(cam, verts, faces, vertex_colors=np.ones((4, 3)))
    coverage = edge - 99.5  # of pixel 100, whose footprint is [99.5, 100.5]
    col = res.rgb[128, 100, 0]
    # s samples per pixel (the trapezoid rule: the border sample counts half in each pixel)
    assert abs(col - coverage) <= 1.0 / s + 1e-6
    assert res.rgb[128, 101, 0] <= 0.5 / s + 1e-6
    assert col + res.rgb[128, 101, 0] == pytest.approx(coverage, abs=1.0 / s)
    assert res.rgb[128, 99, 0] == pytest.approx(1.0) and res.rgb[128, 102, 0] == 0.0


def test_bad_inputs(renderer1):
    cam = rig_camera(0)
    with pytest.raises(ConfigError):
        renderer1.render_mesh(cam.scaled(0.5), np.zeros((3, 3)), np.array([[0, 1, 2]]))
    with pytest.raises(ShapeError):
        Mesh(np.zeros((3, 3)), np.array([[0, 1, 3]]))
    with pytest.raises(ShapeError):
        Mesh(np.zeros((3, 2)), np.array([[0, 1, 2]]))
    with pytest.raises(ShapeError):
        Mesh(np.zeros((3, 3)), np.array([[0, 1, 2]]), texture=np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(ShapeError):
        Mesh(np.zeros((3, 3)), np.array([[0, 1, 2]]), uv=np.zeros((2, 2)),
             texture=np.zeros((4, 4, 3), np.uint8))
    with pytest.raises(ConfigError):
        Renderer(SIZE, SIZE, supersample=0)


# --- landmark visibility -----------------------------------------------------------------------
def test_landmark_visibility_with_occluders(renderer1):
    cam = undistorted(rig_camera(0))
    c = cam.center_world
    target = np.array([0.0, 0.0, 1.0])
    toward = (c - target) / np.linalg.norm(c - target)
    sphere = trimesh.creation.icosphere(3, radius=0.3)
    sphere.apply_translation(target)
    res = renderer1.render_mesh(cam, sphere.vertices, sphere.faces)
    side = np.cross(toward, [0, 0, 1.0])
    side /= np.linalg.norm(side)
    points = np.array([
        target + 0.3 * toward,            # on the visible surface
        target - 0.6 * toward,            # behind the sphere: occluded
        target,                           # the centre: 0.3 m behind the surface
        target + 0.8 * side - 0.6 * toward,  # beside the sphere, nothing in front
        target + 50.0 * side,             # outside the image
        c + 0.5 * (c - target),           # behind the camera
    ])
    uv, vis = landmark_visibility(cam, points, res.depth, tolerance_m=0.02)
    np.testing.assert_array_equal(vis, [True, False, False, True, False, False])
    _, vis_tol = landmark_visibility(cam, points, res.depth, tolerance_m=0.35)
    assert vis_tol[2], "a joint centre inside the body is visible with a body-sized tolerance"
    assert np.all(np.isnan(uv[5]))
    np.testing.assert_allclose(uv[:4], project(points[:4], cam))


# --- context reuse -----------------------------------------------------------------------------
def _rss_bytes() -> int:
    with open("/proc/self/statm") as fh:
        return int(fh.read().split()[1]) * 4096


def test_context_reused_without_leaking():
    cams = [rig_camera(i, size=96) for i in range(3)]
    body = person()
    cfg = StudioSceneConfig(shadow_map_px=128)
    with Renderer(96, 96, supersample=1) as r:
        for i in range(10):  # warm-up: maps, programs, buffers
            render_studio_frame(r, cams[i % 3], Mesh(body.vertices + 0.01 * i, body.faces), cfg,
                                np.random.default_rng(i))
            r.render_mesh(cams[i % 3], body.vertices, body.faces)
        objects, rss = r.gl_object_count(), _rss_bytes()
        ctx = r.ctx
        for i in range(60):
            moved = Mesh(body.vertices + [0.002 * i, 0.0, 0.0], body.faces)
            render_studio_frame(r, cams[i % 3], moved, cfg, np.random.default_rng(i),
                                previous_vertices=body.vertices)
            r.render_mesh(cams[i % 3], moved.vertices, moved.faces)
        assert r.ctx is ctx
        assert r.gl_object_count() == objects
        growth = _rss_bytes() - rss
        assert growth < 30e6, f"resident memory grew {growth / 1e6:.1f} MB over 120 renders"


def test_benchmark_runs_and_writes_json(tmp_path):
    """The benchmark's entry point on a tiny studio (its timings are not asserted)."""
    import json

    from bench.bench_render import main

    out = tmp_path / "render.json"
    assert main(["--size", "64", "--cameras", "2", "--frames", "1", "--repeat", "1",
                 "--out", str(out)]) == 0
    res = json.loads(out.read_text())
    assert res["image_size"] == [64, 64] and res["cameras"] == 2
    for key in ("fillconvexpoly_reference", "render_mesh_unlit", "studio_frame"):
        assert res[key]["median_s"] > 0
    assert res["projected_session_s"]["total"] > 0
