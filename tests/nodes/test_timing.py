"""TimeMap and Retime: keyed and salience-driven T(t), poses at fractional times."""

import numpy as np
import pytest

from nodegraph.graph.types import FeatureRef, Poses, Skeleton, TimeMap, Tracks, Tree
from nodegraph.nodes.timing import (build_timemap, keyed_times, retime_poses,
                                    salience_times, segment_salience, smooth_segments,
                                    tracks_salience)


def _pendulum_tracks(n=81, period=40):
    t = np.arange(n)
    x = 50 + 30 * np.cos(2 * np.pi * t / period)
    sq = np.array([[0, 0], [4, 0], [4, 4], [0, 4]], float)
    poly = sq[None] + np.stack([x, np.full(n, 20.0)], 1)[:, None]
    return Tracks(1001 + t, (100, 40), {"bob": poly}, {"bob": 1.0})


def _poses(n=5):
    sk = Skeleton([Tree("a")], {"a": FeatureRef([[0, 0], [1, 0], [0, 1]], 2.0)}, 1001)
    vals = np.stack([np.zeros(n), np.arange(n) * 2.0, np.arange(n) * 0.1, np.ones(n)], 1)
    return Poses(vals, ("a.phi", "a.r", "a.theta", "a.s"), sk, 1001 + np.arange(n),
                 layers={"a": np.arange(n, dtype=float)})


def test_keyed_times_linear_monotone_and_held_ends():
    keys = [[1001, 1001.0], [1011, 1021.0], [1021, 1023.0], [1031, 1043.0]]
    f = np.arange(995, 1040)
    lin = keyed_times(keys, f, "linear")
    mono = keyed_times(keys, f, "monotone")
    for k_out, k_src in keys:
        assert lin[f == k_out][0] == pytest.approx(k_src)
        assert mono[f == k_out][0] == pytest.approx(k_src)
    assert lin[0] == 1001.0 and lin[-1] == 1043.0       # held beyond the keys
    assert np.all(np.diff(mono) >= -1e-12)              # PCHIP never runs backwards
    assert lin[f == 1006][0] == pytest.approx(1011.0)


def test_timemap_modes_default_frames():
    tr = _pendulum_tracks()
    ident = build_timemap("identity", tracks=tr)
    np.testing.assert_array_equal(ident.frames, tr.frames)
    np.testing.assert_array_equal(ident.times, tr.frames)
    keyed = build_timemap("keys", keys=[[1, 10], [5, 12]])
    np.testing.assert_array_equal(keyed.frames, [1, 2, 3, 4, 5])
    np.testing.assert_allclose(keyed.times, [10, 10.5, 11, 11.5, 12])
    with pytest.raises(ValueError):
        build_timemap("keys", keys=[[1, 10], [1, 12]])


def test_salience_segments_at_speed_minima_and_dwells_on_their_ends():
    tr = _pendulum_tracks()
    c = tr.polygons["bob"].mean(axis=1)
    segs = smooth_segments(c)
    # the bob turns at t = 0, 20, 40, 60, 80: each swing is one segment
    assert [a for a, _ in segs] == [0, 20, 40, 60]
    sal = segment_salience(len(c), segs)
    assert sal[20] == pytest.approx(1.0) and sal[10] == pytest.approx(0.05)
    np.testing.assert_allclose(sal, tracks_salience(tr))
    tm = build_timemap("salience", tracks=tr)
    assert len(tm.frames) == len(tr.frames)
    assert tm.times[0] == 1001 and tm.times[-1] == 1081
    steps = np.diff(tm.times)
    assert np.all(steps > 0)
    # small steps (slow motion) near a turn at source 1021, large mid-swing at 1011
    near_turn = steps[np.argmin(np.abs(tm.times[:-1] - 1021))]
    mid = steps[np.argmin(np.abs(tm.times[:-1] - 1011))]
    assert near_turn < 0.5 * mid


def test_salience_times_inverts_the_cumulative_salience():
    f = np.arange(11.0)
    t = salience_times(f, np.ones(11), 21)
    np.testing.assert_allclose(t, np.linspace(0, 10, 21))
    # non-uniform: C = [0, 1, 1.5] (trapezoids), so equal steps of C dwell on the
    # salient first interval and hurry through the last
    np.testing.assert_allclose(salience_times([0.0, 1.0, 2.0], [1.0, 1.0, 0.0], 4),
                               [0.0, 0.5, 1.0, 2.0])


def test_retime_identity_half_speed_and_composition():
    poses = _poses()
    same = retime_poses(poses, TimeMap(poses.frames, poses.frames.astype(float)))
    np.testing.assert_allclose(same.values, poses.values)
    assert not same.retimed
    tm = TimeMap([1, 2, 3], [1001.0, 1001.5, 1003.25])
    slow = retime_poses(poses, tm)
    np.testing.assert_array_equal(slow.frames, [1, 2, 3])
    np.testing.assert_allclose(slow.times, [1001.0, 1001.5, 1003.25])
    np.testing.assert_allclose(slow.column("a.r"), [0.0, 1.0, 4.5])
    np.testing.assert_allclose(slow.layers["a"], [0, 1, 2])      # nearest row (ties up)
    assert slow.retimed
    cub = retime_poses(poses, tm, "cubic")
    np.testing.assert_allclose(cub.column("a.r"), [0.0, 1.0, 4.5], atol=1e-9)  # linear data
    # re-timing re-timed poses composes the maps: output times are the first map's
    again = retime_poses(slow, TimeMap([7, 8], [1.5, 2.5]))
    np.testing.assert_allclose(again.times, [1001.25, 1002.375])
    np.testing.assert_allclose(again.column("a.r"), [0.5, 2.75])


def test_nodes_call_the_functions():
    from nodegraph.nodes.timing import Retime, TimeMapNode
    from nodegraph.graph.node import REGISTRY
    assert REGISTRY["TimeMap"] is TimeMapNode

    class Ctx:
        params = dict(TimeMapNode.defaults(), mode="keys", keys=[[1, 1001], [3, 1002]])

        def error(self, msg):
            return ValueError(msg)
    tm = TimeMapNode().compute(Ctx(), tracks=None)["timemap"]
    np.testing.assert_allclose(tm.times, [1001, 1001.5, 1002])
    Ctx.params = dict(TimeMapNode.defaults(), mode="keys", keys=[[1, 1001]], frames="1-2")
    assert list(TimeMapNode().compute(Ctx(), tracks=None)["timemap"].frames) == [1, 2]
    Ctx.params = Retime.defaults()
    out = Retime().compute(Ctx(), poses=_poses(), timemap=tm)["poses"]
    np.testing.assert_allclose(out.column("a.r"), [0, 1, 2])


def test_plot_timemap_writes_the_figure(tmp_path):
    from nodegraph.nodes.timing import plot_timemap
    path = tmp_path / "t.png"
    plot_timemap(str(path), build_timemap("salience", tracks=_pendulum_tracks()))
    assert path.stat().st_size > 1000
    plot_timemap(str(tmp_path / "k.svg"), build_timemap("keys", keys=[[1, 5], [9, 7]]))
    assert (tmp_path / "k.svg").stat().st_size > 1000
