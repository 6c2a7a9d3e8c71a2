"""Moved to :mod:`rig.formats.frames` (the one home of frame input: image folders, sessions,
videos); this name stays while callers move."""

from rig.formats.frames import (  # noqa: F401
    ImageFolderSource,
    SessionSource,
    VideoSource,
    check_image_sizes,
    is_session,
    open_frames,
)
