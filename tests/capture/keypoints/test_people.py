"""Several people an image with MediaPipe (``--people``), the subject chosen among them
(``select_subject``), the capture volume's centre the association starts from, and
``--calibration`` in a lab's own format (a Qualisys ``.qca.txt``)."""

from __future__ import annotations

import numpy as np
import pytest

from capture.keypoints.association import select_subject, volume_centre
from capture.keypoints.mediapipe_detector import (
    MediapipeConfig,
    MediapipePoseDetector,
    mediapipe_available,
)
from rig.cli.main import main
from rig.drivers.simulated.studio_rig import make_studio_rig
from rig.errors import ConfigError
from rig.formats.frames import open_frames
from rig.formats.keypoints import read_keypoints
from rig.formats.qualisys import write_qualisys
from rig.formats.studio import read_calibration

needs_mediapipe = pytest.mark.skipif(not mediapipe_available(),
                                     reason="mediapipe is not installed")


def test_volume_centre_is_where_the_cameras_look() -> None:
    rig = make_studio_rig(rng=np.random.default_rng(1))  # a ring aimed at (0, 0, 1) +- 5 cm
    centre = volume_centre(rig.cameras)
    np.testing.assert_allclose(centre, [0.0, 0.0, 1.0], atol=0.1)
    # one camera, or cameras looking the same way: no point; the world origin
    assert np.array_equal(volume_centre(rig.cameras[:1]), np.zeros(3))
    same = [rig[0].copy(), rig[0].with_pose(rig[0].R_cam_world, rig[0].t_cam_world + 0.5)]
    same[1].name = "twin"
    assert np.array_equal(volume_centre(same), np.zeros(3))


def _person(offset: float, conf: float) -> tuple[np.ndarray, np.ndarray]:
    uv = np.full((1, 21, 2), 100.0 + offset)
    return uv, np.full((1, 21), conf)


def test_select_subject_rules() -> None:
    a, b = _person(0.0, 0.5), _person(50.0, 0.9)
    both = (np.concatenate([a[0], b[0]]), np.concatenate([a[1], b[1]]))
    empty = (np.zeros((0, 21, 2)), np.zeros((0, 21)))
    people = [[both, a], [empty, b]]
    uv, conf, rule, report = select_subject(people, ["c0", "c1"], np.arange(2), None, "auto")
    assert rule == "most-confident" and report is None  # no calibration
    assert uv.shape == (2, 2, 21, 2)
    assert uv[0, 0, 0, 0] == 150.0 and uv[0, 1, 0, 0] == 100.0 and uv[1, 1, 0, 0] == 150.0
    assert np.isnan(uv[1, 0]).all() and (conf[1, 0] == 0).all()
    with pytest.raises(ConfigError, match="calibration"):
        select_subject(people, ["c0", "c1"], np.arange(2), None, "associate")
    with pytest.raises(ConfigError, match="person must be"):
        select_subject(people, ["c0", "c1"], np.arange(2), None, "tallest")


@needs_mediapipe
def test_detect_people_finds_both(sim_session) -> None:
    """The subject twice in one image (two cameras' frames side by side): one search finds one
    person, three searches find both, one on each half, and nothing third. (The same frame twice
    finds nobody, measured: hence two different frames.)"""
    src = open_frames(sim_session)
    image = np.concatenate([src.read_rgb(src.cameras[1], 2), src.read_rgb(src.cameras[2], 3)],
                           axis=1)  # (256, 512, 3)
    with MediapipePoseDetector(MediapipeConfig(max_people=3)) as det:
        uv, conf, boxes = det.detect_people(image)
        assert uv.shape == (2, 21, 2) and conf.shape == (2, 21) and len(boxes) == 2
        sides = [float(np.nanmedian(u[:, 0])) for u in uv]
        assert min(sides) < 256 <= max(sides)
        # the previous frame's people are looked for first, in their order
        again, _, _ = det.detect_people(image, boxes[::-1])
        np.testing.assert_allclose(np.nanmedian(again[:, :, 0], axis=1), sides[::-1], atol=8.0)
    with MediapipePoseDetector(MediapipeConfig(max_people=1, static_image_mode=True)) as det:
        assert det.detect_people(image)[0].shape == (1, 21, 2)
    with pytest.raises(ConfigError, match="max_people"):
        MediapipeConfig(max_people=0)


def test_cli_reads_a_qualisys_calibration(sim_session, tmp_path, capsys) -> None:
    """The same session filtered with its calibration.yaml and with that calibration as a
    Qualisys file: the same keypoints (the centre's millimetres cost 1e-14 m)."""
    cal = sim_session / "ground_truth" / "calibration.yaml"
    write_qualisys(read_calibration(cal), tmp_path / "lab.qca.txt")
    truth = str(sim_session / "ground_truth" / "landmarks2d.npz")
    outs = []
    for i, c in enumerate((cal, tmp_path / "lab.qca.txt")):
        out = tmp_path / f"kp{i}.npz"
        rc = main(["keypoints", str(sim_session), "-o", str(out), "--detector", "truth",
                   "--truth", truth, "--noise-px", "1.5", "--seed", "2", "--calibration", str(c)])
        assert rc == 0, capsys.readouterr().err
        outs.append(read_keypoints(out))
    np.testing.assert_allclose(outs[1].uv, outs[0].uv, atol=1e-3)  # float32 storage
    np.testing.assert_array_equal(outs[1].source, outs[0].source)


def test_cli_people_must_be_positive(sim_session, tmp_path, capsys) -> None:
    rc = main(["keypoints", str(sim_session), "-o", str(tmp_path / "kp.npz"), "--people", "0"])
    assert rc == 2 and "--people" in capsys.readouterr().err
