"""``studio key`` end to end: outputs, exit codes, resume, corrupt input, session input."""

from __future__ import annotations

import json
import shutil

import cv2
import numpy as np
import pytest

from rig.cli.main import main
from rig.geometry.distance_crops import DT_SIZE, CropParams
from tests.capture.keying.conftest import CAMERAS, iou, read_mask
from tests.capture.keying.test_matte import MIN_IOU

FRAMES = [f"{i:06d}.png" for i in range(6)]


def test_outputs(keyed, small_session) -> None:
    for cam in CAMERAS:
        assert sorted(p.name for p in (keyed / cam).iterdir()) == FRAMES
        for f in FRAMES:
            mask = cv2.imread(str(keyed / cam / f), cv2.IMREAD_UNCHANGED)
            assert mask.dtype == np.uint8 and set(np.unique(mask)) <= {0, 255}
            truth = read_mask(small_session / "ground_truth" / "masks" / cam / f)
            assert iou(mask > 0, truth) >= MIN_IOU
            alpha = cv2.imread(str(keyed / "alpha" / cam / f), cv2.IMREAD_UNCHANGED)
            assert alpha.shape == mask.shape and alpha.max() == 255
            assert np.all((alpha > 127) == (mask > 0)) or (
                ((alpha > 127) != (mask > 0)).mean() < 0.002)  # clean-up only
            with np.load(keyed / "dt" / cam / f.replace(".png", ".npz")) as z:
                assert z["dt"].shape == (DT_SIZE, DT_SIZE)
                crop = CropParams.from_array(z["crop"])
                assert tuple(z["image_size"]) == (384, 384)
                # the crop holds the whole mask
                ys, xs = np.nonzero(mask)
                c = crop.image_to_crop(np.array([[xs.min(), ys.min()], [xs.max(), ys.max()]],
                                                float))
                assert np.all(c > 0) and np.all(c < DT_SIZE - 1)
        assert (keyed / "background" / f"{cam}.npz").is_file()
    report = json.loads((keyed / "key.json").read_text())
    assert report["keyed"] == 18 and report["corrupt"] == [] and report["cameras"] == list(CAMERAS)
    assert {b["source"] for b in report["backgrounds"]} == {"plates"}


def test_resume(capture, keyed, tmp_path) -> None:
    out = tmp_path / "out"
    shutil.copytree(keyed, out)
    (out / "cam01" / "000003.png").unlink()
    (out / "alpha" / "cam02" / "000005.png").unlink()
    (out / "dt" / "cam00" / "000000.npz").unlink()
    # a partial write of an earlier run is a hidden temporary: never taken for an output
    (out / "cam00" / ".000001.png.abc.tmp.png").write_bytes(b"\x89PNG")
    before = {p: p.stat().st_mtime_ns for p in out.rglob("*.png") if "tmp" not in p.name}
    assert main(["key", str(capture), "-o", str(out), "--workers", "1", "--soft", "--dt"]) == 0
    report = json.loads((out / "key.json").read_text())
    assert report["keyed"] == 3 and report["skipped"] == 15
    for p, t in before.items():
        assert p.stat().st_mtime_ns == t, p  # untouched
    assert (out / "cam01" / "000003.png").is_file()
    assert (out / "alpha" / "cam02" / "000005.png").is_file()
    assert (out / "dt" / "cam00" / "000000.npz").is_file()
    assert np.array_equal(cv2.imread(str(out / "cam01" / "000003.png")),
                          cv2.imread(str(keyed / "cam01" / "000003.png")))


def test_corrupt_image_listed_and_skipped(capture, tmp_path, capsys) -> None:
    take = tmp_path / "take"
    shutil.copytree(capture, take)
    data = (take / "cam01" / "000002.png").read_bytes()
    (take / "cam01" / "000002.png").write_bytes(data[: len(data) // 3])  # truncated
    (take / "cam02" / "000004.png").write_bytes(b"not an image")
    small = cv2.imread(str(take / "cam00" / "000005.png"))
    cv2.imwrite(str(take / "cam00" / "000005.png"), small[::2, ::2])  # another size
    out = tmp_path / "out"
    assert main(["key", str(take), "-o", str(out), "--workers", "1"]) == 1
    printed = capsys.readouterr().out
    assert "3 corrupt images skipped" in printed and "cam01/000002.png" in printed
    report = json.loads((out / "key.json").read_text())
    assert sorted((c["camera"], c["frame"]) for c in report["corrupt"]) == [
        ("cam00", "000005.png"), ("cam01", "000002.png"), ("cam02", "000004.png")]
    assert report["keyed"] == 15
    # the same without plates: the background estimated from the readable frames of the size
    estimated = tmp_path / "estimated"
    assert main(["key", str(take), "-o", str(estimated), "--workers", "1", "--estimate"]) == 1
    assert "3 corrupt images skipped" in capsys.readouterr().out
    assert json.loads((estimated / "key.json").read_text())["keyed"] == 15
    assert not (out / "cam01" / "000002.png").exists()
    assert (out / "cam01" / "000003.png").is_file()


def test_usage_errors(capture, tmp_path) -> None:
    assert main(["key", str(tmp_path / "missing"), "-o", str(tmp_path / "o")]) == 2
    assert main(["key", str(capture), "-o", str(tmp_path / "o"), "--cameras", "cam09"]) == 2
    assert main(["key", str(capture), "-o", str(tmp_path / "o"), "--cfa", "XYZW"]) == 2
    empty = tmp_path / "empty"
    empty.mkdir()
    assert main(["key", str(empty), "-o", str(tmp_path / "o")]) == 2


def test_raw_session_and_estimated_background(small_session, keyed, tmp_path) -> None:
    """The raw Bayer frames as a recorder session (no plates: each camera's background is
    estimated from the take) key like the demosaiced image folder with plates; a camera
    whose exposure the session records gets the motion key (its smears here are narrow)."""
    from rig.formats.session import CameraInfo, SessionWriter

    session = tmp_path / "session"
    # cam00 records its exposure: 4 ms at 50 Hz, a fifth of the frame interval
    infos = [CameraInfo(c, (384, 384), "BayerRG8",
                        settings={"exposure_us": 4000.0} if c == "cam00" else {})
             for c in CAMERAS]
    with SessionWriter(session, infos, host="test", compress="zstd", frame_rate_hz=50.0,
                       rig_cameras=list(CAMERAS)) as writer:
        for i, f in enumerate(FRAMES):
            for c in CAMERAS:
                raw = cv2.imread(str(small_session / "raw" / c / f), cv2.IMREAD_UNCHANGED)
                writer.write(c, i, raw)
    out = tmp_path / "out"
    assert main(["key", str(session), "-o", str(out), "--workers", "1",
                 "--cameras", "cam00,cam02"]) == 0
    report = json.loads((out / "key.json").read_text())
    assert report["cameras"] == ["cam00", "cam02"]
    assert {b["source"] for b in report["backgrounds"]} == {"estimated"}
    # --shutter auto: the motion key where the session says how long a frame was exposed
    assert report["motion"]["cam00"]["shutter"] == pytest.approx(0.2)
    assert report["motion"]["cam02"] is None
    for c in ("cam00", "cam02"):
        for f in FRAMES:
            a, b = read_mask(out / c / f), read_mask(keyed / c / f)
            assert iou(a, b) >= 0.99


def test_background_option(capture, keyed, tmp_path) -> None:
    """Plates from elsewhere (an image folder of empty-studio frames per camera)."""
    take, plates = tmp_path / "take", tmp_path / "plates"
    for cam in CAMERAS:
        shutil.copytree(capture / cam, take / cam)
        shutil.copytree(capture / "background" / cam, plates / cam)
    out = tmp_path / "out"
    assert main(["key", str(take), "-o", str(out), "--workers", "1", "--cameras", "cam01",
                 "--background", str(plates)]) == 0
    report = json.loads((out / "key.json").read_text())
    assert [b["source"] for b in report["backgrounds"]] == ["plates"]
    for f in FRAMES:
        assert np.array_equal(read_mask(out / "cam01" / f), read_mask(keyed / "cam01" / f))


def test_unseen_background_is_reported(capture, tmp_path, capsys) -> None:
    """A background estimated from a take in which the subject hid some pixels in every frame
    says so, per camera, with the pixel count of key.json (issue 16)."""
    take = tmp_path / "take"
    shutil.copytree(capture / "cam00", take / "cam00")
    frames = sorted((take / "cam00").iterdir())
    for p in frames[1:]:  # the subject never moves: what it covers is never seen
        shutil.copy(frames[0], p)
    out = tmp_path / "out"
    assert main(["key", str(take), "-o", str(out), "--workers", "1"]) == 0
    report = json.loads((out / "key.json").read_text())
    (bg,) = report["backgrounds"]
    assert bg["source"] == "estimated" and bg["unseen_px"] > 500
    assert abs(bg["unseen_px"] - (1 - bg["coverage"]) * 384 * 384) <= 384 * 384 * 1e-4
    printed = capsys.readouterr().out
    assert f"camera cam00: {bg['unseen_px']} pixels" in printed
    assert "never seen as background" in printed


def test_sharp_edges_option(capture, tmp_path) -> None:
    """--sharp-edges keys point-sampled renders with the matte's sharp-edge rule."""
    out = tmp_path / "out"
    assert main(["key", str(capture), "-o", str(out), "--workers", "1", "--cameras", "cam01",
                 "--sharp-edges"]) == 0
    report = json.loads((out / "key.json").read_text())
    assert report["config"]["step_ratio"] == 0.5 and report["config"]["plate_test"]
    assert report["keyed"] == len(FRAMES)


def test_preview(capture, keyed, tmp_path) -> None:
    """``--preview``: each camera's middle frame with the mask's outline drawn in magenta and
    the background dimmed; a rerun writes a missing preview again."""
    out = tmp_path / "out"
    shutil.copytree(keyed, out)
    assert main(["key", str(capture), "-o", str(out), "--workers", "1", "--soft", "--dt",
                 "--preview"]) == 0
    report = json.loads((out / "key.json").read_text())
    assert report["keyed"] == 3 and report["outputs"]["preview"] == {
        c: "000003.png" for c in CAMERAS}  # only the preview frames were keyed again
    for cam in CAMERAS:
        view = cv2.imread(str(out / "preview" / f"{cam}.png"))
        frame = cv2.imread(str(capture / cam / "000003.png"))
        mask = read_mask(out / cam / "000003.png")
        assert view.shape == frame.shape
        cross = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], np.uint8)
        edge = mask & ~cv2.erode(mask.astype(np.uint8), cross).astype(bool)
        magenta = np.all(view == (255, 0, 255), axis=-1)
        assert magenta[edge].mean() > 0.95 and not magenta[~mask].any()  # the outline
        far = ~cv2.dilate(mask.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
        assert view[far].mean() < 0.45 * frame[far].mean()  # the background dimmed
        inner = cv2.erode(mask.astype(np.uint8), np.ones((9, 9), np.uint8)).astype(bool)
        assert np.array_equal(view[inner], frame[inner])  # as read
