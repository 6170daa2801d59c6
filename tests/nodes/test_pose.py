"""FitPose / PoseToTracks (thesis 7.3, eq. 7.25; PAPER_NOTES 11-13).

Scenes are built here from a hand-made skeleton and poses through forward kinematics,
so the fit can be checked against exact truth; the SyntheticScene walker tests run the
whole chain through ng.Graph.
"""

from __future__ import annotations

import numpy as np
import pytest

from nodegraph.graph.types import FeatureRef, Joint, Poses, Skeleton, Tracks, Tree
from nodegraph.nodes import pose as P


def box(cx, cy, w, h, n_per_side=1):
    """An axis-aligned rectangle's corners (and optional extra points per side)."""
    corners = np.array([[-w / 2, -h / 2], [w / 2, -h / 2], [w / 2, h / 2], [-w / 2, h / 2]])
    pts = []
    for i in range(4):
        a, b = corners[i], corners[(i + 1) % 4]
        for k in range(n_per_side):
            pts.append(a + (b - a) * k / n_per_side)
    return np.array(pts) + [cx, cy]


def figure_skeleton() -> Skeleton:
    """A small two-level figure: torso with an arm (upper + lower) and a leg, and a
    rigid ball that joins nothing (a tree of its own)."""
    feats = {"torso": box(100, 100, 30, 60, 2), "upper": box(100, 145, 10, 40),
             "lower": box(100, 178, 8, 30), "leg": box(112, 60, 10, 40),
             "ball": box(220, 80, 16, 16, 2)}
    joints = (Joint("torso", "upper", [100, 127]), Joint("upper", "lower", [100, 164]),
              Joint("torso", "leg", [112, 78]))
    return Skeleton(trees=(Tree("torso", joints), Tree("ball")),
                    features={k: FeatureRef(v, i) for i, (k, v) in enumerate(feats.items())},
                    frame1=1001, image_size=(320, 240))


def figure_poses(skeleton: Skeleton, n_frames: int = 120) -> np.ndarray:
    labels = P.pose_labels(skeleton)
    t = np.arange(n_frames, dtype=float)
    v = np.zeros((n_frames, len(labels)))
    col = {lab: i for i, lab in enumerate(labels)}
    v[:, col["torso.phi"]] = 0.3
    v[:, col["torso.r"]] = np.linspace(0, 40, n_frames)
    v[:, col["torso.theta"]] = 0.5 * np.sin(t / 20)
    v[:, col["torso.s"]] = 1 + 0.1 * np.sin(t / 30)
    v[:, col["upper.theta"]] = 1.2 * np.sin(t / 7)
    v[:, col["lower.theta"]] = 3.5 * np.sin(t / 11)       # swings past +-pi: unwrapping
    v[:, col["leg.theta"]] = 0.8 * np.sin(t / 13)
    v[:, col["ball.phi"]] = -2.0
    v[:, col["ball.r"]] = np.linspace(0, 25, n_frames)
    v[:, col["ball.theta"]] = np.linspace(0, 7, n_frames)  # spins more than a turn
    v[:, col["ball.s"]] = 1.0
    return v


def tracks_of(skeleton, values, noise=0.0, seed=0):
    polys = P.forward_kinematics(skeleton, values, P.pose_labels(skeleton))
    rng = np.random.default_rng(seed)
    if noise:
        polys = {f: p + rng.normal(0.0, noise, p.shape) for f, p in polys.items()}
    frames = skeleton.frame1 + np.arange(len(values))
    layers = {f: skeleton.features[f].layer for f in polys}
    return Tracks(frames, skeleton.image_size, polys, layers)


def max_vertex_error(a: Tracks, b: Tracks) -> float:
    return max(float(np.nanmax(np.linalg.norm(a.polygons[f] - b.polygons[f], axis=-1)))
               for f in a.polygons)


def rms_vertex_error(a: Tracks, b: Tracks) -> float:
    d = np.concatenate([np.sum((a.polygons[f] - b.polygons[f]) ** 2, -1).ravel()
                        for f in a.polygons])
    return float(np.sqrt(np.nanmean(d)))


# ----------------------------------------------------------------------------- tests

def test_similarity_fit_recovers_an_lcat_and_skips_missing_vertices():
    ref = box(10, 20, 8, 5, 2)
    s, th, d = 1.3, 2.8, np.array([4.0, -7.0])
    dst = P.apply_similarity(s, th, d, ref)[None].copy()
    dst[0, 3] = np.nan
    fs, fth, fd = P.similarity_fit(ref, dst)
    assert np.allclose([fs[0], fth[0]], [s, th]) and np.allclose(fd[0], d)
    one = np.full_like(dst, np.nan)
    one[0, 0] = dst[0, 0]
    assert np.isnan(P.similarity_fit(ref, one)[0][0])


def test_truth_poses_to_tracks_reproduce_the_clean_tracks_exactly():
    sk = figure_skeleton()
    v = figure_poses(sk)
    clean = tracks_of(sk, v)
    poses = Poses(v, P.pose_labels(sk), sk, clean.frames, layers=clean.layers)
    back = P.poses_to_tracks(poses)
    assert max_vertex_error(back, clean) < 1e-6
    assert list(back.frames) == list(clean.frames)
    assert back.image_size == sk.image_size
    assert np.array_equal(back.layers["upper"], clean.layers["upper"])


@pytest.mark.parametrize("method", ["least_squares", "nelder_mead"])
def test_fit_on_clean_tracks_round_trips(method):
    sk = figure_skeleton()
    v = figure_poses(sk, 60 if method == "nelder_mead" else 120)
    clean = tracks_of(sk, v)
    poses = P.fit_poses(clean, sk, method=method)
    assert poses.labels == tuple(P.pose_labels(sk))
    assert list(poses.frames) == list(clean.frames)
    assert max_vertex_error(P.poses_to_tracks(poses), clean) < 0.01
    # the pose vector itself is recovered, angles unwrapped over time (lower.theta
    # swings to +-3.5 rad, the ball spins through 7 rad)
    assert np.abs(poses.values - v).max() < 1e-4


def test_fit_on_noisy_tracks_is_closer_to_the_truth_than_its_input():
    sk = figure_skeleton()
    v = figure_poses(sk)
    clean = tracks_of(sk, v)
    noisy = tracks_of(sk, v, noise=1.0, seed=3)
    fitted = P.poses_to_tracks(P.fit_poses(noisy, sk))
    assert rms_vertex_error(fitted, clean) < 0.6 * rms_vertex_error(noisy, clean)


def test_missing_vertices_features_and_frames_are_handled():
    sk = figure_skeleton()
    v = figure_poses(sk)
    clean = tracks_of(sk, v)
    polys = {f: np.array(p) for f, p in clean.polygons.items()}
    polys["torso"][10, [0, 3]] = np.nan           # lost vertices
    polys["lower"][20:30] = np.nan                # a hidden leaf: its angle interpolates
    polys["upper"][25:28] = np.nan                # ...and its parent too, for a while
    for f in polys:                               # nothing of the figure in 40-44
        if f != "ball":
            polys[f][40:45] = np.nan
    polys["ball"][:5] = np.nan                    # a tree first seen late: carried back
    poses = P.fit_poses(clean.replace(polygons=polys), sk)
    assert np.isfinite(poses.values).all()
    err = np.abs(poses.values - v)
    col = {lab: i for i, lab in enumerate(poses.labels)}
    seen = np.ones(len(v), bool)
    seen[20:30] = seen[40:45] = False
    assert err[seen][:, col["lower.theta"]].max() < 1e-4
    # where nothing was seen the pose is interpolated between its neighbours
    lin = np.interp(np.arange(40, 45), [39, 45], v[[39, 45], col["torso.r"]])
    assert np.allclose(poses.values[40:45, col["torso.r"]], lin, atol=1e-4)
    assert np.allclose(poses.values[:5, col["ball.theta"]], v[5, col["ball.theta"]], atol=1e-4)
    assert err[10].max() < 1e-4


def test_root_hidden_at_the_start_while_a_child_is_seen():
    sk = figure_skeleton()
    v = figure_poses(sk, 40)
    clean = tracks_of(sk, v)
    polys = {f: np.array(p) for f, p in clean.polygons.items()}
    polys["torso"][:5] = np.nan
    poses = P.fit_poses(clean.replace(polygons=polys), sk)
    assert np.isfinite(poses.values).all()
    assert np.abs(poses.values[5:] - v[5:]).max() < 1e-6


def test_phi_is_kept_while_the_root_is_at_rest():
    sk = figure_skeleton()
    v = figure_poses(sk, 40)
    col = {lab: i for i, lab in enumerate(P.pose_labels(sk))}
    v[:, col["torso.r"]] = np.r_[np.zeros(10), np.linspace(0, 20, 20), np.zeros(10)]
    v[30:, col["torso.phi"]] = 0.3
    poses = P.fit_poses(tracks_of(sk, v), sk)
    phi = poses.values[:, col["torso.phi"]]
    # before the root moves phi takes the first defined direction; at rest afterwards
    # it keeps the last one instead of jumping to atan2(0, 0)
    assert np.allclose(phi, 0.3, atol=1e-6)


def test_nodes_are_registered_with_their_defaults():
    import nodegraph as ng
    from nodegraph.nodes.pose import FitPose, PoseToTracks
    assert FitPose.param("method").default == "least_squares"
    assert PoseToTracks.outputs[0].name == "tracks"
    # the walker tests below run FitPose and PoseToTracks through ng.Graph
    assert "FitPose" in ng.registry() and "PoseToTracks" in ng.registry()


# ----------------------------------------------------------------------------- walker

def walker_graph(noise):
    """SyntheticScene walker -> EstimatePivots -> RecoverStructure -> FitPose ->
    PoseToTracks, and the truth poses -> PoseToTracks, all at defaults."""
    import nodegraph as ng
    g = ng.Graph()
    g.add("SyntheticScene", id="scene", scene="walker", noise=noise)
    g.add("SyntheticScene", id="clean", scene="walker", noise=0.0)
    g.add("EstimatePivots", id="pivots")
    g.add("RecoverStructure", id="structure")
    g.add("FitPose", id="fit")
    g.add("PoseToTracks", id="fitted")
    g.add("PoseToTracks", id="truth")
    g.connect("scene", "tracks", "pivots", "tracks")
    g.connect("scene", "tracks", "structure", "tracks")
    g.connect("pivots", "pivots", "structure", "pivots")
    g.connect("scene", "tracks", "fit", "tracks")
    g.connect("structure", "skeleton", "fit", "skeleton")
    g.connect("fit", "poses", "fitted", "poses")
    g.connect("clean", "truth_poses", "truth", "poses")
    return g


def test_walker_round_trips_on_clean_tracks():
    import warnings
    g = walker_graph(0.0)
    clean = g.evaluate("clean", "tracks")
    # truth poses -> PoseToTracks: the clean tracks
    assert max_vertex_error(g.evaluate("truth", "tracks"), clean) < 1e-6
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)       # the walker's cycle warning
        poses = g.evaluate("fit", "poses")
    fitted = g.evaluate("fitted", "tracks")
    # clean tracks -> FitPose -> PoseToTracks: the clean tracks again
    assert max_vertex_error(fitted, clean) < 0.01
    assert list(poses.frames) == list(clean.frames)
    assert list(fitted.frames) == list(clean.frames)
    assert fitted.image_size == clean.image_size
    for f in clean.features:
        assert np.array_equal(poses.layers[f], clean.layers[f])
        assert np.array_equal(fitted.layers[f], clean.layers[f])


@pytest.mark.parametrize("noise", [0.5, 1.0])
def test_walker_fit_is_much_closer_to_the_truth_than_the_noisy_input(noise):
    import warnings
    g = walker_graph(noise)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        fitted = g.evaluate("fitted", "tracks")
    clean = g.evaluate("clean", "tracks")
    noisy = g.evaluate("scene", "tracks")
    ratio = rms_vertex_error(fitted, clean) / rms_vertex_error(noisy, clean)
    print(f"walker noise {noise}: fitted/input RMS vertex error {ratio:.3f}")
    assert ratio <= 0.6


def test_walker_fit_survives_occlusion():
    """A far arm hidden behind the torso for 20 frames, a foot out of shot for 10, a
    few lost vertices: the fit uses what is present, interpolates the hidden angles,
    and stays exact where the tracks are (clean data)."""
    import warnings
    from nodegraph.nodes.pivots import estimate_all_pivots
    from nodegraph.nodes.structure import recover_structure
    from nodegraph.nodes.synthetic import build_scene, scene_poses, scene_tracks
    model = build_scene("walker", length=100)
    clean = scene_tracks(model)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        skeleton = recover_structure(clean, estimate_all_pivots(clean))
    polys = {f: np.array(p) for f, p in clean.polygons.items()}
    polys["upper_arm_l"][30:50] = np.nan
    polys["forearm_l"][30:50] = np.nan
    polys["foot_r"][60:70] = np.nan
    polys["torso"][80, :3] = np.nan
    poses = P.fit_poses(clean.replace(polygons=polys), skeleton)
    assert np.isfinite(poses.values).all()
    fitted = P.poses_to_tracks(poses)
    seen = {f: np.isfinite(polys[f]).all(-1).any(-1) for f in polys}
    for f in polys:
        err = np.linalg.norm(fitted.polygons[f] - clean.polygons[f], axis=-1)[seen[f]]
        assert err.max() < 0.01, f
    # hidden stretches: linear in the pose angles between the frames that see them
    truth = scene_poses(model)
    col = poses.labels.index("upper_arm_l.theta")
    lin = np.interp(np.arange(30, 50), [29, 50], truth.values[[29, 50], col])
    assert np.abs(poses.values[30:50, col] - lin).max() < 1e-6
