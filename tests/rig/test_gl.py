"""rig.gl: a headless context that survives torch's later import of triton (rig/gl.py)."""

from __future__ import annotations

import subprocess
import sys
import textwrap

_SCRIPT = textwrap.dedent("""
    import numpy as np
    from rig.gl import standalone_context
    ctx = standalone_context()
    prog = ctx.program(
        vertex_shader="#version 330\\nin vec2 p; void main() { gl_Position = vec4(p, 0, 1); }",
        fragment_shader="#version 330\\nout vec4 c; void main() { c = vec4(1); }")
    vao = ctx.simple_vertex_array(prog, ctx.buffer(np.array([-1, -1, 1, -1, 0, 1], "f4")), "p")
    fbo = ctx.simple_framebuffer((16, 16))
    fbo.use()
    vao.render()
    img = np.frombuffer(fbo.read(), np.uint8).reshape(16, 16, 3)
    import torchvision  # torch._dynamo -> triton: crashed here when Mesa's LLVM came first
    print(int((img > 0).any(-1).sum()))
""")


def test_rendering_then_importing_torchvision_does_not_crash():
    """A triangle over half of a 16 x 16 target, then torchvision in the same process (a
    test session, or a notebook that builds a template and then trains)."""
    r = subprocess.run([sys.executable, "-c", _SCRIPT], capture_output=True, text=True,
                       timeout=300)
    assert r.returncode == 0, (r.returncode, r.stderr[-2000:])
    covered = int(r.stdout.split()[-1])
    assert 100 <= covered <= 156, covered  # the triangle covers half the 256 pixels
