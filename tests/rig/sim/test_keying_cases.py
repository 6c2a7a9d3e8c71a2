"""The keying hard cases of the simulator (rig.sim.keying_cases): the coverage truth against the
renderer's own point-sampled mask, the contact-shadow occlusion against the analytic form
factor, the classes where they must be, the same bytes from the same seed, bad configs."""

from __future__ import annotations

import json
from dataclasses import replace

import cv2
import numpy as np
import pytest

from rig.errors import ConfigError
from rig.render import Mesh, Renderer
from rig.sim.keying_cases import (
    BLUR,
    DARK,
    GREEN,
    SHADOW,
    KeyingCasesConfig,
    _floor_points,
    _studio_rig,
    dress_for_keying,
    floor_occlusion,
    keying_cases_scene,
    render_case_frame,
    write_keying_cases,
)
from rig.sim.studio_scene import render_empty_studio, render_studio_frame
from rig.sim.subject.motions import make_motion
from rig.sim.subject.subject import SimSubjectConfig, make_subject

SMALL = KeyingCasesConfig(n_cameras=2, n_frames=2, image_size=(192, 192), blur_subframes=3,
                          n_vertices=2000, texture_size_px=256)


def _box_mesh(half_m: float, z0: float, z1: float, n: int) -> tuple[np.ndarray, np.ndarray]:
    """A closed axis-aligned box [-half, half]^2 x [z0, z1], its top and bottom split into
    n x n quads (outward normals), thin sides of one quad each."""
    g = np.linspace(-half_m, half_m, n + 1)
    verts, faces = [], []

    def grid(z: float, up: bool) -> None:
        base = len(verts)
        for y in g:
            for x in g:
                verts.append((x, y, z))
        for i in range(n):
            for j in range(n):
                a, b = base + i * (n + 1) + j, base + i * (n + 1) + j + 1
                c, d = a + n + 1, b + n + 1
                faces.extend([(a, b, d), (a, d, c)] if up else [(a, d, b), (a, c, d)])

    grid(z1, True)
    grid(z0, False)
    return np.asarray(verts, float), np.asarray(faces, np.int64)


def test_floor_occlusion_is_the_form_factor() -> None:
    """Under a thin closed plate the occlusion is the form factor of a parallel square seen
    from a point below its centre: four corner rectangles of F = (1/2pi)(X/sqrt(1+X^2)
    atan(Y/sqrt(1+X^2)) + Y/sqrt(1+Y^2) atan(X/sqrt(1+Y^2))), X = Y = half / height."""
    half, h = 0.1, 0.1
    verts, faces = _box_mesh(half, h - 0.002, h, 40)
    occ = floor_occlusion(verts, faces, np.array([[0.0, 0.0], [1.5, 0.0]]))
    X = half / h
    corner = (X / np.sqrt(1 + X * X) * np.arctan(X / np.sqrt(1 + X * X))) / np.pi
    # the vertex patches discretise the plate: 2 % of the form factor
    np.testing.assert_allclose(occ[0], 4 * corner, rtol=0.02)
    assert occ[1] < 0.01 * occ[0]


@pytest.fixture(scope="module")
def scene_parts():
    rng = np.random.default_rng(5)
    rig = _studio_rig(2, SMALL.image_size, SMALL.fps, rng)
    subject = make_subject(SimSubjectConfig(n_vertices=2000, texture_size_px=256), rng=rng)
    dressed, dark, green = dress_for_keying(subject, rng, SMALL)
    seq = dressed.pose_sequence(make_motion("dance", dressed.skeleton, fps=SMALL.fps, rng=rng))
    split = seq.vertices_world[:, np.asarray(dressed.uv_vertex)]
    return rig.cameras[0], dressed, dark, green, split


def test_coverage_is_the_renderers_mask_without_supersampling(scene_parts) -> None:
    """One sample per pixel and no motion: the 50 % edge is the renderer's own truth (the ray
    through the pixel centre hits the subject; the renderer takes the nearest pinhole sample,
    the coverage reads the lens map bilinearly, as the colour does: they may differ at a
    corner of the outline); with 3 x 3 samples the 50 % edge stays within a pixel of it and
    the area agrees to a fraction of the outline's length."""
    cam, subject, dark, green, split = scene_parts
    cfg = replace(SMALL, supersample=1, blur_subframes=1)
    scene = keying_cases_scene(cfg.hard_shadow_m)
    f = 40
    uv = np.asarray(subject.uv, float).copy()
    uv[:, 1] = 1.0 - uv[:, 1]
    masks = {}
    for ss in (1, 3):
        with Renderer(*cfg.image_size, supersample=ss) as renderer:
            plate = render_empty_studio(renderer, cam, scene, np.random.default_rng(0))
            floor = _floor_points(renderer, cam, scene)
            fr = render_case_frame(renderer, cam, split[f], split[f - 1], split[f + 1],
                                   subject, dark, green, scene, replace(cfg, supersample=ss),
                                   plate.linear_rgb, floor, np.random.default_rng(1))
            if ss == 1:
                ref = render_studio_frame(renderer, cam, Mesh(split[f], subject.faces_uv, uv=uv,
                                                              texture=subject.texture),
                                          scene, np.random.default_rng(1))
                ref_mask = ref.mask
        masks[ss] = fr.mask
    assert ref_mask.sum() > 500
    k = np.ones((3, 3), np.uint8)
    near = cv2.dilate(ref_mask.astype(np.uint8), k).astype(bool) \
        & ~cv2.erode(ref_mask.astype(np.uint8), k).astype(bool)
    outline = near.sum() / 2
    assert not np.any((masks[1] != ref_mask) & ~near)
    assert np.count_nonzero(masks[1] != ref_mask) < 0.05 * outline
    assert not np.any((masks[3] != ref_mask) & ~near)
    assert abs(int(masks[3].sum()) - int(ref_mask.sum())) < 0.5 * outline


@pytest.fixture(scope="module")
def take(tmp_path_factory):
    return write_keying_cases(tmp_path_factory.mktemp("cases") / "take", SMALL, seed=4)


def _read(path, flags=cv2.IMREAD_UNCHANGED):
    img = cv2.imread(str(path), flags)
    assert img is not None, path
    return img


def test_take_layout_and_classes(take) -> None:
    info = json.loads((take / "ground_truth" / "cases.json").read_text())
    assert info["seed"] == 4 and len(info["frames"]) == SMALL.n_frames
    counts = dict.fromkeys((DARK, GREEN, SHADOW, BLUR), 0)
    for cam in info["cameras"]:
        assert (take / "background" / cam / "000000.png").is_file()
        for f in info["frames"]:
            stem = f"{f:06d}.png"
            rgb = _read(take / cam / stem)
            cov = _read(take / "ground_truth" / "coverage" / cam / stem) / 65535.0
            mask = _read(take / "ground_truth" / "masks" / cam / stem) > 127
            cls = _read(take / "ground_truth" / "classes" / cam / stem)
            assert rgb.shape == (*SMALL.image_size[::-1], 3)
            # the 16-bit coverage rounds; the mask was cut from the float coverage
            assert np.all(mask[cov > 0.5 + 1e-4]) and not np.any(mask[cov < 0.5 - 1e-4])
            assert not np.any((cls & (DARK | GREEN)) & (cov == 0))
            assert not np.any((cls & SHADOW) & (cov > 0))
            for bit in counts:
                counts[bit] += int(np.count_nonzero(cls & bit))
    assert all(n > 20 for n in counts.values()), counts


def test_same_seed_same_bytes(take, tmp_path) -> None:
    again = write_keying_cases(tmp_path / "again", SMALL, seed=4)
    files = sorted(p.relative_to(take) for p in take.rglob("*.png"))
    assert files == sorted(p.relative_to(again) for p in again.rglob("*.png"))
    for rel in files:
        assert (take / rel).read_bytes() == (again / rel).read_bytes(), rel


def test_bad_config() -> None:
    with pytest.raises(ConfigError):
        KeyingCasesConfig(supersample=2)
    with pytest.raises(ConfigError):
        KeyingCasesConfig(contact_strength=1.5)
    with pytest.raises(ConfigError):
        KeyingCasesConfig(n_frames=0)


def test_context_frames_are_the_neighbours(tmp_path) -> None:
    """``context_frames=1`` renders each scored frame's neighbours too, consecutive frames of
    the same motion with their truth, listed apart from the scored frames."""
    cfg = replace(SMALL, n_cameras=2, n_frames=1, context_frames=1)
    take = write_keying_cases(tmp_path / "ctx", cfg, seed=4)
    info = json.loads((take / "ground_truth" / "cases.json").read_text())
    (f,) = info["frames"]
    assert info["context"] == [f - 1, f + 1]
    cam = info["cameras"][0]
    assert sorted(p.name for p in (take / cam).iterdir()) == [f"{g:06d}.png"
                                                              for g in (f - 1, f, f + 1)]
    masks = [_read(take / "ground_truth" / "masks" / cam / f"{g:06d}.png") > 127
             for g in (f - 1, f, f + 1)]
    for m in (masks[0], masks[2]):  # the subject moved, but not far
        inter, union = (m & masks[1]).sum(), (m | masks[1]).sum()
        assert 0.6 < inter / union < 1.0
    with pytest.raises(ConfigError):
        KeyingCasesConfig(context_frames=-1)
