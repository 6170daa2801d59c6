"""Small graph-building helpers for the chains every analysis starts with.

::

    import nodegraph as ng
    from nodegraph.recipes import add_doll_analysis

    g = ng.Graph()
    scene = g.add("SyntheticScene", scene="walker")
    ids = add_doll_analysis(g, scene)          # pivots -> structure -> fit
    poses = g.evaluate(ids["fit"], "poses")
"""

from __future__ import annotations


def add_doll_analysis(graph, source: str, port: str = "tracks", pivots: str = "pivots",
                      structure: str = "structure", fit: str = "fit",
                      **params) -> dict[str, str]:
    """Add EstimatePivots -> RecoverStructure -> FitPose fed by ``source.port`` (Tracks).

    The three nodes get the ids ``pivots``, ``structure`` and ``fit`` (override with
    the keyword arguments of those names); their params go in ``params_pivots``,
    ``params_structure`` and ``params_fit``, e.g.
    ``add_doll_analysis(g, "scene", params_fit={"method": "nelder_mead"})``.
    Returns ``{"pivots": id, "structure": id, "fit": id}``.
    """
    p = graph.add("EstimatePivots", id=pivots, **params.get("params_pivots", {}))
    s = graph.add("RecoverStructure", id=structure, **params.get("params_structure", {}))
    f = graph.add("FitPose", id=fit, **params.get("params_fit", {}))
    graph.connect(source, port, p, "tracks")
    graph.connect(source, port, s, "tracks")
    graph.connect(p, "pivots", s, "pivots")
    graph.connect(source, port, f, "tracks")
    graph.connect(s, "skeleton", f, "skeleton")
    return {"pivots": p, "structure": s, "fit": f}
