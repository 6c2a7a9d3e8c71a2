"""The simulated green-screen studio around a subject, and the camera pipeline that images it.

Scene: a cyclorama (floor at z = 0, a curved cove, a cylindrical wall of radius
``wall_radius_m`` behind the camera ring) painted chroma green, lit by a few spot lights with
smooth falloff and a fixed low-frequency unevenness of paint and light (drawn from
``lighting_seed``, the same in every frame). Shadow-casting lights shadow the subject onto the
floor, the wall and itself (exponential shadow maps, blurred: soft edges). The subject is
diffusely lit and picks up green spill: bounce light from the green floor and wall on surfaces
facing them, and a green rim at grazing angles near its silhouette.

Camera: vignetting, optional motion blur and lens blur, then a sensor (RGGB Bayer or RGB) with
Poisson-Gaussian noise (shot noise in its Gaussian approximation, exact in mean and variance
above a few electrons, plus read noise), an ADC, a tone curve and 8-bit output. With the Bayer
sensor, ``rgb`` is the demosaiced raw (``cv2.COLOR_BayerRGGB2RGB``), as a host sees it.

Ground truth is geometric and sharp: ``mask`` / ``depth`` / ``face_id`` are the subject's at
the frame's exposure midpoint (the given ``vertices``), whatever the motion blur. The same
renderer, inputs and rng seed give the same bytes.
"""

from __future__ import annotations

import zlib
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Literal

import cv2
import numpy as np

from rig.camera import Camera
from rig.errors import ConfigError, check_shape
from rig.render import (
    Draw,
    Mesh,
    Renderer,
    Shading,
    linear_to_srgb,
    perspective_look_at,
    srgb_to_linear,
)

MAX_LIGHTS = 6
MAX_SHADOWS = 2
MATERIAL_SUBJECT, MATERIAL_SCREEN = 0, 1
ESM_K = 80.0  # exponential-shadow-map sharpness (over the light's depth range 0..1)


@dataclass(frozen=True)
class StudioLight:
    """A spot light aimed at a point."""

    position_m: tuple[float, float, float]
    """World position, metres."""
    target_m: tuple[float, float, float] = (0.0, 0.0, 1.0)
    """The point the spot is aimed at."""
    irradiance: float = 1.0
    """Irradiance on a surface at the target facing the light (relative units: a white
    diffuse surface there has radiance ``irradiance``); falls off with the inverse square."""
    color_rgb: tuple[float, float, float] = (1.0, 1.0, 1.0)
    """Linear colour of the light."""
    spot_exponent: float = 2.0
    """Angular falloff ``cos(angle off the axis) ** spot_exponent``."""
    casts_shadow: bool = False
    """Shadow the subject onto everything (at most two lights)."""


def _default_lights() -> tuple[StudioLight, ...]:
    return (
        # two key lights on the subject: one high (floor shadow), one low (wall shadow)
        StudioLight((1.8, 1.3, 3.6), irradiance=1.0, spot_exponent=3.0, casts_shadow=True),
        StudioLight((-2.3, -1.5, 1.9), (0.0, 0.0, 1.2), irradiance=0.6, spot_exponent=3.0,
                    casts_shadow=True),
        # screen lights washing the wall from the ring, and a top light
        StudioLight((2.6, -1.6, 4.2), (-3.3, 2.3, 1.5), irradiance=0.4, spot_exponent=1.5),
        StudioLight((-2.8, 1.4, 4.2), (3.4, -2.0, 1.5), irradiance=0.4, spot_exponent=1.5),
        StudioLight((0.4, 2.9, 4.2), (-0.6, -4.0, 1.5), irradiance=0.35, spot_exponent=1.5),
        StudioLight((0.0, -0.3, 4.6), (0.0, 0.0, 0.0), irradiance=0.15, spot_exponent=1.0),
    )


def _other_lights() -> tuple[StudioLight, ...]:
    return (
        # one warm key light from the other side, a cool fill, and two screen lights
        StudioLight((-1.6, 2.2, 3.2), irradiance=1.1, color_rgb=(1.0, 0.86, 0.68),
                    spot_exponent=4.0, casts_shadow=True),
        StudioLight((2.4, -0.8, 1.6), (0.0, 0.0, 1.1), irradiance=0.35,
                    color_rgb=(0.85, 0.92, 1.0), spot_exponent=2.0),
        StudioLight((2.9, 1.2, 4.0), (-3.4, -1.6, 1.5), irradiance=0.3, spot_exponent=1.5),
        StudioLight((-2.2, -2.4, 4.0), (2.6, 3.0, 1.5), irradiance=0.3, spot_exponent=1.5),
    )


@dataclass(frozen=True)
class StudioSceneConfig:
    """The studio's look and the camera pipeline. Radiance is linear, 1 = sensor full scale."""

    wall_radius_m: float = 4.5
    """Radius of the cylindrical green wall (the camera ring is at 3.6 m)."""
    wall_height_m: float = 5.0
    """Height of the wall (every ring camera's view stays below it)."""
    cove_radius_m: float = 0.6
    """Radius of the curved join between floor and wall."""
    wall_segments: int = 160
    """Polygon segments of the cylinder (about 0.18 m apart on the wall)."""
    screen_srgb: tuple[float, float, float] = (0.16, 0.62, 0.26)
    """Chroma-green paint reflectance, sRGB-encoded."""
    lights: tuple[StudioLight, ...] = field(default_factory=_default_lights)
    """At most six lights, at most two casting shadows."""
    ambient: float = 0.1
    """Uniform ambient irradiance (slightly stronger from above)."""
    unevenness: float = 0.15
    """Peak relative low-frequency variation of the screen's paint and light."""
    lighting_seed: int = 0
    """Seed of the unevenness pattern: fixed per studio, not per frame."""
    tape_marks: int = 0
    """Tracking crosses of grey tape on the screen (at most :data:`MAX_TAPE`), half on the
    wall, half on the floor, at places drawn from ``lighting_seed`` (0: a clean screen)."""
    tape_srgb: tuple[float, float, float] = (0.42, 0.44, 0.42)
    """Reflectance of the tape, sRGB-encoded (a grey gaffer tape)."""
    tape_arm_m: float = 0.08
    """Half the length of each arm of a cross."""
    tape_width_m: float = 0.025
    """Width of the tape."""
    shadow_map_px: int = 512
    """Shadow-map resolution."""
    shadow_softness_m: float = 0.03
    """Gaussian filter width (sigma) of the shadow maps, metres at the subject."""
    spill_bounce: float = 0.5
    """Green light bounced from floor and wall onto the subject (times the screen radiance)."""
    spill_rim: float = 0.35
    """Green rim at grazing angles (times the screen radiance)."""
    spill_rim_exponent: float = 3.0
    """Sharpness of the rim: ``(1 - n.v) ** exponent``."""
    exposure: float = 0.8
    """Multiplies the scene radiance before the sensor."""
    vignetting: float = 0.25
    """Relative light loss at the image corner (quadratic in the radius)."""
    motion_blur_subframes: int = 1
    """Renders averaged per frame (1: no motion blur)."""
    shutter_fraction: float = 0.5
    """Exposure time as a fraction of the frame interval (for motion blur)."""
    lens_blur_sigma_px: float = 0.0
    """Gaussian optical blur, pixels (0: none)."""
    sensor: Literal["bayer_rggb", "rgb"] = "bayer_rggb"
    """Bayer RGGB (noise per photosite, demosaiced ``rgb``) or an ideal three-chip sensor."""
    noise: bool = True
    """Add sensor noise (False: a deterministic, noise-free frame)."""
    full_well_e: float = 8000.0
    """Electrons at full scale (shot noise: variance = signal in electrons)."""
    read_noise_e: float = 6.0
    """Read-noise standard deviation, electrons."""
    adc_bits: int = 12
    """ADC resolution before the tone curve."""
    tone: Literal["srgb", "gamma", "linear"] = "srgb"
    """Tone curve from linear ADC values to 8-bit output."""
    gamma: float = 2.2
    """Exponent of the ``gamma`` tone curve."""

    def __post_init__(self) -> None:
        if len(self.lights) > MAX_LIGHTS:
            raise ConfigError(f"at most {MAX_LIGHTS} lights, got {len(self.lights)}")
        if sum(light.casts_shadow for light in self.lights) > MAX_SHADOWS:
            raise ConfigError(f"at most {MAX_SHADOWS} shadow-casting lights")
        if self.motion_blur_subframes < 1:
            raise ConfigError(f"motion_blur_subframes must be >= 1, got "
                              f"{self.motion_blur_subframes}")
        if not 1 <= self.adc_bits <= 16:
            raise ConfigError(f"adc_bits must be in 1..16, got {self.adc_bits}")
        if self.sensor not in ("bayer_rggb", "rgb") or self.tone not in ("srgb", "gamma", "linear"):
            raise ConfigError(f"unknown sensor {self.sensor!r} or tone {self.tone!r}")
        if not 0 <= self.tape_marks <= MAX_TAPE:
            raise ConfigError(f"tape_marks must be in 0..{MAX_TAPE}, got {self.tape_marks}")


@dataclass
class StudioFrame:
    """One camera's image of the studio. H, W: the camera's image size."""

    rgb: np.ndarray
    """(H, W, 3) uint8 tone-mapped colour image."""
    mask: np.ndarray
    """(H, W) bool: the ray through the pixel centre hits the subject (exposure midpoint)."""
    depth: np.ndarray
    """(H, W) float32 camera z of the subject, metres (inf off the subject)."""
    face_id: np.ndarray
    """(H, W) int32 subject face hit (-1 off the subject)."""
    linear_rgb: np.ndarray
    """(H, W, 3) float32 noise-free radiance reaching the sensor (after vignetting and blur)."""
    bayer: np.ndarray | None = None
    """(H, W) uint8 RGGB raw (R at even rows and columns), tone-mapped; None for 'rgb'."""


# --- the studio's geometry and lights ----------------------------------------------------------
def studio_background_mesh(config: StudioSceneConfig) -> Mesh:
    """The cyclorama as one surface of revolution: floor, cove and wall, normals inward."""
    R, rc, H = config.wall_radius_m, config.cove_radius_m, config.wall_height_m
    if not 0 < rc < min(R, H):
        raise ConfigError(f"cove_radius_m must be in (0, min(wall radius, height)), got {rc}")
    # rings about 0.2 m apart: the lighting is interpolated per vertex
    step = 0.2
    n_floor = max(2, int(np.ceil((R - rc) / step)))
    n_wall = max(2, int(np.ceil((H - rc) / step)))
    a = np.linspace(-np.pi / 2, 0.0, 10)
    profile = np.concatenate([
        np.stack([np.linspace(0.0, R - rc, n_floor, endpoint=False), np.zeros(n_floor)], -1),
        np.stack([R - rc + rc * np.cos(a), rc + rc * np.sin(a)], axis=-1)[:-1],
        np.stack([np.full(n_wall + 1, R), np.linspace(rc, H, n_wall + 1)], axis=-1),
    ])  # (P, 2) (radius, height)
    n_seg = config.wall_segments
    phi = 2 * np.pi * np.arange(n_seg) / n_seg
    r, z = profile[:, 0], profile[:, 1]
    verts = np.stack([r[:, None] * np.cos(phi), r[:, None] * np.sin(phi),
                      np.broadcast_to(z[:, None], (len(r), n_seg))], axis=-1).reshape(-1, 3)
    i = np.arange(len(r) - 1)[:, None] * n_seg
    j = np.arange(n_seg)[None, :]
    a00, a01 = i + j, i + (j + 1) % n_seg
    a10, a11 = a00 + n_seg, a01 + n_seg
    # winding gives normals towards the axis and up (the studio's inside)
    faces = np.concatenate([np.stack([a00, a11, a01], -1).reshape(-1, 3),
                            np.stack([a00, a10, a11], -1).reshape(-1, 3)])
    colour = srgb_to_linear(np.asarray(config.screen_srgb))
    return Mesh(verts, faces, vertex_colors=np.broadcast_to(colour, verts.shape).copy())


def _unevenness_waves(config: StudioSceneConfig) -> np.ndarray:
    """(4, 4) wave vectors (rad/m) and phases of the fixed paint/light unevenness."""
    rng = np.random.default_rng(config.lighting_seed)
    direction = rng.normal(size=(4, 3))
    direction /= np.linalg.norm(direction, axis=-1, keepdims=True)
    k = direction * (2 * np.pi * rng.uniform(0.12, 0.45, size=(4, 1)))  # 2-8 m wavelengths
    return np.concatenate([k, rng.uniform(0, 2 * np.pi, size=(4, 1))], axis=-1)


MAX_TAPE = 16
"""Most tracking crosses the studio shader draws."""


def _tape_arrays(config: StudioSceneConfig) -> dict[str, np.ndarray]:
    """The tracking crosses: centres, the directions of their two arms (:data:`MAX_TAPE`, 3)
    each, on the wall (1.0-2.6 m up, arms vertical and horizontal) and the floor (1.0-3.0 m
    from the centre, turned at random), from ``lighting_seed``."""
    rng = np.random.default_rng([config.lighting_seed, 71])
    c, a, b = (np.zeros((MAX_TAPE, 3)) for _ in range(3))
    R = config.wall_radius_m
    for i in range(config.tape_marks):
        phi = rng.uniform(0, 2 * np.pi)
        if i % 2 == 0:  # the wall
            c[i] = (R * np.cos(phi), R * np.sin(phi), rng.uniform(1.0, 2.6))
            a[i], b[i] = (0.0, 0.0, 1.0), (-np.sin(phi), np.cos(phi), 0.0)
        else:  # the floor
            r, psi = rng.uniform(1.0, 3.0), rng.uniform(0, np.pi / 2)
            c[i] = (r * np.cos(phi), r * np.sin(phi), 0.0)
            a[i], b[i] = (np.cos(psi), np.sin(psi), 0.0), (-np.sin(psi), np.cos(psi), 0.0)
    return {"c": c, "a": a, "b": b}


def _light_arrays(config: StudioSceneConfig) -> dict[str, np.ndarray]:
    n = len(config.lights)
    pos = np.zeros((MAX_LIGHTS, 3))
    rgb = np.zeros((MAX_LIGHTS, 3))
    axis = np.zeros((MAX_LIGHTS, 3))
    axis[:, 2] = -1.0
    spot = np.ones(MAX_LIGHTS)
    for i, light in enumerate(config.lights):
        p, t = np.asarray(light.position_m, float), np.asarray(light.target_m, float)
        d = np.linalg.norm(t - p)
        if d < 1e-6:
            raise ConfigError(f"light {i}: target equals position")
        pos[i], axis[i], spot[i] = p, (t - p) / d, light.spot_exponent
        rgb[i] = light.irradiance * d * d * np.asarray(light.color_rgb, float)  # intensity
    return {"pos": pos, "rgb": rgb, "axis": axis, "spot": spot, "n": np.array(n)}


def _irradiance(config: StudioSceneConfig, p: np.ndarray, n: np.ndarray) -> np.ndarray:
    """(P, 3) unshadowed irradiance at points ``p`` (P, 3) with normals ``n`` (as the shader)."""
    L = _light_arrays(config)
    out = np.ones((len(p), 3)) * config.ambient * (0.75 + 0.25 * n[:, 2:3])
    for i in range(int(L["n"])):
        d = L["pos"][i] - p
        d2 = np.sum(d * d, axis=-1, keepdims=True)
        d = d / np.sqrt(d2)
        ndl = np.clip(np.sum(n * d, axis=-1, keepdims=True), 0, None)
        spot = np.clip(-d @ L["axis"][i], 0, None)[:, None] ** L["spot"][i]
        out += L["rgb"][i] * ndl * spot / d2
    return out


def screen_radiance(config: StudioSceneConfig) -> np.ndarray:
    """(3,) mean linear radiance of the lit wall and floor (the colour of the spill)."""
    phi = np.linspace(0, 2 * np.pi, 48, endpoint=False)
    R = config.wall_radius_m
    wall = np.stack([R * np.cos(phi), R * np.sin(phi), np.full_like(phi, 1.5)], -1)
    floor = np.stack([2.0 * np.cos(phi), 2.0 * np.sin(phi), np.zeros_like(phi)], -1)
    n_wall = -wall * np.array([1, 1, 0]) / R
    n_floor = np.broadcast_to([0.0, 0.0, 1.0], floor.shape)
    irr = np.concatenate([_irradiance(config, wall, n_wall), _irradiance(config, floor, n_floor)])
    return srgb_to_linear(np.asarray(config.screen_srgb)) * irr.mean(axis=0)


_STUDIO_UNIFORMS = """
#define MAX_LIGHTS 6
uniform int u_n_lights;
uniform vec3 u_light_pos[MAX_LIGHTS];
uniform vec3 u_light_rgb[MAX_LIGHTS];
uniform vec3 u_light_axis[MAX_LIGHTS];
uniform float u_light_spot[MAX_LIGHTS];
uniform int u_light_shadow[MAX_LIGHTS];      // -1 or the shadow map index
uniform mat4 u_shadow_clip0;
uniform mat4 u_shadow_clip1;
uniform vec2 u_shadow_bias;                  // normal offset, metres, per map
uniform vec4 u_shadow_range;                 // near, far of map 0, then of map 1 (metres)
uniform float u_ambient;
uniform vec3 u_screen_rgb;
uniform float u_spill_bounce;
uniform float u_spill_rim;
uniform float u_spill_exp;
uniform vec4 u_waves[4];
uniform float u_unevenness;
#define MAX_TAPE 16
uniform int u_n_tape;
uniform vec3 u_tape_c[MAX_TAPE];
uniform vec3 u_tape_a[MAX_TAPE];
uniform vec3 u_tape_b[MAX_TAPE];
uniform vec3 u_tape_rgb;                     // linear reflectance
uniform vec2 u_tape_size;                    // half arm length, half width (metres)
"""

# Smooth terms per vertex (diffuse light, unevenness, bounce), shadows and the view-dependent
# rim per fragment: per-pixel loops over lights are what a CPU rasteriser cannot afford.
_STUDIO_VERTEX_GLSL = _STUDIO_UNIFORMS + """
out vec3 v_irr;         // ambient, bounce and unshadowed lights
out vec3 v_irr_sh0;     // the shadow-casting lights, before shadowing
out vec3 v_irr_sh1;
out vec4 v_sc0;         // shadow-map clip coordinates (exact under interpolation)
out vec4 v_sc1;
void shade_vertex(vec3 p, vec3 n) {
    vec3 irr = vec3(u_ambient * (0.75 + 0.25 * n.z));
    vec3 sh0 = vec3(0.0);
    vec3 sh1 = vec3(0.0);
    for (int i = 0; i < u_n_lights; ++i) {
        vec3 L = u_light_pos[i] - p;
        float d2 = dot(L, L);
        L *= inversesqrt(d2);
        float spot = pow(max(dot(-L, u_light_axis[i]), 0.0), u_light_spot[i]);
        vec3 e = u_light_rgb[i] * (max(dot(n, L), 0.0) * spot / d2);
        if (u_light_shadow[i] == 0) sh0 += e;
        else if (u_light_shadow[i] == 1) sh1 += e;
        else irr += e;
    }
    if (u_material == 1) {
        float var = 0.0;
        for (int k = 0; k < 4; ++k) var += sin(dot(u_waves[k].xyz, p) + u_waves[k].w);
        float gain = 1.0 + 0.25 * u_unevenness * var;
        irr *= gain;
        sh0 *= gain;
        sh1 *= gain;
    } else {
        // green light bounced from the floor and wall onto surfaces facing them
        irr += u_spill_bounce * 0.5 * (1.0 - n.z) * u_screen_rgb;
    }
    v_irr = irr;
    v_irr_sh0 = sh0;
    v_irr_sh1 = sh1;
    v_sc0 = u_shadow_clip0 * vec4(p + u_shadow_bias.x * n, 1.0);
    v_sc1 = u_shadow_clip1 * vec4(p + u_shadow_bias.y * n, 1.0);
}
"""

_STUDIO_GLSL = _STUDIO_UNIFORMS + """
uniform sampler2D u_shadow0;                 // blurred exp(K (occluder depth - 1))
uniform sampler2D u_shadow1;
in vec3 v_irr;
in vec3 v_irr_sh0;
in vec3 v_irr_sh1;
in vec4 v_sc0;
in vec4 v_sc1;
const float ESM_K = ESM_K_VALUE;

// exponential shadow map: one filtered fetch gives a soft shadow
float lit_fraction(sampler2D map, vec4 c, vec2 near_far) {
    if (c.w <= 0.0) return 1.0;
    vec2 s = c.xy / c.w * 0.5 + 0.5;
    if (any(lessThan(s, vec2(0.0))) || any(greaterThan(s, vec2(1.0)))) return 1.0;
    float d = clamp((c.w - near_far.x) / (near_far.y - near_far.x), 0.0, 1.0);
    return clamp(texture(map, s).r * exp(ESM_K * (1.0 - d)), 0.0, 1.0);
}

// 1 on a tracking cross of tape (the tangent plane at its centre: the wall's curvature over
// an arm is under a millimetre), else 0
float on_tape(vec3 p) {
    for (int i = 0; i < u_n_tape; ++i) {
        vec3 d = p - u_tape_c[i];
        if (abs(dot(d, cross(u_tape_a[i], u_tape_b[i]))) > 0.05) continue;
        float u = abs(dot(d, u_tape_a[i]));
        float v = abs(dot(d, u_tape_b[i]));
        if ((u < u_tape_size.x && v < u_tape_size.y) || (v < u_tape_size.x && u < u_tape_size.y))
            return 1.0;
    }
    return 0.0;
}

vec3 shade(vec3 albedo, vec3 p, vec3 view, int material) {
    if (material == 1 && u_n_tape > 0) albedo = mix(albedo, u_tape_rgb, on_tape(p));
    vec3 irr = v_irr;
    if (max(v_irr_sh0.r, max(v_irr_sh0.g, v_irr_sh0.b)) > 0.0)
        irr += v_irr_sh0 * lit_fraction(u_shadow0, v_sc0, u_shadow_range.xy);
    if (max(v_irr_sh1.r, max(v_irr_sh1.g, v_irr_sh1.b)) > 0.0)
        irr += v_irr_sh1 * lit_fraction(u_shadow1, v_sc1, u_shadow_range.zw);
    vec3 col = albedo * irr;
    if (material == 0) {
        // green rim: the screen reflected at grazing angles near the silhouette
        float rim = pow(1.0 - clamp(dot(facing_normal(), view), 0.0, 1.0), u_spill_exp);
        col += u_spill_rim * rim * u_screen_rgb;
    }
    return col;
}
""".replace("ESM_K_VALUE", repr(ESM_K))


def _subject_key(mesh: Mesh) -> str:
    """A content key of the subject's GL buffer and shadow maps (changes with the pose)."""
    parts = [mesh.vertices, mesh.faces, mesh.uv, mesh.vertex_colors]
    crcs = [zlib.crc32(memoryview(np.ascontiguousarray(a)).cast("B")) if a is not None else 0
            for a in parts]
    return "subject:" + ":".join(f"{c:08x}" for c in crcs) + f":{mesh.vertices.shape}"


def _shading(renderer: Renderer, config: StudioSceneConfig, subject: Mesh | None,
             key: str | None) -> Shading:
    """Uniforms and shadow maps for one subject pose (shadow maps cached per pose)."""
    L = _light_arrays(config)
    shadow_index = -np.ones(MAX_LIGHTS, dtype=int)
    uniforms: dict = {
        "u_n_lights": int(L["n"]), "u_light_pos": L["pos"], "u_light_rgb": L["rgb"],
        "u_light_axis": L["axis"], "u_light_spot": L["spot"], "u_ambient": config.ambient,
        "u_screen_rgb": screen_radiance(config), "u_spill_bounce": config.spill_bounce,
        "u_spill_rim": config.spill_rim, "u_spill_exp": config.spill_rim_exponent,
        "u_waves": _unevenness_waves(config), "u_unevenness": config.unevenness,
    }
    tape = _tape_arrays(config)
    uniforms.update({
        "u_n_tape": int(config.tape_marks), "u_tape_c": tape["c"], "u_tape_a": tape["a"],
        "u_tape_b": tape["b"], "u_tape_rgb": tuple(float(v) for v in
                                                    srgb_to_linear(np.asarray(config.tape_srgb))),
        "u_tape_size": (config.tape_arm_m, config.tape_width_m / 2)})
    textures = {}
    ranges, bias = np.ones(4), np.zeros(2)
    if subject is not None:
        centre = 0.5 * (subject.vertices.min(axis=0) + subject.vertices.max(axis=0))
        rad = float(np.linalg.norm(subject.vertices - centre, axis=-1).max()) * 1.05 + 1e-3
        cache = renderer.scratch.setdefault("studio_shadow_maps", {})
        k = 0
        for i, light in enumerate(config.lights):
            if not light.casts_shadow:
                continue
            eye = L["pos"][i]
            dist = float(np.linalg.norm(centre - eye))
            half = np.arcsin(min(rad / dist, 0.95))
            near, far = max(0.02, dist - rad), dist + rad
            clip = perspective_look_at(eye, centre, 2 * half, near, far)
            texel_m = 2 * dist * np.tan(half) / config.shadow_map_px  # at the subject
            name = f"studio_shadow{k}"
            tex_key = (key, tuple(eye), config.shadow_map_px, config.shadow_softness_m)
            if name not in cache or cache[name][0] != tex_key:
                d = renderer.light_depth(clip, near, far, [subject], config.shadow_map_px, [key])
                esm = np.exp(np.float32(ESM_K) * (d - np.float32(1.0)))
                esm = cv2.GaussianBlur(esm, (0, 0), max(config.shadow_softness_m / texel_m, 0.5))
                cache[name] = (tex_key, renderer.float_texture(name, esm))
            textures[f"u_shadow{k}"] = cache[name][1]
            uniforms[f"u_shadow_clip{k}"] = clip.astype(np.float32).T.tobytes()
            ranges[2 * k:2 * k + 2] = near, far
            bias[k] = 3.0 * texel_m
            shadow_index[i] = k
            k += 1
    uniforms.update({"u_light_shadow": [int(x) for x in shadow_index],
                     "u_shadow_range": tuple(ranges), "u_shadow_bias": tuple(bias)})
    return Shading(_STUDIO_GLSL, _STUDIO_VERTEX_GLSL, uniforms, textures)


# --- the camera pipeline -----------------------------------------------------------------------
def _exposure_gain(renderer: Renderer, camera: Camera, config: StudioSceneConfig) -> np.ndarray:
    """(H, W, 1) float32 exposure times the relative illumination of the lens (vignetting,
    quadratic in the distance from the principal point), cached per camera."""
    key = (camera.K.tobytes(), camera.image_size, config.vignetting, config.exposure)
    cache = renderer.scratch.setdefault("studio_exposure_gain", {})
    if key not in cache:
        w, h = camera.image_size
        u, v = np.meshgrid(np.arange(w) - camera.cx, np.arange(h) - camera.cy)
        r2 = u * u + v * v
        corner = max(np.max(r2), 1.0)
        if len(cache) >= 32:
            cache.clear()
        gain = config.exposure * (1.0 - config.vignetting * r2 / corner)
        cache[key] = gain.astype(np.float32)[..., None]
    return cache[key]


def tone_lut(config: StudioSceneConfig) -> np.ndarray:
    """(2**adc_bits,) uint8: ADC code -> 8-bit output through the tone curve."""
    x = np.arange(2 ** config.adc_bits) / (2 ** config.adc_bits - 1)
    if config.tone == "srgb":
        y = linear_to_srgb(x)
    elif config.tone == "gamma":
        y = x ** (1.0 / config.gamma)
    else:
        y = x
    return np.round(255.0 * y).astype(np.uint8)


def bayer_mosaic(rgb: np.ndarray) -> np.ndarray:
    """(H, W, 3) -> (H, W) RGGB mosaic: R at (even, even), G at (even, odd) and (odd, even),
    B at (odd, odd). Demosaic with ``cv2.COLOR_BayerRGGB2RGB``."""
    out = np.empty(rgb.shape[:2], dtype=rgb.dtype)
    out[0::2, 0::2] = rgb[0::2, 0::2, 0]
    out[0::2, 1::2] = rgb[0::2, 1::2, 1]
    out[1::2, 0::2] = rgb[1::2, 0::2, 1]
    out[1::2, 1::2] = rgb[1::2, 1::2, 2]
    return out


def sensor_readout(linear: np.ndarray, config: StudioSceneConfig,
                   rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray | None]:
    """Linear radiance (H, W, 3) -> (rgb (H, W, 3) uint8, bayer (H, W) uint8 or None).

    Noise: ``e + sqrt(e + read_noise_e**2) * N(0, 1)`` electrons for a signal of ``e``
    electrons (``full_well_e`` at radiance 1), then the ADC clips and quantises.
    """
    photosites = bayer_mosaic(linear) if config.sensor == "bayer_rggb" else linear
    e = np.maximum(photosites, 0.0, dtype=np.float32)
    e *= np.float32(config.full_well_e)
    if config.noise:
        sigma = np.sqrt(e + np.float32(config.read_noise_e ** 2))
        sigma *= rng.standard_normal(e.shape, dtype=np.float32)
        e += sigma
    levels = 2 ** config.adc_bits - 1
    e *= np.float32(levels / config.full_well_e)
    np.clip(e, 0, levels, out=e)
    out = np.take(tone_lut(config), np.rint(e, out=e).astype(np.uint16))
    if config.sensor == "bayer_rggb":
        return cv2.cvtColor(out, cv2.COLOR_BayerRGGB2RGB), out
    return out, None


# --- frames ------------------------------------------------------------------------------------
def _background_draw(renderer: Renderer, config: StudioSceneConfig) -> Draw:
    """The cyclorama's draw, built and uploaded once per renderer and studio geometry."""
    key = (f"studio_background:{config.wall_radius_m}:{config.wall_height_m}:"
           f"{config.cove_radius_m}:{config.wall_segments}:{config.screen_srgb}")
    mesh = renderer.scratch.get(key)
    if mesh is None:
        mesh = renderer.scratch[key] = studio_background_mesh(config)
    return Draw(mesh, MATERIAL_SCREEN, cache_key=key)


def _motion_blurred(renderer: Renderer, camera: Camera, subject: Mesh, prev: np.ndarray,
                    background: Draw, shading: Shading, mid_rgb: np.ndarray,
                    config: StudioSceneConfig) -> np.ndarray:
    """(H, W, 3) colour averaged over the exposure's sub-frames (see render_studio_frame)."""
    n_sub = config.motion_blur_subframes
    velocity = subject.vertices - prev
    acc = np.zeros_like(mid_rgb)
    for k in range(n_sub):
        t = ((k + 0.5) / n_sub - 0.5) * config.shutter_fraction
        if abs(t) < 1e-12:  # the middle sub-frame of an odd count is the frame itself
            acc += mid_rgb
            continue
        moved = Mesh(subject.vertices + t * velocity, subject.faces, uv=subject.uv,
                     texture=subject.texture, vertex_colors=subject.vertex_colors)
        acc += renderer.render_pinhole(camera, [Draw(moved, MATERIAL_SUBJECT), background],
                                       shading).rgb
    return renderer.resample_color(renderer.view(camera), acc / n_sub)


def render_studio_frame(renderer: Renderer, camera: Camera, subject_mesh: Mesh | None,
                        config: StudioSceneConfig, rng: np.random.Generator,
                        previous_vertices: np.ndarray | None = None) -> StudioFrame:
    """Render one camera's frame of the studio with the subject in it.

    Args:
        renderer: the GL renderer (its image size must match ``camera``).
        camera: the camera.
        subject_mesh: the subject at this frame (world metres; texture or vertex colours), or
            None for the empty studio (the background model of keying).
        config: the studio.
        rng: draws the sensor noise (one draw per frame).
        previous_vertices: (N, 3) the subject's vertices one frame earlier, for motion blur.
            The exposure is centred on this frame: sub-frame k of K sees
            ``V + t_k (V - V_prev)`` with ``t_k = ((k + 0.5) / K - 0.5) * shutter_fraction``;
            shadows use the mid-exposure pose. Ground truth is the mid-exposure pose ``V``.
    Returns:
        :class:`StudioFrame`.
    """
    background = _background_draw(renderer, config)
    if subject_mesh is None:
        layers = renderer.render_pinhole(camera, [background], _shading(renderer, config, None,
                                                                         None))
        result = renderer.resample(layers)
        empty = np.zeros(camera.image_size[::-1], dtype=bool)
        mask, depth, face_id = empty, np.full(empty.shape, np.inf, np.float32), \
            np.full(empty.shape, -1, np.int32)
        linear = result.rgb
    else:
        key = _subject_key(subject_mesh)
        shading = _shading(renderer, config, subject_mesh, key)
        mid = renderer.render_pinhole(
            camera, [Draw(subject_mesh, MATERIAL_SUBJECT, key), background], shading)
        result = renderer.resample(mid)
        linear = result.rgb
        if previous_vertices is not None:
            prev = np.asarray(previous_vertices, dtype=np.float64)
            check_shape(prev, subject_mesh.vertices.shape, "previous_vertices")
            if config.motion_blur_subframes > 1:
                linear = _motion_blurred(renderer, camera, subject_mesh, prev, background,
                                         shading, mid.rgb, config)
        n_faces = len(subject_mesh.faces)
        mask = result.mask & (result.face_id < n_faces)
        depth = np.where(mask, result.depth, np.float32(np.inf))
        face_id = np.where(mask, result.face_id, -1).astype(np.int32)
    linear = linear * _exposure_gain(renderer, camera, config)
    if config.lens_blur_sigma_px > 0:
        linear = cv2.GaussianBlur(linear, (0, 0), config.lens_blur_sigma_px)
    rgb, bayer = sensor_readout(linear, config, rng)
    return StudioFrame(rgb=rgb, mask=mask, depth=depth, face_id=face_id,
                       linear_rgb=linear.astype(np.float32, copy=False), bayer=bayer)


def render_empty_studio(renderer: Renderer, camera: Camera, config: StudioSceneConfig,
                        rng: np.random.Generator) -> StudioFrame:
    """The studio without a subject (a background plate for keying), with its own noise."""
    return render_studio_frame(renderer, camera, None, config, rng)


__all__ = ["StudioFrame", "StudioLight", "StudioSceneConfig", "bayer_mosaic",
           "render_empty_studio", "render_studio_frame", "screen_radiance", "sensor_readout",
           "studio_background_mesh", "tone_lut"]


def other_studio_look(**overrides) -> StudioSceneConfig:
    """A studio that looks unlike the default one, for held-out takes (paper Sec. 3.4: the
    in-the-wild fine-tuning closes the gap to a new look): bluer, darker paint, one warm key
    light from the other side with a cool fill, stronger unevenness from another pattern,
    lower exposure and a slightly soft lens."""
    look: dict[str, Any] = dict(screen_srgb=(0.12, 0.50, 0.36), lights=_other_lights(),
                                ambient=0.14, unevenness=0.25, lighting_seed=7, exposure=0.65,
                                lens_blur_sigma_px=0.7)
    look.update(overrides)
    return StudioSceneConfig(**look)


LOOKS: dict[str, Callable[[], StudioSceneConfig]] = {"studio": StudioSceneConfig,
                                                      "other": other_studio_look}
"""Named studio looks of ``studio sim session --look``."""
