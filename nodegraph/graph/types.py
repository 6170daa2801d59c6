"""Port types: the values that flow along the graph's edges.

Each is a small immutable value class holding numpy arrays, with a ``content_hash()``
(a hex digest of its contents; equal content, equal hash) used when a value enters the
graph from outside, and a JSON-able form (``to_json`` / ``from_json``) that the file
readers and writers in :mod:`nodegraph.io` build on.

The disk cache stores every dataclass of this module field by field, without pickle
(:mod:`nodegraph.graph.cachecodec`): a new value class must be a dataclass here whose
``__init__`` takes every field and whose fields are numbers, strings, bools, None,
numpy arrays of plain dtypes, lists/tuples/dicts of these, or other such classes.

Coordinates everywhere are continuous pixel coordinates of the plate's display window:
origin at the top-left corner of the top-left pixel, x right, y down; pixel (i, j)
covers [i, i+1) x [j, j+1), so its centre is (i + 0.5, j + 0.5) (the OpenImageIO/EXR
convention).  Angles are radians.  Frame numbers are the plate's own.
"""

from __future__ import annotations

import hashlib
import json
from collections import OrderedDict
from dataclasses import dataclass, field
from functools import cached_property
from threading import Lock
from typing import Any, Callable, Mapping

import networkx as nx
import numpy as np

# ----------------------------------------------------------------------------- hashing


def _hash_update(h, value: Any) -> None:
    """Feed a nested value (arrays, dicts, lists, scalars) into a hash, canonically."""
    if isinstance(value, np.ndarray):
        arr = np.ascontiguousarray(value)
        h.update(b"nd" + str(arr.dtype).encode() + str(arr.shape).encode())
        h.update(arr.tobytes())
    elif isinstance(value, Mapping):
        h.update(b"{")
        for k in sorted(value, key=str):
            h.update(str(k).encode() + b":")
            _hash_update(h, value[k])
        h.update(b"}")
    elif isinstance(value, (list, tuple)):
        h.update(b"[")
        for v in value:
            _hash_update(h, v)
            h.update(b",")
        h.update(b"]")
    elif hasattr(value, "content_hash"):
        h.update(value.content_hash().encode())
    else:
        h.update(json.dumps(value, sort_keys=True, default=str).encode())


def hash_values(*values: Any) -> str:
    h = hashlib.sha256()
    for v in values:
        _hash_update(h, v)
    return h.hexdigest()


def _frame_index(frames: np.ndarray, frame: int) -> int:
    """The row of ``frame`` in the sorted frame numbers ``frames``; KeyError if absent."""
    idx = np.searchsorted(frames, frame)
    if idx >= len(frames) or frames[idx] != frame:
        raise KeyError(frame)
    return int(idx)


def _frozen_array(a, dtype=np.float64) -> np.ndarray:
    arr = np.array(a, dtype=dtype, copy=True)
    arr.setflags(write=False)
    return arr


# ----------------------------------------------------------------------------- Tracks


@dataclass(frozen=True, eq=False)
class Tracks:
    """Tracked polygons of a subject's rigid parts.

    ``polygons[name]`` is ``(frames, vertices, 2)`` float64 in display-window pixel
    coordinates, NaN where a vertex (or the whole feature) is not visible.
    ``layers[name]`` is ``(frames,)`` float64 paint order: larger is nearer the camera,
    drawn later.  ``frames`` holds the plate's frame numbers, ``image_size`` is
    ``(width, height)`` of the display window.  Feature order is the dict's order.
    ``confidence[name]``, where present, is ``(frames,)`` float64 in [0, 1] (NaN where
    the tracker said nothing, e.g. where the feature is not visible); features a tracker
    did not score have no entry.
    """

    frames: np.ndarray
    image_size: tuple[int, int]
    polygons: Mapping[str, np.ndarray]
    layers: Mapping[str, np.ndarray]
    confidence: Mapping[str, np.ndarray] = field(default_factory=dict)

    def __post_init__(self):
        frames = _frozen_array(self.frames, np.int64)
        object.__setattr__(self, "frames", frames)
        object.__setattr__(self, "image_size", (int(self.image_size[0]), int(self.image_size[1])))
        polys = {}
        layers = {}
        for name, p in self.polygons.items():
            arr = _frozen_array(p)
            if arr.ndim != 3 or arr.shape[0] != len(frames) or arr.shape[2] != 2:
                raise ValueError(
                    f"Tracks: feature {name!r} polygons have shape {arr.shape}, "
                    f"expected ({len(frames)}, vertices, 2)")
            polys[str(name)] = arr
            lay = self.layers.get(name, 0.0) if self.layers is not None else 0.0
            lay = np.broadcast_to(np.asarray(lay, dtype=np.float64), (len(frames),))
            layers[str(name)] = _frozen_array(lay)
        conf = {}
        for name, c in (self.confidence or {}).items():
            if name not in polys:
                raise ValueError(f"Tracks: confidence for unknown feature {name!r}")
            arr = _frozen_array(c)
            if arr.shape != (len(frames),):
                raise ValueError(
                    f"Tracks: feature {name!r} confidence has shape {arr.shape}, "
                    f"expected ({len(frames)},)")
            conf[str(name)] = arr
        object.__setattr__(self, "polygons", polys)
        object.__setattr__(self, "layers", layers)
        object.__setattr__(self, "confidence", conf)

    @property
    def features(self) -> list[str]:
        return list(self.polygons)

    @property
    def n_frames(self) -> int:
        return len(self.frames)

    def index_of(self, frame: int) -> int:
        return _frame_index(self.frames, frame)

    def visible(self, name: str) -> np.ndarray:
        """(frames,) bool: the feature has at least one finite vertex."""
        return np.isfinite(self.polygons[name]).all(axis=2).any(axis=1)

    def content_hash(self) -> str:
        # confidence joins the hash only when present, so tracks without it keep the
        # hashes (and cache entries) they had before the field existed
        extra = [list(self.confidence.items())] if self.confidence else []
        return hash_values("Tracks", self.frames, list(self.image_size),
                           list(self.polygons.items()), list(self.layers.items()), *extra)

    def replace(self, **changes) -> "Tracks":
        kw = dict(frames=self.frames, image_size=self.image_size,
                  polygons=self.polygons, layers=self.layers, confidence=self.confidence)
        kw.update(changes)
        return Tracks(**kw)


# ----------------------------------------------------------------------------- Pivots


@dataclass(frozen=True, eq=False)
class PivotPair:
    """The static pivot of ``feature`` (A) about ``about`` (B).

    ``pivot`` is in B's frame-1 coordinates (world pixels at the Tracks' first frame).
    ``estimates``/``weights``/``angles`` are the per-interval results (may be empty
    for methods without intervals).  ``r1``, ``r2``, ``outside`` (the thesis's Phi)
    and ``quality`` (Q) are the terms of eq. 7.22-7.24.  ``score`` is the articulation
    test (docs/structure.md): the static-pivot model's cost against free motion in units
    of its BIC penalty, <= 1 when the articulated model explains the pair better (NaN:
    not tested); ``wander`` the RMS distance (px) the joint point wanders per frame under
    that test.  ``outliers`` lists the frame indices (into the Tracks) the robust joint
    fit left out as tracker glitches.
    """

    feature: str
    about: str
    pivot: np.ndarray
    r1: float = float("nan")
    r2: float = float("nan")
    outside: float = float("nan")
    quality: float = 0.0
    estimates: np.ndarray = field(default_factory=lambda: np.zeros((0, 2)))
    weights: np.ndarray = field(default_factory=lambda: np.zeros(0))
    angles: np.ndarray = field(default_factory=lambda: np.zeros(0))
    reliable: bool = True
    note: str = ""
    score: float = float("nan")
    wander: float = float("nan")
    outliers: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def __post_init__(self):
        object.__setattr__(self, "pivot", _frozen_array(self.pivot))
        object.__setattr__(self, "outliers", _frozen_array(self.outliers, np.int64).reshape(-1))
        object.__setattr__(self, "score", float(self.score))
        object.__setattr__(self, "wander", float(self.wander))
        object.__setattr__(self, "estimates", _frozen_array(self.estimates).reshape(-1, 2))
        object.__setattr__(self, "weights", _frozen_array(self.weights).reshape(-1))
        object.__setattr__(self, "angles", _frozen_array(self.angles).reshape(-1))
        for k in ("r1", "r2", "outside", "quality"):
            object.__setattr__(self, k, float(getattr(self, k)))

    def content_hash(self) -> str:
        return hash_values("PivotPair", self.feature, self.about, self.pivot, self.r1,
                           self.r2, self.outside, self.quality, self.estimates,
                           self.weights, self.angles, self.reliable, self.note,
                           self.score, self.wander, self.outliers)


@dataclass(frozen=True, eq=False)
class Pivots:
    """Pivot estimates for ordered feature pairs, plus how they were made."""

    pairs: tuple[PivotPair, ...]
    method: str = ""
    frames: np.ndarray = field(default_factory=lambda: np.zeros(0, np.int64))

    def __post_init__(self):
        object.__setattr__(self, "pairs", tuple(self.pairs))
        object.__setattr__(self, "frames", _frozen_array(self.frames, np.int64))

    def get(self, feature: str, about: str) -> PivotPair | None:
        for p in self.pairs:
            if p.feature == feature and p.about == about:
                return p
        return None

    def content_hash(self) -> str:
        return hash_values("Pivots", self.method, self.frames, list(self.pairs))


# ----------------------------------------------------------------------------- Skeleton

#: the root's pose components (eq. 7.25): translation in polar form, rotation, scale
ROOT_COMPONENTS = ("phi", "r", "theta", "s")


@dataclass(frozen=True, eq=False)
class Joint:
    """A joint between ``parent`` and ``child``.

    ``pivot`` is the joint in frame-1 world pixel coordinates; ``pivot_parent`` and
    ``pivot_child`` are the two estimates it was made from ("child about parent" and
    "parent about child").
    """

    parent: str
    child: str
    pivot: np.ndarray
    pivot_parent: np.ndarray | None = None
    pivot_child: np.ndarray | None = None
    quality: float = 1.0

    def __post_init__(self):
        object.__setattr__(self, "pivot", _frozen_array(self.pivot))
        pp = self.pivot if self.pivot_parent is None else self.pivot_parent
        pc = self.pivot if self.pivot_child is None else self.pivot_child
        object.__setattr__(self, "pivot_parent", _frozen_array(pp))
        object.__setattr__(self, "pivot_child", _frozen_array(pc))
        object.__setattr__(self, "quality", float(self.quality))


@dataclass(frozen=True, eq=False)
class FeatureRef:
    """A feature's reference polygon ``(vertices, 2)`` in frame-1 coordinates, and layer."""

    reference: np.ndarray
    layer: float = 0.0

    def __post_init__(self):
        object.__setattr__(self, "reference", _frozen_array(self.reference))
        object.__setattr__(self, "layer", float(self.layer))


@dataclass(frozen=True, eq=False)
class Tree:
    root: str
    joints: tuple[Joint, ...] = ()

    def __post_init__(self):
        object.__setattr__(self, "joints", tuple(self.joints))


@dataclass(frozen=True, eq=False)
class Skeleton:
    """The articulated structure: a forest of trees, one per subject.

    Every feature of ``features`` belongs to exactly one tree (a rigid, unjointed feature
    is a tree of its own with no joints).  "Frame 1" is ``frame1``, the first frame of
    the Tracks the analysis ran on; pivots and references are world pixels there.
    """

    trees: tuple[Tree, ...]
    features: Mapping[str, FeatureRef]
    frame1: int = 1
    image_size: tuple[int, int] = (0, 0)

    def __post_init__(self):
        object.__setattr__(self, "trees", tuple(self.trees))
        object.__setattr__(self, "features", dict(self.features))
        object.__setattr__(self, "frame1", int(self.frame1))
        object.__setattr__(self, "image_size",
                           (int(self.image_size[0]), int(self.image_size[1])))

    def graph(self) -> nx.DiGraph:
        """The forest as a networkx DiGraph parent -> child, joints on the edges."""
        g = nx.DiGraph()
        for tree in self.trees:
            g.add_node(tree.root, root=True)
            for j in tree.joints:
                g.add_edge(j.parent, j.child, joint=j)
        for name in self.features:
            g.add_node(name)
        return g

    def preorder(self, tree: Tree) -> list[str]:
        """Features of ``tree`` in pre-order, children visited by name (docs/thesis.md item 11)."""
        children: dict[str, list[str]] = {}
        for j in tree.joints:
            children.setdefault(j.parent, []).append(j.child)
        order, stack = [], [tree.root]
        while stack:
            f = stack.pop()
            order.append(f)
            stack.extend(sorted(children.get(f, []), reverse=True))
        return order

    def joint_of(self, child: str) -> Joint | None:
        for tree in self.trees:
            for j in tree.joints:
                if j.child == child:
                    return j
        return None

    def path_to_root(self, feature: str) -> list[str]:
        """``feature`` and its ancestors up to the root, nearest first."""
        path = [feature]
        while (j := self.joint_of(path[-1])) is not None:
            path.append(j.parent)
        return path

    def pose_labels(self) -> list[str]:
        """Column labels of this skeleton's pose vector (eq. 7.25), every tree in
        order: ``<root>.phi``, ``<root>.r``, ``<root>.theta``, ``<root>.s``, then
        ``<feature>.theta`` per non-root feature in :meth:`preorder`."""
        labels: list[str] = []
        for tree in self.trees:
            order = self.preorder(tree)
            labels += [f"{tree.root}.{c}" for c in ROOT_COMPONENTS]
            labels += [f"{f}.theta" for f in order[1:]]
        return labels

    def content_hash(self) -> str:
        return hash_values(
            "Skeleton", self.frame1, list(self.image_size),
            [(t.root, [(j.parent, j.child, j.pivot, j.pivot_parent, j.pivot_child,
                        j.quality) for j in t.joints]) for t in self.trees],
            [(k, v.reference, v.layer) for k, v in self.features.items()])


# ----------------------------------------------------------------------------- Poses


@dataclass(frozen=True, eq=False)
class Poses:
    """Pose vectors (eq. 7.25), one row per output frame.

    ``values`` is ``(frames, dims)``; ``labels`` names every column (``torso.phi``,
    ``torso.r``, ``torso.theta``, ``torso.s``, ``thigh_l.theta``, ...), trees one after
    another in the skeleton's order.  ``frames`` are the output frame numbers and
    ``times`` the source times (equal to ``frames`` until re-timed, then floats).
    ``layers`` optionally carries each feature's per-frame layer from the tracks it was
    fitted to.  ``annotations`` is JSON-able metadata edits record for plots and tests
    (e.g. anticipation windows and landmarks).
    """

    values: np.ndarray
    labels: tuple[str, ...]
    skeleton: Skeleton
    frames: np.ndarray
    times: np.ndarray | None = None
    layers: Mapping[str, np.ndarray] | None = None
    annotations: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        vals = _frozen_array(self.values)
        if vals.ndim != 2 or vals.shape[1] != len(self.labels):
            raise ValueError(f"Poses: values shape {vals.shape} does not match "
                             f"{len(self.labels)} labels")
        frames = _frozen_array(self.frames, np.int64)
        if len(frames) != vals.shape[0]:
            raise ValueError("Poses: one frame number per row is required")
        times = frames.astype(np.float64) if self.times is None else self.times
        object.__setattr__(self, "values", vals)
        object.__setattr__(self, "labels", tuple(self.labels))
        object.__setattr__(self, "frames", frames)
        object.__setattr__(self, "times", _frozen_array(times))
        if self.layers is not None:
            object.__setattr__(self, "layers",
                               {k: _frozen_array(v) for k, v in self.layers.items()})
        object.__setattr__(self, "annotations", dict(self.annotations))

    @property
    def retimed(self) -> bool:
        return not np.array_equal(self.times, self.frames.astype(np.float64))

    def column(self, label: str) -> np.ndarray:
        return self.values[:, self.labels.index(label)]

    def replace(self, **changes) -> "Poses":
        kw = dict(values=self.values, labels=self.labels, skeleton=self.skeleton,
                  frames=self.frames, times=self.times, layers=self.layers,
                  annotations=self.annotations)
        kw.update(changes)
        return Poses(**kw)

    def content_hash(self) -> str:
        return hash_values("Poses", self.values, list(self.labels), self.skeleton,
                           self.frames, self.times,
                           sorted((self.layers or {}).items()), self.annotations)


# ----------------------------------------------------------------------------- TimeMap


@dataclass(frozen=True, eq=False)
class TimeMap:
    """The thesis's T(t): output frame numbers -> source times (floats)."""

    frames: np.ndarray
    times: np.ndarray
    annotations: Mapping[str, Any] = field(default_factory=dict)

    def __post_init__(self):
        object.__setattr__(self, "frames", _frozen_array(self.frames, np.int64))
        object.__setattr__(self, "times", _frozen_array(self.times))
        if self.frames.shape != self.times.shape:
            raise ValueError("TimeMap: frames and times differ in length")
        object.__setattr__(self, "annotations", dict(self.annotations))

    def content_hash(self) -> str:
        return hash_values("TimeMap", self.frames, self.times, self.annotations)


# ----------------------------------------------------------------------------- images

#: pixel type names used in channel declarations, and their numpy dtypes
PIXEL_TYPES = {"half": np.float16, "float": np.float32, "uint": np.uint32}


def pixel_type_of(dtype) -> str:
    dt = np.dtype(dtype)
    for name, t in PIXEL_TYPES.items():
        if dt == np.dtype(t):
            return name
    raise ValueError(f"unsupported pixel dtype {dt}")


def window_union(a, b) -> tuple[int, int, int, int]:
    """The smallest window ``(x, y, width, height)`` holding windows ``a`` and ``b``."""
    x0, y0 = min(a[0], b[0]), min(a[1], b[1])
    x1, y1 = max(a[0] + a[2], b[0] + b[2]), max(a[1] + a[3], b[1] + b[3])
    return (int(x0), int(y0), int(x1 - x0), int(y1 - y0))


def crop_or_pad(arr: np.ndarray, data, window) -> np.ndarray:
    """``arr`` (pixels of window ``data``, (h, w, ...)) placed into ``window``: pixels
    outside ``window`` are cropped, pixels of ``window`` without data are 0.  Windows
    are ``(x, y, width, height)`` in the same (EXR) pixel coordinates."""
    dx, dy, dw, dh = (int(v) for v in data)
    fx, fy, fw, fh = (int(v) for v in window)
    if (dx, dy, dw, dh) == (fx, fy, fw, fh):
        return arr
    out = np.zeros((fh, fw) + arr.shape[2:], arr.dtype)
    x0, x1 = max(dx, fx), min(dx + dw, fx + fw)
    y0, y1 = max(dy, fy), min(dy + dh, fy + fh)
    if x0 < x1 and y0 < y1:
        out[y0 - fy:y1 - fy, x0 - fx:x1 - fx] = arr[y0 - dy:y1 - dy, x0 - dx:x1 - dx]
    return out


@dataclass(frozen=True, eq=False)
class Image:
    """One still: ``pixels`` is an ordered mapping channel name -> (height, width) array
    (native dtype); ``metadata`` holds header attributes.

    ``data_window`` ``(x, y, width, height)``, in the EXR pixel coordinates of the
    display window (``metadata["displayWindow"]`` / the sequence's), says where the
    pixels lie when they are not exactly the display window: overscan (a data window
    reaching past the display window, e.g. a stabilised frame) or a smaller data window.
    None (the usual case) means the pixels are the display window.
    """

    pixels: Mapping[str, np.ndarray]
    metadata: Mapping[str, Any] = field(default_factory=dict)
    data_window: tuple[int, int, int, int] | None = None

    def __post_init__(self):
        object.__setattr__(self, "pixels", dict(self.pixels))
        object.__setattr__(self, "metadata", dict(self.metadata))
        if self.data_window is not None:
            dw = tuple(int(v) for v in self.data_window)
            if len(dw) != 4 or dw[2] <= 0 or dw[3] <= 0:
                raise ValueError(f"Image: bad data window {self.data_window!r}")
            for name, a in self.pixels.items():
                if np.shape(a)[:2] != (dw[3], dw[2]):
                    raise ValueError(f"Image: channel {name!r} is {np.shape(a)}, not the "
                                     f"data window's {dw[3]}x{dw[2]}")
            object.__setattr__(self, "data_window", dw)

    def in_window(self, window) -> "Image":
        """This image's pixels placed into ``window`` (typically the display window):
        cropped outside it, 0 where it has no data; the result has no data window."""
        if self.data_window is None:
            return self
        px = {}
        for name, a in self.pixels.items():
            out = np.ascontiguousarray(crop_or_pad(np.asarray(a), self.data_window, window))
            out.setflags(write=False)
            px[name] = out
        return Image(px, self.metadata)

    @property
    def channels(self) -> list[str]:
        return list(self.pixels)

    @property
    def shape(self) -> tuple[int, int]:
        first = next(iter(self.pixels.values()))
        return first.shape

    def stack(self, names=None, dtype=np.float32) -> np.ndarray:
        """``(height, width, len(names))`` array of the named channels."""
        names = self.channels if names is None else list(names)
        return np.stack([np.asarray(self.pixels[n], dtype=dtype) for n in names], axis=-1)

    def rgba(self) -> np.ndarray:
        """Float32 RGBA (missing alpha is 1, missing colour 0; a one-channel Y is grey)."""
        h, w = self.shape
        out = np.zeros((h, w, 4), np.float32)
        names = self.channels
        if "R" in self.pixels or not ("Y" in self.pixels):
            for i, c in enumerate("RGB"):
                if c in self.pixels:
                    out[..., i] = self.pixels[c]
        else:
            out[..., :3] = np.asarray(self.pixels["Y"], np.float32)[..., None]
        out[..., 3] = np.asarray(self.pixels["A"], np.float32) if "A" in names else 1.0
        return out

    def content_hash(self) -> str:
        # the data window joins the hash only when set: display-window images keep
        # the hashes they had before images carried one
        extra = [list(self.data_window)] if self.data_window is not None else []
        return hash_values("Image", list(self.pixels.items()), self.metadata, *extra)


class Frames:
    """A lazy image sequence.

    ``frame(n)`` computes or reads frame ``n`` only and returns an :class:`Image`.  The
    sequence knows its frame numbers, display window ``(x, y, width, height)``, channel
    names with their pixel types (``half``, ``float``, ``uint``) and the plate's
    metadata (header attributes, frames per second, pixel aspect, timecode...).
    ``identity`` is the hash of whatever produced it (set by the evaluator); a frame's
    hash is ``frame_hash(n)``.  A small LRU keeps recent frames so a node that reads
    one source frame for several features reads it once.
    """

    def __init__(self, frame_numbers, channels, display_window, compute_frame: Callable,
                 metadata: Mapping[str, Any] | None = None, identity: str = "",
                 varies: bool = True, cache_frames: int = 4):
        self.frame_numbers = tuple(int(n) for n in frame_numbers)
        self.channels = tuple((str(n), str(t)) for n, t in channels)
        for _, t in self.channels:
            if t not in PIXEL_TYPES:
                raise ValueError(f"unknown pixel type {t!r}")
        self.display_window = tuple(int(v) for v in display_window)
        self.metadata = dict(metadata or {})
        self._compute = compute_frame
        self.identity = identity
        self.varies = varies
        self._lru: OrderedDict[int, Image] = OrderedDict()
        self._lru_size = int(cache_frames)
        self._lock = Lock()
        # frame -> hash of what that frame uses, from the producing node's
        # frame_signature (set by the evaluator); None: every frame follows identity
        self.frame_key: Callable[[int], str | None] | None = None
        self._frame_hashes: dict[int, str] = {}

    @property
    def width(self) -> int:
        return self.display_window[2]

    @property
    def height(self) -> int:
        return self.display_window[3]

    @property
    def channel_names(self) -> list[str]:
        return [n for n, _ in self.channels]

    @property
    def pixel_aspect(self) -> float:
        return float(self.metadata.get("PixelAspectRatio", 1.0))

    def __len__(self):
        return len(self.frame_numbers)

    def __contains__(self, n) -> bool:
        return int(n) in self._frame_set

    @cached_property
    def _frame_set(self) -> frozenset:
        return frozenset(self.frame_numbers)

    def frame(self, n: int, overscan: bool = False) -> Image:
        """Frame ``n`` in the display window; with ``overscan`` as computed, its pixels
        in its own data window (``Image.data_window``), which may reach past the display
        window (a stabilised frame) or be smaller.  Nodes that do not handle overscan
        simply ask for the display window."""
        img = self._frame(n)
        if overscan or img.data_window is None:
            return img
        return img.in_window(self.display_window)

    def _frame(self, n: int) -> Image:
        n = int(n)
        if n not in self._frame_set:
            from ..errors import NodegraphError
            from .framelist import format_frame_list
            raise NodegraphError(f"frame {n} is not in the sequence (frames "
                                 f"{format_frame_list(self.frame_numbers) or 'none'})")
        with self._lock:
            img = self._lru.get(n)
            if img is not None:
                self._lru.move_to_end(n)
                return img
        img = self._compute(n)
        if self._lru_size > 0:
            with self._lock:
                self._lru[n] = img
                while len(self._lru) > self._lru_size:
                    self._lru.popitem(last=False)
        return img

    def frame_hash(self, n: int) -> str:
        """The identity of frame ``n``: what it uses, when the node that made it says
        (``frame_key``), else the whole sequence's identity and the frame number."""
        n = int(n)
        h = self._frame_hashes.get(n)
        if h is not None:
            return h
        if self.frame_key is not None:
            h = self.frame_key(n)
            if h is not None:
                self._frame_hashes[n] = h
                return h
        return hash_values(self.identity, n if self.varies else 0)

    def content_hash(self) -> str:
        return self.identity or hash_values("Frames", self.frame_numbers, self.channels,
                                            self.display_window)

    def derive(self, compute_frame: Callable, **changes) -> "Frames":
        """A new sequence like this one with another per-frame function."""
        kw = dict(frame_numbers=self.frame_numbers, channels=self.channels,
                  display_window=self.display_window, metadata=self.metadata,
                  varies=self.varies)
        kw.update(changes)
        return Frames(compute_frame=compute_frame, **kw)

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_lru"] = OrderedDict()
        del state["_lock"]
        if self.frame_key is not None:
            # the key holds the evaluator: a copy carries the hashes it gives instead
            state["_frame_hashes"] = {n: self.frame_hash(n) for n in self.frame_numbers}
            state["frame_key"] = None
        return state

    def __setstate__(self, state):
        self.__dict__.update(state)
        self._lock = Lock()

    def __repr__(self):
        fr = self.frame_numbers
        span = f"{fr[0]}-{fr[-1]}" if fr else "empty"
        return (f"Frames({span}, {self.width}x{self.height}, "
                f"channels={self.channel_names})")


# ----------------------------------------------------------------------------- Camera

#: camera motion models, from fewest to most degrees of freedom
CAMERA_MODELS = ("translation", "similarity", "affine", "homography")


@dataclass(frozen=True, eq=False)
class Camera:
    """The camera's image motion: per frame a 3x3 homography from the plate's pixels at
    that frame to the reference (stabilised) space.

    ``homographies`` is ``(frames, 3, 3)`` float64 acting on continuous pixel
    coordinates (as everywhere: pixel (i, j) covers [i, i+1) x [j, j+1)) as column
    vectors, ``x_ref ~ H @ [x, y, 1]``; the reference frame's is the identity; a frame
    that could not be registered is all NaN.  ``image_size`` is the plate's display
    window ``(width, height)``; ``model`` one of :data:`CAMERA_MODELS`.
    """

    frames: np.ndarray
    reference: int
    model: str
    image_size: tuple[int, int]
    homographies: np.ndarray

    def __post_init__(self):
        frames = _frozen_array(self.frames, np.int64)
        H = _frozen_array(self.homographies)
        if H.shape != (len(frames), 3, 3):
            raise ValueError(f"Camera: homographies have shape {H.shape}, "
                             f"expected ({len(frames)}, 3, 3)")
        if self.model not in CAMERA_MODELS:
            raise ValueError(f"Camera: unknown model {self.model!r}")
        object.__setattr__(self, "frames", frames)
        object.__setattr__(self, "homographies", H)
        object.__setattr__(self, "reference", int(self.reference))
        object.__setattr__(self, "image_size", (int(self.image_size[0]), int(self.image_size[1])))

    def index_of(self, frame: int) -> int:
        return _frame_index(self.frames, frame)

    def registered(self) -> np.ndarray:
        """(frames,) bool: the frame has a homography (is not null)."""
        return np.isfinite(self.homographies).all(axis=(1, 2))

    def matrix(self, frame: int) -> np.ndarray | None:
        """The 3x3 plate -> reference matrix of ``frame``, or None if not registered."""
        H = self.homographies[self.index_of(frame)]
        return None if not np.isfinite(H).all() else H

    def content_hash(self) -> str:
        return hash_values("Camera", self.frames, self.reference, self.model,
                           list(self.image_size), self.homographies)


#: every port type by name, as used in node declarations and error messages
PORT_TYPES = {t.__name__: t for t in (Tracks, Pivots, Skeleton, Poses, TimeMap, Frames, Image,
                                      Camera)}
