"""OpenEXR image sequences: frame patterns, reading, writing, previews.

Patterns
    ``name.####.exr`` (one ``#`` per digit of padding), ``name.@@@@.exr`` (same, ``@``
    per digit), ``name.%04d.exr`` / ``name.%d.exr`` (printf).  :func:`frame_path` turns
    a frame number into a path (``'%0*d'``: frames wider than the padding are written in
    full, negative frames as ``-001``), :func:`find_frames` lists the frames on disk.

Reading (:func:`read_exr`)
    OpenImageIO's ``ImageInput`` opens and checks every file (format, header, windows,
    errors); the pixels are then decoded by the OpenEXR bindings, which are twice as
    fast and decode all channel types at once (measurements in
    :func:`_decode_with_openexr`), falling back to OpenImageIO reading each run of
    equal-type channels with that type.  Each channel keeps the file's own pixel type
    (half -> float16, float -> float32, uint -> uint32), so uint ids stay exact and
    half stays half.  The
    result is an :class:`~nodegraph.graph.types.Image` in the *display window*: data
    outside it is cropped, display pixels without data are 0 (with ``data_window=True``
    the data window's pixels as stored instead, overscan kept).  Channels keep their
    names and come in the order OpenImageIO presents them (R, G, B, A first, then the
    others as stored).  Luminance-chroma files are returned as OpenImageIO presents
    them: a luminance-only file is a single ``Y`` channel; ``Y, RY, BY`` files come as
    stored (subsampled chroma is refused by OpenImageIO with an error).  Tiled and
    mipmapped files: the top (full-resolution) level of the first part.

Metadata (:func:`metadata_from_spec`)
    The header's attributes as JSON-able Python values, under OpenImageIO's names
    (``PixelAspectRatio``, ``compression``, ``ImageDescription``, ...), except:
    ``framesPerSecond`` is ``[numerator, denominator]`` (exact), ``timeCode`` is the
    SMPTE string ``"HH:MM:SS:FF"`` (``;`` before the frames when drop-frame; the
    timecode's other flags and user data are not carried), and
    ``displayWindow`` is ``[x, y, width, height]``.  Vectors, boxes and matrices are
    flat lists of numbers.  Attributes describing the file layout rather than the
    picture (``oiio:*``, ``openexr:*``, tiling, mip, thumbnail) and ones that cannot
    be represented (undecodable names, non-finite numbers, opaque types) are left out.

Writing (:func:`write_exr`)
    Atomic (hidden temporary file, fsync, rename).  Data window = display window,
    except for an image that carries overscan (``Image.data_window``): then its data
    window grown to cover the display window.
    Per-channel pixel types are preserved exactly.  Files without uint channels are
    written with OpenImageIO (one buffer; mixed half/float goes through float32, which
    is exact for half values); files with a uint channel are written with the OpenEXR
    bindings, because OpenImageIO's Python ``write_image`` takes one buffer type and
    converts integers as normalised values, which would destroy ids.  Measured on a
    1920x1080 RGBA half zip frame, 2 cores: wall time OpenImageIO 167 ms, bindings
    212 ms on a quiet machine (OpenImageIO compresses on its thread pool, the bindings
    on one thread); CPU time OpenImageIO 204 ms, bindings 157 ms on a loaded one.  So
    OpenImageIO is the faster choice for one process, the bindings would be for one
    process per core; we keep OpenImageIO where it is exact.  Scalar double attributes are written as float (neither binding writes
    scalar doubles), and OpenImageIO adds a ``DateTime`` attribute when absent.

Previews (:func:`write_preview`)
    PNG/JPEG, 8 bit, through OpenImageIO's colour conversion from linear Rec.709
    ("linear") to the sRGB encoding ("sRGB"), never a raw clip of linear values; alpha
    is kept for PNG.  In this wheel's built-in OCIO config "linear" resolves to
    "Linear Rec.709 (sRGB)" and "sRGB" to "sRGB Encoded Rec.709 (sRGB)"; note that
    "scene_linear" is a role resolving to ACEScg, the wrong primaries for a plate.

Errors are :class:`~nodegraph.errors.ImageIOError` naming the path and the frame, on
one line keeping the most telling of the libraries' words; what OpenEXR prints by itself
is kept off the terminal and logged (:mod:`nodegraph.io.native_log`).
"""

from __future__ import annotations

import math
import os
import re
from dataclasses import dataclass
from fractions import Fraction
from typing import Any, Mapping, Sequence

import numpy as np

from ..errors import ImageIOError, frame_label
from ..graph.framelist import FRAME_TOKEN
from ..graph.types import PIXEL_TYPES, Image, crop_or_pad, window_union
from . import native_log
from ..graph.atomic import atomic_write

try:  # imported lazily by callers that only parse patterns; both are hard deps
    import OpenImageIO as oiio
except ImportError:  # pragma: no cover - a broken install
    oiio = None

#: EXR compression names accepted by :func:`write_exr`
COMPRESSIONS = ("none", "rle", "zips", "zip", "piz", "pxr24", "b44", "b44a", "dwaa",
                "dwab")

#: largest window (pixels) a reader will allocate: 16k x 16k
MAX_PIXELS = 16384 * 16384

#: the EXR pixel type name of each numpy dtype (PIXEL_TYPES gives the other way)
_TYPE_OF_DTYPE = {np.dtype(t): name for name, t in PIXEL_TYPES.items()}


def _err(path: str, frame: int | None, msg: str) -> ImageIOError:
    return ImageIOError(f"{path}{frame_label(frame)}: {msg}")


# ============================================================================ patterns

# one frame-number token (FRAME_TOKEN): a run of '#', a run of '@', or printf %d /
# %0Nd, group 1 holding N; defined with the frame lists, shared with the engine


@dataclass(frozen=True)
class SequencePattern:
    """A parsed sequence pattern: ``folder/prefix`` + number + ``suffix``."""

    prefix: str
    padding: int
    suffix: str

    def path(self, frame: int) -> str:
        return f"{self.prefix}{int(frame):0{self.padding}d}{self.suffix}"


def parse_pattern(pattern: str) -> SequencePattern:
    """Split ``pattern`` at its frame token (the last one in the file name).

    ``#``/``@`` runs give the padding by their length, ``%0Nd`` by N, ``%d`` none.
    Raises ``ValueError`` if the file name holds no token.
    """
    folder, name = os.path.split(pattern)
    matches = list(FRAME_TOKEN.finditer(name))
    if not matches:
        raise ValueError(f"{pattern!r} has no frame number token "
                         "(write e.g. name.####.exr or name.%04d.exr)")
    m = matches[-1]
    tok = m.group(0)
    if tok[0] in "#@":
        pad = len(tok)
    else:
        pad = int(m.group(1)) if m.group(1) else 0
    return SequencePattern(os.path.join(folder, name[:m.start()]), pad, name[m.end():])


def has_frame_token(pattern: str) -> bool:
    """True if the file name of ``pattern`` holds a frame-number token."""
    return bool(FRAME_TOKEN.search(os.path.basename(pattern)))


def frame_path(pattern: str, frame: int) -> str:
    """The path of frame ``frame`` of ``pattern`` (``'%0*d'`` formatting)."""
    return parse_pattern(pattern).path(frame)


def find_frames(pattern: str) -> list[int]:
    """The frame numbers of ``pattern`` that exist on disk, ascending.

    A file counts when its number is written exactly as :func:`frame_path` would
    write it (so ``name.0001.exr`` matches ``####`` but ``name.1.exr`` does not);
    hidden files (temporaries of an interrupted write, ``.name.0001.exr.<hex>.tmp``)
    never match, as the match is anchored at the name's prefix and its suffix.
    """
    seq = parse_pattern(pattern)
    folder, prefix = os.path.split(seq.prefix)
    folder = folder or "."
    if not os.path.isdir(folder):
        return []
    rx = re.compile(re.escape(prefix) + r"(-?\d+)" + re.escape(seq.suffix) + r"\Z")
    frames = set()
    for entry in os.listdir(folder):
        m = rx.match(entry)
        if not m:
            continue
        n = int(m.group(1))
        if f"{n:0{seq.padding}d}" == m.group(1):
            frames.add(n)
    return sorted(frames)


# ============================================================================ metadata

# attributes that describe the file's layout, not the picture: recomputed on writing
_LAYOUT_PREFIXES = ("oiio:", "openexr:")
_LAYOUT_NAMES = {"textureformat", "wrapmodes", "fovcot", "tiles", "thumbnail_width",
                 "thumbnail_height", "thumbnail_nchannels", "thumbnail_image",
                 "channels", "dataWindow", "type", "version", "chunkCount",
                 "YResolution", "ResolutionUnit"}
#: metadata keys the writer handles itself instead of writing as attributes
_STRUCTURAL = {"displayWindow", "dataWindow", "compression", "channels"}


def _safe_str(s: Any) -> str | None:
    """``s`` if it is a string that can be written as UTF-8 (fuzzed files hold junk)."""
    if not isinstance(s, str):
        return None
    try:
        s.encode("utf-8")
    except UnicodeEncodeError:
        return None
    return s


def _bcd(v: int) -> int:
    return (v >> 4) * 10 + (v & 0xF)


def _to_bcd(v: int) -> int:
    return ((v // 10) << 4) | (v % 10)


def timecode_to_string(time_and_flags: int) -> str:
    """SMPTE ``HH:MM:SS:FF`` of an EXR/OIIO packed timecode (``;FF`` if drop-frame)."""
    t = int(time_and_flags)
    frames = _bcd(t & 0x3F)
    drop = bool(t & 0x40)
    seconds = _bcd((t >> 8) & 0x7F)
    minutes = _bcd((t >> 16) & 0x7F)
    hours = _bcd((t >> 24) & 0x3F)
    return f"{hours:02d}:{minutes:02d}:{seconds:02d}{';' if drop else ':'}{frames:02d}"


_TC = re.compile(r"^(\d{1,2}):(\d{2}):(\d{2})([:;])(\d{2})$")


def parse_timecode(text: str) -> tuple[int, int, int, int, bool]:
    """``(hours, minutes, seconds, frames, drop_frame)`` of ``HH:MM:SS:FF``/``;FF``."""
    m = _TC.match(str(text).strip())
    if not m:
        raise ValueError(f"timecode {text!r} is not HH:MM:SS:FF")
    h, mi, s, sep, f = m.groups()
    return int(h), int(mi), int(s), int(f), sep == ";"


def timecode_from_string(text: str) -> int:
    """The packed EXR ``timeAndFlags`` value of ``HH:MM:SS:FF`` (``;`` = drop frame)."""
    h, mi, s, f, drop = parse_timecode(text)
    return ((_to_bcd(h) << 24) | (_to_bcd(mi) << 16) | (_to_bcd(s) << 8) | _to_bcd(f)
            | (0x40 if drop else 0))


def _fps_fraction(value: Any) -> Fraction | None:
    """``framesPerSecond`` given as [n, d], "n/d", an int or a float, as a Fraction."""
    if value is None:
        return None
    try:
        if isinstance(value, (list, tuple)) and len(value) == 2:
            return Fraction(int(value[0]), int(value[1]))
        if isinstance(value, str):
            return Fraction(value)
    except ZeroDivisionError:
        raise ValueError(f"framesPerSecond {value!r} has a zero denominator") from None
    if isinstance(value, (int, float)) and not isinstance(value, bool):
        # 23.976 -> 24000/1001, 29.97 -> 30000/1001, as guessExactFps does
        return Fraction(value).limit_denominator(1001)
    raise ValueError(f"framesPerSecond {value!r} is not [n, d], 'n/d' or a number")


def _json_number(v: Any) -> int | float | None:
    if isinstance(v, (bool, np.bool_)):
        return int(v)
    if isinstance(v, (int, np.integer)):
        return int(v)
    if isinstance(v, (float, np.floating)):
        f = float(v)
        return f if math.isfinite(f) else None
    return None


def _param_to_json(pv) -> tuple[str, Any] | None:
    """One OIIO ParamValue as ``(key, JSON value)``, or None to leave it out."""
    try:
        name = pv.name
    except UnicodeDecodeError:
        return None
    name = _safe_str(name)
    if not name or name.startswith(_LAYOUT_PREFIXES) or name in _LAYOUT_NAMES:
        return None
    t = pv.type
    try:
        value = pv.value
    except (UnicodeDecodeError, TypeError, ValueError):
        return None
    if t.vecsemantics == oiio.VECSEMANTICS.TIMECODE:
        vals = tuple(value) if isinstance(value, (tuple, list)) else (value,)
        return "timeCode", timecode_to_string(vals[0])
    if t.vecsemantics == oiio.VECSEMANTICS.RATIONAL:
        vals = tuple(value)
        if len(vals) != 2 or vals[1] == 0:
            return None
        return name, [int(vals[0]), int(vals[1])]
    if t.basetype == oiio.BASETYPE.STRING:
        if isinstance(value, (tuple, list)):
            vals = [_safe_str(v) for v in value]
            return None if any(v is None for v in vals) else (name, vals)
        s = _safe_str(value)
        return None if s is None else (name, s)
    if isinstance(value, (tuple, list)):
        vals = [_json_number(v) for v in value]
        return None if any(v is None for v in vals) else (name, vals)
    v = _json_number(value)
    return None if v is None else (name, v)


def metadata_from_spec(spec) -> dict[str, Any]:
    """The header of an OIIO ``ImageSpec`` as a dict of JSON-able values (module doc)."""
    meta: dict[str, Any] = {}
    try:
        params = list(spec.extra_attribs)
    except UnicodeDecodeError:  # a fuzzed header; keep what the spec itself knows
        params = []
    for pv in params:
        kv = _param_to_json(pv)
        if kv is not None:
            meta[kv[0]] = kv[1]
    meta["displayWindow"] = [spec.full_x, spec.full_y, spec.full_width, spec.full_height]
    return meta


def _all_numbers(vals) -> bool:
    return all(isinstance(v, (int, float)) and not isinstance(v, bool) for v in vals)


def _oiio_attributes(metadata: Mapping[str, Any]) -> list[tuple[str, Any, Any]]:
    """``(name, TypeDesc, value)`` for each writable metadata entry (OIIO names).

    Type inference for plain JSON values: int -> int, float -> float, str -> string,
    lists of 2/3 numbers -> vec2/vec3 (int if all ints), 9/16 floats -> matrix33/44,
    other number lists -> float[n], string lists -> string[n]; dicts/None are skipped.
    """
    B, A, V = oiio.BASETYPE, oiio.AGGREGATE, oiio.VECSEMANTICS
    out = []
    for name, value in metadata.items():
        name = _safe_str(name)
        if not name or name in _STRUCTURAL:
            continue
        if name == "framesPerSecond":
            fps = _fps_fraction(value)
            out.append((name, oiio.TypeRational, (fps.numerator, fps.denominator)))
        elif name == "timeCode":
            out.append(("smpte:TimeCode", oiio.TypeTimeCode,
                        (timecode_from_string(value), 0)))
        elif name == "smpte:KeyCode" and isinstance(value, (list, tuple)) \
                and len(value) == 7:
            out.append((name, oiio.TypeKeyCode, tuple(int(v) for v in value)))
        elif isinstance(value, bool):
            out.append((name, oiio.TypeInt, int(value)))
        elif isinstance(value, int):
            if -2**31 <= value < 2**31:
                out.append((name, oiio.TypeInt, value))
            else:
                out.append((name, oiio.TypeFloat, float(value)))
        elif isinstance(value, float):
            if math.isfinite(value):
                out.append((name, oiio.TypeFloat, value))
        elif isinstance(value, str):
            if _safe_str(value) is not None:
                out.append((name, oiio.TypeString, value))
        elif isinstance(value, (list, tuple)) and value:
            vals = list(value)
            if all(isinstance(v, str) for v in vals):
                out.append((name, oiio.TypeDesc(f"string[{len(vals)}]"), tuple(vals)))
            elif _all_numbers(vals):
                ints = all(isinstance(v, int) for v in vals)
                n = len(vals)
                if name == "chromaticities" and n == 8:
                    out.append((name, oiio.TypeDesc("float[8]"), tuple(map(float, vals))))
                elif n in (2, 3) and ints:
                    agg = A.VEC2 if n == 2 else A.VEC3
                    out.append((name, oiio.TypeDesc(B.INT, agg), tuple(vals)))
                elif n == 2:
                    out.append((name, oiio.TypeFloat2, tuple(map(float, vals))))
                elif n == 3:
                    out.append((name, oiio.TypeDesc(B.FLOAT, A.VEC3, V.VECTOR),
                                tuple(map(float, vals))))
                elif n == 9:
                    out.append((name, oiio.TypeMatrix33, tuple(map(float, vals))))
                elif n == 16:
                    out.append((name, oiio.TypeMatrix44, tuple(map(float, vals))))
                elif ints:
                    out.append((name, oiio.TypeDesc(f"int[{n}]"), tuple(vals)))
                else:
                    out.append((name, oiio.TypeDesc(f"float[{n}]"),
                                tuple(map(float, vals))))
        # dicts, None, nested lists: not representable as EXR attributes; skipped
    return out


# OIIO's names for standard EXR attributes, for the OpenEXR-bindings writer
_EXR_NAME_OF = {"PixelAspectRatio": "pixelAspectRatio", "ImageDescription": "comments",
                "Copyright": "owner", "DateTime": "capDate", "ExposureTime": "expTime",
                "FNumber": "aperture", "worldtocamera": "worldToCamera",
                "worldtoscreen": "worldToNDC", "smpte:TimeCode": "timeCode",
                "XResolution": "xDensity"}


def _openexr_header_attributes(attrs, metadata: Mapping[str, Any]) -> dict[str, Any]:
    """:func:`_oiio_attributes`'s ``attrs`` of ``metadata`` as OpenEXR-bindings header
    entries (the timecode is taken from ``metadata``'s own string)."""
    import OpenEXR
    out: dict[str, Any] = {}
    for name, t, value in attrs:
        exr_name = _EXR_NAME_OF.get(name, name)
        if t == oiio.TypeRational:
            out[exr_name] = Fraction(*value)
        elif t == oiio.TypeTimeCode:
            h, mi, s, f, drop = parse_timecode(metadata["timeCode"])
            tc = OpenEXR.TimeCode()
            tc.hours, tc.minutes, tc.seconds, tc.frame = h, mi, s, f
            tc.dropFrame = drop
            out[exr_name] = tc
        elif t == oiio.TypeKeyCode:
            continue  # the bindings' KeyCode has no constructor from values; rare
        elif t == oiio.TypeInt:
            out[exr_name] = int(value)
        elif t == oiio.TypeFloat:
            out[exr_name] = float(value)
        elif t == oiio.TypeString:
            out[exr_name] = value
        elif t.basetype == oiio.BASETYPE.STRING:
            out[exr_name] = list(value)
        elif t == oiio.TypeMatrix44:
            out[exr_name] = np.array(value, np.float32).reshape(4, 4)
        elif t == oiio.TypeMatrix33:
            out[exr_name] = np.array(value, np.float32).reshape(3, 3)
        elif name == "chromaticities":
            out[exr_name] = tuple(float(v) for v in value)
        elif t.basetype == oiio.BASETYPE.INT and t.aggregate in (
                oiio.AGGREGATE.VEC2, oiio.AGGREGATE.VEC3):
            out[exr_name] = np.array(value, np.int32)
        elif t.aggregate in (oiio.AGGREGATE.VEC2, oiio.AGGREGATE.VEC3):
            out[exr_name] = np.array(value, np.float32)
        elif t.basetype == oiio.BASETYPE.FLOAT:
            out[exr_name] = [float(v) for v in value]
        # int[n] lists: the bindings have no int-vector attribute; skipped
    return out


# ============================================================================ reading


@dataclass(frozen=True)
class ExrHeader:
    """What a reader needs before the pixels: channels, windows, metadata.

    ``channels`` is ``[(name, type)]`` with type ``half``/``float``/``uint``;
    ``display_window`` and ``data_window`` are ``(x, y, width, height)``;
    ``subimages`` is the number of parts (only single-part files go to the bindings).
    """

    channels: tuple[tuple[str, str], ...]
    display_window: tuple[int, int, int, int]
    data_window: tuple[int, int, int, int]
    metadata: dict[str, Any]
    subimages: int = 1


def _oiio_error(obj=None) -> str:
    """OIIO's pending error message (it may hold undecodable bytes from fuzzed files:
    those are shown as U+FFFD, the rest of the message kept)."""
    try:
        msg = obj.geterror() if obj is not None else oiio.geterror()
    except UnicodeDecodeError as e:
        raw = e.object if isinstance(e.object, (bytes, bytearray)) else b""
        msg = bytes(raw).decode("utf-8", "replace") or \
            "unreadable (undecodable error message)"
    msg = " ".join(str(msg).split())
    return msg or "unknown error"


_EXR_ERROR_PREFIX = re.compile(r"EXR Error \((?:[^()]|\([^()]*\))*\):\s*")
_EXR_CODE_WORD = re.compile(r"\bEXR_ERR_([A-Z_]+)\b\s*")


def _tidy_library_message(msg: str, path: str) -> str:
    """One short line of what OpenImageIO/OpenEXR said about ``path``: the first of
    its messages (the later ones are consequences of it, "missing required
    attribute" after a broken channel list), its EXR_ERR code as words, the path
    (already in our message) dropped; the whole text goes to the log (--verbose)."""
    text = " ".join(str(msg).split())
    parts = [p.strip() for p in _EXR_ERROR_PREFIX.split(text) if p.strip()]
    if len(parts) > 1 or (parts and parts[0] != text):
        native_log.LOG.debug("%s: %s", path, text)
    if not parts:
        return text or "unknown error"
    first = parts[0].replace(path, "the file")
    first = _EXR_CODE_WORD.sub(
        lambda m: m.group(1).replace("_", " ").lower() + ": ", first, count=1)
    more = f" (and {len(parts) - 1} more; --verbose shows them)" if len(parts) > 1 else ""
    return native_log.telling([], first) + more


def _open_exr(path: str, frame: int | None):
    """An open OIIO ImageInput of an OpenEXR file, or ImageIOError."""
    if not os.path.exists(path):
        raise _err(path, frame, "missing frame: no such file")
    if os.path.isdir(path):
        raise _err(path, frame, "is a folder, not an image")
    inp = oiio.ImageInput.open(path)
    if inp is None:
        raise _err(path, frame, f"cannot open: {_tidy_library_message(_oiio_error(), path)}")
    fmt = inp.format_name()
    if fmt != "openexr":
        inp.close()
        raise _err(path, frame, f"not an OpenEXR file (it reads as {fmt})")
    return inp


def _spec_channel_types(spec, path: str, frame: int | None) -> list[str]:
    formats = list(spec.channelformats) or [spec.format] * spec.nchannels
    types = []
    for name, f in zip(spec.channelnames, formats):
        t = str(f)
        if t not in PIXEL_TYPES:
            raise _err(path, frame, f"channel {name!r} has pixel type {t}, not "
                                    "half, float or uint")
        types.append(t)
    return types


def _header_of(inp, path: str, frame: int | None) -> ExrHeader:
    spec = inp.spec()
    if spec.deep:
        raise _err(path, frame, "deep EXR files are not supported")
    if spec.nchannels < 1:
        raise _err(path, frame, "the file has no channels")
    names = []
    for n in spec.channelnames:
        s = _safe_str(n)
        if s is None:
            raise _err(path, frame, "corrupt channel name")
        names.append(s)
    types = _spec_channel_types(spec, path, frame)
    for label, (ww, hh) in (("data", (spec.width, spec.height)),
                            ("display", (spec.full_width, spec.full_height))):
        # a fuzzed header can claim any size; refuse before allocating it
        if ww <= 0 or hh <= 0 or ww * hh > MAX_PIXELS:
            raise _err(path, frame, f"implausible {label} window {ww}x{hh} (corrupt "
                                    "header?)")
    try:
        subimages = int(spec.get_int_attribute("oiio:subimages", 1))
    except Exception:
        subimages = 1
    return ExrHeader(
        channels=tuple(zip(names, types)),
        display_window=(spec.full_x, spec.full_y, spec.full_width, spec.full_height),
        data_window=(spec.x, spec.y, spec.width, spec.height),
        metadata=metadata_from_spec(spec), subimages=subimages)


def read_exr_header(path: str, frame: int | None = None) -> ExrHeader:
    """The header of an EXR file (no pixels read); ImageIOError if unreadable."""
    inp = _open_exr(path, frame)
    try:
        return _header_of(inp, path, frame)
    finally:
        inp.close()


def _channel_runs(types: Sequence[str]) -> list[tuple[int, int, str]]:
    """Runs ``(begin, end, type)`` of consecutive channels of equal type."""
    runs = []
    start = 0
    for i in range(1, len(types) + 1):
        if i == len(types) or types[i] != types[start]:
            runs.append((start, i, types[start]))
            start = i
    return runs


def _decode_with_openexr(path: str, header: ExrHeader, wanted,
                         native: list | None = None) -> dict | None:
    """The wanted channels as native arrays of the data window, decoded by the
    OpenEXR bindings; None when they cannot (the caller then reads with OpenImageIO,
    whose error messages are the clearer ones).

    Why not OpenImageIO for the pixels: on a 1920x1080 RGBA half zip frame the
    bindings decode in 31 ms of CPU against OpenImageIO's 68 ms (76 vs 173 ms wall on
    a loaded 2-core machine), and they return every channel in its own type in one
    decode, where OpenImageIO must decode the file once per run of equal-type
    channels (RGBA half + Z float + id uint: 96 ms against 563 ms).  OpenImageIO still
    opens and checks every file first (format, header, windows), so fuzzed headers
    never reach the bindings; on damaged pixel data they drop the part or raise, and
    we fall back.  Multi-part files go to OpenImageIO (the bindings decode all parts).
    What the library printed meanwhile is appended to ``native``.
    """
    if header.subimages != 1:
        return None
    import OpenEXR
    dh, dw = header.data_window[3], header.data_window[2]
    try:
        # the bindings' OpenEXR core prints its diagnostics (hundreds of lines for a
        # damaged chunk table) straight to fd 2, and they expose no error handler:
        # keep them for our own message and log instead of the user's terminal
        said = None
        try:
            with native_log.capture_stderr(path) as said:
                parts = OpenEXR.File(path, separate_channels=True).parts
        finally:
            if native is not None and said is not None:
                native.extend(said.messages)
        if len(parts) != 1:
            return None
        chans = parts[0].channels
        out = {}
        for name, t in header.channels:
            if name not in wanted:
                continue
            a = chans[name].pixels
            if a.dtype != np.dtype(PIXEL_TYPES[t]) or a.shape != (dh, dw):
                return None
            out[name] = a
        return out
    except Exception:  # the bindings raise assorted types on damaged data
        return None


def _decode_with_oiio(inp, path: str, frame: int | None, header: ExrHeader,
                      wanted, native=()) -> dict:
    """The wanted channels as native arrays of the data window, read with OIIO one
    run of equal-type channels at a time (``UNKNOWN`` would give the spec's single
    format, turning uint ids into normalised floats)."""
    names = [n for n, _ in header.channels]
    types = [t for _, t in header.channels]
    dw = header.data_window
    out: dict[str, np.ndarray] = {}
    for begin, end, t in _channel_runs(types):
        if not any(n in wanted for n in names[begin:end]):
            continue
        arr = inp.read_image(0, 0, begin, end, t)
        if arr is None or inp.has_error:
            said = _tidy_library_message(_oiio_error(inp), path)
            kind = native_log.exr_error_kind(native)
            if kind:    # the OpenEXR core's own words name the damage best
                said = f"{said} (OpenEXR: {kind})"
            raise _err(path, frame, f"cannot read pixels (truncated or corrupt "
                                    f"file?): {said}")
        arr = np.asarray(arr)
        if arr.dtype != np.dtype(PIXEL_TYPES[t]):
            arr = arr.astype(PIXEL_TYPES[t])
        arr = arr.reshape(dw[3], dw[2], end - begin)
        for k in range(end - begin):
            if names[begin + k] in wanted:
                out[names[begin + k]] = arr[:, :, k]
    return out


def read_exr(path: str, frame: int | None = None,
             channels: Sequence[str] | None = None, data_window: bool = False) -> Image:
    """Read an EXR file into an :class:`Image` in its display window (module doc).

    ``channels`` optionally restricts (and orders) the channels read.  With
    ``data_window`` the pixels are those of the file's data window as stored (overscan
    kept, nothing padded) and the image's ``data_window`` says where they lie (None
    when it equals the display window).  ``frame`` is only used in error messages.
    Missing, truncated, corrupt and non-EXR files raise :class:`ImageIOError` naming
    the path and the frame.
    """
    inp = _open_exr(path, frame)
    try:
        header = _header_of(inp, path, frame)
        names = [n for n, _ in header.channels]
        wanted = names if channels is None else list(channels)
        for c in wanted:
            if c not in names:
                raise _err(path, frame, f"has no channel {c!r} (it has "
                                        f"{', '.join(names)})")
        native: list[str] = []
        data = _decode_with_openexr(path, header, set(wanted), native=native)
        if data is None:
            data = _decode_with_oiio(inp, path, frame, header, set(wanted), native)
        if native:      # read after all: what the library said is a warning, once
            native_log.warn_once(path, native, frame)
        keep = data_window and header.data_window != header.display_window
        pixels = {}
        for name in wanted:
            # contiguous per channel: cv2 and .view() need it
            ch = data[name] if keep else crop_or_pad(data[name], header.data_window,
                                                     header.display_window)
            ch = np.ascontiguousarray(ch)
            ch.setflags(write=False)
            pixels[name] = ch
        return Image(pixels, header.metadata,
                     data_window=header.data_window if keep else None)
    finally:
        inp.close()


def read_output_hash(path: str) -> str | None:
    """The ``nodegraph:hash`` of an existing output frame, reading only its header.

    None when the file is missing, unreadable or carries no hash: the caller then
    (re)writes the frame.
    """
    if not os.path.isfile(path):
        return None
    inp = oiio.ImageInput.open(path)
    if inp is None:
        _oiio_error()  # clear OIIO's pending error
        return None
    try:
        value = inp.spec().get_string_attribute("nodegraph:hash", "")
        return value or None
    except UnicodeDecodeError:
        return None
    finally:
        inp.close()


# ============================================================================ writing


def _writable_array(name: str, a: np.ndarray, want: str | None, path: str,
                    frame: int | None) -> np.ndarray:
    """``a`` in an EXR pixel type: ``want`` if given, else its own (float64 -> float,
    other integers -> uint)."""
    a = np.asarray(a)
    if want is not None:
        if want not in PIXEL_TYPES:
            raise _err(path, frame, f"channel {name!r}: unknown pixel type {want!r}")
        target = np.dtype(PIXEL_TYPES[want])
    elif a.dtype in _TYPE_OF_DTYPE:
        target = a.dtype
    elif np.issubdtype(a.dtype, np.floating):
        target = np.dtype(np.float32)
    elif np.issubdtype(a.dtype, np.integer) or a.dtype == np.bool_:
        target = np.dtype(np.uint32)
    else:
        raise _err(path, frame, f"channel {name!r} has dtype {a.dtype}, which EXR "
                                "cannot store")
    if target == np.uint32 and a.dtype != np.uint32 and a.size \
            and (np.issubdtype(a.dtype, np.floating) or np.issubdtype(a.dtype, np.signedinteger)) \
            and (not np.isfinite(a).all() or a.min() < 0 or a.max() > 2**32 - 1):
        # NaN or infinity would be cast to an arbitrary id
        raise _err(path, frame, f"channel {name!r} holds values outside uint range "
                                "(negative, too large, NaN or infinite)")
    return a.astype(target, copy=False)


def _normalise_window(window, shape) -> tuple[int, int, int, int]:
    h, w = shape
    if window is None:
        return (0, 0, w, h)
    x, y, ww, hh = (int(v) for v in window)
    return (x, y, ww, hh)


def _write_with_oiio(tmp: str, arrays: dict[str, np.ndarray], window, compression,
                     attrs, display=None) -> None:
    x, y, w, h = window
    display = window if display is None else display
    names = list(arrays)
    dtypes = [arrays[n].dtype for n in names]
    uniform = all(d == dtypes[0] for d in dtypes)
    buf_dtype = dtypes[0] if uniform else np.dtype(np.float32)
    spec = oiio.ImageSpec(w, h, len(names), oiio.TypeDesc(_TYPE_OF_DTYPE[buf_dtype]))
    spec.x, spec.y = x, y
    spec.full_x, spec.full_y, spec.full_width, spec.full_height = display
    spec.channelnames = tuple(names)
    if not uniform:
        spec.channelformats = tuple(oiio.TypeDesc(_TYPE_OF_DTYPE[d]) for d in dtypes)
    spec.alpha_channel = names.index("A") if "A" in names else -1
    spec.z_channel = names.index("Z") if "Z" in names else -1
    spec.attribute("compression", compression)
    for name, t, value in attrs:
        spec.attribute(name, t, value)
    # half and float both go into float32 exactly; the buffer is interleaved (h, w, c)
    buf = np.empty((h, w, len(names)), buf_dtype)
    for k, n in enumerate(names):
        buf[:, :, k] = arrays[n]
    out = oiio.ImageOutput.create("openexr")
    if out is None:
        raise ImageIOError(f"OpenImageIO has no OpenEXR writer: {_oiio_error()}")
    if not out.open(tmp, spec):
        raise OSError(0, _oiio_error(out))
    ok = out.write_image(buf)
    ok = out.close() and ok
    if not ok or out.has_error:
        raise OSError(0, _oiio_error(out))


_EXR_COMPRESSION = {"none": "NO_COMPRESSION", "rle": "RLE_COMPRESSION",
                    "zips": "ZIPS_COMPRESSION", "zip": "ZIP_COMPRESSION",
                    "piz": "PIZ_COMPRESSION", "pxr24": "PXR24_COMPRESSION",
                    "b44": "B44_COMPRESSION", "b44a": "B44A_COMPRESSION",
                    "dwaa": "DWAA_COMPRESSION", "dwab": "DWAB_COMPRESSION"}


def _write_with_openexr(tmp: str, arrays: dict[str, np.ndarray], window, compression,
                        attrs, metadata, display=None) -> None:
    import OpenEXR

    def box(x, y, w, h):
        return (np.array([x, y], np.int32), np.array([x + w - 1, y + h - 1], np.int32))
    header = _openexr_header_attributes(attrs, metadata)
    header.update({"compression": getattr(OpenEXR, _EXR_COMPRESSION[compression]),
                   "type": OpenEXR.scanlineimage, "dataWindow": box(*window),
                   "displayWindow": box(*(window if display is None else display))})
    header.setdefault("pixelAspectRatio", 1.0)
    channels = {n: np.ascontiguousarray(a) for n, a in arrays.items()}
    try:
        OpenEXR.File(header, channels).write(tmp)
    except RuntimeError as e:
        raise OSError(0, str(e)) from None


def write_exr(path: str, image: Image, display_window=None, compression: str = "zip",
              metadata: Mapping[str, Any] | None = None, hash: str | None = None,
              channel_types: Mapping[str, str] | None = None,
              frame: int | None = None, fsync: bool = True) -> None:
    """Write ``image`` as an EXR file at ``path``, atomically.

    ``display_window`` ``(x, y, width, height)`` defaults to the image metadata's
    ``displayWindow`` when its size matches the pixels, else ``(0, 0, w, h)``; the
    data window is written equal to it.  An image with a ``data_window`` (overscan)
    keeps it: the data window written is the image's grown to cover the display
    window (display pixels without data are 0, as a reader pads them anyway), and the
    display window (``display_window``, else the metadata's) is written apart.  ``metadata`` (default: the image's) becomes
    the header's attributes (fps, pixel aspect, timecode, the rest), with
    ``nodegraph:hash`` set to ``hash`` when given (and a stale one from the source
    dropped when not).  ``channel_types`` optionally forces a pixel type per channel
    (``half``/``float``/``uint``); otherwise each channel keeps its dtype's type.
    ``frame`` only appears in error messages.
    """
    if compression not in COMPRESSIONS:
        raise _err(path, frame, f"unknown compression {compression!r} (one of "
                                f"{', '.join(COMPRESSIONS)})")
    if not image.pixels:
        raise _err(path, frame, "cannot write an image without channels")
    shape = image.shape
    arrays = {}
    for name, a in image.pixels.items():
        if np.shape(a) != shape:
            raise _err(path, frame, f"channel {name!r} is {np.shape(a)}, not {shape}")
        want = (channel_types or {}).get(name)
        arrays[name] = _writable_array(name, a, want, path, frame)
    meta = dict(image.metadata if metadata is None else metadata)
    display = None
    if image.data_window is not None:
        display = display_window if display_window is not None else meta.get("displayWindow")
        if not (isinstance(display, (list, tuple)) and len(display) == 4):
            raise _err(path, frame, "an image with a data window needs a display window")
        display = tuple(int(v) for v in display)
        window = window_union(image.data_window, display)
        arrays = {n: np.ascontiguousarray(crop_or_pad(a, image.data_window, window))
                  for n, a in arrays.items()}
    else:
        window = display_window
        if window is None:
            dwin = meta.get("displayWindow")
            if isinstance(dwin, (list, tuple)) and len(dwin) == 4 \
                    and (int(dwin[3]), int(dwin[2])) == tuple(shape):
                window = dwin
        window = _normalise_window(window, shape)
        if (window[3], window[2]) != tuple(shape):
            raise _err(path, frame, f"pixels are {shape[1]}x{shape[0]} but the display "
                                    f"window is {window[2]}x{window[3]}")
    if hash is not None:
        meta["nodegraph:hash"] = str(hash)
    else:
        meta.pop("nodegraph:hash", None)
    try:
        attrs = _oiio_attributes(meta)
    except ValueError as e:
        raise _err(path, frame, f"bad metadata: {e}") from None
    has_uint = any(a.dtype == np.uint32 for a in arrays.values())

    def _write(tmp: str) -> None:
        if has_uint:
            _write_with_openexr(tmp, arrays, window, compression, attrs, meta, display)
        else:
            _write_with_oiio(tmp, arrays, window, compression, attrs, display)

    atomic_write(path, _write, error=ImageIOError, what=frame_label(frame), fsync=fsync)


#: preview file extensions and the OpenImageIO format each is written in
PREVIEW_FORMATS = {".png": "png", ".jpg": "jpeg", ".jpeg": "jpeg"}
PREVIEW_EXTENSIONS = tuple(PREVIEW_FORMATS)


def write_preview(path: str, image: Image, frame: int | None = None,
                  fsync: bool = True, hash: str | None = None) -> None:
    """Write an 8-bit PNG or JPEG preview of ``image`` through the sRGB view.

    Linear Rec.709 values go through OpenImageIO's ``colorconvert("linear", "sRGB")``
    (alpha unpremultiplied around the conversion), then are quantised to 8 bits;
    values above 1 clip after the transfer function.  PNG keeps alpha; JPEG drops it
    (premultiplied colour, i.e. over black).  ``hash``, when given, is stored as the
    ``nodegraph:hash`` text attribute (:func:`read_output_hash` reads it back).
    """
    ext = os.path.splitext(path)[1].lower()
    fmt = PREVIEW_FORMATS.get(ext)
    if fmt is None:
        raise _err(path, frame, "previews are .png, .jpg or .jpeg")
    rgba = image.rgba()   # float32; a Y-only image is grey, missing alpha is 1
    h, w = rgba.shape[:2]
    has_alpha = "A" in image.pixels and fmt == "png"
    nch = 4 if has_alpha else 3
    src = oiio.ImageBuf(oiio.ImageSpec(w, h, 4, oiio.FLOAT))
    src.set_pixels(oiio.ROI(), np.ascontiguousarray(rgba))
    dst = oiio.ImageBufAlgo.colorconvert(src, "linear", "sRGB", True)
    if dst.has_error:
        raise _err(path, frame, f"colour conversion failed: {dst.geterror()}")
    if nch == 3:
        dst = oiio.ImageBufAlgo.channels(dst, (0, 1, 2))
    if hash is not None:
        dst.specmod().attribute("nodegraph:hash", str(hash))

    def _write(tmp: str) -> None:
        if not dst.write(tmp, oiio.UINT8, fmt) or dst.has_error:
            raise OSError(0, _oiio_error(dst))

    atomic_write(path, _write, error=ImageIOError, what=frame_label(frame), fsync=fsync)


def write_image(path: str, image: Image, frame: int | None = None, **kw) -> None:
    """Write ``image`` by the extension of ``path``: ``.exr`` with :func:`write_exr`
    (keyword arguments passed on), ``.png``/``.jpg``/``.jpeg`` with
    :func:`write_preview`."""
    ext = os.path.splitext(path)[1].lower()
    if ext == ".exr":
        write_exr(path, image, frame=frame, **kw)
    elif ext in PREVIEW_FORMATS:
        write_preview(path, image, frame=frame, fsync=kw.get("fsync", True))
    else:
        raise _err(path, frame, f"cannot write {ext or 'files without extension'}: "
                                "use .exr, .png, .jpg or .jpeg")
