"""UV atlas and a procedural texture with enough detail for SIFT matching.

Each texel of a UV triangle is mapped back to its rest-pose surface point, and a solid (3D)
pattern chosen by the clothing label is evaluated there: multi-octave value noise everywhere,
plus pores and freckles on skin, eyes/brows/lips on the face, strands in the hair, stripes on the
shirt, plaid on the skirt, twill on pants, soles on shoes. Solid patterns are continuous across
UV seams. The subject stands in front of a green screen, so no texel has green as its dominant
channel (G <= max(R, B) everywhere).

UV convention: ``uv`` in [0, 1]^2; u runs along image columns, v along image rows from the FIRST
row; the centre of pixel (col, row) is at ``((col + 0.5) / W, (row + 0.5) / H)``.
"""

from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import xatlas
from scipy import ndimage

from rig.sim.subject.body import LABEL_NAMES


# ----------------------------------------------------------------------------------------------
# UV atlas
@dataclass(frozen=True)
class UVAtlas:
    """Per-corner texture coordinates, OBJ style."""

    uv: np.ndarray
    """(U, 2) float64 texture coordinates (convention in the module docstring)."""
    faces_uv: np.ndarray
    """(F, 3) int64 indices into ``uv`` for each corner of each mesh face."""
    uv_vertex: np.ndarray
    """(U,) int64 mesh vertex of each uv entry (seams split a vertex into several)."""


def uv_unwrap(vertices: np.ndarray, faces: np.ndarray) -> UVAtlas:
    """Unwrap the mesh with xatlas (deterministic: no random packing state is exposed).

    Charts are capped at 0.05 m^2 and one relaxation pass, which keeps xatlas at about a second
    for 14 k faces; padding leaves room for bilinear sampling at a 1024 px or larger texture.
    """
    atlas = xatlas.Atlas()
    atlas.add_mesh(np.ascontiguousarray(vertices, dtype=np.float32),
                   np.ascontiguousarray(faces, dtype=np.uint32))
    chart = xatlas.ChartOptions()
    chart.max_chart_area = 0.05
    chart.max_iterations = 0
    pack = xatlas.PackOptions()
    pack.resolution = 1024
    pack.padding = 2
    pack.bilinear = True
    atlas.generate(chart, pack)
    vmap, idx, uv = atlas[0]
    return UVAtlas(uv.astype(np.float64), idx.astype(np.int64), vmap.astype(np.int64))


# ----------------------------------------------------------------------------------------------
# solid noise
class SolidNoise:
    """Seeded 3D value noise with smooth (quintic) interpolation.

    Lattice values come from a spatial hash of the integer cell into a table of 2^16 random
    values: one table read per cell corner and no visible period (a tiled lattice would repeat
    texture features, which SIFT matching must not see).
    """

    _TABLE_BITS = 16

    def __init__(self, rng: np.random.Generator) -> None:
        self.values = rng.uniform(-1.0, 1.0, 1 << self._TABLE_BITS).astype(np.float32)
        self.offset = rng.uniform(0.0, 1000.0, 3)

    def value(self, p: np.ndarray) -> np.ndarray:
        """Noise in [-1, 1] at points ``p`` (P, 3) in lattice units."""
        p = np.asarray(p, dtype=np.float64) + self.offset
        i = np.floor(p)
        f = (p - i).astype(np.float32)
        w1 = f * f * f * (f * (f * 6.0 - 15.0) + 10.0)  # (P, 3) weight of the upper corner
        w0 = 1.0 - w1
        i = i.astype(np.int64)
        primes = (73856093, 19349663, 83492791)
        h = [[(i[:, k] + c) * primes[k] for c in (0, 1)] for k in range(3)]
        mask = (1 << self._TABLE_BITS) - 1
        out = np.zeros(len(p), dtype=np.float32)
        for dx in (0, 1):
            wx = w1[:, 0] if dx else w0[:, 0]
            for dy in (0, 1):
                hxy = h[0][dx] ^ h[1][dy]
                wxy = wx * (w1[:, 1] if dy else w0[:, 1])
                for dz in (0, 1):
                    cell = ((hxy ^ h[2][dz]) >> 7) & mask
                    out += wxy * (w1[:, 2] if dz else w0[:, 2]) * self.values[cell]
        return out

    def fbm(self, p: np.ndarray, frequency: float, octaves: int, gain: float = 0.5) -> np.ndarray:
        """Fractal sum of ``octaves`` octaves from ``frequency`` (cycles per metre), ~[-1, 1]."""
        total = np.zeros(len(p), dtype=np.float32)
        amp, norm = 1.0, 0.0
        for k in range(octaves):
            # shift each octave so that lattice cells never line up across octaves
            total += amp * self.value(p * (frequency * 2.0**k) + 17.31 * k)
            norm += amp
            amp *= gain
        return total / norm


# ----------------------------------------------------------------------------------------------
# colours (RGB in [0, 1]); none has green as its dominant channel
_SKIN_TONES = np.array([[0.93, 0.78, 0.68], [0.85, 0.66, 0.52], [0.72, 0.52, 0.38],
                        [0.55, 0.38, 0.27], [0.38, 0.25, 0.18]])
_HAIR = np.array([[0.08, 0.06, 0.05], [0.25, 0.15, 0.08], [0.45, 0.22, 0.10], [0.75, 0.60, 0.35],
                  [0.50, 0.45, 0.45]])
_CLOTH = np.array([[0.80, 0.12, 0.15], [0.12, 0.25, 0.70], [0.50, 0.20, 0.60], [0.95, 0.75, 0.15],
                   [0.92, 0.90, 0.88], [0.15, 0.15, 0.18], [0.95, 0.45, 0.10], [0.85, 0.40, 0.60],
                   [0.10, 0.12, 0.35], [0.45, 0.10, 0.15], [0.55, 0.35, 0.20]])
_DENIM = np.array([[0.15, 0.22, 0.42], [0.10, 0.12, 0.20], [0.30, 0.30, 0.32], [0.40, 0.30, 0.22]])
_SHOES = np.array([[0.10, 0.10, 0.10], [0.90, 0.90, 0.92], [0.35, 0.18, 0.10], [0.55, 0.10, 0.12]])


def _pick(rng: np.random.Generator, palette: np.ndarray, n: int = 1) -> np.ndarray:
    return palette[rng.choice(len(palette), size=n, replace=False)]


def _degreen(rgb: np.ndarray) -> np.ndarray:
    """Clamp G to max(R, B): no colour the chroma keyer could mistake for the screen."""
    rgb[..., 1] = np.minimum(rgb[..., 1], np.maximum(rgb[..., 0], rgb[..., 2]))
    return rgb


@dataclass(frozen=True)
class TextureStyle:
    """The colours and patterns of one subject, drawn once from the rng."""

    skin: np.ndarray
    hair: np.ndarray
    shirt: np.ndarray
    """(2, 3) base and stripe colours."""
    skirt: np.ndarray
    """(3, 3) base and two plaid line colours."""
    pants: np.ndarray
    shoes: np.ndarray
    stripe_period_m: float
    plaid_repeats: int
    """Plaid repeats around the skirt (an integer: seamless around the axis)."""


def _away_from(palette: np.ndarray, colour: np.ndarray, min_distance: float = 0.3) -> np.ndarray:
    """The palette entries at least ``min_distance`` (RGB, [0, 1]) from ``colour``."""
    keep = np.linalg.norm(palette - colour, axis=1) >= min_distance
    return palette[keep] if keep.sum() >= 1 else palette


def draw_style(rng: np.random.Generator) -> TextureStyle:
    """Colours and pattern sizes; garments never take a colour close to the skin tone."""
    skin = _pick(rng, _SKIN_TONES)[0]
    cloth = _pick(rng, _away_from(_CLOTH, skin), 5)
    return TextureStyle(skin=skin, hair=_pick(rng, _HAIR)[0],
                        shirt=cloth[:2], skirt=cloth[2:5],
                        pants=_pick(rng, _away_from(_DENIM, skin, 0.2))[0],
                        shoes=_pick(rng, _away_from(_SHOES, skin))[0],
                        stripe_period_m=float(rng.uniform(0.025, 0.05)),
                        plaid_repeats=int(rng.integers(10, 18)))


def _shade(rgb: np.ndarray, s: np.ndarray) -> np.ndarray:
    return rgb * np.clip(s, 0.0, 2.0)[:, None]


def surface_colors(points: np.ndarray, labels: np.ndarray, style: TextureStyle,
                   noise: SolidNoise, face_landmarks: dict[str, np.ndarray],
                   degreen: bool = True) -> np.ndarray:
    """RGB in [0, 1] (P, 3) of rest-pose surface points (P, 3) with labels (P,).

    ``face_landmarks``: rest positions of 'Nose', 'REye', 'LEye' (3,) for the face pattern.
    ``degreen``: clamp green to ``max(R, B)`` (False keeps green-tinted style colours: the
    keying hard cases of :mod:`rig.sim.keying_cases`).
    """
    out = np.zeros((len(points), 3), dtype=np.float32)
    # one fractal detail layer (3 cm down to 2 mm features) shared by every material
    detail = 1.0 + 0.3 * noise.fbm(points, 30.0, 5, gain=0.65)
    for k, name in enumerate(LABEL_NAMES):
        sel = np.flatnonzero(labels == k)
        if sel.size == 0:
            continue
        p, d = points[sel], detail[sel]
        x, y, z = p[:, 0], p[:, 1], p[:, 2]
        if name in ("skin", "face"):
            c = _shade(np.broadcast_to(style.skin, (len(p), 3)), d)
            freckle = noise.fbm(p + 7.0, 300.0, 2) > 0.5
            c[freckle] *= 0.8
            if name == "face":
                c = _face(p, c, style, face_landmarks)
        elif name == "hair":
            strands = noise.fbm(np.stack([x * 30.0, y * 30.0, z * 2.0], axis=1), 8.0, 3)
            c = _shade(np.broadcast_to(style.hair, (len(p), 3)), d * (1.0 + 0.5 * strands))
            c += 0.08 * (strands > 0.3)[:, None]
        elif name == "shirt":
            warp = 0.01 * noise.fbm(p + 11.0, 8.0, 1)
            stripe = np.sin(2.0 * np.pi * (z + warp) / style.stripe_period_m) > 0.3
            c = np.where(stripe[:, None], style.shirt[1], style.shirt[0])
            dots = noise.fbm(p + 5.0, 90.0, 1) > 0.5
            c = _shade(c, d)
            c[dots] = 0.5 * c[dots] + 0.5
        elif name == "skirt":
            ang = np.arctan2(y, x) / (2.0 * np.pi) * style.plaid_repeats  # repeats around
            rz = z / 0.09
            band1 = np.abs((ang % 1.0) - 0.5) < 0.08
            band2 = (np.abs((rz % 1.0) - 0.5) < 0.1)
            fine = (np.abs(((ang * 3.0) % 1.0) - 0.5) < 0.05) | (np.abs(((rz * 3.0) % 1.0) - 0.5)
                                                                 < 0.05)
            c = np.broadcast_to(style.skirt[0], (len(p), 3)).copy()
            c[fine] = 0.7 * c[fine] + 0.3 * style.skirt[2]
            c[band1 | band2] = style.skirt[1]
            c[band1 & band2] = 0.5 * (style.skirt[1] + style.skirt[2])
            c = _shade(c, d)
        elif name == "pants":
            twill = 0.5 + 0.5 * np.sin(2.0 * np.pi * (z + 0.5 * (x + y)) / 0.004)
            c = _shade(np.broadcast_to(style.pants, (len(p), 3)), d * (0.9 + 0.2 * twill))
        else:  # shoes
            c = _shade(np.broadcast_to(style.shoes, (len(p), 3)), d)
            sole = z < 0.02
            c[sole] = 0.88 if style.shoes.mean() < 0.5 else 0.12  # a contrasting sole
            c[noise.fbm(p + 2.0, 120.0, 1) > 0.55] *= 0.6
        out[sel] = c
    out = np.clip(out, 0.0, 1.0)
    return _degreen(out) if degreen else out


def _face(p: np.ndarray, c: np.ndarray, style: TextureStyle,
          lm: dict[str, np.ndarray]) -> np.ndarray:
    """Eyes, brows, lips and a blush on the skin colour ``c`` (P, 3) of face points ``p``."""
    for eye in ("REye", "LEye"):
        e = lm[eye]
        d = np.linalg.norm((p - e) * (1.0, 1.0, 1.6), axis=1)
        c[d < 0.016] = (0.95, 0.93, 0.92)
        c[d < 0.008] = 0.4 * style.hair + 0.05
        c[d < 0.004] = (0.03, 0.03, 0.03)
        brow = np.linalg.norm((p - (e + (0.0, 0.0, 0.022))) * (1.0, 1.0, 5.0), axis=1) < 0.02
        c[brow] = 0.7 * style.hair
    # the lips: measured in the x-z plane of the front of the face, below the nose
    front = p[:, 1] < lm["Nose"][1] + 0.06
    mouth = lm["Nose"] + (0.0, 0.0, -0.04)
    lips = front & (np.linalg.norm((p - mouth)[:, [0, 2]] * (0.55, 2.2), axis=1) < 0.013)
    c[lips] = (0.70, 0.25, 0.28)
    for eye in ("REye", "LEye"):
        cheek = lm[eye] + (0.0, 0.0, -0.035)
        blush = np.exp(-0.5 * (np.linalg.norm(p - cheek, axis=1) / 0.015) ** 2)
        c = c * (1.0 - 0.2 * blush[:, None]) + 0.2 * blush[:, None] * np.array((0.9, 0.4, 0.4))
    return c


# ----------------------------------------------------------------------------------------------
# baking
def bake_texture(vertices: np.ndarray, faces: np.ndarray, labels: np.ndarray, atlas: UVAtlas,
                 size_px: int, style: TextureStyle, noise: SolidNoise,
                 face_landmarks: dict[str, np.ndarray], degreen: bool = True) -> np.ndarray:
    """Texture image (size_px, size_px, 3) uint8 RGB: every UV triangle rasterised, each texel
    coloured at its rest-pose surface point; texels outside every chart take the colour of the
    nearest chart texel (so bilinear/mip-mapped sampling never reads black). ``degreen``: as
    in :func:`surface_colors`."""
    W = H = int(size_px)
    corners = atlas.uv[atlas.faces_uv] * (W, H) - 0.5  # (F, 3, 2) pixel coordinates
    ids = np.zeros((H, W), dtype=np.int32)
    fixed = np.round(corners * 16.0).astype(np.int32)  # 4 fractional bits
    for f in range(len(faces)):
        cv2.fillConvexPoly(ids, fixed[f], f + 1, lineType=cv2.LINE_8, shift=4)
    rows, cols = np.nonzero(ids)
    fid = ids[rows, cols] - 1
    # barycentric coordinates of the texel centres
    a, b, c = corners[fid, 0], corners[fid, 1], corners[fid, 2]
    q = np.stack([cols, rows], axis=1).astype(np.float64)
    v0, v1, v2 = b - a, c - a, q - a
    den = v0[:, 0] * v1[:, 1] - v1[:, 0] * v0[:, 1]
    den = np.where(np.abs(den) < 1e-12, 1e-12, den)
    l1 = np.clip((v2[:, 0] * v1[:, 1] - v1[:, 0] * v2[:, 1]) / den, 0.0, 1.0)
    l2 = np.clip((v0[:, 0] * v2[:, 1] - v2[:, 0] * v0[:, 1]) / den, 0.0, 1.0)
    l1, l2 = l1 / np.maximum(1.0, l1 + l2), l2 / np.maximum(1.0, l1 + l2)
    bary = np.stack([1.0 - l1 - l2, l1, l2], axis=1)  # (P, 3)
    tri = faces[fid]  # (P, 3)
    points = np.einsum("pk,pkc->pc", bary, vertices[tri])
    lab = labels[tri[np.arange(len(tri)), np.argmax(bary, axis=1)]]
    rgb = surface_colors(points, lab, style, noise, face_landmarks, degreen)
    image = np.zeros((H, W, 3), dtype=np.float32)
    image[rows, cols] = rgb
    # fill the gaps between charts with the nearest chart texel
    _, (nr, nc) = ndimage.distance_transform_edt(ids == 0, return_indices=True)
    image = image[nr, nc]
    return np.round(image * 255.0).astype(np.uint8)


def sample_texture(image: np.ndarray, uv: np.ndarray) -> np.ndarray:
    """Bilinear sample (P, 3) uint8 of ``image`` (H, W, 3) at ``uv`` (P, 2)."""
    H, W = image.shape[:2]
    px = (uv * (W, H) - 0.5).astype(np.float32)
    out = cv2.remap(image, px[:, 0].reshape(-1, 1), px[:, 1].reshape(-1, 1), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_REPLICATE)
    return out.reshape(-1, 3)
