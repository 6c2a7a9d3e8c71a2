"""A camera that disconnects mid-take, through the commands a user runs (issue 17): ``studio
record`` logs it and the other cameras go on; the recorder's summary, ``session info`` and the
diagnostics show the gap; the session verifies and exports every frame on disk. The recorder's
own bookkeeping of every fault kind is tests/capture/record/test_recorder.py."""

from __future__ import annotations

import json

import numpy as np

from rig.cli.main import main
from rig.drivers.simulated.index_pattern import decode_test_pattern
from rig.formats.session import open_session
from tests.capture.simstudio import write_studio_yaml

N = 300
AT = 60
"""The trigger at which cam02's link drops (simulated, seeded hardware)."""


def _record(tmp_path, capsys, outage_s: float):
    studio = write_studio_yaml(tmp_path / "STUDIO.yaml", 4, faults={
        "cam02": {"disconnect_at_trigger": AT, "disconnect_duration_s": outage_s}})
    session = tmp_path / "S"
    code = main(["record", str(studio), "--session", str(session), "--frames", str(N),
                 "--host", "h1"])
    out = capsys.readouterr()
    return code, out.out, out.err, session


def _others_complete(s) -> None:
    for cam in ("cam00", "cam01", "cam03"):  # the others went on, frame for frame
        assert s.trigger_indices(cam).tolist() == list(range(N)), cam


def test_a_short_disconnect_is_a_logged_gap_and_the_camera_comes_back(tmp_path, capsys):
    code, out, err, session = _record(tmp_path, capsys, 0.1)
    assert code == 0, err
    with open_session(session) as s:
        _others_complete(s)
        tis = s.trigger_indices("cam02")
        gap = np.flatnonzero(np.diff(tis) > 1)
        assert len(gap) == 1, tis  # one hole, around the planned trigger
        first, last = int(tis[gap[0]]) + 1, int(tis[gap[0] + 1]) - 1
        assert first <= AT <= last and tis[-1] == N - 1  # back, to the end of the take
        assert decode_test_pattern(s.read("cam02", int(tis[-1]))) == tis[-1]
        disc = s.diagnostics()["h1"]
    events = [json.loads(x)["event"] for x in
              (session / "cameras" / "cam02" / "events.jsonl").read_text().splitlines()]
    assert events == ["disconnect", "reconnect"]
    cam02 = {c["camera"]: c for c in disc["cameras"]}["cam02"]
    assert cam02["missing_ranges"] == [[first, last]]
    assert cam02["missing_by_cause"]["disconnect"] == last - first + 1
    assert len(cam02["disconnects"]) == 1 and cam02["disconnects"][0]["reconnected"]
    gap_text = f"{first}-{last}"
    assert "disconnects:" in out and f"cam02: {gap_text}" in out  # the recorder's summary
    assert main(["session", "info", str(session)]) == 0
    info = capsys.readouterr().out
    assert [ln for ln in info.splitlines() if "cam02" in ln and gap_text in ln], info
    assert main(["session", "verify", str(session)]) == 0
    assert "consistent" in capsys.readouterr().out
    assert main(["session", "export", str(session), "--images", str(tmp_path / "png"),
                 "--cameras", "cam02"]) == 0
    names = sorted(p.stem for p in (tmp_path / "png" / "cam02").iterdir())
    assert names == [f"{t:06d}" for t in tis]


def test_a_camera_that_never_comes_back_ends_at_its_last_frame(tmp_path, capsys):
    code, out, err, session = _record(tmp_path, capsys, 600.0)
    assert "Traceback" not in err
    with open_session(session) as s:
        _others_complete(s)
        tis = s.trigger_indices("cam02")
        assert 0 < tis.size and tis[-1] < AT and tis.tolist() == list(range(tis.size))
        cam02 = {c["camera"]: c for c in s.diagnostics()["h1"]["cameras"]}["cam02"]
    assert cam02["missing_ranges"] == [[int(tis[-1]) + 1, N - 1]]
    assert len(cam02["disconnects"]) == 1 and not cam02["disconnects"][0]["reconnected"]
    assert f"cam02: {int(tis[-1]) + 1}-{N - 1}" in out
    assert code == 0, err  # the take itself completed: the other cameras have every frame
    assert main(["session", "verify", str(session)]) == 0
