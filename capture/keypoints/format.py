"""Moved to :mod:`rig.formats.keypoints` (``keypoints.npz`` is read by the studio side and by
deepcap's inference alike); this name stays while callers move."""

from rig.formats.keypoints import *  # noqa: F401,F403
from rig.formats.keypoints import (  # noqa: F401
    CONFIDENCE_THRESHOLD,
    KEYPOINTS_FORMAT,
    LANDMARK_NAMES,
    LIMB_GROUPS,
    N_LANDMARKS,
    SOURCE_DETECTED,
    SOURCE_INTERPOLATED,
    SOURCE_MISSING,
    SOURCE_REPROJECTED,
    Keypoints,
    read_keypoints,
    write_keypoints,
)
