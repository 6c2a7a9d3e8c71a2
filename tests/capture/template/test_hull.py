"""Visual hull: closedness, accuracy against the truth, sub-voxel field, input checks."""

from __future__ import annotations

import numpy as np
import pytest

from capture.template.hull import (
    HullConfig,
    check_silhouettes,
    visual_hull,
)
from capture.template.reconstruct import load_photo_set
from capture.template.report import chamfer, surface_distance
from rig.errors import StudioError
from rig.formats.studio import read_calibration
from rig.formats.subject import read_subject
from rig.geometry.distance_crops import signed_distance
from rig.mesh.triangle_mesh import closedness

# the hull is an outer bound: near the truth where silhouettes touch, far in concavities, under
# the skirt and across horizontal arms (8 ring cameras); the median measures the first kind
MAX_HULL_MEDIAN_MM = 3.0
MAX_INSIDE_MM = 4.0
"""The hull contains the truth up to mask quantisation (one 3.5 mm pixel at 512 px)."""


@pytest.fixture(scope="module")
def photos(tpose_small):
    rig = read_calibration(tpose_small / "ground_truth" / "calibration.yaml")
    return load_photo_set(tpose_small, rig, tpose_small / "ground_truth" / "masks")


@pytest.fixture(scope="module")
def hull(photos):
    return visual_hull(photos.cameras, photos.masks, HullConfig(voxel_m=0.01))


def test_signed_distance_edge_half_way_and_open_at_the_frame():
    """The hull's distance image: the edge half-way between pixel centres, and a silhouette
    cut by the image's edge not closed there (the subject goes on beyond the frame)."""
    m = np.zeros((9, 9), bool)
    m[:, 4:] = True
    d = -signed_distance(m, border="unknown")
    np.testing.assert_allclose(d[4], [-3.5, -2.5, -1.5, -0.5, 0.5, 1.5, 2.5, 3.5, 4.5])
    np.testing.assert_allclose(-signed_distance(m)[4, 8], 0.5)  # closed at the frame
    assert np.all(signed_distance(np.ones((4, 4), bool), border="unknown") == -np.inf)
    assert np.all(signed_distance(np.zeros((4, 4), bool), border="unknown") == np.inf)


def test_hull_closed_and_oriented(hull):
    report = closedness(hull.faces)
    assert report.is_closed and report.n_components == 1
    a, b, c = (hull.vertices[hull.faces[:, i]] for i in range(3))
    assert np.einsum("ij,ij->i", a, np.cross(b, c)).sum() > 0  # outward normals: volume > 0


def test_hull_accuracy_and_containment(hull, tpose_small):
    truth = read_subject(tpose_small / "ground_truth" / "subject", skeleton_as="dict")
    d = 1000 * surface_distance(truth.vertices, hull.vertices, hull.faces)
    assert np.median(d) < MAX_HULL_MEDIAN_MM
    # every true vertex is inside (or on) the hull: its winding number is 1
    from capture.template.character import winding_numbers

    sample = truth.vertices[::40]
    wn = winding_numbers(hull.vertices, hull.faces, sample)
    outside = sample[wn < 0.5]
    if len(outside):
        assert 1000 * surface_distance(outside, hull.vertices, hull.faces).max() < MAX_INSIDE_MM
    stats = chamfer(hull.vertices, hull.faces, truth.vertices, truth.faces, n_samples=5000,
                    rng=np.random.default_rng(1))
    assert stats.mean_mm < 8.0


def test_reprojection_matches_masks(photos, hull):
    checks = check_silhouettes(photos.cameras, photos.masks, hull.vertices, hull.faces)
    assert all(c.iou > 0.9 for c in checks), checks
    assert all(c.border_px == 0 for c in checks)


def test_disjoint_masks_have_no_hull(photos):
    masks = [np.zeros_like(m) for m in photos.masks]
    masks[0][:10, :10] = True
    with pytest.raises(StudioError, match="no common volume"):
        visual_hull(photos.cameras, masks, HullConfig(voxel_m=0.04))
