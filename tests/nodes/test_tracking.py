"""TrackFeatures: direct alignment of key textures against exact, made-up truth.

Small hand-made plates (textured shapes moving by known warps over a textured static
background) so every answer is known exactly; the SyntheticScene accuracy figures are
the slow tests at the bottom.
"""

from __future__ import annotations

import numpy as np
import pytest

import nodegraph as ng
from nodegraph import cli
from nodegraph.errors import NodegraphError
from nodegraph.graph.types import Frames, Image, Tracks
from nodegraph.io.datafiles import write_tracks
from nodegraph.nodes import tracking as T

W, H = 160, 120


def texture(seed, shape=(H, W), scale=4.0):
    """Smooth random texture in [0.15, 0.85] (display-referred)."""
    import cv2
    rng = np.random.default_rng(seed)
    t = cv2.GaussianBlur(rng.random(shape).astype(np.float32), (0, 0), scale)
    t = (t - t.min()) / (np.ptp(t) + 1e-9)
    return 0.15 + 0.7 * t


def warp_texture(tex, Hm):
    """``tex`` seen through the warp Hm (continuous coords, template -> image)."""
    import cv2
    Sh = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])
    return cv2.warpPerspective(tex, np.linalg.inv(Sh) @ Hm @ Sh, (W, H),
                               flags=cv2.INTER_CUBIC, borderMode=cv2.BORDER_REFLECT)


def similarity(tx, ty, angle=0.0, scale=1.0, centre=(80, 60)):
    c, s = scale * np.cos(angle), scale * np.sin(angle)
    M = np.array([[c, -s], [s, c]])
    Hm = np.eye(3)
    Hm[:2, :2] = M
    Hm[:2, 2] = np.asarray(centre) + (tx, ty) - M @ np.asarray(centre)
    return Hm


def compose(background, layers):
    """Paint (texture, polygon, warp) layers back to front over ``background``."""
    img = background.copy()
    for tex, poly, Hm in layers:
        mask = T.fill_polygons([T.apply_warp(Hm, poly)], (H, W)).astype(bool)
        img[mask] = warp_texture(tex, Hm)[mask]
    return img


def plate_of(display_frames, first=1):
    """A Frames of scene-linear RGBA from display-referred grey frames."""
    def to_linear(x):
        x = np.asarray(x, np.float32)
        return np.where(x <= 0.04045, x / 12.92, ((x + 0.055) / 1.055) ** 2.4).astype(np.float32)
    numbers = list(range(first, first + len(display_frames)))

    def compute(n):
        lin = to_linear(display_frames[n - first])
        return Image({"R": lin, "G": lin, "B": lin, "A": np.ones_like(lin)})
    return Frames(numbers, [(c, "float") for c in "RGBA"], (0, 0, W, H), compute)


def keys_of(polys_by_feature, key_rows, n, layers):
    """A sparse Tracks: the given polygons at ``key_rows``, NaN elsewhere."""
    out = {}
    for name, polys in polys_by_feature.items():
        P = np.full((n,) + polys[0].shape, np.nan)
        for r in key_rows:
            P[r] = polys[r]
        out[name] = P
    return Tracks(np.arange(1, n + 1), (W, H), out, {k: np.full(n, v) for k, v in layers.items()})


def run_node(plate, keys, background=None, **params):
    """TrackFeatures.compute called directly (no evaluator, no cache)."""
    cls = ng.registry()["TrackFeatures"]
    ins = {"plate": plate, "keys": keys, "background": background}
    return cls().compute(_Ctx(cls, params), **ins)["tracks"]


class _Ctx:
    """The few ctx services TrackFeatures uses, for calling compute() directly."""

    def __init__(self, cls, params):
        self.params = {p.name: params.get(p.name, p.default) for p in cls.params}
        self.node_id = "track"
        self.warnings = []

    def error(self, msg):
        return NodegraphError(f"node '{self.node_id}' (TrackFeatures): {msg}")

    def warn(self, msg):
        self.warnings.append(msg)

    def progress(self, it, total=None, desc=None):
        return it


BOX = np.array([[60, 45], [100, 45], [100, 75], [60, 75.0]])


def moving_box_scene(n=12, motion=lambda t: similarity(2.0 * t, 0.7 * t, 0.03 * t)):
    bg = texture(1)
    tex = texture(2, scale=2.0)
    warps = [motion(t) for t in range(n)]
    frames = [compose(bg, [(tex, BOX, Hm)]) for Hm in warps]
    truth = np.stack([T.apply_warp(Hm, BOX) for Hm in warps])
    return frames, truth, bg


def vertex_error(tracked, truth):
    return np.linalg.norm(tracked - truth, axis=-1).mean(-1)


@pytest.mark.parametrize("model", T.MODELS)
def test_each_model_follows_a_textured_part_to_a_fraction_of_a_pixel(model):
    frames, truth, _ = moving_box_scene()
    keys = keys_of({"box": truth}, [0], len(frames), {"box": 1.0})
    tr = run_node(plate_of(frames), keys, model=model)
    err = vertex_error(tr.polygons["box"], truth)
    assert np.isfinite(err).all()
    # eight free parameters on a 40x30 patch are less well pinned than four
    assert err.max() < (0.4 if model == "perspective" else 0.25), err
    c = tr.confidence["box"]
    assert ((c >= 0) & (c <= 1)).all() and c.min() > 0.8


def test_keys_pass_through_exactly_and_no_jump_beside_them():
    frames, truth, _ = moving_box_scene(n=14)
    rough = truth.copy()
    rough[13] += (1.5, -1.0)   # the second key is drawn 1.8 px off: the tracks must meet it
    keys = keys_of({"box": rough}, [0, 13], len(frames), {"box": 1.0})
    P = run_node(plate_of(frames), keys).polygons["box"]
    assert np.array_equal(P[0], rough[0]) and np.array_equal(P[13], rough[13])
    step = np.linalg.norm(np.diff(P, axis=0), axis=-1).max(-1)
    true_step = np.linalg.norm(np.diff(truth, axis=0), axis=-1).max(-1)
    # beside each key the step is the true motion, not the key's offset added at once
    assert abs(step[0] - true_step[0]) < 0.4 and abs(step[12] - true_step[12]) < 0.6
    assert (step - true_step).max() < 0.6


def test_the_node_keeps_its_frames_in_float16_and_aligns_on_the_float32_frames_pyramids():
    frames, truth, bg = moving_box_scene(n=6)
    plate = plate_of(frames)
    cls = ng.registry()["TrackFeatures"]
    held, pyramids, clean = T.read_tracking_frames(_Ctx(cls, {}), plate, None, levels=4)
    assert clean is None and len(held) == len(pyramids) == 6
    full = [T.frame_display_rgb(plate.frame(n)) for n in plate.frame_numbers]
    for f16, f32, pyr in zip(held, full, pyramids):
        assert f16.dtype == np.float16 and f16.shape == f32.shape
        # float16's step over the display range is under 1/2000, finer than 8 or 10 bits
        assert np.abs(f16.astype(np.float32) - f32).max() <= 1 / 2048
        # what the alignments read is the float32 frame's own pyramid, bit for bit
        for a, b in zip(pyr, T.luma_pyramid(f32, 4)):
            assert np.array_equal(a, b)
    # the node's tracks from them are the float32 frames' tracks to a thousandth of a
    # pixel here (background estimated, so the plate's median and background test read
    # the float16 frames), and within 0.1 px of the truth
    keys = keys_of({"box": truth}, [0], len(frames), {"box": 1.0})
    P = run_node(plate, keys).polygons["box"]
    shapes, layers = T.key_shapes(keys, plate.frame_numbers, (plate.width, plate.height))
    P32 = T.track_features(full, shapes, layers).polygons["box"]
    assert np.abs(P - P32).max() < 1e-3
    assert vertex_error(P, truth).max() < 0.1


def test_a_clean_plate_of_another_size_is_the_node_s_error():
    frames, truth, bg = moving_box_scene(n=4)
    keys = keys_of({"box": truth}, [0], len(frames), {"box": 1.0})
    small = Image({c: np.zeros((50, 60), np.float32) for c in "RGB"})
    with pytest.raises(NodegraphError, match=r"'track'.*background is 60x50, the plate"):
        run_node(plate_of(frames), keys, background=small)


def test_warp_inverse_and_level_change_match_the_matrix_algebra():
    rng = np.random.default_rng(3)
    for _ in range(50):
        A = np.eye(3)
        A[:2] = rng.normal(size=(2, 3))             # affine: the closed form
        P = rng.normal(size=(3, 3))
        P[2, 2] = 1.0                               # perspective: the general inverse
        for Hm in (A, P):
            assert np.allclose(T.invert_warp(Hm) @ Hm, np.eye(3))
            pts = rng.normal(size=(5, 2)) * 50
            for level in (1, 3):
                S = np.diag([0.5 ** level, 0.5 ** level, 1.0])
                assert np.allclose(T.level_warp(Hm, level), S @ Hm @ np.linalg.inv(S))
                assert np.allclose(T.apply_warp(T.level_warp(Hm, level), pts * 0.5 ** level),
                                   T.apply_warp(Hm, pts) * 0.5 ** level)


def test_sampling_is_bilinear_at_pixel_centres_for_any_number_of_points():
    """_sample reads an image bilinearly at continuous points (pixel centres at +0.5),
    NaN off the image, however many points (a remap map must be under 32767 on a side,
    so the points go in rows) and for none."""
    rng = np.random.default_rng(4)
    img = rng.random((40, 60)).astype(np.float32)
    for n in (1, 37, T.SAMPLE_ROW, T.SAMPLE_ROW + 1, 40000):
        pts = np.stack([rng.uniform(0.5, 59.5, n), rng.uniform(0.5, 39.5, n)], -1)
        got = T._sample(img, pts)
        x, y = pts[:, 0] - 0.5, pts[:, 1] - 0.5
        i, j = np.floor(x).astype(int), np.floor(y).astype(int)
        i1, j1 = np.minimum(i + 1, 59), np.minimum(j + 1, 39)
        fx, fy = x - i, y - j
        want = ((1 - fy) * ((1 - fx) * img[j, i] + fx * img[j, i1])
                + fy * ((1 - fx) * img[j1, i] + fx * img[j1, i1]))
        assert got.shape == (n,)
        # (remap interpolates at 1/32 px)
        np.testing.assert_allclose(got, want, atol=2e-2 * np.abs(np.diff(img)).max())
    off = T._sample(img, np.array([[-5.0, 10.0], [10.0, 45.0], [30.0, 20.0]]))
    assert np.isnan(off[:2]).all() and np.isfinite(off[2])
    assert T._sample(img, np.zeros((0, 2))).shape == (0,)


def test_a_nearer_mask_drawn_in_tiles_is_the_mask_drawn_whole():
    """NearerMask draws its tiles where asked; every crop and lookup must be a window
    of the union of the polygons drawn whole over the extent and grown once."""
    import cv2
    rng = np.random.default_rng(11)
    for _ in range(60):
        polys = [rng.uniform(-50, 300, 2) + rng.uniform(-60, 60, (rng.integers(3, 7), 2))
                 for _ in range(rng.integers(1, 5))]
        d = int(rng.integers(0, 4))
        mask = T.NearerMask(polys, d)
        (x0, y0), (x1, y1) = mask._extent
        whole = T.fill_polygons(polys, (int(y1 - y0) + 2 * d, int(x1 - x0) + 2 * d), 1.0,
                                (x0 - d, y0 - d))
        if d:
            whole = cv2.dilate(whole, np.ones((2 * d + 1, 2 * d + 1), np.uint8))[d:-d, d:-d]
        a = rng.integers(-100, 350, 2)
        b = a + rng.integers(1, 200, 2)
        assert np.array_equal(mask.crop(a[0], a[1], b[0], b[1]),
                              T._crop(whole, a[0] - x0, a[1] - y0, b[0] - x0, b[1] - y0,
                                      np.uint8))
        pts = rng.uniform(-100, 400, (80, 2))
        xy = np.floor(pts).astype(int) - (x0, y0)
        inside = (xy >= 0).all(1) & (xy < (x1 - x0, y1 - y0)).all(1)
        ref = np.zeros(len(pts))
        ref[inside] = whole[xy[inside, 1], xy[inside, 0]]
        assert np.array_equal(mask.at(pts), ref)
        # a part's points looked up again as they move (within the window last read,
        # then out of it, then back)
        part = rng.uniform(0, 40, (60, 2)) + rng.uniform(-20, 250, 2)
        for shift in (0.0, 0.4, 3.0, 70.0, -150.0, 0.2):
            q = part + shift
            xy = np.floor(q).astype(int) - (x0, y0)
            inside = (xy >= 0).all(1) & (xy < (x1 - x0, y1 - y0)).all(1)
            ref = np.zeros(len(q))
            ref[inside] = whole[xy[inside, 1], xy[inside, 0]]
            assert np.array_equal(mask.at(q), ref)
        # a narrower margin, made once per mask, is the mask made with that margin
        for k in range(4):
            narrow = mask.with_margin(k)
            assert narrow is mask.with_margin(k) and narrow.dilate == min(d, k)
            fresh = T.NearerMask(polys, min(d, k))
            assert np.array_equal(narrow.crop(a[0], a[1], b[0], b[1]),
                                  fresh.crop(a[0], a[1], b[0], b[1]))
            assert np.array_equal(narrow.at(pts), fresh.at(pts))


def test_masks_are_bounded_unions_the_same_in_any_crop():
    # an affine alignment that diverges puts its points millions of pixels apart (the
    # real shot with model="affine" asked for a 36 TiB raster); the lookups must answer
    # from what the masks cover, exactly as for points near them
    square = np.array([[40.0, 30.0], [60.0, 30.0], [60.0, 50.0], [40.0, 50.0]])
    mask = T.NearerMask([square], 1)
    near = np.array([[50.0, 40.0], [39.5, 40.0], [38.2, 40.0], [70.0, 40.0]])
    far = np.vstack([near, [[-3.8e6, 2.0e6], [1.0e7, -5.0e5]]])
    assert mask.at(near).tolist() == [1.0, 1.0, 0.0, 0.0]
    assert mask.at(far).tolist() == [1.0, 1.0, 0.0, 0.0, 0.0, 0.0]
    full = mask.crop(30, 20, 80, 60)
    ys, xs = np.mgrid[20:60, 30:80]
    pts = np.stack([xs.ravel() + 0.5, ys.ravel() + 0.5], -1)
    assert np.array_equal(mask.at(pts), full.ravel().astype(float))
    # a pixel is in or out whatever crop it is rasterised in
    rng = np.random.default_rng(5)
    for _ in range(20):
        poly = rng.uniform(0, 60, (6, 2)) + rng.uniform(0, 1, 2) / 3
        whole = T.fill_polygons([poly], (80, 80))
        x0, y0 = rng.integers(0, 30, 2)
        assert np.array_equal(T.fill_polygons([poly], (50, 50), 1.0, (x0, y0)),
                              whole[y0:y0 + 50, x0:x0 + 50])
    # and the union of overlapping polygons is filled (cv2.fillPoly of several contours
    # at once leaves their overlap empty: an arm across the torso was "clear")
    a = np.array([[2.0, 2.0], [12.0, 2.0], [12.0, 12.0], [2.0, 12.0]])
    both = T.fill_polygons([a, a + 4], (20, 20))
    alone = T.fill_polygons([a], (20, 20)) | T.fill_polygons([a + 4], (20, 20))
    assert both[8, 8] == 1 and np.array_equal(both, alone)
    frame = np.zeros((H, W, 3), np.float32)
    bg_at = T.background_weight_of([frame], frame + 0.5, 0.01)
    occ = T._Occluder(mask, T.LazyTiles((H, W), lambda *box: bg_at(0, *box)))
    bg_w, _, _ = occ.visibility(0, far)         # the background weight
    assert bg_w.shape == (len(far),) and np.isfinite(bg_w).all()
    assert (bg_w[-2:] == 0).all()                  # off the frame: weight 0, as crops pad


def test_background_weights_computed_tile_by_tile_equal_the_whole_frame_s():
    """_Tracker._bg_at fills a frame's weight map in BG_TILE tiles as crops first ask:
    crops in any order, overlapping, reaching off the frame (zeros there), and a frame
    whose size is no multiple of the tile, all read what the whole frame's map holds."""
    rng = np.random.default_rng(5)
    h, w = 150, 203
    frames = [rng.uniform(0, 1, (h, w, 3)).astype(np.float32) for _ in range(2)]
    clean = rng.uniform(0, 1, (h, w, 3)).astype(np.float32)
    frames[1][40:90, 60:170] = clean[40:90, 60:170]          # background showing
    bg_weight = T.background_weight_of(frames, clean, 0.02)
    box = np.array([[10, 10], [40, 10], [40, 40], [10, 40.0]])
    tracker = T._Tracker([T.luma_pyramid(f, 2) for f in frames], {"a": {0: box}},
                         {"a": 0.0}, "similarity", 2, bg_weight, 0.5, 500, 2)
    for t in (1, 0):
        whole = T.background_weight(frames[t], clean, 0.02)
        tiled = tracker._bg_at(t)
        for x0, y0, x1, y1 in [(100, 30, 180, 95), (-20, -7, 70, 64), (190, 140, 260, 170),
                               (60, 40, 170, 90), (0, 0, w, h), (63, 63, 65, 65)]:
            np.testing.assert_array_equal(tiled.crop(x0, y0, x1, y1),
                                          T._crop(whole, x0, y0, x1, y1))
        # and looked up pixel by pixel (what the occluders do), tiles not yet computed
        # among them
        fresh = T._Tracker([T.luma_pyramid(f, 2) for f in frames], {"a": {0: box}},
                           {"a": 0.0}, "similarity", 2, bg_weight, 0.5, 500, 2)._bg_at(t)
        corner = np.stack([rng.integers(0, 20, 30), rng.integers(0, 20, 30)], -1)
        np.testing.assert_array_equal(fresh.at(corner), whole[corner[:, 1], corner[:, 0]])
        assert fresh.done.sum() == 1                  # only the tile the points are in
        for tiles in (fresh, tiled):
            xy = np.stack([rng.integers(0, w, 300), rng.integers(0, h, 300)], -1)
            np.testing.assert_array_equal(tiles.at(xy), whole[xy[:, 1], xy[:, 0]])
    assert T.BG_TILE < min(h, w)


def test_background_pixels_in_a_rough_roto_do_not_pull_a_thin_bar():
    # a thin bar slides over a textured static background; its key polygon is three
    # times as wide as the bar: two thirds of it is background that stays put
    bg = texture(5)
    bar_tex = texture(6, scale=1.5) * 0.4 + 0.5
    bar = np.array([[70, 20], [76, 20], [76, 100], [70, 100.0]])
    roto = np.array([[64, 18], [82, 18], [82, 102], [64, 102.0]])
    n = 12
    warps = [similarity(2.5 * t, 0.0) for t in range(n)]
    frames = [compose(bg, [(bar_tex, bar, Hm)]) for Hm in warps]
    truth = np.stack([T.apply_warp(Hm, roto) for Hm in warps])
    keys = keys_of({"bar": truth}, [0], n, {"bar": 1.0})
    for background in (Image({c: plate_of([bg]).frame(1).pixels[c] for c in "RGB"}), None):
        P = run_node(plate_of(frames), keys, background).polygons["bar"]
        err = vertex_error(P, truth)
        # a tracker that let the background vote would stay behind (27 px at the end)
        assert np.nanmax(err) < 1.0, (background is None, err)


def test_a_candidate_half_on_the_background_ranks_below_the_part_s_true_place():
    """The confidence gives full marks from half the part visible (a part half under a
    nearer one is still there), so a plain bar slid sideways by half its width onto
    bare background, where its banded texture still matches over the half that shows,
    scores as well as at its true place; the rank candidates are chosen by counts the
    share landed on the background against it (``silhouette``, the share's power), and
    so does the rank the two sweeps are chosen between by where they disagree."""
    bg = texture(7)
    rows = np.arange(H, dtype=np.float32)[:, None] * np.ones((1, W), np.float32)
    bands = 0.5 + 0.3 * np.sin(rows / 3.0)              # varies along the bar only
    bar = np.array([[70, 20], [82, 20], [82, 100], [70, 100.0]])
    frame = compose(bg, [(bands, bar, np.eye(3))])
    rgb = [np.repeat(frame[..., None], 3, -1)] * 2
    bg_weight = T.background_weight_of(rgb, np.repeat(bg[..., None], 3, -1), 1 / 255)
    pyr = [T.luma_pyramid(f, 3) for f in rgb]
    slid = similarity(6.0, 0.0)
    for silhouette in (1.0, 0.0):
        tracker = T._Tracker(pyr, {"bar": {0: bar}}, {"bar": 1.0}, "similarity", 3,
                             bg_weight, 0.5, 2000, 2, silhouette=silhouette)
        tpls = tracker.templates(0, bar, None)
        occ = tracker.occluder(None, 1)
        here, off = (T.align_template(tpls, pyr[1], Hm, "similarity", occ, iterations=0)
                     for Hm in (np.eye(3), slid))
        assert tracker.score(here) > 0.95 and tracker.score(off) > 0.95
        assert here.clear > 0.95
        if silhouette:
            assert 0.4 < off.clear < 0.6
            assert tracker.rank(off) < 0.6 < 0.95 < tracker.rank(here)
        else:
            assert tracker.rank(off) == tracker.score(off)
    # where the two sweeps disagree, both_keys_scores ranks each by its confidence
    # against both keys times its share clear of the background: the sweep slid half
    # onto the background keeps about half its confidence as its rank
    keyed = T._Tracker([pyr[0]] * 3, {"bar": {0: bar, 2: bar}}, {"bar": 1.0},
                       "similarity", 3, T.background_weight_of(
                           [rgb[0]] * 3, np.repeat(bg[..., None], 3, -1), 1 / 255),
                       0.5, 2000, 2)
    pf, pb = np.stack([bar] * 3), np.stack([bar] * 3)
    pb[1] = T.apply_warp(slid, bar)
    # (6 px is under the default fifth of the bar's 40 px radius)
    cf, cb, apart, (rf, rb) = T.both_keys_scores(keyed, "bar", pf, pb, np.full(3, 0.9),
                                                 np.full(3, 0.9), disagree=0.1)
    assert apart[1] and not apart[0] and not apart[2]
    assert rf[1] == pytest.approx(cf[1], abs=0.05) and cf[1] > 0.85
    assert 0.4 * cb[1] < rb[1] < 0.6 * cb[1]
    # hidden by a nearer part is not on the background: those points are not counted
    # (a part wholly hidden has nothing on the background: 1)
    near = T.NearerMask([np.array([[0, 0], [82, 0], [82, 120], [0, 120.0]])], 0)
    occ = T._Occluder(near, tracker._bg_at(1), 1.0)
    tpl = tpls[0]

    def clear(points):
        bg_w, unhidden, _ = occ.visibility(0, points)
        return T.clear_share(tpl.cover, bg_w, unhidden)
    assert clear(T.apply_warp(slid, tpl.points)) < 0.05
    assert clear(tpl.points) == 1.0


def test_a_clean_plate_ghost_where_the_subject_nearly_always_is_is_not_trusted():
    # a block that never moves; its tracked polygon is right in 22 of 25 frames and
    # wrongly far away in 3 (a tracking failure): the only "clear" samples of the
    # block's pixels show the block itself, so the estimated clean plate has its ghost
    bg = texture(5)
    block_tex = texture(6, scale=1.5) * 0.5 + 0.45
    block = np.array([[60, 40], [100, 40], [100, 80], [60, 80.0]])
    frame = compose(bg, [(block_tex, block, np.eye(3))])
    frames = [np.repeat(frame[..., None], 3, -1)] * 25
    away = block + (-45, 0)

    def polygons_at(i):
        return [away if i in (3, 11, 19) else block]
    plate, tol, untrusted = T.plate_background(frames, polygons_at)
    inside = T.fill_polygons([block + [(2, 2), (-2, 2), (-2, -2), (2, -2)]], (H, W)) > 0
    assert np.abs(plate[inside] - frames[0][inside]).max() < 1e-3    # the ghost
    naive = T.background_weight(frames[0], plate, tol)
    assert naive[inside].max() == 0.0        # the block taken for background
    # clear in 3 of 25 samples (under MIN_CLEAR_SHARE): the plate is not believed there
    assert untrusted[inside].min() == 1.0
    assert T.background_weight(frames[0], plate, tol, untrusted)[inside].min() == 1.0
    # clear in every frame but the 3: believed, and matches
    far = np.zeros((H, W), bool)
    far[:, 140:] = True
    assert untrusted[far].max() == 0.0
    assert T.background_weight(frames[0], plate, tol, untrusted)[far].max() == 0.0
    # a given clean plate is believed everywhere
    assert T.plate_background(frames, polygons_at, bg[..., None].repeat(3, -1))[2] is None


def test_a_nearer_part_crossing_does_not_pull_a_farther_one():
    bg = texture(7)
    far_tex, near_tex = texture(8, scale=2.0), texture(9, scale=2.0)
    near = np.array([[10, 40], [40, 40], [40, 80], [10, 80.0]])
    n = 14
    near_warps = [similarity(7.0 * t, 0.0) for t in range(n)]
    frames = [compose(bg, [(far_tex, BOX, np.eye(3)), (near_tex, near, Hm)]) for Hm in near_warps]
    truth_near = np.stack([T.apply_warp(Hm, near) for Hm in near_warps])
    truth_far = np.repeat(BOX[None], n, 0)
    keys = keys_of({"far": truth_far, "near": truth_near}, [0], n, {"far": 1.0, "near": 2.0})
    tr = run_node(plate_of(frames), keys)
    err_far = vertex_error(tr.polygons["far"], truth_far)
    ok = np.isfinite(err_far)
    assert ok.sum() >= n - 4          # partly covered frames may be lost, not dragged
    assert err_far[ok].max() < 0.5, err_far
    err_near = vertex_error(tr.polygons["near"], truth_near)
    assert np.nanmax(err_near) < 0.5


def half_hidden_scene(n=9, k=4):
    """A part (BOX) half under a nearer one at its key (frame ``k``, the middle),
    uncovered as the nearer one slides away both ways in time.  Returns a function
    making a fresh tracker over it, the far part's warps and ``(n, k)``."""
    bg = texture(21)
    far_tex, near_tex = texture(22, scale=2.0), texture(23, scale=2.0)
    near = np.array([[40, 40], [80, 40], [80, 80], [40, 80.0]])    # over BOX's left half
    near_warps = [similarity(-7.0 * abs(t - k), 0.0) for t in range(n)]
    far_warps = [similarity(0.5 * t, 0.3 * t) for t in range(n)]
    frames = [compose(bg, [(far_tex, BOX, Hf), (near_tex, near, Hn)])
              for Hf, Hn in zip(far_warps, near_warps)]
    keys = {"far": {k: T.apply_warp(far_warps[k], BOX)}, "near": {k: near}}
    layers = {"far": 1.0, "near": 2.0}
    pyr = [T.luma_pyramid(np.repeat(np.asarray(f, np.float32)[..., None], 3, -1), 4)
           for f in frames]

    def tracker():
        return T._Tracker(pyr, keys, layers, "similarity", 4, None, 0.5, 2000, 2)
    return tracker, far_warps, (n, k)


def test_each_sweep_grows_key_templates_of_its_own_and_both_score_the_result():
    """Each sweep grows the key's hidden half from the frames it meets.  The backward
    sweep runs on a fork of the tracker, so it gives the same tracks whether or not
    the forward sweep ran first; adopt_grown then gives the tracker the points either
    sweep grew."""
    tracker, far_warps, (n, k) = half_hidden_scene()
    keys = tracker().keys
    tr = tracker()
    back = tr.fork()
    fw = tr.sweep(range(n))
    bw = back.sweep(range(n - 1, -1, -1))
    alone = tracker().sweep(range(n - 1, -1, -1))
    for f in keys:
        np.testing.assert_array_equal(bw[0][f], alone[0][f])
    truth = np.stack([T.apply_warp(Hm, BOX) for Hm in far_warps])
    assert vertex_error(fw[0]["far"][k:], truth[k:]).max() < 0.5
    assert vertex_error(bw[0]["far"][:k + 1], truth[:k + 1]).max() < 0.5
    hidden = tracker()
    hidden._key_template("far", k)
    unseen = hidden._whole[("far", k)][0].weights <= 0.05
    assert unseen.mean() > 0.3                      # half the part is hidden at the key
    grown_f = tr._whole[("far", k)][0].weights > 0.05
    grown_b = back._whole[("far", k)][0].weights > 0.05
    assert (grown_f & unseen).any() and (grown_b & unseen).any()
    tr.adopt_grown(back)
    merged = tr._whole[("far", k)][0].weights > 0.05
    np.testing.assert_array_equal(merged, grown_f | grown_b)
    # (the template aligned with is the points seen: seen_part of the merged whole)
    assert tr._key_templates[("far", k)][0].size == \
        T.seen_part(tr._whole[("far", k)][0]).size


def _failing_child(tracker, order, conn):
    raise RuntimeError("a child that fails")


def _hung_child(tracker, order, conn):
    import time
    time.sleep(600)


@pytest.mark.parametrize("child", [None, "sweep fails", _failing_child, _hung_child],
                         ids=["forked", "child's sweep fails", "child dies", "child hangs"])
def test_the_sweeps_in_two_processes_give_what_they_give_one_after_the_other(
        monkeypatch, child):
    """both_sweeps runs the backward sweep in a forked process where it can: the
    tracks and the backward sweep's grown templates are those of one sweep after the
    other, byte for byte; a child whose sweep fails (it says so), that dies or that
    hangs is given up on and the sweep run here, with the same result."""
    import os
    import multiprocessing as mp
    if "fork" not in mp.get_all_start_methods():
        pytest.skip("no fork on this platform: both_sweeps runs them one after the other")
    import nodegraph.graph.threads as threads
    tracker, _, (n, _k) = half_hidden_scene()
    monkeypatch.setattr(threads, "library_threads", lambda: 1)
    tr = tracker()
    back = tr.fork()
    one = T.both_sweeps(tr, back, n)
    monkeypatch.setattr(threads, "library_threads", lambda: 2)
    if callable(child):
        monkeypatch.setattr(T, "_sweep_in_child", child)
    here, parent = [], os.getpid()             # the sweeps run in this process
    sweep = T._Tracker.sweep

    def counted(self, *a, **k):
        if os.getpid() != parent and child == "sweep fails":
            raise RuntimeError("a sweep that fails in the child")
        here.append(1)
        return sweep(self, *a, **k)
    monkeypatch.setattr(T._Tracker, "sweep", counted)
    tr2 = tracker()
    back2 = tr2.fork()
    two = T.both_sweeps(tr2, back2, n, patience=2.0)
    assert len(here) == (1 if child is None else 2)
    for a, b in zip(one, two):
        for f in a[0]:
            np.testing.assert_array_equal(a[0][f], b[0][f])
            np.testing.assert_array_equal(a[1][f], b[1][f])
    assert set(back._whole) == set(back2._whole)
    for key in back._whole:
        for x, y in zip(back._whole[key] + back._key_templates[key],
                        back2._whole[key] + back2._key_templates[key]):
            assert (x is None) == (y is None)
            if x is not None:
                np.testing.assert_array_equal(x.values, y.values)
                np.testing.assert_array_equal(x.weights, y.weights)
    assert not mp.active_children()            # the child is gone, hung or not


def test_a_fully_hidden_part_is_null_with_low_confidence():
    bg = texture(10)
    far_tex, near_tex = texture(11, scale=2.0), texture(12, scale=2.0)
    small = np.array([[70, 50], [90, 50], [90, 70], [70, 70.0]])
    cover = np.array([[0, 30], [50, 30], [50, 90], [0, 90.0]])
    n = 16
    # the cover slides over the small part, hides it wholly at frames 6-9, slides on
    xs = [0, 8, 16, 24, 32, 40, 48, 52, 54, 56, 62, 70, 80, 90, 100, 110]
    cover_warps = [similarity(x, 0.0) for x in xs]
    frames = [compose(bg, [(far_tex, small, np.eye(3)), (near_tex, cover, Hm)])
              for Hm in cover_warps]
    truth_small = np.repeat(small[None], n, 0)
    truth_cover = np.stack([T.apply_warp(Hm, cover) for Hm in cover_warps])
    small_px = T.fill_polygons([small], (H, W)).astype(bool)
    hidden = np.array([not (small_px & ~T.fill_polygons([c], (H, W)).astype(bool)).any()
                       for c in truth_cover])
    assert hidden.sum() >= 3
    keys = keys_of({"small": truth_small, "cover": truth_cover}, [0], n,
                   {"small": 1.0, "cover": 2.0})
    tr = run_node(plate_of(frames), keys)
    P, c = tr.polygons["small"], tr.confidence["small"]
    assert np.isnan(P[hidden]).all()
    assert (c[hidden] < 0.5).all() and ((c >= 0) & (c <= 1)).all()
    seen = np.isfinite(P).all(axis=(1, 2))
    assert vertex_error(P[seen], truth_small[seen]).max() < 0.5
    # it is picked up again once the cover has passed
    assert seen[-3:].all()


def test_a_limb_lost_while_it_swings_far_is_picked_up_at_its_new_turn():
    """An arm hinged on a static body vanishes for three frames (a cut-away, a flash)
    and comes back turned 70 degrees about its shoulder: looked for again hung from
    the shoulder at every turn, not only at its last, it is picked up where it is
    (searched at its last turn only, it stayed lost to the end)."""
    bg = texture(20)
    body_tex, arm_tex = texture(21, scale=2.0), texture(22, scale=2.0)
    body = np.array([[40, 30], [82, 30], [82, 90], [40, 90.0]])
    arm = np.array([[80, 55], [124, 55], [124, 65], [80, 65.0]])
    n = 12
    turns = [0.0] * 5 + [None] * 3 + [np.radians(70)] * 4
    frames, truth = [], []
    for a in turns:
        Hm = similarity(0.0, 0.0, a or 0.0, centre=(81.0, 60.0))
        layers = [(body_tex, body, np.eye(3))] + ([] if a is None else [(arm_tex, arm, Hm)])
        frames.append(compose(bg, layers))
        truth.append(T.apply_warp(Hm, arm))
    truth = np.stack(truth)
    keys = keys_of({"body": np.repeat(body[None], n, 0), "arm": truth}, [0], n,
                   {"body": 1.0, "arm": 2.0})
    clean = Image({c: plate_of([bg]).frame(1).pixels[c] for c in "RGB"})
    tr = run_node(plate_of(frames), keys, background=clean)
    P = tr.polygons["arm"]
    # gone: lost, not left in place nor found by chance on the body (the wide search
    # matched the arm's texture there at 0.67 before it asked for a grown-template match)
    assert np.isnan(P[5:8]).all()
    assert np.isfinite(P[8:]).all()
    assert vertex_error(P[8:], truth[8:]).max() < 0.5


def test_a_limb_drawn_across_the_body_is_hinged_on_its_post_not_on_the_body():
    """An arm hinged at (100, 60) on a static post swings up 4 degrees a frame and back;
    at its one key it lies across a body that slides down 3 px a frame, so their key polygons
    touch (a joint candidate that is none).  The sweep sees the arm and the body come
    apart and stops hanging the arm from the body (hung from it, as every pair that
    touched at the key was, the walker's lost near forearm was looked for turned about
    a point on the torso and found 20 px off); the post's joint holds, at the point
    the two tracks leave fixed (1.5 px from where the key polygons meet)."""
    n = 10
    bg = texture(30)
    body_tex, post_tex, arm_tex = (texture(s, scale=2.0) for s in (31, 32, 33))
    body = np.array([[30, 20], [70, 20], [70, 100], [30, 100.0]])
    post = np.array([[94, 48], [108, 48], [108, 72], [94, 72.0]])
    arm = np.array([[50, 55], [103, 55], [103, 65], [50, 65.0]])
    warps = {"body": [similarity(0.0, 3.0 * t) for t in range(n)],
             "post": [np.eye(3)] * n,
             "arm": [similarity(0.0, 0.0, np.radians(-4.0 * min(t, n - t)),
                                centre=(100.0, 60.0)) for t in range(n)]}
    shapes = {"body": body, "post": post, "arm": arm}
    texs = {"body": body_tex, "post": post_tex, "arm": arm_tex}
    frames = [compose(bg, [(texs[f], shapes[f], warps[f][t]) for f in ("body", "post", "arm")])
              for t in range(n)]
    keys = {f: {0: shapes[f]} for f in shapes}
    layers = {"body": 1.0, "post": 2.0, "arm": 3.0}
    rgb = [np.repeat(np.asarray(f, np.float32)[..., None], 3, -1) for f in frames]
    tracker = T._Tracker([T.luma_pyramid(f, 4) for f in rgb], keys, layers, "similarity", 4,
                         None, 0.5, 2000, 2)
    assert "body" in tracker.neighbours["arm"] and "post" in tracker.neighbours["arm"]
    polys, _ = tracker.sweep(range(n))
    for f in shapes:
        truth = np.stack([T.apply_warp(Hm, shapes[f]) for Hm in warps[f]])
        assert vertex_error(polys[f], truth).max() < 0.5, f
    assert not tracker._hinge("arm", "body", 0)[1]
    pivot, held = tracker._hinge("arm", "post", 0)
    assert held
    assert np.linalg.norm(tracker.joints[("arm", "post", 0)] - (100, 60)) > 1.0
    assert np.linalg.norm(pivot - (100, 60)) < 0.3
    # what the arm is hung from at the last frame: the post's joint alone, where the
    # (static) post puts it
    t = n - 1
    state = {f: dict(ref=0, good=T.fit_warp(shapes[f], polys[f][t], "similarity"))
             for f in shapes}
    anchors = tracker._anchors("arm", t, state, {f: polys[f][t] for f in shapes})
    assert len(anchors) == 1
    np.testing.assert_allclose(anchors[0][0], pivot)
    assert np.linalg.norm(anchors[0][1] - (100, 60)) < 0.5


def test_a_pair_that_touches_at_one_key_only_is_not_joined():
    """feature_joints: two parts drawn touching at one key and apart at another only
    crossed in the image; a pair touching at both keys is joined at both."""
    a = np.array([[0, 0], [40, 0], [40, 10], [0, 10.0]])
    b_touch = a + (38.0, 0.0)
    b_apart = a + (38.0, 60.0)
    keys = {"a": {0: a, 5: a}, "b": {0: b_touch, 5: b_apart}, "c": {0: a + (0, 9.0), 5: a + (0, 9.0)}}
    nb = {"a": ["b", "c"], "b": ["a"], "c": ["a"]}
    joints = T.feature_joints(keys, nb)
    assert not any({f, g} == {"a", "b"} for f, g, _ in joints)
    assert {(f, g, k) for f, g, k in joints} == {("a", "c", 0), ("a", "c", 5),
                                                 ("c", "a", 0), ("c", "a", 5)}
    np.testing.assert_allclose(joints[("a", "c", 0)], [20.0, 9.5], atol=0.5)


def test_a_held_scale_stays_at_the_key_s_while_the_motion_is_still_found():
    """_hold_scale: a key template aligned to the box moved, turned and grown by 8%
    finds the growth when free, keeps its scale near the key's when held (the trunk's
    texture is not trusted with the subject's distance), and either way the position
    and turn."""
    tex = texture(2, scale=2.0)
    key = warp_texture(tex, np.eye(3))
    truth = similarity(2.5, -1.5, 0.05, 1.08)
    target = warp_texture(tex, truth)
    found = {}
    for hold in (0.0, 1.0):
        tpls = [T.build_template(T.luma_pyramid(np.dstack([key] * 3), 1)[0], BOX, 0,
                                 "similarity")]
        tpls[0].scale_hold = hold
        a = T.align_template(tpls, T.luma_pyramid(np.dstack([target] * 3), 1),
                             similarity(2.0, -1.0), "similarity")
        M = a.warp[:2, :2]
        found[hold] = (T.warp_scale(a.warp), np.arctan2(M[1, 0], M[0, 0]),
                       T.apply_warp(a.warp, np.array([[80.0, 60.0]]))[0])
    centre = T.apply_warp(truth, np.array([[80.0, 60.0]]))[0]
    assert abs(found[0.0][0] - 1.08) < 0.003                     # free: the growth
    assert found[1.0][0] < 1.04                                  # held: near the key's
    for scale, turn, at in found.values():
        assert abs(turn - 0.05) < 0.003 and np.linalg.norm(at - centre) < 0.3


def test_the_trunk_is_the_part_joined_to_most_others():
    """trunk_of: a body with three limbs touching it is the trunk; a chain of three
    parts has none, so no part's scale is held."""
    body = np.array([[0, 0], [40, 0], [40, 60], [0, 60.0]])
    limb = np.array([[0, 0], [10, 0], [10, 30], [0, 30.0]])
    keys = {"body": {0: body}, "left": {0: limb + (-8, 0)}, "right": {0: limb + (38, 0)},
            "leg": {0: limb + (15, 58)}}
    joints = T.feature_joints(keys, T.feature_neighbours(keys))
    assert T.trunk_of(joints, ["body", "left", "right", "leg"]) == "body"
    chain = {"a": {0: body}, "b": {0: limb + (15, 58)}, "c": {0: limb + (15, 86)}}
    joints = T.feature_joints(chain, T.feature_neighbours(chain))
    assert T.trunk_of(joints, ["a", "b", "c"]) is None


def test_trunk_scale_holds_the_body_at_its_key_s_size_and_only_the_body():
    """TrackFeatures' trunk_scale, end to end: a body with three limbs touching it (the
    trunk) comes nearer, growing 1.2% a frame.  Free, every part follows the growth;
    held, the body keeps near its key's size (what the param is for is a trunk whose
    texture changes size while its distance does not; a subject coming nearer is why
    it is off by default), and the limbs, not held, still grow."""
    n = 10
    body = np.array([[66, 40], [94, 40], [94, 80], [66, 80.0]])
    limbs = {"left": np.array([[56, 42], [67, 42], [67, 70], [56, 70.0]]),
             "right": np.array([[93, 42], [104, 42], [104, 70], [93, 70.0]]),
             "leg": np.array([[72, 79], [88, 79], [88, 104], [72, 104.0]])}
    parts = {"body": (body, texture(5, scale=2.0))}
    parts.update({k: (p, texture(6 + i, scale=2.0)) for i, (k, p) in enumerate(limbs.items())})
    warps = [similarity(0.5 * t, 0.2 * t, 0.0, 1.012 ** t) for t in range(n)]
    bg = texture(1)
    frames = [compose(bg, [(tex, poly, Hm) for poly, tex in parts.values()]) for Hm in warps]
    truth = {k: np.stack([T.apply_warp(Hm, poly) for Hm in warps])
             for k, (poly, _) in parts.items()}
    keys = keys_of(truth, [0], n, {k: 1.0 for k in truth})

    def scale_at_end(tracks, name):
        return T.warp_scale(T.fit_warp(truth[name][0], tracks.polygons[name][-1],
                                       "similarity"))

    clean = Image({c: plate_of([bg]).frame(1).pixels[c] for c in "RGB"})   # one pass
    free = run_node(plate_of(frames), keys, clean)
    held = run_node(plate_of(frames), keys, clean, trunk_scale=1.0)
    grown = 1.012 ** (n - 1)
    assert abs(scale_at_end(free, "body") - grown) < 0.01
    assert scale_at_end(held, "body") < 1 + 0.5 * (grown - 1)
    assert abs(scale_at_end(held, "leg") - grown) < 0.02
    # only the body is held: every limb ends at the size it has when nothing is (the
    # thin arms' own scale is loose either way: 1.14-1.15 against the truth's 1.11)
    for limb in limbs:
        assert abs(scale_at_end(held, limb) - scale_at_end(free, limb)) < 0.01, limb


def test_a_part_followed_at_the_last_frame_may_not_turn_half_round_by_the_next():
    """A striped or plain part matches itself turned half round: a candidate turned
    163 degrees from the last frame's pose (the synthetic walker's near shin, taken
    so on one machine at its fastest swing and followed 26 frames, 60 px off) is not
    plausible for a part followed at the frame before; 40 degrees (the hinge search's
    widest) is, and a lost part may be found at any turn."""
    bar = np.array([[0.0, -4.0], [40.0, -4.0], [40.0, 4.0], [0.0, 4.0]]) + [100.0, 80.0]

    def turned(deg):
        a = np.radians(deg)
        c = bar.mean(0)
        R = np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
        H = np.eye(3)
        H[:2, :2], H[:2, 2] = R, c - R @ c
        return H

    last = turned(10.0)
    for deg in (-163.0, 40.0, 95.0, 179.0):
        got = T.polygon_turn(T.apply_warp(last, bar), T.apply_warp(turned(10.0 + deg), bar))
        assert got == pytest.approx(deg, abs=1e-9)
    assert T._plausible(turned(10.0 + 40.0), bar, last, T.MAX_TURN_PER_FRAME)
    assert not T._plausible(turned(10.0 + 163.0), bar, last, T.MAX_TURN_PER_FRAME)
    assert not T._plausible(turned(10.0 - 95.0), bar, last, T.MAX_TURN_PER_FRAME)
    assert T._plausible(turned(10.0 + 163.0), bar, last)      # lost: any turn


def test_blend_sweeps_weights_go_to_one_at_each_key():
    n, V = 11, 4
    fw = np.zeros((n, V, 2))
    bw = np.ones((n, V, 2))
    fw[10], bw[0] = 1.0, 0.0   # both sweeps hold each key's own polygon at the key
    c = np.ones(n)
    out, conf = T.blend_sweeps((fw, c), (bw, c), {0, 10}, n)
    assert np.array_equal(out[0], fw[0]) and np.array_equal(out[10], bw[10])
    assert np.allclose(out[5], 0.5) and (np.diff(out[:, 0, 0]) >= 0).all()
    assert np.diff(out[:, 0, 0]).max() < 0.2
    # smoothstep, flat at the keys (no jump beside them): 0.028 one frame in, where a
    # linear blend would give 0.1
    assert out[1, 0, 0] == pytest.approx(3 * 0.1 ** 2 - 2 * 0.1 ** 3)
    # confidence to the 4th: a sweep at half confidence counts 1/16
    out_c, _ = T.blend_sweeps((fw, np.full(n, 0.5)), (bw, c), {0, 10}, n)
    assert out_c[5, 0, 0] == pytest.approx(1 / (1 + 0.5 ** 4))


def test_blend_sweeps_takes_one_sweep_whole_where_they_are_apart():
    """Where both_keys_scores finds the sweeps in different places, the more confident
    one is the result, not a polygon between two poses; elsewhere the blend stands."""
    n, V = 11, 4
    fw = np.zeros((n, V, 2))
    bw = np.zeros((n, V, 2))
    bw[3:6] = 50.0                              # the backward sweep elsewhere at 3-5
    cf, cb = np.full(n, 0.6), np.full(n, 0.6)
    cb[4] = 0.9                                 # ... and more confident at 4
    apart = np.zeros(n, bool)
    apart[3:6] = True
    out, conf = T.blend_sweeps((fw, cf), (bw, cb), {0, 10}, n, apart)
    assert np.array_equal(out[3], fw[3]) and np.array_equal(out[5], fw[5])
    assert np.array_equal(out[4], bw[4]) and conf[4] == pytest.approx(0.9)
    blended, _ = T.blend_sweeps((fw, cf), (bw, cb), {0, 10}, n)
    assert 0 < blended[4, 0, 0] < 50             # without: between the two
    np.testing.assert_array_equal(out[6:], blended[6:])
    # with both_keys_scores' ranks (the share clear of the background counted) the
    # higher rank is taken, with its own confidence, however confident the other
    rf, rb = np.full(n, np.nan), np.full(n, np.nan)
    rf[3:6], rb[3:6] = 0.6, 0.3                  # at 4 the backward sweep is on the background
    ranked, conf_r = T.blend_sweeps((fw, cf), (bw, cb), {0, 10}, n, apart, (rf, rb))
    assert np.array_equal(ranked[4], fw[4]) and conf_r[4] == pytest.approx(0.6)
    np.testing.assert_array_equal(ranked[6:], blended[6:])


def test_user_errors_name_the_node_and_the_feature():
    frames, truth, _ = moving_box_scene(n=4)
    plate = plate_of(frames)
    far = Tracks(np.arange(50, 54), (W, H), {"box": truth}, {"box": np.ones(4)})
    with pytest.raises(NodegraphError, match=r"track.*'box'.*no key frame inside"):
        run_node(plate, far)
    line = Tracks(np.arange(1, 5), (W, H), {"stick": truth[:, :2]}, {"stick": np.ones(4)})
    with pytest.raises(NodegraphError, match=r"track.*'stick'.*at least 3 vertices"):
        run_node(plate, line)
    other = Tracks(np.arange(1, 5), (2 * W, H), {"box": truth}, {"box": np.ones(4)})
    with pytest.raises(NodegraphError, match=r"track.*320x120.*160x120"):
        run_node(plate, other)


def test_cli_prints_one_line_and_exits_2_for_keys_outside_the_plate(tmp_path, capsys):
    keys = Tracks(np.arange(500, 503), (96, 64), {"beater": np.full((3, 4, 2), 5.0)},
                  {"beater": np.ones(3)})
    write_tracks(str(tmp_path / "keys.tracks.json"), keys)
    g = ng.Graph()
    s = g.add("SyntheticScene", id="scene", width=96, height=64, length=3, first_frame=1)
    k = g.add("ReadTracks", id="keys", path="keys.tracks.json")
    t = g.add("TrackFeatures", id="tracker")
    w = g.add("WriteTracks", id="out", path="out.tracks.json")
    g.connect(s, "frames", t, "plate")
    g.connect(k, "tracks", t, "keys")
    g.connect(t, "tracks", w, "tracks")
    path = g.save(str(tmp_path / "track.json"))
    assert cli.main(["run", path, "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "tracker" in err[0] and "'beater'" in err[0]


# ----------------------------------------------------------------------------- slow


def shown_part(truth: Tracks, name: str, i: int, shape) -> np.ndarray:
    """(h, w) bool: the pixels of part ``name`` at row ``i`` outside its nearer parts'
    polygons."""
    own = T.fill_polygons([truth.polygons[name][i]], shape).astype(bool)
    near = T.fill_polygons([truth.polygons[g][i] for g in truth.features
                            if truth.layers[g][i] > truth.layers[name][i]], shape)
    return own & ~near.astype(bool)


def fully_hidden(truth: Tracks, name: str, shape) -> np.ndarray:
    """(frames,) bool: no pixel of the part lies outside its nearer parts' polygons."""
    return np.array([not shown_part(truth, name, i, shape).any()
                     for i in range(truth.n_frames)], bool)


@pytest.mark.slow
@pytest.mark.parametrize("scene,degraded", [("metronome", False), ("metronome", True),
                                            ("contraption", False), ("contraption", True),
                                            ("walker", False), ("walker", True)])
def test_synthetic_scene_accuracy_one_key(scene, degraded):
    """Issue 19: mean vertex error <= 0.3 px clean, <= 1.0 px with motion blur, grain
    and 8-bit quantisation; fully hidden parts are null.  Over the first 60 of the
    issue's 100 frames (the walker's far forearm is wholly behind the body in 14 of
    them), to keep the default test run inside its budget: the 100 frames' figures are
    benchmarks/track_synthetic.py's (60 frames: walker 0.149 / 0.331 px, metronome
    0.132 / 0.284, contraption 0.099 / 0.115)."""
    from nodegraph.nodes.synthetic import synthetic_scene
    kw = dict(motion_blur=0.5, grain=0.02, quantise=True) if degraded else {}
    w, h = 480, 270
    out = synthetic_scene(scene, 60, 1, w, h, 0.0, 0, 6, None, **kw)
    tr = run_node(out["frames"], out["keys"])
    errs = []
    for n in out["tracks"].features:
        truth = out["tracks"].polygons[n]
        ok = np.isfinite(tr.polygons[n]).all(axis=(1, 2))
        errs.append(vertex_error(tr.polygons[n][ok], truth[ok]))
        assert not ok[fully_hidden(out["tracks"], n, (h, w))].any(), n
    print(f"{scene} {'degraded' if degraded else 'clean'}: mean "
          f"{np.concatenate(errs).mean():.3f} px")
    assert np.concatenate(errs).mean() <= (1.0 if degraded else 0.3)


@pytest.mark.parametrize("shaken", [False, True], ids=["locked-off", "hand-held"])
def test_a_hand_held_plate_is_tracked_in_the_stabilised_space(shaken):
    """recipes.add_stabilised_tracking: the camera estimated with the key shapes
    (drawn at the first frame only) masking the subject there, plate and keys
    stabilised, TrackFeatures, the tracks put back on the plate.  On the shaken
    metronome (20 px, 2 degrees, 3% zoom) the tracks land on the truth in plate
    coordinates as well as on the same scene locked off: 0.18 px mean both ways (the
    worst vertex 2.1 px both ways, the beater at its fastest at this size).  Before
    EstimateCamera kept robust weights in the frames the key shapes say nothing about,
    the one-key walker shaken at 480x270 had 55 of its 100 frames unregistered and 92%
    of its part-frames lost this way."""
    from nodegraph.recipes import add_stabilised_tracking
    g = ng.Graph()
    shake = {"amplitude": 20, "roll": 2, "zoom": 3, "seed": 0} if shaken else None
    s = g.add("SyntheticScene", id="scene", scene="metronome", length=24, width=320,
              height=180, camera_shake=shake)
    ids = add_stabilised_tracking(g, s, s, keys_port="keys")
    got, truth = g.evaluate(ids["tracks"], "tracks"), g.evaluate(s, "tracks")
    assert g.evaluate(ids["camera"], "camera").registered().all()
    errs = []
    for n in truth.features:
        ok = np.isfinite(got.polygons[n]).all(axis=(1, 2))
        assert ok.mean() >= 0.9, n
        errs.append(vertex_error(got.polygons[n][ok], truth.polygons[n][ok]))
    e = np.concatenate(errs)
    print(f"{'hand-held' if shaken else 'locked-off'}: mean {e.mean():.3f} px, "
          f"max {e.max():.3f} px")
    assert e.mean() <= 0.3 and e.max() <= 3.0


def _behind_a_post(frames, numbers, x0, width, seed=3):
    """The plate's frames ``numbers`` (display-referred RGB) with a striped post, in no
    key, painted over columns ``x0 .. x0 + width``: an occluder nearer than the
    subject."""
    rng = np.random.default_rng(seed)
    h = frames.height
    post = np.repeat((0.25 + 0.5 * rng.random((h // 6 + 1, width, 3))), 6, axis=0)[:h]
    out = []
    for n in numbers:
        im = frames.frame(n)
        a = np.stack([np.asarray(im.pixels[c], np.float32) for c in "RGB"], -1).copy()
        a[:, x0:x0 + width] = post
        out.append(T.frame_display_rgb(Image({c: a[..., k] for k, c in enumerate("RGB")})))
    return out


def test_a_part_picked_up_marginally_on_something_else_while_hidden_is_lost():
    """The consensus moves a part-frame its joints say is elsewhere and re-scores it
    there.  The metronome's beater, hidden at frame 6 under a post in no key, reported
    there by its sweep 30 px off at a marginal 0.6 (picked up on something else: the
    walker's foot behind a post did so on one machine), is put back under the post by
    its pivot, where it is not seen at all: lost, not reported.  The same frame
    reported with 0.9 (followed confidently, to the wrong place) keeps its polygon,
    moved by its pivot; the frames around it stay where they are."""
    from nodegraph.nodes.synthetic import synthetic_scene
    w, h = 480, 270
    out = synthetic_scene("metronome", 10, 1, w, h, 0.0, 0, 6, None)
    numbers = list(out["tracks"].frames)
    truth = out["tracks"].polygons
    t = 6
    box = T.fill_polygons([truth["beater"][t]], (h, w)).astype(bool)
    ys, xs = np.nonzero(box)
    frames = []
    for i, n in enumerate(numbers):
        im = out["frames"].frame(n)
        a = np.stack([np.asarray(im.pixels[c], np.float32) for c in "RGB"], -1).copy()
        if i == t:          # a plain post over the whole beater, grown by 4 px
            a[max(ys.min() - 4, 0):ys.max() + 5, max(xs.min() - 4, 0):xs.max() + 5] = 0.35
        frames.append(T.frame_display_rgb(Image({c: a[..., k] for k, c in enumerate("RGB")})))
    keys, layers = T.key_shapes(out["keys"], numbers, (w, h))
    pyr = [T.luma_pyramid(f, 4) for f in frames]
    tracker = T._Tracker(pyr, keys, layers, "similarity", 4, None, 0.5, 2000, 2)
    polys = {f: np.array(P, np.float64) for f, P in truth.items()}
    polys["beater"][t] = polys["beater"][t] + [30.0, 0.0]
    for c, kept in ((0.6, False), (0.9, True)):
        conf = {f: np.ones(len(numbers)) for f in truth}
        conf["beater"][t] = c
        got = T.articulated_result(tracker, T.TrackResult(
            {f: P.copy() for f, P in polys.items()}, conf))
        beater = got.polygons["beater"]
        assert np.isfinite(beater[t]).all() == kept, c
        if kept:            # moved by its pivot
            assert np.linalg.norm(beater[t] - polys["beater"][t], axis=1).mean() > 5.0
        others = [i for i in range(len(numbers)) if i != t]     # (barely moved)
        assert vertex_error(beater[others], truth["beater"][others]).max() < 0.3


@pytest.mark.slow
def test_the_walker_passing_behind_a_post_is_lost_there_and_found_again_in_place():
    """An occluder in no key (a striped post, 18 px wide) that the walker crosses
    (frames 45-53 of its 100; tracked over 31-70 from a key at 31, to keep the test
    short): a part more than 3/4 behind it is never reported (40 such part-frames),
    and the parts are found again after it; reported parts 0.45 px from the truth on
    average here (0.484-0.488 over four runs on an AMD EPYC machine, nominal and the
    keys moved by 1e-6 px, 2026-12-17: the bound has little room).  Over the whole walk
    (key at 1) the same post gave 0.31 px (0.22 without it), one part-frame picked up wrongly just after it (the right forearm at
    52, 37 px off at 0.56, its upper arm lost too: docs/tracking.md), so the worst is
    not bounded here."""
    from nodegraph.nodes.synthetic import synthetic_scene
    w, h, x0, pw = 480, 270, 230, 18
    out = synthetic_scene("walker", 100, 1, w, h, 0.0, 0, 6, None)
    rows = slice(30, 70)
    full = out["tracks"]
    numbers = list(full.frames[rows])
    truth = Tracks(numbers, full.image_size, {n: P[rows] for n, P in full.polygons.items()},
                   {n: L[rows] for n, L in full.layers.items()})
    key = {n: np.where(np.arange(len(numbers))[:, None, None] == 0, P, np.nan)
           for n, P in truth.polygons.items()}
    keys, layers = T.key_shapes(Tracks(numbers, full.image_size, key, truth.layers),
                                numbers, (w, h))
    res = T.track_features(_behind_a_post(out["frames"], numbers, x0, pw), keys, layers)
    post = np.zeros((h, w), bool)
    post[:, x0:x0 + pw] = True
    errs, behind = [], 0
    for n in truth.features:
        ok = np.isfinite(res.polygons[n]).all(axis=(1, 2))
        for i in range(truth.n_frames):
            shown = shown_part(truth, n, i, (h, w))
            if (shown & post).sum() > 0.75 * max(shown.sum(), 1):
                behind += 1
                assert not ok[i], (n, i)
        errs.append(vertex_error(res.polygons[n][ok], truth.polygons[n][ok]))
    e = np.concatenate(errs)
    print(f"behind the post: {behind} part-frames; reported: mean {e.mean():.3f} px, "
          f"max {e.max():.2f} px")
    assert behind >= 20
    assert e.mean() <= 0.5


def test_the_clean_plate_computed_where_it_is_read_is_the_whole_median_bit_for_bit():
    """MedianPlate, the tracker's estimated clean plate computed tile by tile where it
    is read: any crop (inside the frame or over its edge), any prepared boxes and the
    every-4th-pixel plate equal the whole masked median, and only the tiles read are
    computed."""
    from nodegraph.nodes.retexture import masked_temporal_median
    from nodegraph.nodes.tracking import MedianPlate
    rng = np.random.default_rng(3)
    H, W, S = 150, 230, 7
    frames = [rng.random((H, W, 3)).astype(np.float16) for _ in range(S)]
    clear = rng.random((S, H, W)) > 0.4
    clear[:, 10:30, 40:90] = False                    # never clear: 0
    whole, _ = masked_temporal_median(frames, clear, rounding=np.float16)
    plate = MedianPlate(frames, clear, rounding=np.float16, tile=32)
    got = plate.crop(-5, 20, 50, 61)
    assert plate.done.sum() == 2 * 2                 # two tile rows, two tile columns
    want = np.zeros((41, 55, 3), np.float32)
    want[:, 5:] = whole[20:61, 0:50]
    assert np.array_equal(got, want)
    plate.prepare([(100, 100, 229, 149), (-20, -20, 5, 5)])
    assert np.array_equal(plate.crop(200, 120, 260, 170)[:30, :30], whole[120:150, 200:230])
    assert np.array_equal(plate.subsampled(4), whole[::4, ::4])
    assert not plate.done.all()
    assert np.array_equal(np.asarray(plate), whole) and plate.done.all()
    assert not whole[10:30, 40:90].any()


def test_the_clean_plate_s_clear_masks_are_the_whole_frame_s_grown_polygons():
    """estimate_background draws and grows each sample's polygons in their own box: the
    clear masks are the whole frame's raster grown by the ellipse, for polygons across
    the frame's edges, far off it, with a NaN vertex, and for a frame with none."""
    import cv2
    rng = np.random.default_rng(8)
    H, W, dilate = 90, 130, 6
    frames = [rng.random((H, W, 3)).astype(np.float32) for _ in range(9)]
    square = np.array([[0, 0], [9, 0], [9, 9], [0, 9.0]])

    def polygons(i):
        if i == 4:
            return [np.full((4, 2), np.nan)]
        inside = [square + rng.uniform(20, 100, 2) - (0, 10) for _ in range(2)]
        if i % 2:
            return inside
        return inside + [square + rng.uniform(-15, 140, 2), square * 30 - 1000,
                         square + (W - 4, H - 4), np.full((3, 2), np.nan)]
    drawn = {}

    def remembered(i):
        drawn.setdefault(i, polygons(i))
        return drawn[i]
    _, clear, pick = T.estimate_background(frames, remembered, dilate, samples=9)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate + 1,) * 2)
    for s, i in enumerate(pick):
        want = cv2.dilate(T.fill_polygons(drawn[i], (H, W)), kernel) == 0
        assert np.array_equal(clear[s], want)
    assert clear[list(pick).index(4)].all() and not clear.all()
