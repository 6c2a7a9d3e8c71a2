"""DeepCap training sets (docs/dataset-format.md): :mod:`capture.dataset.build` turns a recording,
its masks and keypoints into memory-mapped shards of input crops, mask and distance-transform
crops, keypoints and crop cameras; :mod:`deepcap.data.loader` reads them back as torch
samples with the paper's augmentation (imports torch)."""

from capture.dataset.build import DATASET_FORMAT, DatasetConfig, build_dataset

__all__ = ["DATASET_FORMAT", "DatasetConfig", "build_dataset"]
