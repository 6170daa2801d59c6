"""The subject matte and skinning weights of Retexture's mode="matte" (nodegraph/nodes/matte.py)."""

import numpy as np
import pytest

from nodegraph.nodes.matte import (MAX_BLUR_BAND, blended_source_points, corner_coefficient,
                                   difference_matte, display_referred, inverse_skinning,
                                   joint_skinning_weights, motion_blur_band_map, offset_for_area,
                                   offset_polygon, polygon_distance, projection_matte,
                                   rim_beyond_polygons, rim_continued_inside, rim_widths,
                                   skinning_weights)
from nodegraph.nodes.raster import BBox, coverage_in_box
from nodegraph.nodes.retexture import remap_points

from .render_scenes import rect


def test_offset_polygon_moves_every_edge_and_keeps_the_vertices():
    sq = rect(10, 10, 20, 20)
    np.testing.assert_allclose(offset_polygon(sq, 2.0), rect(8, 8, 24, 24))
    np.testing.assert_allclose(offset_polygon(sq[::-1], -3.0), rect(13, 13, 14, 14)[::-1])
    assert offset_polygon(sq, 0.0) is not sq and len(offset_polygon(sq, 1.0)) == 4


def test_polygon_distance_is_zero_inside_and_euclidean_outside():
    box = BBox(0, 0, 40, 30)
    d = polygon_distance(rect(10, 10, 10, 10), box)
    assert d[15, 15] == 0.0 and d[12, 19] == 0.0
    assert d[15, 24] == pytest.approx(4.5)            # centre 24.5, nearest inside 19.5
    assert d[5, 5] == pytest.approx(np.hypot(5, 5) - 0.5, rel=0.02)   # the 5x5 mask


def test_skinning_weights_depth_inside_softmax_outside_zero_beyond_reach():
    # two parts side by side, 2 px apart, the first nearest the camera
    box = BBox(0, 0, 60, 20)
    d = np.stack([polygon_distance(rect(5, 5, 20, 10), box),
                  polygon_distance(rect(27, 5, 20, 10), box)])
    w = skinning_weights(d, claim=0.0, blend=2.0, reach=6.0)
    np.testing.assert_allclose(w.sum(0)[d.min(0) <= 6.0], 1.0, atol=1e-6)
    assert (w[:, d.min(0) > 6.0] == 0).all()               # far from both: not the subject
    assert w[0, 10, 10] == 1.0 and w[1, 10, 35] == 1.0      # inside: wholly its own
    # the gap between them, x 25-27: columns 25 and 26 mirror each other
    assert w[0, 10, 25] == pytest.approx(w[1, 10, 26])
    assert 0.2 < w[0, 10, 26] < 0.5 < w[0, 10, 25] < 0.8   # smooth, not a step
    # overlapping: the nearer part wins wholly; claim extends its ownership
    d2 = np.stack([polygon_distance(rect(5, 5, 20, 10), box),
                   polygon_distance(rect(15, 5, 30, 10), box)])
    w2 = skinning_weights(d2, claim=2.0, blend=2.0, reach=6.0)
    assert w2[0, 10, 20] == 1.0 and w2[0, 10, 26] == 1.0 and w2[1, 10, 28] == 1.0


def blended_source_map(weights, M, m, box: BBox):
    """:func:`blended_source_points` of every pixel centre of ``box``, in cv2's pixel
    convention (centres at integers), as cv2.remap would take it."""
    h, w = box.shape
    x = (np.arange(w, dtype=np.float64) + box.x0 + 0.5)[None, :]
    y = (np.arange(h, dtype=np.float64) + box.y0 + 0.5)[:, None]
    sx, sy = blended_source_points(weights, M, m, np.broadcast_to(x, (h, w)),
                                   np.broadcast_to(y, (h, w)))
    return sx - 0.5, sy - 0.5


def test_blended_source_points_average_the_parts_maps():
    box = BBox(3, 4, 11, 10)                       # 8 x 6 pixels
    I = np.eye(2)
    w = np.zeros((2, 6, 8), np.float32)
    w[0, :, :4] = 1.0
    w[1, :, 4:] = 0.5
    w[0, :, 4:] = 0.5
    mx, my = blended_source_map(w, [I, I], [np.array([10.0, 0.0]), np.array([0.0, 4.0])], box)
    x = np.arange(8) + 3.0                         # cv2 convention: centres at integers
    np.testing.assert_allclose(mx[0, :4], x[:4] + 10.0)
    np.testing.assert_allclose(mx[0, 4:], x[4:] + 5.0)
    np.testing.assert_allclose(my[2, 4:], 4.0 + 2 + 2.0)
    none = np.zeros_like(w)                        # no weight: the pixel maps to itself
    mx, my = blended_source_map(none, [I, I], [np.ones(2), np.ones(2)], box)
    np.testing.assert_allclose(mx[0], x)


def test_projection_matte_recovers_anti_aliased_coverage():
    box = BBox(0, 0, 48, 40)
    poly = np.array([[8.3, 6.7], [39.6, 11.2], [30.1, 33.8], [11.4, 29.5]])
    cov = coverage_in_box(poly, box)
    rng = np.random.default_rng(0)
    B = rng.uniform(0.2, 0.3, (40, 48, 3)).astype(np.float32)    # a textured background
    F = np.array([0.8, 0.4, 0.1], np.float32)
    P = cov[..., None] * F + (1 - cov[..., None]) * B
    a = projection_matte(P, B, cov >= 0.5, radius=1)
    edge = (cov > 0) & (cov < 1)
    assert np.abs(a - cov)[edge].mean() < 0.01
    assert np.abs(a - cov).max() < 0.05


def test_a_motion_blurred_edge_is_solved_over_a_band_as_wide_as_the_blur():
    # a skin-coloured part moved 8 px to the right with the shutter open, over a
    # textured sky: its right edge is a ramp of coverage 8 px wide (the time average),
    # and the difference key saturates a few hundredths from the sky, so most of the
    # ramp keys as solid subject
    h, w, blur = 24, 64, 8.0
    x = np.arange(w) + 0.5
    cov = np.clip((40.0 - x) / blur + 0.5, 0.0, 1.0)[None, :].repeat(h, 0).astype(np.float32)
    rng = np.random.default_rng(3)
    B = (np.array([0.75, 0.8, 0.9]) + rng.uniform(-0.02, 0.02, (h, w, 3))).astype(np.float32)
    F = np.array([0.55, 0.35, 0.25], np.float32)
    P = cov[..., None] * F + (1 - cov[..., None]) * B
    hard = difference_matte(P, B) >= 0.5
    ramp = (cov > 0) & (cov < 1)
    assert (hard & ramp & (cov < 0.5)).sum() >= ramp.sum() / 4   # the key's rim of sky
    one = projection_matte(P, B, hard, 1)
    wide = projection_matte(P, B, hard, np.full((h, w), int(blur), np.float32))
    err_one, err_wide = np.abs(one - cov)[ramp].mean(), np.abs(wide - cov)[ramp].mean()
    assert err_wide < 0.02 < 0.1 < err_one
    # a band of the same width everywhere as the scalar gives the scalar's matte
    # (to the disk's discretisation), where the band is 1 px
    same = projection_matte(P, B, hard, np.ones((h, w), np.float32))
    assert np.abs(same - one).max() < 1e-6


def test_the_blur_band_is_the_shutter_times_the_speed_across_the_edge():
    # a 20 x 12 px box moving 10 px per frame along x: blurred across its left and
    # right sides (the band 0.5 * 10 = 5 px there), sharp along its top and bottom
    hard = np.zeros((40, 60), bool)
    hard[14:26, 20:40] = True
    v = np.zeros((40, 60, 2), np.float32)
    v[..., 0] = 10.0
    band = motion_blur_band_map(hard, v, 0.5, least=1, most=MAX_BLUR_BAND)
    assert (band[18:22, 18:22] == 5).all() and (band[18:22, 38:42] == 5).all()
    assert (band[12:16, 26:34] == 1).all() and (band[24:28, 26:34] == 1).all()
    assert motion_blur_band_map(hard, v * 10, 1.0, 1, most=7).max() == 7
    assert (motion_blur_band_map(hard, v, 0.0, 2) == 2).all()


def test_the_difference_key_works_on_display_referred_values():
    """Black shorts against a dark tree (linear 0.01 against 0.03, as on the real shot)
    differ by 0.1 encoded: subject (the key on linear values took them for
    background), as mid-tones 0.06 apart in linear light are.  Grain of 1.5 8-bit steps over any tone stays background, and an HDR
    highlight still differs from a brighter one."""
    dark = difference_matte(np.full((1, 1, 3), 0.01), np.full((1, 1, 3), 0.03))
    mid = difference_matte(np.full((1, 1, 3), 0.20), np.full((1, 1, 3), 0.26))
    assert dark[0, 0] > 0.99 and mid[0, 0] >= 0.5
    rng = np.random.default_rng(1)
    for tone in (0.003, 0.02, 0.2, 0.8):
        clean = np.full((32, 32, 3), tone, np.float32)
        enc = display_referred(clean) + rng.normal(0, 1.5 / 255, clean.shape)
        plate = np.where(enc <= 0.04045, enc / 12.92, ((enc + 0.055) / 1.055) ** 2.4)
        assert (difference_matte(plate, clean) == 0).mean() > 0.99, tone
    assert difference_matte(np.full((1, 1, 3), 4.0), np.full((1, 1, 3), 2.0))[0, 0] == 1.0


@pytest.mark.parametrize("error", [2.0, -2.0])
def test_rim_widths_measure_how_far_the_roto_is_off(error):
    box = BBox(0, 0, 80, 60)
    true = np.array([[15.0, 12.0], [62.0, 15.0], [58.0, 47.0], [20.0, 44.0]])
    alpha = coverage_in_box(true, box)
    roto = offset_polygon(true, -error)            # drawn `error` px inside (or outside)
    cover = coverage_in_box(roto, box)
    d = polygon_distance(roto, box)[None]
    perimeter = np.linalg.norm(np.roll(roto, -1, 0) - roto, axis=1).sum()
    area, outline = rim_widths(alpha, cover, d, [perimeter], reach=8.0)
    assert corner_coefficient(rect(0, 0, 5, 3)) == pytest.approx(4.0)
    width = offset_for_area(area[0] / outline[0], perimeter, corner_coefficient(roto))
    assert width == pytest.approx(error, abs=0.1)


def test_joint_weights_stretch_the_gap_and_keep_each_part_rigid():
    """joint_skinning_weights: inside a polygon a pixel is its part's alone; in the gap
    between two jointed parts the share moves from one to the other (half way: half);
    a pixel nearest a part shares with that part's joint nearest it only."""
    box = BBox(0, 0, 40, 60)
    polys = [rect(10, 0, 20, 20), rect(10, 30, 20, 30), rect(0, 22, 8, 6)]   # head, torso, arm
    d = np.stack([polygon_distance(p, box) for p in polys])
    ys, xs = np.mgrid[0:60, 0:40] + 0.5
    pivots = [(20.0, 25.0), (8.0, 32.0)]                 # neck (head-torso), shoulder (arm-torso)
    pd = np.stack([np.hypot(xs - x, ys - y) for x, y in pivots])
    w = joint_skinning_weights(d, [(1, 0), (1, 2)], pd, blend=3.0)
    assert np.allclose(w.sum(0), 1.0)
    assert w[0, 5, 20] == 1.0 and w[1, 45, 20] == 1.0 and w[2, 25, 4] == 1.0
    column = w[0, 20:30, 20]                             # head's share down the neck
    assert np.all(np.diff(column) <= 1e-6) and column[0] > 0.9 and column[-1] < 0.1
    assert (w[0, 24, 20] + w[0, 25, 20]) / 2 == pytest.approx(0.5, abs=0.02)   # y = 25
    # beside the neck, nearer the arm's polygon than the head's: arm and torso (its
    # joint), never the head it is not jointed to
    assert d[2, 24, 11] < d[0, 24, 11] and w[0, 24, 11] == 0.0
    assert w[2, 24, 11] + w[1, 24, 11] == pytest.approx(1.0)


def test_inverse_skinning_stretches_a_gap_far_without_a_tear():
    """A child part moved 30 px away from its parent with a 6 px ramp of weights between
    them: forward skinning stretches the ramp five times.  Every output point across
    the stretched gap finds its source point (the forward map of it lands back within
    0.2 px; Retexture takes 0.5), the source points run monotonically through the ramp
    (no fold, no tear), and points on either part map rigidly with it.  (The plain
    fixed-point iteration diverges here: the displacement's slope is 5.)"""
    h, w = 100, 8
    yy = np.mgrid[0:h, 0:w][0].astype(np.float32) + 0.5
    child = np.clip((60.0 - yy) / 6.0, 0.0, 1.0)          # 1 above y=54, 0 below y=60
    weights = np.stack([child, 1.0 - child], -1).astype(np.float32)
    forward = [(np.eye(2), np.array([0.0, -30.0])), (np.eye(2), np.zeros(2))]

    def weights_at(px, py):
        return remap_points(weights, px - 0.5, py - 0.5).T

    oy = np.arange(12.0, 66.0, 0.5)                       # from the moved child down to the parent
    ox = np.full_like(oy, 4.0)
    sx, sy, residual = inverse_skinning(weights_at, forward, ox, oy, ox, oy)
    assert residual.max() < 0.2
    assert np.all(np.diff(sy) > 0)
    assert np.allclose(sy[oy <= 23.0], oy[oy <= 23.0] + 30.0, atol=0.05)
    assert np.allclose(sy[oy >= 60.5], oy[oy >= 60.5], atol=0.05)
    gap = (oy > 30.0) & (oy < 54.0)                       # the stretched ramp
    assert np.all((sy[gap] > 54.0) & (sy[gap] < 60.0))


def test_the_rim_continued_inside_leaves_no_seam_where_a_polygon_edge_moves_in_the_subject():
    """A subject drawn 3 px beyond its polygon on every side, the polygon moved rigidly
    by a fraction of a pixel: the output's layer coverage c' plus what the rim gives
    the rest, sampled bilinearly where the move takes each pixel from, must be the
    whole subject along the polygon's edge.  The rim beyond the polygons alone (0
    inside, and 0 where a pixel is so nearly covered that a - c is under the floor)
    leaves a dotted seam there: background through up to an eighth of a pixel."""
    h, w = 40, 64
    full = BBox(0, 0, w, h)
    subject = coverage_in_box(rect(10, 8, 40, 24), full)
    poly = rect(13.3, 11.3, 34, 18)
    cover = coverage_in_box(poly, full)
    ys, xs = np.mgrid[0:h, 0:w]
    worst = {}
    beyond = rim_beyond_polygons(subject, cover)
    for name, rim in (("beyond", beyond), ("continued", rim_continued_inside(beyond, cover))):
        least = 1.0
        for dx, dy in ((0.25, 0.0), (0.5, 0.3), (-0.4, 0.15), (0.1, -0.45)):
            moved = coverage_in_box(poly + [dx, dy], full)
            r = remap_points(rim, (xs - dx).ravel(), (ys - dy).ravel()).reshape(h, w)
            total = moved + (1.0 - moved) * r
            # the polygon's edge and a pixel either side of it, all inside the subject
            edge = (coverage_in_box(rect(12.3 + dx, 10.3 + dy, 36, 20), full) >= 1.0) & \
                (coverage_in_box(rect(14.3 + dx, 12.3 + dy, 32, 16), full) <= 0.0)
            least = min(least, float(total[edge].min()))
        worst[name] = least
    assert worst["beyond"] < 0.9
    assert worst["continued"] > 0.999
    # and a polygon drawn on the subject's outline has no rim to continue
    exact = coverage_in_box(rect(10, 8, 40, 24), full)
    assert rim_continued_inside(rim_beyond_polygons(subject, exact), exact).max() == 0.0
