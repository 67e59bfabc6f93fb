"""The layering rule, read from every module's syntax tree (imports inside functions count).

``analysis`` is the bottom and imports none of the other three packages; ``can_bridge`` and
``drake_systems`` import ``analysis`` only; ``pals_cli`` composes all. pydrake only in
``drake_systems``, python-can/cantools only in ``can_bridge``, click/rich only in ``pals_cli``,
pandas/matplotlib only in ``analysis``; no ``_private`` name imported from another module.
A literal ``importlib.import_module("x")`` / ``__import__("x")`` counts as an import of x.
``KNOWN`` lists the violations still being removed; it may only shrink (a stale entry fails).
"""

from __future__ import annotations

import ast
from dataclasses import dataclass
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[1]
PACKAGES = ("analysis", "can_bridge", "drake_systems", "pals_cli")
#: the packages of this project each package may import (its own is always allowed)
ALLOWED = {
    "analysis": frozenset(),
    "can_bridge": frozenset({"analysis"}),
    "drake_systems": frozenset({"analysis"}),
    "pals_cli": frozenset(PACKAGES),
}
#: third-party top-level modules confined to one package
CONFINED = {
    "pydrake": "drake_systems",
    "can": "can_bridge",
    "cantools": "can_bridge",
    "click": "pals_cli",
    "rich": "pals_cli",
    "pandas": "analysis",
    "matplotlib": "analysis",
}

#: Violations still being removed, "file: imported" exactly as :func:`check_source` names them.
#: Only ever delete entries: the test fails on a violation missing here and on an entry that no
#: longer occurs.
KNOWN: frozenset[str] = frozenset()


@dataclass(frozen=True)
class Violation:
    path: str  #: file relative to the repository, "/"-separated
    line: int
    imported: str  #: the module (or "module:name" for a private name)
    why: str

    @property
    def key(self) -> str:
        return f"{self.path}: {self.imported}"

    def __str__(self) -> str:
        return f"{self.path}:{self.line}: imports {self.imported} ({self.why})"


def _module_name(path: str) -> str:
    parts = path[: -len(".py")].split("/")
    if parts[-1] == "__init__":
        parts = parts[:-1]
    return ".".join(parts)


def _resolve(node: ast.ImportFrom, path: str) -> str:
    """The absolute module of ``from X import ...`` (relative imports resolved from path)."""
    if not node.level:
        return node.module or ""
    package = _module_name(path).split(".")
    if not path.endswith("__init__.py"):
        package = package[:-1]
    base = package[: len(package) - (node.level - 1)]
    return ".".join(base + ([node.module] if node.module else []))


def _literal_import(node: ast.Call) -> str | None:
    """The module of ``importlib.import_module("x")`` / ``import_module("x")`` / ``__import__``."""
    func = node.func
    name = func.attr if isinstance(func, ast.Attribute) else getattr(func, "id", None)
    if name not in ("import_module", "__import__") or not node.args:
        return None
    arg = node.args[0]
    literal = isinstance(arg, ast.Constant) and isinstance(arg.value, str)
    if literal and not arg.value.startswith("."):
        return arg.value
    return None


def _private(name: str) -> bool:
    return name.startswith("_") and not (name.startswith("__") and name.endswith("__"))


def imports_of(source: str, path: str) -> list[tuple[int, str, list[str]]]:
    """Every import in source as ``(line, module, names imported from it)``."""
    found = []
    for node in ast.walk(ast.parse(source, filename=path)):
        if isinstance(node, ast.Import):
            found += [(node.lineno, alias.name, []) for alias in node.names]
        elif isinstance(node, ast.ImportFrom):
            found.append((node.lineno, _resolve(node, path), [a.name for a in node.names]))
        elif isinstance(node, ast.Call):
            module = _literal_import(node)
            if module is not None:
                found.append((node.lineno, module, []))
    return sorted(found)


def _dotted(node: ast.AST) -> str | None:
    """``a.b.c`` of a Name / Attribute chain, else None."""
    if isinstance(node, ast.Name):
        return node.id
    if isinstance(node, ast.Attribute):
        head = _dotted(node.value)
        return None if head is None else f"{head}.{node.attr}"
    return None


def reach_ins(source: str, path: str, modules: frozenset[str]) -> list[tuple[int, str, str]]:
    """``(line, module, name)`` of every ``module._name`` / ``getattr(module, "_name")`` where
    module is one of ``modules`` (this project's) bound by an import in source."""
    tree = ast.parse(source, filename=path)
    bound: dict[str, str] = {}  # local dotted name -> module
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            for a in node.names:
                if a.asname:
                    bound[a.asname] = a.name
                else:
                    parts = a.name.split(".")
                    for k in range(1, len(parts) + 1):
                        bound[".".join(parts[:k])] = ".".join(parts[:k])
        elif isinstance(node, ast.ImportFrom):
            base = _resolve(node, path)
            for a in node.names:
                if f"{base}.{a.name}" in modules:
                    bound[a.asname or a.name] = f"{base}.{a.name}"
    found = []
    for node in ast.walk(tree):
        target, name = None, None
        if isinstance(node, ast.Attribute):
            target, name = _dotted(node.value), node.attr
        elif (
            isinstance(node, ast.Call)
            and isinstance(node.func, ast.Name)
            and node.func.id in ("getattr", "hasattr", "setattr")
            and len(node.args) >= 2
            and isinstance(node.args[1], ast.Constant)
            and isinstance(node.args[1].value, str)
        ):
            target, name = _dotted(node.args[0]), node.args[1].value
        module = bound.get(target) if target else None
        if module in modules and _private(name):
            found.append((node.lineno, module, name))
    return sorted(set(found))


def check_source(source: str, path: str, modules: frozenset[str] = frozenset()) -> list[Violation]:
    """The violations of the rule in one module's source; path is relative to the repository,
    ``modules`` the project's module names (for private names reached through a module)."""
    package = path.split("/")[0]
    if package not in PACKAGES:
        raise ValueError(f"{path} is in none of {PACKAGES}")
    own = _module_name(path)
    out = []
    for line, module, names in imports_of(source, path):
        top = module.split(".")[0]
        if top in PACKAGES and top != package and top not in ALLOWED[package]:
            out.append(Violation(path, line, module, f"{package} may not import {top}"))
        if top in CONFINED and CONFINED[top] != package:
            out.append(Violation(path, line, module, f"{top} only in {CONFINED[top]}"))
        if module != own:
            for name in names:
                if _private(name):
                    out.append(Violation(path, line, f"{module}:{name}", "private name"))
        for part in module.split(".")[1:]:
            if _private(part) and top in PACKAGES and not own.startswith(module):
                out.append(Violation(path, line, module, "private module"))
                break
    for line, module, name in reach_ins(source, path, modules):
        if module != own:
            out.append(Violation(path, line, f"{module}:{name}", "private name reached"))
    return out


def project_modules(root: Path = ROOT) -> frozenset[str]:
    """Every module and package name of the four packages."""
    names = set()
    for package in PACKAGES:
        for file in (root / package).rglob("*.py"):
            names.add(_module_name(file.relative_to(root).as_posix()))
    return frozenset(names)


def check_tree(root: Path = ROOT) -> list[Violation]:
    modules = project_modules(root)
    out = []
    for package in PACKAGES:
        for file in sorted((root / package).rglob("*.py")):
            rel = file.relative_to(root).as_posix()
            out += check_source(file.read_text(encoding="utf-8"), rel, modules)
    return out


# ------------------------------------------------------------------------------------------
# the checker on small sources, so that it can fail


def _keys(source: str, path: str) -> list[str]:
    return [v.key for v in check_source(source, path)]


def _keys_m(source: str, path: str, modules: frozenset[str]) -> list[str]:
    return [v.key for v in check_source(source, path, modules)]


def test_bottom_layer_imports_no_other_package():
    src = "import numpy\nfrom analysis.errors import ConfigError\n"
    src += "from drake_systems.rig import Rig\n"
    (v,) = check_source(src, "analysis/x.py")
    assert (v.line, v.imported) == (3, "drake_systems.rig")
    assert str(v).startswith("analysis/x.py:3: imports drake_systems.rig")


def test_imports_inside_functions_and_plain_imports_count():
    src = "def f():\n    if True:\n        import can_bridge.bus as b\n    return b\n"
    assert _keys(src, "analysis/x.py") == ["analysis/x.py: can_bridge.bus"]
    assert _keys(src, "drake_systems/x.py") == ["drake_systems/x.py: can_bridge.bus"]
    assert _keys(src, "pals_cli/x.py") == []


def test_middle_layers_import_analysis_only():
    src = "from analysis.schema import TIME\nfrom drake_systems import hinf\n"
    assert _keys(src, "can_bridge/x.py") == ["can_bridge/x.py: drake_systems"]
    assert _keys(src, "drake_systems/x.py") == []
    assert _keys("import can_bridge.dbc\n", "drake_systems/y.py") == [
        "drake_systems/y.py: can_bridge.dbc"
    ]


def test_third_party_libraries_are_confined():
    src = "import pandas as pd\nfrom pydrake.systems.framework import LeafSystem\nimport can\n"
    src += "import click\nfrom matplotlib import pyplot\nimport cantools.database\nimport rich\n"
    # pals_cli: pandas, pydrake, can, matplotlib, cantools
    assert len(check_source(src, "pals_cli/x.py")) == 5
    assert [v.imported for v in check_source(src, "analysis/x.py")] == [
        "pydrake.systems.framework",
        "can",
        "click",
        "cantools.database",
        "rich",
    ]
    assert len(check_source(src, "drake_systems/x.py")) == 6
    assert len(check_source(src, "can_bridge/x.py")) == 5
    # a module named like a confined one inside a package is not the library
    assert _keys("from analysis import can\nimport canopen\n", "drake_systems/x.py") == []


def test_private_names_from_other_modules():
    src = "from can_bridge.logfiles.mcap_format import _MAGIC, MAGIC\n"
    src += "from __future__ import annotations\n"
    assert _keys(src, "can_bridge/x.py") == [
        "can_bridge/x.py: can_bridge.logfiles.mcap_format:_MAGIC"
    ]
    assert _keys("from can_bridge.logfiles import __version__\n", "can_bridge/x.py") == []
    assert _keys("from analysis._kernel import run\n", "analysis/x.py") == [
        "analysis/x.py: analysis._kernel"
    ]


def test_private_names_reached_through_a_module():
    mods = frozenset({"drake_systems", "drake_systems.diagram", "drake_systems.hinf"})
    src = "from drake_systems import diagram, hinf as H\nimport drake_systems.hinf\n"
    src += "def f(x):\n    getattr(diagram, '_register', None)()\n    H._design(x)\n"
    src += "    drake_systems.hinf._cache.clear()\n    diagram.SCHEMES\n    x._own\n"
    assert _keys_m(src, "pals_cli/x.py", mods) == [
        "pals_cli/x.py: drake_systems.diagram:_register",
        "pals_cli/x.py: drake_systems.hinf:_design",
        "pals_cli/x.py: drake_systems.hinf:_cache",
    ]
    # its own private names, and a name that is no module, are not reach-ins
    assert (
        _keys_m("import drake_systems.hinf\ndrake_systems.hinf._x\n", "drake_systems/hinf.py", mods)
        == []
    )
    assert (
        _keys_m("from drake_systems.hinf import design\ndesign._x\n", "pals_cli/y.py", mods) == []
    )


def test_relative_and_literal_imports_are_resolved():
    assert _keys("from ..drake_systems import rig\n", "can_bridge/x.py") == [
        "can_bridge/x.py: drake_systems"
    ]
    assert _keys("from . import _helper\n", "can_bridge/sub/x.py") == [
        "can_bridge/sub/x.py: can_bridge.sub:_helper"
    ]
    # a package's own __init__ may gather its private modules
    assert _keys("from . import _helper\n", "can_bridge/sub/__init__.py") == []
    src = "import importlib\nm = importlib.import_module('drake_systems.simulate')\n"
    src += "n = __import__('pydrake')\nk = importlib.import_module(name)\n"
    assert _keys(src, "analysis/x.py") == [
        "analysis/x.py: drake_systems.simulate",
        "analysis/x.py: pydrake",
    ]


def test_files_outside_the_packages_are_refused():
    with pytest.raises(ValueError):
        check_source("import pydrake\n", "tests/x.py")


# ------------------------------------------------------------------------------------------
# the repository


def test_repository_follows_the_layering_rule():
    violations = check_tree()
    new = [str(v) for v in violations if v.key not in KNOWN]
    stale = sorted(KNOWN - {v.key for v in violations})
    assert not new, "imports against the layering rule:\n" + "\n".join(new)
    assert not stale, "KNOWN lists violations that no longer occur (delete them):\n" + "\n".join(
        stale
    )
