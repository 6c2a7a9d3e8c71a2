"""2D keypoints of the recordings (docs/keypoints.md): detectors (MediaPipe Pose, OpenPose JSON
import, the simulator's truth), the keypoints.npz format, and the filters that clean them
(confidence threshold, multi-view left/right swap fixing and consistency, gap filling, zero-phase
temporal filtering)."""

from rig.formats.keypoints import (
    CONFIDENCE_THRESHOLD,
    LANDMARK_NAMES,
    Keypoints,
    read_keypoints,
    write_keypoints,
)

__all__ = ["CONFIDENCE_THRESHOLD", "LANDMARK_NAMES", "Keypoints", "read_keypoints",
           "write_keypoints"]
