"""Feature tracking: key shapes -> tracked polygons with a per-frame confidence (issue 19).

Each feature (a rigid part drawn as a polygon at one or a few key frames) is followed
over the plate by *direct image alignment* of its key-frame texture (the thesis's
chapter 6 tracks each feature independently as an LCAT: translation, rotation, uniform
scale).  The method and why it was chosen are in docs/tracking.md; in short:

* every frame is aligned to the key frame's own pixels (inverse-compositional
  Lucas-Kanade, Baker & Matthews 2004, on an image pyramid), with the frame-to-frame
  estimate only as the starting point, so the track does not drift;
* the template keeps only pixels that belong to the feature: pixels matching the static
  background (a clean plate, given or estimated from a first pass) and pixels covered by
  a nearer feature (layer order) are dropped, on the key frame and at the target frame;
* between two keys, the track from each key is blended with weights that go to 1 at
  the own key, so the result passes through every key polygon exactly with no jump;
* the normalised cross-correlation of the aligned template and the share of it left
  visible give a confidence; a feature whose confidence falls below ``min_confidence``
  is reported lost (NaN) instead of being left stuck on the background.

Plain numpy/cv2 functions first, the ``TrackFeatures`` node last.
"""

from __future__ import annotations

import copy
import threading
from dataclasses import dataclass

import cv2
import numpy as np
from scipy.linalg.lapack import dgesv as _gesv

from ..graph.node import Input, Node, Output, Param
from ..graph.threads import thread_map
from ..graph.types import Frames, Image, Tracks
from .raster import drawable_polygons, fill_polygons
from .retexture import (colour_channels, masked_median_box, masked_temporal_median,
                        spaced_indices)
from .synthetic import linear_to_srgb

MODELS = ("similarity", "affine", "perspective")

#: parameters of each motion model's incremental warp (inverse-compositional LK)
_N_PARAMS = {"similarity": 4, "affine": 6, "perspective": 8}

_CROSS = np.array([[0, 1, 0], [1, 1, 1], [0, 1, 0]], np.uint8)

# Rec.709 luma weights, applied to display-referred (sRGB-encoded) values
_LUMA = np.array([0.2126, 0.7152, 0.0722], np.float32)


# ----------------------------------------------------------------------------- images


def frame_display_rgb(image: Image) -> np.ndarray:
    """An Image's colour as display-referred ``(H, W, 3)`` float32 in [0, 1] (grey: Y):
    the sRGB transfer curve, clipped.

    Tracking works on display-referred values: a camera's noise and compression errors
    are roughly uniform in encoded values, while linear light squeezes the shadows
    (dark trousers, a shadowed limb) into a few hundredths where gradients vanish.
    This only undoes the read's decoding for the tracker; it makes no colour decision
    for the plate (the plate is not changed).
    """
    names = colour_channels(image.channels)
    rgb = np.stack([np.asarray(image.pixels[n], np.float32) for n in names], axis=-1)
    if rgb.shape[-1] == 1:
        rgb = np.repeat(rgb, 3, axis=-1)
    elif rgb.shape[-1] == 2:
        rgb = np.concatenate([rgb, rgb[..., 1:]], axis=-1)
    return linear_to_srgb(rgb)


def luma_pyramid(display_rgb: np.ndarray, levels: int, sigma: float = 1.0) -> list[np.ndarray]:
    """Luma of display-referred RGB, lightly smoothed, halved ``levels - 1`` times.

    Level ``l`` pixel ``(i, j)`` covers full-resolution ``[2^l i, 2^l (i+1))``: each
    level is the 2x2 box mean of the one below (odd edges cropped), so a continuous
    coordinate ``x`` is ``x / 2^l`` at level ``l`` and pixel centres stay at +0.5.
    The Gaussian (``sigma`` px) keeps the image's gradients smooth at the scale the
    Lucas-Kanade linearisation needs, on template and target alike.
    """
    y = np.asarray(display_rgb, np.float32) @ _LUMA
    if sigma > 0:
        y = cv2.GaussianBlur(y, (0, 0), sigma)
    pyr = [y]
    for _ in range(levels - 1):
        h, w = pyr[-1].shape
        if h < 16 or w < 16:
            break
        top = pyr[-1][: h // 2 * 2, : w // 2 * 2]
        pyr.append(cv2.resize(top, (w // 2, h // 2), interpolation=cv2.INTER_AREA))
    return pyr


def downsample_mask(mask: np.ndarray, level: int) -> np.ndarray:
    """A float weight map (H, W) at pyramid level ``level`` (2x2 box means)."""
    m = np.asarray(mask, np.float32)
    for _ in range(level):
        h, w = m.shape
        m = cv2.resize(m[: h // 2 * 2, : w // 2 * 2], (w // 2, h // 2),
                       interpolation=cv2.INTER_AREA)
    return m


def level_weight_map(level: int, bg_weight=None, nearer=None, memo: dict | None = None):
    """The ``weight_map(x0, y0, w, h)`` of :func:`build_template` at pyramid ``level``:
    ``bg_weight(X0, Y0, X1, Y1)`` (a full-resolution crop's weights, or None) times one
    minus the ``nearer`` :class:`NearerMask` (or None), each box-downsampled to the
    level.  Maps given one ``memo`` dict share their downsampled background crops (a
    template asks for three maps of one box, which differ only in the nearer mask)."""
    def fn(x0, y0, w, h):
        out = np.ones((h, w), np.float32)
        sl = 2 ** level
        box = (x0 * sl, y0 * sl, (x0 + w) * sl, (y0 + h) * sl)
        if bg_weight is not None:
            bg = None if memo is None else memo.get((level, box))
            if bg is None:
                bg = downsample_mask(bg_weight(*box), level)[:h, :w]
                if memo is not None:
                    memo[(level, box)] = bg
            out *= bg
        if nearer is not None:
            out *= 1 - downsample_mask(nearer.crop(*box), level)[:h, :w]
        return out
    return fn


# ----------------------------------------------------------------------------- warps


def apply_warp(H: np.ndarray, points: np.ndarray) -> np.ndarray:
    """Points ``(N, 2)`` through the 3x3 warp ``H`` (homogeneous, column vectors)."""
    p = np.asarray(points, np.float64)
    q = p @ H[:2, :2].T + H[:2, 2]
    if H[2, 0] == 0.0 and H[2, 1] == 0.0 and H[2, 2] == 1.0:
        return q                      # affine (similarity tracks): no division
    w = p @ H[2, :2] + H[2, 2]
    return q / w[:, None]


def invert_warp(H: np.ndarray) -> np.ndarray:
    """The inverse of a 3x3 warp; an affine one in closed form (the tracker inverts a
    few hundred thousand small warps per shot: np.linalg.inv's overhead is most of
    their cost)."""
    if H[2, 0] == 0.0 and H[2, 1] == 0.0 and H[2, 2] == 1.0:
        a, b, c, d = H[0, 0], H[0, 1], H[1, 0], H[1, 1]
        det = a * d - b * c
        if det != 0.0:
            ia, ib, ic, id_ = d / det, -b / det, -c / det, a / det
            tx, ty = H[0, 2], H[1, 2]
            return np.array([[ia, ib, -(ia * tx + ib * ty)],
                             [ic, id_, -(ic * tx + id_ * ty)], [0.0, 0.0, 1.0]])
    return np.linalg.inv(H)


def level_warp(H: np.ndarray, level: int) -> np.ndarray:
    """``S H S^-1`` with ``S = diag(2^-level, 2^-level, 1)``: a full-resolution warp
    as it acts on pyramid level ``level``'s coordinates (negative: back up)."""
    s = 0.5 ** level
    out = np.array(H, np.float64)
    out[:2, 2] *= s
    out[2, :2] /= s
    return out


def fit_warp(src: np.ndarray, dst: np.ndarray, model: str) -> np.ndarray:
    """The least-squares warp of ``model`` taking points ``src`` onto ``dst`` (3x3)."""
    ok = np.isfinite(src).all(1) & np.isfinite(dst).all(1)
    s, d = np.asarray(src, np.float64)[ok], np.asarray(dst, np.float64)[ok]
    if model == "perspective" and len(s) >= 4:
        H, _ = cv2.findHomography(s, d, 0)
        if H is not None:
            return H / H[2, 2]
        model = "affine"
    if model == "affine" and len(s) >= 3:
        A = np.hstack([s, np.ones((len(s), 1))])
        X, *_ = np.linalg.lstsq(A, d, rcond=None)
        return np.vstack([X.T, [0, 0, 1]])
    sc, dc = s.mean(0), d.mean(0)
    a, b = s - sc, d - dc
    n = max((a ** 2).sum(), 1e-12)
    c = (a * b).sum() / n
    r = (a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]).sum() / n
    M = np.array([[c, -r], [r, c]])
    return np.vstack([np.hstack([M, (dc - M @ sc)[:, None]]), [0, 0, 1]])


def _delta_matrix(p: np.ndarray, model: str) -> np.ndarray:
    """The incremental warp D(p) (3x3) of ``model`` in normalised template coordinates."""
    if model == "similarity":
        tx, ty, a, b = p
        return np.array([[1 + a, -b, tx], [b, 1 + a, ty], [0, 0, 1.0]])
    D = np.eye(3)
    D[0, 0] += p[0]
    D[0, 1] += p[1]
    D[0, 2] += p[2]
    D[1, 0] += p[3]
    D[1, 1] += p[4]
    D[1, 2] += p[5]
    if model == "perspective":
        D[2, 0] += p[6]
        D[2, 1] += p[7]
    return D


def _warp_jacobian(v: np.ndarray, model: str) -> np.ndarray:
    """dW/dp at p = 0 for normalised points ``v`` (N, 2): (N, 2, P)."""
    x, y = v[:, 0], v[:, 1]
    o, z = np.ones_like(x), np.zeros_like(x)
    if model == "similarity":
        return np.stack([np.stack([o, z, x, -y], -1), np.stack([z, o, y, x], -1)], 1)
    rows = [np.stack([x, y, o, z, z, z], -1), np.stack([z, z, z, x, y, o], -1)]
    if model == "perspective":
        rows = [np.concatenate([rows[0], np.stack([-x * x, -x * y], -1)], -1),
                np.concatenate([rows[1], np.stack([-x * y, -y * y], -1)], -1)]
    return np.stack(rows, 1)


def steepest_descent(grad: np.ndarray, v: np.ndarray, model: str) -> np.ndarray:
    """The steepest-descent images ``grad . dW/dp`` (N, P) of image gradients ``grad``
    (N, 2) at normalised points ``v`` (N, 2) (Baker & Matthews 2004, section 3.2): the two
    products summed as einsum sums them, without building the (N, 2, P) Jacobian for
    a similarity (a template is built per part and frame)."""
    gx, gy = grad[:, 0], grad[:, 1]
    if model == "similarity":
        x, y = v[:, 0], v[:, 1]
        out = np.empty((len(v), 4))
        out[:, 0], out[:, 1] = gx, gy
        out[:, 2] = gx * x + gy * y
        out[:, 3] = gx * -y + gy * x
        return out
    J = _warp_jacobian(v, model)
    return gx[:, None] * J[:, 0] + gy[:, None] * J[:, 1]


# ----------------------------------------------------------------------------- templates


@dataclass
class Template:
    """A feature's texture at one pyramid level, as sample points.

    ``points`` (N, 2) are level continuous coordinates of pixel centres inside the
    feature, ``values`` their luma, ``weights`` in (0, 1] (background-matching and
    nearer-layer pixels are already left out), ``steepest`` (N, P) the steepest-descent
    images ``grad T . dW/dp`` in the template's normalised coordinates (centre
    ``centre``, scale ``radius``): what inverse-compositional LK precomputes once.
    """

    points: np.ndarray
    values: np.ndarray
    weights: np.ndarray
    steepest: np.ndarray
    centre: np.ndarray
    radius: float
    #: per point, the weight without the safety margin around nearer features (the
    #: part's own pixels seen, for the visible share; None: ``weights``)
    cover: np.ndarray | None = None
    #: the weight the kept points would have if no nearer feature hid any of the part
    #: (on the kept points' scale): the share of the part the template sees is
    #: ``cover.sum() / full_weight``
    full_weight: float = 0.0
    #: per point, whether it is in the polygon's core (not on its rim; None: all)
    core: np.ndarray | None = None
    #: weight of the prior holding the trunk's scale (_Tracker.trunk) to its key's,
    #: relative to the image term; 0: none
    scale_hold: float = 0.0

    @property
    def size(self) -> int:
        return len(self.values)


def build_template(image: np.ndarray, polygon: np.ndarray, level: int, model: str,
                   weight_map=None, max_points: int = 4000, cover_map=None,
                   unhidden_map=None, keep_hidden: bool = False) -> Template | None:
    """Sample the pixels of ``image`` (one pyramid level of a frame) inside ``polygon``
    (full-resolution continuous coordinates) into a :class:`Template`.

    ``weight_map(x0, y0, w, h)`` returns the (h, w) per-pixel weight of the level crop
    starting at pixel ``(x0, y0)`` (1 = the feature's own pixel, 0 = background or a
    nearer feature, grown by a safety margin).  ``cover_map`` (same form) is that
    weight without the margin (the template's ``cover``; default ``weight_map``), and
    ``unhidden_map`` the weight with no nearer feature at all (its ``full_weight``;
    default the cover's).  With ``keep_hidden`` the points a nearer feature hides are
    kept too, with weight and cover 0, to be filled in from later frames where they
    show (:meth:`_Tracker._grow`), and the normalisation is the whole part's, so it does
    not change as they are.  At most ``max_points`` seen points are kept (a regular
    subsample: LK's precision grows only as the square root of the count, its cost
    linearly).  Returns None when fewer than 12 usable pixels remain.
    """
    s = 0.5 ** level
    H, W = image.shape
    poly = np.asarray(polygon, np.float64) * s
    if _thickness(poly) < 2.0:
        # thinner than two pixels at this level: every pixel is a blend with whatever
        # is behind, which moves differently; the level would only mislead
        return None
    x0 = max(int(np.floor(poly[:, 0].min())) - 1, 1)
    y0 = max(int(np.floor(poly[:, 1].min())) - 1, 1)
    x1 = min(int(np.ceil(poly[:, 0].max())) + 2, W - 1)
    y1 = min(int(np.ceil(poly[:, 1].max())) + 2, H - 1)
    if x1 - x0 < 2 or y1 - y0 < 2:
        return None
    box = (x0, y0, x1 - x0, y1 - y0)
    inside = fill_polygons([poly], (y1 - y0, x1 - x0), 1.0, (x0, y0))
    # the polygon's core (less its rim) is what the score counts: a pixel on the
    # outline (a 4-neighbour outside) is a blend, through the anti-aliasing and the
    # pyramid's smoothing, with whatever is behind the part, which changes as it moves
    # (a limb over the background at the key, over the body later), so it would vote
    # against the right place; the alignment keeps it (over an unchanging background
    # the outline is what fixes a plain part)
    core = cv2.erode(inside, _CROSS)
    if core.sum() < 12:
        core = inside
    inside, core = inside.astype(np.float32), core.astype(np.float32)
    mask = inside * weight_map(*box) if weight_map is not None else inside
    cover = core * (cover_map(*box) if cover_map is not None else mask)
    unhidden = inside * unhidden_map(*box) if unhidden_map is not None else inside * cover
    ys, xs = np.nonzero((unhidden if keep_hidden else mask) > 0.05)
    n_seen = int((mask[ys, xs] > 0.05).sum())
    if n_seen < 12:
        return None
    # the share of the part's core the template sees (before subsampling)
    cover_sum = float(cover[cover > 0.05].sum())
    core_unhidden = core * unhidden
    seen_share = cover_sum / max(float(core_unhidden[core_unhidden > 0.05].sum()),
                                 cover_sum, 1e-12)
    # at most ``max_points`` seen points (hidden ones kept at the same density)
    limit = max_points if not keep_hidden else int(np.ceil(max_points * len(xs) / n_seen))
    if len(xs) > limit:
        keep = np.linspace(0, len(xs) - 1, limit).round().astype(int)
        ys, xs = ys[keep], xs[keep]
    crop = image[y0 - 1:y1 + 1, x0 - 1:x1 + 1]
    gx = cv2.Sobel(crop, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8)[1:-1, 1:-1]
    gy = cv2.Sobel(crop, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8)[1:-1, 1:-1]
    pts = np.stack([xs + x0 + 0.5, ys + y0 + 0.5], -1).astype(np.float64)
    w = mask[ys, xs].astype(np.float64)
    w[w <= 0.05] = 0.0
    c = cover[ys, xs].astype(np.float64)
    c[c <= 0.05] = 0.0
    is_core = core[ys, xs] > 0
    wn = unhidden[ys, xs].astype(np.float64) if keep_hidden else w
    centre = (pts * wn[:, None]).sum(0) / wn.sum()
    radius = float(np.sqrt((wn * ((pts - centre) ** 2).sum(1)).sum() / wn.sum())) + 1e-6
    v = (pts - centre) / radius
    grad = np.stack([gx[ys, xs], gy[ys, xs]], -1).astype(np.float64) * radius
    steepest = steepest_descent(grad, v, model)
    full = (wn * is_core).sum() if keep_hidden else c.sum() / max(seen_share, 1e-12)
    return Template(pts, image[ys + y0, xs + x0].astype(np.float64), w, steepest,
                    centre, radius, c, float(full), is_core)


def seen_part(tpl: Template | None) -> Template | None:
    """The points of a ``keep_hidden`` template seen so far: the template
    :func:`align_template` uses; None under 12 points with weight."""
    if tpl is None:
        return None
    ok = (tpl.weights > 0.05) | (tpl.cover > 0.05)
    if (tpl.weights > 0.05).sum() < 12:
        return None
    return Template(tpl.points[ok], tpl.values[ok], tpl.weights[ok], tpl.steepest[ok],
                    tpl.centre, tpl.radius, tpl.cover[ok], tpl.full_weight,
                    None if tpl.core is None else tpl.core[ok], tpl.scale_hold)


def _homography_jacobian(H, u) -> np.ndarray:
    """d(H u)/du (2x2) of a 3x3 warp at the point ``u``."""
    if H[2, 0] == 0.0 and H[2, 1] == 0.0 and H[2, 2] == 1.0:
        return H[:2, :2]              # affine: the same, without the division
    x = np.array([u[0], u[1], 1.0])
    w = H[2] @ x
    q = (H[:2] @ x) / w
    return (H[:2, :2] - np.outer(q, H[2, :2])) / w


def _thickness(p) -> float:
    """A polygon's typical width: twice its area over its perimeter (w for a long
    w-wide strip)."""
    per = float(np.linalg.norm(_next_vertices(p) - p, axis=1).sum())
    return 2 * abs(_area(p)) / per if per > 0 else 0.0


def _solve(A: np.ndarray, b: np.ndarray):
    """``(x, singular)``: the solution of ``A x = b`` by LAPACK's ``gesv`` (LU with
    partial pivoting, what np.linalg.solve calls), and whether ``A`` was singular
    (np.linalg.solve would raise).  Called directly because np.linalg.solve's checks
    cost four times the solve of the alignment's 4x4 system."""
    _, _, x, info = _gesv(A, b)
    return x, info > 0


def _sample(image: np.ndarray, pts: np.ndarray, interp=cv2.INTER_LINEAR) -> np.ndarray:
    """``image`` at continuous points ``pts`` (N, 2) (pixel centres at +0.5), NaN
    outside: (N,)."""
    m = (pts - 0.5).astype(np.float32)
    n = len(m)
    if n == 0:
        return np.empty(0, np.float32)
    # (in rows of up to SAMPLE_ROW points, not N rows of one: the same interpolation
    # at twice the speed, remap splitting its work by rows; and a map must be under
    # 32767 on a side)
    if n > SAMPLE_ROW:
        m = np.concatenate([m, np.full((-n % SAMPLE_ROW, 2), -10.0, np.float32)])
    m = m.reshape(max(1, -(-n // SAMPLE_ROW)), -1, 2)
    return cv2.remap(image, m, None, interp, borderMode=cv2.BORDER_CONSTANT,
                     borderValue=np.nan).reshape(-1)[:n]


#: the most points :func:`_sample` reads in one row of its map
SAMPLE_ROW = 8192


def weighted_zncc(a: np.ndarray, b: np.ndarray, w: np.ndarray) -> float:
    """Weighted zero-mean normalised cross-correlation of two samples (-1..1)."""
    sw = w.sum()
    if sw <= 0:
        return 0.0
    am, bm = (w * a).sum() / sw, (w * b).sum() / sw
    da, db = a - am, b - bm
    den = np.sqrt((w * da * da).sum() * (w * db * db).sum())
    return float((w * da * db).sum() / den) if den > 1e-12 else 0.0


@dataclass
class Alignment:
    warp: np.ndarray          # 3x3, template coordinates -> target (full resolution)
    zncc: float               # correlation of template and aligned target, -1..1
    visible: float            # share of the template's weight that landed usable
    converged: bool
    #: share of the template's unhidden weight that landed on the frame's subject (not
    #: on pixels matching the clean plate; 1 without one)
    clear: float = 1.0

    def score(self, silhouette: float = 0.0) -> float:
        """The confidence: correlation times the visible share (full marks from one
        half), times the share landed clear of the background to the ``silhouette``."""
        return float(np.clip(self.zncc, 0, 1) * min(1.0, self.visible / 0.5)
                     * self.clear ** silhouette)


def align_template(templates: list, target: list, H0: np.ndarray, model: str,
                   occluder=None, iterations: int = 20, eps: float = 0.02,
                   coarsest: int | None = None, anchors=(), stiffness: float = 0.3,
                   start: Alignment | None = None) -> Alignment:
    """Inverse-compositional Lucas-Kanade of a template pyramid onto a target pyramid.

    ``templates[l]`` is the :class:`Template` at level ``l`` (None: skip the level),
    ``target[l]`` the target frame's luma at level ``l``, ``H0`` the starting warp
    (full-resolution template -> target coordinates).  Minimises over the warp ``W``
    and a gain/bias ``(g, c)``

        sum_i  w_i rho( I(W(x_i)) - g T(x_i) - c )

    with Tukey's biweight ``rho`` (scale from the residuals' MAD), coarse to fine; the
    update is ``W <- W o D(dp)^-1``, ``dp = (S^T R S)^-1 S^T R r`` with the
    precomputed steepest-descent images ``S`` (Baker & Matthews 2004, section 3.2, with
    robust weights ``R``).  The gain/bias absorbs exposure and shading changes.
    ``occluder(level, points)`` returns 1 where target points are covered by something
    nearer (they get weight 0).  ``eps`` is the convergence step in level pixels;
    ``coarsest`` the coarsest level used (from a good start, coarse levels, where thin
    parts blur into what is behind them, can only pull it away).  The result is never
    worse than the start: if the score at the finest level dropped, the start is
    returned.

    ``anchors`` are ``(point, target)`` pairs (full resolution): a joint ``point`` of
    the template that should land on ``target`` (where the neighbouring part, already
    tracked, puts that joint).  Each adds ``lambda |W(point) - target|^2`` to the
    cost, linearised like the image term (``lambda`` = ``stiffness`` times the image
    term's curvature per unit of the anchor's): the parts are joined, so a thin part
    with little texture (a forearm, black shorts) is held at its joint instead of
    rotating freely (thesis 7.3: the doll's physical constraints refine the tracks).
    With anchors the start guard is off (the anchor cost is part of the objective).
    ``start``: the start's score (this function with ``iterations=0`` and the same
    arguments), when the caller has it already.  With a clean plate the occluder's
    ``silhouette`` power of the share landed clear of the background
    (:attr:`Alignment.clear`) is part of the score the start is guarded with.
    """
    H = np.asarray(H0, np.float64).copy()
    levels = [l for l in range(len(templates)) if templates[l] is not None and l < len(target)
              and (coarsest is None or l <= coarsest)]
    if iterations > 0 and levels and not anchors and start is None:
        start = align_template(templates, target, H0, model, occluder, 0, eps, coarsest)
    # the share landed clear of the background counts where the occluder knows it
    sil = getattr(occluder, "silhouette", 0.0) if getattr(occluder, "bg_at", None) else 0.0
    result_vis, result_zncc, result_clear, converged = 0.0, 0.0, 1.0, False
    for level in sorted(levels, reverse=True):
        tpl, img = templates[level], target[level]
        Hl = level_warp(H, level)
        N = np.array([[1 / tpl.radius, 0, -tpl.centre[0] / tpl.radius],
                      [0, 1 / tpl.radius, -tpl.centre[1] / tpl.radius], [0, 0, 1]])
        Ninv = np.array([[tpl.radius, 0, tpl.centre[0]], [0, tpl.radius, tpl.centre[1]],
                         [0, 0, 1.0]])
        probe = tpl.points[:: max(1, tpl.size // 50)]   # the convergence test's points
        occ_w = None
        # (what does not change with the iterations, once per level: the loop runs a
        # few hundred thousand times a shot, and its arrays are small)
        least = max(0.2 * tpl.weights.sum(), 8)     # weight under which it stops
        held = []
        for point, goal in anchors:
            ua = np.asarray(point, np.float64) * 0.5 ** level
            ya = np.asarray(goal, np.float64) * 0.5 ** level
            Jw = tpl.radius * _warp_jacobian(((ua - tpl.centre) / tpl.radius)[None], model)[0]
            held.append((ua, ya, Jw))
        # (np.add.reduce, not .sum(): the same pairwise sum without the method's
        # Python wrapper, on arrays small enough for it to show)
        total = np.add.reduce
        for it in range(iterations):
            q = apply_warp(Hl, tpl.points)
            vals = _sample(img, q)
            finite = np.isfinite(vals)
            # (a warp inside the frame, the usual case, samples every point: the
            # masking is skipped, the values are the same)
            every = finite.all()
            w = tpl.weights if every else tpl.weights * finite
            if occluder is not None and (it == 0 or it % 5 == 0):
                occ_w = 1.0 - occluder(level, q)
            if occ_w is not None:
                w = w * occ_w
            sw = total(w)
            if sw < least:
                break
            if not every:
                vals = np.where(finite, vals, 0.0)
            tm, im = total(w * tpl.values) / sw, total(w * vals) / sw
            dv = tpl.values - tm
            vt = total(w * (dv * dv))
            gain = float(total(w * dv * (vals - im)) / vt) if vt > 1e-12 else 1.0
            gain = min(max(gain, 0.3), 3.0)
            r = vals - (gain * dv + im)
            # scale of the inliers' residuals: the mean absolute residual (1.25 sigma for
            # Gaussian noise) is as good a start for Tukey's weights as the MAD, and
            # needs no sort
            inl = np.abs(r[w > 0])
            sigma = 1.2533 * (total(inl) / len(inl)) + 1e-4
            u = r / (4.685 * sigma)
            # Tukey's weight (1 - u^2)^2 inside |u| < 1, 0 outside (u is finite here)
            tukey = 1.0 - u * u
            np.maximum(tukey, 0.0, out=tukey)
            tukey *= tukey
            rw = w * tukey
            Sd = tpl.steepest * gain
            A = Sd.T @ (Sd * rw[:, None])
            b = Sd.T @ (rw * r)
            for ua, ya, Jw in held:
                wa = apply_warp(Hl, ua[None])[0]
                # d W(u_new)/d dp at the anchor: W o Ninv o D^-1 o N, D^-1 ~ 1 - J dp
                Ja = _homography_jacobian(Hl, ua) @ Jw
                JJ = Ja.T @ Ja
                lam = stiffness * A.trace() / max(JJ.trace(), 1e-12)
                A = A + lam * JJ
                b = b + lam * Ja.T @ (wa - ya)
            if tpl.scale_hold > 0:
                A, b = _hold_scale(A, b, Hl, model, tpl.scale_hold)
            ridge = 1e-9 * A.trace()
            for i in range(len(b)):
                A[i, i] += ridge
            dp, singular = _solve(A, b)
            if singular:
                break
            D = Ninv @ _delta_matrix(dp, model) @ N
            Hl = Hl @ invert_warp(D)
            Hl /= Hl[2, 2]
            step = np.abs(apply_warp(D, probe) - probe).max()
            if step < eps:
                converged = True
                break
        H = level_warp(Hl, -level)
        H /= H[2, 2]
    # the score, at the finest level used
    if levels:
        level = min(levels)
        tpl, img = templates[level], target[level]
        q = apply_warp(level_warp(H, level), tpl.points)
        vals = _sample(img, q)
        w = tpl.weights * np.isfinite(vals)
        if occluder is not None:
            w = w * (1.0 - occluder(level, q))
        # the share of the part seen and matched: a template that lost most of the
        # part to nearer features at the key is not trusted for what it cannot see
        cover = (tpl.cover if tpl.cover is not None else tpl.weights) * np.isfinite(vals)
        if hasattr(occluder, "visibility"):
            bg, unhidden, unhidden_clear = occluder.visibility(level, q)
            shown, shown_clear = bg * unhidden, bg * unhidden_clear
            if sil > 0:
                result_clear = clear_share(cover, bg, unhidden)
        elif occluder is not None:
            shown = shown_clear = 1.0 - occluder(level, q)
        else:
            shown = shown_clear = 1.0
        result_vis = float((cover * shown).sum() / max(cover.sum(), tpl.full_weight, 1e-12))
        # correlated over the points that show, clear of the nearer parts' blended
        # outlines (the few points the safety margin leaves would mean nothing)
        wz = w if tpl.cover is None else cover * shown_clear
        result_zncc = weighted_zncc(tpl.values, np.nan_to_num(vals), wz)
        result = Alignment(H, result_zncc, result_vis, converged, result_clear)
        if iterations > 0 and not anchors and result.score(sil) < start.score(sil):
            return start
        return result
    return Alignment(H, result_zncc, result_vis, converged)


def warp_scale(H: np.ndarray) -> float:
    """The scale of the warp ``H``'s linear part: the square root of its determinant's
    magnitude (a similarity's uniform scale; an area ratio's root otherwise)."""
    return float(np.sqrt(abs(np.linalg.det(np.asarray(H)[:2, :2]))))


def _hold_scale(A, b, H, model: str, weight: float):
    """The LK normal equations ``A dp = b`` with a prior holding the scale of the warp
    ``H`` (key template -> target) to 1, the key's: the term
    ``lambda (log s(H o D(dp)^-1))^2`` linearised as
    ``log s(H o D^-1) ~ log s(H) - g.dp``, with ``s`` = :func:`warp_scale` and ``g``
    the increment's scale direction (similarity: its
    scale parameter; affine and perspective: half the diagonal's sum).  ``lambda`` is
    ``weight`` times the image term's curvature (its trace) per unit of ``g``, the
    anchors' convention (docs/tracking.md, step 8)."""
    g = np.zeros(len(b))
    if model == "similarity":
        g[2] = 1.0
    else:
        g[0] = g[4] = 0.5
    s = warp_scale(H) or 1.0
    lam = weight * np.trace(A) / float(g @ g)
    return A + lam * np.outer(g, g), b + lam * g * np.log(s)


def at_key_scale(H: np.ndarray, polygon: np.ndarray) -> np.ndarray:
    """The warp ``H`` (key -> frame) with its scale set back to the key's, about where
    it puts the ``polygon``'s centroid: a start for the trunk, whose own alignment is
    held to that scale (:func:`_hold_scale`) and would otherwise lose to a start of
    another scale on the texture's say alone."""
    s = warp_scale(H)
    if not np.isfinite(s) or s <= 0:
        return H
    c = apply_warp(H, polygon).mean(axis=0)
    S = np.array([[1 / s, 0, c[0] * (1 - 1 / s)], [0, 1 / s, c[1] * (1 - 1 / s)], [0, 0, 1]])
    return S @ H


# ----------------------------------------------------------------------------- sequence


def smoothstep(x):
    x = np.clip(x, 0.0, 1.0)
    return x * x * (3 - 2 * x)


def colour_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """The Euclidean distance of RGB colours ``a`` and ``b`` (..., 3) per pixel (the
    tracker's display-referred frames and plate, :func:`frame_display_rgb`, are always
    three channels).  The squares are added channel by channel, in the order
    ``sum(-1)`` adds them (the same values): numpy's reduction over a last axis of
    three was ten times the cost of the two additions, on every frame's background
    test."""
    q = a - b
    q *= q
    return np.sqrt(q[..., 0] + q[..., 1] + q[..., 2])


def background_weight(display_rgb: np.ndarray, background: np.ndarray, tolerance: float,
                      untrusted: np.ndarray | None = None):
    """Per-pixel weight (H, W) float32: 0 where the frame matches the static background
    (colour distance under ``2 tolerance``), 1 from ``4 tolerance``, smooth between.

    A rough roto takes in background; those pixels would pull a moving part back to
    where the background is (TRACKING_NOTES: thin limbs left behind), so they get no
    vote.  ``tolerance`` is the typical colour difference of background pixels from the
    clean plate (noise, grain, compression): see :func:`background_tolerance`.
    ``untrusted`` (same crop, 0..1; None: nowhere) is where the clean plate itself is
    not to be believed (:func:`plate_background`): there no pixel is taken for
    background.
    """
    d = colour_distance(np.asarray(display_rgb, np.float32), background)
    w = smoothstep((d - 2 * tolerance) / (2 * tolerance)).astype(np.float32)
    if untrusted is not None:
        w = w + untrusted * (1.0 - w)
    return w


def background_weight_of(frames_rgb, background, tolerance: float, untrusted=None):
    """``fn(t, x0, y0, x1, y1)``: :func:`background_weight` of frame ``t`` over a
    full-resolution crop (zero outside the frame), what the trackers' ``bg_weight``
    takes; ``background``, ``tolerance`` and ``untrusted`` as
    :func:`plate_background` returns them."""
    plate = LazyTiles.of(background)

    def fn(t, x0, y0, x1, y1):
        return background_weight(
            _crop(frames_rgb[t], x0, y0, x1, y1), plate.crop(x0, y0, x1, y1),
            tolerance, None if untrusted is None else _crop(untrusted, x0, y0, x1, y1))
    return fn


def background_tolerance(frames_rgb, background, clear_masks) -> float:
    """Median colour distance of the frames' clear (background) pixels from the clean
    plate: the noise floor the background test scales with (at least 1/255)."""
    ds = []
    # every 4th pixel both ways is plenty for a median
    plate = LazyTiles.of(background).subsampled(4)
    for rgb, clear in zip(frames_rgb, clear_masks):
        d = colour_distance(rgb[::4, ::4].astype(np.float32), plate)
        ds.append(d[clear[::4, ::4]])
    d = np.concatenate(ds) if ds else np.zeros(1)
    return max(float(np.median(d)) if len(d) else 0.0, 1.0 / 255)


def estimate_background(frames_rgb, polygons_per_frame, dilate: int, samples: int = 25,
                        lazy: bool = False):
    """A clean plate (H, W, 3) display-referred: the temporal median over frames where
    no (dilated) tracked polygon covers the pixel (the method of
    retexture.background_plate, on the tracker's own first-pass polygons; without its
    ``still`` test, which took the real shot from 8.0 / 15.8 px to 8.6 / 28.4 px with
    8% lost, one run, docs/tracking.md).  Where no sampled frame is clear it is 0, not
    inpainted: :func:`plate_background` never trusts the plate there (it was clear in
    under ``MIN_CLEAR_SHARE`` of the samples), so an inpainted value would never be
    read, and at 1920x1080 the inpainting was a quarter of this function's time.
    Also returns the clear masks of the sampled frames and their indices.  With
    ``lazy`` the plate is a :class:`MedianPlate`, computed where it is read."""
    pick = spaced_indices(len(frames_rgb), samples)
    Hh, Ww = frames_rgb[0].shape[:2]
    clear = np.empty((len(pick), Hh, Ww), bool)
    kernel = cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * dilate + 1, 2 * dilate + 1))
    def sample(s):
        # (drawn and grown in the polygons' box only, with room for the growth: the
        # same mask as the whole frame's, where the full frame's raster and dilation
        # by the ellipse were 6% of the two-pass tracker's time at 1920x1080)
        polys = drawable_polygons(polygons_per_frame(pick[s]))
        clear[s] = True
        if not polys:
            return
        pts = np.vstack(polys)
        x0, y0 = (max(int(v), 0) for v in np.floor(pts.min(0)) - dilate - 3)
        x1, y1 = np.ceil(pts.max(0)) + dilate + 4
        x1, y1 = min(int(x1), Ww), min(int(y1), Hh)
        if x1 <= x0 or y1 <= y0:
            return
        m = fill_polygons(polys, (y1 - y0, x1 - x0), 1.0, (x0, y0))
        clear[s, y0:y1, x0:x1] = cv2.dilate(m, kernel) == 0
    thread_map(sample, range(len(pick)))
    # the samples rounded to float16, as the float16 stack of them all this replaced
    # held them: in float32 the synthetic walker behind a post tracked to 0.503-0.519 px
    # over four runs against 0.484-0.488 (one part-frame's choice flipped, no better
    # plate), and the real shot's p90 to 14.2-15.7 px against 13.9-14.5
    sampled = [frames_rgb[i] for i in pick]
    if lazy:
        return MedianPlate(sampled, clear, rounding=np.float16), clear, pick
    med, _ = masked_temporal_median(sampled, clear, rounding=np.float16)
    return med, clear, pick


class LazyTiles:
    """An ``(H, W)`` or ``(H, W, C)`` float32 map computed tile by tile (``tile`` px,
    default ``BG_TILE``) where a crop first asks: ``compute(x0, y0, x1, y1)`` gives it
    over a box, and a run of missing tiles along a tile row is one call.  For maps
    whose pixels depend on nothing beside them (a background weight, a per-pixel
    median), so any tiling gives the whole map's values."""

    def __init__(self, shape, compute, tile: int | None = None, whole=None):
        self.compute, self.tile, self.shape = compute, int(tile or BG_TILE), tuple(shape)
        H, W = self.shape[:2]
        # (``whole``: the map already computed, every tile done)
        self.full = np.zeros(self.shape, np.float32) if whole is None else whole
        self.done = np.full((-(-H // self.tile), -(-W // self.tile)), whole is not None)
        self._lock = threading.Lock()

    @classmethod
    def of(cls, image) -> "LazyTiles":
        """``image`` as :class:`LazyTiles`: itself if it is one, else the whole array
        (float32), so a plate given and one estimated lazily are read alike."""
        if isinstance(image, LazyTiles):
            return image
        whole = np.asarray(image, np.float32)
        return LazyTiles(whole.shape, None, whole=whole)

    def subsampled(self, step: int) -> np.ndarray:
        """The map at every ``step``-th pixel both ways (``map[::step, ::step]``)."""
        return np.asarray(self)[::step, ::step]

    def _runs(self, x0, y0, x1, y1) -> list[tuple[int, int, int]]:
        """The runs ``(tile row, first tile, end tile)`` not yet computed under a box."""
        H, W = self.shape[:2]
        n = self.tile
        cx0, cy0, cx1, cy1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
        if cx1 <= cx0 or cy1 <= cy0:
            return []
        runs = []
        c0, c1 = cx0 // n, (cx1 - 1) // n + 1
        for r in range(cy0 // n, (cy1 - 1) // n + 1):
            todo = np.nonzero(~self.done[r, c0:c1])[0]
            if len(todo):
                runs.append((r, c0 + int(todo[0]), c0 + int(todo[-1]) + 1))
        return runs

    def _fill(self, run) -> None:
        r, a, b = run
        H, W = self.shape[:2]
        n = self.tile
        X0, Y0, X1, Y1 = a * n, r * n, min(W, b * n), min(H, (r + 1) * n)
        self.full[Y0:Y1, X0:X1] = self.compute(X0, Y0, X1, Y1)
        self.done[r, a:b] = True

    def prepare(self, boxes) -> None:
        """Compute, on :func:`.threads.thread_map`'s threads, the tiles under ``boxes``
        ``(x0, y0, x1, y1)``."""
        tiles = np.zeros_like(self.done)
        for x0, y0, x1, y1 in boxes:
            for r, a, b in self._runs(int(x0), int(y0), int(x1), int(y1)):
                tiles[r, a:b] = True
        runs = []
        for r in range(tiles.shape[0]):
            cols = np.nonzero(tiles[r])[0]
            if len(cols):
                # (contiguous runs: one call each)
                for run in np.split(cols, np.nonzero(np.diff(cols) > 1)[0] + 1):
                    runs.append((r, int(run[0]), int(run[-1]) + 1))
        with self._lock:
            thread_map(self._fill, runs)

    def _compute(self, x0, y0, x1, y1) -> None:
        """The tiles under a box computed, if they were not."""
        with self._lock:
            for run in self._runs(x0, y0, x1, y1):
                self._fill(run)

    def crop(self, x0, y0, x1, y1) -> np.ndarray:
        """The map over a full-resolution box (zero outside the frame), as ``_crop``."""
        self._compute(x0, y0, x1, y1)
        return _crop(self.full, x0, y0, x1, y1)

    def at(self, xy: np.ndarray) -> np.ndarray:
        """The map at the pixels ``xy`` (N, 2) int, all inside it: what a crop round
        them holds there, without the crop (the occluders look a part's points up a
        few times in each alignment)."""
        (X0, Y0), (X1, Y1) = xy.min(0), xy.max(0) + 1
        self._compute(int(X0), int(Y0), int(X1), int(Y1))
        return self.full[xy[:, 1], xy[:, 0]]

    def __array__(self, dtype=None, copy=None):
        H, W = self.shape[:2]
        self.prepare([(0, 0, W, H)])
        return self.full if dtype is None else self.full.astype(dtype)


class MedianPlate(LazyTiles):
    """The clean plate :func:`estimate_background` estimates (the masked temporal
    median of the sampled frames) as :class:`LazyTiles`, bit for bit the whole frame's
    (:func:`.retexture.masked_median_box`).

    The tracker reads the plate only round the parts (:func:`background_weight_of`)
    and at every 4th pixel for its noise floor (:meth:`subsampled`); on
    benchmarks/track_speed.py (1920x1080, ten parts over 42% of the tiles) the whole
    median was a quarter of the two-pass tracker's CPU time.  ``np.asarray`` gives the
    whole plate.  It holds the sampled frames (the tracker keeps them anyway) and their
    clear masks (25 bytes a pixel for 25 samples) until the second pass is done.
    """

    def __init__(self, samples, clear: np.ndarray, rounding=None, tile: int | None = None):
        self.samples, self.clear, self.rounding = samples, clear, rounding
        self._sub: dict[int, np.ndarray] = {}
        super().__init__(samples[0].shape, self._median, tile)

    def _median(self, x0, y0, x1, y1) -> np.ndarray:
        return masked_median_box(self.samples, self.clear, y0, y1, x0, x1,
                                 rounding=self.rounding)

    def subsampled(self, step: int) -> np.ndarray:
        """The plate at every ``step``-th pixel both ways (``plate[::step, ::step]``),
        without computing the rest of it."""
        if step not in self._sub:
            H = self.shape[0]
            self._sub[step] = masked_median_box(self.samples, self.clear, 0, H, 0, None,
                                                step=step, rounding=self.rounding)
        return self._sub[step]


@dataclass
class TrackResult:
    polygons: dict     # name -> (T, V, 2)
    confidence: dict   # name -> (T,)


def _velocity_prediction(history):
    """Constant-velocity guess of the next warp from the last two (similarity-ish)."""
    if len(history) >= 2 and history[-2] is not None and history[-1] is not None:
        G = history[-1] @ invert_warp(history[-2])
        return G @ history[-1]
    return history[-1]


#: how far apart (times the smaller part's size) two parts may put a joint the roto
#: does not confirm and still be hinged there in a sweep (_Tracker._hinge)
HINGE_TOLERANCE = 0.25


class _Tracker:
    """A sweep over a sequence, all features at once (see track_features), and the
    key templates it grows; the sweep the other way runs on a :meth:`fork`."""

    def __init__(self, pyramids, keys, layers, model, levels, bg_weight,
                 min_confidence, max_points, occlusion_dilate, drift_tolerance=0.5,
                 trunk_scale: float = 0.0, silhouette: float = 1.0):
        self.drift_tolerance = drift_tolerance
        self.silhouette = silhouette
        self.key_coarsest = 1
        self.pyr = pyramids
        self.keys, self.layers, self.model = keys, layers, model
        self.levels, self.bg_weight = levels, bg_weight
        self.min_confidence, self.max_points = min_confidence, max_points
        self.occlusion_dilate = occlusion_dilate
        self.T = len(pyramids)
        # bigger parts first: a big part is followed most reliably, and its motion and
        # joints then guide its small neighbours (nearer parts not yet tracked at a
        # frame mask with their predicted polygons)
        first = {f: keys[f][min(keys[f])] for f in keys}
        self.order = sorted(keys, key=lambda f: -abs(_area(first[f])))
        self.neighbours = feature_neighbours(keys)
        self.joints = feature_joints(keys, self.neighbours)
        # pairs the roto shows touching at two or more keys: joints (see _hinge)
        self.confirmed = {frozenset((f, g)) for (f, g, k) in self.joints
                          if sum((f, g, j) in self.joints for j in keys[f]) >= 2}
        self._size = {f: max(_radius(first[f]), 1.0) for f in keys}
        self.trunk = trunk_of(self.joints, self.order)
        self.trunk_scale = trunk_scale
        self.joint_slack = 0.1
        self.grow_confidence = 0.5 * (1 + min_confidence)
        self._own_state()

    def _own_state(self):
        """What a sweep grows and caches, empty: each tracker (and :meth:`fork`) has
        its own."""
        self._hinge_obs = {}       # (f, g, key) -> [count, f's warps, g's warps] this sweep
        self._hinge_fit = {}       # (f, g, key) -> (observations used, pivot, held)
        self._key_templates = {}   # (feature, key) -> per level the template used
        self._whole = {}           # (feature, key) -> per level all the part's points
        self._bg_maps = {}         # frame -> its background weight map
        self._match = {}           # feature -> the correlation of its result at this frame

    # -- masks (computed on crops: a full-resolution raster per feature and frame
    #    would cost more than the alignment itself at 1920x1080)
    def nearer_mask(self, polys_t, feature):
        """The features nearer than ``feature`` at a frame, as a :class:`NearerMask`."""
        lay = self.layers[feature]
        near = [p for g, p in polys_t.items() if self.layers[g] > lay and p is not None]
        return NearerMask(near, self.occlusion_dilate) if near else None

    def _bg_at(self, t):
        """Frame ``t``'s background weight map (:class:`LazyTiles`), computed tile by
        tile where a crop or lookup first asks (the last few frames kept): the parts
        cover a few percent of a frame, and the whole map cost a tenth of the
        tracker's time at 1920x1080."""
        if self.bg_weight is None:
            return None
        if t not in self._bg_maps:
            if len(self._bg_maps) >= 3:
                self._bg_maps.pop(next(iter(self._bg_maps)))
            self._bg_maps[t] = LazyTiles(
                self.pyr[t][0].shape, lambda x0, y0, x1, y1: self.bg_weight(t, x0, y0, x1, y1))
        return self._bg_maps[t]

    def _bg_crop(self, t):
        """Frame ``t``'s background weight as ``fn(x0, y0, x1, y1)`` (a crop), what
        :func:`level_weight_map` takes, or None."""
        tiles = self._bg_at(t)
        return None if tiles is None else tiles.crop

    def templates(self, t, polygon, nearer, keep_hidden=False):
        bg_t = self._bg_crop(t)
        out = []
        memo = {}
        for level in range(min(self.levels, len(self.pyr[t]))):
            out.append(build_template(self.pyr[t][level], polygon, level, self.model,
                                      level_weight_map(level, bg_t, nearer, memo),
                                      self.max_points,
                                      level_weight_map(level, bg_t, _exact(nearer), memo),
                                      level_weight_map(level, bg_t, None, memo),
                                      keep_hidden))
        # a level whose template is tiny gives no reliable step: keep the finest ones
        return out

    def occluder(self, nearer, t=None):
        bg_t = None if t is None else self._bg_at(t)
        return None if nearer is None and bg_t is None else \
            _Occluder(nearer, bg_t, self.silhouette)

    def score(self, a: Alignment) -> float:
        """The confidence reported, and what the loss threshold applies to."""
        return a.score()

    def rank(self, a: Alignment) -> float:
        """What candidate warps are chosen by: the score times the share of the
        template landed clear of the background, to the ``silhouette`` power."""
        return a.score(self.silhouette)

    # -- a sweep
    def sweep(self, order, progress=None):
        """Track every feature along frame indices ``order`` (ascending or descending),
        restarting at each key frame met.  Returns per feature ``(T, V, 2)`` polygons
        and ``(T,)`` confidences (NaN where the sweep has no estimate)."""
        polys = {f: np.full((self.T,) + self.keys[f][next(iter(self.keys[f]))].shape, np.nan)
                 for f in self.keys}
        conf = {f: np.full(self.T, np.nan) for f in self.keys}
        state = {f: None for f in self.keys}   # dict(ref, H history, lost, last)
        prev_t = None
        self._hinge_obs, self._hinge_fit = {}, {}
        for t in (progress(order) if progress else order):
            polys_t = {}
            motion = {}   # feature -> its image motion from the previous frame to t
            predicted = {f: apply_warp(_velocity_prediction(st["hist"]), self.keys[f][st["ref"]])
                         for f, st in state.items() if st is not None and not st["lost"]}
            for f in self.order:
                key = self.keys[f]
                if t in key:
                    state[f] = dict(ref=t, hist=[np.eye(3)], lost=False, good=np.eye(3))
                    polys[f][t] = key[t]
                    conf[f][t] = 1.0
                    polys_t[f] = key[t]
                    continue
                st = state[f]
                if st is None:
                    polys_t[f] = None
                    continue
                P = self.keys[f][st["ref"]]
                nearer_t = self.nearer_mask({**predicted, **polys_t}, f)
                occ = self.occluder(nearer_t, t)
                if not st["lost"]:
                    Hp = st["hist"][-1]
                    Hstart = _velocity_prediction(st["hist"])
                    # frame-to-frame: the previous frame's own pixels, similar blur and
                    # shading, find the big motion; the key then removes the drift
                    prev_poly = apply_warp(Hp, P)
                    prev_near = self.nearer_mask(self._prev_polys, f) if prev_t is not None else None
                    ptpl = self.templates(prev_t, prev_poly, prev_near)
                    G0 = Hstart @ invert_warp(Hp)
                    chain = align_template(ptpl, self.pyr[t], G0, self.model, occ)
                    Hc = chain.warp @ Hp
                    starts = [Hc, Hstart]
                    base = Hp
                else:
                    # lost: look again where it was, and where its last motion
                    # would have carried it by now
                    st["drift"] = st.get("vel", np.eye(3)) @ st.get("drift", st["good"])
                    starts = [st["good"], st["drift"]]
                    base = st["good"]
                # the parts are joined: a neighbour's motion at this frame (already
                # tracked: bigger parts go first) is the guess for a fast thin part
                for g in self.neighbours[f]:
                    if g in motion:
                        starts.append(motion[g] @ base)
                ktpl = self._key_template(f, st["ref"])
                anchors = self._anchors(f, t, state, polys_t)
                if not st["lost"]:
                    starts += self._hinged_starts(t, anchors, starts[0], ktpl, occ)
                elif anchors:
                    # a lost part that a tracked neighbour holds by its joint is looked
                    # for again only hung from that joint (_joined, below): searched
                    # freely, a fast limb lost for a frame was picked up on the other
                    # limb, the same skin or stripes (the walker's forearms)
                    starts = []
                if f == self.trunk and self.trunk_scale > 0:
                    starts = [at_key_scale(H0, P) for H0 in starts]
                best = None
                # the chain and the constant-velocity guess both tried when they
                # disagree: the chain's coarse levels can slide a striped or plain part
                # along itself by a period, and the key then matches there almost as well
                n_first = 2 if (len(starts) > 1 and np.linalg.norm(
                    apply_warp(starts[0], P) - apply_warp(starts[1], P), axis=1).mean() > 1.0) \
                    else 1
                # (a part lost is looked for at any turn: it may have swung on)
                turn = None if st["lost"] else MAX_TURN_PER_FRAME
                for i_start, H0 in enumerate(starts):
                    if not _plausible(H0, P, st["good"], turn):
                        continue
                    at0 = align_template(ktpl, self.pyr[t], H0, self.model, occ,
                                         iterations=0, coarsest=self.key_coarsest)
                    # (not lost: at0 is the very score the alignment guards its start
                    # with, so it is not computed twice)
                    a = align_template(ktpl, self.pyr[t], H0, self.model, occ,
                                       coarsest=None if st["lost"] else self.key_coarsest,
                                       start=None if st["lost"] else at0)
                    # drift correction (after Matthews, Ishikawa & Baker 2004): the
                    # key's alignment replaces the start only if it matches the key
                    # at least as well and stays near (else it wandered off into
                    # another basin: a big change of appearance, blur)
                    d = np.linalg.norm(apply_warp(a.warp, P) - apply_warp(H0, P), axis=1).mean()
                    if not ((st["lost"] or d <= self.drift_tolerance * max(1.0, _radius(P))) and
                            self.rank(a) >= self.rank(at0) - 0.02 and
                            _plausible(a.warp, P, st["good"], turn)):
                        a = at0
                    if best is None or self.rank(a) > self.rank(best):
                        best = a
                    if self.score(best) > 0.9 and i_start + 1 >= n_first:
                        break
                c = self.score(best) if best is not None else 0.0
                if c >= self.min_confidence:
                    poly = apply_warp(best.warp, P)
                    polys[f][t] = poly
                    conf[f][t] = c
                    self._match[f] = best.zncc
                    if not st["lost"]:
                        motion[f] = best.warp @ invert_warp(st["hist"][-1])
                        st["vel"] = motion[f]
                    st.pop("drift", None)
                    st["hist"] = (st["hist"] + [best.warp])[-2:]
                    st["good"] = best.warp
                    st["lost"] = False
                    polys_t[f] = poly
                else:
                    conf[f][t] = c
                    st["lost"] = True
                    # a lost part is carried along by its biggest tracked neighbour,
                    # where it is looked for again next frame
                    carried = [g for g in self.neighbours[f] if g in motion
                               and (f, g, st["ref"]) in self.joints
                               and self._hinge(f, g, st["ref"])[1]]
                    if carried:
                        st["good"] = motion[carried[0]] @ st["good"]
                    st["hist"] = [st["good"]]
                    polys_t[f] = None
            self._observe_hinges(t, state, polys_t)
            self._joined(t, state, polys, conf, polys_t)
            for f in self.order:
                st = state[f]
                # grown only where everything nearer is accounted for: a nearer part
                # that is lost could be anywhere, its pixels taken for this one's
                nearer_known = all(polys_t.get(g) is not None for g in self.keys
                                   if self.layers[g] > self.layers[f])
                # grown from a frame where the part is reported and its shown pixels
                # match the key closely (its visible share may be small: the point)
                if (st is not None and t not in self.keys[f] and polys_t.get(f) is not None
                        and nearer_known and conf[f][t] >= self.min_confidence
                        and self._match.get(f, 0.0) >= self.grow_confidence):
                    self._grow(f, st["ref"], t, st["good"], self.nearer_mask(polys_t, f))
            self._prev_polys = polys_t
            prev_t = t
            self._match = {}
        return polys, conf

    def _anchors(self, f, t, state, polys_t):
        """(joint, where the tracked neighbour puts it at t) for f's neighbours whose
        joint holds (:meth:`_hinge`)."""
        st = state[f]
        out = []
        for g in self.neighbours[f]:
            sg = state[g]
            if ((f, g, st["ref"]) not in self.joints or sg is None
                    or polys_t.get(g) is None or sg["ref"] != st["ref"]):
                continue
            j, held = self._hinge(f, g, st["ref"])
            if held:
                Hg = np.eye(3) if t == sg["ref"] else sg["good"]
                out.append((j, apply_warp(Hg, j[None])[0]))
        return out

    def _observe_hinges(self, t, state, polys_t):
        """Record, for every candidate joint the roto does not confirm whose two parts
        the main round followed at ``t`` (from the same key, neither at a key), the two
        parts' warps: what :meth:`_hinge` tests the joint on."""
        for (f, g, k) in self.joints:
            sf, sg = state[f], state[g]
            if (frozenset((f, g)) in self.confirmed
                    or sf is None or sg is None or sf["ref"] != k or sg["ref"] != k
                    or polys_t.get(f) is None or polys_t.get(g) is None
                    or t in self.keys[f] or t in self.keys[g]):
                continue
            # (into arrays a sweep long: _hinge reads them every frame)
            rec = self._hinge_obs.get((f, g, k))
            if rec is None:
                rec = self._hinge_obs[(f, g, k)] = [0, np.empty((self.T, 3, 3)),
                                                    np.empty((self.T, 3, 3))]
            n = rec[0]
            rec[1][n] = sf["good"] / sf["good"][2, 2]
            rec[2][n] = sg["good"] / sg["good"][2, 2]
            rec[0] = n + 1

    def _hinge(self, f, g, k):
        """``(pivot, held)``: the candidate joint of ``f`` and ``g`` from key ``k``,
        and whether the sweep holds the two parts at it.

        The candidates are where key polygons touch (feature_joints), and polygons
        touch where parts overlap in the image too: the walker's near forearm, drawn
        across the torso at its one key, "touches" the torso and both thighs, and hung
        from those joints, lost for a few frames, it was looked for turned about the
        torso and shifted to where the torso went (found 20 px off, on the torso's
        checks).  A pair the roto shows touching at two or more keys (feature_joints
        drops pairs that touch at some keys only) is a joint: their roto outweighs
        anything the sweep's tracks say.  Any other pair is tested on the sweep's own
        tracks, since a joint is what two parts' motions leave fixed: the pivot is the
        point the two parts' warps so far put in the same place (the pivot condition of
        thesis 7.2.1 as a robust least-squares problem, track_articulate.robust_pivot,
        with the key-overlap point as a weak prior), and the joint holds while the two
        parts put it within ``HINGE_TOLERANCE`` of the smaller part's size of each other
        (the median of the last three frames both were followed; a joint not yet seen
        holds).
        """
        j0 = self.joints[(f, g, k)]
        n, Mf, Mg = self._hinge_obs.get((f, g, k), (0, None, None))
        if not n:                    # (a confirmed joint is never observed)
            return j0, True
        fit = self._hinge_fit.get((f, g, k))
        if fit is not None and fit[0] == n:
            return fit[1], fit[2]
        # imported here: track_articulate builds on this module's warps
        from .track_articulate import robust_pivot
        r = min(self._size[f], self._size[g])
        Mf, Mg = Mf[:n], Mg[:n]
        j0 = np.asarray(j0, np.float64)
        # tested with next to no prior: whether the tracks have a fixed point at all
        # (a beater drawn over the body it swings on touches it far from its pivot)
        _, res = robust_pivot(Mf, Mg, j0, j0, 10.0 * r, r, 3)
        held = bool(np.median(res[-3:]) <= HINGE_TOLERANCE * r)
        x, _ = robust_pivot(Mf, Mg, j0, j0, 0.5 * r, r, 3)
        self._hinge_fit[(f, g, k)] = (n, x, held)
        return x, held

    def _hinged_starts(self, t, anchors, H_guess, ktpl, occ, keep=2,
                       degrees=(-40, -30, -20, -10, 0, 10, 20, 30, 40)):
        """Starting warps for a part hinged on a tracked neighbour (``anchors``, as
        :meth:`_anchors` gives them): the guess moved so the first joint meets the
        neighbour's, turned about it by each of ``degrees`` (-40..40: fast limbs swing);
        the ``keep`` that match the key best at the coarsest level."""
        if not anchors:
            return []
        j, y = anchors[0]
        shift = y - apply_warp(H_guess, j[None])[0]
        Hb = np.array([[1, 0, shift[0]], [0, 1, shift[1]], [0, 0, 1.0]]) @ H_guess
        coarse = max((l for l, tp in enumerate(ktpl) if tp is not None), default=None)
        if coarse is None:
            return []
        Ty = np.array([[1, 0, y[0]], [0, 1, y[1]], [0, 0, 1.0]])
        Ty_inv = np.linalg.inv(Ty)
        tpls = [tp if l == coarse else None for l, tp in enumerate(ktpl)]
        cands = []
        for deg in degrees:
            a = np.radians(deg)
            R = np.array([[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]])
            Hc = Ty @ R @ Ty_inv @ Hb
            sc = self.rank(align_template(tpls, self.pyr[t], Hc, self.model, occ,
                                           iterations=0))
            cands.append((sc, Hc))
        cands.sort(key=lambda c: -c[0])
        return [c[1] for c in cands[:keep]]

    def _joined(self, t, state, polys, conf, polys_t):
        """Second round at frame ``t``: every feature re-aligned to its key with its
        joints held where its tracked neighbours put them (see align_template's
        ``anchors``); a lost feature is looked for again, hung from its joints."""
        for f in self.order:
            st = state[f]
            if st is None or t in self.keys[f]:
                continue
            anchors = self._anchors(f, t, state, polys_t)
            if not anchors:
                continue
            P = self.keys[f][st["ref"]]
            occ = self.occluder(self.nearer_mask(polys_t, f), t)
            ktpl = self._key_template(f, st["ref"])
            lost = polys_t.get(f) is None
            H0 = st["good"]
            if lost:
                # move the last good pose so its joints meet their targets
                shift = np.mean([y - apply_warp(H0, j[None])[0] for j, y in anchors], 0)
                H0 = np.array([[1, 0, shift[0]], [0, 1, shift[1]], [0, 0, 1.0]]) @ H0
            starts = [H0]
            if len(anchors) >= 2:
                # held at two joints (a thigh between hip and knee): the similarity
                # that puts both where the neighbours say is the better start when
                # the part's own texture is too plain to fix its turn
                J = np.array([a[0] for a in anchors])
                Y = np.array([a[1] for a in anchors])
                starts.append(fit_warp(J, Y, "similarity"))
            a, c, k = None, -1.0, -1.0
            for Hs in starts:
                r = align_template(ktpl, self.pyr[t], Hs, self.model, occ, anchors=anchors,
                                   coarsest=None if (lost or Hs is not H0) else self.key_coarsest)
                if _plausible(r.warp, P, None) and self.rank(r) > k:
                    a, c, k = r, self.score(r), self.rank(r)
            if lost and c < self.min_confidence:
                # every turn about the joint: a limb lost for a few frames has swung on
                # (a forearm lost with the hands clasped overhead comes back down at
                # the sides), and its last turn is no guide to where it is now.  A
                # search that wide finds something by chance (the arm's texture on the
                # body it hangs from), so what it finds must match as well as a frame
                # the key template is grown from
                wide, cw, kw = None, (1.0 + self.min_confidence) / 2, -1.0
                for Hs in self._hinged_starts(t, anchors, H0, ktpl, occ,
                                              degrees=range(-165, 181, 15)):
                    r = align_template(ktpl, self.pyr[t], Hs, self.model, occ,
                                       anchors=anchors)
                    if _plausible(r.warp, P, None) and self.score(r) >= cw \
                            and self.rank(r) > kw:
                        wide, kw = r, self.rank(r)
                if wide is not None:
                    a, c, k = wide, self.score(wide), kw
            if a is None:
                continue
            # the joints pick the basin, the part's own pixels then fix where in it:
            # the key-overlap joints are rough (not the doll's pivots), so held at
            # them a well-textured part sits a fraction of a pixel off its match
            polished = align_template(ktpl, self.pyr[t], a.warp, self.model, occ, coarsest=0)
            if (_plausible(polished.warp, P, None)
                    and self.rank(polished) >= k):
                a, c = polished, self.score(polished)
            if (lost and c >= self.min_confidence) or (not lost and c >= max(
                    self.min_confidence, conf[f][t] - self.joint_slack)):
                poly = apply_warp(a.warp, P)
                polys[f][t], conf[f][t], polys_t[f] = poly, c, poly
                self._match[f] = a.zncc
                st["good"] = a.warp
                st["hist"] = (st["hist"][:-1] if not lost else st["hist"][-1:]) + [a.warp]
                st["hist"] = st["hist"][-2:]
                st["lost"] = False

    def fork(self) -> "_Tracker":
        """A tracker for another sweep: the same frames, keys, joints and background,
        with key templates and caches of its own (a sweep grows its templates)."""
        other = copy.copy(self)
        other._own_state()
        return other

    def _set_whole(self, k, whole) -> None:
        """``whole`` (per level, all the part's points) as key ``k``'s template, and
        the template aligned with, its points seen so far (:func:`seen_part`)."""
        self._whole[k] = whole
        self._key_templates[k] = [seen_part(tp) for tp in whole]

    def adopt_grown(self, other: "_Tracker") -> None:
        """Take into this tracker's key templates the points ``other`` (a
        :meth:`fork`) grew that this one did not (:meth:`_grow`); a point both grew
        keeps this one's."""
        for k, theirs in other._whole.items():
            mine = self._whole.get(k)
            if mine is None:
                self._set_whole(k, theirs)
                continue
            changed = False
            for a, b in zip(mine, theirs):
                if a is None or b is None:
                    continue
                new = (a.weights <= 0.05) & (b.weights > 0.05)
                if new.any():
                    a.steepest[new], a.values[new] = b.steepest[new], b.values[new]
                    a.weights[new], a.cover[new] = b.weights[new], b.cover[new]
                    changed = True
            if changed:
                self._set_whole(k, mine)

    def _key_template(self, f, ref):
        k = (f, ref)
        if k not in self._key_templates:
            polys_ref = {g: self.keys[g].get(ref) for g in self.keys}
            nearer = self.nearer_mask(polys_ref, f)
            whole = self.templates(ref, self.keys[f][ref], nearer, keep_hidden=True)
            if f == self.trunk:
                for tp in whole:
                    if tp is not None:
                        tp.scale_hold = self.trunk_scale
            self._set_whole(k, whole)
        return self._key_templates[k]

    def _grow(self, f, ref, t, H, nearer):
        """Fill in the key template's points that a nearer feature hid at the key with
        what frame ``t`` shows there, through the part's warp ``H`` at ``t`` (a frame
        where it was followed confidently), where nothing nearer covers them now and
        (with a clean plate) they do not match the background.

        With one key and a part half under a swinging arm, the key's pixels alone are
        soon mostly hidden too, while the pixels the arm has uncovered are the part's
        own: the template grows to the whole part (template update with the key's own
        pixels kept fixed, so the drift stays bounded: Matthews, Ishikawa & Baker
        2004).  Values are put back through the gain and bias that relate ``t`` to
        the key; gradients through the warp's linear part."""
        whole = self._whole.get((f, ref))
        if whole is None:
            return
        changed = False
        for level, tp in enumerate(whole):
            if tp is None or level >= len(self.pyr[t]):
                continue
            new = tp.weights <= 0.05
            if not new.any():
                continue
            img = self.pyr[t][level]
            Hl = level_warp(H, level)
            q = apply_warp(Hl, tp.points)
            vals = _sample(img, q)
            ok = np.isfinite(vals)
            if ok.sum() < 12:
                continue
            xy = np.floor(q[ok]).astype(np.int64)
            X0, Y0 = xy.min(0) - 1
            X1, Y1 = xy.max(0) + 2
            box = (X0, Y0, X1 - X0, Y1 - Y0)
            rows, cols = xy[:, 1] - Y0, xy[:, 0] - X0
            w_t, c_t = np.zeros(tp.size), np.zeros(tp.size)
            memo = {}
            w_t[ok] = level_weight_map(level, self._bg_crop(t), nearer, memo)(*box)[rows, cols]
            c_t[ok] = level_weight_map(level, self._bg_crop(t), _exact(nearer),
                                       memo)(*box)[rows, cols]
            # photometry: frame t = gain * template + bias, from the points seen in both
            both = (~new) & (w_t > 0.5)
            if both.sum() < 12:
                continue
            a, b = tp.values[both], vals[both]
            va = ((a - a.mean()) ** 2).mean()
            gain = float(np.clip(((a - a.mean()) * (b - b.mean())).mean() / va, 0.3, 3.0)) \
                if va > 1e-12 else 1.0
            bias = b.mean() - gain * a.mean()
            add = new & (w_t > 0.05)
            if not add.any():
                continue
            qa = q[add]
            x0, y0 = np.floor(qa.min(0)).astype(int) - 2
            x1, y1 = np.ceil(qa.max(0)).astype(int) + 3
            crop = _crop(img, x0, y0, x1, y1)
            gx = cv2.Sobel(crop, cv2.CV_32F, 1, 0, ksize=3, scale=1 / 8)
            gy = cv2.Sobel(crop, cv2.CV_32F, 0, 1, ksize=3, scale=1 / 8)
            local = qa - (x0, y0)
            gxy = np.stack([_sample(gx, local), _sample(gy, local)], -1)
            # grad of the template = (dW/dx)^T grad I / gain
            A = np.array([_homography_jacobian(Hl, u) for u in tp.points[add]])
            grad = np.einsum("nki,nk->ni", A, np.nan_to_num(gxy)) / gain * tp.radius
            v = (tp.points[add] - tp.centre) / tp.radius
            tp.steepest[add] = steepest_descent(grad, v, self.model)
            tp.values[add] = (vals[add] - bias) / gain
            tp.weights[add] = w_t[add]
            tp.cover[add] = np.maximum(tp.cover[add], c_t[add]) * tp.core[add]
            changed = True
        if changed:
            self._set_whole((f, ref), whole)


def trunk_of(joints, order) -> str | None:
    """The part the others hang from: of the features in ``joints`` (feature_joints),
    the one joined to the most others, at least three (a chain of two or three parts
    has none); a tie goes to the first in ``order`` (bigger first).

    With TrackFeatures' ``trunk_scale`` its scale is held to its key's: a trunk is
    the biggest part, so its texture decides its scale, yet what that texture shows
    changes with the limbs and the clothes too: on the real shot the torso's shirt
    shrinks inwards with the shoulders as the arms go up and rides up over the hips,
    and the arms and thighs, hung from its joints, slid along themselves with it
    (docs/tracking.md, step 8)."""
    partners = {}
    for (f, g, _k) in joints:
        partners.setdefault(f, set()).add(g)
        partners.setdefault(g, set()).add(f)
    best = max((len(partners.get(f, ())) for f in order), default=0)
    if best < 3:
        return None
    return next(f for f in order if len(partners.get(f, ())) == best)


def feature_neighbours(keys, reach: float = 0.5) -> dict:
    """Features whose key polygons come within ``reach`` times the smaller one's size
    of each other at a shared key frame (the parts a joint links), biggest first."""
    from shapely.geometry import Polygon
    out = {f: [] for f in keys}
    names = list(keys)
    for i, f in enumerate(names):
        for g in names[i + 1:]:
            shared = sorted(set(keys[f]) & set(keys[g]))
            if not shared:
                continue
            k = shared[0]
            a, b = Polygon(keys[f][k]).buffer(0), Polygon(keys[g][k]).buffer(0)
            if a.distance(b) <= reach * min(_radius(keys[f][k]), _radius(keys[g][k])):
                out[f].append(g)
                out[g].append(f)
    for f in out:
        out[f].sort(key=lambda g: -abs(_area(keys[g][min(keys[g])])))
    return out


def _exact(nearer, margin: int = 1):
    """A :class:`NearerMask`'s polygons with at most ``margin`` pixels' margin (1: the
    rim the anti-aliasing and smoothing blend; None stays None)."""
    return None if nearer is None else nearer.with_margin(margin)


class _Occluder:
    """``occluder(level, points)`` of :func:`align_template`: 1 where level points fall
    under the nearer features' :class:`NearerMask` (or None: nothing nearer).

    :meth:`visibility` is what the score counts as the part's own: off the nearer
    features (first without any margin: the visible share; then clear of their
    one-pixel blended outline: the points correlated) and, with a clean plate
    (``bg_at``, the frame's background weight as :class:`LazyTiles`: 0 where the frame
    matches it), off the pixels
    that show the static background.  A part aligned onto bare background is not
    there, however well its texture correlates with the background's (stripes,
    grain): the frame shows the background at those pixels, not the part.
    ``silhouette`` is the power of :func:`clear_share` in the score
    :func:`align_template` guards its start with (:meth:`Alignment.score`)."""

    def __init__(self, nearer, bg_at: "LazyTiles | None" = None, silhouette: float = 0.0):
        self.nearer, self.bg_at = nearer, bg_at
        self.silhouette = silhouette
        self._masks = None if nearer is None else (_exact(nearer, 0), _exact(nearer, 1))

    def __call__(self, level, q):
        if self.nearer is None:
            return np.zeros(len(q))
        return self.nearer.at(q * 2 ** level)

    def visibility(self, level, q):
        """``(bg, unhidden, unhidden_clear)`` at level points ``q``: the background
        weight (0 where the frame matches the clean plate; 1 without one) and one minus
        the nearer features' masks, without any margin and clear of their one-pixel
        blended outline (1 with nothing nearer)."""
        # (the pixels the points fall in, once for the background and both masks)
        cells = np.floor(q * 2 ** level).astype(np.int64)
        bg = 1.0
        if self.bg_at is not None:
            # (a point off the frame has weight 0, as the crops pad; it is looked up
            # at the frame's edge and its weight then set)
            H, W = self.bg_at.shape[:2]
            x, y = cells[:, 0], cells[:, 1]
            off = (x < 0) | (x >= W) | (y < 0) | (y >= H)
            if off.any():
                bg = np.where(off, 0.0, self.bg_at.at(np.clip(cells, 0, [W - 1, H - 1])))
            else:
                bg = self.bg_at.at(cells)
        if self._masks is None:
            return bg, 1.0, 1.0
        return (bg,) + tuple(1.0 - m.at_cells(cells) for m in self._masks)


def clear_share(cover, bg, unhidden) -> float:
    """The share of ``cover`` (the template's points' weights) with ``unhidden`` (not
    under a nearer part) that lands on the subject (``bg``: 0 on pixels matching the
    clean plate); 1 where nothing of it is unhidden."""
    unhidden = cover * unhidden
    total = float(np.sum(unhidden))
    return float(np.sum(unhidden * bg) / total) if total > 1e-12 else 1.0


#: the side of the tiles a NearerMask is drawn in, where a crop or lookup first asks
NEARER_TILE = 64


class NearerMask:
    """The union of nearer features' polygons, grown by ``dilate`` pixels (full-resolution
    pixels), drawn in tiles of ``NEARER_TILE`` over its own extent where a crop or
    lookup first asks: :func:`fill_polygons` draws a polygon the same in any crop, and
    a tile is drawn with a margin of ``dilate`` before it is grown, so every crop and
    lookup is a window of the one mask.  (Drawn whole, the mask of nine nearer parts
    spread over a 1920x1080 frame, asked for near one part, was a sixth of the
    tracker's time.)"""

    def __init__(self, polygons, dilate: int):
        self.polygons, self.dilate = polygons, int(dilate)
        ok = self._ok = drawable_polygons(polygons)
        # each polygon's pixel box, grown by the dilation (which tiles it can reach)
        self._boxes = [(np.floor(q.min(0)) - self.dilate - 2, np.floor(q.max(0)) + self.dilate + 3)
                       for q in ok]
        # the mask's extent: a point beyond it is outside, however far (a diverged
        # warp's points must not ask for a raster of their whole spread)
        self._extent = None if not ok else (
            np.floor(np.vstack(ok).min(0)).astype(np.int64) - self.dilate - 3,
            np.floor(np.vstack(ok).max(0)).astype(np.int64) + self.dilate + 4)
        self._tiles = {}
        self._margins = {}
        self._last = None          # (x0, y0, x1, y1, window) at_cells read last

    def with_margin(self, margin: int) -> "NearerMask":
        """The same polygons grown by at most ``margin`` px, made once per mask (a
        template asks for it at every pyramid level, an occluder for two margins; each
        new mask would draw its tiles again)."""
        d = min(self.dilate, int(margin))
        if d == self.dilate:
            return self
        if d not in self._margins:
            self._margins[d] = NearerMask(self.polygons, d)
        return self._margins[d]

    def _tile(self, r: int, c: int) -> np.ndarray:
        """Tile ``(r, c)`` of the extent (uint8 0/1, NEARER_TILE square), drawn on first
        use."""
        t = self._tiles.get((r, c))
        if t is None:
            n, d = NEARER_TILE, self.dilate
            X0 = int(self._extent[0][0]) + c * n
            Y0 = int(self._extent[0][1]) + r * n
            near = [q for q, (lo, hi) in zip(self._ok, self._boxes)
                    if lo[0] < X0 + n and hi[0] > X0 and lo[1] < Y0 + n and hi[1] > Y0]
            if not near:
                t = np.zeros((n, n), np.uint8)
            else:
                t = fill_polygons(near, (n + 2 * d, n + 2 * d), 1.0, (X0 - d, Y0 - d))
                if d > 0:
                    t = cv2.dilate(t, np.ones((2 * d + 1, 2 * d + 1), np.uint8))[d:d + n,
                                                                                d:d + n]
            self._tiles[(r, c)] = t
        return t

    def _window(self, x0: int, y0: int, x1: int, y1: int) -> np.ndarray:
        """The mask over extent-local box ``[x0, x1) x [y0, y1)`` (inside the extent)."""
        n = NEARER_TILE
        out = np.zeros((y1 - y0, x1 - x0), np.uint8)
        for r in range(y0 // n, (y1 - 1) // n + 1):
            for c in range(x0 // n, (x1 - 1) // n + 1):
                tx0, ty0 = max(x0, c * n), max(y0, r * n)
                tx1, ty1 = min(x1, (c + 1) * n), min(y1, (r + 1) * n)
                out[ty0 - y0:ty1 - y0, tx0 - x0:tx1 - x0] = \
                    self._tile(r, c)[ty0 - r * n:ty1 - r * n, tx0 - c * n:tx1 - c * n]
        return out

    def crop(self, x0, y0, x1, y1) -> np.ndarray:
        x0, y0, x1, y1 = int(x0), int(y0), int(x1), int(y1)
        out = np.zeros((y1 - y0, x1 - x0), np.uint8)
        if self._extent is None:
            return out
        (ex, ey), (ex1, ey1) = ((int(v) for v in e) for e in self._extent)
        cx0, cy0, cx1, cy1 = max(x0, ex), max(y0, ey), min(x1, ex1), min(y1, ey1)
        if cx1 > cx0 and cy1 > cy0:
            out[cy0 - y0:cy1 - y0, cx0 - x0:cx1 - x0] = self._window(
                cx0 - ex, cy0 - ey, cx1 - ex, cy1 - ey)
        return out

    def at(self, points) -> np.ndarray:
        """1.0 where full-resolution ``points`` (N, 2) fall in the mask, else 0.0."""
        return self.at_cells(np.floor(points).astype(np.int64))

    def at_cells(self, xy) -> np.ndarray:
        """:meth:`at` of the pixels ``xy`` (N, 2) int64 the points fall in (the floors
        of their coordinates: one rounding serves several masks)."""
        out = np.zeros(len(xy))
        if self._extent is None or not len(xy):
            return out
        lo, hi = self._extent
        x, y = xy[:, 0], xy[:, 1]
        # (four comparisons, not two reductions over axis 1: this runs a few times per
        # alignment, on a few thousand points)
        inside = (x >= lo[0]) & (x < hi[0]) & (y >= lo[1]) & (y < hi[1])
        if not inside.any():
            return out
        xy = xy[inside] - lo
        (bx0, by0), (bx1, by1) = xy.min(0), xy.max(0) + 1
        # the window last read, over whole tiles, serves while the points stay in it:
        # an alignment looks the same part's points up a few times as they move by
        # fractions of a pixel, and each window was copied from its tiles anew
        if self._last is None or not (self._last[0] <= bx0 and self._last[1] <= by0 and
                                      bx1 <= self._last[2] and by1 <= self._last[3]):
            n = NEARER_TILE
            ew, eh = (int(v) for v in self._extent[1] - self._extent[0])
            x0, y0 = int(bx0) // n * n, int(by0) // n * n
            x1, y1 = min(-(-int(bx1) // n) * n, ew), min(-(-int(by1) // n) * n, eh)
            self._last = (x0, y0, x1, y1, self._window(x0, y0, x1, y1))
        x0, y0, _, _, win = self._last
        out[inside] = win[xy[:, 1] - y0, xy[:, 0] - x0]
        return out


def feature_joints(keys, neighbours, reach: float = 0.3) -> dict:
    """``{(f, g, key frame): point}``: where neighbours ``f`` and ``g`` meet at each
    key frame they share, the centroid of their polygons' overlap once each is grown
    by ``reach`` times the smaller one's size (a rough joint: the doll is not known
    yet, but two rigid parts that touch at a key are hinged near where they touch).
    A pair drawn at several keys that does not touch at every one of them is not
    joined (a joint touches in every pose: they only crossed in the image)."""
    from shapely.geometry import Polygon
    out = {}
    for f, gs in neighbours.items():
        for g in gs:
            found = {}
            for k in sorted(set(keys[f]) & set(keys[g])):
                grow = reach * min(_radius(keys[f][k]), _radius(keys[g][k]))
                a = Polygon(keys[f][k]).buffer(grow)
                b = Polygon(keys[g][k]).buffer(grow)
                both = a.intersection(b)
                if both.is_empty or both.area <= 0:
                    found = {}
                    break
                found[(f, g, k)] = np.array(both.centroid.coords[0], np.float64)
            out.update(found)
    return out


def _crop(a, x0, y0, x1, y1, dtype=np.float32):
    """``a[y0:y1, x0:x1]`` padded with zeros where the box leaves the array."""
    H, W = a.shape[:2]
    out = np.zeros((y1 - y0, x1 - x0) + a.shape[2:], dtype)
    sx0, sy0, sx1, sy1 = max(x0, 0), max(y0, 0), min(x1, W), min(y1, H)
    if sx1 > sx0 and sy1 > sy0:
        out[sy0 - y0:sy1 - y0, sx0 - x0:sx1 - x0] = a[sy0:sy1, sx0:sx1]
    return out


#: the most a part followed at the previous frame may turn by the next (degrees)
MAX_TURN_PER_FRAME = 90.0


def polygon_turn(p, q) -> float:
    """The rotation (degrees, -180..180) of the least-squares similarity taking polygon
    ``p`` onto ``q`` (:func:`fit_warp`)."""
    H = fit_warp(p, q, "similarity")
    return float(np.degrees(np.arctan2(H[1, 0], H[0, 0])))


def _plausible(H, polygon, H_last=None, max_turn=None) -> bool:
    """A warp keeps the polygon a polygon: finite, not flipped, its area within 1/2..2
    of the key's and (given the last good warp) within 0.7..1.4 of the last frame's,
    and (given ``max_turn`` too) turned by at most that many degrees from it.

    The turn's bound is for a part followed at the frame before: a texture that
    matches itself turned half round (stripes, checks, a plain limb) scores as well
    flipped, and the synthetic walker's near shin, at its fastest swing, was taken
    turned 163 degrees in one frame (confidence 0.98) and followed so for the next
    26 frames, 60 px off at its ends, on one machine and not on another (the choice
    between near-equal candidates flips on the last bits).  No limb turns a quarter
    turn between two frames and still looks like its key; the hinge search tries
    +-40 degrees."""
    if not np.isfinite(H).all():
        return False
    q = apply_warp(H, polygon)
    a0, a1 = _area(polygon), _area(q)
    if not (np.isfinite(q).all() and a0 != 0 and 0.5 < a1 / a0 < 2.0):
        return False
    if H_last is not None:
        last = apply_warp(H_last, polygon)
        al = _area(last)
        if not (al != 0 and 0.7 < a1 / al < 1.4):
            return False
        if max_turn is not None and abs(polygon_turn(last, q)) > max_turn:
            return False
    return True


def _radius(p) -> float:
    """RMS distance of a polygon's vertices from their mean (its size, pixels)."""
    return float(np.sqrt(((p - p.mean(0)) ** 2).sum(1).mean()))


def _area(p):
    x, y = p[:, 0], p[:, 1]
    return 0.5 * float(np.dot(x, _next_vertices(y)) - np.dot(y, _next_vertices(x)))


def _next_vertices(p):
    """``np.roll(p, -1, axis=0)``, the vertex after each: the same array without
    np.roll's generic overhead (the tracker asks it for every candidate warp)."""
    return np.concatenate((p[1:], p[:1]))


def both_keys_scores(tracker, f, pf, pb, cf, cb, disagree: float = 0.2):
    """Between two keys, where the forward and backward tracks disagree by more than
    ``disagree`` times the part's size, each is re-scored against *both* keys'
    textures (the mean of its scores): a track that went astray matches neither key,
    the right one matches both.  Elsewhere the sweeps' own confidences stand.  There
    each also gets its rank (:meth:`_Tracker.rank`: the new confidence times the share
    of the key templates landed clear of the background, to the ``silhouette``), what
    :func:`blend_sweeps` chooses between them by.  Returns the new ``(cf, cb)``,
    ``apart`` (T,) bool: where they disagree, and ``(rf, rb)`` the ranks there (NaN
    elsewhere)."""
    keys = sorted(tracker.keys[f])
    cf, cb = cf.copy(), cb.copy()
    apart = np.zeros(len(cf), bool)
    rf, rb = np.full(len(cf), np.nan), np.full(len(cf), np.nan)
    for a, b in zip(keys, keys[1:]):
        Pa, Pb = tracker.keys[f][a], tracker.keys[f][b]
        size = max(_radius(Pa), 1.0)
        ta, tb = tracker._key_template(f, a), tracker._key_template(f, b)
        for t in range(a + 1, b):
            okf, okb = np.isfinite(pf[t]).all(), np.isfinite(pb[t]).all()
            if not (okf and okb):
                continue
            if np.linalg.norm(pf[t] - pb[t], axis=1).mean() <= disagree * size:
                continue
            apart[t] = True
            occ = tracker.occluder(None, t)
            scores, clear = [], []
            for poly in (pf[t], pb[t]):
                s, c = [], []
                for P, tpl in ((Pa, ta), (Pb, tb)):
                    Hm = fit_warp(P, poly, tracker.model)
                    s.append(tracker.score(align_template(tpl, tracker.pyr[t], Hm,
                                                          tracker.model, iterations=0)))
                    c.append(1.0 if occ is None else align_template(
                        tpl, tracker.pyr[t], Hm, tracker.model, occ, iterations=0).clear)
                scores.append(float(np.mean(s)))
                clear.append(float(np.mean(c)))
            cf[t], cb[t] = min(cf[t], scores[0]), min(cb[t], scores[1])
            rf[t] = cf[t] * clear[0] ** tracker.silhouette
            rb[t] = cb[t] * clear[1] ** tracker.silhouette
    return cf, cb, apart, (rf, rb)


def blend_sweeps(forward, backward, key_indices, T, apart=None, ranks=None):
    """Combine the forward and backward sweeps of one feature into one track.

    Between two consecutive keys ``a < b`` the forward sweep (from ``a``) gets weight
    ``1 - s`` and the backward (from ``b``) ``s``, ``s`` the smoothstep of ``(t-a)/(b-a)``,
    each times its confidence to the 4th power: at a key its own sweep has weight 1, so the result is
    the key polygon exactly and has no jump beside it.  Before the first key only the
    backward sweep exists, after the last only the forward.  Frames neither sweep
    followed are NaN.  Where ``apart`` ((T,) bool, both_keys_scores) says the two are in
    different places, the one with the higher rank (``ranks``, both_keys_scores' (rf,
    rb); without them, the higher confidence) is taken whole, with its confidence: two
    poses of a limb far apart averaged are neither (the real shot's right forearm at 20:
    the forward sweep's, picked up turned the wrong way, and the backward's, right, met
    in a polygon that matched nothing).  Returns ``(polygons (T, V, 2), confidence
    (T,))``.
    """
    (pf, cf), (pb, cb) = forward, backward
    out = np.full_like(pf, np.nan)
    conf = np.full(T, np.nan)
    keys = sorted(key_indices)
    for t in range(T):
        if t in key_indices:
            out[t], conf[t] = pf[t], 1.0
            continue
        before = [k for k in keys if k < t]
        after = [k for k in keys if k > t]
        s = 0.0 if not after else 1.0 if not before else \
            float(smoothstep((t - before[-1]) / (after[0] - before[-1])))
        okf = np.isfinite(pf[t]).all()
        okb = np.isfinite(pb[t]).all()
        # confidence to the 4th: where the two disagree the one that still matches
        # its key well wins, rather than a polygon half way that matches neither
        wf = (1 - s) * (cf[t] ** 4 if okf else 0.0)
        wb = s * (cb[t] ** 4 if okb else 0.0)
        cfn = 0.0 if np.isnan(cf[t]) else cf[t]
        cbn = 0.0 if np.isnan(cb[t]) else cb[t]
        conf[t] = (1 - s) * cfn + s * cbn if (before and after) else (cfn if before else cbn)
        if wf + wb <= 0:
            continue
        a = wf / (wf + wb)
        if apart is not None and apart[t]:
            kf, kb = (cfn, cbn) if ranks is None else (ranks[0][t], ranks[1][t])
            a = 1.0 if kf >= kb else 0.0
            conf[t] = cfn if a else cbn
        out[t] = a * np.nan_to_num(pf[t]) + (1 - a) * np.nan_to_num(pb[t])
        if wf > 0 and wb == 0 and after and not okb:
            conf[t] = cfn
        if wb > 0 and wf == 0 and before and not okf:
            conf[t] = cbn
    return out, conf


def track_features(frames_rgb, keys, layers, model: str = "similarity", background=None,
                   levels: int = 4, min_confidence: float = 0.5, max_points: int = 2000,
                   occlusion_dilate: int = 2, progress=None, articulate: bool = True,
                   trunk_scale: float = 0.0, silhouette: float = 1.0,
                   pyramids=None) -> TrackResult:
    """Track every feature over a sequence from its key polygons (issue 19).

    ``frames_rgb`` is a list of ``(H, W, 3)`` display-referred float32 (or float16)
    frames (index 0..T-1), ``pyramids`` their :func:`luma_pyramid` of ``levels`` if
    made already (:func:`read_tracking_frames`), ``keys[f]`` a dict ``frame index ->
    (V, 2) polygon``, ``layers[f]`` the feature's paint order (larger is nearer),
    ``background`` a display-referred clean plate or None (then estimated from a first pass: each pass tracks every feature
    forward and backward from its keys, :func:`blend_sweeps` joins them; the second pass
    drops the pixels that match the clean plate the first pass's polygons give).
    ``progress(iterable)`` wraps the frame loops.  With ``articulate`` the parts'
    tracks are then solved together under the joints their key shapes imply
    (nodegraph/nodes/track_articulate.py), so a part followed confidently but wrongly
    is put back between its neighbours; moved frames are re-scored against the
    nearer key's texture.  ``trunk_scale`` is the weight of the prior holding the
    trunk's scale (:func:`trunk_of`) to its key's in every alignment of its key texture
    (:func:`_hold_scale`; 0: free).  ``silhouette`` is the power of the share of a
    part's template landed clear of the background in the rank its candidate warps are
    chosen by (:meth:`_Tracker.rank`; 0: the confidence alone).  Returns a
    :class:`TrackResult`.
    """
    if model not in MODELS:
        raise ValueError(f"unknown model {model!r}")
    T = len(frames_rgb)
    wrap = progress or (lambda it: it)
    if pyramids is None:
        pyramids = [luma_pyramid(f, levels) for f in frames_rgb]
    key_idx = {f: set(k) for f, k in keys.items()}

    def one_pass(bg_weight):
        tr = _Tracker(pyramids, keys, layers, model, levels, bg_weight,
                      min_confidence, max_points, occlusion_dilate,
                      trunk_scale=trunk_scale, silhouette=silhouette)
        # each sweep grows key templates of its own, so neither direction sees what
        # the other grew and the result does not depend on which runs first: with one
        # set shared, the real shot played backwards tracked to 8.1 / 19.3 px against
        # 7.3 / 13.5 forwards (docs/tracking.md, "Time reversed and mirrored")
        back = tr.fork()
        fw, bw = both_sweeps(tr, back, T, wrap)
        # what both grew scores them (both_keys_scores) and the consensus's moves
        tr.adopt_grown(back)
        polys, conf = {}, {}
        for f in keys:
            cf, cb, apart, ranks = both_keys_scores(tr, f, fw[0][f], bw[0][f], fw[1][f],
                                                    bw[1][f])
            polys[f], conf[f] = blend_sweeps((fw[0][f], cf), (bw[0][f], cb), key_idx[f], T,
                                             apart, ranks)
        one_pass.tracker = tr
        return TrackResult(polys, conf)

    if background is None:
        first = one_pass(None)
        background, tol, untrusted = plate_background(
            frames_rgb, lambda i: [p[i] for p in first.polygons.values()], lazy=True)
        # (the tiles the second pass will read, round the first pass's parts, on the
        # threads before its sweeps fork: what else it reads is computed as read)
        background.prepare(_part_boxes(first.polygons, PLATE_MARGIN))
    else:
        background, tol, untrusted = plate_background(
            frames_rgb, lambda i: [k[i] for k in keys.values() if i in k], background)
    result = one_pass(background_weight_of(frames_rgb, background, tol, untrusted))
    if articulate and len(keys) > 1:
        result = articulated_result(one_pass.tracker, result)
    return result


#: px round the first pass's parts within which the second pass's clean plate is
#: computed before its sweeps (farther, a tile is computed where it is read)
PLATE_MARGIN = 32


def _part_boxes(polygons: dict, margin: float) -> list:
    """``(x0, y0, x1, y1)`` round every tracked polygon of every frame, grown by
    ``margin`` px."""
    boxes = []
    for P in polygons.values():
        P = np.asarray(P, np.float64)
        ok = np.isfinite(P).all(axis=(1, 2))
        if ok.any():
            lo, hi = np.floor(P[ok].min(axis=1)) - margin, np.ceil(P[ok].max(axis=1)) + margin
            boxes += [tuple(int(v) for v in (*a, *b)) for a, b in zip(lo, hi)]
    return boxes


def _sweep_in_child(tracker, order, conn) -> None:
    """The body of :func:`both_sweeps`' forked process: the sweep, and the templates it
    grew, sent back through ``conn``."""
    try:
        out = tracker.sweep(order)
        conn.send(("ok", out, tracker._whole))
    except BaseException as e:           # the parent then runs the sweep itself
        conn.send(("error", repr(e)))
    finally:
        conn.close()


def both_sweeps(forward: "_Tracker", backward: "_Tracker", T: int, progress=None,
                patience: float = 60.0):
    """The forward sweep on ``forward`` and the backward one on ``backward`` (its
    :meth:`_Tracker.fork`): ``(forward's result, backward's result)``.

    The two are independent (each grows its own templates), so with two cores or more
    (:func:`.threads.library_threads`) the backward one runs in a forked process
    while this one runs the forward one, and the result is the same byte for byte as
    one after the other (threads do not help: the alignment's small arrays hold the
    GIL).  Where a process cannot be forked (not Linux, a daemonic farm worker), or
    the child fails or is not done ``patience`` seconds (or twice the forward sweep's
    time, if longer) after the forward sweep, the backward sweep runs here."""
    import multiprocessing as mp
    import time
    import warnings
    from ..graph.threads import library_threads
    order_b = range(T - 1, -1, -1)
    proc = None
    if (library_threads() >= 2 and T > 1 and "fork" in mp.get_all_start_methods()
            and not mp.current_process().daemon):
        ctx = mp.get_context("fork")
        receive, send = ctx.Pipe(duplex=False)
        proc = ctx.Process(target=_sweep_in_child, args=(backward, order_b, send),
                           daemon=True)
        # OpenCV's thread pool does not survive a fork (the child's first change of
        # it waits for threads it no longer has): none is running across it
        threads = cv2.getNumThreads()
        cv2.setNumThreads(1)
        try:
            with warnings.catch_warnings():
                # (Python 3.12 warns of any fork with threads about; the child uses
                # no lock another thread could hold, and a hung one is given up on)
                warnings.filterwarnings("ignore", "This process .* is multi-threaded",
                                        DeprecationWarning)
                proc.start()
        except (OSError, AssertionError):    # e.g. a daemonic process's child
            proc = None
            receive.close()
        finally:
            cv2.setNumThreads(threads)
        send.close()
    t0 = time.perf_counter()
    got = None
    try:
        fw = forward.sweep(range(T), progress)
        if proc is not None:
            wait = max(patience, 2.0 * (time.perf_counter() - t0))
            try:
                if receive.poll(wait):
                    got = receive.recv()
            except (EOFError, OSError):
                got = None
    finally:
        # (also when the forward sweep is interrupted: no child is left running)
        if proc is not None:
            receive.close()
            proc.join(5.0 if got is not None else 0.0)
            if proc.is_alive():
                proc.kill()
                proc.join()
    if got is not None and got[0] == "ok":
        bw = got[1]
        for k, whole in got[2].items():       # (what it aligned with follows from them)
            backward._set_whole(k, whole)
    else:
        bw = backward.sweep(order_b, progress)
    return fw, bw


def articulated_result(tracker, result: TrackResult, moved: float = 0.05) -> TrackResult:
    """``result`` after the articulated consensus (track_articulate.articulate_tracks).

    A part-frame moved by more than ``moved`` times the part's size gets as confidence
    its texture's score there against the nearer key (the sweeps' score, without
    iterating).  It keeps the polygon even where that score is under min_confidence:
    the part was followed (its own alignment, confidently), only to the wrong place,
    and its joints now say where it is; but where its sweep's match was marginal
    (under the bar a frame must pass to grow the key template, (1 + min_confidence)
    / 2) and it scores under a fifth of min_confidence at its joints' place (next to
    nothing of it matches there), it was picked up on something else while hidden,
    and is reported lost.  Frames the sweeps lost stay lost."""
    # imported here: track_articulate builds on this module's warps
    from .track_articulate import JOINT_WEIGHT, articulate_tracks
    keys = tracker.keys
    held = ({tracker.trunk: JOINT_WEIGHT * tracker.trunk_scale}
            if tracker.trunk is not None and tracker.trunk_scale > 0 else None)
    polys, _, _ = articulate_tracks(result.polygons, keys, tracker.neighbours,
                                    tracker.joints, held)
    conf = {f: c.copy() for f, c in result.confidence.items()}
    size = tracker._size
    for t in range(tracker.T):
        polys_t = {g: P[t] if np.isfinite(P[t]).all() else None for g, P in polys.items()}
        for f, P in polys.items():
            if t in keys[f] or polys_t[f] is None:
                continue
            if np.linalg.norm(P[t] - result.polygons[f][t], axis=1).mean() <= moved * size[f]:
                continue
            k = min(sorted(keys[f]), key=lambda k: abs(k - t))
            Hm = fit_warp(keys[f][k], P[t], tracker.model)
            occ = tracker.occluder(tracker.nearer_mask(polys_t, f))
            a = align_template(tracker._key_template(f, k), tracker.pyr[t], Hm,
                               tracker.model, occ, iterations=0)
            conf[f][t] = tracker.score(a)
            if (conf[f][t] < 0.2 * tracker.min_confidence
                    and result.confidence[f][t] < tracker.grow_confidence):
                # its sweep's match was a marginal one, and at its joints' place the
                # part is not seen at all: it was picked up on something else while
                # hidden (the walker's foot behind a post, found 42 px off at 0.64,
                # moved back by its joints to where the post covers 94% of it,
                # re-scored 0.00), and a hidden part is lost, not reported
                P[t] = np.nan
    return TrackResult(polys, conf)


#: the side of the tiles in which a frame's background weight is computed as needed
BG_TILE = 64

#: the share of the sampled frames in which a pixel must be clear of the tracked
#: polygons for the estimated clean plate to be trusted there (see plate_background)
MIN_CLEAR_SHARE = 0.2


def plate_background(frames_rgb, polygons_at, background=None, lazy: bool = False):
    """The clean plate, the colour distance under which a pixel matches it, and where
    the plate can be trusted.

    ``polygons_at(i)`` lists the subject's polygons at frame index ``i`` (the first
    pass's, or the keys'): the clean plate is estimated outside them (dilated) when not
    given, and its tolerance is measured on sampled frames where they do not reach.
    An estimated plate is trusted only where at least ``MIN_CLEAR_SHARE`` of the
    sampled frames were clear: where the subject nearly always is (a torso, arms held
    by the sides), the few frames the polygons leave clear are mostly the subject's own
    rim the rough polygons missed, so their median is a ghost of the subject, and a
    background test against it would throw the subject's own pixels away.  A given
    plate is trusted everywhere.  Returns ``(background (H, W, 3) float32 (with
    ``lazy``, an estimated one as a :class:`MedianPlate`), tolerance, untrusted (H, W)
    float32, 1 where it is not trusted, or None)``."""
    T = len(frames_rgb)
    H, W = frames_rgb[0].shape[:2]
    untrusted = None
    if background is None:
        dilate = max(3, int(round(0.008 * max(H, W))))
        background, clear, pick = estimate_background(frames_rgb, polygons_at, dilate,
                                                      lazy=lazy)
        # (counted in uint16, not numpy's default int64 for a sum of booleans: four
        # times faster over a stack of full frames)
        untrusted = (clear.sum(axis=0, dtype=np.uint16)
                     < MIN_CLEAR_SHARE * len(pick)).astype(np.float32)
    else:
        background = np.asarray(background, np.float32)
        pick = spaced_indices(T, 10)
        clear = [fill_polygons(polygons_at(i), (H, W)) == 0 for i in pick]
    sampled = [frames_rgb[i] for i in pick]
    return background, background_tolerance(sampled, background, clear), untrusted


def read_tracking_frames(ctx, plate: Frames, background: Image | None, levels: int):
    """:func:`read_display_frames` for :func:`track_features`: ``(frames, pyramids,
    background or None)``, each frame's luma pyramid (:func:`luma_pyramid`) made from
    it in float32 as it is read, the frame then kept in float16.

    The display-referred frames are held all shot long (the clean plate's median and
    the background test read them), and in float32 they were more than half the
    tracker's memory: 25 MB a 1920x1080 frame, so a 500-frame HD shot did not fit in
    24 GB.  float16's step is under 1/2000 over the display range, finer than an 8- or
    10-bit source's; the median already rounds its samples to it, and the pyramids,
    which the alignments read, are the float32 frames' own."""
    frames, pyramids = [], []
    for n in ctx.progress(plate.frame_numbers, desc=f"{ctx.node_id} read"):
        rgb = frame_display_rgb(plate.frame(n))
        pyramids.append(luma_pyramid(rgb, levels))
        frames.append(rgb.astype(np.float16))
    return frames, pyramids, _display_background(ctx, plate, background)


def read_display_frames(ctx, plate: Frames, background: Image | None):
    """Every plate frame and the clean plate (if given), display-referred, for a
    tracking node: ``(frames, background or None)``; a clean plate of another size is
    the node's error."""
    frames = [frame_display_rgb(plate.frame(n))
              for n in ctx.progress(plate.frame_numbers, desc=f"{ctx.node_id} read")]
    return frames, _display_background(ctx, plate, background)


def _display_background(ctx, plate: Frames, background: Image | None):
    """A given clean plate display-referred (None: none), the node's error if it is
    not the plate's size."""
    if background is None:
        return None
    if background.shape != (plate.height, plate.width):
        raise ctx.error(f"the background is {background.shape[1]}x{background.shape[0]}, "
                        f"the plate {plate.width}x{plate.height}")
    return frame_display_rgb(background)


# ----------------------------------------------------------------------------- node


def key_shapes(keys: Tracks, frame_numbers, image_size) -> tuple[dict, dict]:
    """The key polygons of ``keys`` at the plate's frames, as
    ``({feature: {frame index: (V, 2)}}, {feature: layer})``.

    A key is a frame where every vertex of the feature is finite.  Raises ValueError
    naming the feature (the node adds its own name) for a
    feature with no key inside the plate's frames, a key with fewer than 3 vertices, or
    keys drawn for another image size.
    """
    if tuple(keys.image_size) != tuple(image_size):
        raise ValueError(f"the keys are drawn for a {keys.image_size[0]}x"
                         f"{keys.image_size[1]} image, the plate is {image_size[0]}x"
                         f"{image_size[1]}")
    index = {int(n): i for i, n in enumerate(frame_numbers)}
    shapes, layers = {}, {}
    for name in keys.features:
        P = keys.polygons[name]
        if P.shape[1] < 3:
            raise ValueError(f"feature {name!r}: a key shape needs at least 3 vertices, "
                             f"it has {P.shape[1]}")
        k = {}
        lay = None
        for row, frame in enumerate(keys.frames):
            if int(frame) in index and np.isfinite(P[row]).all():
                k[index[int(frame)]] = np.array(P[row], np.float64)
                if lay is None:
                    lay = float(keys.layers[name][row])
        if not k:
            keyed = [int(f) for r, f in enumerate(keys.frames) if np.isfinite(P[r]).all()]
            where_keys = (f"its key frames {keyed[:5]}{'...' if len(keyed) > 5 else ''}"
                          if keyed else "it has no key frame at all")
            raise ValueError(f"feature {name!r} has no key frame inside the plate's "
                             f"frames {frame_numbers[0]}-{frame_numbers[-1]} ({where_keys})")
        shapes[name] = k
        layers[name] = lay
    return shapes, layers


class TrackFeatures(Node):
    """Track every feature over the plate from its key shapes (issue 19; thesis ch. 6).

    Each feature follows its key polygon by direct image alignment of the key frame's
    own texture (inverse-compositional Lucas-Kanade on a pyramid, robust, with a gain
    and bias), started from the frame-to-frame estimate and from its neighbours'
    motion; with several keys the tracks from both sides are blended so the result
    passes through every key exactly.  Pixels matching the static background (the
    ``background`` clean plate, else one estimated from a first pass) and pixels of
    nearer features (layer order) do not pull it.  Frames where it cannot be followed
    (hidden, out of frame, lost: confidence under ``min_confidence``) are NaN.  The
    forward and backward sweeps are independent and, on Linux with two cores or more
    (``NODEGRAPH_THREADS``), run in two processes, with the same result.  Method and
    measurements: docs/tracking.md.
    """

    version = 17
    inputs = (Input("plate", Frames, "the source plate"),
              Input("keys", Tracks, "key shapes: each feature's polygon at one or more "
                    "key frames, NaN (null) elsewhere"),
              Input("background", Image, "a clean plate (default: estimated from a first "
                    "tracking pass)", optional=True))
    outputs = (Output("tracks", Tracks, "the tracked polygons at every plate frame, with "
                      "per-frame confidence; NaN where lost"),)
    params = (
        Param("model", "str", "similarity", "each feature's motion: similarity (LCAT: "
              "translation, rotation, uniform scale), affine, perspective", choices=MODELS),
        Param("min_confidence", "float", 0.5, "confidence (aligned correlation times "
              "visible share) under which a feature is reported lost", min=0.0, max=1.0),
        Param("levels", "int", 4, "image pyramid levels (each halves the size; more "
              "follow faster motion)", min=1, max=8),
        Param("max_points", "int", 2000, "template pixels sampled per feature and level",
              min=50, max=200000),
        Param("occlusion_dilate", "int", 2, "pixels a nearer feature's polygon grows by "
              "before its pixels are masked out", min=0, max=64),
        Param("articulate", "bool", True, "solve the parts' tracks together under the "
              "joints their key shapes imply, so a part followed confidently but wrongly "
              "is put back between its neighbours (docs/tracking.md)"),
        Param("trunk_scale", "float", 0.0, "how firmly the trunk (the part joined to the "
              "most others at the keys, a torso) keeps its key's scale against what its "
              "texture says, for a subject at a steady distance whose clothes change "
              "shape (1: as firmly as the texture; 0: free, the default: "
              "docs/tracking.md step 8)", min=0.0),
        Param("silhouette", "float", 1.0, "how much a candidate pose is marked down for "
              "putting the part's pixels on the clean plate's background when the "
              "candidates are compared (the power of the share landed on the subject; "
              "0: by texture match alone; docs/tracking.md step 5)", min=0.0),
    )

    def compute(self, ctx, plate, keys, background=None):
        p = ctx.params
        size = (plate.width, plate.height)
        try:
            shapes, layers = key_shapes(keys, plate.frame_numbers, size)
        except ValueError as e:
            raise ctx.error(str(e)) from None
        frames, pyramids, bg = read_tracking_frames(ctx, plate, background, p["levels"])
        result = track_features(frames, shapes, layers, p["model"], bg, p["levels"],
                                p["min_confidence"], p["max_points"],
                                p["occlusion_dilate"],
                                progress=lambda it: ctx.progress(it, desc=ctx.node_id),
                                articulate=p["articulate"],
                                trunk_scale=p["trunk_scale"],
                                silhouette=p["silhouette"], pyramids=pyramids)
        T = len(frames)
        for name, poly in result.polygons.items():
            lost = ~np.isfinite(poly).all(axis=(1, 2))
            if lost.all():
                ctx.warn(f"feature {name!r} could not be followed at any frame but its keys")
            elif lost.mean() > 0.5:
                ctx.warn(f"feature {name!r} is lost at {int(lost.sum())} of {T} frames")
        layer_rows = {n: np.full(T, layers[n]) for n in shapes}
        return {"tracks": Tracks(np.array(plate.frame_numbers), size, result.polygons,
                                 layer_rows, result.confidence)}
