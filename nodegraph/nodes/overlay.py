"""OverlayTracks: draw tracked polygons (and a skeleton's pivots and bones) over frames.

A checking tool: it shows by eye whether tracks sit on the plate and whether an edit
moved what it should.  Lines are drawn anti-aliased with OpenCV on an 8-bit canvas
(OpenCV anti-aliases 8-bit images only), then composited premultiplied over the
frame's colour channels, so a float/half plate keeps its type and range.
"""

from __future__ import annotations

import cv2
import numpy as np

from ..graph.node import frame_local_signature, Input, Node, Output, Param
from ..graph.types import Frames, Image, Skeleton, Tracks
from .retexture import apply_transform, fit_reference_transforms

#: distinct colours (linear RGB) used per feature when no colour is given
PALETTE = ((1.0, 0.85, 0.1), (0.1, 0.8, 1.0), (1.0, 0.3, 0.3), (0.3, 1.0, 0.3),
           (0.9, 0.4, 1.0), (1.0, 0.6, 0.1), (0.2, 0.4, 1.0), (0.9, 0.9, 0.9))
_SHIFT = 4                       # sub-pixel bits for cv2 drawing: 1/16 pixel
_COLOUR_NAMES = ("R", "G", "B")


def _fixed(points) -> np.ndarray:
    """Continuous pixel coordinates -> cv2's fixed-point pixel-centre coordinates."""
    # cv2 puts pixel centres at integers; ours are at +0.5 (types.py convention)
    return np.round((np.asarray(points, dtype=np.float64) - 0.5) * (1 << _SHIFT)).astype(np.int32)


def joint_positions(skeleton: Skeleton, tracks: Tracks, index: int,
                    kind: str = "similarity") -> dict[tuple[str, str], np.ndarray]:
    """World position of every joint of ``skeleton`` at tracks row ``index``.

    A pivot is stored in frame-1 coordinates; at another frame it moves with both of its
    features.  Each feature's transform is fitted from its reference polygon to its
    tracked polygon there (:func:`fit_reference_transforms`); the joint is the mean of
    the pivot mapped by the child's and by the parent's transform (whichever exist).
    Returns ``{(parent, child): (2,) point}``, NaN-free entries only.
    """
    out = {}
    transforms = {}
    for name, ref in skeleton.features.items():
        if name in tracks.polygons:
            A, b, ok = fit_reference_transforms(ref.reference,
                                                tracks.polygons[name][index], kind)
            if ok[0]:
                transforms[name] = (A[0], b[0])
    for tree in skeleton.trees:
        for j in tree.joints:
            pts = [apply_transform(*transforms[f], j.pivot) for f in (j.child, j.parent)
                   if f in transforms]
            if pts:
                out[(j.parent, j.child)] = np.mean(pts, axis=0)
    return out


def draw_overlay(shape: tuple[int, int], polygons: dict[str, np.ndarray],
                 colours: dict[str, tuple], thickness: int = 2, labels: bool = True,
                 joints: dict[tuple[str, str], np.ndarray] | None = None,
                 centroids: dict[str, np.ndarray] | None = None):
    """Rasterise an overlay: returns ``(premultiplied colour (h, w, 3), alpha (h, w))``.

    ``polygons`` maps feature -> ``(V, 2)`` (NaN polygons are skipped), ``colours``
    feature -> linear RGB in [0, 1].  ``joints`` (parent, child) -> point draws each
    pivot as a ring and each bone as a line from the parent's centroid to the pivot to
    the child's centroid (``centroids``).  Float32 in [0, 1].
    """
    h, w = shape
    col8 = np.zeros((h, w, 3), np.uint8)
    a8 = np.zeros((h, w), np.uint8)
    thickness = max(1, int(thickness))
    font = cv2.FONT_HERSHEY_SIMPLEX
    font_scale = max(0.3, h / 900.0)

    def line(pts, c, closed):
        pts = _fixed(pts)
        c8 = tuple(int(round(255 * v)) for v in c)
        cv2.polylines(col8, [pts], closed, c8, thickness, cv2.LINE_AA, shift=_SHIFT)
        cv2.polylines(a8, [pts], closed, 255, thickness, cv2.LINE_AA, shift=_SHIFT)

    for name, poly in polygons.items():
        poly = np.asarray(poly, dtype=np.float64)
        finite = np.isfinite(poly).all(axis=1)
        if finite.sum() < 2:
            continue
        c = colours[name]
        line(poly[finite], c, closed=bool(finite.all()))
        if labels:
            org = tuple(int(v) for v in np.round(poly[finite].mean(axis=0)))
            c8 = tuple(int(round(255 * v)) for v in c)
            cv2.putText(col8, name, org, font, font_scale, c8, 1, cv2.LINE_AA)
            cv2.putText(a8, name, org, font, font_scale, 255, 1, cv2.LINE_AA)
    for (parent, child), p in (joints or {}).items():
        white = (1.0, 1.0, 1.0)
        for f in (parent, child):
            if centroids and f in centroids and np.isfinite(centroids[f]).all():
                line(np.stack([centroids[f], p]), white, closed=False)
        radius = max(3, 2 * thickness) << _SHIFT
        centre = tuple(int(v) for v in _fixed(p))
        cv2.circle(col8, centre, radius, (255, 64, 64), thickness, cv2.LINE_AA, _SHIFT)
        cv2.circle(a8, centre, radius, 255, thickness, cv2.LINE_AA, _SHIFT)
    return col8.astype(np.float32) / 255.0, a8.astype(np.float32) / 255.0


def overlay_image(image: Image, premult: np.ndarray, alpha: np.ndarray) -> Image:
    """``image`` with the overlay composited (premultiplied over) on its colour channels.

    Colour channels are R, G, B if present, else Y (drawn as the overlay's luminance);
    every other channel (A, ids, mattes) passes through unchanged, types kept.
    """
    pixels = dict(image.pixels)
    targets = [(c, premult[..., i]) for i, c in enumerate(_COLOUR_NAMES) if c in pixels]
    if not targets:
        if "Y" not in pixels:
            return image
        targets = [("Y", premult @ np.array([0.2126, 0.7152, 0.0722], np.float32))]
    keep = 1.0 - alpha
    for c, p in targets:
        src = pixels[c]
        out = np.asarray(src, np.float32) * keep + p
        pixels[c] = out.astype(src.dtype, copy=False)
    return Image(pixels, image.metadata)


def feature_colours(names, colour=None) -> dict[str, tuple]:
    """One colour per feature: ``colour`` (an RGB triple) for all, else the palette."""
    if colour is not None:
        return {n: tuple(float(v) for v in colour) for n in names}
    return {n: PALETTE[i % len(PALETTE)] for i, n in enumerate(names)}


def overlay_frame(image: Image, tracks: Tracks, frame: int, skeleton: Skeleton | None = None,
                  colour=None, thickness: int = 2, labels: bool = True) -> Image:
    """Draw the tracks of ``frame`` (and the skeleton's joints there) over ``image``."""
    try:
        idx = tracks.index_of(frame)
    except KeyError:
        return image                     # no tracks on this frame: the plate as it is
    polys = {n: p[idx] for n, p in tracks.polygons.items()}
    joints = centroids = None
    if skeleton is not None:
        joints = joint_positions(skeleton, tracks, idx)
        centroids = {n: np.nanmean(p, axis=0) for n, p in polys.items()
                     if np.isfinite(p).any()}
    premult, alpha = draw_overlay(image.shape, polys, feature_colours(tracks.features, colour),
                                  thickness, labels, joints, centroids)
    return overlay_image(image, premult, alpha)


def _check_colour(value):
    if value is None:
        return
    if (not isinstance(value, list) or len(value) != 3
            or not all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in value)):
        raise ValueError("colour must be [r, g, b] (linear, 0-1) or null for a palette")


class OverlayTracks(Node):
    """Draw tracked polygons, and a skeleton's pivots and bones, over frames.

    For checking tracks and edits by eye.  Each feature's polygon is drawn in its own
    colour (or ``colour``), labelled with its name; with a skeleton, each joint is a
    red ring at the pivot moved by the frame's feature transforms (fitted from the
    reference polygons to the tracked ones), with white bones to the features'
    centroids.  Frames without tracks pass through.
    """

    version = 1
    inputs = (Input("frames", Frames, "images to draw on"),
              Input("tracks", Tracks, "polygons to draw (rows matched by frame number)"),
              Input("skeleton", Skeleton, "optional structure: pivots and bones to draw",
                    optional=True))
    outputs = (Output("frames", Frames, "the frames with the overlay drawn in"),)
    params = (Param("colour", "json", None, "[r, g, b] linear 0-1 for every polygon; "
                    "null: one palette colour per feature", nullable=True,
                    validate=_check_colour),
              Param("thickness", "int", 2, "line thickness in pixels", min=1, max=64),
              Param("labels", "bool", True, "write each feature's name at its centroid"))

    def compute(self, ctx, frames, tracks, skeleton=None):
        p = ctx.params
        if frames.pixel_aspect != 1.0:
            raise ctx.error(f"pixel aspect {frames.pixel_aspect} is not supported "
                            "(square pixels only)")

        return {"frames": frames.derive(OverlayFrame(frames, tracks, skeleton, p["colour"],
                                                     p["thickness"], p["labels"]))}

    # frame n draws the tracks' row n over frame n: only frames whose row or image
    # changed are drawn again
    frame_signature = frame_local_signature


class OverlayFrame:
    """``compute_frame`` of OverlayTracks (a plain class so the Frames pickles)."""

    def __init__(self, frames, tracks, skeleton, colour, thickness, labels):
        self.frames, self.tracks, self.skeleton = frames, tracks, skeleton
        self.colour, self.thickness, self.labels = colour, thickness, labels

    def __call__(self, n: int) -> Image:
        return overlay_frame(self.frames.frame(n), self.tracks, n, self.skeleton,
                             self.colour, self.thickness, self.labels)
