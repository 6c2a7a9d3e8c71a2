"""The character builder: from T-pose photos to a rigged subject folder (``studio template``).

- :mod:`capture.template.reconstruct` photo set, input checks, sparse COLMAP points
- :mod:`capture.template.hull`        distance-based visual hull, silhouette checks
- :mod:`capture.template.surface_refinement` the hull moved towards the true surface, using:
- :mod:`capture.template.limb_prior`  round cross-sections of limbs seen side-on
- :mod:`capture.template.hem_closing` the unseen underside of a skirt closed at its hem
- :mod:`capture.template.photo_consistency` patch NCC along the normals, visibility
- :mod:`capture.template.cleanup`     remeshing, closedness, texture and vertex colours
- :mod:`capture.template.character`   skeleton fitting, skinning, labels
- :mod:`capture.template.skeletool_io` the DeepCap / DynaCap datasets' Skeletool files
- :mod:`capture.template.report`      accuracy measures and the report picture
- :mod:`capture.template.cli`         ``build_template`` and the ``studio template`` command

docs/character-builder.md describes the method and its figures.
"""
