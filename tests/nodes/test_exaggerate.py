"""Motion exaggeration (7.4.2, docs/thesis.md items 18-19) and OverridePose, on a hand-built
skeleton first, then on the synthetic walker's truth."""

import json

import numpy as np
import pytest

from nodegraph.errors import NodegraphError, ParamError
from nodegraph.graph.types import Poses
from nodegraph.nodes.exaggerate import (
    Exaggerate, OverridePose, exaggerate_poses, exaggeration_components,
    exaggeration_delta, held_labels, hold_weights, override_pose, parse_holds,
    pose_eigenmodel, white_noise_std)
from nodegraph.nodes.pose import forward_kinematics, pose_labels

from .pose_fixtures import Ctx, chain_skeleton


def gait_poses(n=120, noise=0.01, seed=0):
    """A periodic two-mode motion of every angle plus a little independent noise; the
    root translates (phi, r) and breathes in scale."""
    skel = chain_skeleton()
    labels = pose_labels(skel)
    rng = np.random.default_rng(seed)
    t = np.arange(n, dtype=np.float64)
    a, b = np.sin(2 * np.pi * t / 30), np.cos(2 * np.pi * t / 30)
    vals = np.zeros((n, len(labels)))
    mix = {"torso.theta": (0.05, 0.02), "torso.s": (0.02, 0.0), "arm.theta": (0.6, 0.1),
           "thigh.theta": (0.4, -0.2), "shin.theta": (-0.3, 0.5), "foot.theta": (0.2, 0.3)}
    for lab, (ka, kb) in mix.items():
        vals[:, labels.index(lab)] = ka * a + kb * b + noise * rng.standard_normal(n)
    vals[:, labels.index("torso.s")] += 1.0
    vals[:, labels.index("torso.r")] = 2.0 * t
    vals[:, labels.index("torso.phi")] = 0.1
    return Poses(vals, labels, skel, frames=np.arange(1001, 1001 + n))


def test_eigenmodel_is_a_whole_basis_with_fewer_frames_than_components():
    poses = gait_poses(n=4)                   # 4 frames, 6 modelled components
    cols = exaggeration_components(poses)
    model = pose_eigenmodel(poses.values, poses.times, cols)
    k = len(model.columns)
    assert k > 4 and model.axes.shape == (k, k)
    np.testing.assert_allclose(model.axes.T @ model.axes, np.eye(k), atol=1e-12)
    delta, _, _ = exaggeration_delta(poses.values, poses.times, cols, 2.0, 0.9)
    assert np.isfinite(delta).all()


def test_long_sequences_are_cheap():
    # the eigenmodel must not build a frames x frames matrix (a full SVD took 15 s
    # and 3 GB at 20000 frames)
    import time
    poses = gait_poses(n=20000)
    start = time.perf_counter()
    exaggerate_poses(poses, factor=2.0)
    assert time.perf_counter() - start < 5.0


def test_factor_one_is_the_identity():
    poses = gait_poses()
    out = exaggerate_poses(poses, factor=1.0)
    np.testing.assert_array_equal(out.values, poses.values)
    out = exaggerate_poses(poses, factor=1.0,
                           holds=[{"feature": "foot", "frames": "1010-1020"}])
    np.testing.assert_array_equal(out.values, poses.values)


def test_principal_modes_scale_by_factor_squared_noise_modes_unchanged():
    poses = gait_poses(noise=0.01)
    cols = exaggeration_components(poses)
    assert [poses.labels[c] for c in cols] == [l for l in poses.labels
                                               if l not in ("torso.phi", "torso.r")]
    out = exaggerate_poses(poses, factor=2.0, variance_kept=0.9, noise_floor=0.0)
    notes = out.annotations["exaggeration"]
    json.dumps(notes)
    assert notes["modes"] == 2                          # the two gait modes
    model = pose_eigenmodel(poses.values, poses.times, cols)
    before = model.project(poses.values, poses.times).var(axis=0, ddof=1)
    after = model.project(out.values, out.times).var(axis=0, ddof=1)
    np.testing.assert_allclose(before, model.eigenvalues, rtol=1e-10)
    np.testing.assert_allclose(after[:2], 4.0 * before[:2], rtol=1e-10)
    np.testing.assert_allclose(after[2:], before[2:], rtol=1e-9)
    # the roots' translation is never touched
    for lab in ("torso.phi", "torso.r"):
        np.testing.assert_array_equal(out.column(lab), poses.column(lab))
    # a clean joint's swing doubles about its mean
    arm0, arm1 = poses.column("arm.theta"), out.column("arm.theta")
    assert np.ptp(arm1) == pytest.approx(2 * np.ptp(arm0), rel=0.1)


def test_spinning_joint_drift_is_not_doubled():
    poses = gait_poses(noise=0.0)
    vals = np.array(poses.values)
    t = np.arange(len(vals), dtype=np.float64)
    i = poses.labels.index("arm.theta")
    swing = vals[:, i].copy()
    vals[:, i] = 0.08 * t + swing                       # keeps spinning, ~9.6 rad
    poses = poses.replace(values=vals)
    out = exaggerate_poses(poses, factor=2.0)
    slope0 = np.polyfit(t, poses.column("arm.theta"), 1)[0]
    slope1 = np.polyfit(t, out.column("arm.theta"), 1)[0]
    assert slope1 == pytest.approx(slope0, rel=1e-3)
    resid0 = poses.column("arm.theta") - np.polyval(np.polyfit(t, poses.column("arm.theta"), 1), t)
    resid1 = out.column("arm.theta") - np.polyval(np.polyfit(t, out.column("arm.theta"), 1), t)
    np.testing.assert_allclose(resid1, 2 * resid0, atol=1e-9)


def test_zero_variance_component_is_left_alone():
    poses = gait_poses()
    vals = np.array(poses.values)
    vals[:, poses.labels.index("torso.s")] = 1.0
    poses = poses.replace(values=vals)
    out = exaggerate_poses(poses, factor=3.0)
    np.testing.assert_array_equal(out.column("torso.s"), poses.column("torso.s"))
    assert "torso.s" not in out.annotations["exaggeration"]["components"]


def test_hold_weights_ramp():
    held = np.zeros(21, bool)
    held[5:8] = True            # frames 5-7
    held[15:17] = True          # frames 15-16
    w = hold_weights(held)
    assert (w[held] == 0).all()
    # before the first window: reaching 1 at the sequence's start
    np.testing.assert_allclose(w[:5], [1.0, 0.8, 0.6, 0.4, 0.2])
    # between 7 and 15 (8 frames apart): 1 halfway (frame 11), linear both ways
    np.testing.assert_allclose(w[8:15], [0.25, 0.5, 0.75, 1.0, 0.75, 0.5, 0.25])
    # after the last window: reaching 1 at the sequence's end (frame 20)
    np.testing.assert_allclose(w[17:], [0.25, 0.5, 0.75, 1.0])
    np.testing.assert_array_equal(hold_weights(np.zeros(5, bool)), 1.0)
    np.testing.assert_array_equal(hold_weights(np.ones(5, bool)), 0.0)


def test_held_foot_and_its_ancestors_follow_the_original_exactly():
    poses = gait_poses()
    skel = poses.skeleton
    assert held_labels(skel, poses.labels, "foot") == [
        "foot.theta", "shin.theta", "thigh.theta", "torso.theta", "torso.s"]
    holds = [{"feature": "foot", "frames": "1010-1024"},
             {"feature": "foot", "frames": "1070-1080"}]
    out = exaggerate_poses(poses, factor=2.0, holds=holds, noise_floor=0.0)
    held = np.r_[np.arange(9, 24), np.arange(69, 80)]
    for lab in held_labels(skel, poses.labels, "foot"):
        np.testing.assert_array_equal(out.column(lab)[held], poses.column(lab)[held])
    # the arm is not on the foot's path: it is exaggerated even while the foot is held
    assert np.abs(out.column("arm.theta")[held] - poses.column("arm.theta")[held]).max() > 0.05
    # after forward kinematics the held foot does not move at all in its held frames
    before = forward_kinematics(skel, poses.values, poses.labels)["foot"]
    after = forward_kinematics(skel, out.values, out.labels)["foot"]
    assert np.abs(after[held] - before[held]).max() == 0.0
    assert np.abs(after - before).max() > 1.0           # elsewhere it is exaggerated
    notes = out.annotations["exaggeration"]
    assert notes["holds"]["foot.theta"] == "1010-1024,1070-1080"
    assert notes["holds"]["torso.s"] == "1010-1024,1070-1080"
    # the blend follows the ramp: halfway between the windows the full exaggeration
    delta, _, _ = exaggeration_delta(poses.values, poses.times,
                                     exaggeration_components(poses), 2.0, 0.9)
    j = poses.labels.index("shin.theta")
    mid = (23 + 69) // 2
    assert out.values[mid, j] == pytest.approx(poses.values[mid, j] + delta[mid, j])
    assert out.values[30, j] == pytest.approx(poses.values[30, j] + delta[30, j] * 7 / 23)


def test_hold_errors_name_the_problem():
    poses = gait_poses()
    with pytest.raises(ParamError, match="unknown feature 'hand'"):
        parse_holds([{"feature": "hand", "frames": "1010-1020"}], poses)
    with pytest.raises(ParamError, match="1121-1130 are outside"):
        parse_holds([{"feature": "foot", "frames": "1110-1130"}], poses)
    with pytest.raises(ParamError, match="holds\\[0\\]"):
        parse_holds([{"feature": "foot"}], poses)
    with pytest.raises(ParamError, match="bad frames"):
        parse_holds([{"feature": "foot", "frames": "10-a"}], poses)
    with pytest.raises(ParamError, match=r"holds\[0\]: unknown feature \['foot'\]"):
        parse_holds([{"feature": ["foot"], "frames": "1001"}], poses)
    with pytest.raises(NodegraphError, match="unknown feature"):
        Exaggerate().compute(Ctx(Exaggerate, holds=[{"feature": "x", "frames": "1001"}]),
                             poses=poses)


def test_exaggerate_node_matches_the_function():
    poses = gait_poses()
    holds = [{"feature": "foot", "frames": "1001-1010"}]
    res = Exaggerate().compute(Ctx(Exaggerate, factor=1.5, holds=holds), poses=poses)
    np.testing.assert_array_equal(res["poses"].values,
                                  exaggerate_poses(poses, 1.5, 0.9, holds).values)


# ----------------------------------------------------------------------------- OverridePose

def test_override_spins_a_joint_over_the_first_50_frames():
    # Figure 7-12 (right): 0 to 2 pi in equal increments over the first 50 frames
    poses = gait_poses()
    out = override_pose(poses, "foot", keys=[[1001, 0.0], [1050, 2 * np.pi]])
    np.testing.assert_allclose(out.column("foot.theta")[:50], np.linspace(0, 2 * np.pi, 50))
    np.testing.assert_array_equal(out.column("foot.theta")[50:],
                                  poses.column("foot.theta")[50:])
    others = [i for i, l in enumerate(poses.labels) if l != "foot.theta"]
    np.testing.assert_array_equal(out.values[:, others], poses.values[:, others])


def test_override_values_keys_modes_and_errors():
    poses = gait_poses()
    out = override_pose(poses, "arm.theta", frames="1011-1013", values=[1.0, 2.0, 3.0])
    np.testing.assert_array_equal(out.column("arm.theta")[10:13], [1, 2, 3])
    out = override_pose(poses, "arm.theta", frames="1011-1013", values=0.5, mode="add")
    np.testing.assert_allclose(out.column("arm.theta")[10:13],
                               poses.column("arm.theta")[10:13] + 0.5)
    out = override_pose(poses, "arm.theta", frames="1001-1021",
                        keys=[[1001, 0.0], [1011, 1.0], [1021, 0.0]], interpolation="cubic")
    col = out.column("arm.theta")[:21]
    assert col[0] == 0 and col[10] == pytest.approx(1.0) and col[20] == pytest.approx(0.0)
    assert col.max() == pytest.approx(1.0, abs=0.05) and np.all(np.diff(col[:10]) > 0)
    with pytest.raises(ParamError, match="unknown pose component 'hand'"):
        override_pose(poses, "hand", values=0.0)
    with pytest.raises(ParamError, match="1121-1125 are outside"):
        override_pose(poses, "arm", frames="1115-1125", values=0.0)
    with pytest.raises(ParamError, match="3 entries for 2 frames"):
        override_pose(poses, "arm", frames="1001-1002", values=[1, 2, 3])
    with pytest.raises(ParamError, match="exactly one of values or keys"):
        override_pose(poses, "arm", frames="1001-1002")
    with pytest.raises(ParamError, match="keys is empty"):
        override_pose(poses, "arm", keys=[])
    res = OverridePose().compute(Ctx(OverridePose, component="arm", values=0.25), poses=poses)
    assert (res["poses"].column("arm.theta") == 0.25).all()
    with pytest.raises(NodegraphError, match="outside"):
        OverridePose().compute(Ctx(OverridePose, component="arm", frames="900", values=0.0),
                               poses=poses)


# ----------------------------------------------------------------------------- synthetic walker

GRAPHS = __import__("pathlib").Path(__file__).resolve().parents[2] / "graphs"


def planted_frames(poses, feature, speed=0.5):
    """Frames where the foot neither arrives nor leaves by ``speed`` px or more (from
    the truth: this is how the walker graph's hold ranges were made)."""
    poly = forward_kinematics(poses.skeleton, poses.values, poses.labels)[feature]
    step = np.linalg.norm(np.diff(poly, axis=0), axis=2).max(axis=1)
    still = (np.r_[0.0, step] < speed) & (np.r_[step, 0.0] < speed)
    return poses.frames[still]


def test_walker_graph_holds_planted_feet_which_do_not_move(tmp_path):
    import nodegraph as ng
    from nodegraph.graph.framelist import format_frame_list, parse_frame_list

    g = ng.load(str(GRAPHS / "walker_exaggerate_poses.json"), cache_dir=str(tmp_path))
    truth = g.evaluate("scene", "truth_poses")
    holds = g.params("exaggerate")["holds"]
    assert g.params("exaggerate")["factor"] == 2.0
    for foot in ("foot_l", "foot_r"):
        written = sorted(f for h in holds if h["feature"] == foot
                         for f in parse_frame_list(h["frames"]))
        derived = [r for r in format_frame_list(planted_frames(truth, foot)).split(",")
                   if "-" in r]                     # runs of 2+ frames
        assert format_frame_list(written) == ",".join(derived)
    out = g.evaluate("exaggerate", "poses")
    before = forward_kinematics(truth.skeleton, truth.values, truth.labels)
    after = forward_kinematics(out.skeleton, out.values, out.labels)
    for h in holds:
        rows = np.array(parse_frame_list(h["frames"])) - int(truth.frames[0])
        assert np.abs(after[h["feature"]][rows] - before[h["feature"]][rows]).max() == 0.0
    # a caricature: the unheld arms swing twice as wide, the feet lift higher in swing
    for arm in ("upper_arm_l.theta", "upper_arm_r.theta"):
        assert np.ptp(out.column(arm)) == pytest.approx(2 * np.ptp(truth.column(arm)), rel=0.15)
    lift = lambda P: -P["foot_l"][..., 1].min()      # y down: the highest point of the foot
    assert lift(after) > lift(before) + 5.0


def test_a_noise_only_component_is_not_exaggerated():
    """A component that is only tracking noise stays as it was (the noise floor);
    with the floor off, standardising would have let its noise be scaled."""
    rng = np.random.default_rng(3)
    t = np.arange(200.0)
    smooth = np.stack([np.sin(2 * np.pi * t / 40), 0.5 * np.cos(2 * np.pi * t / 40 + 0.3),
                       0.3 * np.sin(2 * np.pi * t / 25)], axis=1)
    noise = 0.01 * rng.standard_normal(200)
    values = np.column_stack([smooth, noise])
    assert abs(white_noise_std(values)[3] - 0.01) < 0.002
    assert white_noise_std(values)[0] < 0.05 * values[:, 0].std()   # smooth: little
    delta, model, modes = exaggeration_delta(values, t, [0, 1, 2, 3], 2.0, 0.9, 3.0)
    assert 3 not in model.columns and np.all(delta[:, 3] == 0)
    assert np.abs(delta[:, 0]).max() > 0.5
    delta0, model0, _ = exaggeration_delta(values, t, [0, 1, 2, 3], 2.0, 0.99, 0.0)
    assert 3 in model0.columns and np.abs(delta0[:, 3]).max() > 0.005


def test_filters_unwrap_angles_read_wrapped():
    """Angles that arrive wrapped to (-pi, pi] (a file, a hand override) are unwrapped
    before filtering: the result is the unwrapped signal's, 2 pi shifts aside."""
    from nodegraph.nodes.anticipate import anticipate_poses, cartoon_filter_poses
    poses = gait_poses(noise=0.0)
    i = poses.labels.index("arm.theta")
    vals = np.array(poses.values)
    vals[:, i] += 0.05 * np.arange(len(vals))           # spins past pi
    spun = poses.replace(values=vals)
    wrapped = spun.replace(values=np.where(
        np.arange(vals.shape[1]) == i, np.angle(np.exp(1j * vals)), vals))
    for edit in (lambda p: exaggerate_poses(p, factor=2.0),
                 lambda p: cartoon_filter_poses(p, ["arm"]),
                 lambda p: anticipate_poses(p, ["arm"])):
        np.testing.assert_allclose(edit(wrapped).values, edit(spun).values, atol=1e-9)
