"""``studio session``: verification and repair (:mod:`capture.session.verify`) and export
(:mod:`capture.session.export`) of session folders. The format, its reader and writer are
:mod:`rig.formats.session` (docs/session-format.md); the names below are re-exported from there
for the keying command."""

from rig.formats.session import (
    CameraInfo,
    FrameRecord,
    Session,
    SessionWriter,
    open_session,
)

__all__ = ["CameraInfo", "FrameRecord", "Session", "SessionWriter", "open_session"]
