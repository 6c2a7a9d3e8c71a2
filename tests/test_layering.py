"""The layering rule, read from the source (no import runs): product code never imports the
simulator. Modules under ``rig`` (outside ``rig/sim``), ``calibrate``, ``capture`` and ``deepcap``
import neither ``rig.sim`` nor anything under it, at module level or inside a function, by an
``import`` statement or ``importlib.import_module`` with a literal name. What the product needs
of a simulated studio lives in product modules the simulator builds on (the simulated driver,
:mod:`rig.drivers.simulated`; the renderer, :mod:`rig.render`); tests and benchmarks may use the
simulator. ``tests/rig/test_report.py`` checks the same rule on a whole run of ``studio report``.
"""

from __future__ import annotations

import ast
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PRODUCT = ("rig", "calibrate", "capture", "deepcap")
SIMULATOR = "rig.sim"


def _module_name(path: Path) -> str:
    parts = list(path.relative_to(ROOT).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def _product_modules() -> list[Path]:
    paths = [p for pkg in PRODUCT for p in sorted((ROOT / pkg).rglob("*.py"))]
    return [p for p in paths if not _is_simulator(_module_name(p))]


def _is_simulator(module: str) -> bool:
    return module == SIMULATOR or module.startswith(SIMULATOR + ".")


def imported_modules(source: str, module: str, *, is_package: bool) -> list[tuple[int, str]]:
    """(line, absolute module name) of every import in ``source``: ``import a.b``,
    ``from a.b import c`` (as ``a.b`` and ``a.b.c``, since ``c`` may be a submodule), relative
    imports resolved against ``module``, and ``importlib.import_module("a.b")`` with a literal."""
    package = module if is_package else module.rpartition(".")[0]
    found = []
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                anchor = package.split(".")[:len(package.split(".")) - node.level + 1]
                base = ".".join([*anchor, base] if base else anchor)
            found.append((node.lineno, base))
            found += [(node.lineno, f"{base}.{alias.name}") for alias in node.names]
        elif (isinstance(node, ast.Call) and isinstance(node.func, ast.Attribute | ast.Name)
              and (node.func.attr if isinstance(node.func, ast.Attribute) else node.func.id)
              == "import_module"
              and node.args and isinstance(node.args[0], ast.Constant)
              and isinstance(node.args[0].value, str)):
            found.append((node.lineno, node.args[0].value))
    return found


def test_the_scan_sees_every_kind_of_import():
    source = ("import rig.sim.boards\nfrom rig.sim import render\nfrom rig import sim\n"
              "def f():\n    from ..sim.boards import x\n"
              "import importlib\nimportlib.import_module('rig.sim.cli')\n")
    names = {name for _, name in imported_modules(source, "rig.cli.demo", is_package=False)}
    assert {"rig.sim.boards", "rig.sim", "rig.sim.render", "rig.sim.cli"} <= names
    assert sum(_is_simulator(n) for _, n in
               imported_modules("from rig import simulated_thing, sim\n", "x", is_package=False)
               ) == 1
    assert not any(_is_simulator(n) for _, n in
                   imported_modules("from rig.simx import a\nimport rig.simulation\n", "x",
                                    is_package=False))


def test_there_is_product_code_to_scan():
    names = {_module_name(p) for p in _product_modules()}
    assert {"rig.drivers.simulated.hardware", "capture.record.drivers", "rig.render"} <= names
    assert not any(_is_simulator(n) for n in names)


@pytest.mark.parametrize("package", PRODUCT)
def test_product_code_never_imports_the_simulator(package):
    bad = []
    for path in _product_modules():
        module = _module_name(path)
        if module.split(".")[0] != package:
            continue
        for line, name in imported_modules(path.read_text(encoding="utf-8"), module,
                                           is_package=path.name == "__init__.py"):
            if _is_simulator(name):
                bad.append(f"{path.relative_to(ROOT)}:{line} imports {name}")
    assert not bad, ("product code imports the simulator; move what it needs into a product "
                     "module that rig/sim imports instead:\n" + "\n".join(bad))
