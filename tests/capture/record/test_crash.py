"""Crash safety for real: ``studio record`` in a subprocess killed with SIGKILL mid-way, and
one that hits a file-size limit (RLIMIT_FSIZE, as a full disk behaves for the writer)."""

from __future__ import annotations

import queue
import signal
import subprocess
import time

from capture.session.verify import verify_session
from rig.drivers.simulated.hardware import decode_test_pattern
from rig.formats.session import FRAME_HEADER_SIZE, open_session
from tests.capture.record.recording import REPO, env, start_recording, status_counts, studio_cmd
from tests.capture.simstudio import IMAGE_SIZE, RATE_HZ, write_studio_yaml

RING_SECONDS = 0.25
RING_SLOTS = int(RING_SECONDS * RATE_HZ)


def test_kill_9_loses_at_most_the_frames_in_ram(tmp_path):
    studio = write_studio_yaml(tmp_path / "STUDIO.yaml", 3)
    session = tmp_path / "S"
    proc, lines = start_recording(studio, session, seconds="60", ring_seconds=RING_SECONDS,
                                  stderr=subprocess.PIPE)
    acquired: dict[str, int] = {}
    deadline = time.monotonic() + 60
    try:
        while time.monotonic() < deadline:
            try:
                line = lines.get(timeout=1.0)
            except queue.Empty:
                assert proc.poll() is None, proc.stderr.read()
                continue
            stats = status_counts(line)
            if len(stats) == 3 and min(w for _, w in stats.values()) >= 100:
                acquired = {c: a for c, (a, _) in stats.items()}
                break
        assert acquired, "the recorder never reported 100 frames written per camera"
    finally:
        proc.send_signal(signal.SIGKILL)
        proc.wait(timeout=30)
    assert proc.returncode == -signal.SIGKILL
    report = verify_session(session)
    assert not report.ok
    assert any("still marked 'recording'" in p for p in report.problems)
    assert not [p for p in report.problems if "checksum" in p or "corrupt" in p]
    for c in report.cameras:
        # frames acquired when the last status line was printed were all on disk at the kill,
        # except at most those still in the RAM ring
        assert c.frames >= acquired[c.camera] - RING_SLOTS, c
        assert c.trigger_ranges == [[0, c.frames - 1]], c  # nothing lost in the middle
    repaired = verify_session(session, repair=True)
    assert repaired.ok, repaired.problems
    assert any("recovered" in r for r in repaired.repaired)
    with open_session(session) as s:
        assert s.parts["h1"]["status"] == "recovered"
        for cam in s.cameras:
            tis = s.trigger_indices(cam)
            assert tis.size >= acquired[cam] - RING_SLOTS
            for ti in tis[:: 25]:
                assert decode_test_pattern(s.read(cam, int(ti))) == ti
        assert s.diagnostics()["h1"]["state"] == "recovered"


def test_file_size_limit_stops_cleanly_as_disk_full(tmp_path):
    studio = write_studio_yaml(tmp_path / "STUDIO.yaml", 3)
    session = tmp_path / "S"
    limit_kib = 147  # bash: ulimit -f counts 1024-byte blocks: 150528 bytes per file
    cmd = ["bash", "-c", f'ulimit -f {limit_kib} && exec "$@"', "bash",
           *studio_cmd(str(studio), "--session", str(session), "--seconds", "30", "--host",
                       "h1")]
    proc = subprocess.run(cmd, capture_output=True, text=True, env=env(), cwd=REPO, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert "error: disk full while writing camera 'cam0" in proc.stderr
    assert "frames written before" in proc.stderr
    record_bytes = FRAME_HEADER_SIZE + IMAGE_SIZE[0] * IMAGE_SIZE[1]
    chunks = sorted(session.glob("cameras/*/chunk-*.sfr"))
    assert max(p.stat().st_size for p in chunks) > limit_kib * 1024 - record_bytes
    assert all(p.stat().st_size <= limit_kib * 1024 for p in chunks)
    report = verify_session(session)
    assert report.ok, report.problems  # stopped cleanly: no torn record, indices complete
    assert any("disk-full" in n for n in report.notes)
    with open_session(session) as s:
        assert s.parts["h1"]["status"] == "disk-full"
        assert s.diagnostics()["h1"]["state"] == "disk-full"
        for cam in s.cameras:
            tis = s.trigger_indices(cam)
            assert tis.size > 0
            assert decode_test_pattern(s.read(cam, int(tis[-1]))) == tis[-1]


def test_ctrl_c_stops_cleanly(tmp_path):
    studio = write_studio_yaml(tmp_path / "STUDIO.yaml", 2)
    session = tmp_path / "S"
    proc = subprocess.Popen(
        studio_cmd(str(studio), "--session", str(session), "--host", "h1"),
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env(), cwd=REPO)
    deadline = time.monotonic() + 60
    index = session / "cameras" / "cam01" / "index.bin"
    while time.monotonic() < deadline and not (index.is_file() and index.stat().st_size > 9600):
        time.sleep(0.05)
    proc.send_signal(signal.SIGINT)
    out, err = proc.communicate(timeout=60)
    assert proc.returncode == 130, err
    assert "interrupted (Ctrl-C)" in err
    report = verify_session(session)
    assert report.ok, report.problems
    assert report.parts == {"h1": "interrupted"}
    assert all(c.frames >= 100 and c.trigger_ranges == [[0, c.frames - 1]]
               for c in report.cameras)
