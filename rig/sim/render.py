"""Headless OpenGL renderer for the simulated studio: a textured mesh seen by a calibrated camera.

One moderngl standalone EGL context per :class:`Renderer` (Mesa llvmpipe on the CPU, the GPU's
driver where there is one), reused across frames and cameras.

Lens distortion is exact up to resampling: each camera first renders an ideal pinhole image
(``supersample`` times finer, wide enough to cover the distorted image), which is then resampled
through the exact inverse lens map. For every output pixel centre ``(u, v)``: pixels ->
distorted normalised -> :func:`rig.geometry.projection.unproject` (Newton, exact to 1e-12) ->
pinhole pixel. Colour is box-filtered over the output pixel's footprint in the pinhole image
and read bilinearly; mask, depth and face ids take the nearest pinhole sample. Maps are cached
per set of intrinsics (they do not depend on the pose).

Ground truth (``RenderResult.mask``): a pixel is foreground iff the ray through its centre hits
the mesh. The GL rasteriser covers exactly the pinhole samples whose centres lie inside a
projected triangle; an output pixel takes the pinhole sample nearest to its ray, which is
*the* ray through its centre when there is no distortion and ``supersample`` is odd (the grids
are aligned so), and within ``0.5 / supersample`` output pixels of it otherwise.

Conventions: OpenCV pixels (the centre of the top-left pixel is (0, 0)), camera z forward,
y down; uv texture coordinates follow OBJ/trimesh: u right, v up, (0, 0) is the bottom-left
corner of the texture image. Shapes: N vertices, F faces, M landmarks.
"""

from __future__ import annotations

import functools
import zlib
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any

import cv2
import moderngl
import numpy as np

from rig.camera import Camera
from rig.errors import ConfigError, ShapeError, StudioError, check_shape
from rig.geometry.projection import project, unproject, world_to_camera
from rig.gl import standalone_context

GL_SRGB8 = 0x8C41
_FLOATS_PER_CORNER = 11  # position 3, normal 3, uv 2, colour 3

_VERTEX_HEADER = """
#version 330
uniform mat4 u_clip_from_world;
uniform vec4 u_zcam_from_world;   // third row of [R_cam_world | t_cam_world]
uniform vec3 u_eye_world;
uniform int u_material;
in vec3 in_pos;
in vec3 in_normal;
in vec2 in_uv;
in vec3 in_color;
out vec3 v_world;
out vec3 v_normal;
out vec2 v_uv;
out vec3 v_color;
out float v_zcam;
"""

_VERTEX_MAIN = """
void main() {
    gl_Position = u_clip_from_world * vec4(in_pos, 1.0);
    v_world = in_pos;
    v_normal = in_normal;
    v_uv = in_uv;
    v_color = in_color;
    v_zcam = dot(u_zcam_from_world, vec4(in_pos, 1.0));
    shade_vertex(in_pos, in_normal);
}
"""

#: The default per-vertex stage: nothing.
NO_VERTEX_GLSL = "void shade_vertex(vec3 p_world, vec3 n_world) {}\n"

_FRAGMENT_HEADER = """
#version 330
uniform sampler2D u_albedo;
uniform bool u_use_texture;
uniform float u_id_offset;
uniform int u_material;
uniform vec3 u_eye_world;
in vec3 v_world;
in vec3 v_normal;
in vec2 v_uv;
in vec3 v_color;
in float v_zcam;
layout(location = 0) out vec4 f_color;
layout(location = 1) out vec2 f_geometry;   // (camera z, face id + 1)
"""

_FRAGMENT_HELPERS = """
// the unit normal turned towards the viewer: the smooth normal, flipped on back faces (the
// geometric normal from screen derivatives decides), so open meshes shade from the seen side.
// Call it only in uniform control flow (derivatives).
vec3 facing_normal() {
    vec3 view = u_eye_world - v_world;
    vec3 ng = cross(dFdx(v_world), dFdy(v_world));
    if (dot(ng, view) < 0.0) ng = -ng;
    vec3 n = normalize(v_normal);
    return dot(n, ng) < 0.0 ? -n : n;
}
"""

_FRAGMENT_MAIN = """
void main() {
    vec3 albedo = u_use_texture ? texture(u_albedo, vec2(v_uv.x, 1.0 - v_uv.y)).rgb : v_color;
    vec3 view = normalize(u_eye_world - v_world);
    f_color = vec4(shade(albedo, v_world, view, u_material), 1.0);
    f_geometry = vec2(v_zcam, float(gl_PrimitiveID) + u_id_offset + 1.0);
}
"""

#: The default shading: unlit albedo (linear reflectance).
UNLIT_GLSL = """
vec3 shade(vec3 albedo, vec3 p_world, vec3 view_world, int material) {
    return albedo;
}
"""

_DEPTH_VERTEX = """
#version 330
uniform mat4 u_clip_from_world;
in vec3 in_pos;
out float v_w;
void main() {
    gl_Position = u_clip_from_world * vec4(in_pos, 1.0);
    v_w = gl_Position.w;
}
"""
_DEPTH_FRAGMENT = """
#version 330
uniform vec2 u_near_far;
in float v_w;
out float f_depth;
void main() { f_depth = (v_w - u_near_far.x) / (u_near_far.y - u_near_far.x); }
"""


# --- inputs and outputs ------------------------------------------------------------------------
@dataclass
class Mesh:
    """A triangle mesh in world coordinates with a texture or per-vertex colours.

    ``texture`` is 8-bit sRGB-encoded and decoded to linear reflectance by the sampler;
    ``vertex_colors`` are linear reflectance in [0, 1] when float, sRGB-encoded when uint8.
    With neither, the albedo is a uniform 0.5 grey.
    """

    vertices: np.ndarray
    """(N, 3) world positions, metres."""
    faces: np.ndarray
    """(F, 3) vertex indices."""
    uv: np.ndarray | None = None
    """(N, 2) per-vertex or (F, 3, 2) per-face-corner texture coordinates (v up)."""
    texture: np.ndarray | None = None
    """(H, W, 3) uint8 sRGB texture image, row 0 at the top (v = 1)."""
    vertex_colors: np.ndarray | None = None
    """(N, 3) per-vertex colours."""

    def __post_init__(self) -> None:
        self.vertices = np.asarray(self.vertices, dtype=np.float64)
        self.faces = np.asarray(self.faces)
        check_shape(self.vertices, (None, 3), "vertices")
        check_shape(self.faces, (None, 3), "faces")
        if not np.issubdtype(self.faces.dtype, np.integer):
            raise ShapeError(f"faces must be integer vertex indices, got dtype {self.faces.dtype}")
        n = len(self.vertices)
        if self.faces.size and (self.faces.min() < 0 or self.faces.max() >= n):
            raise ShapeError(f"faces index vertices outside [0, {n}): range "
                             f"[{self.faces.min()}, {self.faces.max()}]")
        if self.texture is not None:
            self.texture = np.asarray(self.texture)
            check_shape(self.texture, (None, None, 3), "texture")
            if self.texture.dtype != np.uint8:
                raise ShapeError(f"texture must be uint8 (sRGB), got {self.texture.dtype}")
            if self.uv is None:
                raise ShapeError("a texture needs uv coordinates")
        if self.uv is not None:
            self.uv = np.asarray(self.uv, dtype=np.float64)
            if self.uv.shape != (n, 2) and self.uv.shape != (len(self.faces), 3, 2):
                raise ShapeError(f"uv must have shape ({n}, 2) or ({len(self.faces)}, 3, 2), "
                                 f"got {self.uv.shape}")
        if self.vertex_colors is not None:
            self.vertex_colors = np.asarray(self.vertex_colors)
            check_shape(self.vertex_colors, (n, 3), "vertex_colors")

    def vertex_normals(self) -> np.ndarray:
        """(N, 3) area-weighted unit vertex normals (zero for unused vertices)."""
        v, f = self.vertices, self.faces
        fn = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])  # (F, 3), |fn| = 2 area
        idx = f.reshape(-1)
        acc = np.stack([np.bincount(idx, np.repeat(fn[:, k], 3), minlength=len(v))
                        for k in range(3)], axis=-1)
        norm = np.linalg.norm(acc, axis=-1, keepdims=True)
        return np.divide(acc, norm, out=np.zeros_like(acc), where=norm > 0)

    def linear_vertex_colors(self) -> np.ndarray:
        """(N, 3) linear vertex colours (0.5 grey without colours)."""
        if self.vertex_colors is None:
            return np.full((len(self.vertices), 3), 0.5)
        if self.vertex_colors.dtype == np.uint8:
            return srgb_to_linear(self.vertex_colors / 255.0)
        return np.asarray(self.vertex_colors, dtype=np.float64)

    def gl_arrays(self) -> tuple[np.ndarray, np.ndarray]:
        """GL vertex attributes (V, 11) float32 (position, normal, uv, linear colour) and
        triangles (F, 3) uint32 indexing them. V = N unless uv is per face corner, where each
        distinct (vertex, uv) pair becomes one GL vertex."""
        normals = self.vertex_normals()
        colours = self.linear_vertex_colors()
        if self.uv is not None and self.uv.ndim == 3:
            corner = np.concatenate([self.faces.reshape(-1, 1).astype(np.float64),
                                     self.uv.reshape(-1, 2)], axis=1)  # (3 F, 3)
            keys, inverse = np.unique(corner, axis=0, return_inverse=True)
            src = keys[:, 0].astype(np.int64)
            uv = keys[:, 1:]
            tris = inverse.reshape(-1, 3)
        else:
            src = np.arange(len(self.vertices))
            uv = self.uv
            tris = self.faces
        out = np.zeros((len(src), _FLOATS_PER_CORNER), dtype=np.float32)
        out[:, 0:3] = self.vertices[src]
        out[:, 3:6] = normals[src]
        if uv is not None:
            out[:, 6:8] = uv
        out[:, 8:11] = colours[src]
        return out, np.ascontiguousarray(tris, dtype=np.uint32)


@dataclass
class Draw:
    """One mesh of a render; ``material`` reaches the shading function as ``int material``.

    With a ``cache_key`` the renderer uploads the mesh once and reuses the GL buffer for every
    later draw with the same key (static scenery, or one frame's subject seen by many cameras);
    the key must change whenever the mesh does.
    """

    mesh: Mesh
    material: int = 0
    cache_key: str | None = None


@dataclass
class Shading:
    """A shading function in GLSL and its inputs.

    ``glsl`` defines ``vec3 shade(vec3 albedo, vec3 p_world, vec3 view_world, int material)``
    returning linear radiance per fragment; ``view_world`` is the unit vector to the camera,
    ``facing_normal()`` gives the unit normal turned towards the viewer (it costs screen
    derivatives: call it only where needed, in uniform control flow). The uniforms
    ``u_material`` and ``u_eye_world`` are set by the renderer. Uniforms the compiler
    optimised away are skipped.
    """

    glsl: str = UNLIT_GLSL
    glsl_vertex: str = NO_VERTEX_GLSL
    """Defines ``void shade_vertex(vec3 p_world, vec3 n_world)``, run per vertex after the
    standard outputs; it may declare its own ``out`` variables for ``glsl`` to read (smooth
    terms such as diffuse lighting are far cheaper per vertex on a CPU rasteriser)."""
    uniforms: dict[str, Any] = field(default_factory=dict)
    textures: dict[str, moderngl.Texture] = field(default_factory=dict)


@dataclass
class RenderResult:
    """What one camera sees. H, W: the camera's image size."""

    rgb: np.ndarray
    """(H, W, 3) float32 linear radiance (0 where empty)."""
    mask: np.ndarray
    """(H, W) bool: the ray through the pixel centre hits a mesh."""
    depth: np.ndarray
    """(H, W) float32 camera z of the hit, metres (inf where empty)."""
    face_id: np.ndarray
    """(H, W) int32 index of the face hit, counted over the draws in order (-1 where empty)."""


@dataclass(frozen=True)
class PinholeView:
    """The ideal pinhole image a camera is resampled from, and the exact inverse lens map."""

    K: np.ndarray
    """(3, 3) intrinsics of the pinhole image (``supersample`` x the camera's focal length)."""
    size: tuple[int, int]
    """(width, height) of the pinhole image."""
    map_x: np.ndarray
    """(H, W) float32 pinhole x of each output pixel centre's ray."""
    map_y: np.ndarray
    """(H, W) float32 pinhole y of each output pixel centre's ray."""
    nearest: np.ndarray
    """(H, W) int64 flat index of the nearest pinhole sample."""
    valid: np.ndarray | None
    """(H, W) bool, False where the lens map could not be inverted; None when all are valid."""


@dataclass
class PinholeLayers:
    """Raw buffers of a pinhole render (h, w: the pinhole image size)."""

    view: PinholeView
    rgb: np.ndarray
    """(h, w, 4) float32 linear radiance (alpha unused)."""
    geometry: np.ndarray
    """(h, w, 2) float32 camera z and face id + 1 (0 where empty)."""


# --- matrices ----------------------------------------------------------------------------------
def opencv_clip_from_camera(K: np.ndarray, image_size: tuple[int, int], near_m: float,
                            far_m: float) -> np.ndarray:
    """(4, 4) OpenGL clip matrix for an OpenCV camera (x right, y down, z forward).

    A camera point projecting to pixel (u, v) lands at window coordinates (u + 0.5, v + 0.5),
    i.e. in row v of the framebuffer as read back: no y flip is needed on readback (the
    triangles' winding appears reversed in window space; culling is off).
    """
    w, h = image_size
    fx, s, cx = K[0]
    fy, cy = K[1, 1], K[1, 2]
    P = np.zeros((4, 4))
    P[0] = [2 * fx / w, 2 * s / w, 2 * (cx + 0.5) / w - 1.0, 0.0]
    P[1] = [0.0, 2 * fy / h, 2 * (cy + 0.5) / h - 1.0, 0.0]
    P[2] = [0.0, 0.0, (far_m + near_m) / (far_m - near_m), -2 * far_m * near_m / (far_m - near_m)]
    P[3] = [0.0, 0.0, 1.0, 0.0]
    return P


def perspective_look_at(eye: np.ndarray, target: np.ndarray, fov_rad: float, near_m: float,
                        far_m: float, up: Sequence[float] = (0.0, 0.0, 1.0)) -> np.ndarray:
    """(4, 4) clip-from-world matrix of a square perspective view (for shadow maps)."""
    eye, target = np.asarray(eye, dtype=np.float64), np.asarray(target, dtype=np.float64)
    fwd = target - eye
    fwd /= np.linalg.norm(fwd)
    up = np.asarray(up, dtype=np.float64)
    if abs(fwd @ up) > 0.99:
        up = np.array([1.0, 0.0, 0.0])
    right = np.cross(fwd, up)
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    T = np.eye(4)
    T[:3, :3] = np.stack([right, down, fwd])
    T[:3, 3] = -T[:3, :3] @ eye
    f = 1.0 / np.tan(fov_rad / 2.0)
    # a 2 x 2 pixel "image" centred at 0.5: the field of view spans the whole clip square
    K = np.array([[f, 0.0, 0.5], [0.0, f, 0.5], [0.0, 0.0, 1.0]])
    return opencv_clip_from_camera(K, (2, 2), near_m, far_m) @ T


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] -> linear (IEC 61966-2-1)."""
    x = np.asarray(x, dtype=np.float64)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """Linear values in [0, 1] -> sRGB-encoded (IEC 61966-2-1)."""
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


# --- the renderer ------------------------------------------------------------------------------
def _gl(method):
    """Make the renderer's context current for the call (several renderers may coexist)."""

    @functools.wraps(method)
    def wrapper(self, *args, **kwargs):
        if self.ctx is None:
            raise StudioError("this renderer was released")
        if self._gl_depth:  # moderngl's enter/exit do not nest: enter once, outermost
            return method(self, *args, **kwargs)
        self._gl_depth += 1
        try:
            with self.ctx:
                return method(self, *args, **kwargs)
        finally:
            self._gl_depth -= 1

    return wrapper


class Renderer:
    """Renders meshes into cameras of one image size, through one reusable GL context.

    Create one per process (a GL context does not survive ``fork``) and reuse it for every
    frame and camera; :meth:`release` (or a ``with`` block) frees it. Renderers may coexist in
    one process: each makes its context current for its own calls.

    Args:
        width, height: output image size in pixels; cameras must match it.
        supersample: pinhole samples per output pixel along each axis. 1 (the default, the
            fastest: studio sessions) point-samples colour; 2 or 3 box-filter it over the
            pixel (anti-aliasing, e.g. for calibration targets) at 4 or 9 times the fill cost.
            Odd values keep the nearest sample exactly on the pixel centre for undistorted
            cameras.
        near_m, far_m: clip planes (camera z), metres.
        max_fov_scale: the pinhole image is at most this many times the output size per
            axis; output pixels whose rays fall outside it (extreme distortion) are empty.
    """

    def __init__(self, width: int, height: int, supersample: int = 1, *, near_m: float = 0.05,
                 far_m: float = 100.0, max_fov_scale: float = 3.0, view_cache_size: int = 16):
        if width < 1 or height < 1:
            raise ConfigError(f"image size must be positive, got {width} x {height}")
        if int(supersample) != supersample or supersample < 1:
            raise ConfigError(f"supersample must be a positive integer, got {supersample}")
        if not 0 < near_m < far_m:
            raise ConfigError(f"need 0 < near_m < far_m, got {near_m}, {far_m}")
        self.width, self.height = int(width), int(height)
        self.supersample = int(supersample)
        self.near_m, self.far_m = float(near_m), float(far_m)
        self.max_fov_scale = float(max_fov_scale)
        self._gl_depth = 0
        self.ctx = standalone_context(330)
        self.ctx.enable(moderngl.DEPTH_TEST)
        self.scratch: dict[str, Any] = {}
        """Per-renderer cache for scene modules (static geometry, shadow maps)."""
        self._views: OrderedDict[bytes, PinholeView] = OrderedDict()
        self._view_cache_size = view_cache_size
        self._programs: dict[tuple[str, str], moderngl.Program] = {}
        self._buffers: list[tuple[moderngl.Buffer, moderngl.Buffer]] = []
        self._static: OrderedDict[str, tuple[moderngl.Buffer, moderngl.Buffer, int]] = \
            OrderedDict()
        self._static_cache_size = 8
        self._vaos: dict[tuple[int, int], moderngl.VertexArray] = {}
        self._textures: OrderedDict[tuple, moderngl.Texture] = OrderedDict()
        self._depth_maps: dict[int, moderngl.Framebuffer] = {}
        self._float_textures: dict[str, moderngl.Texture] = {}
        self._fbo: moderngl.Framebuffer | None = None
        self._fbo_size = (0, 0)
        self._white = self.ctx.texture((1, 1), 3, b"\xff\xff\xff")
        self._depth_program = self.ctx.program(vertex_shader=_DEPTH_VERTEX,
                                               fragment_shader=_DEPTH_FRAGMENT)

    # --- lifetime --------------------------------------------------------------------------
    def release(self) -> None:
        """Free every GL object and the context; the renderer is unusable afterwards."""
        if self.ctx is None:
            return
        self.ctx.release()
        self.ctx = None
        self._views.clear()
        self.scratch.clear()

    def __enter__(self) -> Renderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    def gl_object_count(self) -> int:
        """How many GL objects this renderer holds (constant in steady state)."""
        return (len(self._programs) + 2 * len(self._buffers) + 2 * len(self._static)
                + len(self._vaos) + len(self._textures) + 3 * len(self._depth_maps)
                + len(self._float_textures) + (4 if self._fbo is not None else 0) + 2)

    # --- the lens map ----------------------------------------------------------------------
    def view(self, camera: Camera) -> PinholeView:
        """The pinhole image and exact inverse lens map of ``camera`` (cached per intrinsics)."""
        if camera.image_size != (self.width, self.height):
            raise ConfigError(f"camera {camera.name!r} has image size {camera.image_size}, this "
                              f"renderer renders {(self.width, self.height)}: make one renderer "
                              "per image size")
        key = b"".join([camera.model.encode(), camera.K.tobytes(), camera.dist.tobytes(),
                        b"" if camera.mrcal_intrinsics is None
                        else camera.mrcal_intrinsics.tobytes()])
        view = self._views.get(key)
        if view is None:
            view = self._make_view(camera)
            self._views[key] = view
            while len(self._views) > self._view_cache_size:
                self._views.popitem(last=False)
        else:
            self._views.move_to_end(key)
        return view

    def _make_view(self, camera: Camera) -> PinholeView:
        w, h, s = self.width, self.height, self.supersample
        u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
        uv = np.stack([u, v], axis=-1).reshape(-1, 2)  # (H W, 2) output pixel centres
        xy = np.empty_like(uv)
        valid = np.empty(len(uv), dtype=bool)
        cam0 = camera.with_pose(np.eye(3), np.zeros(3))
        chunk = 1 << 14  # Newton runs until the slowest pixel of a batch converges
        for i in range(0, len(uv), chunk):
            part = uv[i:i + chunk]
            xy_i = unproject(part, camera)[:, :2]  # undistorted normalised (exact inverse)
            # keep only rays the lens model maps back onto their pixel (Newton converged)
            with np.errstate(invalid="ignore", over="ignore"):
                back = project(np.concatenate([xy_i, np.ones((len(part), 1))], axis=1), cam0)
                valid[i:i + chunk] = (np.all(np.abs(back - part) < 1e-6, axis=1)
                                      & np.all(np.isfinite(xy_i), axis=1))
            xy[i:i + chunk] = xy_i
        xy, valid = xy.reshape(h, w, 2), valid.reshape(h, w)
        K = camera.K
        p = np.stack([K[0, 0] * xy[..., 0] + K[0, 1] * xy[..., 1] + K[0, 2],
                      K[1, 1] * xy[..., 1] + K[1, 2]], axis=-1)  # ideal pinhole pixels
        half = (self.max_fov_scale - 1.0) / 2.0
        with np.errstate(invalid="ignore"):
            valid &= ((p[..., 0] >= -half * w) & (p[..., 0] <= (1 + half) * w)
                      & (p[..., 1] >= -half * h) & (p[..., 1] <= (1 + half) * h))
        if not valid.any():
            raise StudioError(f"camera {camera.name!r}: no pixel of the lens model could be "
                              "inverted; check its distortion coefficients")
        margin = s + 2  # box filter half-width + bilinear neighbour
        pv = p[valid]
        # integer offsets keep pinhole samples at s * (integer pixel) for undistorted cameras
        ox = margin - int(np.floor(s * pv[:, 0].min()))
        oy = margin - int(np.floor(s * pv[:, 1].min()))
        size = (int(np.ceil(s * pv[:, 0].max())) + ox + margin + 1,
                int(np.ceil(s * pv[:, 1].max())) + oy + margin + 1)
        K_pin = np.array([[s * K[0, 0], s * K[0, 1], s * K[0, 2] + ox],
                          [0.0, s * K[1, 1], s * K[1, 2] + oy], [0.0, 0.0, 1.0]])
        q = np.where(valid[..., None], s * p + np.array([ox, oy]), -1.0e4)
        qi = np.clip(np.rint(q), 0, np.array(size) - 1).astype(np.int64)
        nearest = qi[..., 1] * size[0] + qi[..., 0]
        return PinholeView(K=K_pin, size=size, map_x=q[..., 0].astype(np.float32),
                           map_y=q[..., 1].astype(np.float32), nearest=nearest,
                           valid=None if valid.all() else valid)

    # --- GL resources ----------------------------------------------------------------------
    def _program(self, shading: Shading) -> moderngl.Program:
        key = (shading.glsl_vertex, shading.glsl)
        prog = self._programs.get(key)
        if prog is None:
            try:
                prog = self.ctx.program(
                    vertex_shader=_VERTEX_HEADER + shading.glsl_vertex + _VERTEX_MAIN,
                    fragment_shader=(_FRAGMENT_HEADER + _FRAGMENT_HELPERS + shading.glsl
                                     + _FRAGMENT_MAIN))
            except moderngl.Error as err:
                raise ConfigError(f"shading GLSL does not compile: {err}") from err
            self._programs[key] = prog
        return prog

    def _framebuffer(self, size: tuple[int, int]) -> moderngl.Framebuffer:
        if size[0] > self._fbo_size[0] or size[1] > self._fbo_size[1]:
            if self._fbo is not None:
                for att in (*self._fbo.color_attachments, self._fbo.depth_attachment):
                    att.release()
                self._fbo.release()
            big = (max(size[0], self._fbo_size[0]), max(size[1], self._fbo_size[1]))
            self._fbo = self.ctx.framebuffer(
                [self.ctx.renderbuffer(big, 4, dtype="f4"),
                 self.ctx.renderbuffer(big, 2, dtype="f4")],
                self.ctx.depth_renderbuffer(big))
            self._fbo_size = big
        return self._fbo

    def _buffer(self, slot: int, mesh: Mesh,
                cache_key: str | None) -> tuple[moderngl.Buffer, moderngl.Buffer, int]:
        """GL vertex and index buffers holding ``mesh`` and its index count (uploads when
        needed; ``slot`` picks the reusable pair, a ``cache_key`` a dedicated one)."""
        if cache_key is not None:
            hit = self._static.get(cache_key)
            if hit is not None:
                self._static.move_to_end(cache_key)
                return hit
            data, tris = mesh.gl_arrays()
            hit = (self.ctx.buffer(data.tobytes()), self.ctx.buffer(tris.tobytes()), tris.size)
            self._static[cache_key] = hit
            while len(self._static) > self._static_cache_size:
                vbo, ibo, _ = self._static.popitem(last=False)[1]
                self._release_buffer(vbo)
                ibo.release()
            return hit
        data, tris = mesh.gl_arrays()
        while len(self._buffers) <= slot:
            self._buffers.append((self.ctx.buffer(reserve=1 << 16, dynamic=True),
                                  self.ctx.buffer(reserve=1 << 16, dynamic=True)))
        vbo, ibo = self._buffers[slot]
        for buf, arr in ((vbo, data), (ibo, tris)):
            if arr.nbytes > buf.size:
                buf.orphan(max(arr.nbytes, 2 * buf.size))
            buf.write(arr)
        return vbo, ibo, tris.size

    def _release_buffer(self, buf: moderngl.Buffer) -> None:
        for key in [k for k in self._vaos if k[1] == buf.glo]:
            self._vaos.pop(key).release()
        buf.release()

    def _vao(self, prog: moderngl.Program, vbo: moderngl.Buffer,
             ibo: moderngl.Buffer) -> moderngl.VertexArray:
        key = (prog.glo, vbo.glo)
        vao = self._vaos.get(key)
        if vao is None:
            names = ("in_pos", "in_normal", "in_uv", "in_color")
            spec = {"in_pos": "3f", "in_normal": "3f", "in_uv": "2f", "in_color": "3f"}
            skip = {"in_pos": "12x", "in_normal": "12x", "in_uv": "8x", "in_color": "12x"}
            used = [n for n in names if n in prog]  # the compiler drops unused inputs
            fmt = " ".join(spec[n] if n in used else skip[n] for n in names)
            vao = self.ctx.vertex_array(prog, [(vbo, fmt, *used)], index_buffer=ibo,
                                        index_element_size=4)
            self._vaos[key] = vao
        return vao

    @_gl
    def texture(self, image: np.ndarray) -> moderngl.Texture:
        """A GL texture of an (H, W, 3) uint8 sRGB image, mip-mapped, cached by content."""
        image = np.ascontiguousarray(image)
        key = (image.shape, zlib.crc32(memoryview(image).cast("B")))
        tex = self._textures.get(key)
        if tex is None:
            h, w = image.shape[:2]
            tex = self.ctx.texture((w, h), 3, image.tobytes(), internal_format=GL_SRGB8)
            tex.build_mipmaps()
            tex.filter = (moderngl.LINEAR_MIPMAP_LINEAR, moderngl.LINEAR)
            tex.anisotropy = min(8.0, self.ctx.max_anisotropy)
            self._textures[key] = tex
            while len(self._textures) > 4:
                self._textures.popitem(last=False)[1].release()
        else:
            self._textures.move_to_end(key)
        return tex

    @_gl
    def light_depth(self, clip_from_world: np.ndarray, near_m: float, far_m: float,
                    meshes: Sequence[Mesh], size: int,
                    cache_keys: Sequence[str | None] | None = None) -> np.ndarray:
        """Depth of ``meshes`` seen through a perspective ``clip_from_world`` (4, 4) whose
        w is the distance along the view axis (e.g. :func:`perspective_look_at`).

        Returns:
            (size, size) float32 ``(w - near_m) / (far_m - near_m)``, 1 where empty; row 0 is
            clip y = -1 (texture coordinate t = 0). ``cache_keys`` as in :class:`Draw`.
        """
        entry = self._depth_maps.get(size)
        if entry is None:
            fbo = self.ctx.framebuffer([self.ctx.renderbuffer((size, size), 1, dtype="f4")],
                                       self.ctx.depth_renderbuffer((size, size)))
            self._depth_maps[size] = entry = fbo
        fbo = entry
        fbo.viewport = (0, 0, size, size)
        fbo.use()
        self.ctx.viewport = (0, 0, size, size)
        fbo.clear(1.0, 1.0, 1.0, 1.0, depth=1.0)
        prog = self._depth_program
        prog["u_clip_from_world"].write(np.asarray(clip_from_world, dtype=np.float32).T.tobytes())
        prog["u_near_far"].value = (float(near_m), float(far_m))
        for slot, mesh in enumerate(meshes):
            vbo, ibo, count = self._buffer(slot, mesh, cache_keys[slot] if cache_keys else None)
            self._vao(prog, vbo, ibo).render(moderngl.TRIANGLES, vertices=count)
        out = np.empty((size, size), dtype=np.float32)
        fbo.read_into(out, components=1, dtype="f4")
        return out

    @_gl
    def float_texture(self, name: str, image: np.ndarray) -> moderngl.Texture:
        """Upload an (h, w) or (h, w, C) float32 image into the texture slot ``name``
        (bilinear, clamped; row 0 at t = 0), reusing it while the shape stays the same."""
        image = np.ascontiguousarray(image, dtype=np.float32)
        comps = 1 if image.ndim == 2 else image.shape[2]
        size = (image.shape[1], image.shape[0])
        tex = self._float_textures.get(name)
        if tex is None or tex.size != size or tex.components != comps:
            if tex is not None:
                tex.release()
            tex = self.ctx.texture(size, comps, dtype="f4")
            tex.filter = (moderngl.LINEAR, moderngl.LINEAR)
            tex.repeat_x = tex.repeat_y = False
            self._float_textures[name] = tex
        tex.write(image.tobytes())
        return tex

    # --- rendering -------------------------------------------------------------------------
    @_gl
    def render_pinhole(self, camera: Camera, draws: Sequence[Draw],
                       shading: Shading | None = None) -> PinholeLayers:
        """Render ``draws`` into ``camera``'s ideal pinhole image (see :meth:`view`)."""
        n_faces = sum(len(d.mesh.faces) for d in draws)
        if n_faces >= 1 << 24:
            raise ShapeError(f"at most 2^24 - 1 faces per render (ids are exact floats), got "
                             f"{n_faces}")
        view = self.view(camera)
        shading = shading or Shading()
        prog = self._program(shading)
        fbo = self._framebuffer(view.size)
        vp = (0, 0, *view.size)
        fbo.viewport = vp  # before use(): use() applies the framebuffer's viewport
        fbo.use()
        self.ctx.viewport = vp
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0, viewport=vp)
        clip = opencv_clip_from_camera(view.K, view.size, self.near_m, self.far_m)
        clip_from_world = clip @ camera.T_cam_world
        self._set(prog, "u_clip_from_world", clip_from_world.astype(np.float32).T.tobytes())
        self._set(prog, "u_zcam_from_world", camera.T_cam_world[2].astype(np.float32).tobytes())
        self._set(prog, "u_eye_world", tuple(camera.center_world))
        for name, value in shading.uniforms.items():
            self._set(prog, name, value)
        for unit, (name, tex) in enumerate(shading.textures.items(), start=1):
            tex.use(location=unit)
            self._set(prog, name, unit)
        offset = 0
        for slot, draw in enumerate(draws):
            vbo, ibo, count = self._buffer(slot, draw.mesh, draw.cache_key)
            use_tex = draw.mesh.texture is not None
            (self.texture(draw.mesh.texture) if use_tex else self._white).use(location=0)
            self._set(prog, "u_albedo", 0)
            self._set(prog, "u_use_texture", use_tex)
            self._set(prog, "u_id_offset", float(offset))
            self._set(prog, "u_material", int(draw.material))
            self._vao(prog, vbo, ibo).render(moderngl.TRIANGLES, vertices=count)
            offset += len(draw.mesh.faces)
        w, h = view.size
        rgb = np.empty((h, w, 4), dtype=np.float32)
        geometry = np.empty((h, w, 2), dtype=np.float32)
        fbo.read_into(rgb, viewport=vp, components=4, attachment=0, dtype="f4")
        fbo.read_into(geometry, viewport=vp, components=2, attachment=1, dtype="f4")
        return PinholeLayers(view=view, rgb=rgb, geometry=geometry)

    @staticmethod
    def _set(prog: moderngl.Program, name: str, value: Any) -> None:
        if name not in prog:
            return
        uniform = prog[name]
        if isinstance(value, bytes):
            uniform.write(value)
        elif isinstance(value, np.ndarray):
            uniform.write(value.astype(np.float32).tobytes())
        else:
            uniform.value = value

    def resample_color(self, view: PinholeView, rgb: np.ndarray) -> np.ndarray:
        """(h, w, C) pinhole colour -> (H, W, 3) float32 output colour (box filter + bilinear)."""
        s = self.supersample
        if s > 1:
            # the output pixel's footprint: s pinhole samples per axis, trapezoid for even s
            k = np.ones(s + 1 - s % 2, dtype=np.float32)
            if s % 2 == 0:
                k[0] = k[-1] = 0.5
            k /= s
            rgb = cv2.sepFilter2D(rgb, -1, k, k, borderType=cv2.BORDER_REPLICATE)
        out = cv2.remap(rgb, view.map_x, view.map_y, cv2.INTER_LINEAR,
                        borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        return np.ascontiguousarray(out[..., :3])

    def resample(self, layers: PinholeLayers) -> RenderResult:
        """Resample pinhole layers through the inverse lens map into the camera's image."""
        view = layers.view
        rgb = self.resample_color(view, layers.rgb)
        # one gather of (z, id + 1) float32 pairs, viewed as 8-byte items
        pairs = np.take(layers.geometry.reshape(-1).view(np.uint64), view.nearest)
        geom = pairs.view(np.float32).reshape(*view.nearest.shape, 2)
        face = geom[..., 1].astype(np.int32) - 1
        depth = geom[..., 0]
        if view.valid is not None:
            face[~view.valid] = -1
        mask = face >= 0
        depth = np.where(mask, depth, np.float32(np.inf))
        return RenderResult(rgb=rgb, mask=mask, depth=depth, face_id=face)

    def render(self, camera: Camera, draws: Sequence[Draw],
               shading: Shading | None = None) -> RenderResult:
        """Render ``draws`` into ``camera`` with its lens distortion."""
        return self.resample(self.render_pinhole(camera, draws, shading))

    def render_mesh(self, camera: Camera, vertices_world: np.ndarray, faces: np.ndarray,
                    uv: np.ndarray | None = None, texture: np.ndarray | None = None,
                    vertex_colors: np.ndarray | None = None) -> RenderResult:
        """Render one unlit mesh (rgb = linear albedo) into ``camera``.

        Args:
            camera: an OpenCV (or mrcal) camera of this renderer's image size.
            vertices_world: (N, 3) metres. faces: (F, 3) indices.
            uv: (N, 2) or (F, 3, 2) texture coordinates (v up), with ``texture``
                (H, W, 3) uint8 sRGB; or ``vertex_colors`` (N, 3) (see :class:`Mesh`).
        Returns:
            :class:`RenderResult` with H, W the camera's image size.
        """
        mesh = Mesh(vertices_world, faces, uv=uv, texture=texture, vertex_colors=vertex_colors)
        return self.render(camera, [Draw(mesh)])


def landmark_visibility(camera: Camera, points_world: np.ndarray, depth: np.ndarray,
                        tolerance_m: float) -> tuple[np.ndarray, np.ndarray]:
    """Project landmarks and test them against a rendered depth buffer.

    A landmark is visible iff it is in front of the camera, projects inside the image (its
    nearest pixel exists) and the depth buffer there is not closer than its own camera z minus
    ``tolerance_m`` (landmarks inside the body, like joint centres, need a tolerance about the
    body's half thickness). Empty pixels (inf) never occlude.

    Args:
        camera: the camera ``depth`` was rendered for.
        points_world: (M, 3) metres.
        depth: (H, W) camera z, metres, inf where empty (:attr:`RenderResult.depth`).
        tolerance_m: how far behind the visible surface a landmark may lie.
    Returns:
        uv (M, 2) pixels (NaN behind the camera), visible (M,) bool.
    """
    points_world = np.asarray(points_world, dtype=np.float64)
    check_shape(points_world, (None, 3), "points_world")
    check_shape(depth, (camera.height, camera.width), "depth")
    uv = project(points_world, camera)
    z = world_to_camera(points_world, camera)[:, 2]
    with np.errstate(invalid="ignore"):
        ij = np.rint(uv).astype(np.float64)
        inside = (z > 0) & np.all(np.isfinite(uv), axis=-1) & (ij[:, 0] >= 0) & (ij[:, 1] >= 0) \
            & (ij[:, 0] < camera.width) & (ij[:, 1] < camera.height)
    visible = np.zeros(len(points_world), dtype=bool)
    iu, iv = ij[inside, 0].astype(int), ij[inside, 1].astype(int)
    visible[inside] = depth[iv, iu] >= z[inside] - tolerance_m
    return uv, visible


__all__ = ["Draw", "Mesh", "PinholeLayers", "PinholeView", "RenderResult", "Renderer", "Shading",
           "landmark_visibility", "linear_to_srgb", "opencv_clip_from_camera",
           "perspective_look_at", "srgb_to_linear"]
