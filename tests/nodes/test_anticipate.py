"""Anticipation (7.4.1, docs/thesis.md items 14-17) and the cartoon animation filter, on analytic
signals first, then on poses."""

import json

import numpy as np
import pytest

from nodegraph.errors import NodegraphError, ParamError
from nodegraph.graph.types import Poses
from nodegraph.nodes.anticipate import (
    CATMULL_ROM_MATRIX, CATMULL_ROM_MATRIX_PRINTED, HERMITE_MATRIX, Anticipate,
    CartoonFilter, anticipate_poses, anticipate_signal, anticipation_curve, blend,
    blend_derivative, cartoon_filter_signal, literal_recoil_points, resolve_components)
from nodegraph.nodes.pose import pose_labels

from .pose_fixtures import Ctx, chain_skeleton


# ----------------------------------------------------------------------------- signals

def pendulum(n=200, period=50.0, amplitude=0.6):
    """A swinging beater: turning points at multiples of period/2 (case 1)."""
    t = np.arange(n, dtype=np.float64)
    return amplitude * np.cos(2 * np.pi * t / period)


def projectile(n=120, speed=2.0, ignition=40, thrust=0.5, burn=8.0):
    """Already moving at ``speed``; a thrust that ignites sharply at ``ignition`` and
    burns out exponentially (case 2: no change of direction).  Exact integrals."""
    t = np.arange(n, dtype=np.float64)
    u = np.clip(t - ignition, 0, None)
    # x'' = thrust * exp(-u / burn) for u >= 0; integrate twice from rest at u = 0
    extra = thrust * burn * (u - burn * (1 - np.exp(-u / burn)))
    return speed * t + extra


# ----------------------------------------------------------------------------- blending

def test_blending_matrices_are_partitions_of_unity():
    c = np.linspace(0, 1, 101)
    powers = np.stack([c ** 3, c ** 2, c, np.ones_like(c)])
    np.testing.assert_allclose((CATMULL_ROM_MATRIX @ powers).sum(axis=0), 1.0, atol=1e-14)
    # Hermite: the two position weights sum to 1, the two tangent weights to 0 at ends
    herm = HERMITE_MATRIX @ powers
    np.testing.assert_allclose(herm[0] + herm[1], 1.0, atol=1e-14)
    # the printed eq. 7.27 matrix is not: its c^3 column sums to 0.5
    assert CATMULL_ROM_MATRIX_PRINTED[:, 0].sum() == pytest.approx(0.5)
    P = np.array([[0.0, 1.0], [1.0, 3.0], [2.0, -1.0], [3.0, 2.0]])
    np.testing.assert_allclose(blend(P, CATMULL_ROM_MATRIX, [0.0, 1.0]), P[[1, 2]])
    printed_end = blend(P, CATMULL_ROM_MATRIX_PRINTED, [1.0])[0]
    np.testing.assert_allclose(printed_end, P[2] + 0.5 * P[3])
    # Catmull-Rom tangents: half the neighbour difference
    np.testing.assert_allclose(blend_derivative(P, CATMULL_ROM_MATRIX, [0.0, 1.0]),
                               [0.5 * (P[2] - P[0]), 0.5 * (P[3] - P[1])])
    # Hermite reproduces its end points and end tangents
    G = np.array([[0.0], [1.0], [2.0], [-3.0]])
    np.testing.assert_allclose(blend(G, HERMITE_MATRIX, [0, 1])[:, 0], [0, 1])
    np.testing.assert_allclose(blend_derivative(G, HERMITE_MATRIX, [0, 1])[:, 0], [2, -3])


def test_literal_spline_interpolates_landmarks_and_runs_back_in_time_at_thesis_params():
    # the thesis's Figure 7-7 parameters: rho = 0, s = 0.8, r = 0.9 (docs/thesis.md item 17)
    tau, omega = 10.0, 20.0
    L = np.array([[tau, 1.0], [tau, 1.0], [tau + 0.8 * omega, 1.5],
                  [tau + 0.9 * omega, 1.0], [tau + omega, 0.2]])
    pts = literal_recoil_points(L, samples=1001)
    first, second = pts[:1001], pts[1001:]
    np.testing.assert_allclose(first[0], L[1], atol=1e-12)
    np.testing.assert_allclose(first[-1], L[2], atol=1e-12)
    np.testing.assert_allclose(second[0], L[2], atol=1e-12)
    np.testing.assert_allclose(second[-1], L[3], atol=1e-12)
    c = np.linspace(0, 1, 1001)
    backwards = c[1:][np.diff(second[:, 0]) < 0]
    assert backwards.min() == pytest.approx(0.58, abs=0.01)
    assert backwards.max() == pytest.approx(0.87, abs=0.01)
    # sampled onto frames it is still a function of time through the landmarks
    frames = np.arange(tau, tau + omega + 1)
    lit = anticipation_curve(L, -0.1, frames, "literal")
    mono = anticipation_curve(L, -0.1, frames, "monotone")
    assert np.isfinite(lit).all()
    for t, v in L[[0, 2, 4]]:
        i = int(t - tau)
        assert lit[i] == pytest.approx(v, abs=1e-3) and mono[i] == pytest.approx(v)
    # and both are the same curve after L4 (pi3, eq. 7.28)
    after = frames > L[3, 0]
    np.testing.assert_allclose(lit[after], mono[after])


# ----------------------------------------------------------------------------- case 1

def test_pendulum_case_one_turning_points_pause_recoil_and_c1_join():
    p = pendulum()
    opts = dict(pause=0.2, skew=0.6, catch_up=0.8, emphasis=8.0)
    out, rec = anticipate_signal(p, **opts)
    edited = [w for w in rec["windows"] if "skipped" not in w]
    # turning points at 25, 50, ..., 175 (those at 0 and 200 are cut off by the ends)
    taus = [w["tau"] for w in edited]
    assert taus == [25, 50, 75, 100, 125, 150, 175]
    skipped = [w for w in rec["windows"] if "skipped" in w]
    assert [(w["first"], w["last"]) for w in skipped] == [(0, 9), (191, 199)]
    assert all(w["case"] == 1 for w in edited)
    changed = np.zeros(len(p), bool)
    for w in edited:
        tau, omega = w["tau"], w["omega"]
        end = tau + omega
        changed[tau + 1:end] = True
        L = np.array(w["landmarks"])
        assert out[tau] == p[tau] and out[end] == p[end]           # L1, L5 from raw
        # the pause holds p(tau)
        pause_frames = np.arange(tau, L[1, 0] + 1e-9).astype(int)
        assert len(pause_frames) >= 2
        np.testing.assert_array_equal(out[pause_frames], p[tau])
        # the recoil goes against the acceleration with size emphasis * |p''(tau)|
        direction = -np.sign(w["accel"])
        deviation = direction * (out[tau:end + 1] - p[tau])
        E = opts["emphasis"] * abs(w["accel"])
        assert E == pytest.approx(8.0 * 0.6 * (2 * np.pi / 50) ** 2, rel=0.02)
        assert deviation.max() == pytest.approx(E, rel=0.05)
        assert np.argmax(deviation) + tau == pytest.approx(L[2, 0], abs=1)
        assert w["recoil"] == pytest.approx(direction * E)
        # C1 where it rejoins: the curve's value and slope at L5 are the original's
        h = 1e-6
        t5 = L[4, 0]
        ends = anticipation_curve(L, w["slope_L5"], np.array([t5 - h, t5]))
        assert ends[1] == pytest.approx(p[end], abs=1e-12)
        slope = (ends[1] - ends[0]) / h
        true_slope = -0.6 * 2 * np.pi / 50 * np.sin(2 * np.pi * end / 50)
        assert slope == pytest.approx(w["slope_L5"], rel=1e-4)
        assert slope == pytest.approx(true_slope, rel=0.01)
    # outside the working intervals: unchanged bit for bit
    np.testing.assert_array_equal(out[~changed], p[~changed])
    assert np.any(out[changed] != p[changed])


def test_recoil_cap_at_a_fraction_of_the_move():
    p = pendulum()
    # (max_snap off: it would make so deep a recoil shallower on its own)
    _, free = anticipate_signal(p, emphasis=200.0, max_recoil=None, max_snap=None)
    _, capped = anticipate_signal(p, emphasis=200.0, max_recoil=0.5, max_snap=None)
    for wf, wc in zip(free["windows"], capped["windows"]):
        if "skipped" in wf:
            continue
        # the move over the window (the catch-up may run on past it)
        move = abs(p[wc["window_last"]] - wc["landmarks"][0][1])
        assert abs(wf["recoil"]) == pytest.approx(200.0 * abs(wf["accel"]))
        assert abs(wc["recoil"]) == pytest.approx(0.5 * move)
        assert np.sign(wc["recoil"]) == np.sign(wf["recoil"])


def test_window_running_off_the_end_is_left_alone():
    p = pendulum(n=196)       # the turning point at 200 lies beyond the data
    out, rec = anticipate_signal(p)
    first, last = rec["windows"][0], rec["windows"][-1]
    assert first["first"] == 0 and "end of the data" in first["skipped"]
    assert last["last"] == 195 and "end of the data" in last["skipped"]
    np.testing.assert_array_equal(out[:20], p[:20])
    # the catch-up before it may run on past its own window, never into this one
    np.testing.assert_array_equal(out[last["first"]:], p[last["first"]:])
    assert rec["windows"][-2]["landmarks"][4][0] <= last["first"]


# ----------------------------------------------------------------------------- case 2

def test_projectile_case_two_lags_at_the_ignition():
    x = projectile()
    out, rec = anticipate_signal(x, pause=0.0, skew=0.5, catch_up=0.8, emphasis=10.0)
    (w,) = rec["windows"]
    assert w["case"] == 2
    assert abs(w["tau"] - 40) <= 1
    assert w["accel"] > 0                 # thrust forwards ...
    assert w["recoil"] < 0                # ... so the lag goes backwards
    tau, end = w["tau"], w["tau"] + w["omega"]
    assert (out[tau + 1:end] < x[tau + 1:end]).all()
    np.testing.assert_array_equal(out[:tau + 1], x[:tau + 1])
    np.testing.assert_array_equal(out[end:], x[end:])


def test_default_threshold_is_relative_to_each_components_scale():
    base = pendulum() + 0.2 * projectile(n=200) / 100.0
    records = [anticipate_signal(scale * base)[1] for scale in (1e-3, 1.0, 500.0)]
    spans = [[(w["first"], w["last"], w["tau"], w["case"]) for w in r["windows"]]
             for r in records]
    assert spans[0] == spans[1] == spans[2]
    assert len(spans[0]) >= 7
    # an absolute threshold in units per frame^2 is scale dependent, as it should be
    _, rec = anticipate_signal(pendulum(), accel_threshold=1.0, threshold_mode="absolute")
    assert rec["windows"] == []


def test_noisy_signal_finds_the_same_turning_points():
    rng = np.random.default_rng(3)
    p = pendulum() + rng.normal(0, 0.002, 200)
    _, rec = anticipate_signal(p, smoothing=9)
    taus = [w["tau"] for w in rec["windows"] if "skipped" not in w]
    assert len(taus) == 7
    np.testing.assert_allclose(taus, np.arange(25, 200, 25), atol=2)


def test_nan_gap_splits_the_signal():
    p = pendulum()
    p[37:39] = np.nan          # between the windows of the turning points at 25 and 50
    out, rec = anticipate_signal(p)
    assert np.isnan(out[37:39]).all()
    assert np.isfinite(out[:37]).all() and np.isfinite(out[39:]).all()
    taus = [w["tau"] for w in rec["windows"] if "skipped" not in w]
    assert taus[:3] == [25, 50, 75]
    # a gap inside a window cuts it: both halves are left alone
    q = pendulum()
    q[48:51] = np.nan
    out, rec = anticipate_signal(q)
    assert 50 not in [w["tau"] for w in rec["windows"] if "skipped" not in w]
    cut = [w for w in rec["windows"] if "skipped" in w and 38 <= w["first"] <= 60]
    assert len(cut) == 2
    np.testing.assert_array_equal(out[cut[0]["first"]:62], q[cut[0]["first"]:62])


def test_noise_at_rest_opens_no_window_but_a_real_move_does():
    rng = np.random.default_rng(5)
    still = 0.01 * rng.standard_normal(300)
    out, rec = anticipate_signal(still)
    assert rec["windows"] == [] and rec["noise"] > 0
    np.testing.assert_array_equal(out, still)
    # the same noise on a component that swings once, late: the swing's window is found
    t = np.arange(300.0)
    move = 2.0 * (1 - np.cos(np.pi * np.clip((t - 200) / 15, 0, 1))) / 2
    _, rec = anticipate_signal(still + move)
    taus = [w["tau"] for w in rec["windows"] if "skipped" not in w]
    assert taus and all(195 <= tau <= 220 for tau in taus)


def test_bursts_do_not_hide_the_turning_points():
    # a swing with two sudden flicks (several times its normal speed): the median scale
    # keeps the ordinary turning points (case 1) above threshold next to the bursts
    t = np.arange(200.0)
    phase = 2 * np.pi * t / 36
    for start in (55.0, 130.0):
        phase = phase + 0.8 * np.pi * np.clip((t - start) / 5, 0, 1) ** 2 * \
            (3 - 2 * np.clip((t - start) / 5, 0, 1))
    p = 0.6 * np.sin(phase)
    _, rec = anticipate_signal(p)
    edited = [w for w in rec["windows"] if "skipped" not in w]
    assert sum(w["case"] == 1 for w in edited) >= 8


def test_constant_signal_is_untouched():
    out, rec = anticipate_signal(np.full(50, 0.3))
    assert rec["windows"] == [] and (out == 0.3).all()


@pytest.mark.parametrize("pause,skew,catch_up", [(0.5, 0.4, 0.9), (0.1, 0.9, 0.8),
                                                 (-0.1, 0.5, 0.8), (0.1, 0.5, 1.2)])
def test_fractions_must_be_ordered(pause, skew, catch_up):
    with pytest.raises(ParamError, match="pause.*skew.*catch_up"):
        anticipate_signal(pendulum(), pause=pause, skew=skew, catch_up=catch_up)


# ----------------------------------------------------------------------------- cartoon filter

def test_cartoon_filter_anticipates_and_follows_through_a_step():
    x = np.r_[np.zeros(40), np.ones(40)]
    y = cartoon_filter_signal(x, amount=1.0, sigma=4.0)
    assert y[:40].min() < -0.2 and y[40:].max() > 1.2       # about 0.24 of the step
    assert y[:40].min() == pytest.approx(-0.242, abs=0.01)
    assert np.argmin(y) < 40 < np.argmax(y)
    np.testing.assert_allclose(y[:10], 0, atol=1e-9)           # far from the change
    # constant speed, ends included (odd reflection), is left alone; amount 0 too
    ramp = 0.3 * np.arange(50.0) - 2
    np.testing.assert_allclose(cartoon_filter_signal(ramp, 1.0, 4.0), ramp, atol=1e-12)
    np.testing.assert_array_equal(cartoon_filter_signal(x, 0.0, 4.0), x)


# ----------------------------------------------------------------------------- poses


def test_anticipate_poses_defaults_annotations_and_node():
    skel = chain_skeleton()
    labels = pose_labels(skel)
    n = 150
    vals = np.zeros((n, len(labels)))
    vals[:, labels.index("torso.r")] = 300 * pendulum(n)       # pixels: left alone
    vals[:, labels.index("torso.s")] = 1.0
    vals[:, labels.index("arm.theta")] = pendulum(n)
    poses = Poses(vals, labels, skel, frames=np.arange(1001, 1001 + n))
    # every angle, in pose order (pre-order: torso, arm, thigh, shin, foot)
    assert resolve_components(poses, None) == [
        "torso.theta", "arm.theta", "thigh.theta", "shin.theta", "foot.theta"]
    assert resolve_components(poses, ["torso"]) == ["torso.theta", "torso.s"]
    out = anticipate_poses(poses, None, pause=0.1, skew=0.6, catch_up=0.8, emphasis=8.0)
    np.testing.assert_array_equal(out.column("torso.r"), poses.column("torso.r"))
    assert not np.array_equal(out.column("arm.theta"), poses.column("arm.theta"))
    notes = out.annotations["anticipation"]
    json.dumps(notes)
    taus = [w["tau"] for w in notes["arm.theta"]["windows"] if "skipped" not in w]
    assert taus[:3] == [1026, 1051, 1076]                      # plate frame numbers
    assert notes["torso.theta"]["windows"] == []
    assert set(notes["arm.theta"]) >= {"scale", "noise", "threshold", "windows", "options"}
    # the node: declarations and compute, errors name the params
    res = Anticipate().compute(Ctx(Anticipate, components=["arm"]), poses=poses)
    np.testing.assert_array_equal(res["poses"].values, anticipate_poses(
        poses, ["arm"], **{k: v for k, v in Ctx(Anticipate).params.items()
                           if k != "components"}).values)
    with pytest.raises(NodegraphError, match="skew"):
        Anticipate().compute(Ctx(Anticipate, skew=0.95), poses=poses)
    with pytest.raises(NodegraphError, match="unknown pose component or feature 'leg'"):
        Anticipate().compute(Ctx(Anticipate, components=["leg"]), poses=poses)
    res = CartoonFilter().compute(Ctx(CartoonFilter), poses=poses)["poses"]
    np.testing.assert_array_equal(res.column("torso.r"), poses.column("torso.r"))
    assert not np.array_equal(res.column("arm.theta"), poses.column("arm.theta"))


# ----------------------------------------------------------------------------- synthetic truth

GRAPHS = __import__("pathlib").Path(__file__).resolve().parents[2] / "graphs"


def test_metronome_truth_and_example_graph(tmp_path):
    import nodegraph as ng

    g = ng.load(str(GRAPHS / "metronome_anticipate_poses.json"), cache_dir=str(tmp_path))
    truth = g.evaluate("scene", "truth_poses")
    out = g.evaluate("anticipate", "poses")
    beater, edited = truth.column("beater.theta"), out.column("beater.theta")
    windows = out.annotations["anticipation"]["beater.theta"]["windows"]
    done = [w for w in windows if "skipped" not in w]
    assert len(done) >= 5
    changed = np.zeros(len(beater), bool)
    for w in done:
        i = w["tau"] - int(truth.frames[0])
        assert w["case"] == 1
        # tau is a turning point of the truth: its velocity changes sign next to it
        v = np.diff(beater)
        assert np.sign(v[i - 1]) != np.sign(v[i]) or np.sign(v[i - 2]) != np.sign(v[i - 1])
        # the recoil goes past the turning point, against the acceleration
        assert np.sign(w["recoil"]) == -np.sign(w["accel"])
        end = i + w["omega"]
        changed[i + 1:end] = True
        seg = edited[i:end + 1] - beater[i]
        assert (np.sign(w["recoil"]) * seg).max() == pytest.approx(abs(w["recoil"]), rel=0.25)
    np.testing.assert_array_equal(edited[~changed], beater[~changed])
    # only the beater was asked for: the body is exactly the truth
    for lab in ("body.phi", "body.r", "body.theta", "body.s"):
        np.testing.assert_array_equal(out.column(lab), truth.column(lab))


# ----------------------------------------------------------------------------- no pops (issue 12)


def _joins(signal, **opts):
    """Per edited window: (tau, L4, L5, sampled join / range, sampled snap), computed
    here from the output samples alone."""
    out, rec = anticipate_signal(signal, **opts)
    span = np.ptp(signal)
    rows = []
    for w in rec["windows"]:
        if "skipped" in w:
            continue
        tau = w["tau"]
        L4, L5 = w["landmarks"][3][0], w["landmarks"][4][0]
        e = int(round(L5)) - 1
        assert L5 == int(round(L5))                  # L5 is a sample of the original
        join = abs(out[e] - signal[e]) + abs((out[e] - out[e - 1])
                                             - (signal[e] - signal[e - 1]))
        speed = np.abs(np.diff(out[tau:e + 2])).max()
        rows.append((tau, L4, L5, join / span,
                     speed / np.abs(np.diff(signal[tau:e + 2])).max()))
    return out, rows


def _metronome_beater(length=150):
    from nodegraph.nodes.synthetic import synthetic_scene
    truth = synthetic_scene("metronome", length=length)["truth_poses"]
    return truth.values[:, truth.labels.index("beater.theta")]


@pytest.mark.parametrize("name", ["metronome", "pendulum20", "pendulum40", "pendulum100"])
def test_the_catch_up_lands_on_the_original_without_a_pop(name):
    signal = _metronome_beater() if name == "metronome" else \
        pendulum(n=300, period=float(name[len("pendulum"):]))
    out, rows = _joins(signal)
    assert len(rows) >= (9 if name == "metronome" else 4)
    for tau, L4, L5, join, snap in rows:
        assert join <= 0.05, (name, tau, join)
        assert L5 - L4 >= 3.0 - 1e-9, (name, tau)           # min_catch_up
        assert snap <= 3.0 + 1e-9, (name, tau)               # max_snap
    # the unbounded edit of before (catch-up inside the window) did pop here
    _, before = _joins(signal, min_catch_up=0.0, max_snap=None, max_join=np.inf)
    assert max(r[3] for r in before) > 0.15


def test_min_catch_up_and_max_snap_hold_on_their_own():
    signal = _metronome_beater()
    for min_catch_up in (3.0, 6.0):
        _, rows = _joins(signal, min_catch_up=min_catch_up, max_join=np.inf)
        assert all(L5 - L4 >= min_catch_up - 1e-9 for _, L4, L5, _, _ in rows)
    for max_snap in (3.0, 1.5):
        _, rows = _joins(signal, max_snap=max_snap, max_join=np.inf, emphasis=40.0)
        assert all(snap <= max_snap + 1e-9 for *_, snap in rows)
    # a catch-up that may not grow pops: the windows' own ends give joins far over 5%
    _, tight = _joins(signal, min_catch_up=0.0, max_snap=None, max_join=np.inf)
    _, fixed = _joins(signal)
    assert np.mean([r[3] for r in tight]) > 3 * np.mean([r[3] for r in fixed])


def test_a_crowded_window_recoils_earlier_rather_than_overlapping_the_next():
    """Turning points 8 frames apart leave no room to grow far: the catch-up stays
    before the next tau, and the recoil is moved earlier (and made shallower, to stay
    under max_snap) where it must be."""
    p = pendulum(n=120, period=16.0)
    out, rec = anticipate_signal(p)
    done = [w for w in rec["windows"] if "skipped" not in w]
    for a, b in zip(done[:-1], done[1:]):
        assert a["landmarks"][4][0] <= b["tau"]
    assert len(done) == 13 and all(w["join"] <= 0.05 for w in done)
    assert all(w.get("time_scale", 1.0) < 1.0 for w in done)
    # and shallower, so the edit stays under max_snap (3x the original's top speed)
    assert all(w.get("recoil_scale", 1.0) < 1.0 and w["snap"] <= 3.0 * (1 + 1e-9)
               for w in done)
    # the last turning point has the data's end 7 frames on: no catch-up fits without
    # a pop, so it is left alone rather than popped
    last = [w for w in rec["windows"] if w["tau"] == 112]
    assert len(last) == 1 and "no room for a catch-up" in last[0]["skipped"]
    np.testing.assert_array_equal(out[112:], p[112:])
    # the landmarks moved towards tau keep their order and their proportions
    for w in done:
        L = np.array(w["landmarks"])
        assert (np.diff(L[:, 0]) >= 0).all()
        assert (L[3, 0] - L[0, 0]) == pytest.approx(0.85 * w["time_scale"]
                                                    * (w["window_last"] - w["tau"]))
