"""Generic checks over every registered node type of the package.

Each builds at its defaults, is documented (docstring, every port and param), and its
hash is valid: perturbing any param changes its hash, and nothing upstream.
"""

from __future__ import annotations

import pytest

import nodegraph as ng
from nodegraph.graph.evaluate import Evaluator
from nodegraph.graph.node import PARAM_KINDS

REGISTRY = {k: v for k, v in ng.registry().items() if v.__module__.startswith("nodegraph.")}
TYPES = sorted(REGISTRY)


def test_the_catalogue_holds_the_contract_nodes():
    expected = {"ReadImages", "ReadTracks", "ReadSkeleton", "ReadPivots", "ReadPoses",
                "SyntheticScene", "EstimatePivots", "RecoverStructure", "FitPose",
                "PoseToTracks", "Anticipate", "Exaggerate", "OverridePose", "TimeMap",
                "Retime", "BackgroundPlate", "Retexture", "FuturistComposite",
                "OverlayTracks", "WriteImages", "WriteImage", "WriteTracks",
                "WriteSkeleton", "WritePoses", "WritePivots", "PlotPoses",
                "PlotPoseSpace", "PlotPivots", "CartoonFilter"}
    missing = expected - set(REGISTRY)
    assert not missing, f"node types not registered: {sorted(missing)}"


_PATHS = ("x.dat", "x.exr", "x.####.exr", "x.png", "x.json", "x.csv")


def _required_params(cls):
    """A value for each required param, the first of a few candidates its checks take
    (a path param may insist on an extension)."""
    out = {}
    for p in cls.params:
        if p.required:
            candidates = {"path": _PATHS, "str": ("x",), "frames": ("1-2",), "int": (1,),
                          "float": (1.0,), "bool": (True,), "json": ([],)}[p.kind]
            for value in candidates:
                try:
                    p.check(value, cls.type_name)
                except Exception:
                    continue
                out[p.name] = value
                break
            else:
                out[p.name] = candidates[0]     # let the test report the refusal
    return out


@pytest.mark.parametrize("type_name", TYPES)
def test_node_builds_at_defaults_and_is_documented(type_name):
    cls = REGISTRY[type_name]
    assert cls.doc(), f"{type_name} has no docstring"
    for decl in (*cls.inputs, *cls.outputs, *cls.params):
        assert decl.doc and decl.doc.strip(), f"{type_name}.{decl.name} has no doc"
    for p in cls.params:
        assert p.kind in PARAM_KINDS
        if not p.required:
            p.check(p.default, type_name)   # defaults pass their own checks
    g = ng.Graph()
    g.add(type_name, id="n", **_required_params(cls))
    assert set(g.resolved_params("n")) == {p.name for p in cls.params}


def _perturbed(p):
    v = p.default
    if p.choices:
        others = [c for c in p.choices if c != v]
        return others[0] if others else None
    if p.kind == "bool":
        return not v
    if p.kind == "int":
        base = v if v is not None else (p.min if p.min is not None else 1)
        cand = base + 1
        if p.max is not None and cand > p.max:
            cand = base - 1
        return int(cand)
    if p.kind == "float":
        base = v if v is not None else (p.min if p.min is not None else 0.5)
        cand = base + 0.25 if p.max is None or base + 0.25 <= p.max else base - 0.25
        if p.min is not None and cand < p.min:
            cand = (p.min + (p.max if p.max is not None else p.min + 1)) / 2
        return float(cand)
    if p.kind in ("str", "path"):
        return (v or "x") + "_other" if p.validate is None else None
    if p.kind == "frames":
        return "1-3"
    if p.kind == "json":       # another JSON value; a param's own check may refuse it
        for cand in ([], "x", [{"feature": "x", "frames": "1-2"}], 1.5):
            if cand != v:
                try:
                    p.check(cand, "test")
                    return cand
                except Exception:
                    continue
    return None


@pytest.mark.parametrize("type_name", TYPES)
def test_every_param_changes_the_hash(type_name):
    cls = REGISTRY[type_name]
    g = ng.Graph()
    n = g.add(type_name, id="n", **_required_params(cls))
    base = Evaluator(g).node_hash(n)
    checked = []
    for p in cls.params:
        new = _perturbed(p)
        if new is None or new == p.default:
            continue
        try:
            p.check(new, "test")
        except Exception:
            continue
        g2 = ng.Graph()
        g2.add(type_name, id="n", **{**_required_params(cls), p.name: new})
        assert Evaluator(g2).node_hash("n") != base, f"{type_name}.{p.name} is not hashed"
        checked.append(p.name)
    assert checked or not cls.params, f"{type_name}: no param could be perturbed"


# one tiny source per port type, to feed any input (hashing needs no computing)
from nodegraph.graph.node import Node, Output, Param  # noqa: E402
from nodegraph.graph.types import PORT_TYPES  # noqa: E402

SOURCES = {}
for _name, _type in PORT_TYPES.items():
    SOURCES[_name] = type(f"ContractSource{_name}", (Node,), {
        "__doc__": f"A {_name} source for the contract tests.",
        "__module__": __name__,
        "outputs": (Output("value", _type, "the value"),),
        "params": (Param("seed", "int", 0, "changes the hash only"),),
    }).type_name


@pytest.mark.parametrize("type_name", [t for t in TYPES if REGISTRY[t].inputs])
def test_every_input_changes_the_hash_and_nothing_upstream(type_name):
    cls = REGISTRY[type_name]

    def build(perturbed=None):
        g = ng.Graph()
        for inp in cls.inputs:
            g.add(SOURCES[inp.type_name], id=f"src_{inp.name}",
                  seed=1 if inp.name == perturbed else 0)
        g.add(type_name, id="n", **_required_params(cls))
        for inp in cls.inputs:
            g.connect(f"src_{inp.name}", "value", "n", inp.name)
        ev = Evaluator(g)
        return {node: ev.node_hash(node) for node in g.nodes}

    base = build()
    for inp in cls.inputs:
        h = build(perturbed=inp.name)
        assert h["n"] != base["n"], f"{type_name}.{inp.name} is not hashed"
        others = {k: v for k, v in h.items() if k not in ("n", f"src_{inp.name}")}
        assert others == {k: base[k] for k in others}, "an upstream hash moved"
