"""FitPose / PoseToTracks (thesis 7.3, eq. 7.25; docs/thesis.md items 11-13).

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


def walker_fit_inputs(length=100, seed=0):
    """The walker's model, clean tracks and the structure recovered from them."""
    import warnings
    from nodegraph.nodes.pivots import estimate_all_pivots
    from nodegraph.nodes.structure import recover_structure
    from nodegraph.nodes.synthetic import build_scene, scene_tracks
    model = build_scene("walker", length=length, seed=seed)
    clean = scene_tracks(model)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", UserWarning)
        skeleton = recover_structure(clean, estimate_all_pivots(clean))
    return model, clean, skeleton


def test_walker_fit_survives_occlusion():
    """A far arm hidden behind the torso for 20 frames mid-swing, a foot out of shot
    for 10, a few lost vertices: the fit uses what is present, stays exact where the
    tracks are (clean data), and fills the hidden arm's angles from the pose space's
    principal modes at well under half the error of linear interpolation."""
    from nodegraph.nodes.synthetic import scene_poses
    model, clean, skeleton = walker_fit_inputs()
    polys = {f: np.array(p) for f, p in clean.polygons.items()}
    polys["upper_arm_l"][30:50] = np.nan
    polys["forearm_l"][30:50] = np.nan
    polys["foot_r"][60:70] = np.nan
    polys["torso"][80, :3] = np.nan
    tracks = clean.replace(polygons=polys)
    poses = P.fit_poses(tracks, skeleton)
    assert np.isfinite(poses.values).all()
    fitted = P.poses_to_tracks(poses)
    seen = {f: np.isfinite(polys[f]).all(-1).any(-1) for f in polys}
    for f in polys:
        err = np.linalg.norm(fitted.polygons[f] - clean.polygons[f], axis=-1)[seen[f]]
        assert err.max() < 0.01, f
    truth = scene_poses(model)
    linear = P.fit_poses(tracks, skeleton, fill="linear")
    for label in ("upper_arm_l.theta", "forearm_l.theta"):
        col = poses.labels.index(label)
        true = truth.values[30:50, truth.labels.index(label)]
        # fill="linear" is linear in the pose angles between the frames that see them
        lin = np.interp(np.arange(30, 50), [29, 50], truth.values[[29, 50], truth.labels.index(label)])
        assert np.abs(linear.values[30:50, col] - lin).max() < 1e-6
        lin_err = np.abs(lin - true).max()
        ours = np.abs(poses.values[30:50, col] - true).max()
        print(f"{label}: hidden 20 frames, max error linear {lin_err:.3f} rad, "
              f"low-rank {ours:.4f} rad")
        assert ours <= 0.5 * lin_err
    assert poses.annotations["fit"]["fill"]["torso"]["method"] == "low_rank"


def test_low_rank_complete_recovers_a_rank_two_matrix_and_keeps_known_entries():
    t = np.arange(60.0)
    basis = np.stack([np.sin(t / 5), np.cos(t / 5)], 1)
    X = basis @ np.array([[1.0, 0.3, -2.0, 0.7], [0.5, -1.0, 0.2, 1.5]]) + [3, -1, 0, 2]
    known = np.ones_like(X, bool)
    known[20:35, 1] = known[40:50, 3] = False
    out = P.low_rank_complete(np.where(known, X, 0.0), known, 2)
    assert np.array_equal(out[known], X[known])
    assert np.abs(out - X).max() < 1e-4
    # the validated choice picks the low-rank fill for it, linear for independent noise
    filled, info = P.fill_hidden_components(np.where(known, X, np.nan), known, np.ones(4))
    assert info["method"] == "low_rank" and np.abs(filled - X).max() < 1e-4
    rng = np.random.default_rng(0)
    walk = np.cumsum(rng.normal(size=(60, 4)), 0)          # no shared structure
    _, info = P.fill_hidden_components(np.where(known, walk, np.nan), known, np.ones(4))
    assert info["validation_rms"]["linear"] <= min(info["validation_rms"].values()) + 1e-12
    assert info["method"] == "linear"


def glitch_tracks(tracks, feature, fraction, rng, low=20.0, high=40.0):
    """``tracks`` with ``fraction`` of the frames of ``feature`` displaced as a whole
    by ``low``-``high`` px in random directions (a tracker that jumps).  Returns the
    tracks and the glitched frame numbers."""
    polys = {f: np.array(p) for f, p in tracks.polygons.items()}
    rows = np.sort(rng.choice(tracks.n_frames, max(1, round(fraction * tracks.n_frames)),
                              replace=False))
    angle = rng.uniform(0.0, 2 * np.pi, len(rows))
    size = rng.uniform(low, high, len(rows))
    polys[feature][rows] += (size[:, None] * np.stack([np.cos(angle), np.sin(angle)], -1))[:, None]
    return tracks.replace(polygons=polys), [int(n) for n in np.asarray(tracks.frames)[rows]]


@pytest.mark.parametrize("feature", ["forearm_r", "shin_l", "torso"])
def test_walker_fit_rejects_tracker_glitches(feature):
    """5% of the frames of one feature displaced by 20-40 px (noise 0.5 px): FitPose
    flags exactly those feature-frames, and the re-synthesised polygons' RMS error
    against the truth stays within 1.15x of the unglitched fit's.  The bound: in a
    rejected frame the feature's angle is filled from the others (the walk's
    principal modes), about as accurate as the fit; even if those 5% of one of 12
    features' frames were off by 3x the noise-level error, the RMS over all features
    would grow by sqrt(1 + 0.05 / 12 * 8) = 1.02x, so 1.15x leaves room for the
    fill and for the neighbouring features' refits, while the plain least-squares
    fit (robust pass off) carries the glitch into the pose, at 3x or more."""
    import nodegraph as ng
    g = ng.Graph()
    g.add("SyntheticScene", id="scene", scene="walker", noise=0.5, seed=1)
    g.add("SyntheticScene", id="clean", scene="walker", noise=0.0, seed=1)
    noisy, clean = g.evaluate("scene", "tracks"), g.evaluate("clean", "tracks")
    skeleton = g.evaluate("clean", "truth_skeleton")
    bad, frames = glitch_tracks(noisy, feature, 0.05, np.random.default_rng(7))
    base = rms_vertex_error(P.poses_to_tracks(P.fit_poses(noisy, skeleton)), clean)
    poses = P.fit_poses(bad, skeleton)
    robust = rms_vertex_error(P.poses_to_tracks(poses), clean)
    plain = rms_vertex_error(P.poses_to_tracks(P.fit_poses(bad, skeleton, outlier_threshold=0)),
                             clean)
    print(f"{feature}: glitched/clean RMS error robust {robust / base:.3f}, "
          f"plain {plain / base:.3f}")
    assert robust <= 1.15 * base
    assert plain >= 3.0 * base
    notes = poses.annotations["fit"]
    assert notes["outliers"] == {feature: frames}
    assert 0.4 < notes["noise_scale"]["torso"] < 0.6       # the tracks' 0.5 px noise
    # in a rejected frame the feature is not where the glitch put it
    err = np.linalg.norm(P.poses_to_tracks(poses).polygons[feature] - clean.polygons[feature],
                         axis=-1).mean(1)
    rows = [list(clean.frames).index(n) for n in frames]
    assert err[rows].max() < 2.0


def test_robust_pass_leaves_clean_tracks_alone():
    """On tracks with Gaussian noise only nothing is flagged and the poses are the
    plain least-squares ones exactly."""
    sk = figure_skeleton()
    noisy = tracks_of(sk, figure_poses(sk), noise=1.0, seed=3)
    robust = P.fit_poses(noisy, sk)
    plain = P.fit_poses(noisy, sk, outlier_threshold=0)
    assert robust.annotations["fit"]["outliers"] == {}
    assert robust.annotations["fit"]["down_weighted"] == {}
    assert np.array_equal(robust.values, plain.values)


def test_outlier_weights_taper_and_noise_scale():
    z = np.array([0.0, 2.9, 3.0, 4.5, 6.0, 20.0, np.nan])
    w = P.outlier_weights(z, 6.0)
    assert np.array_equal(w[[0, 1, 2]], [1.0, 1.0, 1.0])
    assert 0 < w[3] < 1 and w[4] == 0 and w[5] == 0 and w[6] == 0
    rng = np.random.default_rng(0)
    r = rng.normal(0, 0.7, 20000)
    r[:1000] += 30.0                                      # 5% gross errors
    assert abs(P.robust_noise_scale(r) - 0.7) < 0.05
    assert P.robust_noise_scale(np.zeros(10)) == P.MIN_NOISE_SCALE
