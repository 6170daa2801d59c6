"""add_doll_analysis wires pivots -> structure -> fit as the examples and benchmarks use it."""

import nodegraph as ng
from nodegraph.recipes import add_doll_analysis


def test_doll_analysis_chain_recovers_the_metronome():
    g = ng.Graph()
    scene = g.add("SyntheticScene", id="scene", scene="metronome", length=40,
                  width=320, height=180)
    ids = add_doll_analysis(g, scene, params_fit={"method": "least_squares"})
    assert ids == {"pivots": "pivots", "structure": "structure", "fit": "fit"}
    assert g.input_edges("fit") == {"tracks": ("scene", "tracks"),
                                    "skeleton": ("structure", "skeleton")}
    skeleton = g.evaluate(ids["structure"], "skeleton")
    assert [t.root for t in skeleton.trees] == ["body"]
    assert [(j.parent, j.child) for j in skeleton.trees[0].joints] == [("body", "beater")]
    poses = g.evaluate(ids["fit"], "poses")
    assert poses.labels[-1] == "beater.theta" and len(poses.frames) == 40
