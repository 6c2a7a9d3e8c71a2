"""File formats: one boundary module per external format, each an exact-inverse pair.

- :mod:`rig.formats.studio`   the suite's ``calibration.yaml`` (``studio-calibration/1``)
- :mod:`rig.formats.opencv`   OpenCV FileStorage YAML
- :mod:`rig.formats.colmap`   COLMAP ``cameras.txt`` / ``images.txt`` and pycolmap Reconstruction
- :mod:`rig.formats.mrcal_model` mrcal ``.cameramodel``
- :mod:`rig.formats.skeletool` the Skeletool ``.calibration`` of the DeepCap / DynaCap datasets
- :mod:`rig.formats.qualisys` Qualisys (QTM) ``.qca.txt`` calibration exports
- :mod:`rig.formats.session` recorded sessions: chunked frames, per-frame index, manifest (docs/session-format.md)
- :mod:`rig.formats.subject` the subject folder (``studio-subject/1``): template, skeleton, skinning, graph
"""
