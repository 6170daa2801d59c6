"""Shared rasterisation helpers: exact anti-aliased polygon coverage and compositing.

Pixel convention (as everywhere in nodegraph, see :mod:`nodegraph.graph.types`):
pixel ``(i, j)`` -- row ``i``, column ``j`` -- covers ``[j, j+1) x [i, i+1)`` in
continuous ``(x, y)`` display-window coordinates; its centre is ``(j + 0.5, i + 0.5)``.

Coverage is the exact area of the polygon inside each pixel square (a box filter, so
a polygon's coverages sum to its area), computed by signed-area accumulation: every
edge is cut at the integer grid lines into pieces that each lie in one pixel row and
column; a piece adds its signed area "to its right" within its pixel and the rest of
its height to the pixels further right, and a cumulative sum along each row finishes
the job (the accumulation-buffer rasteriser of font renderers).  It is exact for any
simple polygon, independent of orientation, cheap (work ~ perimeter in pixels plus the
bounding box), and needs no supersampling.

Why not ``cv2.fillPoly``: its scan conversion fills every pixel an edge touches, a
dilation of half a (sub)pixel, measured as 121 px for a 10 x 10 px square at 1x and 105
px at 4x supersampling; the exact method gives 100.
"""

from __future__ import annotations

from typing import NamedTuple

import cv2
import numpy as np


class BBox(NamedTuple):
    """Integer pixel bounds ``[x0, x1) x [y0, y1)`` (columns x, rows y)."""

    x0: int
    y0: int
    x1: int
    y1: int

    @property
    def slices(self) -> tuple[slice, slice]:
        """``(rows, columns)`` slices for indexing an ``(h, w, ...)`` array."""
        return slice(self.y0, self.y1), slice(self.x0, self.x1)

    @property
    def shape(self) -> tuple[int, int]:
        return self.y1 - self.y0, self.x1 - self.x0

    @property
    def empty(self) -> bool:
        return self.x1 <= self.x0 or self.y1 <= self.y0


def _valid_polygon(polygon) -> np.ndarray | None:
    """The polygon as ``(V, 2)`` float64, or None when it cannot be drawn.

    A NaN vertex means the feature is (partly) missing in this frame: the Tracks
    convention marks invisible features with NaN, so the whole feature is treated as
    absent rather than drawn with a vertex dropped (which would change its shape).
    """
    poly = np.asarray(polygon, dtype=np.float64)
    if poly.ndim != 2 or poly.shape[1] != 2 or len(poly) < 3:
        return None
    if not np.isfinite(poly).all():
        return None
    return poly


def polygon_areas(polygons) -> np.ndarray:
    """The unsigned (shoelace) areas ``(...)`` of polygons ``(..., V, 2)``."""
    p = np.asarray(polygons, np.float64)
    x, y = p[..., 0], p[..., 1]
    return 0.5 * np.abs(np.sum(x * np.roll(y, -1, -1) - np.roll(x, -1, -1) * y, axis=-1))


def polygon_bbox(polygon, shape: tuple[int, int], pad: int = 1) -> BBox | None:
    """Pixel bounding box of ``polygon`` grown by ``pad`` pixels, clipped to ``shape``.

    ``shape`` is ``(h, w)``.  Returns None for a polygon with NaN vertices, fewer than
    three vertices, or no overlap with the image.  The box covers every pixel the
    polygon touches (``floor(min)`` to ``ceil(max)``) so exact coverage inside it is
    the polygon's whole coverage of the image.
    """
    poly = _valid_polygon(polygon)
    if poly is None:
        return None
    h, w = int(shape[0]), int(shape[1])
    lo = np.floor(poly.min(axis=0)).astype(np.int64) - int(pad)
    hi = np.ceil(poly.max(axis=0)).astype(np.int64) + int(pad)
    box = BBox(int(max(lo[0], 0)), int(max(lo[1], 0)), int(min(hi[0], w)), int(min(hi[1], h)))
    return None if box.empty else box


def _edge_pieces(p0: np.ndarray, p1: np.ndarray, box: BBox):
    """Cut edge ``p0 -> p1`` at the integer grid lines inside ``box``.

    Returns the piece endpoints ``(xa, ya, xb, yb)``, each piece lying within one
    pixel row and column (or outside the box).  Only grid lines inside the box are
    used: outside it the accumulation needs no detail (pieces are clamped onto it).
    """
    (x0, y0), (x1, y1) = p0, p1
    ts = [np.array([0.0, 1.0])]
    dx, dy = x1 - x0, y1 - y0
    if dx != 0.0:
        lo, hi = max(min(x0, x1), box.x0), min(max(x0, x1), box.x1)
        if hi >= lo:
            xs = np.arange(np.ceil(lo), np.floor(hi) + 1.0)
            ts.append((xs - x0) / dx)
    if dy != 0.0:
        lo, hi = max(min(y0, y1), box.y0), min(max(y0, y1), box.y1)
        if hi >= lo:
            ys = np.arange(np.ceil(lo), np.floor(hi) + 1.0)
            ts.append((ys - y0) / dy)
    t = np.unique(np.clip(np.concatenate(ts), 0.0, 1.0))
    xs, ys = x0 + t * dx, y0 + t * dy
    return xs[:-1], ys[:-1], xs[1:], ys[1:]


def coverage_in_box(polygon, box: BBox) -> np.ndarray:
    """Exact area coverage of ``polygon`` over the pixels of ``box``: float32 ``box.shape``.

    ``polygon`` must be finite ``(V, 2)`` (see :func:`polygon_coverage` for the checks).
    Works for either vertex order and any simple polygon; self-intersecting polygons
    get the absolute winding-number-weighted area, clipped to 1.
    """
    poly = np.asarray(polygon, dtype=np.float64)
    bh, bw = box.shape
    # one extra column receives the "rest of the row" terms of pieces in the last one
    acc = np.zeros((bh, bw + 1), np.float64)
    nxt = np.roll(poly, -1, axis=0)
    pieces = [_edge_pieces(a, b, box) for a, b in zip(poly, nxt)]
    xa = np.concatenate([p[0] for p in pieces])
    ya = np.concatenate([p[1] for p in pieces])
    xb = np.concatenate([p[2] for p in pieces])
    yb = np.concatenate([p[3] for p in pieces])
    # Clamping piece endpoints onto the box is exact for the accumulation: a piece left
    # of the box covers every box pixel of its rows ("x = x0" does the same), one to the
    # right covers none of them, one above or below has no height inside the box.
    xa = np.clip(xa, box.x0, box.x1) - box.x0
    xb = np.clip(xb, box.x0, box.x1) - box.x0
    ya = np.clip(ya, box.y0, box.y1) - box.y0
    yb = np.clip(yb, box.y0, box.y1) - box.y0
    d = yb - ya                                   # signed height of the piece
    keep = d != 0.0
    xa, xb, ya, d = xa[keep], xb[keep], ya[keep], d[keep]
    xm = 0.5 * (xa + xb)
    row = np.minimum(np.floor(0.5 * (ya + yb[keep])).astype(np.int64), bh - 1)
    col = np.minimum(np.floor(xm).astype(np.int64), bw)
    # inside its own pixel the piece covers the part right of it: (col + 1 - xm) * d
    # (exact: x is linear in y along the piece); pixels to its right get all of d
    inside = (col + 1 - xm) * d
    np.add.at(acc, (row, col), inside)
    np.add.at(acc, (row, np.minimum(col + 1, bw)), d - inside)
    cov = np.abs(np.cumsum(acc[:, :bw], axis=1))
    return np.minimum(cov, 1.0).astype(np.float32)


def polygon_coverage(polygon, shape: tuple[int, int], aa: bool = True) -> np.ndarray:
    """Coverage of ``polygon`` ``(V, 2)`` (pixel coordinates) in an ``(h, w)`` image.

    Returns float32 ``(h, w)`` in [0, 1].  With ``aa`` (default) each value is the exact
    fraction of the pixel's area inside the polygon; with ``aa=False`` it is a hard mask,
    1 where at least half the pixel is covered.  NaN vertices (a missing feature) or a
    degenerate polygon give an empty mask.  Work is confined to the polygon's bounding
    box; callers compositing many polygons should use :func:`polygon_bbox` and
    :func:`coverage_in_box` to avoid allocating a full-size mask per polygon.
    """
    h, w = int(shape[0]), int(shape[1])
    out = np.zeros((h, w), np.float32)
    box = polygon_bbox(polygon, (h, w), pad=0)
    if box is None:
        return out
    cov = coverage_in_box(_valid_polygon(polygon), box)
    if not aa:
        cov = (cov >= 0.5).astype(np.float32)
    out[box.slices] = cov
    return out


def over(dst_rgb: np.ndarray, src_rgb: np.ndarray, alpha: np.ndarray,
         out: np.ndarray | None = None) -> np.ndarray:
    """Composite ``src_rgb`` over ``dst_rgb`` with coverage ``alpha``: ``dst + a (src - dst)``.

    ``dst_rgb`` and ``src_rgb`` are ``(h, w, c)``, ``alpha`` is ``(h, w)`` (or
    ``(h, w, 1)``) in [0, 1]; colours are unpremultiplied (a part's texture) and the
    destination opaque, so this is the Porter-Duff "over" for an opaque backdrop.
    Pass ``out=dst_rgb`` to composite in place (e.g. on a bounding-box view).
    """
    a = np.asarray(alpha, dtype=np.float32)
    if a.ndim == dst_rgb.ndim - 1:
        a = a[..., None]
    diff = np.subtract(src_rgb, dst_rgb, dtype=np.float32)
    diff *= a
    if out is None:
        return (dst_rgb + diff).astype(np.float32, copy=False)
    np.add(dst_rgb, diff, out=out, casting="unsafe")
    return out


# ----------------------------------------------------------------------------- masks
#
# Masks (what to leave out, what to rebuild) need no exact coverage: they are drawn
# by cv2.fillPoly at 1/16 pixel, about 100x faster, and grown.


def drawable_polygons(polygons) -> list[np.ndarray]:
    """The polygons that can be drawn, as float64 (V, 2) arrays: at least three
    vertices, all finite (a lost part's NaN polygon, a None, are left out)."""
    out = [np.asarray(p, np.float64) for p in polygons]
    return [p for p in out if p.ndim == 2 and len(p) >= 3 and np.isfinite(p).all()]


def fill_polygons(polygons, shape, scale: float = 1.0, origin=(0, 0)) -> np.ndarray:
    """Union of polygons (continuous coordinates, times ``scale``, minus ``origin``) as a
    uint8 0/1 mask of ``shape`` (rows, cols); a pixel is in if its centre is inside or
    on the outline as cv2.fillPoly draws it (8-connected edges at 1/16 pixel, so a
    pixel whose centre is within about half a pixel outside an edge can be in too).
    Polygons with a NaN vertex are skipped.

    Each polygon is rasterised on its own, in a box that depends on the polygon alone,
    and copied in: cv2.fillPoly's edge pixels depend on where the raster's origin is
    and on the other contours of the call (overlaps of contours filled together can
    come out empty), so a pixel is in or out whatever crop it is asked in and
    whatever else is drawn with it."""
    m = np.zeros(shape, np.uint8)
    ox, oy = (int(round(float(v))) for v in origin)
    for p in drawable_polygons(polygons):
        q = np.round((p * scale - 0.5) * 16.0)                # 1/16 px, pixel centres
        gx0, gy0 = (int(v) for v in np.floor(q.min(0) / 16.0) - 1)
        gx1, gy1 = (int(v) for v in np.floor(q.max(0) / 16.0) + 2)
        # the polygon's box within the output's
        x0, y0 = max(gx0, ox), max(gy0, oy)
        x1, y1 = min(gx1, ox + shape[1]), min(gy1, oy + shape[0])
        if x1 <= x0 or y1 <= y0:
            continue
        if (gx1 - gx0) * (gy1 - gy0) > 4 * max(shape[0] * shape[1], 1 << 16):
            # (a polygon far larger than what is asked, a diverged warp's: drawn where
            # asked, so it costs no more than the output)
            gx0, gy0, gx1, gy1 = x0, y0, x1, y1
        own = np.zeros((gy1 - gy0, gx1 - gx0), np.uint8)
        rel = np.clip(q - 16.0 * np.array([gx0, gy0]), -2.0 ** 28, 2.0 ** 28)  # int32
        cv2.fillPoly(own, [rel.astype(np.int32)], 1,
                     lineType=cv2.LINE_8, shift=4)
        np.maximum(m[y0 - oy:y1 - oy, x0 - ox:x1 - ox],
                   own[y0 - gy0:y1 - gy0, x0 - gx0:x1 - gx0],
                   out=m[y0 - oy:y1 - oy, x0 - ox:x1 - ox])
    return m


def disk(radius: int) -> np.ndarray:
    """cv2's elliptic structuring element of ``radius`` pixels: a disc."""
    r = int(radius)
    return cv2.getStructuringElement(cv2.MORPH_ELLIPSE, (2 * r + 1, 2 * r + 1))


def dilate_mask(mask: np.ndarray, radius: int) -> np.ndarray:
    """A boolean mask grown by ``radius`` pixels (a disc), as uint8 0/1."""
    m = np.asarray(mask, dtype=np.uint8)
    return cv2.dilate(m, disk(radius)) if radius > 0 else m


def polygons_mask(polygons, box: BBox, dilate: int = 0) -> np.ndarray:
    """Union of ``polygons`` over ``box``, grown by ``dilate`` pixels, and by at least
    one: uint8 0/1.  :func:`fill_polygons` takes a pixel whose centre is inside; scan
    conversion so misses pixels that a polygon covers but not at their centre
    (measured on random polygons: 5% of the touched pixels, with up to 0.44
    coverage), and what is rebuilt or masked must take them in."""
    return dilate_mask(fill_polygons(polygons, box.shape, origin=(box.x0, box.y0)),
                       max(int(dilate), 1))
