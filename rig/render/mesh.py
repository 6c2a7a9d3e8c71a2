"""Triangle meshes as the renderers take them, and the sRGB colour encoding.

Conventions: world coordinates in metres; uv texture coordinates follow OBJ/trimesh: u right,
v up, (0, 0) is the bottom-left corner of the texture image. Textures are 8-bit sRGB-encoded,
shading works in linear reflectance (IEC 61966-2-1 converts). Shapes: N vertices, F faces.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from rig.errors import ShapeError, check_shape

_FLOATS_PER_CORNER = 11  # position 3, normal 3, uv 2, colour 3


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
            uv: np.ndarray | None = keys[:, 1:]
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


def srgb_to_linear(x: np.ndarray) -> np.ndarray:
    """sRGB-encoded values in [0, 1] -> linear (IEC 61966-2-1)."""
    x = np.asarray(x, dtype=np.float64)
    return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4)


def linear_to_srgb(x: np.ndarray) -> np.ndarray:
    """Linear values in [0, 1] -> sRGB-encoded (IEC 61966-2-1)."""
    x = np.clip(np.asarray(x, dtype=np.float64), 0.0, 1.0)
    return np.where(x <= 0.0031308, 12.92 * x, 1.055 * x ** (1 / 2.4) - 0.055)


__all__ = ["Mesh", "linear_to_srgb", "srgb_to_linear"]
