"""Accuracy measures of a reconstructed template and the picture of a built subject.

Distances (:func:`surface_distance`, :func:`chamfer`): exact point-to-triangle distances
(Ericson, "Real-Time Collision Detection" 5.1.5) over the ``k`` triangles whose centroids are
nearest to each query point, which is exact whenever the closest triangle is among them (true for
the near-uniform meshes here with ``k = 24``; a test checks it against brute force). The symmetric
Chamfer distance samples both surfaces uniformly by area and reports the distances from each
sample to the other surface.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

from rig.errors import check_shape


def closest_points_on_triangles(p: np.ndarray, a: np.ndarray, b: np.ndarray, c: np.ndarray
                                ) -> np.ndarray:
    """Closest point of triangle (a, b, c) to p; all arguments and the result ``(..., 3)``."""
    ab, ac, ap = b - a, c - a, p - a
    d1, d2 = np.einsum("...i,...i", ab, ap), np.einsum("...i,...i", ac, ap)
    bp = p - b
    d3, d4 = np.einsum("...i,...i", ab, bp), np.einsum("...i,...i", ac, bp)
    cp = p - c
    d5, d6 = np.einsum("...i,...i", ab, cp), np.einsum("...i,...i", ac, cp)
    va = d3 * d6 - d5 * d4
    vb = d5 * d2 - d1 * d6
    vc = d1 * d4 - d3 * d2
    denom = va + vb + vc
    with np.errstate(divide="ignore", invalid="ignore"):
        v = vb / denom
        w = vc / denom
        out = a + ab * v[..., None] + ac * w[..., None]  # inside the face
        # edges (checked before vertices, which override them)
        t_ab = d1 / (d1 - d3)
        e_ab = (vc <= 0) & (d1 >= 0) & (d3 <= 0)
        out = np.where(e_ab[..., None], a + ab * t_ab[..., None], out)
        t_ac = d2 / (d2 - d6)
        e_ac = (vb <= 0) & (d2 >= 0) & (d6 <= 0)
        out = np.where(e_ac[..., None], a + ac * t_ac[..., None], out)
        t_bc = (d4 - d3) / ((d4 - d3) + (d5 - d6))
        e_bc = (va <= 0) & ((d4 - d3) >= 0) & ((d5 - d6) >= 0)
        out = np.where(e_bc[..., None], b + (c - b) * t_bc[..., None], out)
    out = np.where(((d1 <= 0) & (d2 <= 0))[..., None], a, out)
    out = np.where(((d3 >= 0) & (d4 <= d3))[..., None], b, out)
    out = np.where(((d6 >= 0) & (d5 <= d6))[..., None], c, out)
    return out


def closest_points(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, *,
                   k: int = 24, chunk: int = 20000) -> tuple[np.ndarray, np.ndarray]:
    """Closest points ``(P, 3)`` on the mesh to ``points (P, 3)`` and their faces ``(P,)``:
    the closest of the points on the ``k`` triangles with the nearest centroids."""
    points = np.asarray(points, dtype=np.float64)
    check_shape(points, (None, 3), "points")
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]  # (T, 3, 3)
    k = min(k, len(tri))
    tree = cKDTree(tri.mean(axis=1))
    out = np.empty_like(points)
    face = np.empty(len(points), dtype=np.int64)
    for s in range(0, len(points), chunk):
        q = points[s:s + chunk]
        _, idx = tree.query(q, k=k)
        idx = idx.reshape(len(q), k)
        t = tri[idx]  # (n, k, 3, 3)
        cp = closest_points_on_triangles(q[:, None, :], t[..., 0, :], t[..., 1, :], t[..., 2, :])
        best = np.argmin(np.linalg.norm(cp - q[:, None, :], axis=-1), axis=1)
        rows = np.arange(len(q))
        out[s:s + chunk] = cp[rows, best]
        face[s:s + chunk] = idx[rows, best]
    return out, face


def surface_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray, *,
                     k: int = 24, chunk: int = 20000) -> np.ndarray:
    """Distance ``(P,)`` from ``points (P, 3)`` to the triangle mesh, metres (to the closest
    point of :func:`closest_points`)."""
    points = np.asarray(points, dtype=np.float64)
    closest, _ = closest_points(points, vertices, faces, k=k, chunk=chunk)
    return np.linalg.norm(closest - points, axis=-1)


def signed_distance(points: np.ndarray, vertices: np.ndarray, faces: np.ndarray
                    ) -> np.ndarray:
    """Distance ``(P,)`` from ``points (P, 3)`` to a closed, outward-oriented mesh, positive
    outside: the sign is that of the offset along the closest face's normal (reliable where
    the mesh is smooth on the scale of the distance)."""
    cp, face = closest_points(points, vertices, faces)
    v = np.asarray(vertices, dtype=np.float64)
    f = np.asarray(faces)[face]
    n = np.cross(v[f[:, 1]] - v[f[:, 0]], v[f[:, 2]] - v[f[:, 0]])
    rel = np.asarray(points, dtype=np.float64) - cp
    d = np.linalg.norm(rel, axis=1)
    return np.where(np.einsum("ij,ij->i", rel, n) < 0, -d, d)


def sample_surface(vertices: np.ndarray, faces: np.ndarray, n: int,
                   rng: np.random.Generator) -> np.ndarray:
    """``n`` points ``(n, 3)`` uniformly distributed over the surface area."""
    tri = np.asarray(vertices, dtype=np.float64)[np.asarray(faces)]
    area = 0.5 * np.linalg.norm(np.cross(tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]), axis=1)
    face = rng.choice(len(tri), size=n, p=area / area.sum())
    r1, r2 = rng.random(n), rng.random(n)
    s = np.sqrt(r1)
    u, v = 1.0 - s, s * (1.0 - r2)
    w = s * r2
    t = tri[face]
    return u[:, None] * t[:, 0] + v[:, None] * t[:, 1] + w[:, None] * t[:, 2]


@dataclass(frozen=True)
class ChamferStats:
    """Symmetric Chamfer distance between a reconstruction and the truth, millimetres."""

    mean_mm: float
    """Mean over the samples of both surfaces."""
    p95_mm: float
    """95th percentile over the samples of both surfaces."""
    max_mm: float
    to_truth_mean_mm: float
    """Reconstruction samples to the true surface (accuracy)."""
    from_truth_mean_mm: float
    """True-surface samples to the reconstruction (completeness)."""

    def __str__(self) -> str:
        return (f"Chamfer {self.mean_mm:.2f} mm mean, {self.p95_mm:.2f} mm p95, "
                f"{self.max_mm:.1f} mm max (accuracy {self.to_truth_mean_mm:.2f}, completeness "
                f"{self.from_truth_mean_mm:.2f})")


def chamfer(vertices: np.ndarray, faces: np.ndarray, true_vertices: np.ndarray,
            true_faces: np.ndarray, *, n_samples: int = 50000,
            rng: np.random.Generator) -> ChamferStats:
    """Symmetric Chamfer statistics of a mesh against the true mesh (``n_samples`` per side)."""
    a = surface_distance(sample_surface(vertices, faces, n_samples, rng), true_vertices,
                         true_faces)
    b = surface_distance(sample_surface(true_vertices, true_faces, n_samples, rng), vertices,
                         faces)
    both = np.concatenate([a, b]) * 1000.0
    return ChamferStats(float(both.mean()), float(np.percentile(both, 95)), float(both.max()),
                        float(a.mean() * 1000.0), float(b.mean() * 1000.0))


# ----------------------------------------------------------------------------------------------
# the report picture
def _view_camera(eye: np.ndarray, target: np.ndarray, size: tuple[int, int], fov_deg: float):
    from rig.camera import Camera
    from rig.geometry.rotations import look_at

    w, h = size
    f = 0.5 * h / np.tan(np.radians(fov_deg) / 2.0)
    R = look_at(eye, target)
    K = np.array([[f, 0.0, (w - 1) / 2.0], [0.0, f, (h - 1) / 2.0], [0.0, 0.0, 1.0]])
    return Camera(name="report", image_size=size, K=K, R_cam_world=R, t_cam_world=-R @ eye)


def joint_colors(n: int) -> np.ndarray:
    """``(n, 3)`` distinct colours in [0, 1] (matplotlib's tab20 then hsv)."""
    import matplotlib

    base = matplotlib.colormaps["tab20"](np.linspace(0, 1, 20))[:, :3]
    extra = matplotlib.colormaps["hsv"](np.linspace(0, 1, max(n - 20, 1), endpoint=False))[:, :3]
    return np.concatenate([base, extra])[:n]


def render_report(subject, vertex_colors: np.ndarray, *, size: tuple[int, int] = (480, 640)
                  ) -> np.ndarray:
    """``(H, W, 3)`` uint8 picture: colour, skeleton, skinning and graph from front and back."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.collections import LineCollection

    from rig.geometry.projection import project
    from rig.render import Renderer

    v, f = subject.vertices, subject.faces
    lo, hi = v.min(axis=0), v.max(axis=0)
    centre = 0.5 * (lo + hi)
    dist = 1.25 * max(hi[2] - lo[2], hi[0] - lo[0]) / (2 * np.tan(np.radians(20)))
    cams = [_view_camera(centre + np.array([0.0, -dist, 0.15 * dist]), centre, size, 40.0),
            _view_camera(centre + np.array([0.35 * dist, dist, 0.15 * dist]), centre, size,
                         40.0)]
    W = np.asarray(subject.skin_weights, dtype=np.float64)
    skin_col = W @ joint_colors(W.shape[1])
    sk = subject.skeleton
    P = sk.rest_joint_positions()
    fig, axes = plt.subplots(2, 3, figsize=(3 * size[0] / 100, 2 * size[1] / 100), dpi=100)
    with Renderer(*size) as renderer:
        for row, cam in enumerate(cams):
            colour = renderer.render_mesh(cam, v, f, vertex_colors=vertex_colors)
            skin = renderer.render_mesh(cam, v, f, vertex_colors=skin_col)
            imgs = [colour.rgb, skin.rgb, 0.35 + 0.4 * colour.mask[..., None] * np.ones(3)]
            titles = ["template (photo colours) + skeleton", "skinning weights (colour per "
                      "joint)", f"embedded graph ({subject.graph.n_nodes} nodes)"]
            for col, (img, title) in enumerate(zip(imgs, titles, strict=True)):
                ax = axes[row, col]
                ax.imshow(np.clip(img, 0, 1) ** (1 / 2.2) if col < 2 else np.clip(img, 0, 1))
                ax.set_axis_off()
                if row == 0:
                    ax.set_title(title, fontsize=9)
            uvj = project(P, cam)
            for j, parent in enumerate(sk.parents):
                if parent >= 0:
                    axes[row, 0].plot(*uvj[[parent, j]].T, "-", color="yellow", lw=1.5)
            axes[row, 0].plot(*uvj.T, "o", color="red", ms=3)
            g = subject.graph
            uvn = project(g.nodes, cam)
            # one collection for all edges (a plot call per edge took seconds)
            axes[row, 2].add_collection(LineCollection(uvn[np.asarray(g.edges)],
                                                       colors="tab:blue", linewidths=0.4))
            axes[row, 2].plot(*uvn.T, ".", color="tab:red", ms=1.5)
    fig.tight_layout()
    fig.canvas.draw()
    out = np.asarray(fig.canvas.buffer_rgba())[..., :3].copy()  # type: ignore[attr-defined]  # Agg
    plt.close(fig)
    return out


def write_report(folder, subject, vertex_colors: np.ndarray, build) -> None:
    """``report.png`` and ``report.html`` (the picture and the build figures) in ``folder``."""
    import html
    from pathlib import Path

    import cv2

    from rig.fileio import atomic_path, atomic_write_text

    folder = Path(folder)
    img = render_report(subject, vertex_colors)
    with atomic_path(folder / "report.png") as tmp:
        cv2.imwrite(str(tmp), cv2.cvtColor(img, cv2.COLOR_RGB2BGR))
    rows = "".join(f"<tr><td>{html.escape(str(k))}</td><td>{html.escape(str(v))}</td></tr>"
                   for k, v in vars(build).items())
    atomic_write_text(folder / "report.html", (
        "<!doctype html><html><head><meta charset='utf-8'><title>subject report</title></head>"
        f"<body><h1>{html.escape(subject.name)}</h1><img src='report.png' alt='report'>"
        f"<table border='1' cellpadding='3'>{rows}</table></body></html>\n"))
