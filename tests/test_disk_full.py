"""A real full disk (issue 17): ``studio record``, ``session export`` and ``dataset`` write onto a
tiny tmpfs that the test mounts, and must stop with one clear line (exit code 2, no traceback,
the path named) and leave no half-written visible file; what they wrote before stays valid (a
recorded session verifies; a dataset build, given room again, resumes to the same result).

The tmpfs is mounted in a private mount namespace (``unshare -m``, or ``unshare -rm`` as an
unprivileged user where user namespaces are allowed), so it vanishes with the command even if
the test dies; the namespace's script copies what the command left onto the real disk for the
checks. Where neither can mount (a container without CAP_SYS_ADMIN and without user
namespaces), the tests skip and say why; CI runs as root on a fresh Debian machine, where
``unshare -m`` works. The RLIMIT_FSIZE variant of a full disk is
tests/capture/record/test_crash.py.
"""

from __future__ import annotations

import functools
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np
import pytest

from tests.crashkill import REPO, compare_trees, env, files, hidden, studio, temporaries

SCRIPT = r"""
set -u
mount -t tmpfs -o "size=$SIZE" tmpfs "$MNT" || exit 97
"$@" > "$LOGS/stdout" 2> "$LOGS/stderr"
echo $? > "$LOGS/rc"
df -k "$MNT" | tail -n 1 > "$LOGS/df"
cp -a "$MNT/." "$COPY/"
if [ -n "${RESIZE:-}" ]; then
    mount -o "remount,size=$RESIZE" "$MNT" || exit 98
    "$@" > "$LOGS/stdout2" 2> "$LOGS/stderr2"
    echo $? > "$LOGS/rc2"
    cp -a "$MNT/." "$COPY2/"
fi
"""


@functools.cache
def namespace_command() -> list[str] | str:
    """``unshare`` arguments that can mount a tmpfs here, or why none can."""
    if sys.platform != "linux" or shutil.which("unshare") is None:
        return "needs Linux with util-linux's unshare"
    why = []
    for cmd in (["unshare", "-m"], ["unshare", "-rm"]):
        probe = subprocess.run([*cmd, "sh", "-c", "d=$(mktemp -d) && mount -t tmpfs -o "
                                "size=1m tmpfs $d && umount $d && rmdir $d"],
                               capture_output=True, text=True, check=False, timeout=30)
        if probe.returncode == 0:
            return cmd
        why.append(f"{' '.join(cmd)}: {probe.stderr.strip() or probe.returncode}")
    return "cannot mount a tmpfs in a private namespace (" + "; ".join(why) + ")"


@dataclass
class TinyDisk:
    """What a command did on the tiny disk."""

    returncode: int
    stdout: str
    stderr: str
    copy: Path
    """What the tmpfs held afterwards (copied to the real disk); paths inside it mirror those
    under the mount point."""
    free_kib: int
    rerun_returncode: int | None = None
    """With ``resize``: the same command run again after the tmpfs was remounted larger."""
    rerun_stderr: str = ""
    rerun_copy: Path | None = None


def on_tiny_disk(tmp_path: Path, size: str, *, resize: str | None = None
                 ) -> tuple[Path, Callable[[list], TinyDisk]]:
    """The mount point of a ``size`` tmpfs (``"1m"``), to put in a command line, and the
    function that runs ``studio ARGS`` with it mounted (with ``resize``, again after the tmpfs
    was remounted that large)."""
    mnt = tmp_path / "disk"
    mnt.mkdir()

    def go(args: list) -> TinyDisk:
        cmd = namespace_command()
        if isinstance(cmd, str):
            pytest.skip(cmd)
        logs, copy, copy2 = tmp_path / "logs", tmp_path / "copy", tmp_path / "copy2"
        for d in (logs, copy, copy2):
            d.mkdir()
        e = env() | {"MNT": str(mnt), "COPY": str(copy), "COPY2": str(copy2), "LOGS": str(logs),
                     "SIZE": size}
        if resize:
            e["RESIZE"] = resize
        proc = subprocess.run([*cmd, "sh", "-c", SCRIPT, "sh", *studio(args)], env=e, cwd=REPO,
                              capture_output=True, text=True, timeout=600, check=False)
        assert proc.returncode == 0, f"the namespace script failed ({proc.returncode}): " \
                                     f"{proc.stderr}"
        def read(name: str) -> str:
            return (logs / name).read_text() if (logs / name).is_file() else ""

        return TinyDisk(int(read("rc")), read("stdout"), read("stderr"), copy,
                        int(read("df").split()[3]),
                        int(read("rc2")) if resize else None, read("stderr2"),
                        copy2 if resize else None)

    return mnt, go


def one_clear_line(run: TinyDisk, *names: str) -> str:
    """The command stopped with exit code 2 and one ``error:`` line naming ``names`` (other
    lines only ``warning:``), no traceback."""
    err = run.stderr
    assert "Traceback" not in err, err
    errors = [ln for ln in err.splitlines() if ln.startswith("error:")]
    others = [ln for ln in err.splitlines() if ln.strip() and not ln.startswith(("error:",
                                                                               "warning:"))]
    assert run.returncode == 2 and len(errors) == 1 and not others, (run.returncode, err)
    for name in names:
        assert name in errors[0], (name, errors[0])
    print(f"\n{errors[0]}")  # -s shows each command's line (docs/reliability.md quotes them)
    return errors[0]


# ---------------------------------------------------------------------------------- tests
def test_record_stops_cleanly_when_the_disk_fills_and_the_session_verifies(tmp_path):
    from capture.record.recorder import RESERVE_BYTES
    from capture.session.verify import verify_session
    from rig.drivers.simulated.hardware import decode_test_pattern
    from rig.formats.session import open_session
    from tests.capture.simstudio import write_studio_yaml

    studio_yaml = write_studio_yaml(tmp_path / "STUDIO.yaml", 3)
    mnt, go = on_tiny_disk(tmp_path, "1m")
    run = go(["record", studio_yaml, "--session", mnt / "S", "--seconds", "30", "--host", "h1"])
    line = one_clear_line(run, "disk full", str(mnt / "S"))
    # the disk was really full: what is free is the recorder's reserve, given back at the end
    # for the report and the manifest
    assert run.free_kib <= RESERVE_BYTES // 1024, run.free_kib
    session = run.copy / "S"
    report = verify_session(session)
    assert report.ok, (line, report.problems)
    assert any("disk-full" in n for n in report.notes)
    with open_session(session) as s:
        assert s.parts["h1"]["status"] == "disk-full"
        total = 0
        for cam in s.cameras:
            tis = s.trigger_indices(cam)
            assert tis.size > 0 and (np.diff(tis) == 1).all(), cam  # no hole
            assert decode_test_pattern(s.read(cam, int(tis[-1]))) == tis[-1]
            total += tis.size
    assert f"keeps the {total} frames" in line


def test_session_export_stops_with_one_line_and_no_torn_image(tmp_path):
    from rig.cli.main import main
    from rig.formats.session import open_session
    from tests.capture.simstudio import write_studio_yaml

    studio_yaml = write_studio_yaml(tmp_path / "STUDIO.yaml", 3)
    session = tmp_path / "S"
    assert main(["record", str(studio_yaml), "--session", str(session), "--frames", "200",
                 "--host", "h1"]) == 0
    mnt, go = on_tiny_disk(tmp_path, "64k")
    run = go(["session", "export", session, "--images", mnt / "png"])
    one_clear_line(run, str(mnt / "png"), "the disk is full")
    written = {r: p for r, p in files(run.copy / "png").items() if not hidden(r)}
    assert written, "nothing was exported before the disk filled"
    assert not temporaries(run.copy)  # a failed write's temporary is removed
    with open_session(session) as s:
        for rel, p in written.items():  # every visible image is whole and the right frame
            cam, name = rel.split("/")
            img = cv2.imread(str(p), cv2.IMREAD_UNCHANGED)
            assert img is not None, rel
            np.testing.assert_array_equal(img, s.read(cam, int(Path(name).stem)), err_msg=rel)


@pytest.fixture(scope="module")
def dataset_inputs(tmp_path_factory):
    from capture.keypoints.truth import TruthNoise, truth_detector
    from rig.formats.keypoints import write_keypoints
    from tests.capture.keypoints.simsession import small_session

    session = small_session(tmp_path_factory)
    kp_path = tmp_path_factory.mktemp("diskfull") / "kp.npz"
    write_keypoints(kp_path, truth_detector(session, TruthNoise(noise_px=1.0),
                                            rng=np.random.default_rng(0)))
    return session, kp_path


def test_dataset_stops_with_one_line_then_resumes_to_the_same_dataset(dataset_inputs, tmp_path):
    session, kp = dataset_inputs
    gt = session / "ground_truth"

    def argv(out: Path) -> list:
        return ["dataset", session, "-o", out, "--calibration", gt / "calibration.yaml",
                "--subject", gt / "subject", "--masks", gt / "masks", "--keypoints", kp,
                "--frames-per-shard", "1", "--workers", "1"]

    ref = tmp_path / "ref"
    proc = subprocess.run(studio(argv(ref)), env=env(), cwd=REPO, capture_output=True,
                          text=True, timeout=600, check=False)
    assert proc.returncode == 0, proc.stderr
    # each shard (1 frame x 4 cameras) is ~1.3 MB: the disk fills in the third
    mnt, go = on_tiny_disk(tmp_path, "3m", resize="64m")
    run = go(argv(mnt / "ds"))
    one_clear_line(run, str(mnt / "ds"), "the disk is full")
    assert not temporaries(run.copy / "ds")  # the failed shard's folder is removed
    kept = [r for r in files(run.copy / "ds") if not hidden(r) and r.startswith("shards/")]
    assert kept, "no shard was complete before the disk filled"
    for rel in kept:  # complete, as the uninterrupted build wrote them
        assert (run.copy / "ds" / rel).read_bytes() == (ref / rel).read_bytes(), rel
    # given room again (the same tmpfs, remounted larger) the same command resumes
    assert run.rerun_returncode == 0, run.rerun_stderr
    assert not temporaries(run.rerun_copy / "ds")
    diffs = compare_trees(run.rerun_copy / "ds", ref,
                          volatile={"dataset.yaml": ("created_utc",)})
    assert not diffs, diffs


def test_a_disk_full_anywhere_is_one_line_and_other_os_errors_stay_bugs(capsys):
    """rig.cli.main.run_app's net for writes outside the atomic writers: ENOSPC, EDQUOT and
    EFBIG become one line naming the file; any other OSError is still a traceback (a bug)."""
    import errno

    import typer

    from rig.cli.main import run_app

    def app_raising(err: OSError) -> typer.Typer:
        app = typer.Typer()

        @app.command()
        def write() -> None:
            raise err

        return app

    for code in (errno.ENOSPC, errno.EDQUOT, errno.EFBIG):
        err = OSError(code, os.strerror(code), "/data/out.bin")
        assert run_app(app_raising(err), []) == 2
        line = capsys.readouterr().err.strip()
        assert line == f"error: /data/out.bin: the disk is full ({os.strerror(code)}); free " \
                       f"some space or write elsewhere", line
    with pytest.raises(PermissionError):
        run_app(app_raising(PermissionError(errno.EACCES, "Permission denied", "/x")), [])


def test_a_writer_that_stopped_itself_raises_the_one_disk_full_error_with_its_message():
    """The recorder's stop on a full disk is rig.errors.DiskFullError too (one class), with the
    message it wrote (what the session kept), not the atomic writers' sentence."""
    from rig.errors import DiskFullError, StudioError

    msg = "disk full while writing camera 'cam0'; the session keeps the 7 frames written before (S)"
    err = DiskFullError("S", msg)
    assert isinstance(err, StudioError) and str(err) == msg and err.path == Path("S")
    import capture.record
    import capture.record.recorder
    assert not hasattr(capture.record, "DiskFullError")
    assert not hasattr(capture.record.recorder, "DiskFullError")
