"""Retexture and BackgroundPlate on constructed scenes with exact ground truth.

The scenes (tests/nodes/render_scenes.py) paint textured rigid features over a textured
background with the renderer's own exact coverage, so any pose has an analytic truth.
"""

import warnings

import numpy as np
import pytest

from nodegraph.graph.types import FeatureRef, Image, Skeleton, Tree
from nodegraph.nodes.retexture import (Retexturer, attach_allowances, background_plate,
                                       choose_source_frame, masked_temporal_median,
                                       search_order)

from .render_scenes import Scene, background, one_box_scene, psnr, rect


# ----------------------------------------------------------------------------- eq. 7.32

def test_eq_7_32_trades_pose_distance_against_time():
    d = np.array([3.0, 4.0, 5.0, 6.0, 0.0])
    frames = np.arange(1001, 1006)
    assert choose_source_frame(d, frames, 1001, alpha=1, beta=0.1) == 4   # near in pose
    assert choose_source_frame(d, frames, 1001, alpha=1, beta=1.0) == 0   # near in time
    assert choose_source_frame(d, frames, 1003.4, alpha=0, beta=1) == 2   # time only
    d[4] = np.nan                                                          # unseen there
    assert choose_source_frame(d, frames, 1005, alpha=1, beta=0.1) == 0
    assert choose_source_frame(np.full(3, np.nan), frames[:3], 1001) == -1


def test_search_order_alternates_around_the_start():
    assert search_order(5, 10, 3) == [5, 4, 6, 3, 7, 2, 8]
    assert search_order(0, 10, 2) == [0, 1, 2]
    assert search_order(4, 10, 0) == [4]


@pytest.mark.parametrize("alpha, beta, expect", [(1.0, 0.1, 1009), (0.01, 1.0, 1001),
                                                 (1.0, 4.0, 1001)])
def test_retexture_picks_the_eq_7_32_frame(alpha, beta, expect):
    s = one_box_scene()                   # the box moves 3 px a frame
    vals = s.values.copy()
    vals[0] = s.values[8]                 # output frame 1001 shows the pose of 1009
    r = Retexturer(s.plate, s.tracks, s.poses.replace(values=vals), alpha=alpha, beta=beta)
    # cost(t) = alpha |3 t - 24| + beta |t|, t rows from 0
    assert r.source_row("box", 0) == expect - 1001
    img, info = r.render(0, return_info=True)
    assert info["features"]["box"]["start"] == expect


def test_texture_is_not_taken_from_a_frame_tracked_with_a_middling_confidence():
    """A track followed to the wrong place keeps a polygon with a middling confidence;
    eq. 7.32 chooses only among the frames tracked at least ``source_confidence``."""
    s = one_box_scene()
    vals = s.values.copy()
    vals[0] = s.values[8]                 # output frame 1001 shows the pose of 1009
    n = len(s.tracks.frames)
    conf = np.ones(n)
    conf[8] = 0.6                         # ... where the box was tracked doubtfully
    tracks = s.tracks.replace(confidence={"box": conf})
    poses = s.poses.replace(values=vals)
    assert Retexturer(s.plate, tracks, poses).source_row("box", 0) in (7, 9)
    assert Retexturer(s.plate, tracks, poses, source_confidence=0.5).source_row("box", 0) == 8
    assert Retexturer(s.plate, s.tracks, poses).source_row("box", 0) == 8    # no confidences
    # no frame good enough: every tracked frame is a source, as without the bar
    low = s.tracks.replace(confidence={"box": np.full(n, 0.6)})
    assert Retexturer(s.plate, low, poses).source_row("box", 0) == 8


# ----------------------------------------------------------------------------- identity

@pytest.mark.parametrize("mode, area_tolerance", [("polygons", 1e-4), ("matte", 0.02)])
def test_unedited_poses_reproduce_the_plate(mode, area_tolerance):
    s = one_box_scene()
    for rebuild in ("subject", "changed"):
        r = Retexturer(s.plate, s.tracks, s.poses, rebuild=rebuild, mode=mode)
        worst = min(psnr(r.render(k).stack("RGB"), s.plate.frame(n).stack("RGB"))
                    for k, n in enumerate(s.frames))
        assert worst >= 40.0, (rebuild, worst)
        if rebuild == "changed":                 # nothing moved: nothing rebuilt
            for k, n in enumerate(s.frames):
                np.testing.assert_array_equal(r.render(k).stack("RGB"),
                                              s.plate.frame(n).stack("RGB"))
    img = r.render(3)
    assert img.channels == ["R", "G", "B", "A", "subject.matte"]
    np.testing.assert_array_equal(img.pixels["A"], 1.0)
    cov = img.pixels["subject.matte"]
    # polygons: the exact coverage of the 16 x 14 box; matte: keyed from the plate
    assert cov.max() == 1.0 and cov.sum() == pytest.approx(16 * 14, rel=area_tolerance)


# ----------------------------------------------------------------------------- occlusion

def _two_layer_scene(n=15, h=72, w=110):
    """A static panel (layer 1, y 14-30) with a tile (layer 2, y 20-34) sliding across
    it 5 px a frame, overhanging its lower edge."""
    sk = Skeleton([Tree("panel"), Tree("tile")],
                  {"panel": FeatureRef(rect(20, 14, 70, 16), 1.0),
                   "tile": FeatureRef(rect(10, 20, 14, 14), 2.0)}, 1001, (w, h))
    labels = ("panel.phi", "panel.r", "panel.theta", "panel.s",
              "tile.phi", "tile.r", "tile.theta", "tile.s")
    z = np.zeros(n)
    vals = np.stack([z, z, z, z + 1, z, 5.0 * np.arange(n), z, z + 1], 1)
    return Scene(h, w, sk, labels, vals)


def test_a_moved_feature_carries_its_texture_and_leaves_background():
    # mode="polygons": the clean plate's inpainted rows below are its dilate's
    s = _two_layer_scene()
    k = 7                                    # the tile sits on the panel at x ~ 45-59
    vals = s.values.copy()
    vals[k, 4], vals[k, 5] = np.pi / 2, 30.0  # the tile to x 10-24, y 50-64: off the panel
    r = Retexturer(s.plate, s.tracks, s.poses.replace(values=vals), mode="polygons")
    img, info = r.render(k, return_info=True)
    out = img.stack("RGB")
    truth = s.truth(vals[k:k + 1])[0]
    matte = img.pixels["subject.matte"]
    tile_now = (matte > 0.999) & (np.arange(s.h)[:, None] > 48)
    # the tile's own texture, where it now is: statistics and pixels agree with truth
    assert psnr(out, truth, tile_now) > 35
    np.testing.assert_allclose(out[tile_now].mean(0), truth[tile_now].mean(0), atol=0.01)
    np.testing.assert_allclose(out[tile_now].std(0), truth[tile_now].std(0), atol=0.01)
    # a warped patch: eq. 7.32 takes the texture from 1001, where the tile was nearest
    # (x 10-24, y 20-34); the edit shifted it by (0, 30)
    assert info["features"]["tile"]["start"] == 1001
    src = s.plate.frame(1001).stack("RGB")
    np.testing.assert_allclose(out[52:62, 12:22], src[22:32, 12:22], atol=1e-5)
    # where it was: the panel's texture (recovered from other frames), no ghost of it
    was = np.zeros((s.h, s.w), bool)
    was[21:29, 46:58] = True
    assert psnr(out, truth, was) > 35
    assert info["features"]["panel"]["mean_filled"] == 0.0
    assert len(info["features"]["panel"]["rows"]) > 1      # holes from neighbouring frames
    # where it overhung the panel (y 30-34) the background shows, not a ghost
    bg = background(s.h, s.w)
    # (rows 31-32 lie within the dilated panel mask in every frame: inpainted)
    np.testing.assert_allclose(out[33, 46:58], bg[33, 46:58], atol=2e-3)
    np.testing.assert_allclose(out[31:34, 46:58], bg[31:34, 46:58], atol=0.02)
    plate = s.plate.frame(1008).stack("RGB")
    assert np.abs(plate[31:34, 46:58] - bg[31:34, 46:58]).max() > 0.1


def test_holes_use_neighbouring_frames_before_the_mean_colour():
    s = _two_layer_scene()
    k = 7
    vals = s.values.copy()
    vals[k, 4], vals[k, 5] = np.pi / 2, 30.0
    truth = s.truth(vals[k:k + 1])[0]
    was = np.zeros((s.h, s.w), bool)
    was[21:29, 46:58] = True
    scores = {}
    for hs in (0, 8):
        r = Retexturer(s.plate, s.tracks, s.poses.replace(values=vals), hole_search=hs)
        img, info = r.render(k, return_info=True)
        scores[hs] = (psnr(img.stack("RGB"), truth, was), info["features"]["panel"])
    assert scores[0][1]["mean_filled"] > 0.05              # nothing nearby: mean colour
    assert scores[0][1]["rows"] == [1008]
    assert scores[8][1]["mean_filled"] == 0.0
    assert scores[8][0] > scores[0][0] + 10


@pytest.mark.parametrize("mode, right", [("polygons", 60), ("matte", 70)])
def test_only_the_changed_region_is_rebuilt(mode, right):
    """(mode="matte" rebuilds ``reach`` = 8 px farther round the subject)"""
    s = _two_layer_scene()
    grain = np.random.default_rng(1).normal(0, 0.01, (s.h, s.w, 3)).astype(np.float32)

    def grainy(n):
        img = s.plate.frame(n)
        return Image({c: img.pixels[c] + grain[..., i] for i, c in enumerate("RGB")} |
                     {"A": img.pixels["A"]})
    plate = s.plate.derive(grainy)
    vals = s.values.copy()
    vals[3, 5] += 12.0                        # nudge the tile on one frame only
    r = Retexturer(plate, s.tracks, s.poses.replace(values=vals), mode=mode)
    for k in (2, 3):
        img, info = r.render(k, return_info=True)
        diff = np.abs(img.stack("RGB") - plate.frame(s.frames[k]).stack("RGB")).max(-1)
        if k == 2:
            assert info["changed"] == [] and diff.max() == 0.0
        else:
            assert info["changed"] == ["tile"]
            assert diff[:, :8].max() == 0.0 and diff[:, right:].max() == 0.0  # grain kept
            assert diff[20:34, 26:38].max() > 0.05                          # tile moved


# ----------------------------------------------------------------------------- background

def test_masked_temporal_median():
    stack = np.array([1, 5, 3, 100, 2], np.float16)[:, None, None, None] * np.ones((5, 2, 2, 1))
    clear = np.ones((5, 2, 2), bool)
    clear[3] = False                          # the outlier is covered by the subject
    clear[:, 1, 1] = False                    # never clear
    clear[2:, 0, 1] = False                   # two clear samples: mean of both
    med, seen = masked_temporal_median(stack.astype(np.float16), clear)
    assert med[0, 0, 0] == 2.5 and med[1, 0, 0] == 2.5 and med[0, 1, 0] == 3.0
    assert not seen[1, 1] and seen.sum() == 3
    # frames given one by one (no stack of them all) and rounded as a float16 stack
    # holds them give that stack's median exactly
    frames = [np.array([0.1234567, 0.5, 0.7654321], np.float32)[i] + np.zeros((2, 2, 1),
                                                                                 np.float32)
              for i in (0, 1, 2, 0, 1)]
    as_stack = masked_temporal_median(np.stack(frames).astype(np.float16), clear)
    one_by_one = masked_temporal_median(frames, clear, rounding=np.float16)
    assert np.array_equal(as_stack[0], one_by_one[0])
    assert np.array_equal(as_stack[1], one_by_one[1])
    assert not np.array_equal(masked_temporal_median(frames, clear)[0], one_by_one[0])


@pytest.mark.parametrize("samples", [1, 2, 7, 25])
def test_masked_temporal_median_is_the_median_of_each_pixel_s_clear_samples(samples):
    # against numpy's own median of the clear samples (NaN for the others), pixel by
    # pixel and channel by channel; 0 where none is clear
    rng = np.random.default_rng(samples)
    H, W = 23, 31
    stack = rng.random((samples, H, W, 3)).astype(np.float32)
    stack[:, :, :5] = np.round(stack[:, :, :5] * 4) / 4         # ties
    clear = rng.random((samples, H, W)) < 0.6
    clear[:, 0] = False
    med, seen = masked_temporal_median(stack, clear, rows=8)
    with np.errstate(all="ignore"), warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)          # all-NaN pixels
        want = np.nanmedian(np.where(clear[..., None], stack, np.nan), axis=0)
    want[~clear.any(0)] = 0.0
    np.testing.assert_array_equal(med, want)
    assert np.array_equal(seen, clear.any(0)) and not med[0].any()


def test_background_plate_recovers_the_scene_background():
    s = _two_layer_scene()
    rgb, names, holes = background_plate(s.plate, s.tracks, samples=15, dilate=2)
    assert names == ["R", "G", "B"]
    bg = background(s.h, s.w)
    # the static panel is never clear: inpainted, flagged; everything else exact
    assert holes[25, 50] and not holes[5, 5]
    np.testing.assert_allclose(rgb[~holes], bg[~holes], atol=1e-3)   # half-float plate
    assert np.isfinite(rgb).all()


def test_a_rough_roto_s_rim_is_no_ghost_in_the_clean_plate():
    """A textured subject jiggling about one place, its roto 6 px inside it: its rim is
    outside every polygon, and the subject's, in most frames, so the plain median there
    is the subject's own colour (a ghost); counted only where the plate is still
    against the frames beside it, the rim is the background (seen in the frames where
    the subject stays aside), never the subject."""
    from nodegraph.graph.types import Frames, Tracks
    h, w, n = 60, 80, 24
    rng = np.random.default_rng(3)
    bg = rng.uniform(0.05, 0.15, (h, w, 3)).astype(np.float32)      # dark, textured
    tex = rng.uniform(0.6, 0.9, (h, w, 3)).astype(np.float32)       # bright, textured
    shifts = [(0, 1, -1, 2, -2, 4, 4, 4)[t % 8] for t in range(n)]
    x0, x1, y0, y1 = 30, 50, 15, 45

    def frame(i):
        img = bg.copy()
        dx = shifts[i - 1]
        img[y0:y1, x0 + dx:x1 + dx] = np.roll(tex, dx, axis=1)[y0:y1, x0 + dx:x1 + dx]
        return Image({c: img[..., k] for k, c in enumerate("RGB")})

    plate = Frames(list(range(1, n + 1)), [(c, "float") for c in "RGB"], (0, 0, w, h), frame)
    roto = np.array([[x0 + 6, y0 + 6], [x1 - 6, y0 + 6], [x1 - 6, y1 - 6], [x0 + 6, y1 - 6]],
                    float)
    polys = np.stack([roto + (shifts[i], 0) for i in range(n)])
    tracks = Tracks(np.arange(1, n + 1), (w, h), {"box": polys}, {"box": np.zeros(n)})
    rim = (slice(y0 + 7, y1 - 7), slice(x0 + 2, x0 + 4))      # subject unless it is at +4
    ghost, _, _ = background_plate(plate, tracks, samples=n, dilate=0)
    assert np.abs(ghost[rim] - bg[rim]).min() > 0.3                   # the subject
    clean, _, unseen = background_plate(plate, tracks, samples=n, dilate=0, still=True)
    assert not unseen[rim].any()
    np.testing.assert_allclose(clean[rim], bg[rim], atol=1e-3)


def test_nodes_wire_the_functions():
    from nodegraph.nodes.retexture import BackgroundPlate, Retexture
    s = one_box_scene()

    class Ctx:
        params = BackgroundPlate.defaults()

        def warn(self, msg):
            pass

        def error(self, msg):
            return ValueError(msg)

        def cached(self, name, compute):
            return compute()
    bg = BackgroundPlate().compute(Ctx(), plate=s.plate, tracks=s.tracks)["image"]
    assert bg.channels == ["R", "G", "B"] and bg.pixels["R"].dtype == np.float32
    Ctx.params = Retexture.defaults()
    frames = Retexture().compute(Ctx(), plate=s.plate, tracks=s.tracks, poses=s.poses,
                                 background=bg)["frames"]
    assert frames.frame_numbers == tuple(s.frames)
    assert [c for c, _ in frames.channels] == ["R", "G", "B", "A", "subject.matte"]
    assert psnr(frames.frame(1004).stack("RGB"), s.plate.frame(1004).stack("RGB")) > 40


# ----------------------------------------------------------------------------- SyntheticScene

# Measured (320x180; the figures the report quotes):
#   identity, walker, rebuild="subject": 44.7-46.0 dB over the whole frame; "changed": exact
#   walker exaggerated x1.5 (truth poses): 31.7-31.8 dB inside the edited subject
#   contraption, pink spun 0 -> 2 pi over 20 frames: 39.4-41.4 dB inside the subject

from nodegraph.nodes.synthetic import synthetic_scene  # noqa: E402

W, H = 320, 180


def _retextured(scene, length, edit, rows, **kw):
    """Re-texture ``scene`` with ``edit(poses)`` and return per-row (output, truth)."""
    sc = synthetic_scene(scene, length=length, width=W, height=H)
    edited = edit(sc["truth_poses"])
    truth = synthetic_scene(scene, length=length, width=W, height=H, poses=edited)["frames"]
    r = Retexturer(sc["frames"], sc["tracks"], edited, **kw)
    return [(r.render(k), truth.frame(edited.frames[k])) for k in rows]


def _inside(img):
    return img.pixels["subject.matte"] > 0


def test_identity_on_the_walker_reproduces_the_plate():
    for rebuild, floor in (("subject", 44.0), ("changed", 60.0)):
        for out, plate in _retextured("walker", 16, lambda p: p, [2, 11], rebuild=rebuild):
            value = psnr(out.stack("RGB"), plate.stack("RGB"))
            print(f"identity walker rebuild={rebuild}: {value:.1f} dB")
            assert value >= max(40.0, floor)


def test_walker_exaggerated_matches_the_scene_rendered_at_those_poses():
    from nodegraph.nodes.exaggerate import exaggerate_poses
    for out, truth in _retextured("walker", 24, lambda p: exaggerate_poses(p, 1.5),
                                  [4, 13, 20]):
        value = psnr(out.stack("RGB"), truth.stack("RGB"), _inside(out))
        print(f"walker x1.5 inside the subject: {value:.1f} dB")
        assert value >= 30.0


def test_contraption_spun_matches_the_scene_rendered_at_those_poses():
    from nodegraph.nodes.exaggerate import override_pose

    def spin(p):                               # Figure 7-12 right, over 20 frames here
        return override_pose(p, "pink", keys=[[1001, 0.0], [1020, 2 * np.pi]])
    for out, truth in _retextured("contraption", 24, spin, [3, 8, 14]):
        value = psnr(out.stack("RGB"), truth.stack("RGB"), _inside(out))
        print(f"contraption spun inside the subject: {value:.1f} dB")
        assert value >= 30.0


@pytest.mark.slow
def test_full_pipeline_walker_exaggerated_through_the_graph():
    """SyntheticScene -> EstimatePivots -> RecoverStructure -> FitPose -> Exaggerate ->
    Retexture, against SyntheticScene at the edited poses (the analysis's own skeleton)."""
    import nodegraph as ng
    g = ng.Graph()
    scene = g.add("SyntheticScene", scene="walker", length=40, width=W, height=H)
    piv = g.add("EstimatePivots")
    g.connect(scene, "tracks", piv, "tracks")
    st = g.add("RecoverStructure")
    g.connect(scene, "tracks", st, "tracks")
    g.connect(piv, "pivots", st, "pivots")
    fit = g.add("FitPose")
    g.connect(scene, "tracks", fit, "tracks")
    g.connect(st, "skeleton", fit, "skeleton")
    ex = g.add("Exaggerate", factor=1.5)
    g.connect(fit, "poses", ex, "poses")
    bg = g.add("BackgroundPlate")
    g.connect(scene, "frames", bg, "plate")
    g.connect(scene, "tracks", bg, "tracks")
    rt = g.add("Retexture")
    for src, port, dst in ((scene, "frames", "plate"), (scene, "tracks", "tracks"),
                           (ex, "poses", "poses"), (bg, "image", "background")):
        g.connect(src, port, rt, dst)
    truth = g.add("SyntheticScene", scene="walker", length=40, width=W, height=H)
    g.connect(ex, "poses", truth, "poses")
    out = g.evaluate(rt, "frames")
    ref = g.evaluate(truth, "frames")
    values = [psnr(out.frame(n).stack("RGB"), ref.frame(n).stack("RGB"), _inside(out.frame(n)))
              for n in (1005, 1020, 1035)]
    print("full pipeline walker x1.5 inside the subject:", np.round(values, 1))
    assert min(values) >= 30.0


def test_retimed_poses_render_at_their_source_times():
    """Retime at half speed onto output frames 1-9: each output frame shows the box at
    source time 1001 + (k - 1) / 2, textured from the frames nearest that time (no
    timemap needed: the poses carry their times), over the plate frame nearest it."""
    from nodegraph.graph.types import TimeMap
    from nodegraph.nodes.timing import retime_poses
    s = one_box_scene()
    tm = TimeMap(np.arange(1, 10), 1001 + 0.5 * np.arange(9))
    slow = retime_poses(s.poses, tm)
    r = Retexturer(s.plate, s.tracks, slow, rebuild="subject")
    truth = s.truth(slow.values)
    for k in range(9):
        img, info = r.render(k, return_info=True)
        assert abs(info["base"] - slow.times[k]) <= 0.5
        start = info["features"]["box"]["start"]
        assert abs(start - slow.times[k]) <= 0.5        # eq. 7.32: nearest in pose and time
        assert psnr(img.stack("RGB"), truth[k], _inside(img)) > 35


# ----------------------------------------------------------------------------- rough roto

def _pooled_psnr(scene, rows, **kw):
    """PSNR over the pixels the edit touches, one MSE over all ``rows``, and the
    Retexturer (mode and params from ``kw``)."""
    r = Retexturer(scene.plate, scene.tracks, scene.poses, **kw)
    sq = []
    for k in rows:
        out = r.render(k).stack("RGB").astype(np.float64)
        truth = scene.truth.frame(scene.poses.frames[k]).stack("RGB")
        sq.append(((out - truth) ** 2)[scene.touched(k)].ravel())
    return 10 * np.log10(1.0 / np.concatenate(sq).mean()), r


def test_rough_roto_the_matte_moves_the_whole_limb():
    """Issue 15 at 320x180: every walker polygon 1 px inside (or outside) its part, the
    same share of a limb as 3 px at 960x540.  At this size every resampled edge is 3x
    as large a share of the limbs, so the polygon-exact renderer with exact roto itself
    reaches only ~32.6 dB (40 at 960x540): the floors are the issue's margins below
    it (36 and 34 against 40 dB: 4 dB inside, 6 outside), measured in the same run.
    Measured: polygons -1/0/+1 px 20.4/32.6/24.0 dB, matte 30.5/31.9/30.6; with version 5
    (holes along occluders grown, texel alpha): polygons 20.4/32.1/24.1, matte
    31.5/31.9/30.3."""
    from .render_scenes import RoughRotoWalker
    rows = [4, 11]
    got = {}
    for err in (-1.0, 0.0, 1.0):
        scene = RoughRotoWalker(16, W, H, err)
        for mode in ("polygons", "matte"):
            got[err, mode], r = _pooled_psnr(scene, rows, mode=mode)
            if mode == "matte":       # the widths fitted to the matte: the roto's error
                widths = np.array(list(r.fit_roto().values()))
                assert widths.mean() == pytest.approx(-err, abs=0.15)
                assert np.abs(widths + err).max() < 0.75
    print({k: round(v, 1) for k, v in got.items()})
    exact = got[0.0, "polygons"]
    assert got[0.0, "matte"] >= exact - 1.5
    assert got[-1.0, "matte"] >= exact - 4.0
    assert got[1.0, "matte"] >= exact - 6.0
    for err in (-1.0, 1.0):                   # and far above the polygon-exact renderer
        assert got[err, "matte"] >= got[err, "polygons"] + 5.0


@pytest.mark.slow
def test_rough_roto_at_the_issues_size():
    """Issue 15's case: walker 960x540, 40 frames, Exaggerate 1.5, every polygon 3 px
    inside / outside its part: >= 36 / >= 34 dB over the pixels the edit touches;
    exact polygons within 0.5 dB of mode="polygons" (40.0 dB on these rows; the issue
    measured 40.6 over the subject only).  Measured: 37.9 / 35.9, exact 40.0 (40.0);
    version 5: 39.3 / 37.0, exact 42.2 (42.4)."""
    from .render_scenes import RoughRotoWalker
    rows = [1, 9, 17, 25, 33]
    inside, _ = _pooled_psnr(RoughRotoWalker(40, 960, 540, -3.0), rows)
    outside, _ = _pooled_psnr(RoughRotoWalker(40, 960, 540, 3.0), rows)
    exact_scene = RoughRotoWalker(40, 960, 540, 0.0)
    exact, _ = _pooled_psnr(exact_scene, rows)
    polygons, _ = _pooled_psnr(exact_scene, rows, mode="polygons")
    print(f"rough roto 960x540: inside {inside:.1f}, outside {outside:.1f}, exact "
          f"{exact:.1f} (polygons {polygons:.1f}) dB")
    assert inside >= 36.0 and outside >= 34.0
    assert exact >= polygons - 0.5


def test_a_part_s_velocity_field_is_its_points_central_difference():
    from nodegraph.nodes.retexture import part_velocity
    ang = np.radians([0.0, 3.0, 7.0, 12.0])
    A = np.stack([1.1 * np.array([[np.cos(a), -np.sin(a)], [np.sin(a), np.cos(a)]])
                  for a in ang])
    b = np.array([[10.0, 5.0], [14.0, 4.0], [19.0, 2.0], [25.0, -1.0]])
    frames = np.array([1, 2, 3, 5])                 # a missing frame: 2 frames apart
    ref = np.array([3.0, -2.0])
    at = lambda r: A[r] @ ref + b[r]
    M, m = part_velocity(A, b, 1, frames)
    assert np.allclose(M @ at(1) + m, (at(2) - at(0)) / 2)
    M, m = part_velocity(A, b, 3, frames)          # one-sided at the end
    assert np.allclose(M @ at(3) + m, (at(3) - at(2)) / 2)
    A2, b2 = A.copy(), b.copy()
    A2[0] = np.nan                                  # beside an unplaced row
    M, m = part_velocity(A2, b2, 1, frames)
    assert np.allclose(M @ at(1) + m, at(2) - at(1))
    M, m = part_velocity(A2, b2, 0, frames)        # unplaced: no motion known
    assert not M.any() and not m.any()


def test_a_motion_blurred_plate_s_matte_follows_the_blur_with_motion_blur_set():
    """The walker filmed with a half-frame shutter (SyntheticScene motion_blur 0.5):
    every moving edge is a ramp of coverage as wide as it moved with the shutter open.
    The difference key saturates a few hundredths from the background, so most of a
    ramp keys as solid subject, and a limb moved elsewhere carries a rim of the
    background it was blurred over (the real shot's forearms: pale rims of sky across
    the chest).  With Retexture's ``motion_blur`` the closed-form band spans each
    edge's blur (the shutter times its speed across the edge): the matte's mean error
    over the blurred edge pixels, against the true time-averaged coverage, falls from
    0.235 to 0.087 (480x270, frame row 6; 960x540, three rows: 0.282 -> 0.068)."""
    from .render_scenes import RoughRotoWalker
    scene = RoughRotoWalker(12, 480, 270, 0.0, motion_blur=0.5)
    k = 6
    assert scene.edge_pixels(k).sum() > 2000  # the blur: wide ramps round the limbs
    err = {}
    for shutter in (0.0, 0.5):
        r = Retexturer(scene.plate, scene.tracks, scene.poses, motion_blur=shutter)
        got = r.row_matte(k, scene.plate.frame(int(scene.tracks.frames[k])))
        err[shutter] = scene.matte_edge_error(k, got["box"], got["alpha"])
    assert err[0.5] < 0.12 and err[0.0] > 2 * err[0.5]


def test_a_given_matte_is_used_as_it_is():
    """``matte`` names a channel of the plate, or of a separate matte input: the key
    against the clean plate is then not made.  A matte 3 px wider than the box all
    round (as a keyer's soft edge or hair would be) is taken whole: the roto fit grows
    the box by 3 px."""
    from nodegraph.graph.types import Frames
    from nodegraph.nodes.matte import offset_polygon
    from nodegraph.nodes.raster import BBox, coverage_in_box
    s = one_box_scene()
    wide = {int(n): coverage_in_box(offset_polygon(s.tracks.polygons["box"][k], 3.0),
                                    BBox(0, 0, s.w, s.h)) for k, n in enumerate(s.frames)}
    mattes = Frames(s.frames, [("roto", "float")], (0, 0, s.w, s.h),
                    lambda n: Image({"roto": wide[int(n)]}))
    plate = s.plate.derive(lambda n: Image(dict(s.plate.frame(n).pixels, key=wide[int(n)])),
                           channels=list(s.plate.channels) + [("key", "float")])
    for r in (Retexturer(s.plate, s.tracks, s.poses, matte="roto", matte_frames=mattes),
              Retexturer(s.plate, s.tracks, s.poses, matte_frames=mattes),
              Retexturer(plate, s.tracks, s.poses, matte="key")):
        widths = r.fit_roto()
        assert widths["box"] == pytest.approx(3.0, abs=0.2)
        np.testing.assert_allclose(r.render(4).pixels["subject.matte"], wide[1005], atol=1e-6)
    keyed = Retexturer(s.plate, s.tracks, s.poses).fit_roto()     # the key: the box itself
    assert abs(keyed["box"]) < 0.2
    with pytest.raises(ValueError, match="matte channel 'nope'"):
        Retexturer(s.plate, s.tracks, s.poses, matte="nope")


def test_the_node_renders_what_a_direct_call_renders_with_its_unseen_mask():
    """Retexture without a background builds the clean plate as a Retexturer left to
    build its own does, and passes on which pixels no frame showed clear (the key is
    not trusted there): node and direct call agree bit for bit.  The box never moves
    in the plate, so no frame shows what is behind it: the clean plate is inpainted
    there, and the key against the inpainting misses some of the box."""
    from nodegraph.nodes.retexture import Retexture
    n, h, w = 12, 64, 96
    sk = Skeleton([Tree("box")], {"box": FeatureRef(rect(20, 20, 24, 18), 1.0)}, 1001, (w, h))
    vals = np.stack([np.zeros(n), np.zeros(n), np.zeros(n), np.ones(n)], 1)
    s = Scene(h, w, sk, ("box.phi", "box.r", "box.theta", "box.s"), vals)
    poses = s.poses.__class__(s.values + np.array([0.3, 6.0, 0.0, 0.0]), s.labels,
                              s.skeleton, s.frames)

    class Ctx:
        params = Retexture.defaults()

        def error(self, msg):
            return ValueError(msg)

        def cached(self, name, compute):
            return compute()
    node = Retexture().compute(Ctx(), plate=s.plate, tracks=s.tracks, poses=poses)["frames"]
    direct = Retexturer(s.plate, s.tracks, poses)
    bg = direct.background
    assert direct._unseen.sum() >= 24 * 18
    blind = Retexturer(s.plate, s.tracks, poses, Image({c: bg[..., i]
                                                        for i, c in enumerate("RGB")}))
    for k in (0, 6, 11):
        want = direct.render(k)
        got = node.frame(int(s.frames[k]))
        for c in ("R", "G", "B", "subject.matte"):
            np.testing.assert_array_equal(got.pixels[c], want.pixels[c])
        # without the mask (the node before): background keyed as subject and moved
        assert np.abs(blind.render(k).pixels["subject.matte"]
                      - want.pixels["subject.matte"]).max() > 0.5


def test_the_band_an_occluder_hides_in_every_frame_is_grown_not_mean_filled():
    """A near box over a far one, static in every frame, moved 1.5 px right: the far
    box's texels just left of the near box's old edge (its mask grown by
    occlusion_dilate, and the anti-aliased edge pixel) are clean in no frame; they take
    their neighbours' colour across that band, not the mean colour (which is off by
    the texture's amplitude, 0.25: 21.4 dB over the strip; grown, 26.3 dB)."""
    n, h, w = 6, 64, 96
    sk = Skeleton([Tree("far"), Tree("near")], {"far": FeatureRef(rect(10, 10, 60, 40), 1.0),
                  "near": FeatureRef(rect(30, 20, 12, 16), 2.0)}, 1001, (w, h))
    labels = ("far.phi", "far.r", "far.theta", "far.s",
              "near.phi", "near.r", "near.theta", "near.s")
    vals = np.tile([0, 0, 0, 1.0, 0, 0, 0, 1.0], (n, 1))
    s = Scene(h, w, sk, labels, vals)
    moved = vals.copy()
    moved[:, 5] = 1.5
    poses = s.poses.__class__(moved, labels, sk, s.frames)
    truth = s.truth(moved)[2]
    r = Retexturer(s.plate, s.tracks, poses, mode="polygons")
    out, info = r.render(2, return_info=True)
    assert info["features"]["far"]["mean_filled"] == 0.0
    strip = np.zeros((h, w), bool)
    strip[20:36, 29:35] = True
    assert np.abs(out.stack("RGB") - truth)[strip].max() < 0.16
    assert psnr(out.stack("RGB"), truth, strip) > 25.0


def _limb_with_hand_scene(n=8, h=72, w=120, hand=12):
    """A bar (the limb, the only tracked part, 30 px long) sliding right 6 px a frame,
    and, glued to its right end, a "hand" ``hand`` px long and 14 px tall in no
    polygon: the plate shows both, the tracks only the bar.  The truth at any pose
    moves the hand with the bar."""
    bar = rect(20, 30, 30, 10)
    sk = Skeleton([Tree("bar")], {"bar": FeatureRef(bar, 1.0)}, 1001, (w, h))
    vals = np.stack([np.zeros(n), 6.0 * np.arange(n), np.zeros(n), np.ones(n)], 1)
    whole = Skeleton([Tree("bar")], {"bar": FeatureRef(rect(20, 28, 30 + hand, 14), 1.0)},
                     1001, (w, h))
    labels = ("bar.phi", "bar.r", "bar.theta", "bar.s")
    drawn = Scene(h, w, whole, labels, vals)          # bar and hand, one rigid texture
    tracked = Scene(h, w, sk, labels, vals)           # the roto: the bar only
    return drawn, tracked, labels


def _hand_moved_back(hand, runs, old_hand, new_hand):
    """The bar with its hand (``_limb_with_hand_scene(hand=hand)``) moved 20 px back
    at frame 4 (bar x 24-54, the hand right of it), rendered by a Retexturer with each
    of ``runs`` (``{label: params}``, ``reach`` 4): ``{label: (PSNR over old_hand, PSNR
    over new_hand)}`` against the truth at the moved pose, masks given as column
    ranges of rows 31-39 (where the hand was, where it goes)."""
    drawn, tracked, labels = _limb_with_hand_scene(hand=hand)
    moved = drawn.values.copy()
    moved[:, 1] -= 20.0
    poses = tracked.poses.__class__(moved, labels, tracked.skeleton, tracked.frames)
    truth = drawn.truth(moved)[4]
    masks = []
    for x0, x1 in (old_hand, new_hand):
        m = np.zeros(truth.shape[:2], bool)
        m[31:39, x0:x1] = True
        masks.append(m)
    got = {}
    for label, params in runs.items():
        out = Retexturer(drawn.plate, tracked.tracks, poses, reach=4.0, **params).render(4)
        got[label] = tuple(round(psnr(out.stack("RGB"), truth, m), 1) for m in masks)
    print(got)
    return got


def test_a_hand_outside_every_polygon_moves_with_its_limb():
    """The hand (12 px beyond the bar's polygon, past ``reach``) is the subject because
    its matte is connected to the bar's (``attached``): moved 20 px back with the bar,
    it goes with it, and where it was shows the background; with ``attached=0`` (and
    no share of the bar's length, ``attached_share=0``) it is left behind there, and the
    moved bar has no hand."""
    got = _hand_moved_back(12, {"on": dict(attached=24.0, attached_share=0.0),
                                "off": dict(attached=0.0, attached_share=0.0)},
                           (76, 84), (56, 64))      # the plate's hand x 74-86, moved 54-66
    assert min(got["on"]) > 35.0
    assert max(got["off"]) < 25.0


def test_a_hand_longer_than_attached_moves_with_the_limb_at_its_chains_end():
    """A hand 20 px long beyond the bar, past ``reach`` (4) + ``attached`` (8): the bar
    is the end of its chain (no child), so a share of its length (``attached_share``
    0.75 of its 31.6 px diameter) is the hand's allowance, and the whole hand moves
    with the bar (the jumping jacks' hands reach 40 px beyond forearms drawn to the
    wrist).  With ``attached_share=0`` the matte is cut at 12 px:
    the hand's far part is left behind where it was, and the moved hand lacks it."""
    drawn, tracked, _ = _limb_with_hand_scene(hand=20)
    for share in (0.75, 0.0):
        r = Retexturer(drawn.plate, tracked.tracks, tracked.poses, attached=8.0, reach=4.0,
                       attached_share=share)
        assert r.attach["bar"] == pytest.approx(max(8.0, share * np.hypot(30, 10)), abs=0.01)
    # the hand's far part: x 88-92 of the plate's (hand x 74-94, cut at 86), moved 68-72
    got = _hand_moved_back(20, {0.75: dict(attached=8.0, attached_share=0.75),
                                0.0: dict(attached=8.0, attached_share=0.0)},
                           (88, 92), (68, 72))
    assert min(got[0.75]) > 35.0
    assert got[0.0][0] < 30.0 and got[0.0][1] < 25.0


def test_the_longer_allowance_is_taken_only_where_the_matte_reaches_the_cut():
    """A chain end's matte is cut at ``attached`` first and made again with its longer
    allowance only where solid matte reaches that cut (a hand sticking out): a 6 px
    hand stays within reach + attached and the row's matte keeps the small box; a
    20 px one makes the bar's allowance its share of its length."""
    got = {}
    for hand in (6, 20):
        drawn, tracked, labels = _limb_with_hand_scene(hand=hand)
        r = Retexturer(drawn.plate, tracked.tracks, tracked.poses, attached=8.0, reach=4.0)
        m = r.row_matte(4, drawn.plate.frame(int(r.source_frames[4])))
        got[hand] = (m["attach"]["bar"], m["box"].shape)
    assert got[6][0] == 8.0
    assert got[20][0] == pytest.approx(0.75 * np.hypot(30, 10), abs=0.01)
    assert got[6][1][1] < got[20][1][1]


def test_attach_allowances_give_a_share_of_its_length_to_a_chains_end_only():
    """A parent (it has a child at its end) keeps ``attached``; its child, the chain's
    free end, gets the larger of ``attached`` and ``share`` x its length (the median
    diameter of its polygons over the frames it is placed; frames not placed skipped)."""
    parent = np.array([rect(0, 0, 40, 10)] * 3, float)
    child = np.array([rect(40, 0, 30, 8)] * 3, float)
    child[1] = np.nan                                  # not placed in one frame
    joints = [("upper", "fore", np.array([40.0, 5.0]))]
    got = attach_allowances({"upper": parent, "fore": child}, joints, 10.0, 0.75)
    assert got["upper"] == 10.0
    assert got["fore"] == pytest.approx(0.75 * np.hypot(30, 8))
    assert attach_allowances({"upper": parent, "fore": child}, joints, 30.0, 0.75)["fore"] \
        == 30.0
    assert attach_allowances({"fore": np.full((2, 4, 2), np.nan)}, [], 10.0, 0.75)["fore"] \
        == 10.0


def test_roto_wider_than_the_part_on_one_side_leaves_the_background_it_took_in():
    """The box's roto takes in 6 px of background on its right only (uneven: the fitted
    width, one number per part, cannot undo it).  Each texel carries the source
    matte's share of the polygon (its alpha), so the moved box does not drag that
    strip of background along; mode="polygons" does (and so did mode="matte" when its
    layers took the whole polygon)."""
    n, h, w = 8, 64, 110
    labels = ("box.phi", "box.r", "box.theta", "box.s")
    vals = np.stack([np.zeros(n), 6.0 * np.arange(n), np.zeros(n), np.ones(n)], 1)
    drawn = Scene(h, w, Skeleton([Tree("box")], {"box": FeatureRef(rect(20, 20, 20, 16), 1.0)},
                                 1001, (w, h)), labels, vals)
    wide = Scene(h, w, Skeleton([Tree("box")], {"box": FeatureRef(rect(20, 20, 26, 16), 1.0)},
                                1001, (w, h)), labels, vals)
    moved = vals.copy()
    moved[:, 1] -= 16.0
    poses = wide.poses.__class__(moved, labels, wide.skeleton, wide.frames)
    truth = drawn.truth(moved)[4]                 # box at x 28-48 (was 44-64)
    strip = np.zeros((h, w), bool)                # right of the moved box: background
    strip[22:34, 49:54] = True
    box = np.zeros((h, w), bool)
    box[22:34, 30:46] = True
    got = {m: Retexturer(drawn.plate, wide.tracks, poses, mode=m).render(4).stack("RGB")
           for m in ("matte", "polygons")}
    print({m: (round(psnr(g, truth, strip), 1), round(psnr(g, truth, box), 1))
           for m, g in got.items()})
    assert psnr(got["matte"], truth, strip) > 35.0 and psnr(got["matte"], truth, box) > 35.0
    # (the background here is smooth, so the dragged strip is only a little off:
    # measured 39.1 dB there against 47.3)
    assert psnr(got["matte"], truth, strip) > psnr(got["polygons"], truth, strip) + 5.0


def test_a_neck_no_frame_sees_behind_moves_with_head_and_torso():
    """A torso and a head, tracked, and a neck between them in no polygon; the subject
    never moves in the plate, so nothing behind the neck is ever seen (the clean plate
    is inpainted there) and the key against it is not trusted alone.  In the gap of a
    joint (within reach of both parts) the key's subject is kept: with the head raised
    5 px the neck is still the subject, the neck's own colour, not the inpainting
    (with the roto alone it was matte 0 there, and the inpainting showed)."""
    n, h, w = 8, 72, 96
    labels = ("torso.phi", "torso.r", "torso.theta", "torso.s",
              "head.phi", "head.r", "head.theta", "head.s")
    feats = {"torso": FeatureRef(rect(30, 34, 30, 26), 1.0),
             "head": FeatureRef(rect(35, 10, 20, 16), 1.0)}
    drawn = Scene(h, w, Skeleton([Tree("torso"), Tree("head"), Tree("neck")],
                                 dict(feats, neck=FeatureRef(rect(40, 24, 10, 12), 0.5)),
                                 1001, (w, h)),
                  labels + ("neck.phi", "neck.r", "neck.theta", "neck.s"),
                  np.tile([0, 0, 0, 1.0] * 3, (n, 1)))
    vals = np.tile([0, 0, 0, 1.0] * 2, (n, 1))
    tracked = Scene(h, w, Skeleton([Tree("torso"), Tree("head")], feats, 1001, (w, h)),
                    labels, vals)
    moved = vals.copy()
    moved[:, 4], moved[:, 5] = -np.pi / 2, 5.0          # the head 5 px up
    r = Retexturer(drawn.plate, tracked.tracks,
                   tracked.poses.__class__(moved, labels, tracked.skeleton, tracked.frames))
    out = r.render(3)
    neck = (slice(28, 34), slice(42, 48))               # its lower part, by the torso
    r.background                 # builds the clean plate and its never-seen mask
    assert r._unseen[neck].all()
    assert out.pixels["subject.matte"][neck].min() >= 0.75
    plate = drawn.plate.frame(1004).stack("RGB")
    assert np.abs(out.stack("RGB") - plate)[neck].max() < 0.12
    assert np.abs(r.background - plate).max(-1)[neck].min() > 0.15   # not the inpainting


def test_a_neck_stretches_with_a_head_turned_far_between_arms_raised():
    """A torso with a head and two arms jointed to it, a neck between head and torso in
    no polygon, and nothing behind the neck ever seen (the subject never moves in the
    plate).  The edit turns the head 57 degrees about the neck and raises both arms:
    the neck's pixels (nearer the arms' polygons than the torso's) moved, in the backward
    blend, partly with the arms, and their source points fell outside the subject (the
    old region of the neck showed the inpainting: mean matte 0.84 over the neck's
    columns, as it still is without ``stretch_joints``); forward skinning's weights
    where the pixel came from, inverted, stretch the neck between head and torso
    (0.96)."""
    from nodegraph.graph.types import Joint, Poses
    from nodegraph.nodes.raster import BBox, coverage_in_box
    n, h, w = 8, 80, 120
    feats = {"torso": FeatureRef(rect(40, 34, 40, 34), 1.0),
             "head": FeatureRef(rect(50, 10, 20, 16), 1.0),
             "arm_l": FeatureRef(rect(20, 26, 24, 8), 2.0),
             "arm_r": FeatureRef(rect(76, 26, 24, 8), 2.0)}
    joints = (Joint("torso", "head", np.array([60.0, 30.0])),
              Joint("torso", "arm_l", np.array([44.0, 30.0])),
              Joint("torso", "arm_r", np.array([76.0, 30.0])))
    labels = ("torso.phi", "torso.r", "torso.theta", "torso.s", "head.theta",
              "arm_l.theta", "arm_r.theta")
    sk = Skeleton([Tree("torso", joints)], feats, 1001, (w, h))
    drawn = Scene(h, w, Skeleton([Tree("torso", joints), Tree("neck")],
                                 dict(feats, neck=FeatureRef(rect(54, 25, 12, 10), 0.5)),
                                 1001, (w, h)),
                  labels + ("neck.phi", "neck.r", "neck.theta", "neck.s"),
                  np.tile([0, 0, 0, 1.0, 0, 0, 0, 0, 0, 0, 1.0], (n, 1)))
    vals = np.tile([0, 0, 0, 1.0, 0, 0, 0], (n, 1))
    tracked = Scene(h, w, sk, labels, vals)
    moved = vals.copy()
    moved[:, 4], moved[:, 5], moved[:, 6] = 1.0, 0.9, -0.9
    poses = Poses(moved, labels, sk, tracked.frames)
    plain = Retexturer(drawn.plate, tracked.tracks, poses).render(3)
    r = Retexturer(drawn.plate, tracked.tracks, poses, stretch_joints=True)
    out = r.render(3)
    neck = np.zeros((h, w), bool)
    neck[22:34, 54:66] = True                           # the neck's columns, above the torso
    for f in feats:
        neck &= coverage_in_box(r.edited_polygon(f, 3), BBox(0, 0, w, h)) < 0.01
    assert neck.sum() > 50 and r._unseen[neck].all()
    assert plain.pixels["subject.matte"][neck].mean() < 0.9
    assert out.pixels["subject.matte"][neck].mean() > 0.93


def _arm_with_hand_scene(n=9, h=80, w=120):
    """A static torso and an arm hinged on it at (70, 40), turning 0.06 rad a frame,
    with a "hand" 12 px beyond the arm's polygon (drawn with the arm, in no polygon)."""
    from nodegraph.graph.types import Joint
    joints = (Joint("torso", "arm", np.array([70.0, 40.0])),)
    labels = ("torso.phi", "torso.r", "torso.theta", "torso.s", "arm.theta")
    vals = np.stack([np.zeros(n), np.zeros(n), np.zeros(n), np.ones(n),
                     0.06 * np.arange(n)], 1)

    def scene(arm):
        feats = {"torso": FeatureRef(rect(50, 20, 20, 40), 1.0), "arm": FeatureRef(arm, 2.0)}
        return Scene(h, w, Skeleton([Tree("torso", joints)], feats, 1001, (w, h)), labels, vals)
    return scene(rect(70, 34, 36, 12)), scene(rect(70, 36, 24, 8)), labels


def test_a_part_lost_in_its_frame_is_held_on_its_parent_and_its_hand_goes_with_it():
    """The arm's track is lost at rows 3-5 (null), the torso's is not.  Its place there
    is its motion relative to the torso, interpolated between rows 2 and 6: exact here,
    where it turns steadily.  Turned 0.35 rad further, the arm's hand, outside every
    polygon, goes with it at row 4 and the background shows where it was; without the
    held place the row had no arm to move the hand with, and it stayed behind (the real
    shot's floating hands)."""
    from nodegraph.graph.types import Poses, Tracks
    from nodegraph.nodes.retexture import hold_lost_on_parents, source_transforms
    drawn, tracked, labels = _arm_with_hand_scene()
    polys = {f: np.array(p) for f, p in tracked.tracks.polygons.items()}
    polys["arm"][3:6] = np.nan
    tracks = Tracks(tracked.frames, (tracked.w, tracked.h), polys, tracked.tracks.layers)
    exact = source_transforms(tracked.skeleton, tracked.tracks)
    src, placed = hold_lost_on_parents(source_transforms(tracked.skeleton, tracks),
                                       {"arm": ("torso", (70.0, 40.0))},
                                       ["torso", "arm"])
    assert placed["arm"].all() and not src["arm"][2][3:6].any()
    np.testing.assert_allclose(src["arm"][0], exact["arm"][0], atol=1e-9)
    np.testing.assert_allclose(src["arm"][1], exact["arm"][1], atol=1e-7)
    moved = drawn.values.copy()
    moved[:, 4] += 0.35
    poses = Poses(moved, labels, tracked.skeleton, tracked.frames)
    truth = drawn.truth(moved)[4]
    # (the clean plate given: the hand sweeps its pixels in most frames, and a median
    # of them would be a ghost of it)
    clean = background(drawn.h, drawn.w)
    clean = Image({c: clean[..., i] for i, c in enumerate("RGB")})
    out = Retexturer(drawn.plate, tracks, poses, clean, attached=24.0, reach=4.0).render(4)
    out = out.stack("RGB")

    def hand_at(theta):                    # the hand's middle, 6 px square, at a turn
        c, s = np.cos(theta), np.sin(theta)
        x, y = 70 + 30 * c, 40 + 30 * s
        m = np.zeros(truth.shape[:2], bool)
        m[int(y) - 3:int(y) + 3, int(x) - 3:int(x) + 3] = True
        return m
    old, new = hand_at(0.24), hand_at(0.59)
    print(round(psnr(out, truth, old), 1), round(psnr(out, truth, new), 1))
    assert psnr(out, truth, old) > 35.0 and psnr(out, truth, new) > 35.0
