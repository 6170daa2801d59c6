"""The project's data files: tracks, skeleton, pivots (JSON) and poses (CSV).

Formats are those of DESIGN.md "Files"; this module is their reference implementation.

- ``*.tracks.json``: ``{"format": "nodegraph.tracks", "version": 1, "image_size":
  [w, h], "frames": [...], "features": {name: {"polygons": [...], "layer": ...}}}``.
  One polygon per frame; ``null`` = feature not visible (all NaN), ``[null, null]`` = a
  lost vertex.  ``layer`` is one number, or a list with one per frame.  A feature that
  is never visible also stores ``"vertices": n`` so its vertex count survives.  A
  feature a tracker scored has ``"confidence"``: one number in [0, 1] or ``null`` per
  frame (features without it have no confidence).
- ``*.skeleton.json``: trees of joints and feature references, plus ``frame1`` and
  ``image_size`` (readers accept files without them: 1 and [0, 0]).
- ``*.pivots.json``: the pairs with feature, about, pivot, r1, r2, outside, quality,
  estimates, weights, angles, reliable, note; plus top-level ``method`` and ``frames``.
- ``*.camera.json``: ``model``, ``reference`` (a frame number), ``image_size``,
  ``frames`` and one row-major 3x3 ``homographies`` entry per frame (9 numbers, plate
  pixels at that frame -> reference space), ``null`` for a frame not registered.  A
  singular or non-finite matrix, a reference frame that is not among the frames or
  whose matrix is not the identity are refused, naming the frame.
- ``*.poses.csv``: ``frame`` then ``source_time`` (only when re-timed) then the pose
  labels of the skeleton; reading needs the skeleton.  Only values, labels, frames and
  times live in the CSV: a Poses' per-frame layers and annotations are not stored.

Numbers are written with Python's shortest round-trip ``repr``, so float64 values read
back bit-exact.  NaN is ``null`` in JSON (JSON has no NaN) and ``nan`` in CSV.  Keys are
written in a stable order.  Writers are atomic (temporary file, then rename).  Readers
validate and raise :class:`~nodegraph.errors.DataFileError` naming the file, the
feature (or pair, joint) and the frame.
"""

from __future__ import annotations

import csv
import io
import json
import math
import os
from typing import Any

import networkx as nx
import numpy as np

from ..errors import DataFileError
from ..graph.types import (CAMERA_MODELS, Camera, FeatureRef, Joint, PivotPair, Pivots,
                           Poses, Skeleton, Tracks, Tree)
from ..graph.atomic import atomic_write_text

FORMAT_VERSION = 1
TRACKS_FORMAT = "nodegraph.tracks"
SKELETON_FORMAT = "nodegraph.skeleton"
PIVOTS_FORMAT = "nodegraph.pivots"
CAMERA_FORMAT = "nodegraph.camera"


# ============================================================================ helpers


def _is_number(v: Any) -> bool:
    return isinstance(v, (int, float)) and not isinstance(v, bool)


def _num_or_nan(v: Any) -> float:
    """A JSON number, or NaN for null; raises ValueError otherwise."""
    if v is None:
        return float("nan")
    if not _is_number(v):
        raise ValueError(f"{v!r} is not a number")
    return float(v)


def _json_float(v: float) -> float | None:
    """A float for JSON: null for NaN; infinities are refused (JSON has none)."""
    f = float(v)
    if math.isnan(f):
        return None
    if math.isinf(f):
        raise ValueError("infinite value")
    return f


def _point_json(p) -> list:
    x, y = float(p[0]), float(p[1])
    if math.isnan(x) or math.isnan(y):
        return [None, None]
    if math.isinf(x) or math.isinf(y):
        raise ValueError("infinite coordinate")
    return [x, y]


def _points_json(arr) -> list:
    return [_point_json(p) for p in np.asarray(arr, dtype=np.float64).reshape(-1, 2)]


def _list_depth(v: Any) -> int:
    """Nesting depth of lists of scalars (a dict counts as unboundedly deep)."""
    if isinstance(v, dict):
        return 99
    if isinstance(v, list):
        return 1 + max((_list_depth(e) for e in v), default=0)
    return 0


def _dump(v: Any, level: int) -> str:
    pad = " " * level
    if isinstance(v, dict):
        if not v:
            return "{}"
        items = [f'{pad} {json.dumps(str(k), ensure_ascii=False)}: {_dump(x, level + 1)}'
                 for k, x in v.items()]
        return "{\n" + ",\n".join(items) + "\n" + pad + "}"
    if isinstance(v, list) and _list_depth(v) > 2:
        if not v:
            return "[]"
        return ("[\n" + ",\n".join(f"{pad} {_dump(x, level + 1)}" for x in v) + "\n"
                + pad + "]")
    # a list of numbers or of points: one line (a polygon per line, not a number per line)
    return json.dumps(v, allow_nan=False, ensure_ascii=False)


def _dumps(doc: dict) -> str:
    """JSON text with stable key order, one polygon / point list per line.

    Floats are written by ``float.__repr__`` (shortest round-trip form: float64 reads
    back bit-exact); NaN must already be None (``allow_nan=False`` catches slips).
    """
    return _dump(doc, 0) + "\n"


def _read_text(path: str, what: str, newline: str | None = None) -> str:
    """The UTF-8 text of a ``what`` data file; a DataFileError naming it otherwise."""
    try:
        with open(path, "r", encoding="utf-8", newline=newline) as f:
            return f.read()
    except FileNotFoundError:
        raise DataFileError(f"{path}: no such {what} file") from None
    except (OSError, UnicodeDecodeError) as e:
        raise DataFileError(f"{path}: cannot read {what} file: {e}") from None


def _load_json(path: str, what: str) -> dict:
    text = _read_text(path, what)
    try:
        doc = json.loads(text, parse_constant=_reject_constant)
    except json.JSONDecodeError as e:
        raise DataFileError(f"{path}: not JSON (line {e.lineno} column {e.colno}: "
                            f"{e.msg})") from None
    except ValueError as e:
        raise DataFileError(f"{path}: not JSON ({e})") from None
    if not isinstance(doc, dict):
        raise DataFileError(f"{path}: a {what} file holds a JSON object, not "
                            f"{type(doc).__name__}")
    return doc


def _reject_constant(name: str):
    raise ValueError(f"{name} is not valid JSON; write null for a missing value")


def _write_json(path: str, what: str, doc_of, value) -> None:
    """Write ``doc_of(value)`` as a JSON data file, atomically; a value JSON cannot
    hold (an infinity) is a DataFileError naming the file and ``what`` it is."""
    try:
        text = _dumps(doc_of(value))
    except ValueError as e:
        raise DataFileError(f"{path}: cannot write {what}: {e}") from None
    atomic_write_text(path, text, error=DataFileError)


def _check_header(path: str, doc: dict, fmt: str) -> None:
    got = doc.get("format")
    if got != fmt:
        raise DataFileError(f"{path}: \"format\" is {got!r}, expected {fmt!r}")
    ver = doc.get("version")
    if not isinstance(ver, int) or isinstance(ver, bool) or ver < 1:
        raise DataFileError(f"{path}: \"version\" must be a positive integer, got {ver!r}")
    if ver > FORMAT_VERSION:
        raise DataFileError(f"{path}: {fmt} version {ver} is newer than this nodegraph "
                            f"reads (version {FORMAT_VERSION}); upgrade nodegraph")


def _read_frames(path: str, doc: dict, key: str = "frames",
                 required: bool = True) -> np.ndarray:
    frames = doc.get(key)
    if frames is None and not required:
        return np.zeros(0, np.int64)
    if not isinstance(frames, list):
        raise DataFileError(f"{path}: \"{key}\" must be a list of frame numbers")
    prev = None
    for i, f in enumerate(frames):
        if not isinstance(f, int) or isinstance(f, bool):
            raise DataFileError(f"{path}: \"{key}\"[{i}] = {f!r} is not an integer "
                                "frame number")
        if prev is not None and f <= prev:
            word = "duplicated" if f == prev else "out of order"
            raise DataFileError(f"{path}: frame {f} is {word} (after frame {prev})")
        prev = f
    return np.array(frames, dtype=np.int64)


def _read_image_size(path: str, doc: dict, required: bool) -> tuple[int, int]:
    size = doc.get("image_size")
    if size is None and not required:
        return (0, 0)
    if (not isinstance(size, list) or len(size) != 2
            or not all(isinstance(v, int) and not isinstance(v, bool) and v >= 0
                       for v in size)):
        raise DataFileError(f"{path}: \"image_size\" must be [width, height] "
                            f"(non-negative integers), got {size!r}")
    return int(size[0]), int(size[1])


def _read_point(path: str, v: Any, where: str, allow_lost: bool = True) -> list[float]:
    if not isinstance(v, list) or len(v) != 2:
        raise DataFileError(f"{path}: {where}: a point is [x, y], got {v!r}")
    if v[0] is None and v[1] is None:
        if not allow_lost:
            raise DataFileError(f"{path}: {where}: the point must not be null")
        return [float("nan"), float("nan")]
    if not (_is_number(v[0]) and _is_number(v[1])):
        raise DataFileError(f"{path}: {where}: non-numeric coordinates {v!r}")
    if not (math.isfinite(v[0]) and math.isfinite(v[1])):
        # JSON has no infinity, but Python's reader turns an overflowing 1e400 into one
        raise DataFileError(f"{path}: {where}: infinite coordinates {v!r}")
    return [float(v[0]), float(v[1])]


def _read_polygon(path: str, v: Any, where: str, min_vertices: int = 3) -> list:
    if not isinstance(v, list):
        raise DataFileError(f"{path}: {where}: a polygon is a list of [x, y] vertices "
                            f"or null, got {v!r}")
    if len(v) < min_vertices:
        raise DataFileError(f"{path}: {where}: a polygon needs at least {min_vertices} "
                            f"vertices, got {len(v)}")
    return [_read_point(path, p, f"{where} vertex {k}") for k, p in enumerate(v)]


def _read_float(path: str, d: dict, key: str, where: str, default=None) -> float:
    if key not in d:
        if default is not None:
            return default
        raise DataFileError(f"{path}: {where}: missing \"{key}\"")
    try:
        return _num_or_nan(d[key])
    except ValueError:
        raise DataFileError(f"{path}: {where}: \"{key}\" = {d[key]!r} is not a "
                            "number") from None


def _read_str(path: str, d: dict, key: str, where: str, default: str | None = None) -> str:
    v = d.get(key, default)
    if not isinstance(v, str) or (default is None and not v):
        raise DataFileError(f"{path}: {where}: \"{key}\" must be a non-empty string, "
                            f"got {v!r}")
    return v


# ============================================================================ tracks


def tracks_to_json(tracks: Tracks) -> dict:
    """The JSON document of ``tracks`` (DESIGN.md "Files")."""
    features = {}
    for name in tracks.features:
        polys = tracks.polygons[name]
        out_polys = []
        for i in range(tracks.n_frames):
            p = polys[i]
            if not np.isfinite(p).any():
                out_polys.append(None)
            else:
                try:
                    out_polys.append(_points_json(p))
                except ValueError as e:
                    raise ValueError(f"feature {name!r} frame {int(tracks.frames[i])}: "
                                     f"{e}") from None
        layer = tracks.layers[name]
        if len(layer) and np.all(layer == layer[0]) and np.isfinite(layer[0]):
            layer_json: Any = _json_float(layer[0])
        else:
            layer_json = [_json_float(v) for v in layer]
        entry: dict[str, Any] = {"polygons": out_polys, "layer": layer_json}
        if all(p is None for p in out_polys):
            entry["vertices"] = int(polys.shape[1])
        if name in tracks.confidence:
            conf = tracks.confidence[name]
            bad = ~np.isnan(conf) & ~((conf >= 0) & (conf <= 1))
            if bad.any():
                i = int(np.argmax(bad))
                raise ValueError(f"feature {name!r} frame {int(tracks.frames[i])}: "
                                 f"confidence {float(conf[i])!r} is not in [0, 1]")
            entry["confidence"] = [_json_float(v) for v in conf]
        features[name] = entry
    return {"format": TRACKS_FORMAT, "version": FORMAT_VERSION,
            "image_size": [int(tracks.image_size[0]), int(tracks.image_size[1])],
            "frames": [int(f) for f in tracks.frames],
            "features": features}


def tracks_from_json(doc: dict, path: str = "<tracks>") -> Tracks:
    """Validate a tracks document and build :class:`Tracks` (DataFileError otherwise)."""
    _check_header(path, doc, TRACKS_FORMAT)
    image_size = _read_image_size(path, doc, required=True)
    frames = _read_frames(path, doc)
    feats = doc.get("features")
    if not isinstance(feats, dict):
        raise DataFileError(f"{path}: \"features\" must be an object of feature name -> "
                            "{polygons, layer}")
    n = len(frames)
    polygons: dict[str, np.ndarray] = {}
    layers: dict[str, np.ndarray] = {}
    confidence: dict[str, np.ndarray] = {}
    for name, entry in feats.items():
        where = f"feature {name!r}"
        if not isinstance(entry, dict):
            raise DataFileError(f"{path}: {where}: must be an object with \"polygons\"")
        polys = entry.get("polygons")
        if not isinstance(polys, list):
            raise DataFileError(f"{path}: {where}: \"polygons\" must be a list (one "
                                "polygon or null per frame)")
        if len(polys) != n:
            raise DataFileError(f"{path}: {where}: {len(polys)} polygons for {n} frames")
        nverts = None
        first_frame = None
        rows: list = []
        for i, poly in enumerate(polys):
            fwhere = f"{where} frame {int(frames[i])}"
            if poly is None:
                rows.append(None)
                continue
            verts = _read_polygon(path, poly, fwhere)
            if nverts is None:
                nverts, first_frame = len(verts), int(frames[i])
            elif len(verts) != nverts:
                raise DataFileError(f"{path}: {fwhere}: {len(verts)} vertices, but "
                                    f"{nverts} at frame {first_frame}; the vertex count "
                                    "must not change between frames")
            rows.append(verts)
        if nverts is None:
            nv = entry.get("vertices", 0)
            if not isinstance(nv, int) or isinstance(nv, bool) or nv < 0:
                raise DataFileError(f"{path}: {where}: \"vertices\" must be a count")
            nverts = nv
        arr = np.full((n, nverts, 2), np.nan)
        for i, r in enumerate(rows):
            if r is not None:
                arr[i] = r
        polygons[name] = arr
        layer = entry.get("layer", 0)
        if isinstance(layer, list):
            if len(layer) != n:
                raise DataFileError(f"{path}: {where}: \"layer\" has {len(layer)} "
                                    f"values for {n} frames (give one number, or one "
                                    "per frame)")
            vals = []
            for i, v in enumerate(layer):
                try:
                    vals.append(_num_or_nan(v))
                except ValueError:
                    raise DataFileError(f"{path}: {where} frame {int(frames[i])}: layer "
                                        f"{v!r} is not a number") from None
            layers[name] = np.array(vals, dtype=np.float64)
        elif _is_number(layer):
            layers[name] = np.full(n, float(layer))
        else:
            raise DataFileError(f"{path}: {where}: \"layer\" must be a number or a "
                                f"list, got {layer!r}")
        if "confidence" in entry:
            confidence[name] = _read_confidence(path, entry["confidence"], where, frames)
    return Tracks(frames=frames, image_size=image_size, polygons=polygons, layers=layers,
                  confidence=confidence)


def _read_confidence(path: str, conf: Any, where: str, frames) -> np.ndarray:
    """A feature's ``"confidence"``: one number in [0, 1] or null per frame."""
    n = len(frames)
    if not isinstance(conf, list):
        raise DataFileError(f"{path}: {where}: \"confidence\" must be a list (one "
                            f"number in [0, 1] or null per frame), got {conf!r}")
    if len(conf) != n:
        raise DataFileError(f"{path}: {where}: \"confidence\" has {len(conf)} values "
                            f"for {n} frames")
    vals = np.full(n, np.nan)
    for i, v in enumerate(conf):
        if v is None:
            continue
        if not _is_number(v) or not 0.0 <= v <= 1.0:
            raise DataFileError(f"{path}: {where} frame {int(frames[i])}: confidence "
                                f"{v!r} is not a number in [0, 1] or null")
        vals[i] = float(v)
    return vals


def read_tracks(path: str) -> Tracks:
    """Read a ``*.tracks.json`` file."""
    return tracks_from_json(_load_json(path, "tracks"), path)


def write_tracks(path: str, tracks: Tracks) -> None:
    """Write ``tracks`` to a ``*.tracks.json`` file, atomically."""
    _write_json(path, "tracks", tracks_to_json, tracks)


# ============================================================================ skeleton


def skeleton_to_json(skeleton: Skeleton) -> dict:
    """The JSON document of ``skeleton`` (DESIGN.md "Files", plus frame1, image_size)."""
    trees = []
    for tree in skeleton.trees:
        joints = [{"parent": j.parent, "child": j.child, "pivot": _point_json(j.pivot),
                   "pivot_parent": _point_json(j.pivot_parent),
                   "pivot_child": _point_json(j.pivot_child),
                   "quality": _json_float(j.quality)} for j in tree.joints]
        trees.append({"root": tree.root, "joints": joints})
    features = {name: {"reference": _points_json(f.reference),
                       "layer": _json_float(f.layer)}
                for name, f in skeleton.features.items()}
    return {"format": SKELETON_FORMAT, "version": FORMAT_VERSION,
            "frame1": int(skeleton.frame1),
            "image_size": [int(skeleton.image_size[0]), int(skeleton.image_size[1])],
            "trees": trees, "features": features}


def skeleton_from_json(doc: dict, path: str = "<skeleton>") -> Skeleton:
    """Validate a skeleton document (a forest over known features) and build it."""
    _check_header(path, doc, SKELETON_FORMAT)
    frame1 = doc.get("frame1", 1)
    if not isinstance(frame1, int) or isinstance(frame1, bool):
        raise DataFileError(f"{path}: \"frame1\" must be an integer frame number")
    image_size = _read_image_size(path, doc, required=False)
    feats = doc.get("features")
    if not isinstance(feats, dict) or not feats:
        raise DataFileError(f"{path}: \"features\" must be a non-empty object of "
                            "feature name -> {reference, layer}")
    features = {}
    for name, entry in feats.items():
        where = f"feature {name!r}"
        if not isinstance(entry, dict):
            raise DataFileError(f"{path}: {where}: must be an object with \"reference\"")
        ref = _read_polygon(path, entry.get("reference"), f"{where} reference")
        layer = _read_float(path, entry, "layer", where, default=0.0)
        features[name] = FeatureRef(reference=np.array(ref), layer=layer)
    trees_doc = doc.get("trees")
    if not isinstance(trees_doc, list) or not trees_doc:
        raise DataFileError(f"{path}: \"trees\" must be a non-empty list")
    g = nx.DiGraph()
    trees = []
    owner: dict[str, str] = {}
    for t, tdoc in enumerate(trees_doc):
        if not isinstance(tdoc, dict):
            raise DataFileError(f"{path}: tree {t}: must be an object with \"root\"")
        root = tdoc.get("root")
        if not isinstance(root, str) or root not in features:
            raise DataFileError(f"{path}: tree {t}: root {root!r} is not a feature of "
                                "\"features\"")
        jdocs = tdoc.get("joints", [])
        if not isinstance(jdocs, list):
            raise DataFileError(f"{path}: tree {root!r}: \"joints\" must be a list")
        g.add_node(root)
        joints = []
        for k, jd in enumerate(jdocs):
            if not isinstance(jd, dict):
                raise DataFileError(f"{path}: tree {root!r} joint {k}: must be an object")
            parent, child = jd.get("parent"), jd.get("child")
            where = f"joint {parent!r} -> {child!r}"
            for role, f in (("parent", parent), ("child", child)):
                if not isinstance(f, str) or f not in features:
                    raise DataFileError(f"{path}: {where}: unknown feature {f!r} "
                                        f"(the {role} is not in \"features\")")
            if parent == child:
                raise DataFileError(f"{path}: {where}: a feature cannot be its own parent")
            if child == root or (child in g and g.in_degree(child) > 0):
                raise DataFileError(f"{path}: {where}: feature {child!r} already has a "
                                    "parent (or is a root): the skeleton is not a forest")
            g.add_edge(parent, child)
            pivot = _read_point(path, jd.get("pivot"), f"{where} pivot")
            pp = _read_point(path, jd.get("pivot_parent", jd.get("pivot")),
                             f"{where} pivot_parent")
            pc = _read_point(path, jd.get("pivot_child", jd.get("pivot")),
                             f"{where} pivot_child")
            quality = _read_float(path, jd, "quality", where, default=1.0)
            joints.append(Joint(parent=parent, child=child, pivot=np.array(pivot),
                                pivot_parent=np.array(pp), pivot_child=np.array(pc),
                                quality=quality))
        # the tree's features: everything reachable from its root through its joints
        members = {root} | {j.child for j in joints}
        for j in joints:
            if j.parent not in members:
                raise DataFileError(f"{path}: joint {j.parent!r} -> {j.child!r}: parent "
                                    f"is not in tree {root!r}")
        try:
            reach = nx.descendants(g, root) | {root}
        except nx.NetworkXError:
            reach = {root}
        if not members <= reach:
            lost = sorted(members - reach)
            raise DataFileError(f"{path}: tree {root!r}: features {lost} do not hang "
                                "from its root: the skeleton is not a forest")
        for f in members:
            if f in owner:
                raise DataFileError(f"{path}: feature {f!r} is in trees {owner[f]!r} and "
                                    f"{root!r}: the skeleton is not a forest")
            owner[f] = root
        trees.append(Tree(root=root, joints=tuple(joints)))
    if not nx.is_forest(g.to_undirected(as_view=True)) or not nx.is_directed_acyclic_graph(g):
        raise DataFileError(f"{path}: the joints form a cycle: the skeleton is not a forest")
    orphans = [f for f in features if f not in owner]
    if orphans:
        raise DataFileError(f"{path}: features {orphans} belong to no tree (give each a "
                            "tree of its own with no joints)")
    return Skeleton(trees=tuple(trees), features=features, frame1=frame1,
                    image_size=image_size)


def read_skeleton(path: str) -> Skeleton:
    """Read a ``*.skeleton.json`` file."""
    return skeleton_from_json(_load_json(path, "skeleton"), path)


def write_skeleton(path: str, skeleton: Skeleton) -> None:
    """Write ``skeleton`` to a ``*.skeleton.json`` file, atomically."""
    _write_json(path, "skeleton", skeleton_to_json, skeleton)


# ============================================================================ pivots


def pivots_to_json(pivots: Pivots) -> dict:
    """The JSON document of ``pivots`` (DESIGN.md "Files", plus the per-interval lists)."""
    pairs = []
    for p in pivots.pairs:
        pairs.append({"feature": p.feature, "about": p.about,
                      "pivot": _point_json(p.pivot),
                      "r1": _json_float(p.r1), "r2": _json_float(p.r2),
                      "outside": _json_float(p.outside), "quality": _json_float(p.quality),
                      "estimates": _points_json(p.estimates),
                      "weights": [_json_float(v) for v in p.weights],
                      "angles": [_json_float(v) for v in p.angles],
                      "reliable": bool(p.reliable), "note": str(p.note),
                      "score": _json_float(p.score), "wander": _json_float(p.wander),
                      "outliers": [int(i) for i in p.outliers]})
    return {"format": PIVOTS_FORMAT, "version": FORMAT_VERSION,
            "method": str(pivots.method), "frames": [int(f) for f in pivots.frames],
            "pairs": pairs}


def _read_number_list(path: str, d: dict, key: str, where: str) -> list[float]:
    v = d.get(key, [])
    if not isinstance(v, list):
        raise DataFileError(f"{path}: {where}: \"{key}\" must be a list of numbers")
    out = []
    for i, x in enumerate(v):
        try:
            out.append(_num_or_nan(x))
        except ValueError:
            raise DataFileError(f"{path}: {where}: \"{key}\"[{i}] = {x!r} is not a "
                                "number") from None
    return out


def pivots_from_json(doc: dict, path: str = "<pivots>") -> Pivots:
    """Validate a pivots document and build :class:`Pivots`."""
    _check_header(path, doc, PIVOTS_FORMAT)
    method = doc.get("method", "")
    if not isinstance(method, str):
        raise DataFileError(f"{path}: \"method\" must be a string")
    frames = _read_frames(path, doc, required=False)
    pdocs = doc.get("pairs")
    if not isinstance(pdocs, list):
        raise DataFileError(f"{path}: \"pairs\" must be a list")
    pairs = []
    seen = set()
    for k, pd in enumerate(pdocs):
        if not isinstance(pd, dict):
            raise DataFileError(f"{path}: pair {k}: must be an object")
        feature = _read_str(path, pd, "feature", f"pair {k}")
        about = _read_str(path, pd, "about", f"pair {k}")
        where = f"pair {feature!r} about {about!r}"
        if (feature, about) in seen:
            raise DataFileError(f"{path}: {where}: listed twice")
        seen.add((feature, about))
        pivot = _read_point(path, pd.get("pivot"), f"{where} pivot")
        est = pd.get("estimates", [])
        if not isinstance(est, list):
            raise DataFileError(f"{path}: {where}: \"estimates\" must be a list of [x, y]")
        estimates = [_read_point(path, e, f"{where} estimate {i}") for i, e in enumerate(est)]
        weights = _read_number_list(path, pd, "weights", where)
        angles = _read_number_list(path, pd, "angles", where)
        for key, got in (("weights", weights), ("angles", angles)):
            if len(got) != len(estimates):
                raise DataFileError(f"{path}: {where}: {len(got)} {key} for "
                                    f"{len(estimates)} estimates (one per interval)")
        reliable = pd.get("reliable", True)
        if not isinstance(reliable, bool):
            raise DataFileError(f"{path}: {where}: \"reliable\" must be true or false")
        note = pd.get("note", "")
        if not isinstance(note, str):
            raise DataFileError(f"{path}: {where}: \"note\" must be a string")
        pairs.append(PivotPair(
            feature=feature, about=about, pivot=np.array(pivot),
            r1=_read_float(path, pd, "r1", where, default=float("nan")),
            r2=_read_float(path, pd, "r2", where, default=float("nan")),
            outside=_read_float(path, pd, "outside", where, default=float("nan")),
            quality=_read_float(path, pd, "quality", where),
            estimates=np.array(estimates, dtype=np.float64).reshape(-1, 2),
            weights=np.array(weights, dtype=np.float64),
            angles=np.array(angles, dtype=np.float64),
            reliable=reliable, note=note,
            score=_read_float(path, pd, "score", where, default=float("nan")),
            wander=_read_float(path, pd, "wander", where, default=float("nan")),
            outliers=_read_outliers(path, pd, where)))
    return Pivots(pairs=tuple(pairs), method=method, frames=frames)


def _read_outliers(path: str, d: dict, where: str) -> np.ndarray:
    v = d.get("outliers", [])
    if not isinstance(v, list) or not all(isinstance(i, int) and not isinstance(i, bool)
                                          and i >= 0 for i in v):
        raise DataFileError(f"{path}: {where}: \"outliers\" must be a list of frame "
                            "indices (integers >= 0)")
    return np.array(v, dtype=np.int64)


def read_pivots(path: str) -> Pivots:
    """Read a ``*.pivots.json`` file."""
    return pivots_from_json(_load_json(path, "pivots"), path)


def write_pivots(path: str, pivots: Pivots) -> None:
    """Write ``pivots`` to a ``*.pivots.json`` file, atomically."""
    _write_json(path, "pivots", pivots_to_json, pivots)


# ============================================================================ poses


def _labels_of(skeleton: Skeleton) -> list[str]:
    return skeleton.pose_labels()  # the one definition of the pose vector


def poses_to_csv(poses: Poses) -> str:
    """The CSV text of ``poses``: ``frame[,source_time],labels...``, repr-exact."""
    buf = io.StringIO()
    w = csv.writer(buf, lineterminator="\n")
    retimed = poses.retimed
    w.writerow(["frame"] + (["source_time"] if retimed else []) + list(poses.labels))
    for i, f in enumerate(poses.frames):
        row = [str(int(f))]
        if retimed:
            row.append(repr(float(poses.times[i])))
        row += [repr(float(v)) for v in poses.values[i]]
        w.writerow(row)
    return buf.getvalue()


def poses_from_csv(text: str, skeleton: Skeleton, path: str = "<poses>") -> Poses:
    """Validate poses CSV text against ``skeleton``'s labels and build :class:`Poses`."""
    rows = list(csv.reader(io.StringIO(text)))
    rows = [r for r in rows if r]  # a trailing blank line is harmless
    if not rows:
        raise DataFileError(f"{path}: empty poses file (expected a header line)")
    header = [h.strip() for h in rows[0]]
    labels = _labels_of(skeleton)
    if not header or header[0] != "frame":
        raise DataFileError(f"{path}: the first column must be 'frame', got "
                            f"{header[0] if header else ''!r}")
    retimed = len(header) > 1 and header[1] == "source_time"
    got = header[2:] if retimed else header[1:]
    if got != labels:
        for k, (a, b) in enumerate(zip(got, labels)):
            if a != b:
                raise DataFileError(
                    f"{path}: header column {k + (3 if retimed else 2)} is {a!r}, the "
                    f"skeleton expects {b!r} (labels: {', '.join(labels)})")
        if len(got) < len(labels):
            raise DataFileError(f"{path}: header lacks the skeleton's labels "
                                f"{labels[len(got):]}")
        raise DataFileError(f"{path}: header has columns {got[len(labels):]} that are "
                            "not labels of the skeleton")
    ncols = len(header)
    frames, times, values = [], [], []
    prev = None
    for line_no, row in enumerate(rows[1:], start=2):
        ftext = row[0].strip() if row else ""
        try:
            frame = int(ftext)
        except ValueError:
            raise DataFileError(f"{path}: line {line_no}: frame {ftext!r} is not an "
                                "integer") from None
        if len(row) != ncols:
            raise DataFileError(f"{path}: line {line_no} (frame {frame}): {len(row)} "
                                f"values, the header has {ncols} columns")
        if prev is not None and frame <= prev:
            word = "duplicated" if frame == prev else "out of order"
            raise DataFileError(f"{path}: line {line_no}: frame {frame} is {word} (after "
                                f"frame {prev})")
        prev = frame
        nums = []
        for col, cell in zip(header[1:], row[1:]):
            try:
                nums.append(float(cell))
            except ValueError:
                raise DataFileError(f"{path}: frame {frame}: column {col!r} value "
                                    f"{cell!r} is not a number") from None
        frames.append(frame)
        if retimed:
            if not math.isfinite(nums[0]):
                raise DataFileError(f"{path}: line {line_no} (frame {frame}): source_time "
                                    f"{row[1].strip()!r} is not a finite time")
            times.append(nums[0])
            nums = nums[1:]
        values.append(nums)
    vals = np.array(values, dtype=np.float64).reshape(len(frames), len(labels))
    return Poses(values=vals, labels=tuple(labels), skeleton=skeleton,
                 frames=np.array(frames, dtype=np.int64),
                 times=np.array(times, dtype=np.float64) if retimed else None)


def read_poses(path: str, skeleton: Skeleton | str) -> Poses:
    """Read a ``*.poses.csv`` file; ``skeleton`` is a Skeleton or a skeleton file path."""
    if isinstance(skeleton, (str, os.PathLike)):
        skeleton = read_skeleton(os.fspath(skeleton))
    text = _read_text(path, "poses", newline="")   # the csv module's own line ends
    try:
        return poses_from_csv(text, skeleton, path)
    except csv.Error as e:
        raise DataFileError(f"{path}: not a CSV file ({e})") from None


def write_poses(path: str, poses: Poses) -> None:
    """Write ``poses`` to a ``*.poses.csv`` file, atomically."""
    atomic_write_text(path, poses_to_csv(poses), error=DataFileError)


# ============================================================================ camera

#: how far the reference frame's matrix may be from the identity (it is written exact)
_REFERENCE_TOLERANCE = 1e-9


def camera_to_json(camera: Camera) -> dict:
    """The JSON document of ``camera`` (docs/formats.md "Camera")."""
    # Camera holds float64 matrices, NaN where a frame was not registered
    rows = [[float(v) for v in H.reshape(9)] if np.isfinite(H).all() else None
            for H in camera.homographies]
    return {"format": CAMERA_FORMAT, "version": FORMAT_VERSION, "model": camera.model,
            "reference": int(camera.reference),
            "image_size": [int(camera.image_size[0]), int(camera.image_size[1])],
            "frames": [int(f) for f in camera.frames], "homographies": rows}


def _read_homography(path: str, v: Any, frame: int) -> np.ndarray:
    """One ``homographies`` entry: 9 finite numbers of a non-singular 3x3, or null."""
    where = f"frame {frame}"
    if v is None:
        return np.full((3, 3), np.nan)
    if not isinstance(v, list) or len(v) != 9 or not all(_is_number(x) for x in v):
        raise DataFileError(f"{path}: {where}: a homography is 9 numbers (the row-major "
                            f"3x3) or null, got {v!r}")
    H = np.array(v, dtype=np.float64).reshape(3, 3)
    if not np.isfinite(H).all():
        raise DataFileError(f"{path}: {where}: the homography holds an infinite value")
    # scale-free test: a homography is defined up to scale, so compare the smallest
    # singular value with the largest
    sv = np.linalg.svd(H, compute_uv=False)
    if sv[0] == 0 or sv[-1] / sv[0] < 1e-12:
        raise DataFileError(f"{path}: {where}: the homography is singular (it cannot be "
                            "inverted)")
    return H


def camera_from_json(doc: dict, path: str = "<camera>") -> Camera:
    """Validate a camera document and build :class:`Camera` (DataFileError otherwise)."""
    _check_header(path, doc, CAMERA_FORMAT)
    model = doc.get("model", "homography")
    if model not in CAMERA_MODELS:
        raise DataFileError(f"{path}: \"model\" is {model!r}, one of "
                            f"{', '.join(CAMERA_MODELS)}")
    image_size = _read_image_size(path, doc, required=True)
    frames = _read_frames(path, doc)
    if not len(frames):
        raise DataFileError(f"{path}: \"frames\" is empty")
    ref = doc.get("reference")
    if not isinstance(ref, int) or isinstance(ref, bool):
        raise DataFileError(f"{path}: \"reference\" must be a frame number, got {ref!r}")
    rows = doc.get("homographies")
    if not isinstance(rows, list):
        raise DataFileError(f"{path}: \"homographies\" must be a list (one row-major "
                            "3x3 or null per frame)")
    if len(rows) != len(frames):
        raise DataFileError(f"{path}: {len(rows)} homographies for {len(frames)} frames")
    H = np.stack([_read_homography(path, v, int(f)) for v, f in zip(rows, frames)])
    if ref not in set(int(f) for f in frames):
        raise DataFileError(f"{path}: reference frame {ref} is not among the frames "
                            f"({int(frames[0])}-{int(frames[-1])})")
    Href = H[int(np.searchsorted(frames, ref))]
    if not np.isfinite(Href).all() or not np.allclose(
            Href / Href[2, 2] if Href[2, 2] else Href, np.eye(3),
            rtol=0.0, atol=_REFERENCE_TOLERANCE):
        raise DataFileError(f"{path}: frame {ref}: the reference frame's homography must "
                            "be the identity")
    return Camera(frames=frames, reference=ref, model=model, image_size=image_size,
                  homographies=H)


def read_camera(path: str) -> Camera:
    """Read a ``*.camera.json`` file."""
    return camera_from_json(_load_json(path, "camera"), path)


def write_camera(path: str, camera: Camera) -> None:
    """Write ``camera`` to a ``*.camera.json`` file, atomically."""
    _write_json(path, "camera", camera_to_json, camera)
