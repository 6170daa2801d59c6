"""The package's layers import only downwards: nodes -> io -> graph (engine and types),
all of them -> errors; the command line and recipes sit on top of everything."""

from __future__ import annotations

import ast
import os

import nodegraph

PACKAGE = os.path.dirname(os.path.abspath(nodegraph.__file__))
#: layer of each subpackage, lowest first; nodegraph.errors is below them all
LAYERS = {"nodegraph.errors": -1, "nodegraph.graph": 0, "nodegraph.io": 1,
          "nodegraph.nodes": 2}


def layer_of(module: str) -> int | None:
    for prefix, n in LAYERS.items():
        if module == prefix or module.startswith(prefix + "."):
            return n
    return None      # the top: nodegraph itself, cli, recipes


def module_name(path: str) -> str:
    rel = os.path.relpath(path, os.path.dirname(PACKAGE))[:-3].replace(os.sep, ".")
    return rel[:-len(".__init__")] if rel.endswith(".__init__") else rel


def imported_modules(source: str, module: str, is_package: bool) -> list[tuple[int, str]]:
    """(line, absolute module) of every import in ``source``, functions' included; a
    ``from X import name`` of a submodule counts as that submodule."""
    out = []
    package = module if is_package else module.rpartition(".")[0]
    for node in ast.walk(ast.parse(source)):
        if isinstance(node, ast.Import):
            out += [(node.lineno, a.name) for a in node.names]
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package.split(".")
                base = base[:len(base) - (node.level - 1)]
                target = ".".join(base + ([node.module] if node.module else []))
            else:
                target = node.module or ""
            out.append((node.lineno, target))
            out += [(node.lineno, f"{target}.{a.name}") for a in node.names
                    if os.path.exists(os.path.join(os.path.dirname(PACKAGE),
                                                   *f"{target}.{a.name}".split("."))) or
                    os.path.exists(os.path.join(os.path.dirname(PACKAGE),
                                                *f"{target}.{a.name}".split(".")) + ".py")]
    return out


def upward_imports(source: str, module: str, is_package: bool = False) -> list[str]:
    mine = layer_of(module)
    if mine is None:
        return []
    bad = []
    for line, target in imported_modules(source, module, is_package):
        if not target.startswith("nodegraph."):
            continue      # the root package is every module's parent, imported already
        theirs = layer_of(target)
        if theirs is None or theirs > mine:
            bad.append(f"{module}:{line} imports {target}")
    return bad


def test_no_module_imports_a_layer_above_its_own():
    bad = []
    for folder, _, files in os.walk(PACKAGE):
        for name in files:
            if name.endswith(".py"):
                path = os.path.join(folder, name)
                with open(path, encoding="utf-8") as f:
                    bad += upward_imports(f.read(), module_name(path),
                                          name == "__init__.py")
    assert not bad, "upward imports:\n" + "\n".join(bad)


def test_the_check_sees_upward_imports_in_any_form():
    assert upward_imports("from ..nodes.pose import pose_labels", "nodegraph.io.datafiles")
    assert upward_imports("def f():\n    from .. import nodes\n", "nodegraph.graph.graph")
    assert upward_imports("import nodegraph.io.exr", "nodegraph.graph.evaluate")
    assert upward_imports("from nodegraph import cli", "nodegraph.nodes.sinks")
    assert upward_imports("from .graph import types", "nodegraph.errors")
    assert not upward_imports("from ..graph.types import Tracks\nfrom ..errors import "
                              "NodegraphError", "nodegraph.io.datafiles")
    assert not upward_imports("from . import sources", "nodegraph.nodes", is_package=True)
