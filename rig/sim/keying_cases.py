"""The green-screen key's hard cases (issue 16): frames whose truth is the 50 % coverage edge.

The studio takes of :mod:`rig.sim.synthetic_session` point-sample their colour (one ray per
pixel) and have no clothing the key finds hard. This module renders takes that hold what real
footage holds, each with an exact ground truth:

- **Clothing**: a near-black top and shoes (albedo 3-7 %, with a grey stripe and a light dot
  print) and a green-tinted (olive / sage / forest) plaid skirt, re-baked on the simulator's
  subject without the usual clamp of green to ``max(R, B)``.
- **Light**: a high key light (its shadow pools round the feet) and a low one (a long shadow
  across the floor), both shadow-casting, alternating per frame between **hard** and **soft**
  shadow edges; strong low-frequency unevenness of paint and light, vignetting, a dim ambient
  (deep shadows), green spill (bounce and rim) on the subject.
- **Contact shadows**: the floor near the feet is darkened by the subject's ambient occlusion,
  computed from the posed mesh (every vertex below 0.35 m a small occluding patch: cosine at
  the floor times cosine at the patch over pi d^2, halved for a closed surface), multiplying
  the floor's radiance by ``1 - contact_strength * occlusion``.
- **Motion**: a fast dance sampled at ``fps`` with a shutter of ``shutter_fraction`` of the
  frame interval, ``blur_subframes`` renders averaged (the sub-frame poses move linearly from
  the previous frame's towards the next, centred on the frame's own).
- **Tracking marks** (``tape_marks``, none by default): crosses of grey tape on the screen,
  in the plates and the frames alike.
- **Optics and sensor**: ``supersample`` x ``supersample`` area sampling of every pixel (colour
  *and* coverage), a slight lens blur, vignetting, the RGGB Bayer sensor with Poisson-Gaussian
  noise and its bilinear demosaic (the round trip a host sees).

Ground truth: ``coverage`` (H, W) is the fraction of the pixel's area and of the exposure the
subject covers (the supersampled, sub-frame-averaged silhouette); the true mask is
``coverage >= 0.5``, the 50 % edge (for linear motion the mid-exposure silhouette). ``classes``
(H, W) uint8 holds bit flags of where each failure class can occur: :data:`DARK` (foreground
on near-black clothing, or hair as dark), :data:`GREEN` (foreground on green-tinted clothing),
:data:`SHADOW` (background whose noise-free radiance is below ``shadow_ratio`` of the empty
studio's: cast and contact shadows), :data:`BLUR` (coverage differing by more than 0.1 from the
mid-exposure pose's: where the motion smears the edge). The scorer adds the boundary class.

:func:`write_keying_cases` writes an image folder ``studio key`` reads::

    OUT/<camera>/<frame:06d>.png                  RGB frames (demosaiced Bayer, 8-bit sRGB)
    OUT/background/<camera>/000000.png            an empty-studio plate per camera
    OUT/ground_truth/masks/<camera>/<frame>.png   coverage >= 0.5 (0 / 255)
    OUT/ground_truth/coverage/<camera>/<frame>.png  round(65535 coverage), 16-bit
    OUT/ground_truth/classes/<camera>/<frame>.png   the bit flags above
    OUT/ground_truth/cases.json                   the config, seed and class bits

The same config and seed give the same bytes.
"""

from __future__ import annotations

import json
from dataclasses import asdict, dataclass, replace
from pathlib import Path

import cv2
import numpy as np

from rig.errors import ConfigError
from rig.fileio import atomic_dir
from rig.render import Draw, Mesh, Renderer
from rig.sim.studio_scene import (
    MATERIAL_SUBJECT,
    StudioLight,
    StudioSceneConfig,
    _background_draw,
    _exposure_gain,
    _shading,
    _subject_key,
    render_empty_studio,
    sensor_readout,
)
from rig.sim.subject import texture

DARK, GREEN, SHADOW, BLUR = 1, 2, 4, 8
CLASS_BITS = {"dark_clothing": DARK, "green_clothing": GREEN, "shadow": SHADOW,
              "motion_blur": BLUR}

#: sRGB [0, 1] colours of the hard wardrobe (near-black: 3-7 % linear albedo, as black fabric)
BLACK_TOP = ((0.20, 0.19, 0.21), (0.28, 0.28, 0.30))
GREEN_SKIRT = ((0.45, 0.52, 0.26), (0.56, 0.66, 0.50), (0.12, 0.26, 0.14))
BLACK_SHOES = (0.22, 0.22, 0.23)


@dataclass(frozen=True)
class KeyingCasesConfig:
    """A take of the hard cases."""

    n_cameras: int = 4
    n_frames: int = 4
    image_size: tuple[int, int] = (1024, 1024)
    motion: str = "dance"
    fps: float = 25.0
    """Frame rate: 25 fps and half a frame's shutter is a 1/50 s exposure of a fast dance."""
    shutter_fraction: float = 0.5
    blur_subframes: int = 8
    """Renders averaged per frame (1: no motion blur)."""
    supersample: int = 3
    """Samples per pixel along each axis (odd: the grids align), for colour and coverage."""
    hard_shadow_m: float = 0.004
    """Shadow-map filter width of the even frames (hard shadow edges)."""
    soft_shadow_m: float = 0.06
    """The same for the odd frames (soft, wide penumbrae)."""
    contact_strength: float = 0.9
    """Floor radiance times ``1 - contact_strength * occlusion`` near the feet."""
    shadow_ratio: float = 0.85
    """Background below this fraction of the empty studio's radiance is the shadow class."""
    n_vertices: int = 7000
    texture_size_px: int = 1024
    top_srgb: tuple = BLACK_TOP
    """The top's base and stripe colours (sRGB in [0, 1])."""
    skirt_srgb: tuple = GREEN_SKIRT
    """The skirt's base and two plaid line colours."""
    shoes_srgb: tuple = BLACK_SHOES
    tape_marks: int = 0
    """Tracking crosses of grey tape on the screen, in the plates and the frames alike
    (:attr:`rig.sim.studio_scene.StudioSceneConfig.tape_marks`; 0: a clean screen)."""
    context_frames: int = 0
    """Frames also rendered on each side of every scored frame, consecutive as a camera
    records them (for a key that reads the neighbouring frames). They get their truth too,
    the light of the frame they surround, and are listed as ``context`` in ``cases.json``,
    not in ``frames``."""

    def __post_init__(self) -> None:
        if self.n_cameras < 2 or self.n_frames < 1 or self.blur_subframes < 1:
            raise ConfigError("need n_cameras >= 2 (a rig), n_frames >= 1, blur_subframes >= 1")
        if self.context_frames < 0:
            raise ConfigError(f"context_frames must be >= 0, got {self.context_frames}")
        if self.supersample < 1 or self.supersample % 2 == 0:
            raise ConfigError(f"supersample must be odd and >= 1, got {self.supersample}")
        if not 0 <= self.contact_strength <= 1:
            raise ConfigError(f"contact_strength must be in [0, 1], got {self.contact_strength}")


def keying_cases_scene(shadow_softness_m: float, tape_marks: int = 0) -> StudioSceneConfig:
    """The studio of the hard cases (see the module docstring), with ``tape_marks`` tracking
    crosses on its screen."""
    lights = (
        StudioLight((0.5, 0.3, 4.4), (0.0, 0.0, 0.8), irradiance=1.1, spot_exponent=3.0,
                    casts_shadow=True),
        StudioLight((-2.4, -1.2, 1.6), (0.0, 0.0, 1.0), irradiance=0.55, spot_exponent=3.0,
                    casts_shadow=True),
        StudioLight((2.6, -1.6, 4.2), (-3.3, 2.3, 1.5), irradiance=0.35, spot_exponent=1.5),
        StudioLight((-2.8, 1.4, 4.2), (3.4, -2.0, 1.5), irradiance=0.45, spot_exponent=1.5),
        StudioLight((0.4, 2.9, 4.2), (-0.6, -4.0, 1.5), irradiance=0.3, spot_exponent=1.5),
    )
    return StudioSceneConfig(lights=lights, ambient=0.06, unevenness=0.3, lighting_seed=5,
                             vignetting=0.35, spill_bounce=0.6, spill_rim=0.4,
                             shadow_softness_m=shadow_softness_m, lens_blur_sigma_px=0.5,
                             tape_marks=tape_marks)


# ------------------------------------------------------------------------------ the subject
def dress_for_keying(subject, rng: np.random.Generator,
                     config: KeyingCasesConfig | None = None):
    """``subject`` (a :class:`rig.sim.subject.subject.SimSubject`) re-textured with the hard
    wardrobe of ``config``; returns (the new subject, (L,) bool: labels of near-black surfaces, (L,) bool:
    labels of green-tinted ones)."""
    cfg = config or KeyingCasesConfig()
    style = texture.draw_style(rng)
    style = replace(style, shirt=np.array(cfg.top_srgb), skirt=np.array(cfg.skirt_srgb),
                    shoes=np.array(cfg.shoes_srgb))
    noise = texture.SolidNoise(rng)
    atlas = texture.UVAtlas(subject.uv, subject.faces_uv, subject.uv_vertex)
    L = subject.skeleton.rest_landmarks()
    names = subject.skeleton.landmark_names
    face_lm = {n: L[names.index(n)] for n in ("Nose", "REye", "LEye")}
    image = texture.bake_texture(subject.vertices_rest, subject.faces, subject.labels, atlas,
                                 subject.texture.shape[0], style, noise, face_lm, degreen=False)
    _, first_uv = np.unique(subject.uv_vertex, return_index=True)
    colors = texture.sample_texture(image, subject.uv[first_uv])
    dressed = replace(subject, texture=image, vertex_colors=colors)
    label_names = list(subject.label_names)
    dark = np.zeros(len(label_names), bool)
    green = np.zeros(len(label_names), bool)
    dark[label_names.index("shirt")] = max(cfg.top_srgb[0]) < 0.3
    dark[label_names.index("shoes")] = max(cfg.shoes_srgb) < 0.3
    dark[label_names.index("hair")] = float(np.max(style.hair)) < 0.3
    green[label_names.index("skirt")] = True
    return dressed, dark, green


def floor_occlusion(vertices: np.ndarray, faces: np.ndarray, points_xy: np.ndarray,
                    max_height_m: float = 0.35) -> np.ndarray:
    """(P,) ambient occlusion in [0, 1] of floor points ``points_xy`` (P, 2) (z = 0, normal up)
    by the closed mesh ``vertices`` (N, 3), ``faces`` (F, 3): every vertex below
    ``max_height_m`` is a patch of a third of its faces' area; a patch at distance d occludes
    ``area * cos_floor * |cos_patch| / (pi d^2)``, halved (a closed surface covers every
    direction it blocks twice)."""
    tri = vertices[faces]
    normal_area = 0.5 * np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0])  # (F, 3)
    vn = np.zeros_like(vertices)
    for k in range(3):
        np.add.at(vn, faces[:, k], normal_area / 3.0)
    low = vertices[:, 2] < max_height_m
    q, an = vertices[low], vn[low]  # an: normal times area
    if q.size == 0:
        return np.zeros(len(points_xy))
    out = np.zeros(len(points_xy))
    for s in range(0, len(points_xy), 4096):
        p = points_xy[s:s + 4096]
        d = q[None, :, :2] - p[:, None, :]  # (P, V, 2)
        dz = np.broadcast_to(q[None, :, 2], d.shape[:2])
        d2 = np.sum(d * d, axis=-1) + dz * dz + 1e-4
        cos_floor = dz / np.sqrt(d2)
        proj = np.abs(np.einsum("pvc,vc->pv", d, an[:, :2]) + dz * an[None, :, 2]) / np.sqrt(d2)
        out[s:s + 4096] = np.sum(cos_floor * proj / (np.pi * d2), axis=1) * 0.5
    return np.clip(out, 0.0, 1.0)


def _occlusion_grid(vertices: np.ndarray, faces: np.ndarray, step_m: float = 0.01
                    ) -> tuple[np.ndarray, float, float] | None:
    """(occlusion on a floor grid (Gy, Gx), x0, y0) around the mesh's low vertices, or None."""
    low = vertices[vertices[:, 2] < 0.35]
    if low.size == 0:
        return None
    (x0, y0), (x1, y1) = low[:, :2].min(axis=0) - 0.5, low[:, :2].max(axis=0) + 0.5
    xs, ys = np.arange(x0, x1, step_m), np.arange(y0, y1, step_m)
    gx, gy = np.meshgrid(xs, ys)
    occ = floor_occlusion(vertices, faces, np.stack([gx.ravel(), gy.ravel()], -1))
    return occ.reshape(gx.shape).astype(np.float32), float(x0), float(y0)


# -------------------------------------------------------------------------------- rendering
def _box_remap(renderer: Renderer, view, image: np.ndarray) -> np.ndarray:
    """(h, w) pinhole values -> (H, W) output: the box filter and remap of
    :meth:`rig.render.Renderer.resample_color` for one channel."""
    s = renderer.supersample
    if s > 1:
        k = np.ones(s, dtype=np.float32) / s
        image = cv2.sepFilter2D(image, -1, k, k, borderType=cv2.BORDER_REPLICATE)
    return cv2.remap(image, view.map_x, view.map_y, cv2.INTER_LINEAR,
                     borderMode=cv2.BORDER_CONSTANT, borderValue=0)


@dataclass
class CaseFrame:
    """One camera's frame of the hard cases. H, W: the image size."""

    rgb: np.ndarray
    """(H, W, 3) uint8 demosaiced frame."""
    coverage: np.ndarray
    """(H, W) float32 subject coverage over the pixel's area and the exposure."""
    classes: np.ndarray
    """(H, W) uint8 bit flags (module docstring)."""

    @property
    def mask(self) -> np.ndarray:
        """(H, W) bool true mask: the 50 % coverage edge."""
        return self.coverage >= 0.5


def render_case_frame(renderer: Renderer, camera, vertices: np.ndarray, previous: np.ndarray,
                      following: np.ndarray, subject, dark_labels: np.ndarray,
                      green_labels: np.ndarray, scene: StudioSceneConfig,
                      config: KeyingCasesConfig, plate_linear: np.ndarray,
                      floor_xyz: np.ndarray, rng: np.random.Generator) -> CaseFrame:
    """Render one frame (see the module docstring).

    Args:
        vertices, previous, following: (U, 3) the uv-split posed vertices of this frame and its
            neighbours; the exposure runs from ``-shutter/2`` to ``+shutter/2`` frame
            intervals, sub-frames interpolating linearly towards the neighbour on that side.
        plate_linear: (H, W, 3) the noise-free empty studio (after the optics).
        floor_xyz: (h, w, 3) world points of the empty studio's pinhole samples.
    """
    uv = np.asarray(subject.uv, dtype=np.float64).copy()
    uv[:, 1] = 1.0 - uv[:, 1]
    faces_uv = subject.faces_uv
    n_faces = len(faces_uv)
    mesh = Mesh(vertices, faces_uv, uv=uv, texture=subject.texture)
    key = _subject_key(mesh)
    shading = _shading(renderer, scene, mesh, key)
    background = _background_draw(renderer, scene)
    view = renderer.view(camera)
    # contact shadow: ambient occlusion of the floor by the mid-exposure pose
    grid = _occlusion_grid(vertices, faces_uv)
    contact = np.ones(floor_xyz.shape[:2], np.float32)
    on_floor = floor_xyz[..., 2] < 0.02
    if grid is not None:
        occ, x0, y0 = grid
        mx = ((floor_xyz[..., 0] - x0) / 0.01).astype(np.float32)
        my = ((floor_xyz[..., 1] - y0) / 0.01).astype(np.float32)
        o = cv2.remap(occ, mx, my, cv2.INTER_LINEAR, borderMode=cv2.BORDER_CONSTANT,
                      borderValue=0)
        contact = np.where(on_floor, 1.0 - config.contact_strength * o, 1.0).astype(np.float32)
    n_sub = config.blur_subframes
    acc: np.ndarray | None = None
    cov: np.ndarray | None = None
    mid_cov: np.ndarray | None = None
    mid_face: np.ndarray | None = None
    times = [0.0] if n_sub == 1 else \
        [((k + 0.5) / n_sub - 0.5) * config.shutter_fraction for k in range(n_sub)]
    for t in [None] + times:  # None: the mid-exposure pose, for the truth classes
        if t is None:
            v = vertices
        elif t < 0:
            v = vertices + t * (vertices - previous)
        else:
            v = vertices + t * (following - vertices)
        m = mesh if t is None or t == 0.0 else Mesh(v, faces_uv, uv=uv, texture=subject.texture)
        layers = renderer.render_pinhole(camera, [Draw(m, MATERIAL_SUBJECT), background],
                                         shading)
        ids = layers.geometry[..., 1]
        on_subject = ((ids >= 1) & (ids <= n_faces)).astype(np.float32)
        if t is None:
            mid_cov = _box_remap(renderer, view, on_subject)
            mid_face = renderer.resample(layers).face_id
            continue
        rgb = layers.rgb[..., :3] * np.where(on_subject > 0, 1.0, contact)[..., None]
        acc = rgb if acc is None else acc + rgb
        cov = on_subject if cov is None else cov + on_subject
    # times is never empty, and t=None (first) set the mid-exposure layers
    assert acc is not None and cov is not None and mid_cov is not None and mid_face is not None
    linear = renderer.resample_color(view, acc / np.float32(len(times)))
    coverage = np.clip(_box_remap(renderer, view, cov / np.float32(len(times))), 0.0, 1.0)
    linear = linear * _exposure_gain(renderer, camera, scene)
    if scene.lens_blur_sigma_px > 0:
        linear = cv2.GaussianBlur(linear, (0, 0), scene.lens_blur_sigma_px)
    rgb8, _ = sensor_readout(linear, scene, rng)
    # truth classes
    face_label = np.asarray(subject.labels)[np.asarray(subject.faces)[:, 0]]
    fid = np.where((mid_face >= 0) & (mid_face < n_faces), mid_face, 0)
    lab = face_label[fid]
    hit = (mid_face >= 0) & (mid_face < n_faces)
    classes = np.zeros(coverage.shape, np.uint8)
    classes[hit & dark_labels[lab]] |= DARK
    classes[hit & green_labels[lab]] |= GREEN
    lum = linear @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    plate_lum = plate_linear @ np.array([0.2126, 0.7152, 0.0722], np.float32)
    classes[(coverage <= 0) & (lum < config.shadow_ratio * plate_lum)] |= SHADOW
    classes[np.abs(coverage - mid_cov) > 0.1] |= BLUR
    return CaseFrame(rgb=rgb8, coverage=coverage.astype(np.float32), classes=classes)


def _floor_points(renderer: Renderer, camera, scene: StudioSceneConfig) -> np.ndarray:
    """(h, w, 3) world points of the empty studio's pinhole samples (NaN where empty)."""
    layers = renderer.render_pinhole(camera, [_background_draw(renderer, scene)],
                                     _shading(renderer, scene, None, None))
    z = layers.geometry[..., 0]
    h, w = z.shape
    K = layers.view.K
    u, v = np.meshgrid(np.arange(w, dtype=np.float64), np.arange(h, dtype=np.float64))
    x_cam = np.stack([(u - K[0, 2]) / K[0, 0] * z, (v - K[1, 2]) / K[1, 1] * z, z], axis=-1)
    x_world = (x_cam - camera.t_cam_world) @ camera.R_cam_world  # R^T (x - t), row vectors
    x_world[layers.geometry[..., 1] <= 0] = np.nan
    return x_world.astype(np.float32)


def _studio_rig(n_cameras: int, image_size: tuple[int, int], fps: float,
                rng: np.random.Generator):
    from rig.drivers.simulated.studio_rig import StudioRigConfig, make_studio_rig

    return make_studio_rig(StudioRigConfig(n_cameras=n_cameras, image_size=image_size,
                                           frame_rate_hz=fps), rng=rng)


def _noise_rng(seed: int, stream: int, frame: int, camera: int) -> np.random.Generator:
    return np.random.default_rng(np.random.SeedSequence([seed, stream, frame, camera]))


def write_keying_cases(out_dir: str | Path, config: KeyingCasesConfig | None = None, *,
                       seed: int = 0, overwrite: bool = False, progress=None) -> Path:
    """Render a take of the hard cases into ``out_dir`` (layout in the module docstring).

    ``progress``: called with a line of text after each camera (None: silent).
    """
    from rig.sim.subject.motions import make_motion
    from rig.sim.subject.subject import SimSubjectConfig, make_subject

    cfg = config or KeyingCasesConfig()
    ss = np.random.SeedSequence(seed)
    rig_ss, subject_ss, motion_ss, dress_ss = ss.spawn(4)
    rig = _studio_rig(cfg.n_cameras, cfg.image_size, cfg.fps, np.random.default_rng(rig_ss))
    subject = make_subject(SimSubjectConfig(n_vertices=cfg.n_vertices,
                                            texture_size_px=cfg.texture_size_px),
                           rng=np.random.default_rng(subject_ss))
    subject, dark, green = dress_for_keying(subject, np.random.default_rng(dress_ss), cfg)
    motion = make_motion(cfg.motion, subject.skeleton, fps=cfg.fps,
                         rng=np.random.default_rng(motion_ss))
    seq = subject.pose_sequence(motion)
    n_all = seq.vertices_world.shape[0]
    ctx = cfg.context_frames
    if n_all < 3 + 2 * ctx:
        raise ConfigError(f"motion {cfg.motion!r} has {n_all} frames at {cfg.fps} fps: need "
                          f"{3 + 2 * ctx}")
    picks = np.unique(np.linspace(1 + ctx, n_all - 2 - ctx, cfg.n_frames).round().astype(int))
    # every rendered frame with the index of the scored frame whose light it has
    light: dict[int, int] = {}
    for k, f in enumerate(picks):
        for d in range(-ctx, ctx + 1):
            light.setdefault(int(f) + d, k)
    rendered = sorted(light.items())
    split = seq.vertices_world[:, np.asarray(subject.uv_vertex)]  # (F, U, 3)
    w, h = cfg.image_size
    png = [cv2.IMWRITE_PNG_COMPRESSION, 1]
    out_dir = Path(out_dir)
    with atomic_dir(out_dir, overwrite=overwrite) as tmp:
        gt = tmp / "ground_truth"
        with Renderer(w, h, supersample=cfg.supersample) as renderer:
            for ci, cam in enumerate(rig.cameras):
                name = cam.name
                for sub in (name, f"background/{name}", f"ground_truth/masks/{name}",
                            f"ground_truth/coverage/{name}", f"ground_truth/classes/{name}"):
                    (tmp / sub).mkdir(parents=True, exist_ok=True)
                scenes = [keying_cases_scene(cfg.hard_shadow_m, cfg.tape_marks),
                          keying_cases_scene(cfg.soft_shadow_m, cfg.tape_marks)]
                plate = render_empty_studio(renderer, cam, scenes[0],
                                            _noise_rng(seed, 8, 0, ci))
                cv2.imwrite(str(tmp / "background" / name / "000000.png"),
                            cv2.cvtColor(plate.rgb, cv2.COLOR_RGB2BGR), png)
                floor = _floor_points(renderer, cam, scenes[0])
                for f, k in rendered:
                    fr = render_case_frame(renderer, cam, split[f], split[f - 1], split[f + 1],
                                           subject, dark, green, scenes[k % 2], cfg,
                                           plate.linear_rgb, floor,
                                           _noise_rng(seed, 7, int(f), ci))
                    stem = f"{int(f):06d}.png"
                    cv2.imwrite(str(tmp / name / stem), cv2.cvtColor(fr.rgb, cv2.COLOR_RGB2BGR),
                                png)
                    cv2.imwrite(str(gt / "masks" / name / stem), fr.mask.astype(np.uint8) * 255,
                                png)
                    cv2.imwrite(str(gt / "coverage" / name / stem),
                                np.round(fr.coverage * 65535).astype(np.uint16), png)
                    cv2.imwrite(str(gt / "classes" / name / stem), fr.classes, png)
                if progress is not None:
                    progress(f"rendered {name}: {len(rendered)} frames")
        info = {"format": "studio-keying-cases/1", "seed": seed, "config": asdict(cfg),
                "cameras": rig.names, "frames": [int(f) for f in picks],
                "context": sorted({f for f, _ in rendered} - {int(f) for f in picks}),
                "class_bits": CLASS_BITS, "truth": "mask = coverage >= 0.5"}
        (gt / "cases.json").write_text(json.dumps(info, indent=1) + "\n", encoding="utf-8")
    return out_dir


__all__ = ["BLUR", "CLASS_BITS", "CaseFrame", "DARK", "GREEN", "KeyingCasesConfig", "SHADOW",
           "dress_for_keying", "floor_occlusion", "keying_cases_scene", "render_case_frame",
           "write_keying_cases"]
