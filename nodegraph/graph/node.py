"""The node contract: typed inputs, outputs and params, and the registry.

A node class declares, as class attributes, what it takes and gives::

    class EstimatePivots(Node):
        '''Estimate the static pivot of every overlapping ordered feature pair (7.2).'''
        version = 1
        inputs = (Input("tracks", Tracks, "tracked polygons of the subject's parts"),)
        outputs = (Output("pivots", Pivots, "pivot and quality terms per ordered pair"),)
        params = (Param("method", "str", "motion_field", "pivot algorithm",
                        choices=METHODS),
                  Param("interval", "int", 25, "frames between samples", min=2))

        def compute(self, ctx, tracks):
            return {"pivots": estimate_all_pivots(tracks, **ctx.params)}

``compute`` receives its inputs as keyword arguments (an optional input that is not
connected arrives as ``None``) and returns a dict of output name -> value; ``ctx``
carries the params and the services of the evaluator (path resolution, progress,
warnings).  A node computes its outputs from its inputs and params only.  Its
``version`` must be bumped whenever its results change, so caches invalidate.

Sinks declare no outputs.  A sink that writes one file per frame subclasses
:class:`FrameSink` and implements ``frames_to_write`` and ``write_frame`` so frames can
be farmed out; other sinks implement ``compute`` and return ``{}``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Any, Callable, ClassVar

from ..errors import ParamError
from .types import PORT_TYPES

#: param kinds and the Python types their values must have
PARAM_KINDS = {
    "int": (int,),
    "float": (int, float),
    "str": (str,),
    "bool": (bool,),
    "path": (str,),       # a file path; relative paths resolve against the graph folder
    "frames": (str,),     # a frame list as compositors write it: "1001-1100", "1-100x5"
    "json": (list, dict, str, int, float, bool),   # structured value (keys, holds, ...)
}


@dataclass(frozen=True)
class Input:
    name: str
    type: type
    doc: str
    optional: bool = False

    @property
    def type_name(self) -> str:
        return self.type.__name__


@dataclass(frozen=True)
class Output:
    name: str
    type: type
    doc: str

    @property
    def type_name(self) -> str:
        return self.type.__name__


_MISSING = object()


@dataclass(frozen=True)
class Param:
    """A node parameter.

    ``kind`` is one of :data:`PARAM_KINDS`.  ``default`` of ``None`` with
    ``required=False`` means "unset" (the node decides); ``required=True`` means the
    user must give it.  ``min``/``max`` bound numbers, ``choices`` bound strings.
    ``nullable`` allows an explicit ``null`` in the file.
    """

    name: str
    kind: str
    default: Any
    doc: str
    min: float | None = None
    max: float | None = None
    choices: tuple | None = None
    required: bool = False
    nullable: bool = False
    validate: Callable[[Any], None] | None = None   # raises ValueError with a reason
    #: a path param of a node that is not a sink names an input: it must exist when
    #: the graph is validated or run; False for a file the node itself may create
    must_exist: bool = True

    def __post_init__(self):
        if self.kind not in PARAM_KINDS:
            raise TypeError(f"param {self.name}: unknown kind {self.kind!r}")
        if self.choices is not None:
            object.__setattr__(self, "choices", tuple(self.choices))

    def check(self, value: Any, where: str) -> Any:
        """Return the value, normalised; raise ParamError naming ``where`` otherwise."""
        if value is None:
            if self.nullable or (self.default is None and not self.required):
                return None
            raise ParamError(f"{where}: param '{self.name}' must not be null")
        types = PARAM_KINDS[self.kind]
        if self.kind != "bool" and isinstance(value, bool) and bool not in types:
            raise ParamError(f"{where}: param '{self.name}' must be {self.kind}, "
                             f"got {value!r}")
        if self.kind == "int" and isinstance(value, float) and value.is_integer():
            value = int(value)
        if not isinstance(value, types):
            raise ParamError(f"{where}: param '{self.name}' must be {self.kind}, "
                             f"got {type(value).__name__} {value!r}")
        if self.kind == "float":
            value = float(value)
            if not math.isfinite(value):
                raise ParamError(f"{where}: param '{self.name}' must be finite, "
                                 f"got {value!r}")
        if self.min is not None and isinstance(value, (int, float)) and value < self.min:
            raise ParamError(f"{where}: param '{self.name}' = {value!r} is below its "
                             f"minimum {self.min!r}")
        if self.max is not None and isinstance(value, (int, float)) and value > self.max:
            raise ParamError(f"{where}: param '{self.name}' = {value!r} is above its "
                             f"maximum {self.max!r}")
        if self.choices is not None and value not in self.choices:
            raise ParamError(f"{where}: param '{self.name}' = {value!r} is not one of "
                             f"{', '.join(map(repr, self.choices))}")
        if self.kind == "frames":
            from .framelist import parse_frame_list
            try:
                parse_frame_list(value)
            except ValueError as e:
                raise ParamError(f"{where}: param '{self.name}': {e}") from None
        if self.validate is not None:
            try:
                self.validate(value)
            except ValueError as e:
                raise ParamError(f"{where}: param '{self.name}': {e}") from None
        return value

    def describe(self) -> str:
        bits = [self.kind]
        if self.choices:
            bits.append("one of " + "|".join(map(str, self.choices)))
        if self.min is not None or self.max is not None:
            lo = "" if self.min is None else f"{self.min}"
            hi = "" if self.max is None else f"{self.max}"
            bits.append(f"range [{lo}, {hi}]")
        bits.append("required" if self.required else f"default {self.default!r}")
        return ", ".join(bits)


REGISTRY: dict[str, type["Node"]] = {}


class Node:
    """Base class of every node type; subclasses register themselves by class name."""

    type_name: ClassVar[str] = ""
    version: ClassVar[int] = 1
    inputs: ClassVar[tuple[Input, ...]] = ()
    outputs: ClassVar[tuple[Output, ...]] = ()
    params: ClassVar[tuple[Param, ...]] = ()

    def __init_subclass__(cls, register: bool = True, **kw):
        super().__init_subclass__(**kw)
        if not register:
            return
        cls.type_name = cls.__dict__.get("type_name") or cls.__name__
        for decl in (*cls.inputs, *cls.outputs):
            if decl.type.__name__ not in PORT_TYPES:
                raise TypeError(f"{cls.type_name}.{decl.name}: {decl.type} is not a port type")
        names = [p.name for p in cls.params]
        if len(set(names)) != len(names):
            raise TypeError(f"{cls.type_name}: duplicate param names")
        REGISTRY[cls.type_name] = cls

    # -- declarations -------------------------------------------------------------
    @classmethod
    def input(cls, name: str) -> Input | None:
        return next((i for i in cls.inputs if i.name == name), None)

    @classmethod
    def output(cls, name: str) -> Output | None:
        return next((o for o in cls.outputs if o.name == name), None)

    @classmethod
    def param(cls, name: str) -> Param | None:
        return next((p for p in cls.params if p.name == name), None)

    @classmethod
    def defaults(cls) -> dict[str, Any]:
        return {p.name: p.default for p in cls.params}

    @classmethod
    def is_sink(cls) -> bool:
        return not cls.outputs

    @classmethod
    def doc(cls) -> str:
        return (cls.__doc__ or "").strip()

    @classmethod
    def summary(cls) -> str:
        return " ".join(cls.doc().split("\n\n")[0].split())

    # -- behaviour ----------------------------------------------------------------
    def compute(self, ctx, **inputs) -> dict[str, Any]:  # pragma: no cover - abstract
        raise NotImplementedError(f"{self.type_name}.compute")

    def frame_signature(self, ctx, frame: int, inputs: dict) -> Any:
        """What frame ``frame`` of this node's ``Frames`` outputs uses, as a value to
        hash (arrays, numbers, strings, hashes, lists of them), or None.

        A frame's hash (the one image sinks stamp and resume by) is then this node's
        type, version and params and that value, not the hash of every input: after
        an edit that changes a few frames of an input, only those frames are written
        again.  It must cover everything the frame's pixels depend on besides params
        (``ctx.input_hash(port)`` names an input by its hash, ``frames.frame_hash(n)``
        one frame of a Frames input); None, the default, means "all of the inputs",
        as every frame of a node's output changes when any of its inputs does.
        """
        return None

    @classmethod
    def has_frame_signature(cls) -> bool:
        return cls.frame_signature is not Node.frame_signature


class FrameSink(Node, register=False):
    """A sink writing one output per frame; frames are independent tasks."""

    def frames_to_write(self, ctx, **inputs) -> list[int]:
        """The frame numbers this sink writes, before ``--frames`` selection."""
        raise NotImplementedError

    def write_frame(self, ctx, frame: int, **inputs) -> str:
        """Write one frame; return ``"written"`` or ``"skipped"`` (resume)."""
        raise NotImplementedError

    def compute(self, ctx, **inputs):
        for n in ctx.select_frames(self.frames_to_write(ctx, **inputs)):
            self.write_frame(ctx, n, **inputs)
        return {}


def frame_local_signature(node: Node, ctx, frame: int, inputs: dict) -> list:
    """A :meth:`Node.frame_signature` for nodes whose frame ``n`` uses frame ``n`` of
    each ``Frames`` input, the rows of frame ``n`` of each ``Tracks`` and ``Poses``
    input (rows matched by frame number) and every other input whole; a node class
    opts in with ``frame_signature = frame_local_signature``."""
    from .types import Frames, Poses, Tracks
    out = []
    for name in sorted(inputs):
        v = inputs[name]
        if isinstance(v, Frames):
            out.append((name, v.frame_hash(frame) if frame in v else None))
        elif isinstance(v, Tracks):
            out.append((name, _tracks_row(v, frame)))
        elif isinstance(v, Poses):
            out.append((name, poses_row(v, frame)))
        else:
            out.append((name, ctx.input_hash(name)))
    return out


def _tracks_row(tracks, frame: int) -> list:
    try:
        i = tracks.index_of(frame)
    except KeyError:
        return ["no row", list(tracks.image_size), tracks.features]
    return [list(tracks.image_size),
            [(f, tracks.polygons[f][i], tracks.layers[f][i],
              tracks.confidence[f][i] if f in tracks.confidence else None)
             for f in tracks.features]]


def poses_row(poses, frame: int) -> list:
    """Everything of ``poses`` that concerns output frame ``frame``: its row (values,
    source time, layers), the labels and the skeleton (for frame signatures)."""
    import numpy as np
    k = int(np.searchsorted(poses.frames, frame))
    if k >= len(poses.frames) or poses.frames[k] != frame:
        return ["no row", list(poses.labels), poses.skeleton.content_hash()]
    layers = sorted((f, v[k]) for f, v in (poses.layers or {}).items())
    return [poses.values[k], float(poses.times[k]), list(poses.labels), layers,
            poses.skeleton.content_hash()]
