"""No command opens a listening socket unless asked: representative commands run in this process
under :class:`tests.security.netwatch.NetWatch` (Python's socket audit events, and ``/proc``
for C code and the processes a command starts)."""

from __future__ import annotations

import multiprocessing as mp
import socket
import subprocess
import sys
from pathlib import Path

import pytest

from tests.security.netwatch import NetWatch, watched


def test_the_watch_sees_a_listener_in_this_process_and_in_a_child():
    with NetWatch() as watch:
        srv = socket.socket(socket.AF_INET, socket.SOCK_STREAM)
        srv.bind(("127.0.0.1", 0))
        srv.listen()
        watch._stop.wait(0.2)
        srv.close()
    assert any(f.startswith("Python: created an AF_INET") for f in watch.findings)
    assert any(f.startswith("Python: bound") for f in watch.findings)
    assert any(f.startswith("/proc:") and "tcp socket" in f for f in watch.findings)
    child = ("import socket, sys, time\ns = socket.socket(socket.AF_INET, socket.SOCK_DGRAM)\n"
             "s.bind(('127.0.0.1', 0))\nprint('bound', flush=True)\ntime.sleep(2)\n")
    with NetWatch() as watch:  # a child process: only /proc can see it
        proc = subprocess.Popen([sys.executable, "-c", child], stdout=subprocess.PIPE)
        assert proc.stdout.readline() == b"bound\n"
        watch._stop.wait(0.2)
        proc.kill()
        proc.wait()
    assert [f for f in watch.findings if f"pid {proc.pid} holds a udp socket" in f], \
        watch.findings
    assert not [f for f in watch.findings if f.startswith("Python:")]


def test_sim_rig_record_and_session_commands_open_no_socket(tmp_path, capsys):
    from tests.capture.simstudio import write_studio_yaml

    for argv in (["sim", "rig", tmp_path / "rig" / "studio.yaml", "--cameras", "3"],):
        assert watched(capsys, *argv).findings == [], argv
    studio = write_studio_yaml(tmp_path / "STUDIO.yaml", 2)
    session = tmp_path / "S"
    for argv in (["record", studio, "--session", session, "--frames", 20, "--host", "h1"],
                 ["session", "info", session], ["session", "verify", session],
                 ["session", "export", session, "--images", tmp_path / "png"]):
        assert watched(capsys, *argv).findings == [], argv
    assert len(list((tmp_path / "png" / "cam01").glob("*.png"))) == 20


def _render_calibration_capture(root: Path) -> None:
    from tests.calibrate.conftest import render_capture

    render_capture(root, 512)


# the watch's thread is this process's second thread when calibrate forks its detection
# workers; it holds no lock a child needs (it only reads /proc)
@pytest.mark.filterwarnings("ignore:This process .* is multi-threaded:DeprecationWarning")
def test_calibrate_opens_no_socket(tmp_path, capsys):
    """The 6-camera capture of the calibration tests (rendered in a child process: an EGL
    context in this one would break the torch tests that follow it)."""
    capture = tmp_path / "capture"
    proc = mp.get_context("spawn").Process(target=_render_calibration_capture, args=(capture,))
    proc.start()
    proc.join()
    assert proc.exitcode == 0
    watch = watched(capsys, "calibrate", capture, "--board", capture / "board.yaml",
                    "-o", tmp_path / "calibration.yaml", "--workers", "2")
    assert watch.findings == []
    assert len(watch.processes) > 1  # the detection workers were watched too

def test_keypoints_dataset_train_and_track_open_no_socket(pipeline):
    """TensorBoard's SummaryWriter writes event files only (the train run is watched)."""
    assert pipeline["runs"] == {"keypoints": [], "dataset": [], "train": [], "track": []}
    assert list((pipeline["model"] / "logs").glob("events.out.tfevents.*"))
