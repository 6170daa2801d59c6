"""The articulated consensus of tracked parts (nodegraph/nodes/track_articulate.py).

A made-up three-part chain (a torso-like block, a thigh hinged at a hip, a shin hinged
at a knee) moves by known rotations about known pivots; its tracks are exact polygons,
so every answer is known.  The cases: the pivots come back from the keys; an exact set
of tracks is left as it is; a middle part followed confidently to the wrong place is
put back between its neighbours; a leaf gone astray is pulled back to its joint;
keys and lost frames are untouched; an affine track keeps its shape; nothing depends
on the pixel scale.
"""

from __future__ import annotations

import numpy as np
import pytest

from nodegraph.nodes import track_articulate as A
from nodegraph.nodes import tracking as T


def rot_about(c, ang):
    c = np.asarray(c, float)
    ca, sa = np.cos(ang), np.sin(ang)
    M = np.array([[ca, -sa], [sa, ca]])
    H = np.eye(3)
    H[:2, :2] = M
    H[:2, 2] = c - M @ c
    return H


def strip(a, b, width):
    """A 6-vertex strip from a to b, running 15% past both ends (a roto artist's)."""
    a, b = np.asarray(a, float), np.asarray(b, float)
    d = (b - a) / np.linalg.norm(b - a)
    n = np.array([-d[1], d[0]]) * width / 2
    a2, b2, m = a - 0.15 * (b - a), b + 0.15 * (b - a), (a + b) / 2
    return np.array([a2 + n, m + n, b2 + n, b2 - n, m - n, a2 - n])


HIP, KNEE = np.array([100.0, 100.0]), np.array([100.0, 160.0])
BODY = np.array([[80, 40], [120, 40], [122, 108], [78, 108]], float)
THIGH = strip(HIP, KNEE, 18)
SHIN = strip(KNEE, KNEE + (0, 60), 14)


def chain(n=40, scale=1.0):
    """Exact polygons of the chain over n frames: the body sways and drifts, the thigh
    swings about the hip, the shin about the knee."""
    out = {"body": [], "thigh": [], "shin": []}
    for t in range(n):
        Hb = np.array([[1, 0, 0.8 * t], [0, 1, 3 * np.sin(t / 5)], [0, 0, 1.0]]) @ \
            rot_about(HIP + (0, -30), 0.05 * np.sin(t / 7))
        Ht = Hb @ rot_about(HIP, 0.5 * np.sin(t / 6))
        Hs = Ht @ rot_about(KNEE, -0.6 * np.sin(t / 4) ** 2)
        out["body"].append(T.apply_warp(Hb, BODY))
        out["thigh"].append(T.apply_warp(Ht, THIGH))
        out["shin"].append(T.apply_warp(Hs, SHIN))
    return {k: np.array(v) * scale for k, v in out.items()}


def run(polys, key_frames=(0, 6)):
    keys = {f: {k: polys[f][k].copy() for k in key_frames} for f in polys}
    nb = T.feature_neighbours(keys)
    meet = T.feature_joints(keys, nb)
    return A.articulate_tracks(polys, keys, nb, meet)


def vertex_err(a, b):
    return np.linalg.norm(a - b, axis=-1).mean(-1)


def near_end(poly):
    """The strip's joint end (``strip``'s ``a``)."""
    a2, b2 = poly[[0, 5]].mean(0), poly[[2, 3]].mean(0)
    return a2 + 0.15 / 1.3 * (b2 - a2)


def test_pivots_come_back_from_the_keys_and_the_chain_is_a_tree():
    truth = chain()
    _, _, joints = run(truth)
    got = {frozenset((f, g)): (x, k, src) for f, g, x, k, src in joints}
    assert set(got) == {frozenset(("body", "thigh")), frozenset(("thigh", "shin"))}

    x, k, src = got[frozenset(("body", "thigh"))]
    assert src == "keys" and np.linalg.norm(x - near_end(truth["thigh"][k])) < 0.3
    x, k, src = got[frozenset(("thigh", "shin"))]
    assert src == "keys" and np.linalg.norm(x - near_end(truth["shin"][k])) < 0.3


def test_exact_tracks_are_left_as_they_are():
    truth = chain()
    new, weights, _ = run(truth)
    for f in truth:
        # (the pivots' prior, where the polygons meet, moves them by a few 1e-3 px)
        assert vertex_err(new[f], truth[f]).max() < 1e-2
        assert weights[f].min() > 0.99


def test_a_middle_part_followed_to_the_wrong_place_is_put_back_between_its_joints():
    truth = chain()
    bad = {f: p.copy() for f, p in truth.items()}
    for t in range(8, 20):
        # the thigh shrinks onto a patch of its own texture and turns (dark shorts on a
        # dark tree): confident, wrong
        c = bad["thigh"][t].mean(0)
        bad["thigh"][t] = (bad["thigh"][t] - c) @ (0.6 * np.array([[np.cos(0.4), -np.sin(0.4)],
                                                                   [np.sin(0.4), np.cos(0.4)]])).T + c
    before = vertex_err(bad["thigh"][8:20], truth["thigh"][8:20]).mean()
    new, weights, _ = run(bad)
    after = vertex_err(new["thigh"][8:20], truth["thigh"][8:20])
    assert before > 10
    # fixed by hip and knee: the similarity through two exact points is exact
    assert after.max() < 0.05
    assert weights["thigh"][8:20].max() < 0.1
    for f in ("body", "shin"):
        assert vertex_err(new[f], truth[f]).max() < 0.05


def test_a_leaf_gone_astray_is_pulled_back_to_its_joint():
    truth = chain()
    bad = {f: p.copy() for f, p in truth.items()}
    bad["shin"][12] = bad["shin"][12] + (25.0, -10.0)
    new, _, _ = run(bad)
    # the shin's own turn is kept and it hangs from the knee again: exact here
    assert vertex_err(new["shin"][12], truth["shin"][12]) < 0.05
    assert vertex_err(new["thigh"][12], truth["thigh"][12]) < 0.05


def test_keys_and_lost_frames_are_untouched():
    truth = chain()
    bad = {f: p.copy() for f, p in truth.items()}
    bad["shin"][8] = np.nan
    bad["thigh"][9] = bad["thigh"][9] + 30
    new, _, _ = run(bad)
    assert np.array_equal(new["thigh"][6], bad["thigh"][6])
    assert np.array_equal(new["thigh"][0], bad["thigh"][0])
    assert np.isnan(new["shin"][8]).all()
    # with the shin lost at 8 the thigh there has only its hip: it stays as measured
    assert vertex_err(new["thigh"][8], truth["thigh"][8]) < 0.05
    # at 9 both joints are there again: the thigh moved 30 px off is put back
    assert vertex_err(new["thigh"][9], truth["thigh"][9]) < 0.05


def test_an_affine_track_keeps_its_own_shape():
    truth = chain()
    bad = {f: p.copy() for f, p in truth.items()}
    c = truth["shin"][15].mean(0)
    shear = np.array([[1.0, 0.2], [0.0, 1.0]])
    bad["shin"][15] = (truth["shin"][15] - c) @ shear.T + c + (20.0, 0.0)
    new, _, _ = run(bad)
    # the correction is a similarity: the sheared shape comes through, moved
    D = T.fit_warp(bad["shin"][15], new["shin"][15], "similarity")
    assert np.abs(T.apply_warp(D, bad["shin"][15]) - new["shin"][15]).max() < 1e-9
    # and hangs from the knee again
    assert np.linalg.norm(near_end(new["shin"][15]) - near_end(truth["shin"][15])) < 2.0


@pytest.mark.parametrize("scale", [0.5, 2.0])
def test_the_same_correction_at_any_pixel_scale(scale):
    truth = chain()
    bad = {f: p.copy() for f, p in truth.items()}
    for t in range(5, 20):
        bad["thigh"][t] = bad["thigh"][t] + (12.0 * np.sin(t), 7.0)
    ref, _, _ = run(bad)
    scaled, _, _ = run({f: p * scale for f, p in bad.items()})
    for f in bad:
        assert np.allclose(scaled[f] / scale, ref[f], atol=1e-6, equal_nan=True)


def test_one_key_frame_takes_the_pivots_from_the_tracks():
    truth = chain()
    bad = {f: p.copy() for f, p in truth.items()}
    for t in (7, 8, 9):
        bad["thigh"][t] = bad["thigh"][t] + (15.0, -9.0)
    new, _, joints = run(bad, key_frames=(0,))
    assert {src for *_, src in joints} == {"tracks"}
    for t in (7, 8, 9):
        assert vertex_err(new["thigh"][t], truth["thigh"][t]) < 0.05


def test_a_part_never_tracked_takes_no_real_joints_place():
    truth = chain()
    polys = dict(truth)
    # a fourth part touching the body and the thigh at the keys, lost everywhere else
    # (a far limb hidden behind the near one): no evidence of a joint
    lost = np.full_like(truth["thigh"], np.nan)
    lost[[0, 6]] = truth["thigh"][[0, 6]] + (6.0, 0.0)
    polys["far"] = lost
    bad = {f: p.copy() for f, p in polys.items()}
    for t in range(8, 20):
        bad["thigh"][t] = bad["thigh"][t] + (12.0, -5.0)
    new, _, joints = run(bad)
    assert {frozenset(j[:2]) for j in joints} == {frozenset(("body", "thigh")),
                                                  frozenset(("thigh", "shin"))}
    assert vertex_err(new["thigh"][8:20], truth["thigh"][8:20]).max() < 0.05


def test_a_held_trunk_keeps_its_scale_when_every_neighbour_says_it_shrank():
    """``held``: a body measured exactly, and an arm at its top and the leg at its
    bottom all measured as if it had shrunk by 20% (the real shot's torso, its limbs
    hung from a shirt pulled in at the shoulders and up at the hips): the plain
    consensus overrules the body and shrinks it; held, the body keeps its measured
    scale (and here its place) and the limbs are moved to meet it."""
    truth = chain()
    neck = np.array([100.0, 42.0])
    truth["arm"] = np.array([T.apply_warp(
        T.fit_warp(truth["body"][0], truth["body"][t], "similarity")
        @ rot_about(neck, 0.4 * np.sin(t / 5)), strip(neck, neck + (0, -50), 14))
        for t in range(len(truth["body"]))])
    bad = {f: p.copy() for f, p in truth.items()}
    for t in range(8, 20):
        c = truth["body"][t].mean(0)
        for f in ("arm", "thigh", "shin"):
            bad[f][t] = (bad[f][t] - c) * 0.8 + c
    keys = {f: {k: bad[f][k].copy() for k in (0, 6)} for f in bad}
    nb = T.feature_neighbours(keys)
    meet = T.feature_joints(keys, nb)

    def body_scales(new):
        return np.array([T.warp_scale(T.fit_warp(truth["body"][t], new["body"][t],
                                                 "similarity")) for t in range(8, 20)])

    plain, _, _ = A.articulate_tracks(bad, keys, nb, meet)
    assert np.abs(body_scales(plain) - 0.8).max() < 0.01
    held, _, _ = A.articulate_tracks(bad, keys, nb, meet, {"body": A.JOINT_WEIGHT})
    assert np.abs(body_scales(held) - 1.0).max() < 1e-3
    assert vertex_err(held["body"][8:20], truth["body"][8:20]).max() < 0.05
    # the arm is hung from the body as it is: nearer its truth than as measured
    assert (vertex_err(held["arm"][8:20], truth["arm"][8:20]).max()
            < vertex_err(bad["arm"][8:20], truth["arm"][8:20]).min())
