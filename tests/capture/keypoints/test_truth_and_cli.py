"""The truth detector on a simulated session, its injected errors, the comparison against the
truth, and `studio keypoints` (exit codes, clear errors, the filters improving noisy truth)."""

from __future__ import annotations

import numpy as np
import pytest

from capture.keypoints.openpose_json import write_openpose_folder
from capture.keypoints.truth import TruthNoise, compare_to_truth, read_truth, truth_detector
from rig.cli.main import main
from rig.errors import ConfigError, FileFormatError
from rig.formats.keypoints import read_keypoints
from tests.capture.keypoints.simsession import keypoints_against

NOISY = TruthNoise(noise_px=1.5, outlier_rate=0.03, dropout_rate=0.1, swap_rate=0.1,
                   confidence_range=(0.6, 1.0))


def test_clean_truth_matches_the_simulator(sim_session) -> None:
    kp = truth_detector(sim_session)
    truth, visible = read_truth(sim_session)
    assert kp.cameras == ["cam00", "cam01", "cam02", "cam03"]
    ok = kp.confident()
    np.testing.assert_array_equal(ok, visible & np.all(np.isfinite(truth.uv), axis=-1))
    np.testing.assert_array_equal(kp.uv[ok], truth.uv[ok])
    c = compare_to_truth(kp, sim_session)
    assert c.median_all_px == 0.0 and c.overall_detection_rate == 1.0


def test_noise_is_seeded(sim_session) -> None:
    a = truth_detector(sim_session, NOISY, rng=np.random.default_rng(4))
    b = truth_detector(sim_session, NOISY, rng=np.random.default_rng(4))
    c = truth_detector(sim_session, NOISY, rng=np.random.default_rng(5))
    np.testing.assert_array_equal(a.uv, b.uv)
    np.testing.assert_array_equal(a.confidence, b.confidence)
    assert not np.array_equal(np.nan_to_num(a.uv), np.nan_to_num(c.uv))
    assert a.info["injected"]["dropouts"] > 0
    with pytest.raises(ConfigError, match="Generator"):
        truth_detector(sim_session, NOISY)


def test_noise_level_is_what_was_asked(sim_session) -> None:
    kp = truth_detector(sim_session, TruthNoise(noise_px=2.0), rng=np.random.default_rng(0))
    c = compare_to_truth(kp, sim_session)
    # |N(0, 2^2 I_2)| is Rayleigh(2): median 2 sqrt(2 ln 2) = 2.35 px; a few hundred samples
    assert c.median_all_px == pytest.approx(2.0 * np.sqrt(2 * np.log(2)), rel=0.15)


def test_no_truth_is_a_clear_error(tmp_path) -> None:
    with pytest.raises(FileFormatError, match="simulated session"):
        read_truth(tmp_path)


def test_cli_truth_with_injected_errors_improves(sim_session, tmp_path, capsys) -> None:
    out, raw = tmp_path / "kp.npz", tmp_path / "raw.npz"
    rc = main(["keypoints", str(sim_session), "-o", str(out), "--raw", str(raw),
               "--detector", "truth", "--noise-px", "1.5", "--dropout-rate", "0.1",
               "--outlier-rate", "0.03", "--seed", "3", "--calibration",
               str(sim_session / "ground_truth" / "calibration.yaml"), "--truth",
               str(sim_session / "ground_truth" / "landmarks2d.npz")])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "against the simulator's truth" in printed  # only with --truth: below
    before = compare_to_truth(read_keypoints(raw), sim_session)
    after = compare_to_truth(read_keypoints(out), sim_session)
    assert after.overall_detection_rate > before.overall_detection_rate
    assert after.median_all_px < before.median_all_px
    # the truth detector reads the simulator's truth only where --truth names it
    rc = main(["keypoints", str(sim_session), "-o", str(out), "--detector", "truth", "--force"])
    assert rc == 2 and "needs --truth" in capsys.readouterr().err
    # a second run refuses to overwrite
    rc = main(["keypoints", str(sim_session), "-o", str(out), "--detector", "truth", "--truth",
               str(sim_session / "ground_truth" / "landmarks2d.npz")])
    assert rc == 2 and "--force" in capsys.readouterr().err


def test_cli_openpose_json(sim_session, tmp_path, capsys) -> None:
    kp = truth_detector(sim_session)
    write_openpose_folder(tmp_path / "json", kp)
    out = tmp_path / "kp.npz"
    rc = main(["keypoints", str(sim_session), "-o", str(out), "--detector", "openpose-json",
               "--json", str(tmp_path / "json"), "--filter", "none", "--no-multiview"])
    assert rc == 0, capsys.readouterr().err
    got = read_keypoints(out)
    assert got.detector == "openpose-body25"
    assert got.cameras == kp.cameras
    # float32 storage; a 6-frame track gets no temporal filter beyond the outlier check
    ok = kp.confident() & got.confident()
    assert ok.mean() > 0.95 * kp.confident().mean()
    np.testing.assert_allclose(got.uv[ok], kp.uv[ok], atol=1e-3)


@pytest.mark.parametrize("args, message", [
    (["--detector", "openpose"], "--detector must be one of"),
    (["--detector", "openpose-json"], "needs --json"),
    (["--filter", "kalman"], "--filter must be"),
])
def test_cli_errors(sim_session, tmp_path, capsys, args, message) -> None:
    rc = main(["keypoints", str(sim_session), "-o", str(tmp_path / "kp.npz"), *args])
    assert rc == 2
    assert message in capsys.readouterr().err


def test_cli_missing_source(tmp_path, capsys) -> None:
    rc = main(["keypoints", str(tmp_path / "nowhere"), "-o", str(tmp_path / "kp.npz")])
    assert rc == 2 and "not found" in capsys.readouterr().err


def test_cli_refuses_a_calibration_of_another_resolution(sim_session, tmp_path, capsys) -> None:
    """Frames at 256 px with a calibration made at 512 px: a clear error, no output (the
    multi-view filters would otherwise reject every detection without saying why)."""
    from rig.formats.studio import read_calibration
    from rig.rig import Rig

    rig = read_calibration(sim_session / "ground_truth" / "calibration.yaml")
    doubled = Rig([c.scaled(2.0) for c in rig.cameras], trigger=rig.trigger,
                  world=rig.world)
    rc, out = keypoints_against(sim_session, doubled, tmp_path)
    err = capsys.readouterr().err
    assert rc == 2 and "cam00" in err and "256x256" in err and "512x512" in err
    assert not out.exists()
