"""Moved to :mod:`rig.geometry.distance_crops` (the DeepCap distance-transform crops, used by
the dataset builder and by deepcap's fine-tuning alike); this name stays while callers move."""

from rig.geometry.distance_crops import *  # noqa: F401,F403
from rig.geometry.distance_crops import (  # noqa: F401
    DT_SIZE,
    CropParams,
    crop_for_mask,
    distance_transform,
    distance_transform_crop,
    sample_crop,
    signed_distance,
)
