"""Loaded by every Python process started with this folder on ``PYTHONPATH`` (the command and
the workers it spawns): reports each path under a ``ground_truth`` folder that the process
opens, lists or reads with OpenCV, one line per access, into ``$STUDIO_TRUTH_AUDIT/<pid>.log``.

``sys.addaudithook`` sees Python's ``open`` (numpy, YAML and every ``Path.read_*`` go through
it), ``os.listdir``, ``os.scandir`` and ``glob.glob``. ``cv2.imread`` decodes in C without an
audit event, so the ``cv2`` package is wrapped as it is imported. A stat (``Path.exists``) is
not a read and is not reported. See tests/rig/truth_audit.py.
"""

from __future__ import annotations

import os
import sys

_DIR = os.environ.get("STUDIO_TRUTH_AUDIT")
_MARK = os.sep + "ground_truth"
_EVENTS = ("open", "os.listdir", "os.scandir", "glob.glob", "cv2.imread")


def _install(log_dir: str) -> None:
    import importlib.abc
    import importlib.machinery

    fd = os.open(os.path.join(log_dir, f"{os.getpid()}.log"),
                 os.O_WRONLY | os.O_CREAT | os.O_APPEND, 0o644)

    def hook(event: str, args: tuple) -> None:
        if event not in _EVENTS or not args:
            return
        target = args[0]
        if target is None or isinstance(target, int):
            return  # a file descriptor (os.fdopen, listdir of an fd): opened by path before
        try:
            path = os.path.abspath(os.fsdecode(target))
        except (TypeError, ValueError):
            return
        if _MARK + os.sep in path + os.sep:
            mode = args[1] if event == "open" and len(args) > 1 else None
            os.write(fd, f"{event}\t{mode}\t{path}\n".encode("utf-8", "surrogateescape"))

    def patch_cv2(module) -> None:
        read = getattr(module, "imread", None)
        if read is None or getattr(read, "_truth_audit", False):
            return

        def imread(filename, *args, **kwargs):
            sys.audit("cv2.imread", filename)
            return read(filename, *args, **kwargs)

        imread._truth_audit = True  # type: ignore[attr-defined]
        module.imread = imread

    class Cv2Loader(importlib.abc.Loader):
        def __init__(self, inner) -> None:
            self.inner = inner

        def create_module(self, spec):
            return self.inner.create_module(spec)

        def exec_module(self, module) -> None:
            self.inner.exec_module(module)
            patch_cv2(sys.modules.get("cv2", module))

        def __getattr__(self, name: str):
            return getattr(self.inner, name)

    class Cv2Finder(importlib.abc.MetaPathFinder):
        def find_spec(self, name, path, target=None):
            # cv2's package __init__ imports its native module under the same name: only the
            # outer (package) import is wrapped
            if name != "cv2" or hasattr(sys, "OpenCV_LOADER"):
                return None
            spec = importlib.machinery.PathFinder.find_spec(name, path)
            if spec is not None and spec.loader is not None:
                spec.loader = Cv2Loader(spec.loader)
            return spec

    if "cv2" in sys.modules:
        patch_cv2(sys.modules["cv2"])
    sys.meta_path.insert(0, Cv2Finder())
    sys.addaudithook(hook)


if _DIR:
    _install(_DIR)
