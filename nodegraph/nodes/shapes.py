"""Key shapes: the roto a user draws over exported frames, read from SVG files.

The convention (docs/formats.md, "Key shapes in SVG"): one ``<polygon>``,
``<polyline>`` or ``<path>`` of straight segments per feature, its ``id`` the feature
name, an optional ``data-layer`` its paint order; SVG user units are plate pixels in
the project's continuous coordinates (origin at the top-left corner of the top-left
pixel, x right, y down), which is SVG's own convention, so a shape drawn over a frame
exported at full size lands on the pixels it covers.  One file per key frame.

The result is a sparse :class:`~nodegraph.graph.types.Tracks`: polygons at the key
frames, NaN elsewhere, what ``TrackFeatures`` starts from.
"""

from __future__ import annotations

import math
import os
import re
import xml.parsers.expat
from dataclasses import dataclass, field

import numpy as np

from ..errors import DataFileError, NodegraphError
from ..graph.framelist import parse_frame_list
from ..graph.node import Node, Output, Param
from ..graph.types import Tracks
from ..io.exr import find_frames, frame_path, has_frame_token

SVG_NS = "http://www.w3.org/2000/svg"
#: elements whose content is not drawn: shapes inside them are not features
_NOT_DRAWN = {"defs", "clipPath", "mask", "pattern", "symbol", "marker", "metadata",
              "title", "desc"}
SHAPE_ELEMENTS = ("polygon", "polyline", "path")
#: largest SVG file read (a roto is kilobytes; refuse what is surely not one)
MAX_BYTES = 64 * 1024 * 1024


class ShapeFileError(DataFileError):
    """An SVG key-shape file that breaks the convention."""


@dataclass
class KeyShapes:
    """The shapes of one SVG file: image size, and per feature id its vertices
    ``(V, 2)`` float64 and layer (None when the shape has no ``data-layer``)."""

    path: str
    image_size: tuple[int, int]
    vertices: dict[str, np.ndarray] = field(default_factory=dict)
    layers: dict[str, float | None] = field(default_factory=dict)


# ============================================================================ XML


@dataclass
class _Element:
    tag: str
    attrs: dict
    line: int
    parent: "_Element | None"
    children: list = field(default_factory=list)


def _local(name: str) -> tuple[str, str]:
    ns, _, local = name.rpartition(" ")
    return ns, local


def parse_xml(path: str, data: bytes) -> _Element:
    """The element tree of ``data`` with line numbers, by expat; a DOCTYPE with an
    internal subset and every entity declaration are refused (no entity expansion
    attacks; a plain external DOCTYPE, as Illustrator writes, is read and never
    fetched)."""
    parser = xml.parsers.expat.ParserCreate(namespace_separator=" ")
    parser.SetParamEntityParsing(xml.parsers.expat.XML_PARAM_ENTITY_PARSING_NEVER)
    root: list[_Element] = []
    stack: list[_Element] = []

    def refuse(msg):
        raise ShapeFileError(f"{path} line {parser.CurrentLineNumber}: {msg}")

    def doctype(name, sysid, pubid, has_internal_subset):
        if has_internal_subset:
            refuse("a DOCTYPE with an internal subset (entity declarations) is "
                   "refused; save the SVG without a DTD")

    def entity(*args):
        refuse("entity declarations are refused")

    def start(name, attrs):
        el = _Element(name, attrs, parser.CurrentLineNumber, stack[-1] if stack else None)
        if stack:
            stack[-1].children.append(el)
        else:
            root.append(el)
        stack.append(el)

    def end(name):
        stack.pop()

    parser.StartDoctypeDeclHandler = doctype
    parser.EntityDeclHandler = entity
    parser.UnparsedEntityDeclHandler = entity
    parser.ExternalEntityRefHandler = lambda *a: refuse("external entities are refused")
    parser.StartElementHandler = start
    parser.EndElementHandler = end
    try:
        parser.Parse(data, True)
    except xml.parsers.expat.ExpatError as e:
        raise ShapeFileError(f"{path}: not well-formed XML ({e})") from None
    if not root:
        raise ShapeFileError(f"{path}: no XML element")
    ns, tag = _local(root[0].tag)
    if tag != "svg" or ns not in ("", SVG_NS):
        raise ShapeFileError(f"{path}: the root element is <{tag}>, not <svg>")
    return root[0]


# ============================================================================ geometry

_NUMBER = r"[-+]?(?:\d+\.?\d*|\.\d+)(?:[eE][-+]?\d+)?"
_NUMBER_RX = re.compile(_NUMBER)
_PATH_TOKEN = re.compile(rf"\s*,?\s*(?:([A-Za-z])|({_NUMBER}))")
_TRANSFORM = re.compile(r"\s*,?\s*([A-Za-z]+)\s*\(([^)]*)\)")


def parse_numbers(text: str, what: str) -> list[float]:
    """The numbers of an SVG number list (whitespace and/or comma separated)."""
    text = text.strip()
    if not text:
        return []
    rest = _NUMBER_RX.sub(" ", text).replace(",", " ").split()
    if rest:
        raise ValueError(f"{what} holds {rest[0]!r}, not a number")
    return [float(v) for v in _NUMBER_RX.findall(text)]


def parse_path_data(d: str) -> np.ndarray:
    """The vertices ``(V, 2)`` of an SVG path of straight segments (M, L, H, V, Z,
    absolute and relative; SVG 1.1 section 8.3).

    One subpath only (one polygon per feature); a closing vertex equal to the first is
    dropped.  Raises ValueError naming a curved segment (C, S, Q, T, A) or other
    malformed data.
    """
    tokens = []
    pos = 0
    d = d.strip()
    while pos < len(d):
        m = _PATH_TOKEN.match(d, pos)
        if not m or m.end() == pos:
            raise ValueError(f"path data holds {d[pos:pos + 10]!r}")
        tokens.append(m.group(1) if m.group(1) else float(m.group(2)))
        pos = m.end()
        while pos < len(d) and d[pos] in " \t\r\n,":
            pos += 1
    pts: list[tuple[float, float]] = []
    cur = (0.0, 0.0)
    start = None
    cmd = None
    closed = False
    i = 0

    def take(n):
        nonlocal i
        vals = tokens[i:i + n]
        if len(vals) < n or any(isinstance(v, str) for v in vals):
            raise ValueError(f"segment {cmd!r} needs {n} numbers")
        i += n
        return vals

    while i < len(tokens):
        tok = tokens[i]
        if isinstance(tok, str):
            if cmd is None and tok not in "Mm":
                raise ValueError("path data does not start with a move-to (M)")
            cmd = tok
            i += 1
            if cmd in "CcSsQqTtAa":
                raise ValueError(f"curved segment {cmd!r} (only straight segments M, L, "
                                 "H, V, Z describe a polygon; convert curves to lines)")
            if cmd not in "MmLlHhVvZz":
                raise ValueError(f"unknown path command {cmd!r}")
            if cmd in "Zz":
                closed = True
                if start is not None:
                    cur = start
                continue
            if i >= len(tokens) or isinstance(tokens[i], str):
                raise ValueError(f"segment {cmd!r} has no numbers")
        elif cmd is None:
            raise ValueError("path data does not start with a move-to (M)")
        elif cmd in "Zz":
            raise ValueError("numbers after a close (Z)")
        if cmd in "Mm":
            if pts:
                raise ValueError("more than one subpath (a second move-to): draw one "
                                 "polygon per feature")
            x, y = take(2)
            cur = (x, y) if cmd == "M" else (cur[0] + x, cur[1] + y)
            start = cur
            pts.append(cur)
            cmd = "L" if cmd == "M" else "l"       # further pairs are line-tos
        elif closed:
            raise ValueError("segments after the close (Z): one polygon per feature")
        elif cmd in "Ll":
            x, y = take(2)
            cur = (x, y) if cmd == "L" else (cur[0] + x, cur[1] + y)
            pts.append(cur)
        elif cmd in "Hh":
            (x,) = take(1)
            cur = (x, cur[1]) if cmd == "H" else (cur[0] + x, cur[1])
            pts.append(cur)
        elif cmd in "Vv":
            (y,) = take(1)
            cur = (cur[0], y) if cmd == "V" else (cur[0], cur[1] + y)
            pts.append(cur)
    return _drop_closing_vertex(np.array(pts, np.float64).reshape(-1, 2))


def _drop_closing_vertex(v: np.ndarray) -> np.ndarray:
    if len(v) > 1 and np.allclose(v[0], v[-1], rtol=0, atol=1e-9):
        return v[:-1]
    return v


def parse_transform(text: str) -> np.ndarray:
    """The 3x3 matrix of an SVG ``transform`` attribute (SVG 1.1 section 7.6:
    matrix, translate, scale, rotate, skewX, skewY, applied right to left)."""
    M = np.eye(3)
    pos = 0
    text = text.strip()
    while pos < len(text):
        m = _TRANSFORM.match(text, pos)
        if not m:
            raise ValueError(f"transform holds {text[pos:pos + 12]!r}")
        name, args = m.group(1), parse_numbers(m.group(2), "transform")
        pos = m.end()
        while pos < len(text) and text[pos] in " \t\r\n,":
            pos += 1
        T = np.eye(3)
        n = len(args)
        if name == "matrix" and n == 6:
            a, b, c, d, e, f = args
            T[:2] = [[a, c, e], [b, d, f]]
        elif name == "translate" and n in (1, 2):
            T[0, 2], T[1, 2] = args[0], args[1] if n == 2 else 0.0
        elif name == "scale" and n in (1, 2):
            T[0, 0], T[1, 1] = args[0], args[1] if n == 2 else args[0]
        elif name == "rotate" and n in (1, 3):
            t = math.radians(args[0])
            R = np.array([[math.cos(t), -math.sin(t), 0], [math.sin(t), math.cos(t), 0],
                          [0, 0, 1]])
            if n == 3:
                cx, cy = args[1], args[2]
                R = (np.array([[1, 0, cx], [0, 1, cy], [0, 0, 1]]) @ R
                     @ np.array([[1, 0, -cx], [0, 1, -cy], [0, 0, 1]]))
            T = R
        elif name == "skewX" and n == 1:
            T[0, 1] = math.tan(math.radians(args[0]))
        elif name == "skewY" and n == 1:
            T[1, 0] = math.tan(math.radians(args[0]))
        else:
            raise ValueError(f"transform {name}({m.group(2).strip()}) is not one SVG "
                             "knows")
        M = M @ T
    return M


_LENGTH = re.compile(rf"^\s*({_NUMBER})\s*(px)?\s*$")


def _image_size(path: str, svg: _Element) -> tuple[int, int]:
    """The plate size of an ``<svg>`` root: its viewBox size (user units are pixels),
    else its width and height in px or unitless."""
    vb = svg.attrs.get("viewBox")
    if vb is not None:
        try:
            vals = parse_numbers(vb, "viewBox")
        except ValueError as e:
            raise ShapeFileError(f"{path}: {e}") from None
        if len(vals) != 4 or vals[2] <= 0 or vals[3] <= 0:
            raise ShapeFileError(f"{path}: viewBox {vb!r} is not 'x y width height'")
        if vals[0] != 0 or vals[1] != 0:
            raise ShapeFileError(f"{path}: viewBox {vb!r} does not start at 0 0: user "
                                 "units must be plate pixels from the top-left corner")
        w, h = vals[2], vals[3]
    else:
        sizes = []
        for key in ("width", "height"):
            m = _LENGTH.match(svg.attrs.get(key, ""))
            if not m:
                raise ShapeFileError(
                    f"{path}: the <svg> needs a viewBox or a {key} in pixels (got "
                    f"{svg.attrs.get(key)!r}): the plate's size")
            sizes.append(float(m.group(1)))
        w, h = sizes
    if w != round(w) or h != round(h):
        raise ShapeFileError(f"{path}: the plate size {w:g}x{h:g} is not whole pixels")
    return int(round(w)), int(round(h))


def _ctm(el: _Element) -> np.ndarray:
    """The element's transform composed with its ancestors' (outermost first)."""
    chain = []
    node = el
    while node is not None:
        t = node.attrs.get("transform")
        if t:
            chain.append(t)
        node = node.parent
    M = np.eye(3)
    for t in reversed(chain):
        M = M @ parse_transform(t)
    return M


def _drawn_shapes(el: _Element):
    """The shape elements under ``el`` in document order, skipping undrawn content."""
    for child in el.children:
        ns, tag = _local(child.tag)
        if ns not in ("", SVG_NS):
            continue            # another vocabulary (sodipodi:namedview, ...)
        if tag in _NOT_DRAWN:
            continue
        if tag in SHAPE_ELEMENTS:
            yield tag, child
        yield from _drawn_shapes(child)


def _attr(el: _Element, name: str) -> str | None:
    """An attribute without namespace (expat names namespaced ones 'ns name')."""
    return el.attrs.get(name)


def read_svg_shapes(path: str) -> KeyShapes:
    """The key shapes of one SVG file (module doc); ShapeFileError naming the file,
    the line and the id of a shape that breaks the convention."""
    if not os.path.isfile(path):
        raise ShapeFileError(f"{path}: no such file")
    if os.path.getsize(path) > MAX_BYTES:
        raise ShapeFileError(f"{path}: larger than {MAX_BYTES >> 20} MB; not a roto")
    with open(path, "rb") as f:
        data = f.read()
    svg = parse_xml(path, data)
    out = KeyShapes(path, _image_size(path, svg))
    lines: dict[str, int] = {}
    for tag, el in _drawn_shapes(svg):
        name = _attr(el, "id")
        where = f"{path} line {el.line}: <{tag}>"
        if not name or not name.strip():
            raise ShapeFileError(f"{where} has no id (the id is the feature's name)")
        where = f"{path} line {el.line}: <{tag} id={name!r}>"
        if name in out.vertices:
            raise ShapeFileError(f"{where}: a second shape with this id (the first is on "
                                 f"line {lines[name]}); one shape per feature")
        try:
            if tag == "path":
                v = parse_path_data(_attr(el, "d") or "")
            else:
                nums = parse_numbers(_attr(el, "points") or "", "points")
                if len(nums) % 2:
                    raise ValueError("points holds an odd count of numbers")
                v = _drop_closing_vertex(np.array(nums, np.float64).reshape(-1, 2))
            M = _ctm(el)
        except ValueError as e:
            raise ShapeFileError(f"{where}: {e}") from None
        if len(v) < 3:
            raise ShapeFileError(f"{where}: {len(v)} vertices; a feature's polygon needs "
                                 "at least 3")
        v = v @ M[:2, :2].T + M[:2, 2]
        if not np.isfinite(v).all():
            raise ShapeFileError(f"{where}: a vertex is not finite")
        layer = _attr(el, "data-layer")
        if layer is not None:
            try:
                layer = float(layer)
                if not math.isfinite(layer):
                    raise ValueError
            except ValueError:
                raise ShapeFileError(f"{where}: data-layer {layer!r} is not a "
                                     "number") from None
        out.vertices[name] = v
        out.layers[name] = layer
        lines[name] = el.line
    if not out.vertices:
        raise ShapeFileError(f"{path}: no <polygon>, <polyline> or <path> with an id")
    return out


def key_shapes_to_tracks(keys: dict[int, KeyShapes], frames=None) -> Tracks:
    """A sparse Tracks of key shapes ``{frame: KeyShapes}``: each feature's polygon
    at the key frames it is drawn on, NaN elsewhere.

    ``frames`` (the Tracks' frame numbers) defaults to every frame from the first key
    to the last.  A feature's layer is its ``data-layer`` at each key, held from a key
    to the next (the first key's before it); 0 when never given.  Features come in the
    order they are first met, by key frame then document order.  Raises
    ShapeFileError for keys outside ``frames``, differing plate sizes, or a feature
    whose vertex count differs between key frames.
    """
    if not keys:
        raise ShapeFileError("no key-shape files")
    key_frames = sorted(keys)
    if frames is None:
        frames = list(range(key_frames[0], key_frames[-1] + 1))
    frames = [int(f) for f in frames]
    index = {f: i for i, f in enumerate(frames)}
    first = keys[key_frames[0]]
    polygons: dict[str, np.ndarray] = {}
    layer_keys: dict[str, list[tuple[int, float]]] = {}
    counts: dict[str, tuple[int, str]] = {}
    for kf in key_frames:
        ks = keys[kf]
        if kf not in index:
            raise ShapeFileError(f"{ks.path}: key frame {kf} is outside the frames "
                                 f"{frames[0]}-{frames[-1]}")
        if ks.image_size != first.image_size:
            raise ShapeFileError(
                f"{ks.path}: plate size {ks.image_size[0]}x{ks.image_size[1]} differs "
                f"from {first.path}'s {first.image_size[0]}x{first.image_size[1]}")
        for name, v in ks.vertices.items():
            if name in counts and counts[name][0] != len(v):
                raise ShapeFileError(
                    f"{ks.path}: id {name!r} has {len(v)} vertices at frame {kf} but "
                    f"{counts[name][0]} in {counts[name][1]}; a feature keeps its vertex "
                    "count over its key frames")
            if name not in polygons:
                counts[name] = (len(v), ks.path)
                polygons[name] = np.full((len(frames), len(v), 2), np.nan)
            polygons[name][index[kf]] = v
            if ks.layers.get(name) is not None:
                layer_keys.setdefault(name, []).append((index[kf], ks.layers[name]))
    layers = {}
    for name in polygons:
        lay = np.zeros(len(frames))
        given = layer_keys.get(name, [])
        if given:
            lay[:] = given[0][1]
            for i, value in given:
                lay[i:] = value
        layers[name] = lay
    return Tracks(frames=np.array(frames), image_size=first.image_size,
                  polygons=polygons, layers=layers)


def read_key_shapes(path: str, frame: int | None = None, key_frames=None,
                    frames=None) -> Tracks:
    """The sparse Tracks of one SVG file drawn on ``frame``, or of a frame-numbered
    pattern (``roto.####.svg``: each file's number is its key frame; ``key_frames``,
    a list of numbers, picks some of them).  ``frames`` as in
    :func:`key_shapes_to_tracks`."""
    if has_frame_token(path):
        if frame is not None:
            raise ShapeFileError(f"{path}: a frame-numbered pattern takes its key frames "
                                 "from the file names; 'frame' is for a single file")
        found = find_frames(path)
        wanted = found if key_frames is None else [int(f) for f in key_frames]
        missing = [f for f in wanted if f not in found]
        if missing:
            raise ShapeFileError(f"{frame_path(path, missing[0])}: no such file (key "
                                 f"frame {missing[0]})")
        if not wanted:
            raise ShapeFileError(f"{path}: no key-shape file matches the pattern")
        keys = {f: read_svg_shapes(frame_path(path, f)) for f in wanted}
    else:
        if frame is None:
            raise ShapeFileError(f"{path}: give 'frame', the frame the shapes were drawn "
                                 "on (or a frame-numbered pattern, roto.####.svg)")
        if key_frames is not None:
            raise ShapeFileError(f"{path}: 'key_frames' picks files of a frame-numbered "
                                 "pattern; this path has no frame number token")
        keys = {int(frame): read_svg_shapes(path)}
    return key_shapes_to_tracks(keys, frames)


class ReadShapesSVG(Node):
    """Read key shapes drawn in SVG over exported frames: a sparse Tracks with each
    feature's polygon at the key frames it was drawn on and null elsewhere.

    One <polygon>, <polyline> or <path> of straight segments per feature, its id the
    feature name, an optional data-layer its paint order; SVG user units are plate
    pixels (docs/formats.md).  One file per key frame: a single file and the frame it
    was drawn on, or a frame-numbered pattern whose numbers are the key frames.
    """

    version = 1
    outputs = (Output("tracks", Tracks, "the key polygons, NaN (null) at other frames"),)
    params = (
        Param("path", "path", None, "an SVG file, or a frame-numbered pattern "
              "(roto.####.svg) of one file per key frame", required=True),
        Param("frame", "int", None, "the frame a single file was drawn on (not with a "
              "pattern)"),
        Param("key_frames", "frames", None, "with a pattern: which numbered files to "
              "read (default: every one on disk)"),
        Param("frames", "frames", None, "the frames of the output Tracks, e.g. the "
              "plate's 1-81 (default: from the first key frame to the last)"),
    )

    def compute(self, ctx):
        p = ctx.params
        try:
            kf = parse_frame_list(p["key_frames"]) if p.get("key_frames") else None
            fr = parse_frame_list(p["frames"]) if p.get("frames") else None
            return {"tracks": read_key_shapes(p["path"], p.get("frame"), kf, fr)}
        except (ValueError, NodegraphError) as e:
            raise ctx.error(str(e)) from None
