"""One small simulated session shared by the keypoint and dataset tests: rendered once per test
run (pytest-xdist workers share it through the run's common temporary folder and a file lock)."""

from __future__ import annotations

import fcntl
import multiprocessing as mp
import os
from pathlib import Path

from rig.rig import Rig
from rig.sim.subject.subject import SimSubjectConfig
from rig.sim.synthetic_session import SimSessionConfig, simulate_session

#: 4 cameras x 6 frames at 256 px: the subject is about 200 px tall, enough for MediaPipe
SMALL = SimSessionConfig(n_cameras=4, n_frames=6, motion="walk", image_size=(256, 256),
                         subject=SimSubjectConfig(n_vertices=3000, texture_size_px=256),
                         graph_nodes=100)
SEED = 11


def small_session(tmp_path_factory) -> Path:
    """The image-folder session (OUT/<camera>/<frame>.png plus OUT/ground_truth/)."""
    root = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        root = root.parent  # the run's folder, above every worker's own
    out = root / "small_sim_session"
    with open(root / "small_sim_session.lock", "w") as lock:
        fcntl.flock(lock, fcntl.LOCK_EX)  # released when the file closes
        if not (out / "ground_truth" / "landmarks2d.npz").is_file():
            # rendered in a child process: an EGL context in the test process crashes torch
            # code that runs after it in the same process (seen as a segfault in deepcap tests)
            ctx = mp.get_context("spawn")
            proc = ctx.Process(target=_render, args=(out,))
            proc.start()
            proc.join()
            if proc.exitcode != 0:
                raise RuntimeError(f"rendering the small session failed (exit {proc.exitcode})")
    return out


def _render(out: Path) -> None:
    simulate_session(out, SMALL, seed=SEED, workers=1, progress=False, overwrite=True)


def keypoints_against(session: Path, rig: Rig, folder: Path) -> tuple[int, Path]:
    """`studio keypoints --detector truth` on ``session`` checked against ``rig`` (written to
    ``folder/calibration.yaml``): the exit code and the output path ``folder/kp.npz``."""
    from rig.cli.main import main
    from rig.formats.studio import write_calibration

    cal = folder / "calibration.yaml"
    write_calibration(rig, cal)
    out = folder / "kp.npz"
    rc = main(["keypoints", str(session), "-o", str(out), "--detector", "truth",
               "--truth", str(session / "ground_truth" / "landmarks2d.npz"),
               "--calibration", str(cal)])
    return rc, out
