"""SyntheticScene and the rasterisation helpers (issue 3)."""

from __future__ import annotations

import cv2
import networkx as nx
import numpy as np
import pytest
import shapely
from shapely.geometry import Point, Polygon, box as shapely_box

import nodegraph as ng
from nodegraph.graph.types import Poses, Skeleton, Tree
from nodegraph.nodes import synthetic
from nodegraph.nodes.pose import (forward_kinematics, pose_labels, similarity_fit,
                                  tree_transforms)
from nodegraph.nodes.raster import coverage_in_box, over, polygon_bbox, polygon_coverage
from nodegraph.nodes.synthetic import (SCENES, build_scene, frame_transforms, poses_on_scene,
                                       scene_frames, scene_tracks, synthetic_scene,
                                       texture_rgb, transforms_to_values)

ROOTS = {"metronome": "body", "contraption": "red", "walker": "torso"}


def _expected_root(model):
    """The root rule of docs/thesis.md item 10, computed here from the tracks."""
    g = model.skeleton.graph().to_undirected()
    tracks = scene_tracks(model)
    moved = {f: np.linalg.norm(p - p[0], axis=-1).mean() for f, p in tracks.polygons.items()}
    return min(nx.center(g), key=lambda f: (moved[f], f))


LENGTH = 40          # frames per scene in these tests (renders are per frame anyway)
SEED = 3


@pytest.fixture(scope="module", params=SCENES)
def scene(request):
    return request.param, build_scene(request.param, length=LENGTH, seed=SEED)


# ============================================================================ raster


def test_square_coverage_is_exact():
    sq = np.array([[10.3, 10.3], [20.3, 10.3], [20.3, 20.3], [10.3, 20.3]])
    cov = polygon_coverage(sq, (40, 40))
    assert cov.dtype == np.float32 and cov.shape == (40, 40)
    assert cov.sum() == pytest.approx(100.0, abs=1e-4)
    assert cov[10, 10] == pytest.approx(0.49, abs=1e-6)      # corner pixel: 0.7 x 0.7
    assert cov[10, 11] == pytest.approx(0.7, abs=1e-6)       # edge pixel
    assert cov[15, 15] == 1.0 and cov[5, 5] == 0.0
    # orientation does not matter
    np.testing.assert_allclose(polygon_coverage(sq[::-1], (40, 40)), cov, atol=1e-6)


def test_coverage_matches_shapely_on_random_polygons_clipped_by_the_image():
    rng = np.random.default_rng(0)
    for _ in range(5):
        n = int(rng.integers(4, 13))
        ang = np.sort(rng.uniform(0, 2 * np.pi, n))
        rad = rng.uniform(4, 14, n)
        poly = np.c_[18 + rad * np.cos(ang), 14 + rad * np.sin(ang)]   # leaves the image
        cov = polygon_coverage(poly, (24, 28))
        sp = Polygon(poly)
        ref = np.array([[sp.intersection(shapely_box(j, i, j + 1, i + 1)).area
                         for j in range(28)] for i in range(24)])
        np.testing.assert_allclose(cov, ref, atol=1e-5)


def test_missing_or_degenerate_polygons_give_empty_masks():
    poly = np.array([[1.0, 1.0], [8.0, 1.0], [np.nan, 6.0]])
    assert polygon_coverage(poly, (10, 10)).sum() == 0
    assert polygon_bbox(poly, (10, 10)) is None
    assert polygon_coverage(np.zeros((2, 2)), (10, 10)).sum() == 0
    off = np.array([[50.0, 50.0], [60.0, 50.0], [60.0, 60.0]])
    assert polygon_coverage(off, (10, 10)).sum() == 0


def test_hard_mask_and_box_helpers():
    tri = np.array([[2.0, 2.0], [30.0, 4.0], [10.0, 25.0]])
    soft = polygon_coverage(tri, (32, 32))
    hard = polygon_coverage(tri, (32, 32), aa=False)
    assert set(np.unique(hard)) <= {0.0, 1.0}
    np.testing.assert_array_equal(hard, (soft >= 0.5).astype(np.float32))
    box = polygon_bbox(tri, (32, 32), pad=1)
    assert (box.x0, box.y0, box.x1, box.y1) == (1, 1, 31, 26)
    np.testing.assert_allclose(coverage_in_box(tri, box), soft[box.slices], atol=1e-7)


def test_over_composites_in_place():
    dst = np.zeros((2, 2, 3), np.float32)
    src = np.ones((2, 2, 3), np.float32)
    a = np.array([[0.0, 0.25], [0.5, 1.0]], np.float32)
    out = over(dst, src, a)
    np.testing.assert_allclose(out[..., 0], a)
    assert out is not dst and not dst.any()          # without out=, dst is left alone
    assert over(dst, src, a, out=dst) is dst
    np.testing.assert_allclose(dst[..., 1], a)


# ============================================================================ scenes


def _interior_samples(model, tracks, index, part, margin=2.5, limit=150):
    """Pixel centres well inside ``part``'s polygon and away from every nearer part."""
    poly = Polygon(tracks.polygons[part][index])
    inner = poly.buffer(-margin)
    if inner.is_empty:
        return np.zeros((0, 2))
    nearer = [Polygon(tracks.polygons[f][index]).buffer(margin) for f in model.features
              if model.layers[f] > model.layers[part]]
    x0, y0, x1, y1 = inner.bounds
    xs = np.arange(np.floor(x0), np.ceil(x1)) + 0.5
    ys = np.arange(np.floor(y0), np.ceil(y1)) + 0.5
    pts = np.stack(np.meshgrid(xs, ys), -1).reshape(-1, 2)
    ok = shapely.contains_xy(inner, pts[:, 0], pts[:, 1])
    for q in nearer:
        ok &= ~shapely.contains_xy(q, pts[:, 0], pts[:, 1])
    keep = pts[ok]
    if len(keep) > limit:
        keep = keep[np.linspace(0, len(keep) - 1, limit).astype(int)]
    return keep


def _affine_from(ref, poly):
    """Least-squares affine ref -> poly, fitted independently of the renderer."""
    X = np.c_[ref, np.ones(len(ref))]
    M, *_ = np.linalg.lstsq(X, poly, rcond=None)
    return M[:2].T, M[2]


def test_tracks_match_the_rendered_textures(scene):
    name, model = scene
    tracks = scene_tracks(model)
    frames = scene_frames(model)
    w, h = model.image_size
    for index in (0, LENGTH // 2, LENGTH - 1):
        rgb = frames.frame(int(model.frames[index])).rgba()
        assert rgb.shape == (h, w, 4) and np.all(rgb[..., 3] == 1.0)
        checked = 0
        for part in model.features:
            pts = _interior_samples(model, tracks, index, part)
            if len(pts) == 0:
                continue
            A, b = _affine_from(model.skeleton.features[part].reference,
                                tracks.polygons[part][index])
            ref_pts = np.linalg.solve(A, (pts - b).T).T
            want = texture_rgb(model.textures[part], ref_pts)
            got = rgb[(pts[:, 1] - 0.5).astype(int), (pts[:, 0] - 0.5).astype(int), :3]
            err = np.abs(got - want)
            assert err.max() < 0.03, (name, part, index, err.max())
            assert np.median(err) < 0.006, (name, part, index)
            checked += 1
        assert checked >= len(model.features) - 2   # all but fully hidden parts


def test_truth_skeleton_is_a_tree_with_the_documented_root(scene):
    name, model = scene
    skel = model.skeleton
    root = skel.trees[0].root
    assert len(skel.trees) == 1 and root == ROOTS.get(name, _expected_root(model))
    assert root == _expected_root(model)       # every scene's root obeys the rule
    g = skel.graph()
    assert nx.is_tree(g.to_undirected()) and set(g.nodes) == set(skel.features)
    assert all(j.quality == 1.0 for j in skel.trees[0].joints)
    assert skel.frame1 == model.frames[0] and skel.image_size == model.image_size
    assert tuple(pose_labels(skel)) == model.labels


def test_forward_kinematics_of_the_truth_gives_the_clean_tracks(scene):
    name, model = scene
    tracks = scene_tracks(model)
    fk = forward_kinematics(model.skeleton, model.values, model.labels)
    for f in model.features:
        np.testing.assert_allclose(fk[f], tracks.polygons[f], atol=1e-9, rtol=0)
        # frame 1 is the reference itself
        np.testing.assert_allclose(tracks.polygons[f][0], model.skeleton.features[f].reference,
                                   atol=1e-9, rtol=0)
    # scene_tracks is FK itself, so also check the truth against the design it came from:
    # the design's own motion (its root, its rest shapes), placed in the image by one
    # scale and shift, is the tracks (the same generator build_scene draws the design from)
    rng = np.random.default_rng(np.random.SeedSequence([SEED, SCENES.index(name)]))
    design = getattr(synthetic, f"{name}_design")(LENGTH, rng)
    dskel = synthetic.design_skeleton(design)
    dpolys = forward_kinematics(dskel, design.values, pose_labels(dskel))
    src = np.concatenate([dpolys[f] for f in model.features], axis=1)
    dst = np.concatenate([tracks.polygons[f] for f in model.features], axis=1)
    s, th, d = similarity_fit(src[:1], dst[:1])
    assert abs(th[0]) < 1e-12                       # placing only scales and shifts
    np.testing.assert_allclose(s[0] * src + d[0], dst, atol=1e-8, rtol=0)
    # pose conventions at frame 1: relative angles 0, root [phi, r, theta, s] = [., 0, 0, 1]
    first = dict(zip(model.labels, model.values[0]))
    for lab, v in first.items():
        if lab.endswith(".s"):
            assert v == 1.0
        elif not lab.endswith(".phi"):
            assert v == 0.0, lab


def test_the_parts_move_rigidly_and_pivots_stay_put(scene):
    """Independent of FK: polygons are similar copies of the references, and each joint's
    pivot maps to the same world point through the parent and through the child."""
    name, model = scene
    tracks = scene_tracks(model)
    for f in model.features:
        ref = model.skeleton.features[f].reference
        d_ref = np.linalg.norm(ref[:, None] - ref[None], axis=-1)
        for poly in tracks.polygons[f][:: max(1, LENGTH // 5)]:
            d = np.linalg.norm(poly[:, None] - poly[None], axis=-1)
            s = d.sum() / d_ref.sum()
            np.testing.assert_allclose(d, s * d_ref, atol=1e-9)
    for j in model.skeleton.trees[0].joints:
        Ap, bp = _affine_from(model.skeleton.features[j.parent].reference,
                              tracks.polygons[j.parent][LENGTH // 2])
        Ac, bc = _affine_from(model.skeleton.features[j.child].reference,
                              tracks.polygons[j.child][LENGTH // 2])
        np.testing.assert_allclose(Ap @ j.pivot + bp, Ac @ j.pivot + bc, atol=1e-7)


def test_pivots_lie_inside_both_polygons(scene):
    name, model = scene
    for j in model.skeleton.trees[0].joints:
        both = Polygon(model.skeleton.features[j.parent].reference).intersection(
            Polygon(model.skeleton.features[j.child].reference))
        assert both.contains(Point(j.pivot)), (name, j.parent, j.child)


def test_every_joint_rotates_enough(scene):
    name, model = scene
    for lab, col in zip(model.labels, model.values.T):
        if lab.endswith(".theta") and not lab.startswith(model.skeleton.trees[0].root + "."):
            assert np.rad2deg(np.ptp(col)) > 20.0, (name, lab)


def test_same_seed_same_output_and_different_seed_different_output(scene):
    name, _ = scene
    a = synthetic_scene(name, length=12, seed=5)
    b = synthetic_scene(name, length=12, seed=5)
    c = synthetic_scene(name, length=12, seed=6)
    for f in a["tracks"].features:
        np.testing.assert_array_equal(a["tracks"].polygons[f], b["tracks"].polygons[f])
    np.testing.assert_array_equal(a["truth_poses"].values, b["truth_poses"].values)
    np.testing.assert_array_equal(a["frames"].frame(1006).rgba(), b["frames"].frame(1006).rgba())
    assert a["tracks"].content_hash() == b["tracks"].content_hash()
    assert a["tracks"].content_hash() != c["tracks"].content_hash()
    assert not np.array_equal(a["truth_poses"].values, c["truth_poses"].values)
    assert not np.array_equal(a["frames"].frame(1006).rgba(), c["frames"].frame(1006).rgba())


@pytest.mark.parametrize("name", SCENES)
def test_default_scenes_stay_in_view(name):
    for seed in (0, 1):
        model = build_scene(name, seed=seed)            # 100 frames, 960 x 540
        w, h = model.image_size
        pts = np.concatenate([p.reshape(-1, 2) for p in scene_tracks(model).polygons.values()])
        assert pts.min() >= 0 and pts[:, 0].max() <= w and pts[:, 1].max() <= h


def test_full_hd_works():
    model = build_scene("walker", length=10, width=1920, height=1080)
    img = scene_frames(model).frame(1005)
    assert img.shape == (1080, 1920)
    pts = np.concatenate([p.reshape(-1, 2) for p in scene_tracks(model).polygons.values()])
    assert pts[:, 0].max() > 1000       # placed for the full frame, not the default size


def test_walker_feet_are_planted_while_on_the_ground():
    model = build_scene("walker", length=100, seed=1)
    tracks = scene_tracks(model)
    ground = model.background.ground_y
    planted = 0
    for foot in ("foot_l", "foot_r"):
        p = tracks.polygons[foot]
        on = np.abs(p[..., 1] - ground) < 1e-6                 # (frames, vertices)
        both = on[1:] & on[:-1]
        step = np.linalg.norm(p[1:] - p[:-1], axis=-1)
        assert np.all(step[both] < 1e-6)
        planted += both.any(axis=1).sum()
        assert (p[..., 1] <= ground + 1e-6).all()              # never below the floor
    assert planted > 80                                         # ~60% stance per foot
    # the root translates: the walker crosses most of the frame
    assert np.ptp(tracks.polygons["torso"][:, :, 0].mean(1)) > 0.5 * model.image_size[0]


def test_walker_far_side_is_behind_and_hips_are_apart():
    model = build_scene("walker", length=10)
    lay = model.layers
    assert max(lay[f] for f in model.features if f.endswith("_l")) < lay["torso"]
    assert min(lay[f] for f in model.features if f.endswith("_r")) > lay["torso"]
    joints = {j.child: j.pivot for j in model.skeleton.trees[0].joints}
    height = np.ptp(np.concatenate([r.reference[:, 1] for r in model.skeleton.features.values()]))
    assert 0.015 * height < np.linalg.norm(joints["thigh_l"] - joints["thigh_r"]) < 0.06 * height
    assert 0.03 * height < np.linalg.norm(joints["upper_arm_l"] - joints["upper_arm_r"]) < 0.09 * height
    assert all(4 <= len(r.reference) <= 12 for r in model.skeleton.features.values())
    assert len(model.features) == 12


def test_random_tree_has_the_requested_parts_and_wide_joints():
    for parts in (2, 5, 9):
        model = build_scene("random_tree", length=60, seed=parts, parts=parts)
        assert len(model.features) == parts
        assert all(4 <= len(r.reference) <= 12 for r in model.skeleton.features.values())
        for lab, col in zip(model.labels[4:], model.values[:, 4:].T):
            assert np.rad2deg(np.ptp(col)) > 30.0, lab
        s = model.values[:, 3]                  # the root's scale
        assert np.ptp(s) > 0.01            # the root's scale varies too


def test_noise_touches_the_tracks_only():
    clean = synthetic_scene("contraption", length=30, seed=2)
    noisy = synthetic_scene("contraption", length=30, seed=2, noise=1.5)
    d = np.concatenate([(noisy["tracks"].polygons[f] - clean["tracks"].polygons[f]).ravel()
                        for f in clean["tracks"].features])
    assert 1.3 < d.std() < 1.7 and abs(d.mean()) < 0.2
    np.testing.assert_array_equal(noisy["truth_poses"].values, clean["truth_poses"].values)
    np.testing.assert_array_equal(noisy["frames"].frame(1010).rgba(), clean["frames"].frame(1010).rgba())


def test_rendering_is_lazy_per_frame(monkeypatch):
    calls = []
    real = synthetic.render_frame

    def counting(model, transforms, layers=None):
        calls.append(1)
        return real(model, transforms, layers)

    monkeypatch.setattr(synthetic, "render_frame", counting)
    out = synthetic_scene("walker", length=100)
    assert calls == []                        # building the scene renders nothing
    out["frames"].frame(1050)
    assert len(calls) == 1                    # frame 50 alone, not 1-49


def test_truth_poses_carry_frames_and_layers():
    out = synthetic_scene("metronome", length=20, first_frame=1)
    poses = out["truth_poses"]
    np.testing.assert_array_equal(poses.frames, np.arange(1, 21))
    assert set(poses.layers) == set(out["tracks"].features)
    np.testing.assert_array_equal(out["tracks"].frames, poses.frames)
    assert out["frames"].frame_numbers == tuple(range(1, 21))
    assert out["truth_poses"].labels[4] == "beater.theta"      # the thesis's 5th element


# ============================================================================ poses input


def test_given_truth_poses_reproduce_the_scene():
    base = synthetic_scene("walker", length=15, seed=4)
    again = synthetic_scene("walker", length=15, seed=4, poses=base["truth_poses"])
    for f in base["tracks"].features:
        np.testing.assert_array_equal(again["tracks"].polygons[f], base["tracks"].polygons[f])
    np.testing.assert_array_equal(again["frames"].frame(1007).rgba(), base["frames"].frame(1007).rgba())


def test_edited_poses_are_rendered_at_their_frames_with_the_scenes_textures():
    base = synthetic_scene("metronome", length=30, seed=1)
    poses = base["truth_poses"]
    values = poses.values.copy()
    values[:, poses.labels.index("beater.theta")] += np.linspace(0, 1.2, len(values))
    edited = poses.replace(values=values[5:15], frames=np.arange(2001, 2011), times=None,
                           layers={k: v[5:15] for k, v in poses.layers.items()})
    out = synthetic_scene("metronome", length=30, seed=1, poses=edited)
    assert out["frames"].frame_numbers == tuple(range(2001, 2011))
    np.testing.assert_array_equal(out["tracks"].frames, np.arange(2001, 2011))
    fk = forward_kinematics(base["truth_skeleton"], values[5:15], poses.labels)
    np.testing.assert_allclose(out["tracks"].polygons["beater"], fk["beater"], atol=1e-9)
    model = build_scene("metronome", length=30, seed=1)
    rgb = out["frames"].frame(2009).rgba()
    pts = _interior_samples(model, out["tracks"], 8, "beater", margin=2.0)
    A, b = _affine_from(model.skeleton.features["beater"].reference,
                        out["tracks"].polygons["beater"][8])
    want = texture_rgb(model.textures["beater"], np.linalg.solve(A, (pts - b).T).T)
    got = rgb[(pts[:, 1] - 0.5).astype(int), (pts[:, 0] - 0.5).astype(int), :3]
    assert np.abs(got - want).max() < 0.03


def test_poses_of_another_skeleton_are_mapped_onto_the_scene():
    """Poses fitted with a different root (as structure recovery might choose) describe
    the same motion: they are re-expressed in the scene's own labels."""
    model = build_scene("contraption", length=20, seed=2)
    skel = model.skeleton
    joints = tuple(synthetic.Joint(p, c, piv) for p, c, piv in synthetic._rooted_joints(
        [(j.parent, j.child, j.pivot) for j in skel.trees[0].joints], "base"))
    other = Skeleton((Tree("base", joints),), skel.features, skel.frame1, skel.image_size)
    labels = pose_labels(other)
    tf = tree_transforms(skel, skel.trees[0], model.values, model.labels)
    vals = transforms_to_values(other, tf, labels)
    poses = Poses(vals, labels, other, model.frames)
    np.testing.assert_allclose(poses_on_scene(model, poses), model.values, atol=1e-8)
    # a frame the poses leave undefined (NaN) is undefined in the truth: that frame
    # only, not every frame after it (np.unwrap spreads a NaN forward)
    holed = vals.copy()
    holed[7] = np.nan
    got = poses_on_scene(model, Poses(holed, labels, other, model.frames))
    assert np.isnan(got[7]).all()
    keep = np.arange(len(got)) != 7
    np.testing.assert_allclose(got[keep], model.values[keep], atol=1e-8)


def test_frame_transforms_agree_with_forward_kinematics():
    model = build_scene("random_tree", length=10, seed=1, parts=5)
    tf = frame_transforms(model, model.values[7])
    fk = forward_kinematics(model.skeleton, model.values, model.labels)
    for f, (A, b) in tf.items():
        np.testing.assert_allclose(model.skeleton.features[f].reference @ A.T + b, fk[f][7],
                                   atol=1e-9)


# ============================================================================ graph


def test_the_node_through_the_graph():
    g = ng.Graph()
    s = g.add("SyntheticScene", scene="metronome", length=10, width=320, height=180)
    tracks = g.evaluate(s, "tracks")
    frames = g.evaluate(s, "frames")
    skel = g.evaluate(s, "truth_skeleton")
    poses = g.evaluate(s, "truth_poses")
    assert tracks.features == ["body", "beater"] and skel.trees[0].root == "body"
    assert frames.frame(1004).shape == (180, 320) and poses.values.shape == (10, 5)
    # the poses input: an edited copy of the truth feeds back in
    g2 = ng.Graph()
    a = g2.add("SyntheticScene", scene="metronome", length=10, width=320, height=180)
    b = g2.add("SyntheticScene", scene="metronome", length=10, width=320, height=180)
    g2.connect(a, "truth_poses", b, "poses")
    np.testing.assert_array_equal(g2.evaluate(b, "tracks").polygons["beater"],
                                  tracks.polygons["beater"])


def test_a_frame_outside_the_scene_is_a_clear_error():
    from nodegraph.errors import NodegraphError
    frames = scene_frames(build_scene("metronome", length=10, width=128, height=96))
    with pytest.raises(NodegraphError, match=r"frame 1011 is not in the sequence "
                                             r"\(frames 1001-1010\)"):
        frames.frame(1011)


def test_frames_pickle_for_frame_tasks():
    """Farm workers receive the lazy Frames pickled: the per-frame function must travel."""
    import pickle
    frames = synthetic_scene("contraption", length=8, width=320, height=180)["frames"]
    a = frames.frame(1003).rgba()
    clone = pickle.loads(pickle.dumps(frames))
    np.testing.assert_array_equal(clone.frame(1003).rgba(), a)


def test_tile_warp_matches_exact_texture_evaluation():
    model = build_scene("walker", length=10, seed=2)
    tf = frame_transforms(model, model.values[6])
    fast = synthetic.render_frame(model, tf)
    exact = synthetic.render_frame(model, tf, exact=True)
    d = np.abs(fast - exact)
    assert d.max() < 0.03 and d.mean() < 1e-3


@pytest.mark.parametrize("name", SCENES)
def test_every_scene_builds_at_the_shortest_length(name):
    # length's minimum is 2 frames; the metronome's bursts used to need 10
    for length in (2, 5, 9):
        model = build_scene(name, length=length, width=128, height=96)
        assert model.values.shape[0] == length and np.isfinite(model.values).all()


def test_a_long_walker_walks_slower_rather_than_shrinking():
    """800 frames fit the frame by a slower gait, not a smaller figure: at the default
    size the hips and shoulders stay further apart than the tracking noise."""
    def height(model):
        pts = np.concatenate([f.reference for f in model.skeleton.features.values()])
        return np.ptp(pts[:, 1])

    short, long_ = build_scene("walker", length=100), build_scene("walker", length=800)
    assert height(long_) == pytest.approx(height(short), rel=0.05)
    assert height(short) > 0.4 * 540


# ============================================================================ realism (issue 19)


def _display(rgba):
    return synthetic.encode_srgb(rgba[..., :3].astype(np.float64))


def test_grain_has_the_asked_std_on_the_display_image_and_is_seeded():
    kw = dict(length=12, width=320, height=180, seed=5)
    clean = synthetic_scene("walker", **kw)["frames"]
    grainy = synthetic_scene("walker", grain=0.03, **kw)["frames"]
    d = _display(grainy.frame(1006).rgba()) - _display(clean.frame(1006).rgba())
    assert d.std() == pytest.approx(0.03, rel=0.02) and abs(d.mean()) < 1e-3
    again = synthetic_scene("walker", grain=0.03, **kw)["frames"]
    np.testing.assert_array_equal(again.frame(1006).rgba(), grainy.frame(1006).rgba())
    other = _display(grainy.frame(1007).rgba()) - _display(clean.frame(1007).rgba())
    assert abs(np.corrcoef(d.ravel(), other.ravel())[0, 1]) < 0.02   # fresh grain per frame
    assert grainy.frame(1006).rgba().dtype == np.float32
    np.testing.assert_array_equal(grainy.frame(1006).rgba()[..., 3], 1.0)


def test_quantise_rounds_the_display_image_to_8_bits():
    kw = dict(length=6, width=320, height=180, seed=1)
    clean = _display(synthetic_scene("contraption", **kw)["frames"].frame(1003).rgba())
    q = _display(synthetic_scene("contraption", quantise=True, **kw)["frames"]
                 .frame(1003).rgba())
    levels = q * 255.0
    assert np.abs(levels - np.round(levels)).max() < 2e-3       # float32 linear round trip
    assert np.abs(q - clean).max() <= 0.5 / 255 + 2e-5
    assert len(np.unique(np.round(levels))) > 50                  # rounded, not posterised
    assert np.abs(q - clean).mean() == pytest.approx(0.25 / 255, rel=0.15)  # uniform error


def _one_box_model(speed, width=160, height=64):
    """A flat-coloured axis-aligned box sliding right at ``speed`` px/frame."""
    from nodegraph.graph.types import FeatureRef
    rect = np.array([[40.0, 20.0], [80.0, 20.0], [80.0, 44.0], [40.0, 44.0]])
    skel = Skeleton((Tree("box", ()),), {"box": FeatureRef(rect, 0.0)}, frame1=1,
                    image_size=(width, height))
    labels = tuple(pose_labels(skel))
    n = 9
    values = np.zeros((n, len(labels)))
    values[:, labels.index("box.r")] = speed * np.arange(n)
    values[:, labels.index("box.s")] = 1.0
    colour = np.array([0.9, 0.05, 0.02])
    tex = synthetic.TextureSpec("stripes", colour, colour, 10.0, 0.0, rect.mean(0))
    bg = synthetic.make_background(np.random.default_rng(0), width, height, None)
    model = synthetic.SceneModel("box", (width, height), np.arange(1, n + 1), skel, labels,
                                 values, {"box": 0.0}, {"box": tex}, bg)
    return model, rect, colour


def _box_alpha(model, colour, realism, frame):
    rgba = scene_frames(model, realism=realism).frame(frame).rgba()
    bg = model.background_image()[..., :3].astype(np.float64)
    diff = colour - bg
    return ((rgba[..., :3] - bg) * diff).sum(-1) / (diff * diff).sum(-1)


def test_motion_blur_turns_a_moving_edge_into_a_ramp_of_the_shutters_width():
    speed, shutter, frame = 8.0, 0.5, 5
    model, rect, colour = _one_box_model(speed)
    alpha = _box_alpha(model, colour, synthetic.Realism(motion_blur=shutter), frame)
    row = alpha[32]
    # the right edge sweeps [e - w/2, e + w/2]: pixel j's mean coverage of x < edge
    edge = rect[1, 0] + speed * (frame - 1)
    w = speed * shutter
    sweep = np.linspace(edge - w / 2, edge + w / 2, 4001)
    j = np.arange(len(row))
    want = np.clip(sweep[:, None] - j, 0.0, 1.0).mean(0)
    right = slice(int(edge) - 8, int(edge) + 8)
    np.testing.assert_allclose(row[right], want[right], atol=0.01)
    ramp = ((row[right] > 0.02) & (row[right] < 0.98)).sum()
    assert ramp == int(w)         # 4 px of travel from a pixel boundary: 4 pixels partly covered
    sharp = _box_alpha(model, colour, synthetic.Realism(), frame)[32]
    assert ((sharp[right] > 0.02) & (sharp[right] < 0.98)).sum() <= 1
    # a full-open shutter doubles it; the box's inside stays the box's colour
    full = _box_alpha(model, colour, synthetic.Realism(motion_blur=1.0), frame)[32]
    assert ((full[right] > 0.02) & (full[right] < 0.98)).sum() == int(speed)
    np.testing.assert_allclose(full[int(edge) - 30:int(edge) - 10], 1.0, atol=1e-4)


def test_sub_frame_poses_pass_through_the_frames_and_keep_a_steady_slide_steady():
    model, _, _ = _one_box_model(6.0)
    curve = synthetic.PoseCurve(model.frames, model.values, model.labels, ["box"])
    defined = model.values[:, model.labels.index("box.r")] > 0     # phi is moot at r = 0
    np.testing.assert_allclose(curve(model.frames)[defined], model.values[defined], atol=1e-9)
    t = np.array([2.25, 4.5, 6.75])
    np.testing.assert_allclose(curve(t)[:, model.labels.index("box.r")], 6.0 * (t - 1),
                               atol=1e-9)
    scene = build_scene("walker", length=20, seed=1)
    c = synthetic.PoseCurve(scene.frames, scene.values, scene.labels, ["torso"])
    fk = forward_kinematics(scene.skeleton, scene.values, scene.labels)
    fk_curve = forward_kinematics(scene.skeleton, c(scene.frames), scene.labels)
    for f in fk:
        np.testing.assert_allclose(fk_curve[f], fk[f], atol=1e-9)
    # between frames the curve bends as the motion does: a half-frame pose departs from
    # its neighbours' mean by about an eighth of the local second difference (the
    # midpoint error of a straight line), never by half of it (end intervals aside:
    # the spline's end conditions are a guess there)
    v = scene.values[:, 2:]                      # theta, s, joint angles (phi is moot)
    mid = c(scene.frames[:-1] + 0.5)[:, 2:]
    bend = np.abs(np.diff(v, 2, axis=0))
    local = np.maximum(np.r_[bend[:1], bend], np.r_[bend, bend[-1:]])   # (F-1, dims)
    dev = np.abs(mid - 0.5 * (v[:-1] + v[1:]))
    assert (dev[1:-1] <= 0.5 * local[1:-1] + 1e-9).all()


def test_motion_blur_leaves_still_parts_and_the_tracks_alone():
    kw = dict(length=20, width=320, height=180, seed=2)
    sharp = synthetic_scene("metronome", **kw)
    blurred = synthetic_scene("metronome", motion_blur=0.5, **kw)
    a, b = sharp["frames"].frame(1010).rgba(), blurred["frames"].frame(1010).rgba()
    model = build_scene("metronome", **kw)
    body = polygon_coverage(sharp["tracks"].polygons["body"][9], (180, 320)) == 1.0
    beater = np.zeros((180, 320), bool)
    curve = synthetic.PoseCurve(model.frames, model.values, model.labels, ["body"])
    swept = forward_kinematics(model.skeleton, curve(np.linspace(1009.6, 1010.4, 41)),
                               model.labels)["beater"]
    for poly in swept:           # wherever the beater is while the shutter is open
        beater |= polygon_coverage(poly, (180, 320)) > 0
    beater = cv2.dilate(beater.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    still = body & ~beater
    assert still.sum() > 500
    np.testing.assert_allclose(b[still], a[still], atol=1e-5)
    assert np.abs(b - a)[beater].max() > 0.05       # the swinging beater is smeared
    for f in sharp["tracks"].features:
        np.testing.assert_array_equal(blurred["tracks"].polygons[f],
                                      sharp["tracks"].polygons[f])


def test_keys_are_the_truth_at_the_key_frames_and_nan_elsewhere():
    out = synthetic_scene("walker", length=30, width=320, height=180, noise=0.7,
                          key_frames="1001,1021")
    keys, truth = out["keys"], out["truth_poses"]
    fk = forward_kinematics(out["truth_skeleton"], truth.values, truth.labels)
    at = np.isin(keys.frames, [1001, 1021])
    assert at.sum() == 2
    for f in keys.features:
        np.testing.assert_allclose(keys.polygons[f][at], fk[f][at], atol=1e-9)  # no noise
        assert np.isnan(keys.polygons[f][~at]).all()
        np.testing.assert_array_equal(keys.layers[f], out["tracks"].layers[f])
    default = synthetic_scene("walker", length=30, width=320, height=180)["keys"]
    have = np.isfinite(default.polygons["torso"]).all(axis=(1, 2))
    np.testing.assert_array_equal(np.nonzero(have)[0], [0])     # the first frame only


def test_key_frames_outside_the_scene_are_a_user_error():
    from nodegraph.errors import NodegraphError
    g = ng.Graph()
    s = g.add("SyntheticScene", scene="metronome", length=10, width=320, height=180,
              key_frames="1005,1050")
    with pytest.raises(NodegraphError, match=r"key_frames \[1050\]"):
        g.evaluate(s, "keys")


@pytest.mark.parametrize("distance", [-3.0, 2.5])
def test_roto_error_offsets_every_outline_by_that_distance(distance):
    kw = dict(length=12, width=960, height=540, seed=1)
    for name in ("walker", "contraption", "metronome"):
        exact = synthetic_scene(name, **kw)
        rough = synthetic_scene(name, roto_error=distance, key_frames="1001,1007", **kw)
        np.testing.assert_array_equal(rough["truth_poses"].values,
                                      exact["truth_poses"].values)
        for f in exact["tracks"].features:
            for i in (0, 6, 11):
                true = Polygon(exact["tracks"].polygons[f][i])
                got = rough["tracks"].polygons[f][i]
                assert got.shape == exact["tracks"].polygons[f][i].shape
                off = Polygon(got)
                # the result is shapely's mitred buffer of the true outline, with the
                # same vertices: each on the buffer's outline, the shapes agreeing
                ref = true.buffer(distance, join_style="mitre",
                                  mitre_limit=synthetic.MITRE_LIMIT)
                on = [ref.exterior.distance(Point(v)) for v in got]
                assert max(on) < 1e-6, f
                assert off.is_valid, f
                # (up to the corners the buffer cuts with vertices of its own: a sliver
                # along a tenth of the outline at most)
                assert off.symmetric_difference(ref).area < 0.1 * abs(distance) * true.length
                # so (almost) every edge is at the distance from the true outline
                mids = 0.5 * (got + np.roll(got, -1, 0))
                near = np.array([true.exterior.distance(Point(m)) for m in mids])
                assert np.mean(np.abs(near - abs(distance)) < 1e-6) >= 0.75, f
                assert (off.area < true.area) == (distance < 0)
                if i in (0, 6):
                    np.testing.assert_allclose(rough["keys"].polygons[f][i], got)
                else:
                    assert np.isnan(rough["keys"].polygons[f][i]).all()


# ============================================================================ camera shake (issue 11)

SHAKE = {"amplitude": 20, "roll": 2, "zoom": 3, "seed": 0}


def test_plate_tracks_mapped_by_the_true_camera_are_the_locked_off_tracks():
    kw = dict(length=30, width=320, height=180, seed=2, key_frames="1001,1020")
    locked = synthetic_scene("walker", **kw)
    shaken = synthetic_scene("walker", camera_shake=SHAKE, **kw)
    cam = shaken["truth_camera"]
    assert cam.reference == 1001 and cam.image_size == (320, 180)
    np.testing.assert_array_equal(cam.frames, locked["tracks"].frames)
    np.testing.assert_array_equal(cam.matrix(1001), np.eye(3))
    assert np.abs(cam.homographies[1:] - np.eye(3)).max() > 0.01     # the camera moves
    for out in ("tracks", "keys"):
        for f in locked[out].features:
            plate = shaken[out].polygons[f]
            back = np.stack([synthetic.apply_homography(H, p)
                             for H, p in zip(cam.homographies, plate)])
            np.testing.assert_allclose(back, locked[out].polygons[f], atol=1e-9)
            if out == "tracks":
                assert np.abs(plate[1:] - locked[out].polygons[f][1:]).max() > 1.0
    np.testing.assert_array_equal(shaken["truth_poses"].values, locked["truth_poses"].values)
    assert shaken["truth_skeleton"].content_hash() == locked["truth_skeleton"].content_hash()
    # locked off, the camera is the identity at every frame
    np.testing.assert_array_equal(locked["truth_camera"].homographies,
                                  np.broadcast_to(np.eye(3), (30, 3, 3)))


def _stabilise(rgba, H):
    """The plate warped into the reference space by ``H`` (pixel-centre conventions)."""
    T = np.array([[1.0, 0.0, -0.5], [0.0, 1.0, -0.5], [0.0, 0.0, 1.0]])
    return cv2.warpPerspective(rgba, T @ H @ np.linalg.inv(T), rgba.shape[1::-1],
                               flags=cv2.INTER_CUBIC)


def test_the_plate_is_the_set_seen_through_the_moving_camera_with_no_border():
    kw = dict(length=40, width=320, height=180, seed=1)
    for name in ("contraption", "walker"):
        locked = synthetic_scene(name, **kw)
        shaken = synthetic_scene(name, camera_shake=SHAKE, **kw)
        cam = shaken["truth_camera"]
        floor = locked["frames"].frame(1001).rgba()[..., :3].min()
        for n in (1001, 1013, 1027, 1040):
            plate = shaken["frames"].frame(n).rgba()
            want = locked["frames"].frame(n).rgba()
            back = _stabilise(plate, cam.matrix(n))
            inner = np.s_[24:-24, 24:-24, :3]        # what the plate saw of the set
            mse = max(np.mean((back[inner] - want[inner]) ** 2), 1e-12)   # 1001: exact
            assert 10 * np.log10(1.0 / mse) > 40.0, (name, n)
            # textured to the edges: no black (or stretched) border inside the window
            for strip in (plate[:3], plate[-3:], plate[:, :3], plate[:, -3:]):
                assert strip[..., :3].min() > 0.5 * floor
                assert strip[..., :3].std() > 1e-3


def test_the_shake_is_smooth_seeded_and_of_the_asked_size():
    def corners(shake, length=100):
        out = synthetic_scene("metronome", length=length, width=320, height=180,
                              camera_shake=shake)["truth_camera"].homographies
        c = np.array([[0.0, 0.0], [320, 0], [320, 180], [0, 180]])
        return np.stack([synthetic.apply_homography(H, c) for H in out]) - c, out

    moved, H = corners(SHAKE)
    shift = H[:, :2, 2]
    assert 10.0 < np.abs(shift).max() < 2 * 20 + 6   # translation about the amplitude
    roll = np.rad2deg(np.arctan2(H[:, 1, 0], H[:, 0, 0]))
    zoom = np.hypot(H[:, 0, 0], H[:, 1, 0]) - 1.0
    assert 1.0 < np.abs(roll).max() <= 2 * 2 and 0.01 < np.abs(zoom).max() <= 2 * 0.03
    # smooth: the corners' acceleration stays far below their travel per frame
    speed = np.abs(np.diff(moved, axis=0)).max()
    accel = np.abs(np.diff(moved, 2, axis=0)).max()
    assert accel < 0.25 * speed
    again, _ = corners(SHAKE)
    np.testing.assert_array_equal(again, moved)
    other, _ = corners({**SHAKE, "seed": 1})
    assert np.abs(other - moved).max() > 1.0
    roll_only, Hr = corners({"roll": 2})
    np.testing.assert_allclose(Hr[:, :2, :2] @ [160, 90] + Hr[:, :2, 2],
                               np.broadcast_to([160.0, 90.0], (100, 2)), atol=1e-9)


def test_a_bad_camera_shake_is_a_user_error():
    from nodegraph.errors import NodegraphError
    for bad, why in (({"amplitude": -1}, "'amplitude' must be a number >= 0"),
                     ({"wobble": 2}, "unknown key"), ([20, 2], "must be an object")):
        g = ng.Graph()
        with pytest.raises(NodegraphError, match=why):
            s = g.add("SyntheticScene", scene="metronome", length=5, width=128,
                      height=96, camera_shake=bad)
            g.evaluate(s, "tracks")


def test_camera_shake_and_the_realism_params_change_the_node_hash():
    from nodegraph.graph.evaluate import Evaluator
    hashes = set()
    for extra in ({}, {"camera_shake": SHAKE}, {"camera_shake": {**SHAKE, "seed": 1}},
                  {"motion_blur": 0.5}, {"grain": 0.02}, {"quantise": True},
                  {"roto_error": -3.0}, {"key_frames": "1001,1005"}):
        g = ng.Graph()
        g.add("SyntheticScene", id="s", length=10, **extra)
        hashes.add(Evaluator(g).node_hash("s"))
    assert len(hashes) == 8
