"""The dataset build on a small simulated session: contents against independent computations,
skipped samples, resuming after an interruption, recorder sessions, the CLI's errors."""

from __future__ import annotations

import shutil
from pathlib import Path

import cv2
import numpy as np
import pytest

from capture.dataset import build as build_mod
from capture.dataset.build import DatasetConfig, build_dataset
from rig.cli.main import main
from rig.errors import ConfigError, FileFormatError
from rig.formats.keypoints import Keypoints, read_keypoints
from rig.formats.studio import read_calibration
from rig.formats.yamlio import load_yaml
from rig.geometry import distance_crops as distance
from rig.geometry.projection import project

CFG = DatasetConfig(frames_per_shard=2)
# resampling a 0/255 mask by area averaging and thresholding at 1/2 differs from nearest
# sampling of the full mask only along the outline: at most this fraction of the crop's pixels
MASK_OUTLINE_FRACTION = 0.03


def _inputs(session: Path, keypoints: Path):
    return (read_calibration(session / "ground_truth" / "calibration.yaml"),
            read_keypoints(keypoints), session / "ground_truth" / "masks",
            session / "ground_truth" / "subject")


@pytest.fixture(scope="module")
def built(sim_session, sim_keypoints, tmp_path_factory) -> Path:
    """The dataset built with two worker processes."""
    rig, kp, masks, subject = _inputs(sim_session, sim_keypoints)
    out = tmp_path_factory.mktemp("ds") / "dataset"
    build_dataset(sim_session, rig, kp, masks, subject, out, CFG, workers=2, progress=False)
    return out


def _shard_arrays(path: Path) -> dict[str, np.ndarray]:
    out = {}
    for shard in sorted((path / "shards").iterdir()):
        for f in sorted(shard.glob("*.npy")):
            out[f"{shard.name}/{f.stem}"] = np.load(f)
    return out


def test_manifest_and_layout(built, sim_session) -> None:
    m = load_yaml(built / "dataset.yaml")
    assert m["format"] == "studio-dataset/1"
    assert m["cameras"] == ["cam00", "cam01", "cam02", "cam03"]
    assert m["counts"] == {"frames": 6, "cameras": 4, "samples": 24, "skipped": 0, "shards": 3}
    assert [s["name"] for s in m["shards"]] == ["shard_00000", "shard_00001", "shard_00002"]
    index = np.load(built / "index.npy")
    assert index.shape == (24, 4)
    for shard in m["shards"]:
        for name, spec in m["fields"].items():
            a = np.load(built / "shards" / shard["name"] / f"{name}.npy", mmap_mode="r")
            assert a.shape == (shard["samples"], *spec["shape"]), name
            assert a.dtype == np.dtype(spec["dtype"]), name
    assert (built / "subject" / "subject.yaml").is_file()
    assert read_calibration(built / "calibration.yaml").names == m["cameras"]


def _sample(built: Path, k: int) -> dict[str, np.ndarray]:
    frame, cam, shard, row = np.load(built / "index.npy")[k]
    d = built / "shards" / f"shard_{shard:05d}"
    return {p.stem: np.load(p)[row] for p in d.glob("*.npy")}


@pytest.mark.parametrize("k", [0, 13])
def test_crop_cameras_project_like_the_crops(built, sim_session, k) -> None:
    s = _sample(built, k)
    rig = read_calibration(sim_session / "ground_truth" / "calibration.yaml")
    cam = rig[int(s["camera"])]
    X = np.load(sim_session / "ground_truth" / "motion.npz")["landmarks"][int(s["frame"])]
    uv = project(X, cam)
    for crop_key, K_key in (("input_crop", "input_K"), ("dt_crop", "dt_K")):
        crop = distance.CropParams.from_array(s[crop_key])
        c2 = cam.copy()
        c2.K = s[K_key]
        # the crop camera is K' = A K with A the crop's affine: equal to rounding error
        np.testing.assert_allclose(project(X, c2), crop.image_to_crop(uv), atol=1e-9)


def test_sample_pixels_against_the_source(built, sim_session, sim_keypoints) -> None:
    s = _sample(built, 5)
    f, c = int(s["frame"]), int(s["camera"])
    name = f"cam{c:02d}"
    image = cv2.cvtColor(cv2.imread(str(sim_session / name / f"{f:06d}.png")), cv2.COLOR_BGR2RGB)
    mask = cv2.imread(str(sim_session / "ground_truth" / "masks" / name / f"{f:06d}.png"), 0) > 127
    crop = distance.CropParams.from_array(s["input_crop"])
    S = crop.size
    jj, ii = np.meshgrid(np.arange(S), np.arange(S))
    src = np.rint(crop.crop_to_image(np.stack([jj, ii], -1).astype(float))).astype(int)
    inside = (src[..., 0] >= 0) & (src[..., 1] >= 0) & (src[..., 0] < 256) & (src[..., 1] < 256)
    nearest = np.zeros((S, S), bool)
    nearest[inside] = mask[src[..., 1][inside], src[..., 0][inside]]
    got = s["mask"] > 127
    assert set(np.unique(s["mask"])) <= {0, 255}
    assert (got != nearest).mean() < MASK_OUTLINE_FRACTION
    assert got.sum() > 0.1 * S * S  # the person fills the crop
    assert (s["image"][~got] == 0).all()  # background removed
    # the foreground interior: the resampled colours of the source (bilinear vs area: texture)
    core = cv2.erode(got.astype(np.uint8), np.ones((5, 5), np.uint8)) > 0
    ref = image[src[..., 1].clip(0, 255), src[..., 0].clip(0, 255)]
    assert np.abs(s["image"][core].astype(int) - ref[core].astype(int)).mean() < 12
    kp = read_keypoints(sim_keypoints)
    want = kp.uv[kp.frame_index(f), c]
    ok = kp.confident()[kp.frame_index(f), c]
    np.testing.assert_allclose(s["keypoints"][ok], want[ok], atol=1e-3)
    assert np.isnan(s["keypoints"][~ok]).all() and (s["confidence"][~ok] == 0).all()
    dt, dcrop = distance.distance_transform_crop(mask, margin_frac=CFG.dt_margin_frac)
    np.testing.assert_array_equal(s["dt_crop"], dcrop.to_array())
    np.testing.assert_allclose(s["dt"].astype(np.float32), dt, rtol=1e-3, atol=0.05)


def test_skipped_samples_are_listed_not_zero_filled(sim_session, sim_keypoints, tmp_path) -> None:
    rig, kp, masks, subject = _inputs(sim_session, sim_keypoints)
    my_masks = tmp_path / "masks"
    shutil.copytree(masks, my_masks)
    (my_masks / "cam01" / "000002.png").unlink()
    cv2.imwrite(str(my_masks / "cam02" / "000003.png"), np.zeros((256, 256), np.uint8))
    conf = kp.confidence.copy()
    conf[1, 3] = 0.2  # below the threshold everywhere
    keep = [0, 1, 2, 3, 4]  # frame 5 has no keypoints
    kp2 = Keypoints(kp.cameras, kp.frames[keep], kp.uv[keep], conf[keep], kp.detector)
    res = build_dataset(sim_session, rig, kp2, my_masks, subject, tmp_path / "ds", CFG,
                        progress=False)
    skipped = {(f, c): r for f, c, r in res.manifest["skipped"]}
    want = {(2, "cam01"): "no mask", (3, "cam02"): "empty mask",
            (1, "cam03"): "too few keypoints"}
    want.update({(5, f"cam{c:02d}"): "no keypoints" for c in range(4)})
    assert skipped == want
    index = np.load(tmp_path / "ds" / "index.npy")
    stored = {(int(f), int(c)) for f, c, _, _ in index}
    assert len(stored) == 24 - len(want) == res.samples
    assert not stored & {(f, int(c[3:])) for f, c in want}
    m = load_yaml(tmp_path / "ds" / "dataset.yaml")
    assert m["counts"]["skipped"] == len(want)


def test_resume_after_interruption(built, sim_session, sim_keypoints, tmp_path, monkeypatch
                                   ) -> None:
    rig, kp, masks, subject = _inputs(sim_session, sim_keypoints)
    out = tmp_path / "ds"
    real = build_mod.build_shard
    calls = []

    def dies_on_second(job, tick=None):
        calls.append(job.index)
        if len(calls) == 2:
            raise KeyboardInterrupt  # what Ctrl-C does mid-build
        return real(job, tick)

    monkeypatch.setattr(build_mod, "build_shard", dies_on_second)
    with pytest.raises(KeyboardInterrupt):
        build_dataset(sim_session, rig, kp, masks, subject, out, CFG, progress=False)
    monkeypatch.setattr(build_mod, "build_shard", real)
    assert (out / "shards" / "shard_00000" / "shard.json").is_file()
    assert not (out / "dataset.yaml").exists()
    from deepcap.data.loader import DatasetReader

    with pytest.raises(FileFormatError, match="resume"):
        DatasetReader(out)
    first = (out / "shards" / "shard_00000" / "image.npy").stat().st_mtime_ns
    # a killed worker's half-written shard folder
    (out / "shards" / ".shard_00001.abc.tmp").mkdir()
    res = build_dataset(sim_session, rig, kp, masks, subject, out, CFG, progress=False)
    assert res.shards_reused == 1 and res.samples == 24
    assert (out / "shards" / "shard_00000" / "image.npy").stat().st_mtime_ns == first
    assert not list((out / "shards").glob(".*.tmp"))
    # the resumed single-process build equals the two-process one, byte for byte
    a, b = _shard_arrays(out), _shard_arrays(built)
    assert a.keys() == b.keys()
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)
    np.testing.assert_array_equal(np.load(out / "index.npy"), np.load(built / "index.npy"))
    # other inputs: refused without overwrite
    with pytest.raises(ConfigError, match="--overwrite"):
        build_dataset(sim_session, rig, kp, masks, subject, out, DatasetConfig(frames_per_shard=3),
                      progress=False)


def test_recorder_session_gives_the_same_samples(built, sim_session, sim_keypoints, tmp_path
                                                 ) -> None:
    from rig.formats.session import SessionWriter

    rig, kp, masks, subject = _inputs(sim_session, sim_keypoints)
    sess = tmp_path / "session"
    with SessionWriter(sess, rig.names, host="test", rig_cameras=rig.names, frame_rate_hz=50.0,
                       calibration=sim_session / "ground_truth" / "calibration.yaml") as w:
        for cam in rig.names:
            for f in range(6):
                img = cv2.imread(str(sim_session / cam / f"{f:06d}.png"))
                w.write(cam, f, cv2.cvtColor(img, cv2.COLOR_BGR2RGB))
    out = tmp_path / "ds"
    build_dataset(sess, rig, kp, masks, subject, out, CFG, progress=False)
    a, b = _shard_arrays(out), _shard_arrays(built)
    for k in a:
        np.testing.assert_array_equal(a[k], b[k], err_msg=k)


# ------------------------------------------------------------------------------ CLI


def _cli(sim_session, sim_keypoints, out, *extra) -> list[str]:
    return ["dataset", str(sim_session), "-o", str(out), "--calibration",
            str(sim_session / "ground_truth" / "calibration.yaml"), "--masks",
            str(sim_session / "ground_truth" / "masks"), "--keypoints", str(sim_keypoints),
            "--subject", str(sim_session / "ground_truth" / "subject"), *extra]


def test_cli_builds(sim_session, sim_keypoints, tmp_path, capsys) -> None:
    rc = main(_cli(sim_session, sim_keypoints, tmp_path / "ds", "--frames-per-shard", "6"))
    assert rc == 0, capsys.readouterr().err
    assert "24 samples" in capsys.readouterr().out
    m = load_yaml(tmp_path / "ds" / "dataset.yaml")
    assert m["source"]["keypoints_detector"] == "truth"
    # run again: nothing to do, everything reused
    assert main(_cli(sim_session, sim_keypoints, tmp_path / "ds", "--frames-per-shard", "6")) == 0
    assert "1 reused" in capsys.readouterr().out


def test_cli_without_calibration(sim_session, sim_keypoints, tmp_path, capsys) -> None:
    args = _cli(sim_session, sim_keypoints, tmp_path / "ds")
    i = args.index("--calibration")
    del args[i:i + 2]
    assert main(args) == 2
    err = capsys.readouterr().err
    assert "no calibration" in err and "--calibration" in err


def test_cli_names_the_commands_that_make_missing_inputs(sim_session, tmp_path, capsys) -> None:
    gt = sim_session / "ground_truth"
    rc = main(["dataset", str(sim_session), "-o", str(tmp_path / "ds"), "--calibration",
               str(gt / "calibration.yaml"), "--subject", str(gt / "subject")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "studio key" in err and "studio keypoints" in err
    assert "ground_truth" not in err.replace(str(gt), "")  # never offers the truth as input
    # no subject: required, and the command that builds one is named
    rc = main(["dataset", str(sim_session), "-o", str(tmp_path / "ds"), "--calibration",
               str(gt / "calibration.yaml")])
    assert rc == 2
    err = capsys.readouterr().err
    assert "--subject" in err and "studio template" in err and len(err.strip().splitlines()) == 1


def test_cli_missing_masks_folder(sim_session, sim_keypoints, tmp_path, capsys) -> None:
    args = _cli(sim_session, sim_keypoints, tmp_path / "ds")
    args[args.index("--masks") + 1] = str(tmp_path / "nomasks")
    assert main(args) == 2
    assert "masks folder not found" in capsys.readouterr().err


def test_wrong_image_size_is_an_error(sim_session, sim_keypoints, tmp_path) -> None:
    rig, kp, masks, subject = _inputs(sim_session, sim_keypoints)
    small = rig.copy()
    for cam in small:
        cam.image_size = (128, 128)
    with pytest.raises(FileFormatError, match="calibration says 128x128"):
        build_dataset(sim_session, small, kp, masks, subject, tmp_path / "ds", CFG,
                      progress=False)


def test_a_folder_that_is_not_a_dataset_is_never_replaced(sim_session, sim_keypoints, tmp_path,
                                                          capsys) -> None:
    keep = tmp_path / "precious"
    keep.mkdir()
    (keep / "notes.txt").write_text("keep me")
    assert main(_cli(sim_session, sim_keypoints, keep, "--overwrite")) == 2
    assert "not a dataset build" in capsys.readouterr().err
    assert (keep / "notes.txt").read_text() == "keep me"


@pytest.mark.parametrize("seed", range(6))
def test_sample_box_is_rig_input_box_by_definition(seed) -> None:
    """The training set's input crop is the box of rig.geometry.crops.input_box (its one
    home), checked against the box written from the definition: a dataset-side copy that
    drifted (margin, rounding, which keypoints count) would change these integers."""
    from rig.camera import Camera
    from tests.rig.geometry.test_crops import reference_box

    rng = np.random.default_rng(seed)
    w, h = 120, 90
    mask = np.zeros((h, w), bool)
    x0, y0 = int(rng.integers(5, 60)), int(rng.integers(5, 40))
    mask[y0:y0 + int(rng.integers(10, 40)), x0:x0 + int(rng.integers(5, 50))] = True
    uv = rng.uniform([-10.0, -10.0], [w + 10.0, h + 10.0], size=(21, 2))
    confidence = rng.uniform(0.5, 1.0, 21)
    image = rng.integers(0, 256, (h, w, 3), dtype=np.uint8)
    cam = Camera("c", (w, h), np.array([[100.0, 0, w / 2], [0, 100.0, h / 2], [0, 0, 1]]))
    cfg = DatasetConfig()
    sample = build_mod.make_sample(image, mask, uv, confidence, cam, cfg)
    assert not isinstance(sample, str), sample
    bx, by, side = reference_box(mask, uv, cfg.input_margin_frac, (w, h))
    S = cfg.input_size_px
    np.testing.assert_array_equal(sample.arrays["input_crop"], [bx, by, S / side, S / side, S])
