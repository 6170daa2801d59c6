"""RefineTracks: the doll-constrained second tracking pass, against SyntheticScene truth.

A small contraption (320x180, 10 frames, keys at the first and last frame) with a
first pass that is the truth except for one part turned 25 degrees about its joint (its
children with it) at the middle frames: a confident wrong track, like the real shot's
black shorts.  The refined tracks must bring it back onto the truth.
"""

from __future__ import annotations

import numpy as np
import pytest

import nodegraph as ng
from nodegraph.errors import NodegraphError
from nodegraph.graph.types import Skeleton, Tracks
from nodegraph.nodes import track_refine as R
from nodegraph.nodes.pose import _rot, tree_transforms
from nodegraph.nodes.synthetic import synthetic_scene

W, H, LENGTH = 320, 180, 10
TURN = np.radians(25)
TURNED = range(3, LENGTH - 3)


class _Ctx:
    """The few ctx services RefineTracks uses, for calling compute() directly."""

    def __init__(self, cls, params):
        self.params = {p.name: params.get(p.name, p.default) for p in cls.params}
        self.node_id = "refine"

    def error(self, msg):
        return NodegraphError(f"node '{self.node_id}' (RefineTracks): {msg}")

    def warn(self, msg):
        pass

    def progress(self, it, total=None, desc=None):
        return it


def run_node(plate, tracks, skeleton, keys=None, **params):
    cls = ng.registry()["RefineTracks"]
    return cls().compute(_Ctx(cls, params), plate=plate, tracks=tracks,
                         skeleton=skeleton, keys=keys)["tracks"]


def subtree(skeleton: Skeleton, part: str) -> set:
    out, grew = {part}, True
    while grew:
        grew = False
        for tree in skeleton.trees:
            for j in tree.joints:
                if j.parent in out and j.child not in out:
                    out.add(j.child)
                    grew = True
    return out


def turned_first_pass(scene, part: str) -> Tracks:
    """The truth, with ``part`` and what hangs from it turned by TURN about its joint
    (where the parent puts the joint at each frame) at the TURNED frames; confidence 1
    at the keys and 0.9 elsewhere (the first pass is sure of itself)."""
    truth, sk, poses = scene["tracks"], scene["truth_skeleton"], scene["truth_poses"]
    tree = next(t for t in sk.trees if part in sk.preorder(t))
    joint = next(j for j in tree.joints if j.child == part)
    A, b = tree_transforms(sk, tree, poses.values, poses.labels)[joint.parent]
    polys = {f: truth.polygons[f].copy() for f in truth.features}
    for t in TURNED:
        p = A[t] @ joint.pivot + b[t]
        for f in subtree(sk, part):
            polys[f][t] = (polys[f][t] - p) @ _rot(TURN).T + p
    keyed = np.isin(np.arange(LENGTH), [0, LENGTH - 1])
    conf = {f: np.where(keyed, 1.0, 0.9) for f in truth.features}
    return Tracks(truth.frames, truth.image_size, polys, truth.layers, conf)


@pytest.fixture(scope="module")
def scene():
    return synthetic_scene("contraption", LENGTH, 1, W, H, 0.0, 0, 6, None,
                           key_frames=[1, LENGTH])


@pytest.fixture(scope="module")
def refined(scene):
    first = turned_first_pass(scene, "yellow")
    return first, run_node(scene["frames"], first, scene["truth_skeleton"], scene["keys"])


def vertex_error(a, b):
    return np.linalg.norm(a - b, axis=-1).mean(-1)


def test_a_part_turned_about_its_joint_comes_back(scene, refined):
    """yellow (and pink hanging from it) turned 25 degrees: 10-22 px off in the first
    pass.  Refined, within 0.5 px of the truth at every frame: the plate is clean, so
    the aligned texture pins each part to a small fraction of a pixel (0.04-0.11 px
    measured), and 0.5 px is far below any wrong basin (the turn moves pink's vertices
    by 20 px)."""
    first, out = refined
    truth = scene["tracks"]
    for f in ("yellow", "pink"):
        before = vertex_error(first.polygons[f], truth.polygons[f])[list(TURNED)]
        after = vertex_error(out.polygons[f], truth.polygons[f])
        assert before.min() > 5.0, f
        assert np.isfinite(after).all() and after.max() < 0.5, (f, after)


def test_parts_the_first_pass_had_right_stay_right(scene, refined):
    _, out = refined
    truth = scene["tracks"]
    for f in ("base", "white", "red"):
        err = vertex_error(out.polygons[f], truth.polygons[f])
        assert err.max() < 0.5, (f, err)


def test_keys_are_passed_exactly_with_confidence(scene, refined):
    _, out = refined
    keys = scene["keys"]
    for f in keys.features:
        for row in (0, LENGTH - 1):
            assert np.array_equal(out.polygons[f][row], keys.polygons[f][row])
            assert out.confidence[f][row] == 1.0
        c = out.confidence[f]
        assert np.isfinite(c).all() and ((c >= 0) & (c <= 1)).all()
    # the turned part keeps a real score where the refinement put it back
    assert np.nanmean(out.confidence["pink"][list(TURNED)]) > 0.5


def test_keys_default_to_the_first_pass_frames_of_confidence_one(scene, refined):
    first, _ = refined
    k = R.tracks_keys(first, None)
    assert all(sorted(v) == [0, LENGTH - 1] for v in k.values())


def test_a_skeleton_feature_missing_from_the_tracks_is_one_error_line(scene):
    truth = scene["tracks"]
    partial = Tracks(truth.frames, truth.image_size,
                     {f: p for f, p in truth.polygons.items() if f != "pink"},
                     {f: l for f, l in truth.layers.items() if f != "pink"})
    with pytest.raises(NodegraphError) as e:
        run_node(scene["frames"], partial, scene["truth_skeleton"], scene["keys"])
    msg = str(e.value)
    assert "\n" not in msg and "refine" in msg and "pink" in msg


def test_replace_lost_fills_only_what_the_first_pass_lost(scene):
    """replace="lost": the first pass lost pink at three frames and has yellow turned
    25 degrees (confidently wrong) in the middle.  Pink's lost frames come from the
    doll's fit, within 0.5 px of the truth; every frame the first pass reports, yellow's
    wrong ones too, is passed through unchanged with its confidence."""
    first = turned_first_pass(scene, "yellow")
    truth = scene["tracks"]
    lost = [2, 5, 6]
    polys = {f: first.polygons[f].copy() for f in first.features}
    conf = {f: first.confidence[f].copy() for f in first.features}
    polys["pink"][lost] = np.nan
    conf["pink"][lost] = 0.0
    first = Tracks(first.frames, first.image_size, polys, first.layers, conf)
    out = run_node(scene["frames"], first, scene["truth_skeleton"], scene["keys"],
                   replace="lost")
    err = vertex_error(out.polygons["pink"], truth.polygons["pink"])[lost]
    assert err.max() < 0.5, err
    assert (out.confidence["pink"][lost] > 0.5).all()
    for f in first.features:
        seen = np.isfinite(first.polygons[f]).all(axis=(1, 2))
        assert np.array_equal(out.polygons[f][seen], first.polygons[f][seen]), f
        assert np.array_equal(out.confidence[f][seen], first.confidence[f][seen]), f
    # yellow stays as the first pass had it: turned off the truth
    assert vertex_error(out.polygons["yellow"], truth.polygons["yellow"])[list(TURNED)].min() > 5


def test_replace_lost_with_nothing_lost_passes_the_first_pass_through_unfitted(scene,
                                                                               monkeypatch):
    """replace="lost" on a first pass that reports every part at every frame: the
    tracks come back as they are, and the doll is not fitted (minutes on a real shot)."""
    first = turned_first_pass(scene, "yellow")

    def no_fit(*a, **k):
        raise AssertionError("fitted with nothing to fill")
    monkeypatch.setattr(R, "refine_tracks", no_fit)
    out = run_node(scene["frames"], first, scene["truth_skeleton"], scene["keys"],
                   replace="lost")
    for f in first.features:
        assert np.array_equal(out.polygons[f], first.polygons[f])
        assert np.array_equal(out.confidence[f], first.confidence[f])
