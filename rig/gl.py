"""The one way the suite opens a headless OpenGL context (EGL), for the suite's renderer
(:mod:`rig.render`: the simulator's frames and the template's depth passes alike).

Mesa's software driver (llvmpipe, the usual EGL on a machine without a GPU driver) loads the
system's ``libLLVM``. Triton's ``libtriton.so``, which torch imports with ``torch._dynamo``
(torchvision does so on import), carries its own LLVM; loaded *after* Mesa's, its static
initialisers register into the system LLVM's option table and crash the process (SIGSEGV in
``llvm::cl::Option::addArgument``). Loaded first, both coexist. So a context is only created
once triton, when it is installed, is loaded.
"""

from __future__ import annotations

import importlib
import importlib.util
from typing import Any

from rig.errors import StudioError


def _load_triton_first() -> None:
    try:
        if importlib.util.find_spec("triton") is not None:
            importlib.import_module("triton")
    except Exception:  # noqa: BLE001 - a broken triton install only loses the safeguard
        pass


def standalone_context(require: int = 330) -> Any:
    """A headless moderngl context (EGL); StudioError with the packages to install when EGL
    is missing."""
    import moderngl

    _load_triton_first()
    try:
        # moderngl's stub types the keyword settings as one dict; backend is a string
        return moderngl.create_standalone_context(backend="egl",  # type: ignore[arg-type]
                                                  require=require)
    except Exception as err:  # moderngl raises plain Exception for EGL failures
        raise StudioError(f"cannot create a headless OpenGL (EGL) context: {err}; install "
                          "Mesa's EGL (libegl1, libgl1-mesa-dri) or a GPU driver") from err
