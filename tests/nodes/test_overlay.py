"""OverlayTracks: polygons and joints are drawn where the tracks say, nothing else moves."""

import numpy as np

from nodegraph.graph.types import FeatureRef, Frames, Image, Joint, Skeleton, Tracks, Tree
from nodegraph.nodes.overlay import joint_positions, overlay_frame
from nodegraph.nodes.retexture import fit_reference_transforms


def _square(x, y, s):
    return np.array([[x, y], [x + s, y], [x + s, y + s], [x, y + s]], float)


def _scene():
    frames = [1001, 1002]
    a = np.stack([_square(10, 10, 20), _square(12, 10, 20)])
    b = np.stack([_square(30, 10, 10), _square(32, 10, 10)])
    tracks = Tracks(frames, (64, 48), {"a": a, "b": b}, {"a": 1.0, "b": 2.0})
    skel = Skeleton([Tree("a", [Joint("a", "b", [30.0, 15.0])])],
                    {"a": FeatureRef(a[0], 1), "b": FeatureRef(b[0], 2)}, 1001, (64, 48))
    return tracks, skel


def _grey(h=48, w=64, dtype=np.float16):
    return Image({c: np.full((h, w), 0.18, dtype) for c in "RGBA"})


def test_fit_reference_transforms_recovers_similarity_and_affine():
    ref = _square(0, 0, 10)
    th, s, t = 0.3, 1.2, np.array([5.0, -2.0])
    A = s * np.array([[np.cos(th), -np.sin(th)], [np.sin(th), np.cos(th)]])
    pol = ref @ A.T + t
    pol_nan = pol.copy()
    pol_nan[1] = np.nan                      # a lost vertex
    for kind in ("similarity", "affine"):
        A2, b2, ok = fit_reference_transforms(ref, np.stack([pol, pol_nan]), kind)
        assert ok.all()
        np.testing.assert_allclose(A2, [A, A], atol=1e-9)
        np.testing.assert_allclose(b2, [t, t], atol=1e-9)
    shear = np.array([[1.0, 0.4], [0.0, 0.8]])
    A3, _, _ = fit_reference_transforms(ref, (ref @ shear.T)[None], "affine")
    np.testing.assert_allclose(A3[0], shear, atol=1e-9)
    _, _, ok = fit_reference_transforms(ref, np.full((1, 4, 2), np.nan))
    assert not ok.any()


def test_overlay_draws_on_the_polygon_edges_only():
    tracks, skel = _scene()
    out = overlay_frame(_grey(), tracks, 1001, labels=False, thickness=1)
    r = out.pixels["R"].astype(np.float32)
    assert out.pixels["R"].dtype == np.float16
    changed = np.abs(r - 0.18) > 1e-3
    assert changed[10, 15] and changed[29, 15]          # top and bottom edges of "a"
    assert not changed[20, 20] and not changed[40, 55]  # inside "a", far background
    np.testing.assert_array_equal(out.pixels["A"], _grey().pixels["A"])
    # a frame without tracks passes through untouched
    img = _grey()
    assert overlay_frame(img, tracks, 999) is img


def test_joint_positions_follow_the_features():
    tracks, skel = _scene()
    j0 = joint_positions(skel, tracks, 0)[("a", "b")]
    j1 = joint_positions(skel, tracks, 1)[("a", "b")]
    np.testing.assert_allclose(j0, [30, 15], atol=1e-9)
    np.testing.assert_allclose(j1, [32, 15], atol=1e-9)
    out = overlay_frame(_grey(), tracks, 1002, skel, labels=True)
    assert np.abs(out.pixels["G"].astype(np.float32) - 0.18).max() > 0.1


def test_overlay_node_derives_lazy_frames():
    from nodegraph.nodes.overlay import OverlayTracks
    tracks, skel = _scene()
    calls = []

    def compute(n):
        calls.append(n)
        return _grey()

    frames = Frames([1001, 1002], [(c, "half") for c in "RGBA"], (0, 0, 64, 48), compute)

    class Ctx:
        params = OverlayTracks.defaults()
    out = OverlayTracks().compute(Ctx(), frames=frames, tracks=tracks, skeleton=skel)["frames"]
    assert calls == []
    img = out.frame(1002)
    assert calls == [1002]
    # the overlay is drawn: the node passes its params and the skeleton through
    assert np.abs(img.pixels["R"].astype(np.float32) - 0.18).max() > 0.1


def test_overlay_on_a_luminance_plate_draws_into_y_and_skips_colourless_images():
    tracks, _ = _scene()
    y = Image({"Y": np.full((48, 64), 0.18, np.float16)})
    out = overlay_frame(y, tracks, 1001, labels=False, thickness=1)
    assert out.channels == ["Y"] and out.pixels["Y"].dtype == np.float16
    changed = np.abs(out.pixels["Y"].astype(np.float32) - 0.18) > 1e-3
    assert changed[10, 15] and not changed[20, 20]
    ids = Image({"id": np.zeros((48, 64), np.float32)})
    assert overlay_frame(ids, tracks, 1001) is ids
