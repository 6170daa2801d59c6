"""Pivot estimation (thesis 7.2) and its quality terms (7.3, eq. 7.22-7.24).

The synthetic data is built here: a limb A hinged at a known pivot on a body B, A's
angle oscillating, and B itself moving by a similarity (rotation, scale, translation)
so the pivot must be found in B's frame-1 coordinates, not in world coordinates.
"""

from __future__ import annotations

import importlib.util
import math
import os

import numpy as np
import pytest

from nodegraph.errors import InputDataError, NodegraphError
from nodegraph.graph.types import Tracks
from nodegraph.nodes import pivots as P

BODY = np.array([[60, 50], [200, 50], [200, 110], [130, 140], [60, 110]], float)
LIMB = np.array([[0, -10], [50, -12.5], [110, -8], [110, 8], [50, 12.5], [0, 10]], float)
PIVOT = np.array([185.0, 85.0])              # in B's frame-1 coordinates (inside B)


def _rotate(points, angle, about):
    c, s = np.cos(angle), np.sin(angle)
    d = points - about
    return np.stack([c * d[..., 0] - s * d[..., 1], s * d[..., 0] + c * d[..., 1]], -1) + about


def body_motion(frames, moving=True):
    """B's world similarity per frame (identity at frame 1): (scale, angle, shift)."""
    t = np.arange(frames)
    if not moving:
        return np.ones(frames), np.zeros(frames), np.zeros((frames, 2))
    scale = 1 + 0.1 * np.sin(2 * np.pi * t / 70)
    angle = 0.4 * t / frames
    shift = np.stack([1.5 * t, 20 * np.sin(2 * np.pi * t / 50)], -1)
    return scale, angle, shift


def to_world(points, scale, angle, shift, about=np.array([130.0, 95.0])):
    """Apply B's per-frame similarity to (frames, n, 2) frame-1 points."""
    rotated = _rotate(points, angle[:, None], about)
    return (rotated - about) * scale[:, None, None] + about + shift[:, None, :]


def hinged_pair(frames=80, moving=True, amplitude=0.6, period=45.0, pivot=PIVOT):
    """(a, b): A swings about ``pivot`` on B; B moves by a similarity."""
    t = np.arange(frames)
    theta = 0.9 + amplitude * np.sin(2 * np.pi * t / period)
    limb = LIMB - [10, 0] + pivot                        # pivot 10 px from the limb's end
    a_prime = _rotate(np.broadcast_to(limb, (frames, 6, 2)), theta[:, None], pivot)
    b1 = np.broadcast_to(BODY, (frames, 5, 2))
    scale, angle, shift = body_motion(frames, moving)
    return to_world(a_prime, scale, angle, shift), to_world(b1, scale, angle, shift)


def load_benchmark():
    path = os.path.join(os.path.dirname(__file__), "..", "..", "benchmarks", "pivot_noise.py")
    spec = importlib.util.spec_from_file_location("pivot_noise", path)
    mod = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(mod)
    return mod


# ----------------------------------------------------------------------------- exactness


@pytest.mark.parametrize("method", P.METHODS)
def test_every_method_recovers_the_pivot_exactly_without_noise(method):
    a, b = hinged_pair()
    est = P.estimate_pivot(a, b, method, interval=25)
    assert est.reliable, est.note
    assert np.linalg.norm(est.pivot - PIVOT) < 1e-6
    assert est.reference_index == 0
    if method not in ("joint_least_squares", "maximum_likelihood"):
        # every interval start (docs/thesis.md item 7), each exact too
        assert len(est.estimates) == 80 - 25
        assert np.abs(est.estimates - PIVOT).max() < 1e-6


@pytest.mark.parametrize("method", ["affine_svd", "motion_field", "joint_least_squares"])
def test_the_pivot_is_in_bs_frame1_coordinates_not_world(method):
    # B moves a lot: the world position of the joint at the last frame is far away
    a, b = hinged_pair()
    scale, angle, shift = body_motion(80)
    world_last = to_world(PIVOT[None, None], scale[-1:], angle[-1:], shift[-1:])[0, 0]
    assert np.linalg.norm(world_last - PIVOT) > 50
    est = P.estimate_pivot(a, b, method)
    assert np.linalg.norm(est.pivot - PIVOT) < 1e-6


def test_frame1_is_bs_first_usable_frame_when_b_is_missing_at_the_start():
    a, b = hinged_pair()
    b = b.copy()
    b[:4] = np.nan
    scale, angle, shift = body_motion(80)
    truth = to_world(PIVOT[None, None], scale[4:5], angle[4:5], shift[4:5])[0, 0]
    for method in ("affine_svd", "joint_least_squares"):
        est = P.estimate_pivot(a, b, method)
        assert est.reference_index == 4
        assert np.linalg.norm(est.pivot - truth) < 1e-6


@pytest.mark.parametrize("method", P.METHODS)
def test_frames_where_a_feature_is_missing_are_skipped(method):
    a, b = hinged_pair()
    a, b = a.copy(), b.copy()
    a[10:14] = np.nan
    b[30:33] = np.nan
    a[50, 2] = np.nan                                     # one lost vertex drops the frame
    est = P.estimate_pivot(a, b, method)
    assert est.reliable
    assert np.linalg.norm(est.pivot - PIVOT) < 1e-6
    assert not est.valid[[10, 11, 12, 13, 30, 31, 32, 50]].any()


@pytest.mark.parametrize("method, peak", [("bisector_hough", "bisector_hough_pivot"),
                                          ("circle_hough", "circle_hough_pivot")])
def test_accumulator_methods_are_exact_only_because_of_the_refinement(method, peak,
                                                                      monkeypatch):
    # the raw peak is on a grid of bins; the refinement makes it exact (docs/thesis.md item 7)
    a, b = hinged_pair()
    est = P.estimate_pivot(a, b, method)
    lo, size = P.accumulator_bounds(est.a_prime[:1], est.transforms.reference)
    assert size / 128 > 1e-3                              # bins are far coarser than 1e-6
    assert np.linalg.norm(est.pivot - PIVOT) < 1e-6
    # without the refinement the pivot is only as good as the grid
    unrefined = getattr(P, peak)
    monkeypatch.setattr(P, peak, lambda *args, **kw: unrefined(*args, **kw, iterations=0))
    raw = P.estimate_pivot(a, b, method).pivot
    assert 1e-6 < np.linalg.norm(raw - PIVOT) < size / 32


def test_lines_intersection_batched_and_single():
    normals = np.array([[[1.0, 0], [0, 1]], [[1.0, 0], [1.0, 0]]])   # crossing; parallel
    offsets = np.array([[3.0, -2.0], [1.0, 2.0]])
    got = P.lines_intersection(normals, offsets, np.ones((2, 2)))
    np.testing.assert_allclose(got[0], [3, -2])
    assert np.isnan(got[1]).all()
    np.testing.assert_allclose(P.lines_intersection(normals[0], offsets[0], np.ones(2)),
                               [3, -2])


# ----------------------------------------------------------------------------- weights


def test_rotation_weights():
    th = np.array([0.0, np.pi / 2, np.pi, 1e-9, np.nan])
    np.testing.assert_allclose(P.rotation_weights(th, "half_angle"),
                               [0, math.sin(np.pi / 4), 1, 0, 0], atol=1e-12)
    np.testing.assert_allclose(P.rotation_weights(th, "literal"), [0, 0, 0, 0, 0], atol=1e-12)
    np.testing.assert_allclose(P.rotation_weights(th, "inverse_variance"), [0, 1, 2, 0, 0],
                               atol=1e-12)
    np.testing.assert_allclose(P.rotation_weights(th, "uniform"), [0, 1, 1, 0, 0])
    with pytest.raises(ValueError):
        P.rotation_weights(th, "nope")


def test_weighted_mean_is_normalised_not_shrunk():
    # eq. 7.10 as printed, (1/N) Σ ω p, would give 0.5 * (100, 100) here
    est = np.array([[100.0, 100.0], [100.0, 100.0]])
    np.testing.assert_allclose(P.weighted_mean_pivot(est, np.array([0.5, 0.5])), [100, 100])
    assert P.weighted_mean_pivot(est, np.zeros(2)) is None


@pytest.mark.parametrize("weighting", P.WEIGHTINGS)
def test_every_weighting_is_exact_on_clean_data(weighting):
    a, b = hinged_pair()
    est = P.estimate_pivot(a, b, "motion_field", weighting=weighting)
    assert np.linalg.norm(est.pivot - PIVOT) < 1e-6


def test_interval_samples_every_start_and_stride():
    valid = np.ones(100, bool)
    assert len(P.interval_samples(valid, 25)) == 75       # the thesis's "74" is 75
    assert len(P.interval_samples(valid, 25, stride=5)) == 15
    three = P.interval_samples(valid, 25, samples=3)
    np.testing.assert_array_equal(three[0], [0, 12, 25])
    valid[30] = False
    idx = P.interval_samples(valid, 25)
    assert not np.isin(idx, 30).any()


# ----------------------------------------------------------------------------- degenerate


@pytest.mark.parametrize("method", P.METHODS)
@pytest.mark.parametrize("motion", ["translation", "scale", "still"])
def test_no_rotation_is_flagged_unreliable_not_crashed(method, motion):
    frames = 60
    t = np.arange(frames)[:, None, None]
    a = np.broadcast_to(LIMB + [150, 60], (frames, 6, 2)).copy()
    b = np.broadcast_to(BODY, (frames, 5, 2)).copy()
    if motion == "translation":
        a = a + t * np.array([1.0, 0.5])
    elif motion == "scale":
        c = a[0].mean(axis=0)
        a = (a - c) * (1 + 0.01 * t) + c
    est = P.estimate_pivot(a, b, method)
    assert not est.reliable
    assert est.note
    assert np.isfinite(est.pivot).all()
    assert np.isfinite(est.estimates).all()


def test_tiny_rotation_below_min_rotation_is_unreliable():
    a, b = hinged_pair(amplitude=0.01)
    est = P.estimate_pivot(a, b, "joint_least_squares", min_rotation=0.05)
    assert not est.reliable and "min_rotation" in est.note
    assert np.linalg.norm(est.pivot - PIVOT) < 1e-5      # still exact without noise


def test_fewer_than_three_vertices_is_an_error_naming_the_feature():
    a, b = hinged_pair()
    with pytest.raises(InputDataError, match="'stick'"):
        P.estimate_pivot(a[:, :2], b, "affine_svd", feature="stick", about="body")
    with pytest.raises(InputDataError, match="'body'"):
        P.estimate_pivot(a, b[:, :2], "joint_least_squares", feature="stick", about="body")


def test_collinear_vertices_are_an_error_naming_the_feature():
    a, b = hinged_pair()
    line = np.zeros((80, 4, 2))
    line[..., 0] = np.arange(4) * 10.0
    with pytest.raises(InputDataError, match="'rod'.*collinear"):
        P.estimate_pivot(a, line, "motion_field", feature="limb", about="rod")
    # collinear in a few frames only: those frames are skipped
    b = b.copy()
    b[5, :, 1] = 50.0
    est = P.estimate_pivot(a, b, "motion_field")
    assert not est.valid[5] and np.linalg.norm(est.pivot - PIVOT) < 1e-6


@pytest.mark.parametrize("method", P.METHODS)
def test_fewer_frames_than_the_interval(method):
    a, b = hinged_pair(frames=12)
    est = P.estimate_pivot(a, b, method, interval=25)
    if method in ("joint_least_squares", "maximum_likelihood"):
        # needs no interval: all 12 frames are fitted jointly
        assert est.reliable and np.linalg.norm(est.pivot - PIVOT) < 1e-6
    else:
        assert not est.reliable and "interval" in est.note
        assert np.isfinite(est.pivot).all()


@pytest.mark.parametrize("method", P.METHODS)
def test_a_feature_never_visible_is_unreliable(method):
    a, b = hinged_pair()
    a = np.full_like(a, np.nan)
    est = P.estimate_pivot(a, b, method)
    assert not est.reliable and np.isfinite(est.pivot).all()
    assert "usable in" in est.note and " 0 frames" in est.note
    # the placeholder: B's frame-1 centre, A being nowhere
    np.testing.assert_allclose(est.pivot, b[0].mean(axis=0))


def test_unknown_method_is_a_value_error():
    a, b = hinged_pair()
    with pytest.raises(ValueError):
        P.estimate_pivot(a, b, "nope")


# ----------------------------------------------------------------------------- quality


def test_quality_terms_of_a_true_joint_are_near_zero():
    a, b = hinged_pair()
    ab = P.estimate_pivot(a, b, "joint_least_squares")
    ba = P.estimate_pivot(b, a, "joint_least_squares")
    terms = P.pivot_quality_terms(a, b, ab.pivot, ba.pivot, k=0.1, mapping="similarity")
    assert terms.r1 < 1e-6 and terms.r2 < 1e-6 and terms.outside == 0
    assert terms.quality == pytest.approx(1.0, abs=1e-6)
    # the world pivot follows B
    scale, angle, shift = body_motion(80)
    world = to_world(PIVOT[None, None], scale, angle, shift)[:, 0]
    np.testing.assert_allclose(terms.world_pivot, world, atol=1e-6)


def test_quality_terms_penalise_a_wrong_pivot_and_a_pivot_outside():
    a, b = hinged_pair()
    ba = P.estimate_pivot(b, a, "affine_svd")
    wrong = PIVOT + [0, 60]                              # outside both polygons
    terms = P.pivot_quality_terms(a, b, wrong, ba.pivot)
    assert terms.r2 > 30 and terms.outside > 1 and terms.r1 > 0.1
    assert terms.quality < 0.01
    # without the reverse pivot r2 is left out and the joint is "A about B" alone
    good = P.pivot_quality_terms(a, b, PIVOT, None)
    assert math.isnan(good.r2) and good.quality == pytest.approx(1.0, abs=1e-6)
    far = P.pivot_quality_terms(a, b, wrong, None)
    assert far.outside > 20                               # 60 px below the overlap


def test_quality_of_sliding_features_is_low():
    # A slides along B while turning: not a static pivot
    frames = 80
    t = np.arange(frames)
    a, b = hinged_pair(moving=False)
    a = a + np.stack([0.8 * t, 0 * t], -1)[:, None, :]
    ab = P.estimate_pivot(a, b, "joint_least_squares")
    ba = P.estimate_pivot(b, a, "joint_least_squares")
    terms = P.pivot_quality_terms(a, b, ab.pivot, ba.pivot, mapping="similarity")
    assert terms.r1 > 0.5 and terms.quality < 0.5


def test_near_fraction_counts_co_visible_frames_only():
    sq = np.array([[0, 0], [10, 0], [10, 10], [0, 10]], float)
    a = np.broadcast_to(sq, (4, 4, 2)).copy()
    b = a + np.array([5.0, 0])
    b[2:] += 100                                          # apart in the last two frames
    b[3] = np.nan
    ga, gb = P.polygon_geometries(a), P.polygon_geometries(b)
    assert P.near_fraction(ga, gb, 0.0) == (pytest.approx(2 / 3), 3)
    assert P.near_fraction(ga, gb, 200.0) == (1.0, 3)   # apart by ~95 px: within 200


# ----------------------------------------------------------------------------- all pairs


def chain_tracks(frames=80):
    """body <- limb, plus a far-away ball that never touches them."""
    a, b = hinged_pair(frames)
    ball = np.array([[600, 600], [620, 600], [620, 620], [600, 620]], float)
    ball = np.broadcast_to(ball, (frames, 4, 2)) + np.arange(frames)[:, None, None]
    return Tracks(frames=np.arange(1001, 1001 + frames), image_size=(800, 700),
                  polygons={"body": b, "limb": a, "ball": ball},
                  layers={"body": 1, "limb": 2, "ball": 0})


def test_estimate_all_pivots_tests_overlapping_ordered_pairs():
    tracks = chain_tracks()
    warned = []
    piv = P.estimate_all_pivots(tracks, min_overlap=0.5, warn=warned.append)
    assert {(p.feature, p.about) for p in piv.pairs} == {("limb", "body"), ("body", "limb")}
    assert piv.method == "joint_least_squares"
    np.testing.assert_array_equal(piv.frames, tracks.frames)
    pair = piv.get("limb", "body")
    assert np.linalg.norm(pair.pivot - PIVOT) < 1e-6
    assert pair.quality == pytest.approx(1.0, abs=1e-6) and pair.reliable
    assert pair.r1 < 1e-6 and pair.r2 < 1e-6 and pair.outside == 0
    assert len(pair.estimates) == len(pair.weights) == len(pair.angles) > 0
    assert not warned
    # min_overlap 0 tests every pair seen together; the ball is far from the body
    piv0 = P.estimate_all_pivots(tracks, method="affine_svd", min_overlap=0.0)
    assert len(piv0.pairs) == 6
    assert np.linalg.norm(piv0.get("limb", "body").pivot - PIVOT) < 1e-6
    assert piv0.get("ball", "body").outside > 100
    assert piv0.get("ball", "body").quality < 1e-4


def test_rigidly_joined_features_are_unreliable_with_quality_zero():
    # two parts glued together: r1, r2, Φ are all ~0, yet there is no joint (7.3)
    a, b = hinged_pair(amplitude=0.0)
    tracks = Tracks(frames=np.arange(80), image_size=(400, 300),
                    polygons={"body": b, "limb": a}, layers={})
    warned = []
    piv = P.estimate_all_pivots(tracks, warn=warned.append)
    pair = piv.get("limb", "body")
    assert not pair.reliable and pair.quality == 0.0 and "rotate" in pair.note
    assert pair.r1 < 1e-6 and pair.outside == 0
    assert len(warned) == 2 and "'limb'" in warned[0]


def jittery_head_on_a_torso(frames=80, seed=0):
    """A head above a torso it barely turns on, tracked as a real tracker follows
    them: it rides 15 px up and down with the shirt's hem, its polygon's scale jitters
    by 10 % and its turn by 1.5 degrees a frame (no static pivot anywhere), 0.2 px of
    vertex noise on both."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames)
    ride = -15.0 * np.sin(2 * np.pi * t / 30)
    torso = np.broadcast_to(np.array([[460, 165], [535, 165], [525, 270], [470, 270]],
                                     float), (frames, 4, 2))
    ang = np.linspace(0, 2 * np.pi, 8, endpoint=False)
    head0 = np.stack([495 + 18 * np.cos(ang), 110 + 18 * np.sin(ang)], -1)
    centre = head0.mean(axis=0)
    head = (head0 - centre) * (1 + 0.1 * rng.normal(size=frames))[:, None, None] + centre
    head = _rotate(head, np.radians(1.5) * rng.normal(size=frames)[:, None], centre)
    head = head + np.stack([np.zeros(frames), ride], -1)[:, None]
    return Tracks(frames=np.arange(1, frames + 1), image_size=(960, 540),
                  polygons={"torso": torso + rng.normal(0, 0.2, torso.shape),
                            "head": head + rng.normal(0, 0.2, head.shape)}, layers={})


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_two_directions_that_disagree_on_the_joint_do_not_locate_it(seed):
    tracks = jittery_head_on_a_torso(seed=seed)
    # what the two fits say on their own: hundreds of px apart, neither between the
    # parts (the torso about the head is even called reliable)
    fits = {(a, b): P.estimate_pivot(tracks.polygons[a], tracks.polygons[b])
            for a, b in (("head", "torso"), ("torso", "head"))}
    apart = np.linalg.norm(fits["head", "torso"].pivot - fits["torso", "head"].pivot)
    assert apart > 300 and fits["torso", "head"].reliable
    warned = []
    piv = P.estimate_all_pivots(tracks, warn=warned.append)
    meet = (tracks.polygons["head"][0].mean(axis=0)
            + tracks.polygons["torso"][0].mean(axis=0)) / 2
    for a, b in (("head", "torso"), ("torso", "head")):
        pair = piv.get(a, b)
        assert not pair.reliable and pair.quality == 0.0
        assert "does not locate the joint" in pair.note and f"{apart:.0f} px" in pair.note
        # the placeholder where the parts meet: half way between their centres, on the
        # torso's top edge (the base of the neck), the same from either side
        np.testing.assert_allclose(pair.pivot, meet, atol=1.0)
    assert len(warned) == 2
    # the doll is held together there, not at the fits' midpoint
    from nodegraph.nodes.structure import recover_structure
    skeleton = recover_structure(tracks, piv, warn=lambda msg: None)
    (joint,) = [j for tree in skeleton.trees for j in tree.joints]
    np.testing.assert_allclose(joint.pivot, meet, atol=1.0)


def test_a_true_joint_keeps_its_two_directions_on_its_pivot():
    # the same check leaves a real hinge alone, under a moving, scaling body and noise
    a, b = hinged_pair()
    rng = np.random.default_rng(3)
    tracks = Tracks(frames=np.arange(80), image_size=(400, 300),
                    polygons={"body": b + rng.normal(0, 0.5, b.shape),
                              "limb": a + rng.normal(0, 0.5, a.shape)}, layers={})
    piv = P.estimate_all_pivots(tracks)
    for a_, b_ in (("limb", "body"), ("body", "limb")):
        pair = piv.get(a_, b_)
        assert pair.reliable and np.linalg.norm(pair.pivot - PIVOT) < 2.0


def test_estimate_all_pivots_names_a_degenerate_feature():
    tracks = chain_tracks()
    polys = dict(tracks.polygons)
    polys["ball"] = polys["ball"][:, :2]
    bad = tracks.replace(polygons=polys)
    with pytest.raises(InputDataError, match="'ball'"):
        P.estimate_all_pivots(bad)


def test_estimate_pivots_node_in_a_graph(tmp_path):
    import nodegraph as ng

    cls = ng.registry()["EstimatePivots"]
    assert cls.param("method").default == "joint_least_squares"
    assert set(cls.param("method").choices) == set(P.METHODS)
    tracks = chain_tracks()

    class Ctx:
        params = {**cls.defaults(), "method": "motion_field"}
        node_id = "piv"
        warn = staticmethod(lambda msg: None)
        progressed = []

        @classmethod
        def progress(cls, iterable, total=None, desc=None):
            cls.progressed.append((total, desc))
            return iterable

        @staticmethod
        def error(msg):
            return NodegraphError(f"node 'piv' (EstimatePivots): {msg}")

    out = cls().compute(Ctx, tracks=tracks)["pivots"]
    assert out.method == "motion_field"
    assert Ctx.progressed == [(len(out.pairs), "pivots")]   # the loop reports progress
    assert np.linalg.norm(out.get("limb", "body").pivot - PIVOT) < 1e-6

    # and evaluated in a real graph, the node gives what the function gives
    g = ng.Graph()
    scene = g.add("SyntheticScene", scene="metronome", length=60)
    node = g.add("EstimatePivots", method="motion_field")
    g.connect(scene, "tracks", node, "tracks")
    in_graph = g.evaluate(node, "pivots")
    direct = P.estimate_all_pivots(g.evaluate(scene, "tracks"), method="motion_field")
    assert in_graph.method == "motion_field" and len(in_graph.pairs) == len(direct.pairs) > 0
    for got, want in zip(in_graph.pairs, direct.pairs):
        assert (got.feature, got.about) == (want.feature, want.about)
        np.testing.assert_array_equal(got.pivot, want.pivot)
        assert got.quality == want.quality

    plot = ng.registry()["PlotPivots"]

    class PlotCtx(Ctx):
        params = {"path": str(tmp_path / "pivots.png"), "feature": "limb", "about": "body"}

    plot().compute(PlotCtx, pivots=out, tracks=tracks)
    assert (tmp_path / "pivots.png").stat().st_size > 1000
    PlotCtx.params = {"path": str(tmp_path / "p.svg"), "feature": "limb", "about": "ball"}
    with pytest.raises(NodegraphError, match="ball"):
        plot().compute(PlotCtx, pivots=out, tracks=tracks)
    # only one of the two named: the best pair that matches it, not some other pair
    drawn = []
    monkey = pytest.MonkeyPatch()
    monkey.setattr(P, "plot_pivot_pair", lambda pair, tracks, path: drawn.append(pair))
    try:
        for named in ({"feature": "body", "about": None}, {"feature": None, "about": "limb"},
                      {"feature": None, "about": None}):
            PlotCtx.params = {"path": str(tmp_path / "p.svg"), **named}
            plot().compute(PlotCtx, pivots=out, tracks=tracks)
    finally:
        monkey.undo()
    assert (drawn[0].feature, drawn[0].about) == ("body", "limb")
    assert (drawn[1].feature, drawn[1].about) == ("body", "limb")
    assert drawn[2] is max(out.pairs, key=lambda q: q.quality)
    PlotCtx.params = {"path": str(tmp_path / "p.svg"), "feature": "ball", "about": None}
    with pytest.raises(NodegraphError, match="no pivot estimated for 'ball'"):
        plot().compute(PlotCtx, pivots=out, tracks=tracks)
    # a bad path: the error names the node
    PlotCtx.params = {"path": str(tmp_path / "p.jpg"), "feature": "limb", "about": "body"}
    with pytest.raises(NodegraphError, match=r"node 'piv'.*p\.jpg.*must end in"):
        plot().compute(PlotCtx, pivots=out, tracks=tracks)


# ----------------------------------------------------------------------------- noise


def test_benchmark_setup_joint_least_squares_beats_motion_field_under_noise():
    bench = load_benchmark()
    errors = {m: [] for m in ("joint_least_squares", "motion_field")}
    rng = np.random.default_rng(11)
    for _ in range(10):
        a, b, truth = bench.limb_scene(1.0, rng)
        for m in errors:
            errors[m].append(np.linalg.norm(P.estimate_pivot(a, b, m).pivot - truth))
    mean = {m: float(np.mean(e)) for m, e in errors.items()}
    assert mean["joint_least_squares"] < 0.5 * mean["motion_field"]
    assert mean["joint_least_squares"] < 0.8            # the Cramér-Rao bound is 0.5 px


def test_frame1_refinement_beats_bs_own_vertices():
    # without it, B's frame-1 pose comes from B's 5 noisy vertices alone (~0.7 sigma)
    bench = load_benchmark()
    rng = np.random.default_rng(3)
    err = {True: [], False: []}
    for _ in range(10):
        a, b, truth = bench.limb_scene(1.0, rng)
        for refine in err:
            est = P.estimate_pivot(a, b, "joint_least_squares", refine_frame1=refine)
            err[refine].append(np.linalg.norm(est.pivot - truth))
    assert np.mean(err[True]) < 0.8 * np.mean(err[False])


def test_rigid_pair_model_jacobians_match_its_residuals():
    # maximum_likelihood's fit and the benchmark's Cramér-Rao bound use these Jacobians
    a, b = hinged_pair(frames=6)
    za, zb = P._as_complex(a), P._as_complex(b)
    T, nb, na = 6, zb.shape[1], za.shape[1]
    rng = np.random.default_rng(2)

    def terms(x):
        loc, glob = x[:5 * T].reshape(T, 5), x[5 * T:]
        c = lambda v: v[0::2] + 1j * v[1::2]
        return P._pair_model_terms(za, zb, c(glob[:2 * nb]), loc[:, 0] + 1j * loc[:, 1],
                                   loc[:, 2] + 1j * loc[:, 3],
                                   complex(glob[2 * nb], glob[2 * nb + 1]),
                                   c(glob[2 * nb + 2:]), loc[:, 4])

    x = rng.normal(size=5 * T + 2 * (nb + 1 + na))
    _, jl, jg = terms(x)
    h = 1e-6
    numeric = np.stack([(terms(x + h * e)[0] - terms(x - h * e)[0]) / (2 * h)
                        for e in np.eye(len(x))], axis=-1)      # (T, R, 5T + G)
    for t in range(T):
        np.testing.assert_allclose(jl[t], numeric[t, :, 5 * t:5 * t + 5], atol=1e-6)
        others = np.delete(numeric[t, :, :5 * T], np.s_[5 * t:5 * t + 5], axis=1)
        assert np.abs(others).max() < 1e-6                    # no other frame's params
    np.testing.assert_allclose(jg, numeric[:, :, 5 * T:], atol=1e-6)


@pytest.mark.slow
def test_benchmark_maximum_likelihood_reaches_the_cramer_rao_bound():
    bench = load_benchmark()
    bound = bench.cramer_rao_mean_error(1.0)
    rng = np.random.default_rng(5)
    err = []
    for _ in range(20):
        a, b, truth = bench.limb_scene(1.0, rng)
        err.append(np.linalg.norm(P.estimate_pivot(a, b, "maximum_likelihood").pivot - truth))
    assert np.mean(err) < 1.3 * bound


# ----------------------------------------------------------------------------- scenes


def _synthetic_scene(scene, **params):
    """SyntheticScene's tracks and truth skeleton (no skip: the node exists, and a
    skip would hide it breaking)."""
    import nodegraph as ng

    g = ng.Graph()
    s = g.add("SyntheticScene", scene=scene, **params)
    return g.evaluate(s, "tracks"), g.evaluate(s, "truth_skeleton")


@pytest.mark.parametrize("scene", ["metronome", "contraption"])
def test_synthetic_scene_pivots_match_the_truth_skeleton(scene):
    tracks, truth = _synthetic_scene(scene, length=150)
    piv = P.estimate_all_pivots(tracks)
    for tree in truth.trees:
        for j in tree.joints:
            for feature, about in ((j.child, j.parent), (j.parent, j.child)):
                pair = piv.get(feature, about)
                assert pair is not None, f"{feature} about {about} not tested"
                assert np.linalg.norm(pair.pivot - j.pivot) < 0.5, (feature, about)
                assert pair.quality > 0.5


@pytest.mark.parametrize("scene", ["metronome", "contraption", "walker"])
def test_synthetic_scene_pivots_under_one_pixel_of_noise(scene):
    tracks, truth = _synthetic_scene(scene, length=200, noise=1.0, seed=3)
    piv = P.estimate_all_pivots(tracks)                    # joint_least_squares
    errors = []
    for tree in truth.trees:
        for j in tree.joints:
            for feature, about in ((j.child, j.parent), (j.parent, j.child)):
                pair = piv.get(feature, about)
                assert pair is not None and pair.reliable, (feature, about)
                errors.append(np.linalg.norm(pair.pivot - j.pivot))
                assert pair.quality > 0.5, (feature, about, pair.quality)
    assert np.mean(errors) < 1.0 and np.max(errors) < 2.5


# ------------------------------------------------------- robust fit, articulation test


def test_glitch_frames_are_flagged_and_do_not_move_the_pivot():
    # issue 12 item 3: 5% of one feature's frames off by 20-40 px
    bench = load_benchmark()
    rng = np.random.default_rng(5)
    clean, dirty, plain = [], [], []
    for _ in range(10):
        limb, body, truth = bench.limb_scene(1.0, rng)
        bad, idx = bench.add_glitches(limb, rng)
        clean.append(np.linalg.norm(P.estimate_pivot(limb, body).pivot - truth))
        est = P.estimate_pivot(bad, body)
        assert set(est.outliers) == set(idx)
        dirty.append(np.linalg.norm(est.pivot - truth))
        plain.append(np.linalg.norm(P.estimate_pivot(bad, body, loss="linear").pivot - truth))
    assert np.mean(dirty) < 1.3 * np.mean(clean)
    assert np.mean(plain) > 2 * np.mean(clean)          # what the robust loss prevents
    # recorded on the pair, in the note too
    tracks = Tracks(frames=np.arange(1001, 1101), image_size=(400, 300),
                    polygons={"body": body, "limb": bad}, layers={})
    pair = P.estimate_all_pivots(tracks).get("limb", "body")
    np.testing.assert_array_equal(pair.outliers, idx)
    assert "glitch" in pair.note and str(1001 + idx[0]) in pair.note


def test_robust_fit_is_exact_on_clean_data_and_huber_works_too():
    a, b = hinged_pair()
    for loss in P.LOSSES:
        est = P.estimate_pivot(a, b, loss=loss)
        assert np.linalg.norm(est.pivot - PIVOT) < 1e-6 and len(est.outliers) == 0
    with pytest.raises(ValueError):
        P.estimate_pivot(a, b, loss="cauchy")


def foreshortening_pair(frames=80, depth=0.35, sigma=0.0, seed=0):
    """A limb turning about PIVOT and out of the image plane (its length shrinks by up
    to ``depth`` about the joint), on a still body."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames)
    theta = 0.9 + 0.6 * np.sin(2 * np.pi * t / 45)
    shrink = 1 - depth * (0.5 + 0.5 * np.sin(2 * np.pi * t / 31))
    limb = LIMB - [10, 0]
    local = limb[None] * np.stack([shrink, np.ones(frames)], -1)[:, None, :]
    a = _rotate(local + PIVOT, theta[:, None], PIVOT)
    b = np.broadcast_to(BODY, (frames, 5, 2)).copy()
    return a + rng.normal(0, sigma, a.shape), b + rng.normal(0, sigma, b.shape)


def test_a_foreshortening_limb_keeps_its_pivot_with_the_similarity_motion():
    # a part turning out of the image plane shortens about its joint (real footage)
    a, b = foreshortening_pair(sigma=0.3)
    assert P.foreshortens(P.relative_motion(a, P.feature_frame_transforms(b, "similarity"))[0])
    auto = P.estimate_pivot(a, b)
    rigid = P.estimate_pivot(a, b, motion="rigid")
    assert np.linalg.norm(auto.pivot - PIVOT) < 0.5
    assert np.linalg.norm(rigid.pivot - PIVOT) > 3 * np.linalg.norm(auto.pivot - PIVOT)
    # a rigid limb is fitted rigidly by "auto": the same pivot as motion="rigid"
    a, b = hinged_pair()
    a = a + np.random.default_rng(1).normal(0, 0.5, a.shape)
    assert not P.foreshortens(P.relative_motion(a, P.feature_frame_transforms(b, "similarity"))[0])
    np.testing.assert_array_equal(P.estimate_pivot(a, b).pivot,
                                  P.estimate_pivot(a, b, motion="rigid").pivot)


def test_articulation_test_accepts_joints_rejects_sliding_and_ignores_the_scale():
    frames = 80
    t = np.arange(frames)
    for sigma in (0.0, 0.5, 2.0):
        rng = np.random.default_rng(int(sigma * 10))
        a, b = hinged_pair()
        a, b = a + rng.normal(0, sigma, a.shape), b + rng.normal(0, sigma, b.shape)
        est = P.estimate_pivot(a, b)
        joint = P.articulation_test(est.a_prime, est.valid, est.pivot)
        assert joint.score <= 1, (sigma, joint)
        # A slides 0.3 px a frame along B while it turns: no static pivot explains it
        slide = a + np.stack([0.3 * t, 0 * t], -1)[:, None, :]
        est = P.estimate_pivot(slide, b)
        sliding = P.articulation_test(est.a_prime, est.valid, est.pivot)
        assert sliding.score > 1 and sliding.wander > 1.0, (sigma, sliding)
        if sigma == 0.5:
            # the same pair at 3x the resolution: the same score
            est3 = P.estimate_pivot(3 * slide, 3 * b)
            big = P.articulation_test(est3.a_prime, est3.valid, est3.pivot)
            assert big.score == pytest.approx(sliding.score, rel=1e-6)
            assert big.noise == pytest.approx(3 * sliding.noise, rel=1e-6)


def test_near_pairs_are_tested_without_overlapping():
    # a limb held 12 px clear of the body in every frame (a head above its torso, the
    # neck left out by the roto artist), and a part far away
    a, b = hinged_pair(moving=False)
    apart = a.copy()
    apart[..., 1] += (BODY[:, 1].min() - 12.0) - np.nanmax(a[..., 1], axis=1)[:, None]
    far = a + np.array([0.0, -400.0])
    tracks = Tracks(frames=np.arange(80), image_size=(400, 400),
                    polygons={"body": b, "limb": apart, "far": far}, layers={})
    geoms = {n: P.polygon_geometries(p) for n, p in tracks.polygons.items()}
    import shapely
    gaps = shapely.distance(geoms["limb"].astype(object), geoms["body"].astype(object))
    assert gaps.min() == pytest.approx(12.0) and gaps.max() < 0.5 * P.feature_size(geoms["body"])
    assert P.near_fraction(geoms["limb"], geoms["body"], 0.0) == (0.0, 80)
    assert P.near_fraction(geoms["limb"], geoms["body"], gaps.max()) == (1.0, 80)
    tested = {(p.feature, p.about) for p in P.estimate_all_pivots(tracks).pairs}
    assert tested == {("limb", "body"), ("body", "limb")}
    assert not P.estimate_all_pivots(tracks, max_gap=0).pairs
