"""Futurist composite: the subject at its salient instants, in one still (thesis 7.7,
Figure 7-14; docs/thesis.md item 25).

Duchamp painted the salient key-frames of a movement, not regular instants.  The
instants here come from a salience-driven T(t) (:mod:`nodegraph.nodes.timing`) sampled
at a few output frames, or from any given TimeMap; the subject as filmed at each
instant is cut out of the plate with its tracked polygons' anti-aliased matte and
painted over a clean background, the more salient instants later (on top), as the
thesis does.
"""

from __future__ import annotations

import numpy as np

from ..graph.node import Input, Node, Output, Param
from ..graph.types import PIXEL_TYPES, Frames, Image, TimeMap, Tracks
from .raster import coverage_in_box, polygon_bbox
from .retexture import background_plate, colour_channels, spaced_indices
from .timing import SPLITS, build_timemap, tracks_salience

ORDERS = ("salience", "time")


def choose_instants(tracks: Tracks, plate_frames, instants: int = 8,
                    timemap: TimeMap | None = None, **salience) -> list[int]:
    """The source frames to paint: T(t) at ``instants`` output frames, rounded to the
    nearest frame the plate and the tracks share, duplicates dropped, in time order.

    Without ``timemap``, T is the salience-driven map of :func:`build_timemap` over
    ``instants`` output frames, so the instants gather at the ends of the smooth
    segments (docs/thesis.md item 21, 25).  A given ``timemap`` is subsampled evenly to
    ``instants`` of its output frames (all of them if it has fewer).
    """
    shared = np.asarray(sorted(set(int(f) for f in plate_frames)
                               & set(int(f) for f in tracks.frames)), np.int64)
    if len(shared) == 0:
        raise ValueError("the plate and the tracks share no frame")
    if timemap is None:
        times = build_timemap("salience", tracks=tracks, frames=np.arange(int(instants)),
                              **salience).times
    else:
        times = np.asarray(timemap.times, np.float64)
        times = times[spaced_indices(len(times), instants)]
    picked = shared[np.abs(shared[None, :] - times[:, None]).argmin(axis=1)]
    return sorted(set(int(f) for f in picked))


def paint_order(tracks: Tracks, frames, order: str = "salience", **salience) -> list[int]:
    """``frames`` in painting order: by rising temporal salience (the most salient on
    top, as the thesis paints), ties by time; or simply by time."""
    frames = [int(f) for f in frames]
    if order == "time":
        return sorted(frames)
    sal = tracks_salience(tracks, **salience)
    rows = {int(n): r for r, n in enumerate(tracks.frames)}
    return sorted(frames, key=lambda f: (sal[rows[f]], f))


def subject_matte(tracks: Tracks, frame: int, shape) -> np.ndarray:
    """The whole subject's anti-aliased coverage at ``frame`` (H, W) float32: the
    features' exact coverages combined with "over" (a + m (1 - a))."""
    row = tracks.index_of(frame)
    m = np.zeros(shape, np.float32)
    for poly in tracks.polygons.values():
        box = polygon_bbox(poly[row], shape, pad=0)
        if box is None:
            continue
        sub = m[box.slices]
        sub += coverage_in_box(poly[row], box) * (1.0 - sub)
    return m


def futurist_composite(plate: Frames, tracks: Tracks, background: np.ndarray,
                       frames_in_order, names) -> tuple[np.ndarray, np.ndarray]:
    """Paint the subject of each frame of ``frames_in_order`` over ``background``.

    At a frame the plate is the subject over the background, ``P = a F + (1 - a) B``
    with ``a`` its matte, so the premultiplied subject is ``P - (1 - a) B`` and painting
    it "over" the still ``S`` gives ``P + (1 - a)(S - B)``: exact at the anti-aliased
    edges (no fringe of the plate's background) wherever ``B`` is right.  Returns
    ``(rgb (H, W, C) float32, matte (H, W))``, the matte being the union of every
    painted instant's.
    """
    H, W = background.shape[:2]
    still = np.array(background, np.float32, copy=True)
    union = np.zeros((H, W), np.float32)
    for n in frames_in_order:
        a = subject_matte(tracks, n, (H, W))
        ys, xs = np.nonzero(a)
        if len(ys) == 0:
            continue
        sl = (slice(ys.min(), ys.max() + 1), slice(xs.min(), xs.max() + 1))
        img = plate.frame(n)
        P = np.stack([np.asarray(img.pixels[c], np.float32)[sl] for c in names], -1)
        keep = (1.0 - a[sl])[..., None]
        still[sl] = P + keep * (still[sl] - background[sl])
        union[sl] += a[sl] * (1.0 - union[sl])
    return still, union


class FuturistComposite(Node):
    """The subject at its temporally salient instants, composited into one still
    (thesis 7.7, Figure 7-14).

    Instants: a salience-driven T(t) at ``instants`` output frames (they gather where
    each feature's smooth segment starts and ends), or the connected timemap's times.
    Each is the subject as filmed at that frame, cut out by its tracked polygons,
    painted over the background; the more salient instants are painted later.
    """

    version = 1
    inputs = (Input("plate", Frames, "the source plate"),
              Input("tracks", Tracks, "the subject's tracked polygons (mattes, salience)"),
              Input("timemap", TimeMap, "instants to paint (default: salience-driven)",
                    optional=True),
              Input("background", Image, "clean plate (default: BackgroundPlate of the "
                    "plate)", optional=True))
    outputs = (Output("image", Image, "the still: colour channels, A, subject.matte"),)
    params = (
        Param("instants", "int", 8, "how many instants to paint", min=1, max=1000),
        Param("order", "str", "salience", "painting order: rising salience (most "
              "salient on top) or time", choices=ORDERS),
        Param("smoothing", "int", 7, "salience: Savitzky-Golay window (frames)", min=1,
              max=101),
        Param("split", "str", "speed_minima", "salience: where smooth segments are cut",
              choices=SPLITS),
        Param("min_segment", "int", 4, "salience: shortest smooth segment (frames)", min=1),
        Param("floor", "float", 0.05, "salience half way along a segment (1 at its ends)",
              min=1e-3, max=1.0),
        Param("background_samples", "int", 15, "frames sampled for the background when "
              "none is connected", min=1),
    )

    def compute(self, ctx, plate, tracks, timemap=None, background=None):
        p = ctx.params
        sal = dict(smoothing=p["smoothing"], split=p["split"],
                   min_segment=p["min_segment"], floor=p["floor"])
        try:
            names = colour_channels(plate.channel_names)
            frames = choose_instants(tracks, plate.frame_numbers, p["instants"], timemap, **sal)
            if background is None:
                bg = background_plate(plate, tracks, p["background_samples"])[0]
            else:
                bg = background.stack(names)
        except (ValueError, KeyError) as e:
            raise ctx.error(f"{e}") from None
        order = paint_order(tracks, frames, p["order"], **sal)
        rgb, matte = futurist_composite(plate, tracks, bg, order, names)
        types = dict(plate.channels)
        t = PIXEL_TYPES[types[names[0]]]
        pixels = {n: rgb[..., c].astype(PIXEL_TYPES[types[n]]) for c, n in enumerate(names)}
        pixels["A"] = np.ones(matte.shape, t)
        pixels["subject.matte"] = matte.astype(t)
        meta = dict(plate.metadata)
        meta["nodegraph:instants"] = ",".join(str(f) for f in order)
        return {"image": Image(pixels, meta)}
