"""The simulator renders with the suite's one renderer, :mod:`rig.render`.

This module only keeps the old import path for the benchmarks in ``bench/``
(``bench_render.py``, ``bench_keying.py``); new code imports :mod:`rig.render`.
"""

from rig.render import Mesh, Renderer

__all__ = ["Mesh", "Renderer"]
