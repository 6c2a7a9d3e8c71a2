"""Names that become file and folder names: camera names (``OUT/<camera>/``), the file names a
manifest points to (``model.yaml``'s ``posenet.safetensors``), a model's subject folder.

Such a name must be exactly one path component, so that ``folder / name`` stays inside
``folder`` whatever the file that held the name says: not empty, not ``.`` or ``..``, no ``/``
or ``\\`` (an absolute path holds ``/``), no NUL or other control character (a newline in a
name breaks every one-line message), at most 255 bytes of UTF-8 (the Linux file-name limit).
Anything else (spaces, ``:``, non-ASCII letters) is left to the user. The session format has a
stricter rule of its own (:func:`rig.formats.session.check_name`).
"""

from __future__ import annotations

from rig.errors import ConfigError

MAX_NAME_BYTES = 255
"""NAME_MAX of Linux file systems."""


def name_problem(name: object) -> str | None:
    """Why ``name`` cannot be one file or folder name inside a folder; ``None`` when it can."""
    if not isinstance(name, str):
        return f"expected a string, got {type(name).__name__}"
    if not name:
        return "a name cannot be empty"
    if name in (".", ".."):
        return f"{name!r} is not a name but a folder reference"
    if "/" in name or "\\" in name:
        return "a name cannot hold '/' or '\\' (it would leave its folder)"
    if any(ord(ch) < 32 or ord(ch) == 127 for ch in name):
        return "a name cannot hold NUL, newline or other control characters"
    if len(name.encode("utf-8", errors="surrogatepass")) > MAX_NAME_BYTES:
        return f"a name has at most {MAX_NAME_BYTES} bytes"
    return None


def check_plain_name(name: object, what: str) -> str:
    """``name`` if it is one plain path component (module docstring); otherwise
    :class:`ConfigError` naming ``what`` (e.g. ``"camera name"``) and the value."""
    problem = name_problem(name)
    if problem is not None:
        raise ConfigError(f"{what} {name!r} cannot be used as a file or folder name: {problem}")
    return name  # type: ignore[return-value]
