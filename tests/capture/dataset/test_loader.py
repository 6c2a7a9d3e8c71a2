"""The training loader: shapes and dtypes, seeded determinism, augmentation ranges on the
foreground only, hue against colorsys, the multi-view arrays of skipped views."""

from __future__ import annotations

import colorsys
import shutil
from pathlib import Path

import numpy as np
import pytest
import torch

from capture.dataset.build import DatasetConfig, build_dataset
from deepcap.data.loader import (
    AugmentConfig,
    DatasetReader,
    RandomViewSampler,
    StudioTrainingDataset,
    augment_batch,
    augment_foreground,
    make_loader,
)
from rig.errors import ConfigError
from rig.formats.keypoints import read_keypoints
from rig.formats.studio import read_calibration
from rig.geometry.distance_crops import CropParams

NONE = AugmentConfig(0.0, 0.0, 0.0, 0.0)


@pytest.fixture(scope="module")
def dataset_dir(sim_session, sim_keypoints, tmp_path_factory) -> Path:
    """The small session's dataset with cam02 at frame 3 skipped (no mask)."""
    masks = tmp_path_factory.mktemp("masks") / "masks"
    shutil.copytree(sim_session / "ground_truth" / "masks", masks)
    (masks / "cam02" / "000003.png").unlink()
    out = tmp_path_factory.mktemp("loader") / "ds"
    build_dataset(sim_session, read_calibration(sim_session / "ground_truth" / "calibration.yaml"),
                  read_keypoints(sim_keypoints), masks, sim_session / "ground_truth" / "subject",
                  out, DatasetConfig(frames_per_shard=3), progress=False)
    return out


SHAPES = {"image": (3, 256, 256), "mask": (1, 256, 256), "frame": (), "camera": (), "index": (),
          "input_K": (3, 3), "input_crop": (5,), "input_keypoints": (21, 2),
          "input_confidence": (21,), "augment": (4,), "keypoints": (4, 21, 2),
          "confidence": (4, 21), "dt": (4, 350, 350), "dt_scale": (4, 2), "dt_offset": (4, 2),
          "dt_K": (4, 3, 3), "views": (4,)}


def test_sample_shapes(dataset_dir) -> None:
    ds = StudioTrainingDataset(dataset_dir, AugmentConfig())
    assert len(ds) == 23
    s = ds[0]
    assert {k: tuple(v.shape) for k, v in s.items()} == SHAPES
    for k, v in s.items():
        want = {"frame": torch.int64, "camera": torch.int64, "index": torch.int64,
                "views": torch.bool}.get(k, torch.float32)
        assert v.dtype == want, k
    assert 0 <= s["image"].min() and s["image"].max() <= 1
    assert set(torch.unique(s["mask"]).tolist()) <= {0.0, 1.0}


def test_batches_are_seeded(dataset_dir) -> None:
    def first_batches(seed: int):
        it = iter(make_loader(dataset_dir, batch_size=3, seed=seed))
        return [next(it) for _ in range(2)]

    a, b, c = first_batches(3), first_batches(3), first_batches(4)
    for x, y in zip(a, b):
        for k in x:
            assert torch.equal(x[k], y[k]), k
    assert not torch.equal(a[0]["index"], c[0]["index"])


def test_sampler_covers_every_sample_each_epoch() -> None:
    s = RandomViewSampler(10, seed=1)
    e0, e1 = list(s), list(s)
    assert sorted(i for i, _ in e0) == list(range(10))
    assert [i for i, _ in e0] != [i for i, _ in e1]  # a new order per epoch
    assert [d for _, d in e0 + e1] == list(range(20))  # every draw its own augmentation
    with pytest.raises(ConfigError):
        RandomViewSampler(0)


def test_augmentation_ranges_and_background(dataset_dir) -> None:
    cfg = AugmentConfig(brightness=0.3, contrast=0.2, saturation=0.25, hue=0.05)
    ds = StudioTrainingDataset(dataset_dir, cfg, seed=9, multiview=False)
    plain = StudioTrainingDataset(dataset_dir, NONE, multiview=False)
    f = np.stack([cfg.draw(np.random.default_rng(np.random.SeedSequence([9, d])))
                  for d in range(200)])
    np.testing.assert_allclose(ds[(0, 7)]["augment"].numpy(), f[7], rtol=1e-6)
    lo = np.array([0.7, 0.8, 0.75, -0.05]) - 1e-6
    hi = np.array([1.3, 1.2, 1.25, 0.05]) + 1e-6
    assert ((f >= lo) & (f <= hi)).all()
    assert (f.max(axis=0) - f.min(axis=0) > 0.5 * (hi - lo)).all()  # the ranges are used
    s, p = ds[(5, 1)], plain[5]
    m = p["mask"][0] > 0
    assert torch.all(s["image"][:, ~m] == 0)
    assert not torch.equal(s["image"], p["image"])
    # without augmentation the stored crop comes back exactly
    raw = DatasetReader(dataset_dir).read(5, ("image",))["image"]
    assert torch.equal(p["image"], torch.from_numpy(raw).permute(2, 0, 1).float() / 255)


def test_brightness_alone_scales_the_foreground() -> None:
    img = np.random.default_rng(0).uniform(0.1, 0.7, (16, 16, 3)).astype(np.float32)
    mask = np.zeros((16, 16), bool)
    mask[4:12, 4:12] = True
    out = augment_foreground(img, mask, np.array([1.3, 1.0, 1.0, 0.0]))
    np.testing.assert_allclose(out[mask], img[mask] * np.float32(1.3), rtol=1e-6)
    assert (out[~mask] == 0).all()


def test_contrast_and_saturation_formulas() -> None:
    img = np.random.default_rng(2).uniform(0.3, 0.6, (8, 8, 3)).astype(np.float32)
    mask = np.ones((8, 8), bool)
    grey = img @ np.array([0.299, 0.587, 0.114], np.float32)
    out = augment_foreground(img, mask, np.array([1.0, 1.2, 1.0, 0.0]))
    np.testing.assert_allclose(out, (img - grey.mean()) * 1.2 + grey.mean(), atol=1e-6)
    out = augment_foreground(img, mask, np.array([1.0, 1.0, 0.5, 0.0]))
    np.testing.assert_allclose(out, grey[..., None] + 0.5 * (img - grey[..., None]), atol=1e-6)


def test_hue_matches_colorsys() -> None:
    """The HSV hue shift against Python's own colorsys, pixel by pixel."""
    img = np.random.default_rng(1).uniform(0, 1, (10, 10, 3)).astype(np.float32)
    mask = np.ones((10, 10), bool)
    for h in (-0.3, 0.05, 0.45):
        out = augment_foreground(img, mask, np.array([1.0, 1.0, 1.0, h]))
        for i, j in np.ndindex(10, 10):
            hh, ss, vv = colorsys.rgb_to_hsv(*img[i, j].astype(float))
            want = colorsys.hsv_to_rgb((hh + h) % 1.0, ss, vv)
            np.testing.assert_allclose(out[i, j], want, atol=1e-5)


def test_multiview_arrays(dataset_dir, sim_keypoints) -> None:
    ds = StudioTrainingDataset(dataset_dir, NONE)
    r = ds.reader
    k = int(r.table[np.searchsorted(r.frames, 3), 0])  # cam00 at frame 3
    s = ds[k]
    assert s["views"].tolist() == [True, True, False, True]
    assert torch.all(s["confidence"][2] == 0) and torch.all(s["dt"][2] == 0)
    kp = read_keypoints(sim_keypoints)
    row = kp.frame_index(3)
    ok = kp.confident()[row]
    for c in (0, 1, 3):
        np.testing.assert_allclose(s["keypoints"][c].numpy()[ok[c]], kp.uv[row, c][ok[c]],
                                   atol=1e-3)
        stored = r.read(int(r.table[np.searchsorted(r.frames, 3), c]), ("dt_crop",))["dt_crop"]
        crop = CropParams.from_array(stored)
        uv = np.array([[10.0, 20.0], [200.0, 150.0]])
        want = crop.image_to_crop(uv)
        got = s["dt_scale"][c].numpy() * uv + s["dt_offset"][c].numpy()
        np.testing.assert_allclose(got, want, atol=1e-4)  # float32
    # the input camera's keypoints in crop pixels
    crop = CropParams.from_array(s["input_crop"].numpy().astype(np.float64))
    want = crop.image_to_crop(kp.uv[row, 0][ok[0]])
    np.testing.assert_allclose(s["input_keypoints"].numpy()[ok[0]], want, atol=1e-3)


def test_batched_torch_augmentation_matches_the_per_sample_one() -> None:
    """augment_batch (torch, any device) against augment_foreground (numpy + OpenCV's HSV)."""
    rng = np.random.default_rng(3)
    B = 6
    img = rng.uniform(0, 1, (B, 32, 32, 3)).astype(np.float32)
    mask = rng.uniform(0, 1, (B, 32, 32)) < 0.7
    factors = np.stack([AugmentConfig().draw(rng) for _ in range(B)])
    factors[0] = [1.0, 1.0, 1.0, 0.0]  # identity
    want = np.stack([augment_foreground(img[b], mask[b], factors[b]) for b in range(B)])
    got = augment_batch(torch.from_numpy(img).permute(0, 3, 1, 2),
                        torch.from_numpy(mask[:, None].astype(np.float32)),
                        torch.from_numpy(factors)).permute(0, 2, 3, 1).numpy()
    np.testing.assert_allclose(got, want, atol=2e-5)  # float32 HSV round trip
    assert np.array_equal(got[0], np.where(mask[0][..., None], img[0], 0))


def test_deferred_augmentation_and_float16_dts(dataset_dir) -> None:
    a = StudioTrainingDataset(dataset_dir, AugmentConfig(), seed=4)[5]
    b = StudioTrainingDataset(dataset_dir, AugmentConfig(), seed=4, defer_augmentation=True,
                              dt_dtype=torch.float16)[5]
    assert b["dt"].dtype == torch.float16 and torch.equal(b["dt"].float(), a["dt"])
    assert torch.equal(a["augment"], b["augment"])
    later = augment_batch(b["image"][None], b["mask"][None], b["augment"][None])[0]
    torch.testing.assert_close(later, a["image"], atol=2e-5, rtol=0)
