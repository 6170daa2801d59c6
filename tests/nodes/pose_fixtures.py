"""Shared by the pose-editing tests (anticipate, exaggerate, plots): a stand-in for the
evaluator's ctx and a small hand-built skeleton."""

import numpy as np

from nodegraph.errors import NodegraphError
from nodegraph.graph.types import FeatureRef, Joint, Skeleton, Tree


class Ctx:
    """The little of the evaluator's ctx a node's compute needs: its params (defaults
    filled in) and ``error``."""

    def __init__(self, cls, **params):
        self.params = {p.name: p.default for p in cls.params}
        self.params.update(params)
        self.node_id = "n"

    def error(self, msg):
        return NodegraphError(f"{self.node_id}: {msg}")


def chain_skeleton():
    """torso -> arm; torso -> thigh -> shin -> foot (10 px square references)."""
    sq = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    feats = {n: FeatureRef(sq + off) for n, off in
             [("torso", (100, 100)), ("arm", (100, 80)), ("thigh", (100, 120)),
              ("shin", (100, 140)), ("foot", (100, 160))]}
    joints = (Joint("torso", "arm", [105, 100]), Joint("torso", "thigh", [105, 120]),
              Joint("thigh", "shin", [105, 140]), Joint("shin", "foot", [105, 160]))
    return Skeleton((Tree("torso", joints),), feats, frame1=1001, image_size=(320, 240))
