"""Capture: synchronized multi-camera recording (:mod:`capture.record`), the ``studio session``
tools (:mod:`capture.session`: verify, repair, export; the format itself is
:mod:`rig.formats.session`), keying, keypoints, the template and the training set."""
