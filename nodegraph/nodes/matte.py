"""The subject matte and the parts' skinning weights of Retexture's ``mode="matte"``.

A compositor does not trust roto to the pixel: the subject is separated from its
background by a matte (here: the plate against the clean plate, refined to the image's
edges by a guided filter), and every matte pixel is carried by the parts near it with
smooth weights, as linear blend skinning carries a mesh's vertices with its bones; what
the matte attaches to the subject beyond its roto (hands, feet, hair) goes along.  The
functions here are plain numpy/cv2 on one crop; :class:`.retexture.Retexturer` uses them.

Everything is elementwise numpy or cv2 per-pixel filtering (distance transforms, box
filters, remap): no BLAS products over pixel arrays, so results do not depend on library
thread counts.
"""

from __future__ import annotations

import cv2
import numpy as np

from .raster import BBox, coverage_in_box


# ----------------------------------------------------------------------------- polygons


def offset_polygon(polygon, distance: float, miter_limit: float = 5.0) -> np.ndarray:
    """``polygon`` (V, 2) with every edge moved ``distance`` pixels outwards (negative:
    inwards), the same vertices: each moves along its corner's bisector by the miter
    length ``distance / cos(half the turn)``, capped at ``miter_limit * |distance|`` so a
    sharp corner does not shoot off.  Either vertex order.  A rough roto of a part: the
    shape drawn a little inside (or outside) its true outline."""
    p = np.asarray(polygon, dtype=np.float64)
    d = float(distance)
    if d == 0.0 or len(p) < 3:
        return p.copy()
    area2 = np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1])
    edge = np.roll(p, -1, axis=0) - p                               # edge i: v_i -> v_i+1
    length = np.maximum(np.linalg.norm(edge, axis=1, keepdims=True), 1e-12)
    # outward normal: the edge turned towards the outside for this winding
    normal = np.stack([edge[:, 1], -edge[:, 0]], -1) / length * np.sign(area2)
    prev = np.roll(normal, 1, axis=0)                               # edge i-1 ends at v_i
    bis = prev + normal
    cos_half2 = np.maximum(0.5 * (1.0 + np.sum(prev * normal, axis=1, keepdims=True)), 1e-12)
    # miter: along the bisector, far enough that both edges move by d
    shift = bis / (2.0 * cos_half2)
    n = np.linalg.norm(shift, axis=1, keepdims=True)
    # (n is 0 where a vertex repeats: np.where evaluates both sides, and 0/0 warned)
    shift = np.where(n > miter_limit, shift / np.maximum(n, 1e-12) * miter_limit, shift)
    return p + d * shift


def polygon_distance(polygon, box: BBox, inside: np.ndarray | None = None) -> np.ndarray:
    """Distance in pixels from every pixel centre of ``box`` to ``polygon``: 0 inside
    (at least half the pixel covered), outside the distance to the nearest inside pixel
    centre less half a pixel (about the distance to the outline).  float32
    ``box.shape``; cv2.distanceTransform with the 5x5 mask (within 2% of Euclidean; the
    precise mask's float results change with cv2's thread count, this one's do not).
    ``inside`` may be given (uint8 0/1)."""
    if inside is None:
        inside = (coverage_in_box(polygon, box) >= 0.5).astype(np.uint8)
    if not inside.any():
        return np.full(box.shape, np.inf, np.float32)
    d = cv2.distanceTransform((inside == 0).astype(np.uint8), cv2.DIST_L2,
                              cv2.DIST_MASK_5)
    return np.maximum(d - 0.5, 0.0).astype(np.float32)


# ----------------------------------------------------------------------------- weights


def skinning_weights(distances, claim: float = 0.0, blend: float = 3.0,
                     reach: float = 8.0) -> np.ndarray:
    """Per-part weights (P, h, w) float32 from each part's distance map (P, h, w),
    parts listed nearest the camera first; they sum to 1 within ``reach`` of some part
    and are 0 beyond it (a pixel far from every part is not the subject).

    Two stages.  Depth: a part owns, wholly, the pixels within ``claim`` px of its
    polygon that no nearer part owns (front to back, so where parts overlap the nearer
    wins, as the layers composite).  Joints: what no part owns (outside every polygon:
    the rims rough roto leaves, the gap around a bending knee, hair, clothing) is shared
    among all parts by a softmax of their distances, ``w_j ~ exp(-d_j / blend)``: a
    pixel half way between thigh and shin moves half with each, the weight changing
    smoothly across the joint, as in linear blend skinning's bone weights.  ``blend``
    0 gives each such pixel wholly to its nearest part.
    """
    d = np.asarray(distances, dtype=np.float32)
    P = d.shape[0]
    w = np.zeros(d.shape, np.float32)
    if P == 0:
        return w
    free = np.ones(d.shape[1:], np.float32)
    for j in range(P):
        own = (d[j] <= claim).astype(np.float32) * free
        w[j] = own
        free -= own
    dmin = d.min(axis=0)
    near = dmin <= reach
    if blend > 0:
        with np.errstate(invalid="ignore"):
            gap = d - dmin[None]
        # beyond 60 blends a part's weight is 0 in float32 anyway; inf - inf (no part
        # near) would be NaN
        gap = np.where(np.isfinite(gap), np.minimum(gap, 60.0 * blend), 60.0 * blend)
        e = np.exp(-gap / np.float32(blend))
    else:
        e = (d == dmin[None]).astype(np.float32)
    e /= e.sum(axis=0, keepdims=True)
    w += (free * near)[None] * e
    w *= near[None]
    return w


def blended_source_points(weights, M, m, x, y):
    """Backward linear blend skinning: the source point of output points ``(x, y)``
    (pixel coordinates, any matching shape), ``y(p) = sum_j w_j(p) (M_j p + m_j)``.

    ``weights`` (P, ...) are the output-frame weights (:func:`skinning_weights` of the
    edited polygons, normalised here over the parts given), ``M`` (P, 2, 2), ``m``
    (P, 2) each part's map from the output frame to the source frame
    (:func:`.retexture.texel_map`).  A point no part weighs maps to itself.  Elementwise
    sums, one part at a time (no matmul over pixels, so no thread-count dependence).
    Returns ``(sx, sy)`` float64.
    """
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    shape = np.broadcast(x, y).shape
    sx = np.zeros(shape, np.float64)
    sy = np.zeros(shape, np.float64)
    total = np.zeros(shape, np.float64)
    for j in range(len(weights)):
        wj = np.asarray(weights[j], np.float64)
        sx += wj * (M[j][0, 0] * x + M[j][0, 1] * y + m[j][0])
        sy += wj * (M[j][1, 0] * x + M[j][1, 1] * y + m[j][1])
        total += wj
    none = total <= 0
    safe = np.where(none, 1.0, total)
    return np.where(none, x, sx / safe), np.where(none, y, sy / safe)


def joint_skinning_weights(distances, joints, pivot_distances,
                           blend: float = 3.0) -> np.ndarray:
    """Forward linear blend skinning weights (P, ...) float32 in the *source* frame,
    from each part's distance map (P, ...) (0 inside its polygon), parts nearest the
    camera first; ``joints`` (J, 2) the part indices each joint links, and
    ``pivot_distances`` (J, ...) every pixel's distance to each joint's pivot.

    A pixel inside a polygon moves rigidly with the nearest part it is in (the layers'
    depth).  A pixel outside every polygon (a rim, a hand, the neck between a head and
    a torso drawn apart) belongs to its nearest part n and, of n's joints, the one whose
    pivot is nearest: the other part q of it shares it by the ramp
    ``w_q = d_n / (d_n + d_q)``, ``w_n = 1 - w_q``: 0 on n's outline, 1 on q's, half way
    across the gap, so when the parts move apart the gap stretches evenly between them
    (forward skinning, inverted by :func:`inverse_skinning`: the neck under a raised
    head is the neck stretched, not what lies behind it) while a rim far from every
    other part moves with its own.  Choosing the joint by its pivot keeps a neck with
    the head and torso when the arms' polygons are nearer.  A part with no joint takes
    its pixels wholly.  Weights sum to 1 wherever some part's distance is finite.
    """
    d = np.asarray(distances, dtype=np.float32)
    P = d.shape[0]
    w = np.zeros(d.shape, np.float32)
    if P == 0:
        return w
    inside = d <= 0
    count = inside.sum(axis=0)
    nearest = np.where(count >= 1, np.argmax(inside, axis=0), np.argmin(d, axis=0))
    finite = np.isfinite(d.min(axis=0))
    joints = np.asarray(joints, np.int64).reshape(-1, 2)
    pd = np.asarray(pivot_distances, np.float32).reshape(len(joints), *d.shape[1:])
    # of the nearest part's joints, the nearest pivot; its other part
    best = np.full(d.shape[1:], np.inf, np.float32)
    other = np.full(d.shape[1:], -1, np.int64)
    for k, (a, b) in enumerate(joints):
        for n, q in ((a, b), (b, a)):
            take = (nearest == n) & (pd[k] < best)
            best = np.where(take, pd[k], best)
            other = np.where(take, q, other)
    dn = np.take_along_axis(d, nearest[None], 0)[0]
    dq = np.take_along_axis(d, np.maximum(other, 0)[None], 0)[0]
    with np.errstate(invalid="ignore", divide="ignore", over="ignore"):
        wq = np.where((other >= 0) & (count == 0) & np.isfinite(dq),
                      1.0 / (1.0 + np.exp(np.minimum((dq - dn) / blend, 60.0))),
                      0.0).astype(np.float32)
    idx = np.arange(P).reshape(-1, *[1] * nearest.ndim)
    w += (idx == nearest[None]) * (1.0 - wq)[None]
    w += (idx == other[None]) * wq[None]
    w *= finite[None]
    return w


def inverse_skinning(weights_at, forward, x, y, sx, sy, iterations: int = 20,
                     step: float = 0.5, tolerance: float = 0.05):
    """Backward mapping through forward linear blend skinning: for output points
    ``(x, y)`` the source points ``x_s`` with ``x = x_s + sum_k w_k(x_s) (T_k x_s - x_s)``,
    solved by Newton's method from the start ``(sx, sy)`` (the backward blend,
    :func:`blended_source_points`), the Jacobian by central differences of ``step`` px,
    steps of at most 8 px, halved (up to 4 times) where they make the residual worse
    (a full step can jump over a gap narrower than itself; bilinear weights are
    piecewise linear: at their kinks Newton can end a little off, ~0.1 px).
    (The plain fixed-point iteration ``x_s <- x - sum_k w_k(x_s) (T_k x_s - x_s)``
    diverges where a joint's gap stretches more than twice, the case it is for.)

    ``weights_at(sx, sy)`` gives the source-frame weights (P, N) at source points
    (:func:`joint_skinning_weights` sampled bilinearly), ``forward`` each part's map
    source -> output ``(F (2, 2), f (2,))``.  Weights evaluated where the pixel came
    from, not where it lands, make the mapping the inverse of a continuous forward
    warp: a joint's gap is filled by the pixels that blend both parts (the skin
    stretches, no tear), a pixel owned by one part moves rigidly with it (no smear of
    it beside the other).  Points within ``tolerance`` px stop iterating.  Returns
    ``(sx, sy, residual)``: the residual is the forward map's distance from ``(x, y)``
    (px), large where Newton did not converge (a fold of the warp).
    """
    x = np.asarray(x, np.float64)
    y = np.asarray(y, np.float64)
    sx = np.asarray(sx, np.float64).copy()
    sy = np.asarray(sy, np.float64).copy()

    def mapped(px, py):                 # the forward map F(p) = p + D(p)
        wts = weights_at(px, py)
        fx, fy = px.copy(), py.copy()
        for j, (F, f) in enumerate(forward):
            wj = np.asarray(wts[j], np.float64)
            fx += wj * (F[0, 0] * px + F[0, 1] * py + f[0] - px)
            fy += wj * (F[1, 0] * px + F[1, 1] * py + f[1] - py)
        return fx, fy

    fx, fy = mapped(sx, sy)
    rx, ry = fx - x, fy - y
    active = np.nonzero(np.hypot(rx, ry) > tolerance)[0]
    for _ in range(int(iterations)):
        if not len(active):
            break
        px, py = sx[active], sy[active]
        ax, ay = mapped(px + step, py)
        bx, by = mapped(px - step, py)
        cx, cy = mapped(px, py + step)
        dx, dy = mapped(px, py - step)
        j00, j10 = (ax - bx) / (2 * step), (ay - by) / (2 * step)
        j01, j11 = (cx - dx) / (2 * step), (cy - dy) / (2 * step)
        det = j00 * j11 - j01 * j10
        ok = np.abs(det) > 1e-6
        det = np.where(ok, det, 1.0)
        ex, ey = rx[active], ry[active]
        ux = np.where(ok, (j11 * ex - j01 * ey) / det, ex)
        uy = np.where(ok, (-j10 * ex + j00 * ey) / det, ey)
        n = np.hypot(ux, uy)
        scale = np.where(n > 8.0, 8.0 / np.maximum(n, 1e-12), 1.0)   # a step at a time
        before = np.hypot(ex, ey)
        tx, ty = px - ux * scale, py - uy * scale
        fx, fy = mapped(tx, ty)
        gx, gy = fx - x[active], fy - y[active]
        for _ in range(4):                  # halved where it made the residual worse
            worse = np.nonzero(np.hypot(gx, gy) > before + 1e-9)[0]
            if not len(worse):
                break
            scale[worse] *= 0.5
            tx[worse] = px[worse] - ux[worse] * scale[worse]
            ty[worse] = py[worse] - uy[worse] * scale[worse]
            hx, hy = mapped(tx[worse], ty[worse])
            gx[worse], gy[worse] = hx - x[active][worse], hy - y[active][worse]
        sx[active], sy[active] = tx, ty
        rx[active], ry[active] = gx, gy
        active = active[np.hypot(gx, gy) > tolerance]
    return sx, sy, np.hypot(rx, ry)


def rim_widths(alpha, cover, distances, perimeters, reach: float = 8.0):
    """How far the matte reaches beyond each part's polygon, as (area, outline) sums:
    the width of the rim the roto missed is ``area / outline`` px.

    ``alpha`` the subject matte, ``cover`` the polygons' union coverage, ``distances``
    (P, h, w) to each polygon, ``perimeters`` (P,) their lengths.  Only pixels outside
    every polygon and nearest part j count for j: ``area`` the matte beyond the
    polygons over the pixels nearest j (``(a - c)`` where the coverage ``c`` is
    less than the matte ``a``) within ``reach``, less what j's polygon covers beyond
    the matte (``c - a`` where more, shared among the polygons holding the pixel); ``outline`` the length of
    j's outline that borders no other part: its perimeter times the share of the
    pixels less than 1 px outside it that lie outside every polygon (a ratio of pixel
    counts, so the ring's jagged width cancels).  A part drawn on its outline has width
    about 0; drawn 3 px inside, about 3; 3 px outside, about -3.  Returns two (P,)
    float arrays.
    """
    d = np.asarray(distances, np.float32)
    dmin = d.min(axis=0)
    nearest = np.argmin(d, axis=0)
    rim = rim_beyond_polygons(alpha, cover, floor=-np.inf)
    # the rim's area: the uncovered share of each pixel the matte holds beyond the polygons
    rim *= 1.0 - cover
    # and what the polygons cover that the matte does not (roto drawn outside the part)
    spill = np.maximum(np.asarray(cover, np.float32) - alpha, 0.0)
    outside = dmin > 0
    # a pixel inside several polygons spills for each of them alike (the torso's spill
    # under a limb drawn over its edge is the torso's as much as the limb's)
    inside = d <= 0
    spill = spill / np.maximum(inside.sum(axis=0), 1)
    area = np.zeros(len(d))
    outline = np.zeros(len(d))
    for j in range(len(d)):
        mine = outside & (nearest == j)
        area[j] = float(rim[(nearest == j) & (dmin <= reach)].sum()) \
            - float(spill[inside[j] | mine].sum())
        ring = (d[j] > 0) & (d[j] <= 1.0)
        n = int(ring.sum())
        if n:
            outline[j] = float(perimeters[j]) * float((ring & mine).sum()) / n
    return area, outline


def rim_beyond_polygons(alpha, cover, floor: float = 0.15) -> np.ndarray:
    """The subject's alpha over the share of each pixel its polygons leave: ``r`` in
    ``a = c + (1 - c) r`` (the rim a rough roto misses: hair, clothing, a hand), with
    ``a`` the subject matte and ``c`` the polygons' union coverage, so
    ``r = (a - c) / (1 - c)``; 0 inside the polygons, and where ``a - c`` is under
    ``floor`` (the matte's own edge error, not a rim).  Returns float32 (h, w).
    """
    a = np.asarray(alpha, np.float32)
    c = np.asarray(cover, np.float32)
    return np.where((c < 1.0) & (a - c >= floor),
                    np.clip((a - c) / np.maximum(1.0 - c, 1e-6), 0.0, 1.0),
                    0.0).astype(np.float32)


def rim_continued_inside(rim, cover) -> np.ndarray:
    """A :func:`rim_beyond_polygons` ``rim`` made continuous across the polygons'
    edges (``cover`` their union coverage), for a bilinear sample taken by a part's
    own rigid map.

    Where more than half of a pixel is covered (inside the polygons too, within 1 px
    of their edge) and the rim there is 0 (undefined inside; under the floor on a
    pixel nearly covered, since there ``a - c`` is small even where the subject
    goes on), it is the least rim of the 3x3 neighbours at most half covered: the
    subject goes on past the edge only where every neighbour beyond says so.  A
    bilinear sample between an edge pixel and the one inside then reads the rim, not
    a blend of it with 0: where the subject goes on past a polygon drawn inside it (a
    rough roto's torso side), that blend left a dotted seam of the background along
    the polygon's edge once it moved.  Deeper inside, 0.  Returns float32 (h, w).
    """
    rim = np.asarray(rim, np.float32)
    held = np.asarray(cover, np.float32) <= 0.5
    beyond = cv2.erode(np.where(held, rim, 2.0).astype(np.float32),
                       np.ones((3, 3), np.uint8), borderType=cv2.BORDER_REPLICATE)
    fill = np.where(~held & (beyond <= 1.0), beyond, 0.0)
    return np.maximum(rim, fill).astype(np.float32)


def corner_coefficient(polygon) -> float:
    """``k`` of the area of a mitred offset: offsetting a polygon by ``e`` px changes its
    area by ``perimeter e + k e^2``, ``k = sum tan(turn_i / 2)`` over its corners (turns
    signed: a concave corner gives back area).  4 for a rectangle."""
    p = np.asarray(polygon, np.float64)
    e = np.roll(p, -1, axis=0) - p
    area2 = np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1])
    prev = np.roll(e, 1, axis=0)
    cross = prev[:, 0] * e[:, 1] - prev[:, 1] * e[:, 0]
    turn = np.arctan2(cross, np.sum(prev * e, axis=1)) * np.sign(area2)
    return float(np.tan(np.clip(turn, -3.0, 3.0) / 2.0).sum())


def offset_for_area(area_per_length: float, perimeter: float, corner: float) -> float:
    """The offset ``e`` whose band has ``area_per_length`` px of area per px of outline:
    ``perimeter e + corner e^2 = perimeter * area_per_length`` (:func:`corner_coefficient`),
    to first order ``e = w / (1 + corner w / perimeter)``, ``w`` the plain ratio."""
    w = float(area_per_length)
    return w / max(1.0 + corner * w / max(perimeter, 1e-9), 0.5)


def polygon_perimeter(polygon) -> float:
    """Length of a closed polygon's outline."""
    p = np.asarray(polygon, np.float64)
    return float(np.linalg.norm(np.roll(p, -1, axis=0) - p, axis=1).sum())


# ----------------------------------------------------------------------------- matte


MATTE_REFINEMENTS = ("projection", "guided")


def display_referred(x) -> np.ndarray:
    """Linear light through the sRGB curve (float32), negatives at 0 and values over 1
    continued along it (an HDR highlight still differs from a brighter one); the one
    place the curve is written (synthetic.linear_to_srgb clips to [0, 1] first)."""
    x = np.maximum(np.asarray(x, np.float32), 0.0)
    return np.where(x <= 0.0031308, 12.92 * x,
                    1.055 * np.power(x, np.float32(1 / 2.4)) - 0.055).astype(np.float32)


def difference_matte(plate, clean, low: float = 0.02, high: float = 0.09) -> np.ndarray:
    """Coarse subject alpha (h, w) float32 from the plate against the clean plate
    (difference keying): the largest channel difference ``|P - B|`` of the
    display-referred values (:func:`display_referred`), 0 at ``low`` or less (grain,
    compression), 1 at ``high`` or more, linear between.

    Display-referred, not linear: a camera's noise and compression error are roughly
    uniform in encoded values, while linear light squeezes the darks into a few
    hundredths, so one linear threshold is both too strict there and too loose in the
    highlights.  The real shot's black shorts against the dark tree behind them (linear
    0.01 against 0.03) differ by 0.02 in linear light, under the key's old linear
    threshold (0.05, between 0.02 and 0.08) and were keyed as background; encoded they differ
    by 0.1.  Mid-tones keep about the threshold they had (the sRGB curve's slope is
    1.1 at linear 0.2): the defaults' midpoint 0.055 is 0.05 linear there."""
    diff = np.abs(display_referred(plate) - display_referred(clean)).max(axis=-1)
    return np.clip((diff - low) / max(high - low, 1e-6), 0.0, 1.0).astype(np.float32)


def refine_matte(alpha, guide, radius: int = 2, eps: float = 1e-3) -> np.ndarray:
    """A matte snapped to the image's edges: He, Sun and Tang's guided filter (ECCV
    2010, sec. 3: the output is locally a linear function of the guide, ``q = a I + b``
    over every ``(2 radius + 1)^2`` window, ``eps`` the ridge regulariser), by
    cv2.ximgproc.guidedFilter, guided by the plate's colour.  Clipped to [0, 1].

    On textured subjects it is the weaker of the two refinements here (the walker,
    edge pixels: mean alpha error 0.19 at radius 1 against 0.022 for
    :func:`projection_matte`; benchmarks/retexture_roto.py prints both), since a
    window holding a checker and the background is not the two-colour line the
    filter's local linear model fits.
    """
    if radius <= 0:
        return np.clip(alpha, 0.0, 1.0).astype(np.float32)
    g = np.ascontiguousarray(np.asarray(guide, np.float32)[..., :3])
    q = cv2.ximgproc.guidedFilter(g, np.ascontiguousarray(alpha, np.float32), int(radius),
                                  float(eps))
    return np.clip(q, 0.0, 1.0).astype(np.float32)


def grow_colour(colour, have, iterations: int):
    """``colour`` (h, w, C) spread from the pixels in ``have`` into their neighbours,
    one ring a pass (each new pixel the mean of its known 3x3 neighbours: normalised
    convolution with a 3x3 box).  Returns ``(colour, have)``, ``have`` the pixels that
    now have one.

    Retexture's anti-aliased edge texels, which no source frame shows unmixed with
    what lay behind, so take the colour of the feature just inside them (an edge
    composited with its coverage blends feature and background as the plate did);
    the keyer's foreground at the edge band, from the nearest sure-subject pixels.
    """
    c = np.where(have[..., None], colour, 0.0).astype(np.float32)
    w = have.astype(np.float32)
    C = c.shape[2]
    for _ in range(int(iterations)):
        if w.all():
            break
        cb = cv2.boxFilter(c, -1, (3, 3), normalize=False,
                           borderType=cv2.BORDER_CONSTANT).reshape(c.shape)
        wb = cv2.boxFilter(w, -1, (3, 3), normalize=False, borderType=cv2.BORDER_CONSTANT)
        grow = (wb > 0) & (w == 0)
        if not grow.any():
            break
        c[grow] = cb[grow] / wb[grow][:, None]
        w[grow] = 1.0
    return c.reshape(*c.shape[:2], C), w > 0


def edge_distances(hard) -> tuple[np.ndarray, np.ndarray]:
    """``(inside, outside)`` (h, w) float32: each pixel's distance to the nearest pixel
    off the ``hard`` mask (0 off it), and to the nearest pixel on it (0 on it)."""
    h8 = np.asarray(hard, bool).astype(np.uint8)
    return (cv2.distanceTransform(h8, cv2.DIST_L2, cv2.DIST_MASK_5),
            cv2.distanceTransform(1 - h8, cv2.DIST_L2, cv2.DIST_MASK_5))


def projection_matte(plate, clean, hard, radius=2, distances=None) -> np.ndarray:
    """Alpha of the edge band of a hard subject mask, in closed form from the
    compositing equation ``P = a F + (1 - a) B`` with the background ``B`` known (the
    clean plate) and the foreground ``F`` taken from the nearest sure-subject pixels:
    ``a = <P - B, F - B> / |F - B|^2`` (least squares over the channels), clipped.

    ``hard`` (h, w) bool; pixels more than ``radius`` px inside it are 1, more than
    ``radius`` outside 0, the band between is solved (where ``|F - B|`` is too small
    to tell, the hard mask stays).  This is the difference matte of a blue-screen
    keyer with a known backing, per pixel.

    ``radius`` is one int, or an (h, w) array of px per pixel: a moving part's edge is
    blurred over the distance it moved while the shutter was open, and every pixel of
    that blur is a blend of it and the background.  The difference key saturates a
    few hundredths from the background, so a blend of mostly sky with a little skin
    keys as solid subject; a band one pixel wide takes that blend for the subject's
    own colour, and the limb carries a pale rim of sky wherever it is moved to.  (A
    band wider than the blur costs accuracy on a sharp edge: ``F`` comes from farther
    inside, across the part's own texture; on the synthetic walker, sharp, the mean
    edge error is 0.018 at 1 px and 0.049 at 3 px.)  ``distances``: the hard mask's
    :func:`edge_distances`, if the caller has them already (with a per-pixel radius).
    """
    hard = np.asarray(hard, bool)
    if np.ndim(radius) == 0:
        radius = int(radius)
        disk = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * radius + 1, 2 * radius + 1))
        h8 = hard.astype(np.uint8)
        sure = cv2.erode(h8, disk) > 0
        out = cv2.dilate(h8, disk) == 0
        reach = radius
    else:
        r = np.asarray(radius, np.float32)
        # (the erosion and dilation by a disk of each pixel's own radius: the distance
        # to the nearest pixel across the hard edge beyond it)
        inside, outside = edge_distances(hard) if distances is None else distances
        sure = hard & (inside > r)
        out = ~hard & (outside > r)
        reach = int(np.ceil(float(r.max()))) if r.size else 0
    P = np.asarray(plate, np.float32)
    B = np.asarray(clean, np.float32)
    F, _ = grow_colour(P, sure, 2 * reach + 1)
    d = F - B
    den = (d * d).sum(-1)
    num = ((P - B) * d).sum(-1)
    a = np.where(den > 1e-4, np.clip(num / np.maximum(den, 1e-12), 0.0, 1.0), hard)
    return np.where(sure, 1.0, np.where(out, 0.0, a)).astype(np.float32)


#: px: the widest edge band a moving part's blur is solved over (a limb's blur wider
#: than this is mostly background, and its colour would come from too far inside)
MAX_BLUR_BAND = 16


def motion_blur_band_map(hard, velocity, shutter: float, least, most=MAX_BLUR_BAND,
                         distances=None):
    """Per pixel (h, w) float32 the px of the edge band :func:`projection_matte`
    solves: ``shutter`` (the fraction of the frame interval it is open, as
    SyntheticScene's ``motion_blur``) times the speed across the edge, ``|v . n|``, ``v``
    (h, w, 2) the subject's motion there (px per frame) and ``n`` the normal of the
    ``hard`` mask's edge (the gradient of its signed distance, smoothed over a pixel),
    rounded up, within ``least..most`` (scalars or (h, w)).

    A moving edge is blurred across itself by the distance it moved with the shutter
    open, and not at all along itself: a limb swung sideways has both long sides
    blurred and its ends sharp; a band as wide at an end would take the colour from
    far inside it, across the part's own texture.  The band is the whole blur, not
    half: the hard key's edge lies on the blur's background side (the key saturates a
    few hundredths from the background), so the band must reach across it from there.
    ``distances``: the mask's :func:`edge_distances`, if the caller has them already.
    """
    inside, outside = edge_distances(hard) if distances is None else distances
    signed = cv2.GaussianBlur(inside - outside, (0, 0), 1.0)
    gy, gx = np.gradient(signed)
    norm = np.maximum(np.hypot(gx, gy), 1e-6)
    v = np.asarray(velocity, np.float32)
    across = np.abs(v[..., 0] * gx + v[..., 1] * gy) / norm
    band = np.ceil(float(shutter) * across)
    return np.clip(band, least, np.maximum(most, least)).astype(np.float32)


def attached_to_subject(alpha, distance, reach: float, attached: float,
                        beyond=None) -> np.ndarray:
    """The pixels (h, w) bool that belong to the subject by the matte: within ``reach``
    px of its polygons, and beyond that, up to ``attached`` px farther, the matte's
    solid regions (alpha >= 0.5, opened by a 3x3 square so that lines and specks of
    key noise do not count) connected (8-neighbours) to its solid part within
    ``reach``, with a pixel of their soft edge: a hand, a foot, hair or a loose sleeve
    outside every polygon is the subject, moving with its limb, while matte beyond
    ``reach`` touching nothing of the subject (a background change) is not.
    ``beyond`` (h, w), if given, replaces the one allowance by one per part: how far
    each pixel lies past ``reach`` + its parts' allowance (<= 0 within it; see
    ``retexture.attach_allowances``)."""
    near = distance <= reach
    if beyond is None:
        if attached <= 0:
            return near
        beyond = distance - (reach + attached)
    solid = (np.asarray(alpha) >= 0.5) & (beyond <= 0)
    # opened (3x3): a hand or a foot is a solid blob, while key noise (resampled
    # texture edges, grain, compression) is lines and specks a pixel or two wide that
    # would otherwise join background to the subject
    solid = cv2.morphologyEx(solid.astype(np.uint8), cv2.MORPH_OPEN,
                             np.ones((3, 3), np.uint8)) > 0
    count, label = cv2.connectedComponents(solid.astype(np.uint8), connectivity=8)
    keep = np.zeros(count, bool)
    keep[np.unique(label[solid & near])] = True
    keep[0] = False
    grown = keep[label]
    grown = cv2.dilate(grown.astype(np.uint8), np.ones((3, 3), np.uint8)) > 0
    return near | (grown & (beyond <= 1.5))


def subject_matte(plate, clean, distance, low: float = 0.02, high: float = 0.09,
                  radius: int = 2, eps: float = 1e-3, reach: float = 8.0,
                  core: float = 4.0, given=None, floor: float = 0.02,
                  refine: str = "projection", attached: float = 0.0,
                  valid=None, beyond=None, velocity=None, shutter: float = 0.0,
                  widest=MAX_BLUR_BAND) -> np.ndarray:
    """The subject's alpha over a crop (h, w) float32.

    ``plate``, ``clean`` (h, w, C) the crop of the frame and of the clean plate,
    ``distance`` (h, w) each pixel's distance to the nearest tracked polygon (0 inside).
    Unless a matte is ``given``: :func:`difference_matte`, with the polygons' interior
    more than ``core`` px from their outline counted as subject (a part whose colour
    matches the background there is still the subject), refined by
    :func:`projection_matte` (``refine="projection"``) or :func:`refine_matte`
    (``"guided"``).  Either way the matte is cut to the subject (the subject is near
    its roto: elsewhere the plate stays as it is): ``reach`` px of the polygons and what
    the matte attaches to that up to ``attached`` px farther
    (:func:`attached_to_subject`), and values under ``floor`` are set to 0 (there the
    plate is kept exactly).  ``valid`` (h, w), if given, is the share of each pixel the
    plate has a picture of (its alpha: 0 beyond a stabilised plate's edge), which
    bounds the matte.  ``beyond`` (h, w), if given, is the per-part allowance in place
    of ``attached`` (:func:`attached_to_subject`).  With ``velocity`` (h, w, 2, px per
    frame) and ``shutter`` > 0 the closed-form refinement's band is, per pixel, the
    edge's motion blur (:func:`motion_blur_band_map`, from ``radius`` up to
    ``widest``, a scalar or (h, w)).
    """
    if given is None:
        a = difference_matte(plate, clean, low, high)
        if core >= 0:
            inner = cv2.distanceTransform((distance <= 0).astype(np.uint8), cv2.DIST_L2,
                                          cv2.DIST_MASK_5)
            a = np.maximum(a, (inner > core).astype(np.float32))
        if refine == "projection":
            hard = a >= 0.5
            band, distances = max(int(radius), 1), None
            if velocity is not None and shutter > 0:
                # (one pair of distance transforms for the band and the matte)
                distances = edge_distances(hard)
                band = motion_blur_band_map(hard, velocity, shutter, band, widest,
                                            distances)
            a = projection_matte(plate, clean, hard, band, distances)
        else:
            a = refine_matte(a, plate, radius, eps)
    else:
        a = np.clip(np.asarray(given, np.float32), 0.0, 1.0)
    if valid is not None:
        # where the plate has no picture (a stabilised plate's border, alpha 0) the
        # subject is not, whatever a key against the clean plate says there
        a = a * np.clip(np.asarray(valid, np.float32), 0.0, 1.0)
    a = np.where(attached_to_subject(a, distance, reach, attached, beyond) & (a >= floor),
                 a, 0.0)
    return a.astype(np.float32)
