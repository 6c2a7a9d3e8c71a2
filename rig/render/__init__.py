"""Headless OpenGL rendering of triangle meshes into calibrated cameras: the one renderer of the
suite, used by the simulator (studio frames, calibration boards, ground truth) and by the
product (the template's visibility and silhouettes, report pictures).

- :mod:`rig.render.mesh`: :class:`Mesh` (vertices, faces, texture or vertex colours) and the
  sRGB encoding;
- :mod:`rig.render.matrices`: OpenGL clip matrices for OpenCV cameras and shadow-map views;
- :mod:`rig.render.pinhole`: :class:`PinholeRenderer`, one GL context rendering into ideal
  pinhole canvases: shaded colour with camera z and face ids, or camera depth alone;
- :mod:`rig.render.renderer`: :class:`Renderer`, the same for real cameras, lens distortion
  included (the exact inverse lens map), and :func:`landmark_visibility`.
"""

from rig.render.matrices import opencv_clip_from_camera, perspective_look_at
from rig.render.mesh import Mesh, linear_to_srgb, srgb_to_linear
from rig.render.pinhole import Draw, PinholeRenderer, Shading
from rig.render.renderer import (
    PinholeLayers,
    PinholeView,
    Renderer,
    RenderResult,
    landmark_visibility,
)

__all__ = ["Draw", "Mesh", "PinholeLayers", "PinholeRenderer", "PinholeView", "RenderResult",
           "Renderer", "Shading", "landmark_visibility", "linear_to_srgb",
           "opencv_clip_from_camera", "perspective_look_at", "srgb_to_linear"]
