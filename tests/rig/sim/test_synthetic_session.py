"""Simulated sessions: layout, truth self-consistency, reproducibility, CLI errors."""

from __future__ import annotations

import hashlib
from pathlib import Path

import cv2
import numpy as np
import pytest

from rig.cli.main import main
from rig.formats.studio import read_calibration
from rig.formats.subject import read_subject
from rig.geometry.projection import project, world_to_camera
from rig.sim.subject.subject import SimSubjectConfig
from rig.sim.synthetic_session import SimSessionConfig, simulate_session

SMALL = SimSessionConfig(n_cameras=3, n_frames=3, motion="walk", image_size=(256, 256),
                         subject=SimSubjectConfig(n_vertices=3000, texture_size_px=256),
                         graph_nodes=120)

# the mask is the pixel-centre coverage of the exposure-midpoint mesh: every vertex (visible or
# not) projects inside it, up to the boundary pixel
MASK_BOUNDARY_PX = 1


@pytest.fixture(scope="module")
def session(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("sim") / "session"
    simulate_session(out, SMALL, seed=5, workers=1, progress=False)
    return out


def test_layout(session: Path) -> None:
    for cam in ("cam00", "cam01", "cam02"):
        assert sorted(p.name for p in (session / cam).iterdir()) == [f"{i:06d}.png" for i in range(3)]
        assert (session / "background" / cam / "000000.png").exists()
        assert (session / "ground_truth" / "masks" / cam / "000002.png").exists()
    rig = read_calibration(session / "ground_truth" / "calibration.yaml")
    assert rig.names == ["cam00", "cam01", "cam02"]
    subject = read_subject(session / "ground_truth" / "subject")
    motion = np.load(session / "ground_truth" / "motion.npz", allow_pickle=False)
    assert motion["vertices"].shape == (3, subject.n_vertices, 3)
    assert motion["theta"].shape == (3, 27) and motion["landmarks"].shape == (3, 21, 3)


def test_visible_vertices_fall_in_mask(session: Path) -> None:
    """Vertices on the visible surface (their depth matches the rendered depth) project into the
    true mask; the mask is the mesh's projection."""
    rig = read_calibration(session / "ground_truth" / "calibration.yaml")
    motion = np.load(session / "ground_truth" / "motion.npz", allow_pickle=False)
    kernel = np.ones((2 * MASK_BOUNDARY_PX + 1,) * 2, np.uint8)
    for cam in rig:
        for f in range(3):
            mask = cv2.imread(str(session / "ground_truth" / "masks" / cam.name / f"{f:06d}.png"), 0) > 0
            grown = cv2.dilate(mask.astype(np.uint8), kernel) > 0
            V = motion["vertices"][f].astype(np.float64)
            uv = project(V, cam)
            ij = np.rint(uv).astype(int)
            inside = np.all((ij >= 0) & (ij < 256), axis=1)
            assert inside.mean() > 0.95, "the subject should be in view"
            # sub-pixel parts (finger tips at 256 px) may cover no pixel centre at all
            assert grown[ij[inside, 1], ij[inside, 0]].mean() >= 0.998
            # and the mask has no pixel far from every projected vertex (no spurious coverage)
            hit = np.zeros_like(mask)
            hit[ij[inside, 1], ij[inside, 0]] = True
            near = cv2.dilate(hit.astype(np.uint8), np.ones((7, 7), np.uint8)) > 0
            assert (mask & ~near).sum() == 0


def test_landmarks_2d_are_projections(session: Path) -> None:
    rig = read_calibration(session / "ground_truth" / "calibration.yaml")
    motion = np.load(session / "ground_truth" / "motion.npz", allow_pickle=False)
    lm2d = np.load(session / "ground_truth" / "landmarks2d.npz", allow_pickle=False)
    assert list(lm2d["cameras"]) == rig.names
    for c, cam in enumerate(rig):
        uv = project(motion["landmarks"], cam)  # (F, M, 2)
        np.testing.assert_allclose(lm2d["uv"][:, c], uv, atol=1e-9)
        z = world_to_camera(motion["landmarks"], cam)[..., 2]
        assert np.all(z > 0)
    # a person seen by three cameras: most landmarks visible somewhere, not all everywhere
    vis = lm2d["visible"]
    assert vis.any(axis=1).mean() > 0.8
    assert not vis.all()


def test_same_seed_same_bytes(session: Path, tmp_path: Path) -> None:
    again = tmp_path / "again"
    simulate_session(again, SMALL, seed=5, workers=2, progress=False)

    def digest(root: Path) -> dict[str, str]:
        return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
                for p in sorted(root.rglob("*")) if p.is_file()}

    a, b = digest(session), digest(again)
    assert a.keys() == b.keys()
    different = [k for k in a if a[k] != b[k]]
    assert different == []


def test_cli_bad_arguments(tmp_path: Path, capsys) -> None:
    assert main(["sim", "session", str(tmp_path / "x"), "--motion", "moonwalk"]) == 2
    assert "unknown motion 'moonwalk'" in capsys.readouterr().err
    assert not (tmp_path / "x").exists()
    assert main(["sim", "session", str(tmp_path / "y"), "--cameras", "1"]) == 2
    assert "--cameras must be at least 2" in capsys.readouterr().err
    (tmp_path / "exists").mkdir()
    assert main(["sim", "tpose", str(tmp_path / "exists")]) == 2
    assert "already exists" in capsys.readouterr().err


def test_cli_sim_rig(tmp_path: Path) -> None:
    from rig.studio_config import read_studio_config

    out = tmp_path / "studio.yaml"
    assert main(["sim", "rig", str(out), "--cameras", "11", "--seed", "3"]) == 0
    cfg = read_studio_config(out)
    assert [c.name for c in cfg.cameras] == [f"cam{i:02d}" for i in range(11)]
    assert all(c.driver == "simulated" for c in cfg.cameras)
    assert cfg.trigger_box.driver == "simulated"
    rig = read_calibration(cfg.calibration_path())
    assert len(rig) == 11 and rig.world.kind == "simulation"


def test_session_format_matches_image_folders(session: Path, tmp_path: Path) -> None:
    """The recorder-format output stores the raw Bayer frames; demosaiced on reading they are
    the image-folder frames, bit for bit."""
    from dataclasses import replace

    from rig.formats.session import open_session

    out = tmp_path / "as_session"
    simulate_session(out, replace(SMALL, output_format="session"), seed=5, workers=1,
                     progress=False)
    s = open_session(out)
    assert s.cameras == ["cam00", "cam01", "cam02"]
    assert list(s.frames()) == [0, 1, 2]
    assert s.calibration_path is not None
    for cam in s.cameras:
        assert s.camera_info(cam).pixel_format == "BayerRG8"
        for f in range(3):
            ref = cv2.cvtColor(cv2.imread(str(session / cam / f"{f:06d}.png")), cv2.COLOR_BGR2RGB)
            np.testing.assert_array_equal(s.read(cam, f, demosaic=True), ref)
