"""FuturistComposite: salient instants, painted over the background, exact edges."""

import numpy as np

from nodegraph.graph.types import FeatureRef, Skeleton, TimeMap, Tree
from nodegraph.nodes.futurist import (FuturistComposite, choose_instants, futurist_composite,
                                      paint_order, subject_matte)

from .render_scenes import Scene, background, psnr, rect


def _swinging_box(n=41, h=50, w=110):
    """A box swinging left-right, turning at frames 1001, 1011, 1021, 1031, 1041."""
    sk = Skeleton([Tree("box")], {"box": FeatureRef(rect(10, 18, 12, 12), 1.0)}, 1001, (w, h))
    k = np.arange(n)
    r = 40.0 - 40.0 * np.cos(2 * np.pi * k / 20)
    vals = np.stack([np.zeros(n), r, np.zeros(n), np.ones(n)], 1)
    return Scene(h, w, sk, ("box.phi", "box.r", "box.theta", "box.s"), vals)


def test_instants_gather_at_the_turns():
    s = _swinging_box()
    assert choose_instants(s.tracks, s.plate.frame_numbers, 5) == [1001, 1011, 1021, 1031, 1041]
    many = np.array(choose_instants(s.tracks, s.plate.frame_numbers, 17))
    assert len(many) == 17
    steps = np.diff(many)
    at_turn = np.isin(many[:-1], [1009, 1011, 1019, 1021, 1029, 1031])
    assert steps[at_turn].max() < steps[~at_turn].max()   # salient ends sampled densely
    tm = TimeMap(np.arange(3), [1001.2, 1020.7, 1040.9])
    assert choose_instants(s.tracks, s.plate.frame_numbers, 8, tm) == [1001, 1021, 1041]


def test_paint_order_puts_the_salient_on_top():
    s = _swinging_box()
    order = paint_order(s.tracks, [1006, 1011, 1016])
    assert order[-1] == 1011                         # a turn: salience 1
    assert paint_order(s.tracks, [1016, 1006], "time") == [1006, 1016]


def test_composite_cuts_the_subject_out_exactly():
    s = _swinging_box()
    bg = background(s.h, s.w)
    frames = [1001, 1006, 1011]
    still, matte = futurist_composite(s.plate, s.tracks, bg, frames, ["R", "G", "B"])
    # the last instant painted is exactly the plate over its own matte, edges included
    m = subject_matte(s.tracks, 1011, (s.h, s.w)) > 0
    last = s.plate.frame(1011).stack("RGB")
    np.testing.assert_allclose(still[m], last[m], atol=1e-5)
    # each instant's box, where no later one covers it, shows its own texture
    m0 = subject_matte(s.tracks, 1001, (s.h, s.w)) > 0
    first = s.plate.frame(1001).stack("RGB")
    only0 = m0 & (subject_matte(s.tracks, 1006, (s.h, s.w)) == 0) & ~m
    assert only0.sum() > 50
    np.testing.assert_allclose(still[only0], first[only0], atol=1e-5)
    # and the background elsewhere
    none = matte == 0
    np.testing.assert_allclose(still[none], bg[none], atol=1e-6)
    # analytic: painting the three boxes with the scene renderer gives the same still
    tf = s.transforms(s.values[[0, 5, 10]])
    from .render_scenes import render
    truth = bg
    for k in range(3):
        truth = render(s.h, s.w, {"box": (tf["box"][0][k], tf["box"][1][k])}, s.refs,
                       s.layers, s.seeds, truth)
    assert psnr(still, truth) > 60


def test_node():
    s = _swinging_box()

    class Ctx:
        params = dict(FuturistComposite.defaults(), instants=5)

        def error(self, msg):
            return ValueError(msg)
    img = FuturistComposite().compute(Ctx(), plate=s.plate, tracks=s.tracks)["image"]
    assert img.channels == ["R", "G", "B", "A", "subject.matte"]
    assert img.metadata["nodegraph:instants"].split(",")[-1] == "1041"
    assert img.pixels["subject.matte"].max() == 1.0
