"""Green-screen keying and distance transforms: from recorded frames to the masks and the
cropped distance-transform images DeepCap's silhouette loss reads (docs/keying.md)."""

from capture.keying.background import (
    BackgroundConfig,
    BackgroundModel,
    background_from_plates,
    estimate_background,
)
from capture.keying.matte import KeyConfig, KeyResult, key_frame, suppress_spill
from rig.geometry.distance_crops import CropParams, distance_transform, distance_transform_crop

__all__ = ["BackgroundConfig", "BackgroundModel", "CropParams", "KeyConfig", "KeyResult",
           "background_from_plates", "distance_transform", "distance_transform_crop",
           "estimate_background", "key_frame", "suppress_spill"]
