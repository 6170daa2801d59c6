"""Video re-synthesis: a clean background plate and re-textured features (thesis 7.5).

Plain functions first, then the nodes ``BackgroundPlate`` and ``Retexture``.
"""

from __future__ import annotations

from collections import OrderedDict
from threading import Lock

import cv2
import networkx as nx
import numpy as np

from ..graph.node import Input, Node, Output, Param
from ..graph.threads import thread_map
from ..graph.types import PIXEL_TYPES, Frames, Image, Poses, Tracks, hash_values
from .affine import affine_points
from .matte import (MATTE_REFINEMENTS, blended_source_points, corner_coefficient,
                    grow_colour, inverse_skinning, joint_skinning_weights,
                    offset_for_area, offset_polygon, polygon_distance,
                    polygon_perimeter, rim_beyond_polygons, rim_continued_inside, rim_widths,
                    skinning_weights, subject_matte)
from .pose import _rot
from .raster import (BBox, coverage_in_box, dilate_mask, disk, over, polygon_areas,
                     polygon_bbox, polygons_mask)
from .synthetic import linear_to_srgb

TRANSFORM_KINDS = ("similarity", "affine")


# ----------------------------------------------------------------------------- transforms


def fit_reference_transforms(reference, polygons, kind: str = "similarity"):
    """Least-squares transforms mapping a reference polygon onto tracked polygons.

    ``reference`` is ``(V, 2)`` (frame-1 coordinates, ``Skeleton.features[f].reference``),
    ``polygons`` is ``(T, V, 2)`` (``Tracks.polygons[f]``), NaN where a vertex is lost.
    ``kind`` is ``"similarity"`` (rotation, uniform scale, translation: the doll's own
    model, and less sensitive to tracker noise) or ``"affine"`` (also follows shear).

    Returns ``(A, b, ok)``: ``A`` ``(T, 2, 2)``, ``b`` ``(T, 2)`` with
    ``polygon[t] ~= reference @ A[t].T + b[t]``, and ``ok`` ``(T,)`` False where too
    few vertices are visible (2 for a similarity, 3 non-collinear for an affine); those
    frames get NaN transforms.  This is the "original pose" of a feature at a source
    frame that re-texturing maps texture through (issue 7), and works for any tracks.
    """
    ref = np.asarray(reference, dtype=np.float64)
    pol = np.asarray(polygons, dtype=np.float64)
    if pol.ndim == 2:
        pol = pol[None]
    if kind not in TRANSFORM_KINDS:
        raise ValueError(f"unknown transform kind {kind!r}")
    T = pol.shape[0]
    w = (np.isfinite(pol).all(axis=2) & np.isfinite(ref).all(axis=1)[None]).astype(np.float64)
    n = w.sum(axis=1)                                              # (T,)
    A = np.full((T, 2, 2), np.nan)
    b = np.full((T, 2), np.nan)
    ok = n >= (2 if kind == "similarity" else 3)
    if not ok.any():
        return A, b, ok
    refz = np.nan_to_num(ref)[None]                                # (1, V, 2)
    polz = np.where(w[..., None] > 0, pol, 0.0)
    nn = np.maximum(n, 1.0)[:, None]
    mu_r = (w[..., None] * refz).sum(1) / nn                       # (T, 2)
    mu_p = (w[..., None] * polz).sum(1) / nn
    rc = (refz - mu_r[:, None]) * w[..., None]
    pc = (polz - mu_p[:, None]) * w[..., None]
    if kind == "similarity":
        # x' = a x - c y, y' = c x + a y (closed form of the centred least squares)
        den = (rc ** 2).sum(axis=(1, 2))
        a = (rc * pc).sum(axis=(1, 2))
        c = (rc[..., 0] * pc[..., 1] - rc[..., 1] * pc[..., 0]).sum(1)
        good = ok & (den > 1e-12)
        a = a[good] / den[good]
        c = c[good] / den[good]
        A[good] = np.stack([np.stack([a, -c], -1), np.stack([c, a], -1)], -2)
        ok = good
    else:
        # centred normal equations: A = (P^T R)(R^T R)^-1, per frame
        RR = np.einsum("tvi,tvj->tij", rc, rc)
        PR = np.einsum("tvi,tvj->tij", pc, rc)
        det = np.linalg.det(RR)
        scale = np.einsum("tii->t", RR) ** 2
        good = ok & (np.abs(det) > 1e-9 * np.maximum(scale, 1e-300))
        A[good] = PR[good] @ np.linalg.inv(RR[good])
        ok = good
    b[ok] = mu_p[ok] - np.einsum("tij,tj->ti", A[ok], mu_r[ok])
    return A, b, ok


def apply_transform(A, b, points):
    """``points @ A.T + b`` for one transform (``A`` ``(2, 2)``, ``b`` ``(2,)``), in a
    fixed order of operations (no BLAS: the same bits on every machine); one point
    ``(2,)`` gives one point."""
    p = np.asarray(points, dtype=np.float64)
    return affine_points(A, b, p.reshape(-1, 2)).reshape(p.shape)


def source_transforms(skeleton, tracks, kind: str = "similarity"):
    """Every skeleton feature's original transform at every tracks row.

    ``{feature: (A (T, 2, 2), b (T, 2), ok (T,))}``: the least-squares map of the
    feature's reference polygon onto its tracked polygon (:func:`fit_reference_transforms`).
    Features of the skeleton that the tracks lack get ``ok`` all False.
    """
    out = {}
    T = tracks.n_frames
    for name, ref in skeleton.features.items():
        if name in tracks.polygons:
            out[name] = fit_reference_transforms(ref.reference, tracks.polygons[name], kind)
        else:
            out[name] = (np.full((T, 2, 2), np.nan), np.full((T, 2), np.nan),
                         np.zeros(T, bool))
    return out


def _turn(A):
    """The rotation angle of 2x2 maps ``A`` (..., 2, 2): of their closest rotation."""
    return np.arctan2(A[..., 1, 0] - A[..., 0, 1], A[..., 0, 0] + A[..., 1, 1])


def _interp_rows(want, rows, values):
    """``values`` (len(rows), ...) linearly interpolated at ``want`` entry by entry (held
    beyond the ends, as np.interp)."""
    flat = values.reshape(len(rows), -1)
    out = np.stack([np.interp(want, rows, flat[:, i]) for i in range(flat.shape[1])], -1)
    return out.reshape((len(want),) + values.shape[1:])


def _placed_diameters(polygons):
    """``(polygons, diameters)`` of the frames where a part is placed (``polygons``
    (T, V, 2), NaN where not), its diameter the largest distance between two vertices;
    ``(None, None)`` if it is never placed."""
    p = np.asarray(polygons, np.float64)
    ok = np.isfinite(p).all(axis=(1, 2))
    if not ok.any():
        return None, None
    q = p[ok]
    return q, np.linalg.norm(q[:, :, None] - q[:, None, :], axis=3).max(axis=(1, 2))


def part_length(polygons: np.ndarray) -> float:
    """A part's length in px: the median over the frames where it is placed of its
    polygon's diameter (largest distance between two vertices); ``polygons`` (T, V, 2),
    NaN where not placed.  0 if it is never placed."""
    _, d = _placed_diameters(polygons)
    return 0.0 if d is None else float(np.median(d))


def part_width(polygons: np.ndarray) -> float:
    """A part's width in px: the median over the frames where it is placed of its
    polygon's area over its diameter (a strip's width); ``polygons`` (T, V, 2), NaN
    where not placed.  0 if it is never placed."""
    q, d = _placed_diameters(polygons)
    if q is None:
        return 0.0
    return float(np.median(polygon_areas(q) / np.maximum(d, 1e-9)))


def part_velocity(A, b, row: int, frames):
    """A part's image motion at tracks row ``row`` as an affine field ``v(x) = M x + m``
    (px per frame): the central difference of its transforms ``A`` (T, 2, 2), ``b``
    (T, 2) between the rows beside (one-sided at an end or beside an unplaced row,
    zero where neither is placed), over ``frames`` (the rows' frame numbers).  A
    point ``x`` of the part at ``row`` is ``x_r = A_r A_row^-1 (x - b_row) + b_r`` at
    row ``r``."""
    T = len(A)

    def ok(r):
        return 0 <= r < T and bool(np.isfinite(A[r]).all() and np.isfinite(b[r]).all())

    if not ok(row) or abs(np.linalg.det(A[row])) < 1e-12:
        return np.zeros((2, 2)), np.zeros(2)
    lo = row - 1 if ok(row - 1) else row
    hi = row + 1 if ok(row + 1) else row
    if lo == hi:
        return np.zeros((2, 2)), np.zeros(2)
    dt = float(frames[hi]) - float(frames[lo])
    inv = np.linalg.inv(A[row])
    M = (A[hi] - A[lo]) @ inv / dt
    m = ((b[hi] - b[lo]) - M @ b[row] * dt) / dt
    return M, m


def attach_allowances(src_polys: dict, joints, attached: float, share: float) -> dict:
    """How far beyond ``reach`` each part's matte may still be its subject where it is
    connected to it (mode="matte"): ``attached`` px, and for a part at the end of a
    chain (no child in the doll: a forearm, a shin, the head) at least ``share`` of its
    length (:func:`part_length`).  What the roto leaves out is at the chain's free
    ends: a hand beyond a forearm drawn to the wrist (an adult hand is about 0.7 of the
    forearm's length), a foot beyond the ankle, hair; a fixed ``attached`` in px is
    right at one resolution and one subject size only.  A part with a child has its
    neighbour at its end, so it keeps ``attached``: matte touching the torso far from
    it is more likely a background change than the subject.  ``{feature: px}``."""
    parents = {p for p, _, _ in joints}
    out = {}
    for f, polys in src_polys.items():
        allow = float(attached)
        if f not in parents and share > 0:
            allow = max(allow, float(share) * part_length(polys))
        out[f] = allow
    return out


def hold_lost_on_parents(src: dict, parents: dict, order) -> tuple[dict, dict]:
    """Source transforms for the rows where a part's track is lost but its parent's
    place is known: the part's transform relative to its parent (``P^-1 F``),
    interpolated in time between the nearest rows where both are known and held
    beyond them, composed with the parent's.  A lost forearm then still has a place in
    the base frame, where its hand and its rim are moved from (a part lost at a frame
    is not gone from it); its texture still comes only from rows where it was tracked.

    The relative map is interpolated about the joint's pivot ``c`` (frame 1): a turn
    (unwrapped angle), the rotation-free rest ``R(-theta) A`` (the scale, for a
    similarity) entry by entry, and where it carries the pivot, ``R(c) - c`` (zero for
    a perfect hinge), so a part turning steadily on its joint is placed exactly.
    ``src`` is :func:`source_transforms`'s ``{f: (A, b, ok)}``, ``parents`` ``{child:
    (parent, pivot (2,))}``, ``order`` the features parents first.  Returns ``(src with
    A, b filled there and ok unchanged, {f: placed (T,) bool})``.
    """
    out = {f: (np.array(A, np.float64), np.array(b, np.float64), ok)
           for f, (A, b, ok) in src.items()}
    placed = {f: np.asarray(ok, bool).copy() for f, (_, _, ok) in src.items()}
    for f in order:
        if f not in parents or f not in out or parents[f][0] not in out:
            continue
        p, c = parents[f][0], np.asarray(parents[f][1], np.float64)
        A, b, ok = out[f]
        Ap, bp, _ = out[p]
        known = np.asarray(ok, bool) & placed[p]
        lost = ~np.asarray(ok, bool) & placed[p]
        if not known.any() or not lost.any():
            continue
        rows, want = np.nonzero(known)[0], np.nonzero(lost)[0]
        inv = np.linalg.inv(Ap[rows])
        Ar = inv @ A[rows]
        br = np.einsum("tij,tj->ti", inv, b[rows] - bp[rows])
        slip = Ar @ c + br - c                 # where the relative map takes the pivot
        theta = np.unwrap(_turn(Ar))
        rest = _rot(-theta) @ Ar
        Ar_t = _rot(np.interp(want, rows, theta)) @ _interp_rows(want, rows, rest)
        slip_t = _interp_rows(want, rows, slip)
        br_t = c + slip_t - Ar_t @ c
        A[want] = Ap[want] @ Ar_t
        b[want] = np.einsum("tij,tj->ti", Ap[want], br_t) + bp[want]
        placed[f][want] = True
    return out, placed


def edited_transforms(poses) -> dict:
    """Each feature's transform frame-1 -> edited pose, per pose row (forward kinematics,
    docs/thesis.md item 12): ``{feature: (A (N, 2, 2), b (N, 2))}``."""
    from .pose import tree_transforms
    out = {}
    for tree in poses.skeleton.trees:
        out.update(tree_transforms(poses.skeleton, tree, poses.values, poses.labels))
    return out


# ----------------------------------------------------------------------------- eq. 7.32


def pose_distances(reference, A_src, b_src, A_edit, b_edit) -> np.ndarray:
    """d_t of eq. 7.32: mean vertex distance between the original feature at every
    source row t (``reference`` through ``A_src[t], b_src[t]``) and the edited feature
    (``reference`` through ``A_edit, b_edit``).  ``(T,)``; NaN where the source is unknown."""
    ref = np.asarray(reference, dtype=np.float64)
    orig = np.einsum("tij,vj->tvi", A_src, ref) + b_src[:, None]
    edit = affine_points(A_edit, b_edit, ref)
    return np.linalg.norm(orig - edit[None], axis=2).mean(axis=1)


def choose_source_frame(distances, source_frames, time, alpha: float = 1.0,
                        beta: float = 0.1) -> int:
    """Eq. 7.32: the row t minimising ``alpha d_t + beta |t - i|`` (docs/thesis.md item 22).

    ``distances`` ``(T,)`` (NaN rows, where the feature was not seen, are never chosen),
    ``source_frames`` the rows' frame numbers, ``time`` the pose's source time i (a
    float once re-timed).  Large ``beta`` keeps texture near in time (lighting changes
    quickly); large ``alpha`` near in pose.  Ties go to the earlier row.  Returns -1 when
    no row is usable.
    """
    d = np.asarray(distances, dtype=np.float64)
    cost = alpha * d + beta * np.abs(np.asarray(source_frames, dtype=np.float64) - time)
    cost = np.where(np.isfinite(cost), cost, np.inf)
    k = int(np.argmin(cost))
    return k if np.isfinite(cost[k]) else -1


def textured_rows(usable, confidence, least: float) -> dict:
    """Per feature, the tracks rows its texture may be taken from: the ``usable`` ones
    (tracked, in the plate) whose track ``confidence`` (a Tracks' per-frame confidence,
    where it has one) is at least ``least``.  A track followed to the wrong place keeps
    a polygon with a middling confidence (the real shot's left forearm at frame 57,
    0.67, with the hands together overhead after the last key, where the tracks are
    off the arms: eq. 7.32 took the raised forearm's texture at frame 21 from there);
    the default, 0.75, is the bar TrackFeatures asks of a frame before it takes the
    frame's pixels into a part's texture, (1 + min_confidence) / 2.  A feature with no
    row that good keeps all its usable rows, and a feature without a confidence all
    of them."""
    out = {}
    for f, ok in usable.items():
        c = confidence.get(f)
        good = ok if c is None else ok & (np.nan_to_num(np.asarray(c, np.float64)) >= least)
        out[f] = good if good.any() else ok
    return out


def search_order(start: int, n_rows: int, hole_search: int) -> list[int]:
    """Rows to take texture from, in the thesis's order: t, t-1, t+1, t-2, t+2, ...
    up to ``hole_search`` frames away (docs/thesis.md item 23), clipped to ``[0, n_rows)``."""
    order = [start]
    for k in range(1, int(hole_search) + 1):
        order += [r for r in (start - k, start + k) if 0 <= r < n_rows]
    return order


# ----------------------------------------------------------------------------- masks


# ----------------------------------------------------------------------------- background


def colour_channels(channel_names) -> list[str]:
    """The colour channels of an image: R, G, B (those present), else Y."""
    names = [c for c in ("R", "G", "B") if c in channel_names]
    if not names and "Y" in channel_names:
        names = ["Y"]
    if not names:
        raise ValueError(f"no colour channels (R, G, B or Y) among {list(channel_names)}")
    return names


def masked_median_box(stack, clear: np.ndarray, y0: int, y1: int, x0: int = 0,
                      x1: int | None = None, step: int = 1, rounding=None) -> np.ndarray:
    """:func:`masked_temporal_median` over rows ``y0:y1:step`` and columns
    ``x0:x1:step`` only ((h, w, C) float32; 0 where no sample is clear).  A pixel's
    median depends on its own samples alone, so the boxes of a tiling give, bit for
    bit, the median of the whole frame."""
    S = len(stack)
    C = stack[0].shape[2]
    sl = (slice(y0, y1, step), slice(x0, x1, step))
    mask = clear[(slice(None),) + sl]
    h, w = mask.shape[1:]
    # an unclear sample plus infinity sorts past every clear one (a NaN one too, to
    # the same effect: past the median's ranks); a clear one plus 0 is itself
    unclear = np.where(mask, np.float32(0.0), np.float32(np.inf))[..., None]
    x = np.empty((S, h, w, C), np.float32)
    for s, f in enumerate(stack):
        np.add(f[sl] if rounding is None else f[sl].astype(rounding, copy=False),
               unclear[s], out=x[s])
    # (each pixel's samples side by side before the sort: sorting S contiguous values
    # a pixel was twice as fast as sorting along the first axis, same values)
    x = np.ascontiguousarray(x.transpose(1, 2, 3, 0)).reshape(-1, S)
    x.sort(axis=1)
    n = np.repeat(mask.sum(axis=0).reshape(-1), C)
    rows = np.arange(len(x))
    lo = x[rows, np.maximum((n - 1) // 2, 0)]
    hi = x[rows, np.minimum(n // 2, S - 1)]
    band = (0.5 * (lo + hi)).reshape(h, w, C)
    band[~np.isfinite(band)] = 0.0
    return band


def masked_temporal_median(stack, clear: np.ndarray, rows: int = 64, rounding=None):
    """Per-pixel median of ``stack`` ``(S, H, W, C)`` over the samples where ``clear``
    ``(S, H, W)`` is True (docs/thesis.md item 24).

    ``stack`` is an array or a sequence of ``S`` ``(H, W, C)`` frames (then no copy of
    them all is made); with ``rounding`` (a dtype, e.g. float16) the samples are first
    rounded to it, as a stack stored in it would be.  Returns ``(median (H, W, C)
    float32, seen (H, W) bool)``; pixels never clear are 0 and ``seen`` False.  Works
    in bands of ``rows`` rows so the float32 temporaries stay small
    (:func:`masked_median_box`); unclear samples sort to the end (+inf), so the median
    of the ``n`` clear ones is the mean of sorted entries ``(n-1)//2`` and ``n//2``.
    """
    H, W, C = stack[0].shape
    med = np.zeros((H, W, C), np.float32)

    def band_median(y0):
        y1 = min(H, y0 + rows)
        med[y0:y1] = masked_median_box(stack, clear, y0, y1, rounding=rounding)

    # (bands are independent, and numpy's sort lets go of the GIL)
    thread_map(band_median, range(0, H, rows))
    return med, clear.any(axis=0)


def inpaint_holes(image: np.ndarray, holes: np.ndarray, radius: int = 5) -> np.ndarray:
    """Fill ``holes`` (H, W) of ``image`` (H, W, C) float32 by cv2.inpaint.

    Only the holes' bounding box (plus a margin) is processed, per channel (cv2 inpaints
    float images one channel at a time).  Navier-Stokes, not Telea: in opencv 5.1 Telea
    on a float32 image returns values far outside the input's range (measured -1.08 to
    1.67 inside a hole in a 0.30-0.31 image), NS stays within it.  Returns a new array.
    """
    out = np.array(image, dtype=np.float32, copy=True)
    if not holes.any():
        return out
    ys, xs = np.nonzero(holes)
    m = 2 * int(radius) + 2
    H, W = holes.shape
    y0, y1 = max(0, ys.min() - m), min(H, ys.max() + 1 + m)
    x0, x1 = max(0, xs.min() - m), min(W, xs.max() + 1 + m)
    mask = holes[y0:y1, x0:x1].astype(np.uint8)
    if mask.all():
        # nothing to inpaint from: a plate that is all subject; grey keeps it visible
        out[y0:y1, x0:x1] = 0.18
        return out
    def channel(c):
        band = np.ascontiguousarray(out[y0:y1, x0:x1, c])
        out[y0:y1, x0:x1, c] = cv2.inpaint(band, mask, float(radius), cv2.INPAINT_NS)
    thread_map(channel, range(out.shape[2]))
    return out


def spaced_indices(n: int, count: int) -> np.ndarray:
    """Up to ``count`` indices into ``n`` items, evenly spaced, first and last included."""
    return np.unique(np.round(np.linspace(0, n - 1, min(int(count), n)))).astype(int)


def moving_pixels(display, neighbours, grow: int = 2) -> np.ndarray:
    """The pixels (H, W) bool where frame ``display`` (H, W, C, display-referred)
    differs from any of its ``neighbours`` (the frames beside it, the same) by more
    than the plate's own frame-to-frame noise, grown by ``grow`` px: the subject
    moving, wherever its roto does not reach (a shirt's side, hair, a hand).

    Display-referred, since compression and sensor noise are roughly uniform there.
    The difference is the largest over the channels; the noise level is the frame's
    75th percentile of it (most of a frame is static background, even with the
    subject large in frame; a compressed plate's median is exactly 0 where blocks
    were copied), and a difference counts above three times that, and above four
    8-bit steps (a compressed plate's flicker).  A uniformly coloured region that
    moves changes only at its edges: the growth takes in the pixels just inside them."""
    here = np.asarray(display, np.float32)
    moving = np.zeros(here.shape[:2], bool)
    for other in neighbours:
        d = np.abs(here - np.asarray(other, np.float32)).max(axis=-1)
        moving |= d > max(3.0 * float(np.percentile(d, 75)), 4.0 / 255)
    if grow > 0 and moving.any():
        moving = dilate_mask(moving, grow) > 0
    return moving


def background_plate(plate, tracks, samples: int = 15, dilate: int = 3,
                     inpaint_radius: int = 5, still: bool = False):
    """A clean plate: the per-pixel temporal median over frames where no feature covers
    the pixel, inpainted where no frame is clear (docs/thesis.md item 24).

    ``plate`` is a :class:`Frames`, ``tracks`` its :class:`Tracks`; ``samples`` frames
    evenly spaced over the frames both share are used (for speed), each feature's
    polygon dilated by ``dilate`` pixels (tracks are a little off, and edges are
    anti-aliased blends), and, if the plate has an alpha channel, only where it is 1
    (a stabilised plate has no picture beyond its edge).

    With ``still``, a sample also counts only where the plate is still against the
    frames beside it (:func:`moving_pixels`): a rough roto leaves the subject's rims,
    hair and hands outside every polygon, and where the subject spends most of the shot
    those make the median a ghost of the subject (the jumping-jacks man's shirt, head
    and arms, pale in the clean plate).  The background is still (locked off, or
    stabilised), the subject moves.  Where no sample is both (the subject is there,
    moving, in every one), the background was never seen and is inpainted like any
    pixel every polygon covers, and reported unseen.  Off by default: Retexture shows
    what a clean plate holds wherever an edit uncovers it, and there the ghost is the
    lesser evil (the jumping-jacks edit with a still-only plate: the neck of a head
    moved away is the sky inpainted, a white patch, where the ghost was skin-coloured;
    the edit otherwise unchanged to the eye).
    Returns ``(rgb (H, W, C) float32, channel names, never_clear (H, W) bool)``.
    """
    names = colour_channels(plate.channel_names)
    shared = [f for f in plate.frame_numbers if f in set(int(v) for v in tracks.frames)]
    if not shared:
        raise ValueError("the plate and the tracks share no frame")
    pick = spaced_indices(len(shared), samples)
    W, H = plate.width, plate.height
    full = BBox(0, 0, W, H)
    stack = np.empty((len(pick), H, W, len(names)), np.float16)
    clear = np.empty((len(pick), H, W), bool)
    frame_set = set(plate.frame_numbers)

    def colour(img):
        return np.stack([np.asarray(img.pixels[c], np.float32) for c in names], -1)

    def display(rgb):
        return linear_to_srgb(np.clip(rgb, 0.0, None))

    for s, k in enumerate(pick):
        n = shared[k]
        img = plate.frame(n)
        here = colour(img)
        stack[s] = here
        row = tracks.index_of(n)
        clear[s] = polygons_mask([p[row] for p in tracks.polygons.values()], full,
                                 dilate) == 0
        if "A" in img.pixels:
            # where the frame has no picture (a stabilised plate's border: alpha 0)
            # it shows nothing of the background either
            clear[s] &= np.asarray(img.pixels["A"]) >= 0.999
        if still:
            beside = [display(colour(plate.frame(m))) for m in (n - 1, n + 1)
                      if m in frame_set]
            if beside:
                clear[s] &= ~moving_pixels(display(here), beside)
    med, seen = masked_temporal_median(stack, clear)
    return inpaint_holes(med, ~seen, inpaint_radius), names, ~seen


# ----------------------------------------------------------------------------- texture


def texel_map(A_edit, b_edit, A_src, b_src):
    """The map from edited (output) coordinates to source coordinates, ``x_s = M x + m``.

    A feature carries its own texture: a point of the edited feature came from frame-1
    point ``A_edit^-1 (x - b_edit)``, which the source frame shows at ``A_src`` of it
    (edited transform composed with the inverse of the source transform, issue 7).
    """
    M = np.asarray(A_src) @ np.linalg.inv(np.asarray(A_edit))
    return M, np.asarray(b_src) - M @ np.asarray(b_edit)


def cv2_inverse_map(M, m, out_origin, src_origin) -> np.ndarray:
    """The 2x3 matrix for ``cv2.warpAffine(..., WARP_INVERSE_MAP)`` between two crops.

    ``out_origin``/``src_origin`` are the crops' top-left pixel ``(x0, y0)``.  cv2
    puts pixel centres at integers, nodegraph at +0.5 (types.py), hence the offsets.
    """
    o = np.asarray(out_origin, dtype=np.float64) + 0.5
    s = np.asarray(src_origin, dtype=np.float64) + 0.5
    return np.hstack([M, (M @ o + m - s)[:, None]])


def remap_points(image: np.ndarray, x, y, row: int = 4096) -> np.ndarray:
    """``image`` sampled bilinearly at the points ``(x, y)`` (N,) (cv2 pixel convention),
    0 outside: (N,) or (N, C).  cv2.remap over a (N / row, row) map (its maps must be
    under 32767 on a side)."""
    n = len(x)
    rows = max(1, -(-n // row))
    mx = np.full(rows * row, -10.0, np.float32)
    my = np.full(rows * row, -10.0, np.float32)
    mx[:n], my[:n] = x, y
    out = cv2.remap(image, mx.reshape(rows, row), my.reshape(rows, row), cv2.INTER_LINEAR,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
    return out.reshape(rows * row, *image.shape[2:])[:n]


def feather_weight(region: np.ndarray, feather: float) -> np.ndarray:
    """Blend weight of a rebuilt region: 1 on ``region`` (uint8), easing to 0 over
    ``feather`` pixels outside it (smoothstep of the distance), float32."""
    if feather <= 0:
        return region.astype(np.float32)
    dist = cv2.distanceTransform((region == 0).astype(np.uint8), cv2.DIST_L2, 3)
    x = np.clip(1.0 - dist / float(feather), 0.0, 1.0)
    return (x * x * (3.0 - 2.0 * x)).astype(np.float32)


def hidden_by_nearer(box: BBox, nearer) -> np.ndarray:
    """``box.shape`` bool: the pixels of ``box`` fully covered (>= 0.9999) by any of
    ``nearer``, a list of ``(box, coverage)`` of the features painted later."""
    hidden = np.zeros(box.shape, bool)
    for g_box, g_cov in nearer:
        gi = _intersect(g_box, box)
        if not gi.empty:
            hidden[_sub(box, gi)] |= g_cov[_sub(g_box, gi)] >= 0.9999
    return hidden


def _intersect(a: BBox, b: BBox) -> BBox:
    return BBox(max(a.x0, b.x0), max(a.y0, b.y0), min(a.x1, b.x1), min(a.y1, b.y1))


def _sub(box: BBox, inner: BBox):
    """Slices of ``inner`` within an array covering ``box``."""
    return (slice(inner.y0 - box.y0, inner.y1 - box.y0),
            slice(inner.x0 - box.x0, inner.x1 - box.x0))


def _union_box(boxes) -> BBox | None:
    boxes = [b for b in boxes if b is not None]
    if not boxes:
        return None
    return BBox(min(b.x0 for b in boxes), min(b.y0 for b in boxes),
                max(b.x1 for b in boxes), max(b.y1 for b in boxes))


REBUILD_MODES = ("changed", "subject")
RENDER_MODES = ("matte", "polygons")
#: least alpha the matte must have beyond the polygons to count as a rim to warp
RIM_FLOOR = 0.15
#: least estimated roto width (px) the polygons are grown or shrunk by
MIN_ROTO_WIDTH = 0.25


def background_dilate(mode: str, dilate: int, reach: float) -> int:
    """Pixels the polygons grow by when Retexture builds its own clean plate: in
    mode="matte" the subject may reach ``reach`` px beyond its roto, and a rim left in
    the clean plate would be keyed as background."""
    return int(dilate) + (int(np.ceil(reach)) if mode == "matte" else 0)


def given_matte_channel(channel_names) -> str:
    """The channel of a separate matte input used when none is named: A, else Y, else
    matte, else the first."""
    for name in ("A", "Y", "matte"):
        if name in channel_names:
            return name
    return list(channel_names)[0]


class Retexturer:
    """Re-synthesis of a plate with edited poses (thesis 7.5; docs/thesis.md items 22-23).

    Holds the sequence-level analysis (every feature's source transform at every tracks
    row, its edited transform at every pose row, the layers), computed once; then
    :meth:`render` builds one output frame, reading only the source frames it needs.

    Per output frame and feature: the edited polygon by forward kinematics; the source
    row t by eq. 7.32 (:func:`choose_source_frame`, ``i`` the pose's source time); its
    texture warped from t through :func:`texel_map` on the feature's bounding box only
    (cv2.warpAffine), edge pixels over the background unpremultiplied against the clean
    plate; texels occluded there by a nearer feature (or outside the image) taken from
    t-1, t+1, t-2, ... up to ``hole_search`` rows; slivers still missing grown from
    their neighbours (:func:`.matte.grow_colour`, across the band a nearer feature's
    occlusion mask takes off every frame, then ``hole_extend`` px), then the mean colour
    of the recovered texture.  Features are composited back to front by layer with
    their exact anti-aliased coverage over the background, inside the region covered by
    the subject before or after the edit (dilated, then feathered); elsewhere the plate
    is kept as it is, grain and all.  Only features that changed (mean vertex shift over
    ``change_tolerance``) open a region, unless ``rebuild="subject"``.
    """

    def __init__(self, plate, tracks, poses, background=None, alpha: float = 1.0,
                 beta: float = 0.1, hole_search: int = 16, dilate: int = 2,
                 feather: float = 2.0, occlusion_dilate: int = 1,
                 rebuild: str = "changed", change_tolerance: float = 0.25,
                 transform: str = "similarity", background_samples: int = 15,
                 hole_extend: int = 1, edge_coverage: float = 0.2, texture_cache: int = 64,
                 mode: str = "matte", matte: str = "", matte_low: float = 0.02,
                 matte_high: float = 0.09, matte_radius: int = 1, matte_eps: float = 1e-3,
                 reach: float = 8.0, core: float = 4.0, claim: float = 0.0,
                 blend: float = 3.0, matte_refine: str = "projection", fit_roto: bool = True,
                 grow: float = 0.0, attached: float = 24.0, attached_share: float = 0.75,
                 stretch_joints: bool = False, source_confidence: float = 0.75,
                 motion_blur: float = 0.0, matte_frames=None,
                 unseen=None):
        if rebuild not in REBUILD_MODES:
            raise ValueError(f"unknown rebuild mode {rebuild!r}")
        if mode not in RENDER_MODES:
            raise ValueError(f"unknown mode {mode!r}")
        self.mode, self.matte_channel, self.matte_frames = mode, str(matte), matte_frames
        self.matte_low, self.matte_high = float(matte_low), float(matte_high)
        self.matte_radius, self.matte_eps = int(matte_radius), float(matte_eps)
        self.motion_blur = float(motion_blur)
        self.reach, self.core = float(reach), float(core)
        # how far beyond its polygons the subject may reach: ``reach``, and farther
        # where its matte attaches more (hands, feet, hair outside every polygon);
        # per part (``self.attach``) once the parts are known, below
        self.attached, self.attached_share = float(attached), float(attached_share)
        self.claim, self.blend = float(claim), float(blend)
        if matte_refine not in MATTE_REFINEMENTS:
            raise ValueError(f"unknown matte refinement {matte_refine!r}")
        self.matte_refine = matte_refine
        self.fit_roto_widths, self.grow = bool(fit_roto), float(grow)
        self.stretch_joints = bool(stretch_joints)
        if self.matte_channel and matte_frames is None \
                and self.matte_channel not in plate.channel_names:
            raise ValueError(f"matte channel {self.matte_channel!r} is not in the plate "
                             f"(channels {plate.channel_names})")
        if matte_frames is not None:
            self.matte_channel = self.matte_channel or given_matte_channel(
                matte_frames.channel_names)
            if self.matte_channel not in matte_frames.channel_names:
                raise ValueError(f"matte channel {self.matte_channel!r} is not in the matte "
                                 f"input (channels {matte_frames.channel_names})")
            if (matte_frames.height, matte_frames.width) != (plate.height, plate.width):
                raise ValueError(f"the matte input is {matte_frames.width}x"
                                 f"{matte_frames.height}, the plate {plate.width}x"
                                 f"{plate.height}")
        self.plate, self.tracks, self.poses = plate, tracks, poses
        self.alpha, self.beta = float(alpha), float(beta)
        self.hole_search, self.dilate, self.feather = int(hole_search), int(dilate), float(feather)
        self.occlusion_dilate = int(occlusion_dilate)
        # px next to a nearer feature that no source frame shows as clean texture
        self.occlusion_band = max(self.occlusion_dilate, 1) + 1
        self.hole_extend, self.edge_coverage = int(hole_extend), float(edge_coverage)
        self.rebuild, self.change_tolerance = rebuild, float(change_tolerance)
        self.background_samples = int(background_samples)
        self.names = colour_channels(plate.channel_names)
        self.shape = (plate.height, plate.width)
        sk = poses.skeleton
        self.features = [f for f in sk.features]
        # parts that share a joint: their skin blends inside a polygon too
        self.joints = [(j.parent, j.child, np.asarray(j.pivot, np.float64))
                       for t in sk.trees for j in t.joints]
        self.jointed = {frozenset((a, b)) for a, b, _ in self.joints}
        self.refs = {f: np.asarray(sk.features[f].reference, np.float64) for f in self.features}
        parents = {c: (p, pivot) for p, c, pivot in self.joints}
        # where a part is lost but its parent is not, it is held on its parent: its
        # pixels in that frame still move with it (``placed``); texture comes only
        # from frames where it was tracked (``usable``)
        self.src, placed = hold_lost_on_parents(
            source_transforms(sk, tracks, transform), parents,
            list(nx.topological_sort(sk.graph())))
        self._given_refs = dict(self.refs)
        self._grown = None
        self._widths = None        # given by use_roto_widths
        self.src_polys = {f: np.einsum("tij,vj->tvi", A, self.refs[f]) + b[:, None]
                          for f, (A, b, _) in self.src.items()}
        self.attach = attach_allowances(self.src_polys, self.joints, self.attached,
                                        self.attached_share)
        # with motion_blur, the widest band a part's blur is solved over: half its
        # width (a forearm blurred over more than that has no solid pixel left to take
        # its colour from; solved over its whole blur, the colour unpremultiplied
        # against the sky came out orange, the skin's difference from the sky amplified)
        least = max(self.matte_radius, 1)
        self.blur_widest = None if self.motion_blur <= 0 else {
            f: max(least, int(np.ceil(0.5 * part_width(P))))
            for f, P in self.src_polys.items()}
        self.edit = edited_transforms(poses)
        self.source_frames = np.asarray(tracks.frames, np.int64)
        self.plate_frames = np.asarray(sorted(plate.frame_numbers), np.int64)
        self._track_rows = {int(n): r for r, n in enumerate(self.source_frames)}
        # rows whose frame the plate holds: texture can only come from those
        in_plate = np.isin(self.source_frames, self.plate_frames)
        self.usable = {f: ok & in_plate for f, (_, _, ok) in self.src.items()}
        self.placed = {f: placed[f] & in_plate for f in self.src}
        self.textured = textured_rows(self.usable, tracks.confidence, source_confidence)
        self._background = None
        # pixels the clean plate never saw (inpainted), if known: given with the
        # background (the third result of background_plate), or found building it
        self._unseen = None if unseen is None else np.asarray(unseen, bool)
        if self._unseen is not None and self._unseen.shape != self.shape:
            raise ValueError(f"the unseen mask is {self._unseen.shape[::-1]}, the plate "
                             f"{self.shape[::-1]} (w x h)")
        if background is not None:
            missing = [c for c in self.names if c not in background.pixels]
            if missing:
                raise ValueError(f"background lacks colour channels {missing}")
            if background.shape != self.shape:
                raise ValueError(f"background is {background.shape[::-1]}, the plate "
                                 f"{self.shape[::-1]} (w x h)")
            self._background = background.stack(self.names)
        self.texture_cache = max(1, int(texture_cache))
        self._crops: OrderedDict = OrderedDict()
        self._geometry: OrderedDict = OrderedDict()
        self._mattes: OrderedDict = OrderedDict()     # row -> row_matte, a few recent
        self._lock = Lock()

    def __getstate__(self):            # picklable, for frame tasks in worker processes
        state = self.__dict__.copy()
        del state["_lock"]
        state["_crops"] = OrderedDict()
        state["_geometry"] = OrderedDict()
        state["_mattes"] = OrderedDict()
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._lock = Lock()

    def source_texture(self, f: str, row: int, read) -> np.ndarray:
        """Feature ``f``'s texture at tracks row ``row`` over its source box (see
        :meth:`source_geometry` and :meth:`source_colour`), from an LRU of rows.

        When a row is first needed its frame is read once and every feature's crop is
        cut from it, so a frame is read about once per process however many features
        and output frames take texture from it; ``texture_cache`` rows are kept (each is
        only the features' boxes, not the frame).
        """
        row = int(row)
        crops = self._lru_get(self._crops, row)
        if crops is not None:
            return crops.get(f)
        image = read(int(self.source_frames[row]))
        # mode="matte": an edge pixel's mix is the subject's matte, not the polygon's
        # coverage (rough roto's edge lies inside the limb, with the limb behind it)
        subject = self.row_matte(row, image) if self.mode == "matte" else None
        crops = {}
        for g in self.features:
            if self.usable[g][row]:
                sbox, a, _, edge = self.source_geometry(g, row)
                if sbox is not None:
                    matte = None
                    if subject is not None:
                        matte = np.zeros(sbox.shape, np.float32)
                        inter = _intersect(sbox, subject["box"])
                        if not inter.empty:
                            matte[_sub(sbox, inter)] = subject["alpha"][_sub(subject["box"],
                                                                             inter)]
                    crops[g] = self.source_colour(image, sbox, a, edge, matte)
        self._lru_put(self._crops, row, crops, self.texture_cache)
        return crops.get(f)

    def _lru_get(self, cache: OrderedDict, key):
        """``cache[key]`` marked as most recently used, or None."""
        with self._lock:
            got = cache.get(key)
            if got is not None:
                cache.move_to_end(key)
            return got

    def _lru_put(self, cache: OrderedDict, key, value, size: int) -> None:
        """Store ``value``, dropping the least recently used beyond ``size`` entries."""
        with self._lock:
            cache[key] = value
            while len(cache) > size:
                cache.popitem(last=False)

    # -- sequence-level pieces ----------------------------------------------------
    @property
    def background(self) -> np.ndarray:
        """The clean plate (H, W, C) float32: given, or built once from the plate."""
        with self._lock:
            if self._background is None:
                rgb, _, self._unseen = background_plate(
                    self.plate, self.tracks, self.background_samples,
                    background_dilate(self.mode, self.dilate, self.reach))
                self._background = rgb
        return self._background

    def edited_polygon(self, f: str, k: int) -> np.ndarray:
        A, b = self.edit[f]
        return affine_points(A[k], b[k], self.refs[f])

    def edited_layer(self, f: str, k: int) -> float:
        lay = self.poses.layers
        if lay is not None and f in lay:
            return float(lay[f][k])
        return float(self.poses.skeleton.features[f].layer)

    def source_row(self, f: str, k: int) -> int:
        """Eq. 7.32 for feature ``f`` at pose row ``k``: the tracks row to start from."""
        A_s, b_s, _ = self.src[f]
        A_e, b_e = self.edit[f]
        d = pose_distances(self.refs[f], A_s, b_s, A_e[k], b_e[k])
        d = np.where(self.textured[f], d, np.nan)
        return choose_source_frame(d, self.source_frames, float(self.poses.times[k]),
                                   self.alpha, self.beta)

    def base_frame(self, k: int) -> int:
        """The plate frame an output frame is built on: its own number if the plate has
        it, else the plate frame nearest the pose's source time."""
        n = int(self.poses.frames[k])
        if n in self.plate:
            return n
        i = float(self.poses.times[k])
        return int(self.plate_frames[np.argmin(np.abs(self.plate_frames - i))])

    # -- one feature's texture ----------------------------------------------------
    def source_geometry(self, f: str, row: int):
        """Where feature ``f``'s texture can be read at tracks row ``row`` (docs/thesis.md item 23).

        Returns ``(sbox, coverage, good, edge)`` over ``sbox`` (the fitted source
        polygon's box): its own exact coverage; ``good`` texels, not covered by a nearer
        feature in that frame (mask grown by ``occlusion_dilate``) and either wholly
        inside the polygon or on its anti-aliased edge with only the background behind
        (coverage at least ``edge_coverage``); ``edge`` the latter.  Depends on the
        tracks only, so it is cached: many output frames read the same rows.
        """
        key = (f, int(row))
        got = self._lru_get(self._geometry, key)
        if got is not None:
            return got
        poly = self.src_polys[f][row]
        sbox = polygon_bbox(poly, self.shape, pad=2)
        if sbox is None:
            got = (None, None, None, None)
        else:
            a = coverage_in_box(poly, sbox)
            layers = self.tracks.layers
            my_layer = layers[f][row] if f in layers else 0.0
            # mode="matte": the parts as grown to their matte (fit_roto), not the roto
            shapes = self.src_polys if self.mode == "matte" else self.tracks.polygons
            # (only the parts tracked here: a lost part's held place is a guess)
            others = [(g, shapes[g][row]) for g in self.tracks.polygons
                      if g != f and g in shapes and self.usable[g][row]]
            nearer = [p for g, p in others if layers[g][row] > my_layer]
            farther = [p for g, p in others if layers[g][row] <= my_layer]
            clear = np.ones(sbox.shape, bool)
            if nearer:
                clear = polygons_mask(nearer, sbox, self.occlusion_dilate) == 0
            edge = clear & (a >= self.edge_coverage) & (a < 0.999)
            if farther and edge.any():
                edge &= polygons_mask(farther, sbox) == 0
            good = (clear & (a >= 0.999)) | edge
            got = (sbox, a, good.astype(np.float32), edge)
        self._lru_put(self._geometry, key, got, 64 * max(1, len(self.features)))
        return got

    def source_colour(self, image, sbox: BBox, coverage, edge, matte=None) -> np.ndarray:
        """The plate's colour over ``sbox`` (h, w, C) float32, unpremultiplied on the
        ``edge`` pixels: there the plate is ``a F + (1 - a) B`` (own coverage ``a``,
        clean plate ``B``), so ``F = (P - (1 - a) B) / a``, and an edge re-composited
        with its new coverage blends like the plate did.  Given the subject's ``matte``
        there (mode="matte") ``a`` is the matte's, on every pixel under the polygon:
        a polygon's edge inside the limb (rough roto) has the limb behind it, not the
        background, and roto wider than the limb takes background in; then the crop
        has one more channel, the texel's alpha ``min(1, matte / coverage)``, so the
        layer takes only the subject along (h, w, C + 1)."""
        ys, xs = sbox.slices
        crop = np.stack([np.asarray(image.pixels[c][ys, xs], np.float32) for c in self.names],
                        -1)
        if matte is not None:
            # every pixel under the polygon the matte calls partly background (the
            # polygon's edge, and rough roto grown wider than the limb here) is
            # unpremultiplied against the clean plate; the texel's alpha, the share of
            # the polygon's coverage that is subject, goes with it
            mixed = (coverage > 0) & (matte < 0.999) & (matte >= self.edge_coverage)
            w = matte[mixed][:, None]
            crop[mixed] = (crop[mixed] - (1.0 - w) * self.background[ys, xs][mixed]) / w
            alpha = np.where(coverage > 0, np.clip(matte / np.maximum(coverage, 1e-6),
                                                   0.0, 1.0), 1.0)
            return np.concatenate([crop, alpha[..., None].astype(np.float32)], -1)
        if edge.any():
            bg = self.background[ys, xs][edge]
            w = coverage[edge][:, None]
            crop[edge] = (crop[edge] - (1.0 - w) * bg) / w
        return crop

    def feature_texture(self, f: str, k: int, box: BBox, cov: np.ndarray, read,
                        hidden: np.ndarray | None = None):
        """Texture (h, w, C) float32 of feature ``f`` at pose row ``k`` over ``box``.

        ``cov`` is the edited polygon's coverage there; ``read(frame)`` returns a
        source :class:`Image`; ``hidden`` marks texels a nearer edited feature covers
        wholly, which need no texture, so holes there never start a search of further
        frames.  Returns ``(texture, info)`` with the rows used and the fraction of
        visible interior texels left to the mean colour.
        """
        C = len(self.names) + (1 if self.mode == "matte" else 0)   # + alpha in matte
        need = cov > 0
        if hidden is not None:
            need &= ~hidden
        interior = (cv2.erode((cov >= 0.999).astype(np.uint8), disk(1)) > 0) & need
        colour = np.zeros((*box.shape, C), np.float32)
        have = np.zeros(box.shape, bool)
        start = self.source_row(f, k)
        info = {"start": None if start < 0 else int(self.source_frames[start]), "rows": [],
                "mean_filled": 0.0}
        if start < 0 or not need.any():
            return None, info
        A_e, b_e = self.edit[f][0][k], self.edit[f][1][k]
        A_s, b_s, _ = self.src[f]
        warp = dict(dsize=(box.shape[1], box.shape[0]),
                    flags=cv2.INTER_LINEAR | cv2.WARP_INVERSE_MAP,
                    borderMode=cv2.BORDER_CONSTANT, borderValue=0)
        reach = disk(1) if self.hole_extend > 0 else None

        def deep_holes():
            # visible interior texels still missing, more than a pixel from recovered
            # texture: only these are worth reading another frame for (the one-pixel
            # seams along occluders and joints are many frames' worth of a few texels)
            near = have if reach is None else cv2.dilate(have.view(np.uint8), reach) > 0
            return interior & ~near

        deep = interior
        for row in search_order(start, len(self.source_frames), self.hole_search):
            if not self.textured[f][row]:
                continue
            sbox, a, good, edge = self.source_geometry(f, row)
            if sbox is None:
                continue                      # the feature lies wholly off the image
            M, m = texel_map(A_e, b_e, A_s[row], b_s[row])
            cvM = cv2_inverse_map(M, m, box[:2], sbox[:2])
            # geometry first: a frame is read only if it shows texels of a deep hole
            new = (cv2.warpAffine(good, cvM, **warp) >= 0.999) & need & ~have
            if row != start and not (new & deep).any():
                continue
            src = self.source_texture(f, row, read)
            warped = cv2.warpAffine(src, cvM, **warp).reshape(*box.shape, C)
            colour[new] = warped[new]
            have |= new
            info["rows"].append(int(self.source_frames[row]))
            deep = deep_holes()
            if not deep.any():
                break
        if have.any():
            recovered = colour[have].mean(axis=0)
        else:
            recovered = self.background[box.slices][need].mean(axis=0)
            if C > len(self.names):
                recovered = np.append(recovered, 1.0)
        # slivers no frame shows unmixed (edges against a nearer or farther feature,
        # the seam around a joint) take their neighbours' colour: across the band the
        # occlusion mask takes off every source frame alike (the nearer feature's
        # mask grown by occlusion_dilate, at least 1 px, and its anti-aliased edge
        # pixel), since the same joint hides the same texels in every frame, then
        # hole_extend px more.  (Grown only hole_extend px, that band was left to the
        # mean colour: on the walker with exact roto, Exaggerate 1.5, 39.7 dB over
        # the edited pixels; grown across it 41.9.)
        colour, have = grow_colour(colour, have, self.hole_extend + self.occlusion_band)
        left = need & ~have
        if left.any():
            # holes no nearby frame shows: the mean colour of the recovered texture
            colour[left] = recovered
            info["mean_filled"] = float((left & interior).sum()) / max(1, int(interior.sum()))
        return colour, info

    # -- one output frame ---------------------------------------------------------
    def render(self, k: int, return_info: bool = False):
        """Output frame for pose row ``k``: an :class:`Image` with the plate's colour
        channels, ``A`` (1) and ``subject.matte`` (the edited subject's coverage)."""
        H, W = self.shape
        used: dict[int, Image] = {}

        def read(n):                         # every frame this output uses, read once
            if n not in used:
                used[n] = self.plate.frame(n)
            return used[n]

        if self.mode == "matte":
            self.fit_roto()                  # the parts' polygons first: all below uses them
        base_n = self.base_frame(k)
        base = read(base_n)

        base_row = self._track_rows.get(base_n)
        after, before = {}, {}
        for f in self.features:
            p = self.edited_polygon(f, k)
            if polygon_bbox(p, self.shape, pad=1) is not None:
                after[f] = p
            if base_row is not None and f in self.tracks.polygons:
                q = self.tracks.polygons[f][base_row]
                if np.isfinite(q).all():
                    before[f] = q
                elif self.placed[f][base_row]:      # lost, held on its parent
                    A, b, _ = self.src[f]
                    before[f] = affine_points(A[base_row], b[base_row], self._given_refs[f])
        changed = []
        for f in self.features:
            if f in after and self.mode == "matte":
                # against the tracks in their own shape: grown polygons always differ
                A, b = self.edit[f]
                shift = affine_points(A[k], b[k], self._given_refs[f])
            else:
                shift = after.get(f)
            if self.rebuild == "subject" or (f in after) != (f in before):
                changed.append(f)
            elif f in after and np.linalg.norm(shift - before[f], axis=1).mean() \
                    > self.change_tolerance:
                changed.append(f)
        if self.mode == "matte":
            return self._render_matte(k, read, base_n, base_row, after, before, changed,
                                      return_info)
        # (mode="matte" takes its coverages over its own region, so only here)
        cover = {}
        for f, p in after.items():
            box = polygon_bbox(p, self.shape, pad=1)
            cover[f] = (box, coverage_in_box(p, box))
        matte = np.zeros((H, W), np.float32)
        for f, (box, cov) in cover.items():
            sub = matte[box.slices]
            sub += cov * (1.0 - sub)
        pixels = {name: np.array(base.pixels[name], copy=True) for name in self.names}
        info = {"base": base_n, "changed": changed, "features": {}}
        polys = [after[f] for f in changed if f in after] + \
                [before[f] for f in changed if f in before]
        margin = self.dilate + int(np.ceil(self.feather)) + 2
        region_box = _union_box([polygon_bbox(p, self.shape, pad=margin) for p in polys])
        if region_box is not None:
            region = polygons_mask(polys, region_box, self.dilate)
            weight = feather_weight(region, self.feather)
            canvas = np.array(self.background[region_box.slices], dtype=np.float32)
            order = sorted((f for f in cover if not _intersect(cover[f][0], region_box).empty),
                           key=lambda f: (self.edited_layer(f, k), self.features.index(f)))
            for i, f in enumerate(order):
                box, cov = cover[f]
                # texture only the part of the feature inside the rebuilt region
                inter = _intersect(box, region_box)
                cov = cov[_sub(box, inter)]
                # painted later: nearer the camera
                hidden = hidden_by_nearer(inter, [cover[g] for g in order[i + 1:]])
                tex, finfo = self.feature_texture(f, k, inter, cov, read, hidden)
                info["features"][f] = finfo
                if tex is None:
                    continue
                dst = canvas[_sub(region_box, inter)]
                over(dst, tex, cov, out=dst)
            for c, name in enumerate(self.names):
                plate_px = pixels[name][region_box.slices]
                blend = plate_px.astype(np.float32)
                blend += weight * (canvas[..., c] - blend)
                plate_px[...] = blend.astype(plate_px.dtype)
        dtype = pixels[self.names[0]].dtype
        pixels["A"] = np.ones((H, W), dtype)
        pixels["subject.matte"] = matte.astype(dtype)
        img = Image(pixels, base.metadata)
        return (img, info) if return_info else img

    # -- mode="matte" -------------------------------------------------------------
    def _part_distances(self, polygons: dict, order: list, box: BBox, attach=None):
        """Distance maps (P, h, w) over ``box`` to each of ``polygons[f]``, f in
        ``order``, inf beyond ``reach`` + the part's allowance (``attach[f]``, default
        ``attached``) + 3 px of it (computed on its own box), and the polygons' union
        coverage (h, w) (each coverage is computed once, for both)."""
        d = np.full((len(order), *box.shape), np.inf, np.float32)
        cover = np.zeros(box.shape, np.float32)
        for j, f in enumerate(order):
            pad = int(np.ceil(self.reach + self._allowance(attach, f))) + 3
            pbox = polygon_bbox(polygons[f], self.shape, pad=pad)
            if pbox is None:
                continue
            inter = _intersect(pbox, box)
            if inter.empty:
                continue
            cov = coverage_in_box(polygons[f], pbox)
            d[j][_sub(box, inter)] = polygon_distance(
                polygons[f], pbox, (cov >= 0.5).astype(np.uint8))[_sub(pbox, inter)]
            c = cover[_sub(box, inter)]
            c += cov[_sub(pbox, inter)] * (1.0 - c)
        return d, cover

    def _allowance(self, attach, f) -> float:
        return self.attached if attach is None else attach.get(f, self.attached)

    def _reach_of(self, got) -> tuple[dict | None, float]:
        """The allowances a matte was cut with (:meth:`row_matte`'s or
        :meth:`source_subject`'s ``attach``; None: ``attached`` for all) and how far it
        reaches beyond its polygons at most."""
        if got is None:
            return None, self.reach + self.attached
        return got["attach"], self.reach + max(got["attach"].values())

    def _owned_distances(self, distances, order, attach=None) -> np.ndarray:
        """``distances`` (P, ...) with inf beyond each part's extent (``reach`` + its
        allowance, ``attach[f]``): a part owns no pixel beyond it (skinning weights,
        the band)."""
        ext = np.array([self.reach + self._allowance(attach, f) for f in order],
                       np.float32).reshape((len(order),) + (1,) * (distances.ndim - 1))
        return np.where(distances <= ext, distances, np.float32(np.inf))

    def _beyond_allowance(self, distances, order, attach=None) -> np.ndarray:
        """(h, w) how far each pixel lies beyond what the nearest-allowing part lets its
        matte reach (``d_j - reach - attach_j``, least over the parts; <= 0 within)."""
        if len(order) == 0:
            return np.full(distances.shape[1:], np.inf, np.float32)
        att = np.array([self._allowance(attach, f) for f in order],
                       np.float32)[:, None, None]
        return (distances - self.reach - att).min(axis=0)

    def fit_roto(self) -> dict:
        """mode="matte" with ``fit_roto``: how far each part's roto lies inside (or
        outside) its matte, estimated once and every part's reference grown (or
        shrunk) by it (:func:`.matte.rim_widths` over ``background_samples`` evenly
        spaced rows, at most 5, offset by :func:`.matte.offset_polygon`); then the
        polygon-exact layers take the whole limb and no background, and a nearer limb's
        rim is not left on the part behind it.  Without ``fit_roto`` every part grows
        by ``grow``; widths given to :meth:`use_roto_widths` (sequence-level work the
        node caches) are used as they are.  Returns ``{feature: px}``."""
        with self._lock:
            if self._grown is not None:
                return self._grown
        if self._widths is not None:
            widths = {f: float(self._widths.get(f, 0.0)) for f in self.features}
        elif not self.fit_roto_widths:
            widths = {f: self.grow for f in self.features}
        else:
            rows = [r for r in range(len(self.source_frames))
                    if any(self.usable[f][r] for f in self.features)]
            area = {f: 0.0 for f in self.features}
            length = {f: 0.0 for f in self.features}
            for i in spaced_indices(len(rows), min(5, self.background_samples)):
                row = rows[i]
                got = self.row_matte(row, self.plate.frame(int(self.source_frames[row])))
                if got is None:
                    continue
                cover = got["cover"]
                perimeters = [polygon_perimeter(got["polygons"][f]) for f in got["order"]]
                a, l = rim_widths(got["alpha"], cover, got["distances"], perimeters,
                                  self.reach)
                for j, f in enumerate(got["order"]):
                    if self.usable[f][row]:         # not a lost part's held place
                        area[f] += a[j]
                        length[f] += l[j]
            # partial pooling (empirical Bayes): a part seen mostly over other parts
            # (little outline against the background) leans on the whole subject's
            # width, with the weight of a quarter of its own perimeter of outline
            pooled = sum(area.values()) / max(sum(length.values()), 1e-9)
            prior = {f: 0.25 * polygon_perimeter(self._given_refs[f]) for f in self.features}
            widths = {}
            for f in self.features:
                ref = self._given_refs[f]
                w = (area[f] + prior[f] * pooled) / (length[f] + prior[f])
                e = offset_for_area(w, polygon_perimeter(ref), corner_coefficient(ref))
                # under a quarter pixel is the key's own edge error (on the walker with
                # exact roto: 0.02 px), not the roto's: the polygon stays as drawn
                widths[f] = float(np.clip(e, -self.reach, self.reach)) \
                    if abs(e) >= MIN_ROTO_WIDTH else 0.0
        with self._lock:
            if self._grown is None:
                for f, e in widths.items():
                    if e != 0:
                        self.refs[f] = offset_polygon(self._given_refs[f], e)
                        A, b, _ = self.src[f]
                        self.src_polys[f] = np.einsum("tij,vj->tvi", A, self.refs[f]) \
                            + b[:, None]
                self._geometry.clear()
                self._mattes.clear()
                self._crops.clear()
                self._grown = widths
        return self._grown

    def use_roto_widths(self, widths: dict) -> None:
        """Grow the parts by ``widths`` (``{feature: px}``, a :meth:`fit_roto` of the
        same inputs, e.g. from the node's cache) instead of estimating them; nothing
        to do if they are grown already."""
        with self._lock:
            if self._grown is None:
                self._widths = dict(widths)

    def row_matte(self, row: int, image) -> dict | None:
        """The subject's matte in the plate frame of tracks row ``row`` (``image``):
        over the box ``reach + attached`` px around the parts' fitted polygons, the given matte or
        :func:`.matte.subject_matte` against the clean plate.  Returns ``{"box",
        "alpha", "polygons", "order" (nearest layer first), "distances" (P, h, w),
        "nearest" (their least), "attach" (each part's allowance its matte was cut
        with; :meth:`_reach_of`), ...}``, or None if no part is tracked there."""
        # the base frame's and a texture row's are often the same row: computed once
        key = int(row)
        got = self._lru_get(self._mattes, key)
        if got is None:
            got = self._row_matte(key, image)
            self._lru_put(self._mattes, key, got, 4)
        return got

    def _row_matte(self, row: int, image) -> dict | None:
        # (a part lost here but held on its parent is there too: its pixels are the
        # subject's, and move with it)
        polys = {f: self.src_polys[f][row] for f in self.features
                 if self.placed[f][row] and np.isfinite(self.src_polys[f][row]).all()}
        if not polys:
            return None
        layers = self.tracks.layers
        order = sorted(polys, key=lambda f: (float(layers[f][row]) if f in layers else 0.0,
                                             self.features.index(f)), reverse=True)
        # every part's matte is cut at ``attached`` first; a part at a chain's free end
        # whose attached matte reaches that cut (a hand beyond a forearm drawn to the
        # wrist) is given its larger allowance (``attach_allowances``) and the matte is
        # made again: the box and the key stay as small as the subject is, at the
        # price of a second key where a hand sticks out
        got = self._row_matte_with(row, image, polys, order, None)
        longer = [f for f in order if self.attach.get(f, self.attached) > self.attached]
        if got is not None and longer:
            # (solid matte within 2 px of the cut, and the part nearest it there)
            edge = (got["alpha"] >= 0.5) & (got["nearest"] > self.reach + self.attached - 2.0)
            owner = (np.argmin(got["distances"][:, edge], axis=0) if edge.any()
                     else np.zeros(0, int))
            out = {f for f in longer if (owner == order.index(f)).any()}
            if out:
                attach = {f: (self.attach[f] if f in out else self.attached) for f in order}
                got = self._row_matte_with(row, image, polys, order, attach)
        return got

    def blur_field(self, row: int, order: list, distances, box: BBox):
        """With ``motion_blur``: ``(velocity (h, w, 2), widest (h, w))`` over ``box`` at
        tracks row ``row``, each pixel's nearest part's motion there (px per frame, its
        transform's central difference between the rows beside, :func:`part_velocity`)
        and that part's widest blur band; ``order`` the parts of ``distances`` (P, h,
        w).  ``(None, None)`` without motion blur, or with a matte given (not keyed)."""
        if self.blur_widest is None or self.matte_channel:
            return None, None
        owner = np.argmin(distances, axis=0)
        fields = [part_velocity(*self.src[f][:2], row, self.source_frames) for f in order]
        M = np.array([M for M, _ in fields], np.float32)[owner]          # (h, w, 2, 2)
        m = np.array([m for _, m in fields], np.float32)[owner]          # (h, w, 2)
        y, x = np.mgrid[box.y0:box.y1, box.x0:box.x1].astype(np.float32) + 0.5
        velocity = M[..., 0] * x[..., None] + M[..., 1] * y[..., None] + m
        widest = np.array([self.blur_widest[f] for f in order], np.float32)[owner]
        return velocity, widest

    def _row_matte_with(self, row, image, polys, order, attach):
        """:meth:`row_matte` with each part's matte cut at ``reach`` + ``attach[f]``
        (None: ``attached`` for all)."""
        pad = self.matte_radius + 3
        box = _union_box([polygon_bbox(polys[f], self.shape,
                                       pad=pad + int(np.ceil(self.reach
                                                             + self._allowance(attach, f))))
                          for f in order])
        if box is None:
            return None
        dist, cover = self._part_distances(polys, order, box, attach)
        ys, xs = box.slices
        plate = np.stack([np.asarray(image.pixels[c][ys, xs], np.float32)
                          for c in self.names], -1)
        given = None
        if self.matte_channel:
            n = int(self.source_frames[row])
            src = image if self.matte_frames is None else self.matte_frames.frame(n)
            given = np.asarray(src.pixels[self.matte_channel][ys, xs], np.float32)
        clean = self.background[ys, xs]
        # a plate's alpha (0 where a stabilised plate has no picture) bounds the key
        valid = None
        if given is None and "A" in image.pixels:
            valid = np.asarray(image.pixels["A"][ys, xs], np.float32)
        nearest = dist.min(axis=0)
        velocity, widest = self.blur_field(row, order, dist, box)
        alpha = subject_matte(plate, clean, nearest,
                              self.matte_low, self.matte_high, self.matte_radius,
                              self.matte_eps, self.reach, self.core, given,
                              refine=self.matte_refine, attached=self.attached,
                              valid=valid,
                              beyond=self._beyond_allowance(dist, order, attach),
                              velocity=velocity, shutter=self.motion_blur, widest=widest)
        if given is None and self._unseen is not None and self._unseen[ys, xs].any():
            # the clean plate is inpainted there: a key against it means little, and
            # the roto is all there is, but for the gap of a joint: within reach of
            # two parts at once (``d1 + d2 <= reach``) the key against the inpainting
            # is kept too, where it finds subject (the neck between head and
            # shoulders, the waist between torso and thighs: with the roto alone they
            # stayed behind when the parts moved apart, and the inpainting showed
            # through; a small gap of background inpaints well, and keys as such)
            unseen = self._unseen[ys, xs]
            joint = np.zeros(unseen.shape, bool)
            if len(dist) >= 2:
                two = np.partition(dist, 1, axis=0)[:2]
                joint = two[0] + two[1] <= self.reach
            alpha[unseen] = np.where(joint[unseen], np.maximum(alpha[unseen], cover[unseen]),
                                     cover[unseen])
        attach = {f: self._allowance(attach, f) for f in order}
        return {"box": box, "alpha": alpha, "polygons": polys, "order": order,
                "distances": dist, "nearest": nearest, "plate": plate, "cover": cover,
                "attach": attach}

    def source_subject(self, base_n: int, row, read):
        """The subject of the plate frame ``base_n`` (tracks row ``row``), what the
        warp of mode="matte" reads: :meth:`row_matte`, the premultiplied foreground
        ``P - (1 - a) B``, its rim (the matte beyond the polygons) and each part's
        ownership weights (:func:`.matte.skinning_weights`).  None if the frame has no
        tracked part."""
        if row is None:
            return None
        got = self.row_matte(row, read(base_n))
        if got is None:
            return None
        box, alpha = got["box"], got["alpha"]
        clean = self.background[box.slices]
        premult = np.where(alpha[..., None] > 0, got["plate"] - (1.0 - alpha[..., None]) * clean,
                           0.0)
        # the matte beyond the polygons (rough roto, hair, clothing; less than RIM_FLOOR
        # is the matte's own edge error, not a rim: it would paint a faint copy of the
        # old edge; the keyed edge is off by 0.02 on average on the walker, with a tail
        # to ~0.1; a rim the roto missed is ~1), and the same continued across the
        # polygons' edges for a part's own rigid map (:func:`.matte.rim_continued_inside`)
        rim = rim_beyond_polygons(alpha, got["cover"], RIM_FLOOR)
        rim_rigid = rim_continued_inside(rim, got["cover"])
        scale = np.where(alpha > 0, rim / np.maximum(alpha, 1e-6), 0.0)[..., None]
        scale_rigid = np.where(alpha > 0, rim_rigid / np.maximum(alpha, 1e-6), 0.0)[..., None]
        # ownership is read only where a rim is (bilinear: and a pixel round it)
        where = dilate_mask(rim > 0, 1) > 0
        weights = np.zeros(got["distances"].shape, np.float32)
        if where.any():
            ys, xs = np.nonzero(where)
            attach, extent = self._reach_of(got)
            weights[:, ys, xs] = skinning_weights(
                self._owned_distances(got["distances"][:, ys, xs], got["order"], attach),
                self.claim, self.blend, extent)
        # forward skinning weights where the subject is (and a pixel round it)
        order = got["order"]
        joints, pivots = [], []
        for parent, child, pivot in (self.joints if self.stretch_joints else ()):
            if parent in order and child in order and self.placed[parent][row]:
                joints.append((order.index(parent), order.index(child)))
                A, b, _ = self.src[parent]
                pivots.append(apply_transform(A[row], b[row], pivot))
        # (only with stretch_joints: everywhere near a part, the subject's background
        # too: a forward map cut off at the matte's edge would leave the inversion no
        # root across the cut)
        skin = np.zeros((*box.shape, len(order)) if self.stretch_joints else (1, 1, 0),
                        np.float32)
        where = np.isfinite(got["distances"].min(axis=0)) if self.stretch_joints else None
        if where is not None and where.any():
            ys, xs = np.nonzero(where)
            px, py = xs + box.x0 + 0.5, ys + box.y0 + 0.5
            pivot_d = np.array([np.hypot(px - x, py - y) for x, y in pivots],
                               np.float32).reshape(len(pivots), len(ys))
            skin[ys, xs] = joint_skinning_weights(got["distances"][:, ys, xs], joints,
                                                  pivot_d,
                                                  max(self.blend, 1e-3)).T
        return {"box": box, "alpha": alpha, "premult": premult.astype(np.float32),
                "rim": rim, "rim_premult": (premult * scale).astype(np.float32),
                "rim_rigid": rim_rigid,
                "rim_rigid_premult": (premult * scale_rigid).astype(np.float32),
                "order": order, "weights": weights, "skin": skin,
                "attach": got["attach"]}

    def _render_matte(self, k, read, base_n, base_row, after, before, changed, return_info):
        """Output frame ``k`` in ``mode="matte"`` (see :class:`Retexture`)."""
        H, W = self.shape
        base = read(base_n)
        pixels = {name: np.array(base.pixels[name], copy=True) for name in self.names}
        info = {"base": base_n, "changed": changed, "features": {}, "warped": 1.0}
        # the region rebuilt is measured from the polygons the source matte is cut by
        # (grown by fit_roto), not from the tracks as drawn: measured from those, a
        # hand at the end of what the matte attaches lay outside the region by the
        # roto's growth and was left behind half faded by the feather
        if base_row is not None:
            before = {f: self.src_polys[f][base_row] for f in before}
        src = self.source_subject(base_n, base_row, read)
        matte = np.zeros((H, W), np.float32)
        if src is not None:
            matte[src["box"].slices] = src["alpha"]
        polys = [after[f] for f in changed if f in after] + \
                [before[f] for f in changed if f in before]
        grow = int(np.ceil(self.reach)) + self.dilate
        # (as far as the base frame's matte reaches: ``attached``, farther where a hand
        # sticks out of a forearm's roto there)
        _, extent = self._reach_of(src)
        far = int(np.ceil(extent)) + self.dilate
        margin = far + int(np.ceil(self.feather)) + 2
        region_box = _union_box([polygon_bbox(p, self.shape, pad=margin) for p in polys])
        if region_box is not None:
            plate = np.stack([np.asarray(base.pixels[c][region_box.slices], np.float32)
                              for c in self.names], -1)
            colour, alpha, warped = self._matte_region(k, read, region_box, base_row, src,
                                                       after, plate, info)
            info["warped"] = warped
            # rebuilt: round the changed parts, and farther (up to ``attached``) where
            # the subject is before or after, so a hand left or reached is included
            # while the plate elsewhere stays as it is, grain and all
            def away(shapes):                 # px from the shapes (0 on them)
                m = polygons_mask(shapes, region_box, 0)
                return cv2.distanceTransform((m == 0).astype(np.uint8), cv2.DIST_L2,
                                             cv2.DIST_MASK_5)
            # (distances, not dilations by discs of up to reach + attached px: faster)
            from_changed = away(polys)
            region = (from_changed <= grow - 1).astype(np.uint8)
            subject = dilate_mask((alpha > 0) | (matte[region_box.slices] > 0),
                                  self.dilate) > 0
            # (only the subject nearer a changed part than any other: an unchanged part
            # is the plate's own pixels)
            others = [after[f] for f in after if f not in changed] + \
                     [before[f] for f in before if f not in changed]
            if others:
                subject &= from_changed <= away(others)
            region |= (subject & (from_changed <= far - 1)).astype(np.uint8)
            weight = feather_weight(region, self.feather)
            for c, name in enumerate(self.names):
                plate_px = pixels[name][region_box.slices]
                blend = plate_px.astype(np.float32)
                blend += weight * (colour[..., c] - blend)
                plate_px[...] = blend.astype(plate_px.dtype)
            sub = matte[region_box.slices]
            sub += weight * (alpha - sub)
        dtype = pixels[self.names[0]].dtype
        pixels["A"] = np.ones((H, W), dtype)
        pixels["subject.matte"] = matte.astype(dtype)
        img = Image(pixels, base.metadata)
        return (img, info) if return_info else img

    def _matte_region(self, k, read, box: BBox, row, src, after, plate, info):
        """Colour (h, w, C) and subject alpha (h, w) of the edited subject over ``box``.

        Backward linear blend skinning: weights in the output frame from the edited
        polygons, each pixel's source point the weighted blend of the parts' maps
        (output -> source, :func:`texel_map`), the base frame's matte and premultiplied
        foreground read there (cv2.remap, bilinear), composited over the base frame with
        its subject removed (the clean plate under the source matte, the plate itself
        elsewhere).  Where the source point belongs to another part in the base frame
        (texture hidden there, or a nearer part's rim), the polygon-exact texture of
        the nearer-in-pose frames fills in by that share.  With ``stretch_joints``,
        from that start, the inverse of forward skinning with the base frame's weights
        (:func:`.matte.joint_skinning_weights`, :func:`.matte.inverse_skinning`): where
        it converges
        (the forward map of the source point within 0.5 px) and the weights there blend
        one part or a jointed pair, its sample replaces the backward blend's, so a
        joint's gap that opens far (a neck under a head turned away) is the skin there
        stretched, not what lies behind it.  Returns also the fraction of the subject's
        alpha taken from the warp.
        """
        h, w = box.shape
        clean = self.background[box.slices]
        under = np.zeros((h, w), np.float32)       # the base frame's matte over box
        fore = np.zeros((h, w, len(self.names)), np.float32)
        if src is not None:
            inter = _intersect(src["box"], box)
            if not inter.empty:
                under[_sub(box, inter)] = src["alpha"][_sub(src["box"], inter)]
                fore[_sub(box, inter)] = src["premult"][_sub(src["box"], inter)]
        # the plate with its subject taken out: the clean plate where the matte is and
        # a little round it (an edge keyed a little thin would leave a ghost of itself),
        # eased into the plate as it is farther out (grain, what is not the subject)
        near = feather_weight(dilate_mask(under > 0, 2), 2.0)[..., None]
        backdrop = plate + near * (clean - plate)
        attach, extent = self._reach_of(src)
        pad = int(np.ceil(extent)) + 3
        present = [f for f in after
                   if not _intersect(polygon_bbox(after[f], self.shape, pad=pad), box).empty]
        order = sorted(present, key=lambda f: (self.edited_layer(f, k),
                                               self.features.index(f)), reverse=True)
        if not order:
            return backdrop, np.zeros((h, w), np.float32), 1.0
        # the polygons take their interiors exactly (each part's own texture, eq.
        # 7.32); the warp is needed only where they leave something uncovered
        layers, cover, solid = self._polygon_layers(k, read, box, order, after, info)
        dist, _ = self._part_distances(after, order, box, attach)
        dist = self._owned_distances(dist, order, attach)
        band = (dist.min(axis=0) <= extent) & (cover < 0.9999)
        movable = [j for j, f in enumerate(order)
                   if src is not None and f in src["order"] and self.placed[f][row]]
        rest = np.zeros((h, w), np.float32)
        colour = np.zeros((h, w, len(self.names)), np.float32)
        if movable and band.any():
            # per band pixel (flattened): weights, source point, what is read there
            ys, xs = np.nonzero(band)
            weights = skinning_weights(dist[:, ys, xs], self.claim, self.blend, extent)
            support = weights.sum(axis=0)
            maps = [texel_map(self.edit[order[j]][0][k], self.edit[order[j]][1][k],
                              self.src[order[j]][0][row], self.src[order[j]][1][row])
                    for j in movable]
            sbox = src["box"]
            mx, my = blended_source_points(weights[movable], [M for M, _ in maps],
                                           [m for _, m in maps], xs + box.x0 + 0.5,
                                           ys + box.y0 + 0.5)
            mx, my = mx - 0.5 - sbox.x0, my - 0.5 - sbox.y0
            # (where one part's rigid map carries the pixel, the rim continued inside
            # its polygon's edge: a polygon edge within the subject leaves no seam; a
            # blend of maps (a joint's gap opening) samples points that moved apart,
            # and there the polygons' own edge is what the gap opened from)
            alpha = np.empty(len(ys), np.float32)
            fore_w = np.empty((len(ys), len(self.names)), np.float32)
            rigid = weights.max(axis=0) >= 0.98
            for sel, name in ((rigid, "rim_rigid"), (~rigid, "rim")):
                if sel.any():
                    alpha[sel] = remap_points(src[name], mx[sel], my[sel])
                    fore_w[sel] = remap_points(src[name + "_premult"], mx[sel],
                                               my[sel]).reshape(int(sel.sum()), -1)
            alpha = alpha * support
            # share of each pixel whose source point the same parts own in the base
            # frame: another part's (hidden there, or that part's rim) is not this
            # pixel's texture, that share of the warp is dropped
            agree = np.zeros(len(ys), np.float32)
            for j in movable:
                owner = remap_points(src["weights"][src["order"].index(order[j])], mx, my)
                agree += np.minimum(weights[j], owner)
            agree = np.where(support > 0, np.minimum(agree, 1.0), 1.0)
            alpha = alpha * agree
            fore_w = fore_w * (support * agree)[:, None]
            # the inverse of forward skinning with the base frame's weights (where the
            # pixel came from), from the backward blend: a joint's gap is the skin that
            # blends both parts, stretched (the neck under a raised head); where it
            # does not converge (a fold) the backward blend above stays
        if movable and band.any() and self.stretch_joints:
            forward = []
            moving = np.zeros(len(src["order"]), bool)
            for i, f in enumerate(src["order"]):
                if f in order and order.index(f) in movable:
                    M, m = maps[movable.index(order.index(f))]
                    F = np.linalg.inv(M)
                    forward.append((F, -F @ m))
                    moving[i] = True
                else:
                    forward.append((np.eye(2), np.zeros(2)))
            skin = src["skin"]

            def weights_at(px, py):
                return remap_points(skin, px - 0.5 - sbox.x0, py - 0.5 - sbox.y0).T

            # (only where the backward blend is not one part's rigid map agreeing with
            # the base frame: elsewhere the inverse is the same point)
            blended = np.nonzero((weights.max(axis=0) < 0.98) | (agree < 0.98))[0]
            ox, oy = xs[blended] + box.x0 + 0.5, ys[blended] + box.y0 + 0.5
            ix, iy, residual = inverse_skinning(weights_at, forward, ox, oy,
                                                mx[blended] + 0.5 + sbox.x0,
                                                my[blended] + 0.5 + sbox.y0)
            ix, iy = ix - 0.5 - sbox.x0, iy - 0.5 - sbox.y0
            w_src = weights_at(ix + 0.5 + sbox.x0, iy + 0.5 + sbox.y0)
            share = np.clip(w_src[moving].sum(axis=0), 0.0, 1.0)
            # (the rim: a source point inside a polygon moves rigidly with its part,
            # into that part's edited polygon, whose layer shows it)
            inv_alpha = remap_points(src["rim_rigid"], ix, iy) * share
            inv_fore = remap_points(src["rim_rigid_premult"], ix, iy) * share[:, None]
            # (only where the backward blend tore: it found no subject there)
            # (and where the weights there blend a jointed pair, or one part: a blend of
            # parts not jointed is bilinear sampling across the cut between their
            # pairs, a tear of the forward warp, not skin to stretch)
            ok = residual <= 0.5
            if len(w_src) >= 2:
                top = np.argsort(-w_src, axis=0)[:2]
                second = np.take_along_axis(w_src, top[1:2], 0)[0]
                src_order = src["order"]
                pair = np.array([[a == b or frozenset((a, b)) in self.jointed
                                  for b in src_order] for a in src_order], bool)
                ok &= (second < 0.02) | pair[top[0], top[1]]
            alpha[blended] = np.where(ok, inv_alpha, alpha[blended])
            fore_w[blended] = np.where(ok[:, None], inv_fore, fore_w[blended])
        if movable and band.any():
            rest[ys, xs] = alpha
            colour[ys, xs] = fore_w
        canvas = colour + (1.0 - rest)[..., None] * backdrop
        for inter, cov, tex in layers:
            dst = canvas[_sub(box, inter)]
            over(dst, tex, cov, out=dst)
        total = solid + (1.0 - solid) * rest
        s = float(total.sum())
        warped = float(((1.0 - solid) * rest).sum()) / s if s > 0 else 0.0
        return canvas, total, warped

    def _polygon_layers(self, k, read, box: BBox, order, after, info):
        """The polygon-exact layers over ``box``: each edited feature's texture from its
        eq. 7.32 frame (and hole search) with its exact coverage.  mode="matte" also
        carries each texel's alpha (the source matte's share of the polygon): the
        layer's coverage is ``coverage * alpha``, so roto wider than the limb leaves
        the background it took in.  Textures are made front to back (a texel a nearer
        layer covers wholly needs none) and listed back to front.  Returns ([(sub-box,
        coverage, texture)], the polygons' union coverage (h, w), the layers' union
        coverage (h, w))."""
        cover = np.zeros(box.shape, np.float32)
        solid = np.zeros(box.shape, np.float32)
        covs = {}
        for f in order:
            pbox = polygon_bbox(after[f], self.shape, pad=1)
            inter = None if pbox is None else _intersect(pbox, box)
            if inter is None or inter.empty:
                continue
            covs[f] = (inter, coverage_in_box(after[f], inter))
        C = len(self.names)
        layers, made = [], []
        for f in order:                               # nearest first
            if f not in covs:
                continue
            inter, cov = covs[f]
            hidden = hidden_by_nearer(inter, made)
            tex, finfo = self.feature_texture(f, k, inter, cov, read, hidden)
            info["features"][f] = finfo
            c = cover[_sub(box, inter)]
            c += cov * (1.0 - c)
            if tex is None:
                continue
            if tex.shape[-1] > C:
                cov = cov * np.clip(tex[..., C], 0.0, 1.0)
                tex = np.ascontiguousarray(tex[..., :C])
            made.append((inter, cov))
            layers.append((inter, cov, tex))
            c = solid[_sub(box, inter)]
            c += cov * (1.0 - c)
        return layers[::-1], cover, solid

    def channels(self):
        """Output channel declarations: the plate's colour channels' types, A, matte."""
        types = dict(self.plate.channels)
        t = types[self.names[0]]
        return [(n, types[n]) for n in self.names] + [("A", t), ("subject.matte", t)]


# ----------------------------------------------------------------------------- nodes

class BackgroundPlate(Node):
    """A clean plate: the plate with the subject removed (docs/thesis.md item 24).

    The per-pixel temporal median over frames where no (dilated) feature polygon covers
    the pixel and, with ``still``, the plate does not change against the frames beside
    it (a rough roto's rims, hair and hands are outside every polygon and make a plain
    median a ghost of the subject where it spends most of the shot: see
    :func:`background_plate`), over ``samples`` evenly spaced frames; cv2.inpaint fills
    pixels no frame shows clear.  ``still`` needs a background that does not move: a
    locked-off or stabilised plate.  A ``clean_plate`` given as input is passed through
    instead.
    """

    version = 2
    inputs = (Input("plate", Frames, "the source plate"),
              Input("tracks", Tracks, "the subject's tracked polygons (masked out)"),
              Input("clean_plate", Image, "a clean plate to use instead", optional=True))
    outputs = (Output("image", Image, "the background, the plate's colour channels"),)
    params = (Param("samples", "int", 15, "frames sampled, evenly spaced", min=1),
              Param("dilate", "int", 3, "pixels the polygons are grown by before masking",
                    min=0, max=64),
              Param("inpaint_radius", "int", 5, "cv2.inpaint radius for never-clear pixels",
                    min=1, max=64),
              Param("still", "bool", False, "count a frame's pixel only where the plate is "
                    "still against the frames beside it: no ghost of a rough roto's rims "
                    "(a locked-off or stabilised plate)"))

    def compute(self, ctx, plate, tracks, clean_plate=None):
        if clean_plate is not None:
            return {"image": clean_plate}
        p = ctx.params
        try:
            rgb, names, holes = background_plate(plate, tracks, p["samples"], p["dilate"],
                                                 p["inpaint_radius"], p["still"])
        except ValueError as e:
            raise ctx.error(str(e)) from None
        if holes.any():
            ctx.warn(f"{int(holes.sum())} pixels are covered in every sampled frame; "
                     "they are inpainted")
        types = dict(plate.channels)
        pixels = {n: rgb[..., c].astype(PIXEL_TYPES[types[n]]) for c, n in enumerate(names)}
        return {"image": Image(pixels, plate.metadata)}


class Retexture(Node):
    """Re-render the plate with edited poses (thesis 7.5, eq. 7.32; docs/thesis.md items 22-23).

    Each feature is re-textured from the source frame nearest in pose and time (eq.
    7.32: argmin alpha d_t + beta |t - i|, i the pose's source time, so re-timed poses
    need no timemap), warped through its own transform; texels hidden by a nearer
    feature come from the neighbouring frames (t-1, t+1, ...), then the mean colour.
    Features are composited back to front by layer, anti-aliased.  Only the region the
    subject covers before or after the edit is rebuilt (over the background); the rest
    of the plate, grain included, is kept.  Output: the plate's colour channels, A = 1
    and ``subject.matte`` (the edited subject's coverage).

    A part whose track is lost (null) at a frame while its parent's is not is held on
    its parent there (:func:`hold_lost_on_parents`: its motion relative to the parent
    interpolated between the nearest frames that show both), so its pixels in that
    frame, its hand or its rim, still move with it; its texture comes only from frames
    where it was tracked.

    Connect a BackgroundPlate node's image as ``background`` to choose its params;
    without it one is built from the plate (``background_samples`` frames, polygons
    grown by ``dilate``, plus ``reach`` in mode="matte") and cached like sequence-level
    work, so farm workers share it.

    ``mode="matte"`` (default; issue 15) moves the whole subject, not only what the roto
    covers.  The subject's matte comes from the plate against the clean plate (a
    difference key whose edge band is solved in closed form, ``matte_refine``), or from
    a ``matte`` channel of the plate or of the ``matte`` input, and is cut to ``reach``
    px around the polygons, and up to ``attached`` px farther where the matte is
    connected to that (hands, feet, hair outside every polygon: they move with their
    limb; beyond a part at a chain's free end, a forearm, a shin, the head, at least
    ``attached_share`` of its length, :func:`attach_allowances`, where its matte
    reaches that far); a pixel far from every part, or matte touching nothing of the
    subject, stays.  Where the clean plate is inpainted (no sampled frame showed the pixel
    clear) the key is not trusted: the roto stands, but in the gap of a joint
    (within ``reach`` of two parts at once) where the key still finds subject (a
    neck, a waist).  Each part's polygon
    first grows by how far the matte reaches beyond it (``fit_roto``: estimated per
    part over a few frames), so the polygon-exact layers above take the whole limb
    and a nearer limb's rim is not left on the part behind it (roto drawn outside the
    part shrinks by as much, so it takes in no background).  Every texel carries the
    source matte's share of its polygon as alpha (and is unpremultiplied against the
    clean plate where the matte is partial), so roto uneven round a part takes no
    background along and its edge inside a limb leaves no dark seam.  On a
    motion-blurred plate (``motion_blur``: its shutter) each pixel's band of the
    closed-form matte is the distance its part's edge moved across itself with the
    shutter open (:func:`.matte.motion_blur_band_map`, at most half the part's width),
    so a blur, partly background, is not taken along as solid subject.  What the matte still
    holds beyond the polygons (hair, clothing, uneven roto) is warped by backward
    linear blend skinning: per output pixel, weights from its distance to each edited
    polygon (nearer layer wins inside polygons, a softmax of distances over ``blend``
    px outside them, so the gap at a bent knee moves half with thigh and half with
    shin and does not tear), the source point the weighted blend of the parts' maps
    output -> source of the base frame.  Weights in the output frame make the mapping
    backward in one pass, so every output pixel gets a value: no holes; a warped
    sample whose source point another part owns in the base frame is dropped.  Where
    one part's map alone carries a pixel, and where forward skinning is inverted
    (below), the rim is read continued a pixel inside the polygons' edges
    (:func:`.matte.rim_continued_inside`), so a polygon edge within the subject (a
    rough roto's torso side) leaves no dotted seam of the clean plate.  With
    ``stretch_joints`` (off by default: it about doubles mode="matte"'s time at
    1920x1080), where a joint's gap opens far, that tears (a neck under a head turned
    away: its pixels, nearer the arms' polygons, went partly with the arms), so from
    that start forward
    skinning is inverted by Newton's method, its weights evaluated where the pixel came
    from (in the base frame: rigid inside a polygon, outside them shared between the
    nearest part and the part across its nearest joint's pivot, a softmax of distances
    over ``blend`` px): the gap is the skin stretched between the two parts; the
    backward blend stays where the inversion finds no root.  Vacated pixels show the
    clean plate.
    ``mode="polygons"`` is the polygon-exact renderer (version 1).
    """

    version = 13
    inputs = (Input("plate", Frames, "the source plate"),
              Input("tracks", Tracks, "the tracked polygons the poses came from"),
              Input("poses", Poses, "edited poses (their times are the source times)"),
              Input("background", Image, "clean plate (default: BackgroundPlate of the "
                    "plate)", optional=True),
              Input("matte", Frames, "the subject's matte per plate frame (the `matte` "
                    "param's channel, else A, Y, `matte` or the first)", optional=True))
    outputs = (Output("frames", Frames, "the re-synthesised frames, one per pose row"),)
    params = (
        Param("alpha", "float", 1.0, "eq. 7.32 weight of pose distance (per pixel)", min=0.0),
        Param("beta", "float", 0.1, "eq. 7.32 weight of time distance (per frame)", min=0.0),
        Param("hole_search", "int", 16, "frames searched either side for occluded texels",
              min=0, max=1000),
        Param("dilate", "int", 2, "pixels the rebuilt region grows beyond the subject",
              min=0, max=64),
        Param("feather", "float", 2.0, "pixels over which the rebuilt region blends "
              "into the plate", min=0.0, max=64.0),
        Param("occlusion_dilate", "int", 1, "pixels a nearer feature's mask grows by "
              "(its anti-aliased edge is not clean texture)", min=0, max=16),
        Param("rebuild", "str", "changed", "rebuild only features whose polygon changed "
              "(and what they overlap), or the whole subject", choices=REBUILD_MODES),
        Param("change_tolerance", "float", 0.25, "mean vertex shift (pixels) under which "
              "a feature counts as unchanged", min=0.0),
        Param("transform", "str", "similarity", "fit of each feature's source transform "
              "(reference -> tracked polygon)", choices=TRANSFORM_KINDS),
        Param("background_samples", "int", 15, "frames sampled for the background when "
              "none is connected", min=1),
        Param("hole_extend", "int", 1, "pixels recovered texture grows into holes (beyond "
              "the band next to nearer features that no frame shows clean) before the "
              "mean colour fills the rest", min=0, max=64),
        Param("texture_cache", "int", 64, "source rows whose feature textures stay in "
              "memory between output frames", min=1, max=100000),
        Param("edge_coverage", "float", 0.2, "least own coverage at which an edge pixel "
              "over the background is unpremultiplied into texture", min=0.01, max=1.0),
        Param("mode", "str", "matte", "matte: the whole subject (its matte) moves with "
              "the parts; polygons: exactly the pixels inside each polygon",
              choices=RENDER_MODES),
        Param("matte", "str", "", "channel holding the subject's matte (of the matte "
              "input, else of the plate); empty: keyed against the clean plate"),
        Param("matte_low", "float", 0.02, "colour difference from the clean plate "
              "(display-referred: the sRGB curve over the linear values) at and under "
              "which a pixel is background", min=0.0),
        Param("matte_high", "float", 0.09, "colour difference (display-referred) at and "
              "over which a pixel is subject", min=0.0),
        Param("matte_refine", "str", "projection", "edge refinement of the keyed matte: "
              "closed-form alpha against the clean plate, or a guided filter",
              choices=MATTE_REFINEMENTS),
        Param("matte_radius", "int", 1, "pixels of the edge band the refinement solves "
              "(guided filter: its radius)", min=0, max=32),
        Param("matte_eps", "float", 1e-3, "guided filter regulariser", min=1e-8),
        Param("reach", "float", 8.0, "pixels beyond its polygons the subject may reach; "
              "farther matte is the subject only where connected to it (attached)",
              min=0.0, max=256.0),
        Param("core", "float", 4.0, "pixels inside the polygons beyond which the subject "
              "is keyed as subject whatever its colour", min=0.0),
        Param("fit_roto", "bool", True, "grow (or shrink) each part's polygon by how "
              "far its matte reaches beyond (or falls short of) it, estimated over a few "
              "frames"),
        Param("grow", "float", 0.0, "pixels every part's polygon grows by when fit_roto "
              "is off (negative: shrinks)", min=-64.0, max=64.0),
        Param("claim", "float", 0.0, "pixels beyond its polygon within which a nearer "
              "part owns the matte over the parts behind", min=0.0, max=64.0),
        Param("blend", "float", 3.0, "pixels over which the parts' weights blend "
              "outside the polygons (joints)", min=0.0, max=64.0),
        Param("attached", "float", 24.0, "pixels beyond reach that matte connected to the "
              "subject still belongs to it (hands, feet, hair outside every polygon)",
              min=0.0, max=256.0),
        Param("attached_share", "float", 0.75, "and for a part at a chain's free end (no "
              "child in the doll: a forearm, the head, a foot or a shin without one) at "
              "least this share of its length (a hand beyond a forearm drawn to the "
              "wrist; 0: attached alone)",
              min=0.0, max=4.0),
        Param("stretch_joints", "bool", False, "where a joint's gap opens far, invert "
              "forward skinning so the skin there stretches between the parts (the neck "
              "under a head turned away); about twice mode=matte's time"),
        Param("source_confidence", "float", 0.75, "least track confidence of a frame a "
              "part's texture is taken from (eq. 7.32 and the hole search; TrackFeatures' "
              "bar for growing a part's texture); 0, or tracks without confidences: any "
              "tracked frame", min=0.0, max=1.0),
        Param("motion_blur", "float", 0.0, "the plate's shutter as a fraction of the frame "
              "interval (0.5: a 180-degree shutter; 0: sharp): a moving part's matte edge "
              "is solved in closed form over the distance it moved with the shutter open, "
              "since every pixel of its blur is partly background", min=0.0, max=1.0),
    )

    def compute(self, ctx, plate, tracks, poses, background=None, matte=None):
        if plate.pixel_aspect != 1.0:
            raise ctx.error(f"pixel aspect {plate.pixel_aspect} is not supported "
                            "(square pixels only)")
        if background is None:
            # sequence-level work: through ctx.cached, farm workers share one clean plate
            # instead of each building its own
            p = ctx.params
            rgb, names, unseen = ctx.cached("background", lambda: background_plate(
                plate, tracks, p["background_samples"],
                background_dilate(p["mode"], p["dilate"], p["reach"])))
            background = Image({n: rgb[..., i] for i, n in enumerate(names)})
        else:
            unseen = None             # a connected clean plate: what it saw is not known
        try:
            # the unseen mask too, so the node renders what a Retexturer left to build
            # its own clean plate renders (the key is not trusted where it is inpainted)
            r = Retexturer(plate, tracks, poses, background, matte_frames=matte,
                           unseen=unseen, **ctx.params)
            if ctx.params["mode"] == "matte":
                # sequence-level work: the roto widths once, shared by farm workers
                r.use_roto_widths(ctx.cached("roto_widths", r.fit_roto))
        except ValueError as e:
            raise ctx.error(str(e)) from None
        return {"frames": plate.derive(RenderFrame(r), frame_numbers=poses.frames,
                                       channels=r.channels())}

    def frame_signature(self, ctx, frame, inputs):
        """What output frame ``frame`` uses (see Node.frame_signature): its pose row
        (values, source time, layers) and the skeleton, and what every frame uses
        alike (:meth:`sequence_signature`); params are in the frame's hash already.  An
        edit of k pose rows re-renders k frames."""
        from ..graph.node import poses_row
        return [poses_row(inputs["poses"], frame), self.sequence_signature(ctx, inputs)]

    def sequence_signature(self, ctx, inputs) -> str:
        """The hash of what every output frame uses: the tracks, the background, and
        every plate (and matte) frame (eq. 7.32 may take texture from any).  Computed
        once per set of inputs, not once per output frame: it hashes every plate
        frame's hash, so per frame a sequence's signatures would cost frames^2."""
        plate, matte = inputs["plate"], inputs.get("matte")
        got = getattr(self, "_sequence_signature", None)
        if got is None or got[0] is not ctx or got[1] is not plate or got[2] is not matte:
            sig = hash_values(
                ctx.input_hash("tracks"), ctx.input_hash("background"),
                [plate.frame_hash(n) for n in plate.frame_numbers],
                None if matte is None else [matte.frame_hash(n) for n in matte.frame_numbers])
            got = self._sequence_signature = (ctx, plate, matte, sig)
        return got[3]


class RenderFrame:
    """``compute_frame`` of Retexture's output: frame number -> :meth:`Retexturer.render`
    of its pose row (a plain class, not a closure, so the Frames pickles)."""

    def __init__(self, retexturer: Retexturer):
        self.retexturer = retexturer
        self.rows = {int(n): k for k, n in enumerate(retexturer.poses.frames)}

    def __call__(self, n: int) -> Image:
        return self.retexturer.render(self.rows[int(n)])
