"""Test scenes and independent references for the renderer's tests (tests/rig/render/) and
the studio scene's (tests/rig/sim/test_studio_scene.py).

References: ``rig.geometry.projection`` (matches ``cv2.projectPoints`` to 1e-12) for where a
point must land; a numpy Moller-Trumbore ray caster through each exact pixel-centre ray (the
mask's definition) for mask, depth and face ids; ``cv2.fillConvexPoly`` per triangle at 8x
resolution as a second, unrelated rasteriser.
"""

from __future__ import annotations

import cv2
import numpy as np
import trimesh

from rig.camera import Camera
from rig.drivers.simulated.studio_rig import make_studio_rig
from rig.geometry.projection import project, rays_world, unproject, world_to_camera

SIZE = 256
"""Image side of the tests' cameras, pixels."""


def scene() -> trimesh.Trimesh:
    """Overlapping sphere, rotated box and capsule around the volume centre (occlusions)."""
    sphere = trimesh.creation.icosphere(subdivisions=3, radius=0.35)
    sphere.apply_translation([0.0, 0.0, 1.45])
    box = trimesh.creation.box([0.5, 0.35, 0.3])
    box.apply_transform(trimesh.transformations.rotation_matrix(0.6, [0.3, 0.2, 0.9]))
    box.apply_translation([0.15, -0.1, 0.9])
    capsule = trimesh.creation.capsule(height=0.8, radius=0.15, count=[24, 24])
    capsule.apply_translation([-0.2, 0.15, 0.55])
    return trimesh.util.concatenate([sphere, box, capsule])


def person() -> trimesh.Trimesh:
    """A capsule person stand-in standing on the floor."""
    body = trimesh.creation.capsule(height=1.2, radius=0.22, count=[32, 32])
    body.apply_translation([0.0, 0.0, 0.82])
    return body


def rig_camera(index: int, size: int = SIZE, seed: int = 3) -> Camera:
    cam = make_studio_rig(rng=np.random.default_rng(seed))[index]
    return cam.scaled(size / cam.width)


def undistorted(cam: Camera) -> Camera:
    out = cam.copy()
    out.dist = np.zeros(5)
    return out


def strong_k1(cam: Camera) -> Camera:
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
