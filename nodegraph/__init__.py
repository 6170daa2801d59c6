"""nodegraph: cartoon timing for live-action footage, as a node graph.

Public API::

    import nodegraph as ng
    g = ng.Graph()
    scene = g.add("SyntheticScene", scene="metronome", length=100)
    piv = g.add("EstimatePivots", id="pivots", method="motion_field", interval=25)
    g.connect(scene, "tracks", piv, "tracks")
    pivots = g.evaluate(piv, "pivots")
    g.save("my.json"); g2 = ng.load("my.json")
    ng.run("my.json", frames="1001-1010")
"""

import logging as _logging

from .errors import NodegraphError
from .graph.types import (Frames, Image, Joint, FeatureRef, PivotPair, Pivots, Poses,
                          Skeleton, TimeMap, Tracks, Tree)

__version__ = "0.1.0"

# A library's logger: its records reach the handlers a program configures (the CLI's,
# a farm's), and without any are dropped, not printed by logging's last resort beside
# the UserWarning each node warning also is (every warning was printed twice).
_logging.getLogger("nodegraph").addHandler(_logging.NullHandler())

__all__ = ["NodegraphError", "Frames", "Image", "Joint", "FeatureRef", "PivotPair",
           "Pivots", "Poses", "Skeleton", "TimeMap", "Tracks", "Tree", "Graph", "load",
           "run", "registry"]


def __getattr__(name):
    # The engine loads every node family (entry points) on first use of the registry,
    # so that `import nodegraph.graph.types` stays light for workers and algorithm tests.
    if name in ("Graph", "load", "run", "registry"):
        from .graph import graph as _graph
        _graph.registry()
        return {"Graph": _graph.Graph, "load": _graph.load, "run": _graph.run,
                "registry": _graph.registry}[name]
    raise AttributeError(name)
