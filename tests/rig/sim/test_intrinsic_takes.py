"""rig.sim.intrinsic_takes through ``studio sim intrinsics``: one take per camera of the rig
given, the layout ``studio calibrate --intrinsic-capture`` reads, the same bytes from the same
seed; bad arguments are one line (exit 2)."""

from __future__ import annotations

import numpy as np

from rig.camera import Camera
from rig.cli.main import main
from rig.formats.studio import read_calibration, write_calibration
from rig.rig import Rig


def small_rig(path):
    K = [[300.0, 0, 159.5], [0, 300.0, 119.5], [0, 0, 1]]
    cams = [Camera(name=f"cam{i}", image_size=(320, 240), K=K, dist=[-0.05, 0, 0, 0, 0],
                   R_cam_world=np.eye(3), t_cam_world=np.array([0.5 * i, 0.0, 0.0]))
            for i in range(2)]
    write_calibration(Rig(cams), path)
    return path


def test_renders_one_take_per_camera_reproducibly(tmp_path, capsys):
    rig = small_rig(tmp_path / "rig.yaml")
    for name in ("a", "b"):
        assert main(["sim", "intrinsics", str(tmp_path / name), "--rig", str(rig),
                     "--frames", "3", "--seed", "4"]) == 0
    assert "6 images (2 cameras x 3 views)" in capsys.readouterr().out
    for cam in ("cam0", "cam1"):
        names = sorted(p.name for p in (tmp_path / "a" / cam).iterdir())
        assert names == ["000000.png", "000001.png", "000002.png"]
        for n in names:
            assert (tmp_path / "a" / cam / n).read_bytes() == (tmp_path / "b" / cam / n).read_bytes()
    assert (tmp_path / "a" / "board.yaml").is_file()
    assert read_calibration(tmp_path / "a" / "ground_truth" / "calibration.yaml").names == \
        ["cam0", "cam1"]


def test_bad_arguments_are_one_line(tmp_path, capsys):
    rig = small_rig(tmp_path / "rig.yaml")
    assert main(["sim", "intrinsics", str(tmp_path / "x"), "--rig", str(rig),
                 "--frames", "0"]) == 2
    assert main(["sim", "intrinsics", str(tmp_path / "y"), "--rig", str(tmp_path / "none.yaml")]) == 2
    err = capsys.readouterr().err
    assert "--frames must be at least 1" in err and "none.yaml" in err and "Traceback" not in err
