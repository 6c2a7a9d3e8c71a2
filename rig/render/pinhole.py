"""Headless OpenGL rendering of meshes into ideal pinhole images: colour, camera depth, face ids.

:class:`PinholeRenderer` owns one moderngl standalone EGL context (:func:`rig.gl.standalone_context`:
Mesa llvmpipe on the CPU, the GPU's driver where there is one) and the GL objects it reuses across
frames and cameras: shader programs, vertex buffers (re-filled, or kept per ``cache_key``),
framebuffers and textures. It renders into a distortion-free canvas given by its intrinsics ``K``,
its pose ``T_cam_world`` and its size; :class:`rig.render.renderer.Renderer` adds the exact lens
map that resamples such a canvas into a real (distorted) camera.

Two passes:

- the shaded pass (:meth:`PinholeRenderer.render_canvas`): linear radiance from a
  :class:`Shading` (GLSL supplied by the caller, unlit albedo by default), and per pixel the
  camera z and the id of the face hit;
- the depth pass (:meth:`PinholeRenderer.camera_depth`, :meth:`PinholeRenderer.light_depth`):
  positions only, one float per pixel: the camera z of the nearest surface (visibility tests,
  silhouettes of a template), or that distance normalised between the clip planes (shadow maps).

Conventions: OpenCV pixels (the centre of the top-left pixel is (0, 0)), camera z forward, y
down; a camera point projecting to pixel (u, v) is rasterised at the pixel centre (u, v)
(:func:`rig.render.matrices.opencv_clip_from_camera`). Culling is off: open meshes are seen from
both sides.
"""

from __future__ import annotations

import functools
import zlib
from collections import OrderedDict
from collections.abc import Sequence
from dataclasses import dataclass, field
from typing import Any, cast

import moderngl
import numpy as np

from rig.errors import ConfigError, ShapeError, StudioError
from rig.gl import standalone_context
from rig.render.matrices import opencv_clip_from_camera
from rig.render.mesh import Mesh

GL_SRGB8 = 0x8C41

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


class PinholeRenderer:
    """Renders meshes into ideal pinhole canvases through one reusable GL context.

    Create one per process (a GL context does not survive ``fork``) and reuse it for every
    frame and camera; :meth:`release` (or a ``with`` block) frees it. Renderers may coexist in
    one process: each makes its context current for its own calls.

    Args:
        near_m, far_m: clip planes (camera z), metres.
    """

    def __init__(self, *, near_m: float = 0.05, far_m: float = 100.0) -> None:
        if not 0 < near_m < far_m:
            raise ConfigError(f"need 0 < near_m < far_m, got {near_m}, {far_m}")
        self.near_m, self.far_m = float(near_m), float(far_m)
        self._gl_depth = 0
        self.ctx = standalone_context(330)
        self.ctx.enable(moderngl.DEPTH_TEST)
        self.scratch: dict[str, Any] = {}
        """Per-renderer cache for scene modules (static geometry, shadow maps)."""
        self._programs: dict[tuple[str, str], moderngl.Program] = {}
        self._buffers: list[tuple[moderngl.Buffer, moderngl.Buffer]] = []
        self._static: OrderedDict[str, tuple[moderngl.Buffer, moderngl.Buffer, int]] = \
            OrderedDict()
        self._static_cache_size = 8
        self._vaos: dict[tuple[int, int], moderngl.VertexArray] = {}
        self._textures: OrderedDict[tuple, moderngl.Texture] = OrderedDict()
        self._depth_maps: dict[tuple[int, int], moderngl.Framebuffer] = {}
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
        self.scratch.clear()

    def __enter__(self) -> PinholeRenderer:
        return self

    def __exit__(self, *exc: object) -> None:
        self.release()

    def gl_object_count(self) -> int:
        """How many GL objects this renderer holds (constant in steady state)."""
        return (len(self._programs) + 2 * len(self._buffers) + 2 * len(self._static)
                + len(self._vaos) + len(self._textures) + 3 * len(self._depth_maps)
                + len(self._float_textures) + (4 if self._fbo is not None else 0) + 2)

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
        assert self._fbo is not None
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

    @staticmethod
    def _set(prog: moderngl.Program, name: str, value: Any) -> None:
        if name not in prog:
            return
        uniform = cast(moderngl.Uniform, prog[name])  # the shaders set only plain uniforms
        if isinstance(value, bytes):
            uniform.write(value)
        elif isinstance(value, np.ndarray):
            uniform.write(value.astype(np.float32).tobytes())
        else:
            uniform.value = value

    # --- the depth pass --------------------------------------------------------------------
    def _depth_pass(self, clip_from_world: np.ndarray, size: tuple[int, int],
                    near_far: tuple[float, float], clear: float, meshes: Sequence[Mesh],
                    cache_keys: Sequence[str | None] | None) -> np.ndarray:
        """(h, w) float32 ``(clip w - near_far[0]) / (near_far[1] - near_far[0])`` of the
        nearest surface, ``clear`` where empty; row 0 is clip y = -1."""
        fbo = self._depth_maps.get(size)
        if fbo is None:
            fbo = self.ctx.framebuffer([self.ctx.renderbuffer(size, 1, dtype="f4")],
                                       self.ctx.depth_renderbuffer(size))
            self._depth_maps[size] = fbo
        vp = (0, 0, *size)
        fbo.viewport = vp
        fbo.use()
        self.ctx.viewport = vp
        fbo.clear(clear, clear, clear, clear, depth=1.0)
        prog = self._depth_program
        prog["u_clip_from_world"].write(np.asarray(clip_from_world, dtype=np.float32).T.tobytes())
        prog["u_near_far"].value = (float(near_far[0]), float(near_far[1]))
        for slot, mesh in enumerate(meshes):
            vbo, ibo, count = self._buffer(slot, mesh, cache_keys[slot] if cache_keys else None)
            self._vao(prog, vbo, ibo).render(moderngl.TRIANGLES, vertices=count)
        out = np.empty((size[1], size[0]), dtype=np.float32)
        fbo.read_into(out, components=1, dtype="f4")
        return out

    @_gl
    def camera_depth(self, K: np.ndarray, T_cam_world: np.ndarray, size: tuple[int, int],
                     meshes: Sequence[Mesh],
                     cache_keys: Sequence[str | None] | None = None) -> np.ndarray:
        """Camera z of the nearest surface of ``meshes`` at each pixel centre of a pinhole
        canvas (positions only: the cheap pass for visibility tests and silhouettes).

        Args:
            K: (3, 3) intrinsics of the canvas (OpenCV pixels).
            T_cam_world: (4, 4) world -> camera.
            size: (width, height) of the canvas in pixels.
            meshes: the meshes, world coordinates. cache_keys: as in :class:`Draw` (one per
                mesh; a key uploads its mesh once for every later call with that key).
        Returns:
            (height, width) float32 camera z, metres; inf where no surface covers the pixel
            centre.
        """
        clip = opencv_clip_from_camera(K, size, self.near_m, self.far_m) @ T_cam_world
        # the clip w of an OpenCV camera is its z: written as is (near_far = (0, 1))
        out = self._depth_pass(clip, (int(size[0]), int(size[1])), (0.0, 1.0), 0.0, meshes,
                               cache_keys)
        out[out <= 0] = np.inf
        return out

    @_gl
    def light_depth(self, clip_from_world: np.ndarray, near_m: float, far_m: float,
                    meshes: Sequence[Mesh], size: int,
                    cache_keys: Sequence[str | None] | None = None) -> np.ndarray:
        """Depth of ``meshes`` seen through a perspective ``clip_from_world`` (4, 4) whose
        w is the distance along the view axis (e.g.
        :func:`rig.render.matrices.perspective_look_at`).

        Returns:
            (size, size) float32 ``(w - near_m) / (far_m - near_m)``, 1 where empty; row 0 is
            clip y = -1 (texture coordinate t = 0). ``cache_keys`` as in :class:`Draw`.
        """
        return self._depth_pass(clip_from_world, (size, size), (near_m, far_m), 1.0, meshes,
                                cache_keys)

    # --- the shaded pass -------------------------------------------------------------------
    @_gl
    def render_canvas(self, K: np.ndarray, size: tuple[int, int], T_cam_world: np.ndarray,
                      draws: Sequence[Draw], shading: Shading | None = None
                      ) -> tuple[np.ndarray, np.ndarray]:
        """Render ``draws`` into the pinhole canvas ``K`` (3, 3), ``size`` (w, h), seen from
        ``T_cam_world`` (4, 4).

        Returns:
            rgb (h, w, 4) float32 linear radiance (alpha unused) and geometry (h, w, 2)
            float32: camera z and face id + 1, the faces counted over the draws in order (0
            where empty).
        """
        n_faces = sum(len(d.mesh.faces) for d in draws)
        if n_faces >= 1 << 24:
            raise ShapeError(f"at most 2^24 - 1 faces per render (ids are exact floats), got "
                             f"{n_faces}")
        T_cam_world = np.asarray(T_cam_world, dtype=np.float64)
        eye_world = -T_cam_world[:3, :3].T @ T_cam_world[:3, 3]
        shading = shading or Shading()
        prog = self._program(shading)
        fbo = self._framebuffer(size)
        vp = (0, 0, *size)
        fbo.viewport = vp  # before use(): use() applies the framebuffer's viewport
        fbo.use()
        self.ctx.viewport = vp
        fbo.clear(0.0, 0.0, 0.0, 0.0, depth=1.0, viewport=vp)
        clip = opencv_clip_from_camera(K, size, self.near_m, self.far_m)
        clip_from_world = clip @ T_cam_world
        self._set(prog, "u_clip_from_world", clip_from_world.astype(np.float32).T.tobytes())
        self._set(prog, "u_zcam_from_world", T_cam_world[2].astype(np.float32).tobytes())
        self._set(prog, "u_eye_world", tuple(eye_world))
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
        w, h = size
        rgb = np.empty((h, w, 4), dtype=np.float32)
        geometry = np.empty((h, w, 2), dtype=np.float32)
        fbo.read_into(rgb, viewport=vp, components=4, attachment=0, dtype="f4")
        fbo.read_into(geometry, viewport=vp, components=2, attachment=1, dtype="f4")
        return rgb, geometry


__all__ = ["Draw", "NO_VERTEX_GLSL", "PinholeRenderer", "Shading", "UNLIT_GLSL"]
