"""The GL renderer and the studio scene against independent ground truth.

References: ``rig.geometry.projection`` (matches ``cv2.projectPoints`` to 1e-12) for where a
point must land; a numpy Moller-Trumbore ray caster through each exact pixel-centre ray (the
mask's definition) for mask, depth and face ids; ``cv2.fillConvexPoly`` per triangle at 8x
resolution as a second, unrelated rasteriser. Images are 256 px except one 1024 px check.
"""

from __future__ import annotations

import cv2
import numpy as np
import pytest
import trimesh

from rig.camera import Camera
from rig.drivers.simulated.studio_rig import make_studio_rig
from rig.errors import ConfigError, ShapeError
from rig.geometry.projection import project, rays_world, unproject, world_to_camera
from rig.render import (
    Mesh,
    PinholeRenderer,
    Renderer,
    landmark_visibility,
    opencv_clip_from_camera,
    srgb_to_linear,
)
from rig.sim.studio_scene import (
    StudioLight,
    StudioSceneConfig,
    bayer_mosaic,
    render_empty_studio,
    render_studio_frame,
    tone_lut,
)

SIZE = 256
#: float32 depth at 3-6 m: a few micrometres; GL's perspective-correct interpolation adds ~1e-5
DEPTH_EXACT_M = 1e-4


# --- scenes and references ---------------------------------------------------------------------
def _scene() -> trimesh.Trimesh:
    """Overlapping sphere, rotated box and capsule around the volume centre (occlusions)."""
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.35)
    sphere.apply_translation([0.0, 0.0, 1.45])
    box = trimesh.creation.box([0.5, 0.35, 0.3])
    box.apply_transform(trimesh.transformations.rotation_matrix(0.6, [0.3, 0.2, 0.9]))
    box.apply_translation([0.15, -0.1, 0.9])
    capsule = trimesh.creation.capsule(height=0.8, radius=0.15, count=[24, 24])
    capsule.apply_translation([-0.2, 0.15, 0.55])
    return trimesh.util.concatenate([sphere, box, capsule])


def _person() -> trimesh.Trimesh:
    """A capsule person stand-in standing on the floor."""
    body = trimesh.creation.capsule(height=1.2, radius=0.22, count=[32, 32])
    body.apply_translation([0.0, 0.0, 0.82])
    return body


def _rig_camera(index: int, size: int = SIZE, seed: int = 3) -> Camera:
    cam = make_studio_rig(rng=np.random.default_rng(seed))[index]
    return cam.scaled(size / cam.width)


def _undistorted(cam: Camera) -> Camera:
    out = cam.copy()
    out.dist = np.zeros(5)
    return out


def _strong_k1(cam: Camera) -> Camera:
    out = cam.copy()
    out.dist = np.array([-0.32, 0.09, 1e-3, -8e-4, 0.0])
    return out


def raycast(camera: Camera, vertices: np.ndarray, faces: np.ndarray):
    """Exact ray casting through every pixel centre: (mask, depth z, face id), numpy only."""
    w, h = camera.image_size
    u, v = np.meshgrid(np.arange(w, dtype=float), np.arange(h, dtype=float))
    o, d = rays_world(np.stack([u, v], -1), camera)
    o, d = o.reshape(-1, 3), d.reshape(-1, 3)
    best_t = np.full(w * h, np.inf)
    best_f = np.full(w * h, -1)
    uv = project(vertices, camera)
    for fi, tri in enumerate(faces):
        p = uv[tri]
        x0, y0 = np.floor(p.min(0)).astype(int) - 2
        x1, y1 = np.ceil(p.max(0)).astype(int) + 2
        x0, y0, x1, y1 = max(x0, 0), max(y0, 0), min(x1, w - 1), min(y1, h - 1)
        if x1 < x0 or y1 < y0:
            continue
        idx = (np.arange(y0, y1 + 1)[:, None] * w + np.arange(x0, x1 + 1)[None, :]).ravel()
        v0, v1, v2 = vertices[tri]
        e1, e2 = v1 - v0, v2 - v0
        dd = d[idx]
        pvec = np.cross(dd, e2)
        det = pvec @ e1
        ok = np.abs(det) > 1e-14
        inv = np.where(ok, 1.0 / np.where(ok, det, 1.0), 0.0)
        tvec = o[idx] - v0
        bu = np.sum(tvec * pvec, -1) * inv
        qvec = np.cross(tvec, e1)
        bv = np.sum(dd * qvec, -1) * inv
        t = (qvec @ e2) * inv
        hit = ok & (bu >= 0) & (bv >= 0) & (bu + bv <= 1) & (t > 0) & (t < best_t[idx])
        best_t[idx[hit]] = t[hit]
        best_f[idx[hit]] = fi
    mask = best_f >= 0
    z = np.full(w * h, np.inf)
    z[mask] = world_to_camera(o[mask] + best_t[mask, None] * d[mask], camera)[:, 2]
    return mask.reshape(h, w), z.reshape(h, w), best_f.reshape(h, w)


def fillpoly_mask(camera: Camera, vertices: np.ndarray, faces: np.ndarray,
                  scale: int = 8) -> np.ndarray:
    """cv2.fillConvexPoly per projected triangle at ``scale`` x resolution, point-sampled at
    the pixel centres (hi-res pixel ``scale * u`` is output pixel ``u``'s centre)."""
    w, h = camera.image_size
    shift = 4
    img = np.zeros((h * scale, w * scale), np.uint8)
    pts = np.round(project(vertices, camera) * scale * (1 << shift)).astype(np.int32)
    for tri in faces:
        cv2.fillConvexPoly(img, pts[tri], 1, lineType=cv2.LINE_8, shift=shift)
    return img[::scale, ::scale] > 0


def boundary_band(mask: np.ndarray, width_px: int = 1) -> np.ndarray:
    """Pixels within ``width_px`` of the mask's boundary (both sides)."""
    k = np.ones((2 * width_px + 1, 2 * width_px + 1), np.uint8)
    m = mask.astype(np.uint8)
    return (cv2.dilate(m, k) != cv2.erode(m, k))


def marker_quads(camera: Camera, centres_px: np.ndarray, depths_m: np.ndarray,
                 half_px: float) -> tuple[np.ndarray, np.ndarray]:
    """Tiny planar squares whose corners sit exactly on the rays through ``centre +- half_px``."""
    offsets = np.array([[-1, -1], [1, -1], [1, 1], [-1, 1]], float) * half_px
    corners = centres_px[:, None, :] + offsets[None]  # (M, 4, 2)
    X_cam = unproject(corners, camera) * depths_m[:, None, None]  # (M, 4, 3)
    X_world = (X_cam - camera.t_cam_world) @ camera.R_cam_world  # R^T (x - t)
    verts = X_world.reshape(-1, 3)
    base = 4 * np.arange(len(centres_px))[:, None]
    faces = np.concatenate([base + [0, 1, 2], base + [0, 2, 3]])
    return verts, faces


@pytest.fixture(scope="module")
def renderer1():
    with Renderer(SIZE, SIZE, supersample=1) as r:
        yield r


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
    cam = _rig_camera(2)
    if camera_kind == "undistorted":
        cam, r, half, jitter = _undistorted(cam), renderer1, 0.45, 0.4
    else:
        # nearest pinhole sample within 0.5 / 3 px: the marker must be larger than that
        cam = cam if camera_kind == "rig" else _strong_k1(cam)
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
    cam = _undistorted(_rig_camera(5))
    mesh = _scene()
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
    cam = _undistorted(_rig_camera(5))
    mesh = _scene()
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
    cam = _rig_camera(5)
    assert abs(cam.dist[0]) > 0.01  # the rig camera is distorted
    mesh = _scene()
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
    cam = _rig_camera(9)
    mesh = _scene()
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
    body = _person()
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
    cam = _undistorted(_rig_camera(0))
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
    cam = _undistorted(_rig_camera(0))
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
    cam = _undistorted(_rig_camera(0))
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
    cam = _rig_camera(0)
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
    cam = _undistorted(_rig_camera(0))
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
    cams = [_rig_camera(i, size=96) for i in range(3)]
    body = _person()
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


# --- the studio --------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def studio():
    """(renderer, camera, subject mesh, config) for a quick studio at 256 px."""
    cam = _rig_camera(3)
    body = _person()
    colours = np.tile([0.45, 0.22, 0.18], (len(body.vertices), 1))  # a red-brown garment
    return cam, Mesh(body.vertices, body.faces, vertex_colors=colours)


def test_studio_background_is_green_and_mask_is_the_subjects(studio, renderer1):
    cam, subject = studio
    cfg = StudioSceneConfig()
    frame = render_studio_frame(renderer1, cam, subject, cfg, np.random.default_rng(0))
    alone = renderer1.render_mesh(cam, subject.vertices, subject.faces)
    np.testing.assert_array_equal(frame.mask, alone.mask)
    np.testing.assert_array_equal(frame.depth, alone.depth)
    np.testing.assert_array_equal(frame.face_id, alone.face_id)
    assert frame.rgb.dtype == np.uint8 and frame.rgb.shape == (SIZE, SIZE, 3)
    hsv = cv2.cvtColor(frame.rgb, cv2.COLOR_RGB2HSV)
    away = ~cv2.dilate(frame.mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    hue = hsv[..., 0][away]  # OpenCV hue in [0, 180): green is 60
    assert np.mean((hue > 45) & (hue < 80)) > 0.99
    assert np.mean(hsv[..., 1][away] > 100) > 0.99  # saturated, as chroma paint is
    inner = cv2.erode(frame.mask.astype(np.uint8), np.ones((7, 7), np.uint8)).astype(bool)
    assert np.mean((hsv[..., 0][inner] < 20) | (hsv[..., 0][inner] > 160)) > 0.95  # red-brown


def test_empty_studio_and_shadows(studio, renderer1):
    cam, subject = studio
    cfg = StudioSceneConfig(noise=False)
    frame = render_studio_frame(renderer1, cam, subject, cfg, np.random.default_rng(0))
    empty = render_empty_studio(renderer1, cam, cfg, np.random.default_rng(0))
    assert not empty.mask.any() and np.all(np.isinf(empty.depth)) and np.all(empty.face_id == -1)
    bg = ~cv2.dilate(frame.mask.astype(np.uint8), np.ones((5, 5), np.uint8)).astype(bool)
    ratio = frame.linear_rgb[..., 1][bg] / empty.linear_rgb[..., 1][bg]
    # the subject only takes light away (shadows); most of the studio is untouched
    assert ratio.max() < 1.0 + 1e-4
    assert np.mean(np.abs(ratio - 1.0) < 1e-4) > 0.7


@pytest.mark.parametrize("surface", ["floor", "wall"])
def test_shadows_fall_where_the_light_is_blocked(surface, studio, renderer1):
    """One shadow-casting light: the body's shadow lies on the line from the light through it."""
    _, subject = studio
    if surface == "floor":
        light = StudioLight((1.8, 1.3, 3.6), irradiance=1.0, casts_shadow=True)
        through = np.array([0.0, 0.0, 0.8])
    else:
        light = StudioLight((-2.3, -1.5, 1.9), (0.0, 0.0, 1.2), irradiance=1.0,
                            casts_shadow=True)
        through = np.array([0.0, 0.0, 1.45])
    cfg = StudioSceneConfig(noise=False, lights=(light,), ambient=0.02, vignetting=0.0)
    eye = np.array(light.position_m)
    d = through - eye
    if surface == "floor":
        hit = eye + d * eye[2] / -d[2]
    else:  # the cylinder r = wall_radius_m (above the cove)
        a, b = d[:2] @ d[:2], 2 * eye[:2] @ d[:2]
        c = eye[:2] @ eye[:2] - cfg.wall_radius_m ** 2
        hit = eye + d * (-b + np.sqrt(b * b - 4 * a * c)) / (2 * a)
        assert hit[2] > cfg.cove_radius_m
    # a camera that sees the shadow point well away from the body's image
    cams = [_rig_camera(i) for i in range(14)]

    def clearance_deg(cam):
        c = cam.center_world
        u1, u2 = hit - c, through - c
        return np.degrees(np.arccos(u1 @ u2 / np.linalg.norm(u1) / np.linalg.norm(u2)))

    inside = [cam for cam in cams if np.all((project(hit, cam) > 10) & (project(hit, cam) < 246))]
    cam = max(inside, key=clearance_deg)
    assert clearance_deg(cam) > 8.0
    frame = render_studio_frame(renderer1, cam, subject, cfg, np.random.default_rng(0))
    empty = render_empty_studio(renderer1, cam, cfg, np.random.default_rng(0))
    u, v = np.rint(project(hit, cam)).astype(int)
    assert not frame.mask[v, u]
    ratio = frame.linear_rgb[v - 1:v + 2, u - 1:u + 2, 1] / empty.linear_rgb[v - 1:v + 2,
                                                                             u - 1:u + 2, 1]
    # umbra: only the ambient 0.02 remains of roughly 0.2-0.5 irradiance
    print(f"{surface} shadow: {ratio.max():.3f} of the unshadowed radiance")
    assert ratio.max() < 0.25, f"no shadow on the {surface} ({ratio.max():.2f})"


def test_green_spill_on_the_subject(studio, renderer1):
    cam, subject = studio
    off = StudioSceneConfig(noise=False, spill_bounce=0.0, spill_rim=0.0, vignetting=0.0)
    on = StudioSceneConfig(noise=False, vignetting=0.0)
    f_off = render_studio_frame(renderer1, cam, subject, off, np.random.default_rng(0))
    f_on = render_studio_frame(renderer1, cam, subject, on, np.random.default_rng(0))
    inner = cv2.erode(f_off.mask.astype(np.uint8), np.ones((3, 3), np.uint8)).astype(bool)
    # white lights, no spill: colour ratios are the albedo's everywhere on the subject
    g_over_r = f_off.linear_rgb[..., 1][inner] / f_off.linear_rgb[..., 0][inner]
    np.testing.assert_allclose(g_over_r, 0.22 / 0.45, rtol=1e-4)
    # spill raises green, most near the silhouette (grazing angles)
    gain = f_on.linear_rgb[..., 1] / f_off.linear_rgb[..., 1]
    rim = inner & boundary_band(f_off.mask, 3)
    core = cv2.erode(f_off.mask.astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool)
    assert np.all(gain[inner] > 1.0)
    assert np.median(gain[rim]) > np.median(gain[core]) + 0.1
    red_gain = f_on.linear_rgb[..., 0][inner] / f_off.linear_rgb[..., 0][inner]
    assert np.median(gain[inner]) > np.median(red_gain)


def test_noise_is_seeded_and_poisson_gaussian(studio, renderer1):
    cam, subject = studio
    cfg = StudioSceneConfig()
    a = render_studio_frame(renderer1, cam, subject, cfg, np.random.default_rng(42))
    b = render_studio_frame(renderer1, cam, subject, cfg, np.random.default_rng(42))
    c = render_studio_frame(renderer1, cam, subject, cfg, np.random.default_rng(43))
    assert a.rgb.tobytes() == b.rgb.tobytes() and a.bayer.tobytes() == b.bayer.tobytes()
    assert a.rgb.tobytes() != c.rgb.tobytes()
    # the noise statistics on a linear 12-bit three-chip sensor: var = e + read^2 (electrons)
    lin = StudioSceneConfig(sensor="rgb", tone="linear", adc_bits=8, full_well_e=2000.0,
                            read_noise_e=10.0)
    clean = render_studio_frame(renderer1, cam, subject, StudioSceneConfig(
        sensor="rgb", tone="linear", adc_bits=8, noise=False), np.random.default_rng(0))
    noisy = render_studio_frame(renderer1, cam, subject, lin, np.random.default_rng(1))
    x = clean.linear_rgb[..., 1]
    sel = (x > 0.1) & (x < 0.8)
    e = x[sel] * lin.full_well_e
    lsb_e = lin.full_well_e / 255.0
    resid = noisy.rgb[..., 1][sel].astype(float) * lsb_e - e
    expected_var = e + lin.read_noise_e ** 2 + lsb_e ** 2 / 12.0  # + quantisation
    z = resid / np.sqrt(expected_var)
    assert abs(np.mean(z)) < 0.05
    assert np.std(z) == pytest.approx(1.0, rel=0.05)


def test_bayer_mosaic_layout(studio, renderer1):
    cam, subject = studio
    cfg = StudioSceneConfig(noise=False)
    frame = render_studio_frame(renderer1, cam, subject, cfg, np.random.default_rng(0))
    assert frame.bayer.shape == (SIZE, SIZE) and frame.bayer.dtype == np.uint8
    levels = 2 ** cfg.adc_bits - 1
    code = np.clip(np.rint(frame.linear_rgb * levels), 0, levels).astype(int)
    want = tone_lut(cfg)[code]  # (H, W, 3) what each channel's photosite would read
    np.testing.assert_array_equal(frame.bayer[0::2, 0::2], want[0::2, 0::2, 0])  # R
    np.testing.assert_array_equal(frame.bayer[0::2, 1::2], want[0::2, 1::2, 1])  # G
    np.testing.assert_array_equal(frame.bayer[1::2, 0::2], want[1::2, 0::2, 1])  # G
    np.testing.assert_array_equal(frame.bayer[1::2, 1::2], want[1::2, 1::2, 2])  # B
    np.testing.assert_array_equal(frame.rgb, cv2.cvtColor(frame.bayer, cv2.COLOR_BayerRGGB2RGB))
    tiny = np.arange(2 * 2 * 3).reshape(2, 2, 3)
    np.testing.assert_array_equal(bayer_mosaic(tiny), [[0, 4], [7, 11]])


def test_motion_blur_keeps_the_midpoint_ground_truth(studio, renderer1):
    cam, subject = studio
    cfg = StudioSceneConfig(noise=False, motion_blur_subframes=3, shutter_fraction=1.0)
    sharp = render_studio_frame(renderer1, cam, subject, StudioSceneConfig(noise=False),
                                np.random.default_rng(0))
    prev = subject.vertices - np.array([0.0, 0.06, 0.0])  # 6 cm per frame sideways
    blurred = render_studio_frame(renderer1, cam, subject, cfg, np.random.default_rng(0),
                                  previous_vertices=prev)
    np.testing.assert_array_equal(blurred.mask, sharp.mask)
    np.testing.assert_array_equal(blurred.depth, sharp.depth)
    diff = np.abs(blurred.linear_rgb - sharp.linear_rgb).max(axis=-1) > 1e-3
    assert diff.any()
    # colour changes only near the moving silhouette (and in the moving shadow's penumbra):
    # the subject moves about 3 px per sub-frame here
    near = cv2.dilate(sharp.mask.astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool)
    inner = cv2.erode(sharp.mask.astype(np.uint8), np.ones((15, 15), np.uint8)).astype(bool)
    assert np.mean(diff[near & ~inner]) > 5 * np.mean(diff[~near])
    with pytest.raises(ShapeError):
        render_studio_frame(renderer1, cam, subject, cfg, np.random.default_rng(0),
                            previous_vertices=prev[:10])


def test_studio_config_rejects_bad_values():
    with pytest.raises(ConfigError):
        StudioSceneConfig(motion_blur_subframes=0)
    with pytest.raises(ConfigError):
        StudioSceneConfig(adc_bits=20)
    with pytest.raises(ConfigError):
        StudioSceneConfig(sensor="foveon")  # type: ignore[arg-type]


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
