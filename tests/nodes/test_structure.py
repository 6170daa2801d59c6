"""RecoverStructure (thesis 7.3; docs/thesis.md items 8-13).

The first tests feed hand-made Pivots (true pivots, chosen quality terms) to check the
bookkeeping: merging the two directions, thresholds, cycles, roots, references.  The
scene tests run EstimatePivots + RecoverStructure on SyntheticScene and on a four-bar
linkage generated here.
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from nodegraph.errors import CycleError, ParamError
from nodegraph.graph.types import PivotPair, Pivots, Tracks
from nodegraph.nodes import pose as P
from nodegraph.nodes import structure as S

from .test_pose import figure_poses, figure_skeleton, tracks_of


def hand_pivots(skeleton, extra=(), error=0.2, seed=0):
    """Both directions of every true joint with small pivot errors and good terms,
    plus ``extra`` pairs ``(a, b, pivot, r1)`` given explicitly."""
    rng = np.random.default_rng(seed)
    pairs = []
    for tree in skeleton.trees:
        for j in tree.joints:
            for a, b in ((j.child, j.parent), (j.parent, j.child)):
                pairs.append(PivotPair(a, b, j.pivot + rng.normal(0, error, 2),
                                       r1=0.5, r2=0.3, outside=0.0, quality=0.9))
    for a, b, piv, r1 in extra:
        pairs.append(PivotPair(a, b, piv, r1=r1, r2=0.3, outside=0.0, quality=0.0))
    return Pivots(tuple(pairs), method="hand")


def joint_set(skeleton):
    return {(j.parent, j.child) for t in skeleton.trees for j in t.joints}


def test_true_pairs_become_joints_and_bad_pairs_are_dropped():
    sk = figure_skeleton()
    tracks = tracks_of(sk, figure_poses(sk))
    # "lower about leg" does not rotate about a static point: a large residual
    piv = hand_pivots(sk, extra=[("lower", "leg", [100, 120], 25.0),
                                 ("leg", "lower", [100, 120], 25.0)])
    rec = S.recover_structure(tracks, piv)
    assert joint_set(rec) == joint_set(sk)
    assert [t.root for t in rec.trees] == ["torso", "ball"]
    assert rec.frame1 == 1001 and rec.image_size == sk.image_size
    for t in rec.trees:
        for j in t.joints:
            # the joint is the midpoint of its two estimates
            assert np.allclose(j.pivot, (j.pivot_parent + j.pivot_child) / 2)
            p = piv.get(j.child, j.parent).pivot
            assert np.allclose(j.pivot_parent, p)
            assert 0 < j.quality <= 1
    # references: clean data, so the frame-1 polygons: exactly when placed on frame 1;
    # placed by the fit over all frames they absorb the pivots' 0.2 px errors a little
    framed = S.recover_structure(tracks, piv, placement="frame1")
    for f, ref in framed.features.items():
        assert np.allclose(ref.reference, tracks.polygons[f][0], atol=1e-9)
        assert ref.layer == sk.features[f].layer
        assert np.abs(rec.features[f].reference - tracks.polygons[f][0]).max() < 0.5
    exact = S.recover_structure(tracks, hand_pivots(sk, error=0.0))
    for f, ref in exact.features.items():
        assert np.allclose(ref.reference, tracks.polygons[f][0], atol=1e-6)


def test_one_failing_direction_rejects_the_joint():
    sk = figure_skeleton()
    tracks = tracks_of(sk, figure_poses(sk))
    pairs = [p if not (p.feature == "leg" and p.about == "torso")
             else PivotPair("leg", "torso", p.pivot, r1=40.0, r2=0.3, outside=0.0)
             for p in hand_pivots(sk).pairs]
    notes = []
    rec = S.recover_structure(tracks, Pivots(tuple(pairs)), attach="none", warn=notes.append)
    assert ("torso", "leg") not in joint_set(rec)
    assert any(t.root == "leg" and not t.joints for t in rec.trees)   # rigid subject
    # never silently (issue 18 item 4): the best pair, its Q and the threshold
    left = [n for n in notes if "left unjointed" in n]
    assert len(left) == 1 and "torso and leg" in left[0]
    assert "Q = 0.0" in left[0] and "min_quality 0.5" in left[0]
    # one doll per person (the default): the leg is joined through that pair, warned
    notes = []
    doll = S.recover_structure(tracks, Pivots(tuple(pairs)), warn=notes.append)
    assert joint_set(doll) == joint_set(sk)
    assert len(doll.trees) == len(rec.trees) - 1
    assert any("joined torso and leg" in n and "rejected" in n for n in notes)
    # k and min_quality act on Q = exp(-k (r1 + r2 + Phi))
    rec = S.recover_structure(tracks, Pivots(tuple(pairs)), k=0.01)
    assert ("torso", "leg") in joint_set(rec)
    rec = S.recover_structure(tracks, hand_pivots(sk), min_quality=0.95, attach="none")
    assert joint_set(rec) == set()


def test_cycle_is_broken_by_a_spanning_tree_with_a_warning():
    sk = figure_skeleton()
    tracks = tracks_of(sk, figure_poses(sk))
    # upper and leg hinge near each other too, a bit worse than the true joints
    loop = [("upper", "leg", [106, 100], 1.5), ("leg", "upper", [106, 100], 1.5)]
    piv = hand_pivots(sk, extra=loop)
    warned = []
    rec = S.recover_structure(tracks, piv, warn=warned.append)
    assert joint_set(rec) == joint_set(sk)
    assert len(warned) == 1 and ("upper-leg" in warned[0] or "leg-upper" in warned[0])
    warned.clear()
    rec = S.recover_structure(tracks, piv, on_cycle="max_quality", warn=warned.append)
    assert joint_set(rec) == joint_set(sk) and "maximum-quality" in warned[0]
    with pytest.raises(CycleError) as e:
        S.recover_structure(tracks, piv, on_cycle="error")
    for f in ("torso", "upper", "leg"):
        assert f in str(e.value)


def test_root_is_the_center_then_the_least_moving_then_the_name():
    sk = figure_skeleton()
    tracks = tracks_of(sk, figure_poses(sk))
    # a chain leg - torso - upper - lower: centres torso and upper, torso moves less?
    rec = S.recover_structure(tracks, hand_pivots(sk))
    disp = {f: S.mean_displacement(tracks.polygons[f]) for f in ("torso", "upper")}
    assert rec.trees[0].root == min(disp, key=disp.get)
    rec = S.recover_structure(tracks, hand_pivots(sk), root="upper")
    assert rec.trees[0].root == "upper"
    assert joint_set(rec) == {("upper", "torso"), ("upper", "lower"), ("torso", "leg")}
    rec = S.recover_structure(tracks, hand_pivots(sk), root=["upper", "ball"])
    assert [t.root for t in rec.trees] == ["upper", "ball"]
    with pytest.raises(ParamError):
        S.recover_structure(tracks, hand_pivots(sk), root=["upper", "torso"])
    with pytest.raises(ParamError):
        S.recover_structure(tracks, hand_pivots(sk), root="nose")


def test_procrustes_reference_averages_the_noise_away():
    sk = figure_skeleton()
    v = figure_poses(sk)
    clean = tracks_of(sk, v)
    noisy = tracks_of(sk, v, noise=1.0, seed=1)
    ref = S.procrustes_mean(noisy.polygons["torso"])
    frame1 = noisy.polygons["torso"][0]
    truth = clean.polygons["torso"][0]
    # the shape (up to a similarity) is nearly exact; the placement is a 4-parameter
    # fit to the frame-1 polygon, so much better than that frame's raw vertices
    s, th, d = P.similarity_fit(ref, truth[None])
    shape_err = np.abs(P.apply_similarity(s[0], th[0], d[0], ref) - truth).max()
    assert shape_err < 0.3
    assert np.sqrt(np.mean(np.sum((ref - truth) ** 2, -1))) < \
        0.7 * np.sqrt(np.mean(np.sum((frame1 - truth) ** 2, -1)))


def test_feature_first_seen_late_gets_a_frame1_reference_through_its_parent():
    sk = figure_skeleton()
    v = figure_poses(sk)
    clean = tracks_of(sk, v)
    polys = {f: np.array(p) for f, p in clean.polygons.items()}
    polys["lower"][:15] = np.nan
    tracks = clean.replace(polygons=polys)
    # EstimatePivots gives "upper about lower" in lower's own frame-1 coordinates:
    # world pixels at frame 15, its first visible frame
    A, b = P.tree_transforms(sk, sk.trees[0], v, P.pose_labels(sk))["upper"]
    pairs = []
    for p in hand_pivots(sk, error=0.0).pairs:
        if p.about == "lower":
            p = PivotPair(p.feature, p.about, A[15] @ p.pivot + b[15], r1=p.r1, r2=p.r2,
                          outside=p.outside)
        pairs.append(p)
    rec = S.recover_structure(tracks, Pivots(tuple(pairs)))
    j = rec.joint_of("lower")
    assert np.allclose(j.pivot_child, j.pivot_parent) and np.allclose(j.pivot, [100, 164])
    # brought back through the parent "upper": where it would have been in frame 1
    # had it kept its frame-15 angle relative to upper (the pose fit absorbs the rest)
    ref = rec.features["lower"].reference
    poses = P.fit_poses(tracks, rec)
    back = P.poses_to_tracks(poses)
    err = np.linalg.norm(back.polygons["lower"][15:] - clean.polygons["lower"][15:], axis=-1)
    assert err.max() < 1e-6
    assert np.isfinite(ref).all()


def test_node_declares_the_contract_params():
    from nodegraph.nodes.structure import RecoverStructure
    names = {p.name for p in RecoverStructure.params}
    assert {"k", "min_quality", "on_cycle", "root"} <= names
    assert RecoverStructure.param("on_cycle").default == "spanning_tree"


# ----------------------------------------------------------------------------- scenes

def link_polygon(p, q, width, margin, n_long=3):
    """A bar from p to q (extended by ``margin`` beyond both) as a polygon in world
    coordinates: corners plus ``n_long - 1`` points along each long side."""
    p, q = np.asarray(p, float), np.asarray(q, float)
    u = (q - p) / np.linalg.norm(q - p)
    n = np.array([-u[1], u[0]])
    a, b = p - margin * u, q + margin * u
    side = [a + (b - a) * k / n_long for k in range(n_long + 1)]
    top = [x + n * width / 2 for x in side]
    bottom = [x - n * width / 2 for x in side[::-1]]
    return np.array(top + bottom)


def four_bar_tracks(n_frames=120, noise=0.0, seed=0):
    """A crank-rocker four-bar linkage: ground (static), crank, coupler, rocker, hinged
    in a closed loop ground-crank-coupler-rocker-ground."""
    o2, o4 = np.array([150.0, 200.0]), np.array([250.0, 200.0])
    a, b, c = 30.0, 90.0, 70.0
    th = np.linspace(0, 2 * np.pi, n_frames, endpoint=False) + 0.3
    polys = {k: [] for k in ("ground", "crank", "coupler", "rocker")}
    for t in th:
        A = o2 + a * np.array([np.cos(t), np.sin(t)])
        d = np.linalg.norm(o4 - A)
        # B: the intersection of the circles (A, b) and (o4, c) above the line A-o4
        x = (d ** 2 + b ** 2 - c ** 2) / (2 * d)
        h = np.sqrt(b ** 2 - x ** 2)
        u = (o4 - A) / d
        B = A + x * u + h * np.array([u[1], -u[0]])
        polys["ground"].append(link_polygon(o2, o4, 16, 10))
        polys["crank"].append(link_polygon(o2, A, 10, 8))
        polys["coupler"].append(link_polygon(A, B, 10, 8))
        polys["rocker"].append(link_polygon(o4, B, 10, 8))
    rng = np.random.default_rng(seed)
    out = {k: np.array(v) + (rng.normal(0, noise, np.shape(v)) if noise else 0)
           for k, v in polys.items()}
    layers = {"ground": 0, "crank": 1, "coupler": 2, "rocker": 3}
    return Tracks(1001 + np.arange(n_frames), (400, 300), out, layers)


def structure_graph(scene=None, tracks_path=None, **scene_params):
    """SyntheticScene (or ReadTracks) -> EstimatePivots -> RecoverStructure, defaults."""
    import nodegraph as ng
    g = ng.Graph()
    if tracks_path is None:
        g.add("SyntheticScene", id="scene", scene=scene, **scene_params)
    else:
        g.add("ReadTracks", id="scene", path=str(tracks_path))
    g.add("EstimatePivots", id="pivots")
    g.add("RecoverStructure", id="structure")
    g.connect("scene", "tracks", "pivots", "tracks")
    g.connect("scene", "tracks", "structure", "tracks")
    g.connect("pivots", "pivots", "structure", "pivots")
    return g


def compare_to_truth(skeleton, truth):
    """(missing joints, extra joints, roots, worst pivot error in px)."""
    got = {frozenset((j.parent, j.child)): j for t in skeleton.trees for j in t.joints}
    want = {frozenset((j.parent, j.child)): j for t in truth.trees for j in t.joints}
    worst = max((float(np.linalg.norm(got[k].pivot - want[k].pivot))
                 for k in got.keys() & want.keys()), default=0.0)
    roots = [t.root for t in skeleton.trees], [t.root for t in truth.trees]
    return want.keys() - got.keys(), got.keys() - want.keys(), roots, worst


@pytest.mark.parametrize("noise", [0.0, 0.5, 1.0])
@pytest.mark.parametrize("scene", ["metronome", "contraption", "walker"])
def test_scene_structure_is_recovered_exactly(scene, noise):
    g = structure_graph(scene, noise=noise)
    truth = g.evaluate("scene", "truth_skeleton")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        skeleton = g.evaluate("structure", "skeleton")
    missing, extra, (roots, true_roots), worst = compare_to_truth(skeleton, truth)
    assert not missing and not extra, (missing, extra)
    assert roots == true_roots
    # the walker's both hips and both shoulders hinge a few pixels apart: cycles whose
    # dropped joints are named in a warning; the pivots are within 2 px at 1 px noise
    assert worst < (1e-6 if noise == 0 else 2.0), worst
    print(f"{scene} noise {noise}: worst pivot error {worst:.3f} px")


def test_random_trees_are_recovered_in_at_least_95_percent_of_seeds():
    failures = []
    for seed in range(50):
        parts = 3 + seed % 7                       # 3 to 9 parts
        g = structure_graph("random_tree", noise=0.5, seed=seed, parts=parts)
        truth = g.evaluate("scene", "truth_skeleton")
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)
            skeleton = g.evaluate("structure", "skeleton")
        missing, extra, (roots, true_roots), _ = compare_to_truth(skeleton, truth)
        if missing or extra or roots != true_roots:
            failures.append((seed, parts, missing, extra, roots, true_roots))
    assert len(failures) <= 2, failures


def test_closed_loop_gives_a_tree_and_a_warning_or_the_thesis_error(tmp_path):
    from nodegraph.io.datafiles import write_tracks
    path = tmp_path / "four_bar.tracks.json"
    write_tracks(str(path), four_bar_tracks(noise=0.3))
    g = structure_graph(tracks_path=path)
    with pytest.warns(UserWarning, match="dropped the joints"):
        skeleton = g.evaluate("structure", "skeleton")
    assert len(skeleton.trees) == 1
    joints = {frozenset((j.parent, j.child)) for j in skeleton.trees[0].joints}
    loop = {frozenset(p) for p in (("ground", "crank"), ("crank", "coupler"),
                                   ("coupler", "rocker"), ("rocker", "ground"))}
    assert len(joints) == 3 and joints < loop            # a spanning tree of the loop
    g.set("structure", on_cycle="error")
    with pytest.raises(CycleError) as e:
        g.evaluate("structure", "skeleton")
    for f in ("ground", "crank", "coupler", "rocker"):
        assert f in str(e.value)
    assert "structure" in str(e.value)                   # names the node


# ----------------------------------------------------------------- real human motion

import dataclasses  # noqa: E402
import logging  # noqa: E402

from nodegraph.nodes.pivots import estimate_all_pivots  # noqa: E402

from .human_motion import landmark_tracks as read_landmark_tracks, walk_tracks  # noqa: E402


@pytest.fixture(scope="module")
def landmark_tracks(tmp_path_factory):
    """The jumping-jacks landmark tracks and their truth joints (human_motion.py)."""
    return read_landmark_tracks(tmp_path_factory.mktemp("jj"))


def scaled_tracks(tracks, factor):
    """The tracks scaled by ``factor`` about the origin (another plate resolution)."""
    w, h = tracks.image_size
    return dataclasses.replace(tracks, image_size=(round(w * factor), round(h * factor)),
                               polygons={f: p * factor for f, p in tracks.polygons.items()})


def doll_errors(skeleton, truth, factor=1.0):
    got = {frozenset((j.parent, j.child)): j.pivot / factor
           for t in skeleton.trees for j in t.joints}
    assert set(got) == set(truth)
    return {"-".join(sorted(k)): float(np.linalg.norm(got[k] - v)) for k, v in truth.items()}


def test_jumping_jacks_landmark_tracks_give_the_whole_doll_at_any_resolution(landmark_tracks):
    tracks, truth = landmark_tracks
    # the thesis's rule keeps 2 of the 9 joints (issue 17): the failure this fixes
    legacy = S.recover_structure(
        tracks, estimate_all_pivots(tracks, max_gap=0, loss="linear", motion="rigid"),
        decision="quality", attach="none", warn=lambda m: None)
    assert sum(len(t.joints) for t in legacy.trees) <= 3
    errors = []
    for factor in (1.0, 0.5, 2.0):
        t = scaled_tracks(tracks, factor)
        notes = []
        sk = S.recover_structure(t, estimate_all_pivots(t), warn=notes.append)
        assert [tree.root for tree in sk.trees] == ["torso"]
        err = doll_errors(sk, truth, factor)
        for name, e in err.items():
            if "forearm" in name or "shin" in name:        # elbows, knees: exact
                assert e < 1.5, (factor, name, e)
            elif "head" not in name:                        # shoulders, hips wander
                assert e < 15, (factor, name, e)
        errors.append(err)
        # the torso joints fail the articulation test (the landmarks wander): they
        # are joined into the doll with a warning naming each
        joined = [n for n in notes if n.startswith("joined")]
        assert joined and all("score" in n and "Q =" in n for n in joined)
    for err in errors[1:]:                                  # the same pivots, scaled
        for name, e in err.items():
            assert abs(e - errors[0][name]) < 0.05, name


def test_human_walk_is_one_connected_doll_with_its_swinging_joints_in_place():
    # issue 12 item 2: a bending spine (the torso polygon is not rigid), a nearly
    # rigid neck, a head that does not touch the torso; the thesis's rule splits it
    for seed in (0, 1):
        tracks, truth = walk_tracks(seed=seed)
        legacy = S.recover_structure(
            tracks, estimate_all_pivots(tracks, max_gap=0, loss="linear", motion="rigid"),
            decision="quality", attach="none", warn=lambda m: None)
        assert len(legacy.trees) > 1
        sk = S.recover_structure(tracks, estimate_all_pivots(tracks), warn=lambda m: None)
        assert len(sk.trees) == 1 and sk.trees[0].root == "torso"
        got = {(j.parent, j.child): j.pivot for j in sk.trees[0].joints}
        assert set(got) == set(truth)
        for joint, pivot in truth.items():
            if joint != ("torso", "head"):                   # the neck barely swings
                assert np.linalg.norm(got[joint] - pivot) < 6, (seed, joint)


def test_rejected_pairs_are_logged_with_their_reason(caplog):
    tracks, _ = walk_tracks(frames=80)
    piv = estimate_all_pivots(tracks)
    # the forearm turns about no static point of the torso: rejected, reason in note
    pair = piv.get("forearm", "torso")
    assert pair.score > 1 and "articulation score" in pair.note
    with caplog.at_level(logging.INFO, logger="nodegraph"):
        S.recover_structure(tracks, piv, warn=lambda m: None)
    lines = [r.getMessage() for r in caplog.records if "rejected" in r.getMessage()]
    assert any("torso-forearm" in m and "score" in m and "max_score 1" in m for m in lines)


def test_model_test_needs_no_resolution_dependent_k_and_quality_does():
    tracks, truth = walk_tracks()
    joints = []
    for factor in (0.5, 4.0):
        t = scaled_tracks(tracks, factor)
        piv = estimate_all_pivots(t)
        joints.append({(j.parent, j.child) for tr in
                       S.recover_structure(t, piv, warn=lambda m: None).trees
                       for j in tr.joints})
        # Q's pixel-scaled terms change with the resolution; the score does not
        q = [S.pair_quality(p) for p in piv.pairs]
        if factor == 0.5:
            q_small, s_small = q, [p.score for p in piv.pairs]
        else:
            assert not np.allclose(q, q_small, atol=0.05)
            assert np.allclose([p.score for p in piv.pairs], s_small, rtol=1e-3, atol=1e-3)
    assert joints[0] == joints[1] == set(truth)


def test_cli_verbose_prints_why_pairs_are_not_joints(tmp_path, capsys):
    import nodegraph as ng
    from nodegraph import cli

    g = ng.Graph()
    scene = g.add("SyntheticScene", id="scene", scene="walker", length=40, noise=0.5)
    piv = g.add("EstimatePivots", id="pivots")
    rec = g.add("RecoverStructure", id="structure")
    out = g.add("WriteSkeleton", id="write", path=str(tmp_path / "doll.skeleton.json"))
    g.connect(scene, "tracks", piv, "tracks")
    g.connect(scene, "tracks", rec, "tracks")
    g.connect(piv, "pivots", rec, "pivots")
    g.connect(rec, "skeleton", out, "skeleton")
    g.save(str(tmp_path / "g.json"))
    assert cli.main(["run", str(tmp_path / "g.json"), "--quiet", "--verbose"]) == 0
    err = capsys.readouterr().err
    assert any("rejected" in line and "articulation score" in line for line in err.splitlines())


def test_two_part_rig_with_two_pixels_of_noise_is_jointed_or_loudly_not():
    # issue 18 item 4: the pivot is found within a pixel, but Q falls under
    # min_quality at 2 px of noise; the thesis's rule then split the rig in silence
    from .test_pivots import PIVOT, hinged_pair

    a, b = hinged_pair()
    rng = np.random.default_rng(4)
    tracks = Tracks(frames=np.arange(1001, 1081), image_size=(400, 300),
                    polygons={"body": b + rng.normal(0, 2, b.shape),
                              "arm": a + rng.normal(0, 2, a.shape)},
                    layers={"body": np.ones(80), "arm": np.full(80, 2.0)})
    piv = estimate_all_pivots(tracks)
    assert min(S.pair_quality(p) for p in piv.pairs) < S.DEFAULT_MIN_QUALITY
    notes = []
    rec = S.recover_structure(tracks, piv, warn=notes.append)        # the model test
    assert {frozenset(j) for j in joint_set(rec)} == {frozenset(("body", "arm"))}
    assert not notes
    assert np.linalg.norm(rec.trees[0].joints[0].pivot - PIVOT) < 1.5
    strict = S.recover_structure(tracks, piv, decision="quality", attach="none",
                                 warn=notes.append)
    assert len(strict.trees) == 2
    assert len(notes) == 1 and "body" in notes[0] and "arm" in notes[0]
    assert "Q = 0." in notes[0] and "min_quality 0.5" in notes[0]
