"""The disk cache's entry format: data only, never code.

A cache folder may be shared (a farm's storage, a colleague's project), so reading an
entry must never run code, whoever wrote it.  An entry is::

    b"NGCACHE2"  sha256(rest) (32 bytes)  rest = u64 header length, header, array data

``header`` is UTF-8 JSON: the format name, the layout version (the port types' field
names, :func:`types_layout`), the node hash the entry belongs to, the value as a JSON
tree whose arrays are references into the array table, and that table: per array its
dtype (one of a fixed set of plain little-endian bool, integer, float, complex and
string types), shape and place in the array data, read with ``numpy.frombuffer`` (the
``.npy`` idea without its Python-literal header, as ``allow_pickle=False`` reads it:
no object arrays).  Reading parses JSON, views bytes as plain arrays and calls the
constructors of the value classes of :mod:`nodegraph.graph.types` (the port types and
the records they hold) with those fields; nothing else.  The checksum only detects
corruption: it is not a signature, and it need not be, since no content can do more
than be wrong data.

What can be stored (anything else is a programming error, :class:`CacheCodecError`):
``None``, bools, ints, floats (NaN and infinities included), strings; numpy arrays and
scalars of bool, integer, float, complex or string dtype; lists, tuples and dicts
(any keys of these kinds) of those; and any dataclass defined in
:mod:`nodegraph.graph.types`, field by field, so a field or type added there is
stored with no change here.
"""

from __future__ import annotations

import dataclasses
import hashlib
import json
import math
import re
import struct
from typing import Any

import numpy as np

from . import types as _types
from .types import hash_values

MAGIC = b"NGCACHE2"
FORMAT = "nodegraph-cache"
#: bump when the entry layout itself (not a port type) changes
LAYOUT_VERSION = 1
#: numpy dtype kinds an entry may hold: bool, ints, uints, floats, complex, str, bytes
ARRAY_KINDS = frozenset("biufcUS")


class CacheCodecError(TypeError):
    """A value the cache cannot store as data (a programming error in a node)."""


class CacheFormatError(ValueError):
    """An entry that is not a well-formed data-only entry (foreign, old or tampered)."""


def value_classes() -> dict[str, type]:
    """The dataclasses of :mod:`nodegraph.graph.types` by name: the only classes an
    entry may name, and so the only constructors reading one can call."""
    if not _CLASSES:
        _CLASSES.update({name: cls for name, cls in vars(_types).items()
                         if isinstance(cls, type) and dataclasses.is_dataclass(cls)
                         and cls.__module__ == _types.__name__})
    return _CLASSES


_CLASSES: dict[str, type] = {}


_LAYOUT: list = []


def types_layout() -> str:
    """A digest of every value class's field names and the entry layout version: code
    whose Tracks, Poses... gained or lost a field reads no entry other code wrote."""
    if not _LAYOUT:
        _LAYOUT.append(hash_values(LAYOUT_VERSION, sorted(
            (name, [f.name for f in dataclasses.fields(cls)])
            for name, cls in value_classes().items())))
    return _LAYOUT[0]


# ---------------------------------------------------------------------------- encode


_FIELDS: dict[type, tuple[str, ...]] = {}


def _field_names(cls: type) -> tuple[str, ...]:
    names = _FIELDS.get(cls)
    if names is None:
        names = _FIELDS[cls] = tuple(f.name for f in dataclasses.fields(cls))
    return names


class _Encoder:
    def __init__(self):
        self.arrays: list[np.ndarray] = []
        self.classes = value_classes()

    def array(self, a: np.ndarray) -> int:
        if a.dtype.kind not in ARRAY_KINDS or a.dtype.fields is not None:
            raise CacheCodecError(f"a numpy array of dtype {a.dtype} cannot be cached "
                                  "(plain bool, number or string dtypes only)")
        self.arrays.append(a)
        return len(self.arrays) - 1

    def encode(self, v: Any, where: str) -> Any:
        if v is None or isinstance(v, (bool, str)):
            return v
        if isinstance(v, int) and not isinstance(v, np.integer):
            return v
        if isinstance(v, float) and not isinstance(v, np.floating):
            return v if np.isfinite(v) else {"$f": repr(v)}
        if isinstance(v, np.ndarray):
            return {"$a": self.array(v)}
        if isinstance(v, np.generic):
            return {"$s": self.array(np.asarray(v))}
        if isinstance(v, list):
            return [self.encode(x, f"{where}[{i}]") for i, x in enumerate(v)]
        if isinstance(v, tuple):
            return {"$t": [self.encode(x, f"{where}[{i}]") for i, x in enumerate(v)]}
        if isinstance(v, dict):
            return {"$d": [[self.encode(k, f"{where} key"), self.encode(x, f"{where}[{k!r}]")]
                           for k, x in v.items()]}
        cls = type(v)
        if dataclasses.is_dataclass(v) and self.classes.get(cls.__name__) is cls:
            return {"$o": cls.__name__,
                    "f": {f: self.encode(getattr(v, f), f"{where}.{f}")
                          for f in _field_names(cls)}}
        raise CacheCodecError(
            f"{where}: a {cls.__module__}.{cls.__qualname__} cannot be cached: cached "
            "values are port types (nodegraph.graph.types), numpy arrays, numbers, "
            "strings, None, and lists, tuples and dicts of these")


_ALIGN = 64
_DTYPE = re.compile(r"\|b1|\|[iu]1|<[iu][248]|<f[248]|<c(8|16)|<U\d{1,6}|\|S\d{1,6}")


def _pad(n: int) -> int:
    return -n % _ALIGN


def encode_entry(key: str, value: Any, what: str = "value") -> bytes:
    """The bytes of the cache entry holding ``value`` for node hash ``key``."""
    enc = _Encoder()
    tree = enc.encode(value, what)
    table, chunks, offset = [], [], 0
    for a in enc.arrays:
        if not a.flags.c_contiguous:       # (ascontiguousarray would make 0-d 1-d)
            a = a.copy(order="C")
        if a.dtype.byteorder == ">":
            a = a.astype(a.dtype.newbyteorder("<"))
        data = a.tobytes()
        table.append([a.dtype.str, list(a.shape), offset, len(data)])
        chunks += [data, bytes(_pad(len(data)))]
        offset += len(data) + _pad(len(data))
    header = json.dumps({"format": FORMAT, "layout": types_layout(), "key": key,
                         "arrays": table, "value": tree},
                        separators=(",", ":"), allow_nan=False).encode("utf-8")
    header += b" " * _pad(48 + len(header))    # array data starts aligned
    rest = b"".join([struct.pack("<Q", len(header)), header, *chunks])
    return MAGIC + hashlib.sha256(rest).digest() + rest


# ---------------------------------------------------------------------------- decode


def check_entry(blob: bytes) -> bool:
    """Whether ``blob`` starts with this format's magic and its checksum holds."""
    return blob[:8] == MAGIC and hashlib.sha256(memoryview(blob)[40:]).digest() == blob[8:40]


_DTYPES: dict[str, np.dtype] = {}


def _dtype(name) -> np.dtype | None:
    """The numpy dtype an array record names, if it is one of the allowed ones."""
    dt = _DTYPES.get(name) if isinstance(name, str) else None
    if dt is None and isinstance(name, str) and _DTYPE.fullmatch(name):
        dt = _DTYPES[name] = np.dtype(name)
    return dt


def _natural(v) -> bool:
    return type(v) is int and v >= 0


def _array(buf: bytearray, start: int, spec) -> np.ndarray:
    dtype = _dtype(spec[0]) if type(spec) is list and len(spec) == 4 else None
    if dtype is None or type(spec[1]) is not list or not all(map(_natural, spec[1])) \
            or not _natural(spec[2]) or not _natural(spec[3]):
        raise CacheFormatError(f"bad array record {spec!r:.80}")
    shape, offset, nbytes = tuple(spec[1]), spec[2], spec[3]
    if nbytes != math.prod(shape) * dtype.itemsize \
            or start + offset + nbytes > len(buf):
        raise CacheFormatError("array record outside the entry")
    count = nbytes // dtype.itemsize if dtype.itemsize else 0
    return np.frombuffer(buf, dtype, count, start + offset).reshape(shape)


def decode_entry(blob: bytes, key: str) -> Any:
    """The value of a checksummed entry (see :func:`check_entry`) for node hash ``key``.

    Raises :class:`CacheFormatError` for anything that is not a well-formed entry of
    this code's layout written for ``key``.  Arrays are writable views of one copy of
    ``blob``."""
    try:
        (n,) = struct.unpack_from("<Q", blob, 40)
        header = json.loads(bytes(blob[48:48 + n]).decode("utf-8"))
    except (struct.error, UnicodeDecodeError, ValueError) as e:
        raise CacheFormatError(f"unreadable header ({e})") from None
    if not isinstance(header, dict) or header.get("format") != FORMAT:
        raise CacheFormatError("not a nodegraph cache entry")
    if header.get("layout") != types_layout():
        raise CacheFormatError("written by code with other port type fields")
    if header.get("key") != key:
        raise CacheFormatError("written for another node hash")
    table = header.get("arrays")
    if not isinstance(table, list):
        raise CacheFormatError("bad array table")
    buf = blob if isinstance(blob, bytearray) else bytearray(blob)
    arrays = [_array(buf, 48 + n, spec) for spec in table]
    try:
        return _Decoder(arrays).decode(header.get("value"))
    except CacheFormatError:
        raise
    except Exception as e:   # malformed fields make a value class's __init__ fail
        raise CacheFormatError(f"bad value ({type(e).__name__}: {e})") from None


class _Decoder:
    def __init__(self, arrays: list[np.ndarray]):
        self.arrays = arrays
        self.classes = value_classes()

    def index(self, i: Any) -> int:
        if type(i) is not int or not 0 <= i < len(self.arrays):
            raise CacheFormatError("bad array reference")
        return i

    def decode(self, t: Any) -> Any:
        if t is None or isinstance(t, (bool, int, float, str)):
            return t
        if isinstance(t, list):
            return [self.decode(x) for x in t]
        if not isinstance(t, dict) or len(t) not in (1, 2):
            raise CacheFormatError("bad value node")
        if "$a" in t:
            return self.arrays[self.index(t["$a"])]
        if "$s" in t:
            return self.arrays[self.index(t["$s"])][()]
        if "$f" in t:
            if t["$f"] not in ("nan", "inf", "-inf"):
                raise CacheFormatError("bad float")
            return float(t["$f"])
        if "$t" in t:
            return tuple(self.decode(x) for x in t["$t"])
        if "$d" in t:
            out = {}
            for k, v in t["$d"]:
                k = self.decode(k)
                out[k] = self.decode(v)
            return out
        if "$o" in t:
            cls = self.classes.get(t["$o"])
            if cls is None:
                raise CacheFormatError(f"unknown value class {t['$o']!r}")
            given = t.get("f")
            if not isinstance(given, dict) or set(given) != set(_field_names(cls)):
                raise CacheFormatError(f"{t['$o']}: fields differ from this code's")
            return cls(**{k: self.decode(v) for k, v in given.items()})
        raise CacheFormatError("bad value node")
