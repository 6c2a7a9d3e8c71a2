"""Closing the unseen underside of a skirt or dress at the height of its hem.

A ring of cameras above the hem never sees under it, so the visual hull there is a wedge of
uncarved space reaching down to where the legs become visible. :func:`close_hems` lifts each such
region to its hem's height, measured from the silhouettes (:func:`rim_height`).

Shapes: N vertices, T triangles, R rim vertices, S height samples.
"""

from __future__ import annotations

import numpy as np
from scipy import sparse

from rig.mesh.triangle_mesh import mesh_laplacian


def rim_height(field, rim: np.ndarray, centre: np.ndarray, *, inset_m: float = 0.006,
               above_m: float = 0.015, below_m: float = 0.04, step_m: float = 0.0005
               ) -> float | None:
    """Height of a hem from the silhouettes: where the hull's wall ends below its rim.

    The rim vertices ``rim (R, 3)`` sit on the hull's outer wall at the hem, whose height
    marching cubes rounds to the voxel grid (up to a voxel too high). Along a vertical line
    ``inset_m`` inside the wall (towards ``centre (2,)``), the hull field ``field``
    (:class:`~capture.template.hull.SilhouetteField`) changes sign where the camera facing the
    wall sees past the hem; the crossing, linearly interpolated, is that azimuth's hem height.
    Where a leg stands behind the hem in that camera the crossing lies lower (nothing carves
    below the hem there), so the median over the rim is used. ``None`` if too few crossings.
    """
    h = rim[:, :2] - centre
    h /= np.maximum(np.linalg.norm(h, axis=1, keepdims=True), 1e-9)
    dz = np.arange(above_m, -below_m - 1e-9, -step_m)  # (S,) top down
    pts = np.repeat(rim[:, None, :], len(dz), axis=1)  # (R, S, 3)
    pts[..., :2] -= inset_m * h[:, None, :]
    pts[..., 2] += dz[None, :]
    F = field(pts.reshape(-1, 3)).reshape(len(rim), len(dz))
    inside = F > 0
    first_out = np.argmax(~inside, axis=1)  # (R,) first sample below the wall's end
    ok = inside[:, 0] & (first_out > 0)
    if ok.sum() < max(5, len(rim) // 4):
        return None
    r = np.nonzero(ok)[0]
    j = first_out[r]
    f0, f1 = F[r, j - 1], F[r, j]
    z0, z1 = pts[r, j - 1, 2], pts[r, j, 2]
    return float(np.median(z0 + (z1 - z0) * f0 / (f0 - f1)))


def close_hems(vertices: np.ndarray, faces: np.ndarray, unobserved: np.ndarray,
               normals: np.ndarray, *, min_extent_m: float = 0.15,
               max_normal_z: float = -0.6, field=None) -> tuple[np.ndarray, int]:
    """Close the unseen underside of a skirt or dress by the horizontal plane of its hem.

    A ring of cameras above the hem never sees under it, so the hull there is a wedge of
    uncarved space reaching down to where the legs become visible. Each connected unobserved
    region that faces the floor (mean normal z below ``max_normal_z``) and is wide
    (``min_extent_m`` across in x and y, unlike the underside of an arm) is lifted to the height
    of its outer rim (the observed vertices bordering it on the outside): with the hull's
    ``field``, the silhouettes' hem height there (:func:`rim_height`), else the rim vertices'
    median height (marching cubes rounds it up to a voxel high: 5 mm on the simulated skirt).
    Returns ``(vertices (N, 3), number of vertices lifted)``.
    """
    from scipy.sparse import csgraph

    v = np.asarray(vertices, dtype=np.float64).copy()
    un = np.asarray(unobserved, dtype=bool)
    L = mesh_laplacian(len(v), faces)
    adj = (sparse.diags(L.diagonal()) - L).tocsr()
    sub = adj[un][:, un]
    n_comp, labels = csgraph.connected_components(sub, directed=False)
    idx = np.nonzero(un)[0]
    lifted = 0
    for k in range(n_comp):
        comp = idx[labels == k]
        if len(comp) < 20 or normals[comp, 2].mean() > max_normal_z:
            continue
        ext = v[comp, :2].max(axis=0) - v[comp, :2].min(axis=0)
        if ext.min() < min_extent_m:
            continue
        ring = np.unique(adj[comp].indices)
        ring = ring[~un[ring]]
        if len(ring) == 0:
            continue
        centre = v[comp, :2].mean(axis=0)
        rad = np.linalg.norm(v[ring, :2] - centre, axis=1)
        outer = ring[rad >= np.percentile(rad, 60)]
        z_cap = rim_height(field, v[outer], centre) if field is not None else None
        if z_cap is None:
            z_cap = float(np.median(v[outer, 2]))
        low = comp[v[comp, 2] < z_cap]
        v[low, 2] = z_cap
        lifted += len(low)
    return v, lifted
