"""Video files (.mp4, .mov, .mkv, .avi) through PyAV, lazily and frame-exact, and
colour conversion through OpenColorIO.

Indexing (:func:`probe_video`)
    The container is demuxed once, without decoding: every packet's presentation time
    stamp (pts) and whether it starts a key frame.  The sorted pts are the frames in
    display order (frame ``k`` of the file is ``pts[k]``); the key-frame pts are where
    decoding may start.  Demuxing reads the file but decodes nothing, so it costs a
    small fraction of a decode (see ``benchmarks/video_read.py``), and it is exact
    where a frame count from the header (``stream.frames``) is missing (Matroska) or
    an estimate.

Decoding (:class:`VideoDecoder`)
    Frame ``k`` is decoded from the nearest key frame at or before it: seek there
    (``container.seek(pts, backward=True, any_frame=False)``), then decode forward
    until ``frame.pts == pts[k]``, so B-frames and open GOPs give the same picture as
    sequential decoding, bit for bit.  A request for a later frame of the same GOP (or
    of a GOP that starts no later than the last decoded frame) continues decoding from
    where the decoder stands instead of seeking.  One open container per file per
    process: the decoders live in a module-level table keyed by path and process id,
    never in the pickled :class:`VideoReader`, so a ``Frames`` sent to a worker
    process re-opens the file there on its first request.

Pixels
    YUV is turned into RGB by FFmpeg's swscale with the stream's own matrix and range
    (BT.709 and limited range when untagged), into 8 bits for sources of 8
    bits and 16 bits for deeper ones (10-bit ProRes, H.265, FFV1 keep all
    their levels), as planar ``gbrp``/``gbrp16le``.  Those code values (scaled to [0, 1]) are converted
    to scene-linear Rec.709 (``Linear Rec.709 (sRGB)``, what the project's EXR
    previews assume) by OpenColorIO from the file's colour space: by default the one
    its transfer-characteristic tag names (:func:`colorspace_from_tags`), else
    ``sRGB Encoded Rec.709 (sRGB)``; ``raw`` keeps the code values.  Where the
    conversion works per channel (a transfer function, same primaries) OCIO converts
    every possible code once into a table and pixels are looked up
    (:func:`code_tables`); where it mixes channels, every pixel goes through OCIO.
    Alpha is 1.

Metadata
    Under the EXR reader's names (:mod:`nodegraph.io.exr`): ``framesPerSecond``
    ``[numerator, denominator]``, ``timeCode`` ``"HH:MM:SS:FF"`` (the sequence's first
    frame in the Frames; each frame's own in its Image), ``PixelAspectRatio``,
    ``displayWindow``; plus ``nodegraph:colorspace``, the colour space the pixels were
    read as.

Errors are :class:`~nodegraph.errors.ImageIOError` naming the path and the frame.
"""

from __future__ import annotations

import difflib
import os
import threading
from dataclasses import dataclass
from fractions import Fraction
from typing import Any

import numpy as np

from ..errors import ImageIOError, frame_label
from ..graph.types import Frames, Image
from . import native_log

#: file extensions ReadVideo accepts
VIDEO_EXTENSIONS = (".mp4", ".mov", ".mkv", ".avi")
#: the OpenColorIO config used unless another is named
DEFAULT_CONFIG = "ocio://studio-config-latest"
#: the colour space every reader delivers: the project's scene-linear
SCENE_LINEAR = "Linear Rec.709 (sRGB)"
#: the colour space of untagged video
DEFAULT_VIDEO_COLORSPACE = "sRGB Encoded Rec.709 (sRGB)"
#: ``colorspace`` value that skips the conversion
RAW = "raw"

# transfer characteristics (ISO/IEC 23091-2 / FFmpeg AVColorTransferCharacteristic)
# -> the studio config's colour space of Rec.709 primaries with that encoding
_SPACE_OF_TRC = {
    1: "Camera Rec.709",            # BT.709 (camera OETF)
    6: "Camera Rec.709",            # SMPTE 170M: the same OETF
    14: "Camera Rec.709",           # BT.2020 10 bit: the same OETF
    15: "Camera Rec.709",           # BT.2020 12 bit
    4: "Gamma 2.2 Encoded Rec.709",  # gamma 2.2
    8: SCENE_LINEAR,                # linear
    13: "sRGB Encoded Rec.709 (sRGB)",  # IEC 61966-2-1
}
# with BT.2020 primaries only the HDR transfers have a space of their own
_SPACE_OF_2020_TRC = {16: "Rec.2100-PQ - Display", 18: "Rec.2100-HLG - Display"}


def _err(path: str, frame: int | None, msg: str) -> ImageIOError:
    return ImageIOError(f"{path}{frame_label(frame)}: {msg}")


def colorspace_from_tags(primaries: int, trc: int) -> str:
    """The OCIO colour space (studio config) of a stream's colour tags.

    ``primaries`` and ``trc`` are the stream's AVColorPrimaries and
    AVColorTransferCharacteristic numbers (1 = BT.709, 2 = unspecified, 9 = BT.2020,
    13 = sRGB, 16 = PQ, 18 = HLG).  Untagged or unknown combinations give
    :data:`DEFAULT_VIDEO_COLORSPACE`.
    """
    if primaries == 9:
        return _SPACE_OF_2020_TRC.get(trc, DEFAULT_VIDEO_COLORSPACE)
    if primaries in (1, 2, 0):     # BT.709, unspecified, reserved: Rec.709 primaries
        return _SPACE_OF_TRC.get(trc, DEFAULT_VIDEO_COLORSPACE)
    return DEFAULT_VIDEO_COLORSPACE


# ============================================================================ OCIO

_OCIO_LOCK = threading.Lock()
_CONFIGS: dict[str, Any] = {}
_PROCESSORS: dict[tuple[str, str, str], Any] = {}


class ColorSpaceError(ImageIOError):
    """An unknown colour space or config name."""


def ocio_config(config: str):
    """The OCIO config ``config`` (a built-in ``ocio://`` name or a file), cached."""
    import PyOpenColorIO as ocio
    with _OCIO_LOCK:
        cfg = _CONFIGS.get(config)
        if cfg is None:
            try:
                cfg = ocio.Config.CreateFromFile(config)
            except Exception as e:  # OCIO raises its own Exception type
                raise ColorSpaceError(f"OpenColorIO config {config!r} cannot be "
                                      f"loaded: {' '.join(str(e).split())}") from None
            _CONFIGS[config] = cfg
        return cfg


def colorspace_names(config: str) -> list[str]:
    """Every colour space name and alias of ``config``."""
    cfg = ocio_config(config)
    names = []
    for cs in cfg.getColorSpaces():
        names.append(cs.getName())
        names.extend(cs.getAliases())
    return names


def check_colorspace(config: str, name: str, what: str = "colour space") -> str:
    """``name``'s canonical name in ``config``; ColorSpaceError listing close matches
    (by name and alias, ignoring case) when it has no such space."""
    cfg = ocio_config(config)
    cs = cfg.getColorSpace(name)
    if cs is not None:
        return cs.getName()
    names = colorspace_names(config)
    lower = {n.lower(): n for n in names}
    close = [lower[n] for n in difflib.get_close_matches(name.lower(), list(lower),
                                                         n=4, cutoff=0.5)]
    hint = (f"; close matches: {', '.join(repr(c) for c in close)}" if close
            else f"; it has e.g. {', '.join(repr(n) for n in names[:4])}")
    raise ColorSpaceError(f"{what} {name!r} is not in the OpenColorIO config "
                          f"{config}{hint}")


def ocio_processor(config: str, src: str, dst: str):
    """A CPU processor from ``src`` to ``dst`` in ``config`` (cached per process: OCIO
    processors are not picklable and cost milliseconds to build)."""
    key = (config, src, dst)
    with _OCIO_LOCK:
        proc = _PROCESSORS.get(key)
    if proc is None:
        cfg = ocio_config(config)
        src_name = check_colorspace(config, src, "colour space")
        dst_name = check_colorspace(config, dst, "colour space")
        proc = cfg.getProcessor(src_name, dst_name).getDefaultCPUProcessor()
        with _OCIO_LOCK:
            _PROCESSORS[key] = proc
    return proc


def convert_colorspace(rgb: np.ndarray, config: str, src: str, dst: str) -> np.ndarray:
    """``rgb`` (``(..., 3)`` float32) converted from ``src`` to ``dst`` by OCIO.

    Returns a new contiguous float32 array (the input is not modified).
    """
    out = np.array(rgb, dtype=np.float32, order="C", copy=True)
    if src == dst:
        return out
    ocio_processor(config, src, dst).applyRGB(out)
    return out


# ============================================================================ index


@dataclass(frozen=True)
class VideoIndex:
    """What a reader needs before the pixels (see :func:`probe_video`).

    ``pts`` are the frames' presentation time stamps in display order (stream time
    base), ``key_pts`` the sorted ones decoding may start at.  Colour tags are FFmpeg's
    numbers (``primaries``, ``trc``, ``matrix``; ``color_range`` 1 = limited, 2 = full).
    ``damage`` is what the demuxer said of a damaged file (a truncated one: its frames
    up to the damage are indexed), None for a whole one.
    """

    path: str
    width: int
    height: int
    pts: tuple[int, ...]
    key_pts: tuple[int, ...]
    time_base: Fraction
    fps: Fraction | None
    pixel_aspect: float
    timecode: str | None
    pix_fmt: str
    bits: int
    codec: str
    primaries: int
    trc: int
    matrix: int
    color_range: int
    damage: str | None = None

    @property
    def n_frames(self) -> int:
        return len(self.pts)

    @property
    def is_rgb(self) -> bool:
        return self.pix_fmt.startswith(("rgb", "bgr", "gbr", "argb", "abgr", "0rgb"))


def _open(path: str, frame: int | None = None):
    """An open PyAV container and its first video stream, or ImageIOError."""
    import av
    if not os.path.exists(path):
        raise _err(path, frame, "no such file")
    if os.path.isdir(path):
        raise _err(path, frame, "is a folder, not a video")
    try:
        with native_log.capture_ffmpeg(path) as log:
            container = av.open(path, "r")
    except av.error.FFmpegError as e:
        raise _err(path, frame, "not a readable video: "
                   f"{native_log.telling(log.messages, _ffmpeg_reason(e))}") from None
    except (OSError, ValueError) as e:
        raise _err(path, frame, f"cannot open: {e}") from None
    if not container.streams.video:
        container.close()
        said = native_log.telling(log.messages) if log.messages else ""
        raise _err(path, frame, "holds no video stream (damaged or not a video?)"
                   + (f": {said}" if said else ""))
    stream = container.streams.video[0]
    # slice threads only: frame threads decode frames ahead, so FFmpeg's messages
    # about a damaged frame would arrive while a frame before it is asked for, and
    # name the wrong frame (and the conversion, not the decode, is most of the time)
    stream.thread_type = "SLICE"
    return container, stream


def _ffmpeg_reason(e) -> str:
    return " ".join(str(getattr(e, "strerror", None) or e).split())


def _bits_of(pix_fmt: str) -> int:
    import av
    try:
        fmt = av.VideoFormat(pix_fmt)
        return max(c.bits for c in fmt.components)
    except Exception:
        return 8


def _timecode_of(container, stream) -> str | None:
    for md in (stream.metadata, container.metadata,
               *(s.metadata for s in container.streams if s is not stream)):
        tc = md.get("timecode")
        if tc:
            return str(tc)
    return None


def probe_video(path: str) -> VideoIndex:
    """Index ``path``: its size, pixel format, colour tags and the pts of every frame
    (demuxing only, no decoding); ImageIOError if it is no readable video."""
    import av
    container, stream = _open(path)
    try:
        cc = stream.codec_context
        pts, keys = [], []
        corrupt = False
        log = None
        try:
            with native_log.capture_ffmpeg(path) as log:
                for pkt in container.demux(stream):
                    if pkt.size == 0 or pkt.is_discard:
                        continue
                    if pkt.is_corrupt:
                        # a truncated file's last packet: it and what follows are lost
                        corrupt = True
                        break
                    t = pkt.pts if pkt.pts is not None else pkt.dts
                    if t is None:
                        continue
                    pts.append(int(t))
                    if pkt.is_keyframe:
                        keys.append(int(t))
        except av.error.FFmpegError as e:
            # a damaged tail: keep the frames before it
            corrupt = True
            log.errors.append(_ffmpeg_reason(e))
        damage = None
        if corrupt or log.errors:
            damage = (native_log.telling(log.messages) if log.messages
                      else "damaged data")
        elif log.messages:      # read whole, but FFmpeg had something to say
            native_log.warn_once(path, log.messages)
        if not pts:
            raise _err(path, None, "not a readable video: no video frames "
                       f"({native_log.telling(log.messages, 'no packets')})")
        pts = sorted(set(pts))
        keys = sorted(set(keys)) or [pts[0]]
        rate = stream.average_rate or stream.guessed_rate
        sar = stream.sample_aspect_ratio or cc.sample_aspect_ratio
        pixel_aspect = float(sar) if sar else 1.0
        pix_fmt = cc.pix_fmt or (stream.format.name if stream.format else "yuv420p")
        return VideoIndex(
            path=path, width=int(cc.width), height=int(cc.height), pts=tuple(pts),
            key_pts=tuple(keys), time_base=Fraction(stream.time_base),
            fps=Fraction(rate) if rate else None, pixel_aspect=pixel_aspect,
            timecode=_timecode_of(container, stream), pix_fmt=str(pix_fmt),
            bits=_bits_of(pix_fmt), codec=stream.codec_context.name,
            primaries=int(cc.color_primaries or 2), trc=int(cc.color_trc or 2),
            matrix=int(cc.colorspace or 2), color_range=int(cc.color_range or 0),
            damage=damage)
    finally:
        container.close()


# ============================================================================ decoding

_DECODE_COUNT = [0]
_COUNT_LOCK = threading.Lock()


def decoded_frame_count() -> int:
    """Frames decoded by every decoder of this process so far (for tests and
    benchmarks: reading frame 40 alone must decode one GOP, not the clip)."""
    return _DECODE_COUNT[0]


class VideoDecoder:
    """One open container, decoding frames by index (module doc)."""

    def __init__(self, index: VideoIndex):
        self.index = index
        self.container = None
        self.stream = None
        self._frames = None        # the decode generator, positioned after last_pts
        self.last_pts: int | None = None
        self.lock = threading.Lock()
        self._reformatter = None

    def close(self):
        if self.container is not None:
            self.container.close()
        self.container = self.stream = self._frames = None
        self.last_pts = None

    def _ensure_open(self, frame: int | None):
        if self.container is None:
            self.container, self.stream = _open(self.index.path, frame)

    def _seek(self, key_pts: int):
        self.container.seek(key_pts, stream=self.stream, backward=True, any_frame=False)
        self._frames = self.container.decode(self.stream)
        self.last_pts = None

    def _key_at_or_before(self, pts: int) -> int:
        keys = self.index.key_pts
        i = int(np.searchsorted(keys, pts, side="right")) - 1
        return keys[max(i, 0)]

    def _decode_until(self, target: int, label: int | None):
        """Decode forward to ``target``; the frame, or None when the decoder passed it
        (a seek that landed after it)."""
        import av
        while True:
            try:
                frame = next(self._frames)
            except StopIteration:
                self._frames = None
                raise _err(self.index.path, label, "the video ends before this frame "
                           "(truncated file?)") from None
            except av.error.FFmpegError as e:
                self._frames = None
                raise _err(self.index.path, label, "cannot decode: "
                           f"{_ffmpeg_reason(e)}") from None
            with _COUNT_LOCK:
                _DECODE_COUNT[0] += 1
            t = frame.pts if frame.pts is not None else frame.best_effort_timestamp
            if t is None:
                continue
            self.last_pts = int(t)
            if t == target:
                return frame
            if t > target:
                return None

    def decode(self, k: int, label: int | None = None):
        """The PyAV VideoFrame of the file's ``k``-th frame (0-based, display order);
        ``label`` is the frame number errors name."""
        target = self.index.pts[k]
        self._ensure_open(label)
        key = self._key_at_or_before(target)
        # continue from where the decoder stands when that costs no more than a seek
        if self._frames is None or self.last_pts is None or not (key <= self.last_pts < target):
            self._seek(key)
        frame = self._decode_until(target, label)
        keys = list(self.index.key_pts)
        ki = keys.index(key)
        while frame is None and ki > 0:
            # the demuxer's key frame was not decodable from there (open GOP, a
            # mis-flagged key): start one key frame earlier
            ki -= 1
            self._seek(keys[ki])
            frame = self._decode_until(target, label)
        if frame is None:
            raise _err(self.index.path, label, f"no frame with time stamp {target} "
                       "could be decoded (damaged file?)")
        return frame

    def codes(self, k: int, label: int | None = None) -> list[np.ndarray]:
        """The ``k``-th frame as R, G, B planes ``(h, w)`` of code values: uint8 for
        sources of 8 bits, uint16 (full 16-bit scale) for deeper ones."""
        from av.video.reformatter import ColorRange, Colorspace, Interpolation, \
            VideoReformatter
        ix = self.index
        log = None
        try:
            with native_log.capture_ffmpeg(ix.path) as log:
                frame = self.decode(k, label)
        except ImageIOError as e:
            said = ix.damage or (native_log.telling(log.errors or log.messages)
                                 if log is not None and log.messages else None)
            if said:            # FFmpeg's own words name the damage
                raise ImageIOError(f"{e}; the file is damaged: {said}") from None
            raise
        if log.errors and ix.damage is None:
            native_log.warn_once(ix.path, log.errors, label)
        # (a known-damaged file's frames that decode are whole: FFmpeg's words are
        # about the damaged packets it was fed after them, logged for --verbose)
        if self._reformatter is None:
            self._reformatter = VideoReformatter()
        deep = ix.bits > 8
        if ix.is_rgb:
            src_space, src_range = None, ColorRange.JPEG
        else:
            src_space = {5: Colorspace.ITU601, 6: Colorspace.ITU601,
                         7: Colorspace.SMPTE240M, 9: Colorspace.BT2020,
                         10: Colorspace.BT2020, 4: Colorspace.FCC}.get(
                             ix.matrix, Colorspace.ITU709)
            full = ix.color_range == 2 or ix.pix_fmt.startswith("yuvj")
            src_range = ColorRange.JPEG if full else ColorRange.MPEG
        # planar GBR: each channel comes out contiguous for the table look-up
        out = self._reformatter.reformat(
            frame, format="gbrp16le" if deep else "gbrp", src_colorspace=src_space,
            src_color_range=src_range, dst_color_range=ColorRange.JPEG,
            interpolation=Interpolation.BILINEAR | Interpolation.ACCURATE_RND
            | Interpolation.FULL_CHR_H_INT)
        dtype = np.dtype("<u2") if deep else np.dtype(np.uint8)
        g, b, r = (np.frombuffer(p, dtype).reshape(p.height, -1)[:, :p.width]
                   for p in out.planes)
        return [r, g, b]


def code_tables(config: str, src: str, dst: str, dtype) -> np.ndarray | None:
    """``(3, levels)`` float32: OCIO's ``src`` -> ``dst`` value of every code value
    of ``dtype`` (uint8: 256, uint16: 65536) per channel, or None when the transform
    mixes channels (then every pixel goes through OCIO).

    A per-channel transform (a transfer function between spaces of the same
    primaries) gives, for each pixel, the value OCIO gives for its code: a table of
    all the codes is the same conversion at a table look-up per pixel instead of
    OCIO's per-pixel arithmetic (8 times faster on a 960x540 frame).
    """
    levels = int(np.iinfo(dtype).max) + 1
    key = (config, src, dst, levels)
    with _OCIO_LOCK:
        table = _TABLES.get(key, False)
    if table is not False:
        return table
    if src == RAW:
        table = np.tile(np.arange(levels, dtype=np.float32) / np.float32(levels - 1),
                        (3, 1))
    else:
        proc = ocio_processor(config, src, dst)
        cfg = ocio_config(config)
        import PyOpenColorIO as ocio
        processor = cfg.getProcessor(check_colorspace(config, src),
                                     check_colorspace(config, dst))
        # the unoptimised processor reports the identity matrices of the config's
        # reference-space hops as crosstalk; the optimised one knows they cancel
        if processor.getOptimizedProcessor(
                ocio.OPTIMIZATION_DEFAULT).hasChannelCrosstalk():
            table = None
        else:
            ramp = np.arange(levels, dtype=np.float32) / np.float32(levels - 1)
            rgb = np.ascontiguousarray(np.repeat(ramp[:, None], 3, axis=1))
            proc.applyRGB(rgb)
            table = np.ascontiguousarray(rgb.T)
    if table is not None:
        table.setflags(write=False)
    with _OCIO_LOCK:
        _TABLES[key] = table
    return table


_TABLES: dict = {}


def codes_to_linear(planes, config: str, src: str,
                    dst: str = SCENE_LINEAR) -> list[np.ndarray]:
    """R, G, B planes (float32, contiguous) of integer R, G, B code ``planes``
    converted from ``src`` (``raw``: code / max) to ``dst`` by OpenColorIO."""
    dtype = planes[0].dtype
    table = code_tables(config, src, dst, dtype)
    if table is not None:
        return [np.take(table[c], planes[c]) for c in range(3)]
    # divided like the tables' ramps, so both paths see the same input values
    rgb = np.stack(planes, axis=-1).astype(np.float32)
    rgb /= np.float32(np.iinfo(dtype).max)
    ocio_processor(config, src, dst).applyRGB(rgb)
    return [np.ascontiguousarray(rgb[:, :, c]) for c in range(3)]


_DECODERS: dict[tuple[int, str], VideoDecoder] = {}
_DECODERS_LOCK = threading.Lock()


def decoder_for(index: VideoIndex) -> VideoDecoder:
    """This process's decoder of ``index.path`` (created on first use; a forked or
    spawned worker gets its own, never its parent's open file)."""
    key = (os.getpid(), index.path)
    with _DECODERS_LOCK:
        dec = _DECODERS.get(key)
        if dec is None or dec.index != index:
            if dec is not None:
                dec.close()
            dec = VideoDecoder(index)
            _DECODERS[key] = dec
        return dec


def close_decoders() -> None:
    """Close every decoder of this process (tests; a changed file on disk)."""
    with _DECODERS_LOCK:
        for key, dec in list(_DECODERS.items()):
            if key[0] == os.getpid():
                dec.close()
            del _DECODERS[key]


# ============================================================================ timecode


def _nominal_fps(fps: Fraction | None) -> int:
    return max(1, round(float(fps))) if fps else 24


def timecode_offset(timecode: str, frames: int, fps: Fraction | None) -> str:
    """``timecode`` advanced by ``frames`` frames at ``fps`` (SMPTE; drop-frame
    counting, ``;`` separator, for 29.97/59.94 as written)."""
    from .exr import parse_timecode
    h, m, s, f, drop = parse_timecode(timecode)
    base = _nominal_fps(fps)
    if drop:
        dropped = 2 * max(1, base // 30)
        total_minutes = 60 * h + m
        count = ((3600 * h + 60 * m + s) * base + f
                 - dropped * (total_minutes - total_minutes // 10))
        count += frames
        per_10min = 10 * 60 * base - 9 * dropped
        per_min = 60 * base - dropped
        d, r = divmod(count, per_10min)
        extra = 0 if r < dropped else dropped * ((r - dropped) // per_min)
        count += dropped * 9 * d + extra
    else:
        count = (3600 * h + 60 * m + s) * base + f + frames
    count %= 24 * 3600 * base
    ff = count % base
    ss = count // base
    return (f"{ss // 3600:02d}:{(ss // 60) % 60:02d}:{ss % 60:02d}"
            f"{';' if drop else ':'}{ff:02d}")


# ============================================================================ reader


class VideoReader:
    """``compute_frame`` of the :class:`Frames` of a video (module doc).

    A plain class holding only the index and the names, so it pickles to worker
    processes; the open container is found (or opened) per process by
    :func:`decoder_for`.
    """

    def __init__(self, index: VideoIndex, first_frame: int, colorspace: str,
                 config: str, metadata: dict):
        self.index = index
        self.first_frame = int(first_frame)
        self.colorspace = colorspace
        self.config = config
        self.metadata = dict(metadata)

    def __call__(self, n: int) -> Image:
        n = int(n)
        k = n - self.first_frame
        ix = self.index
        if not 0 <= k < ix.n_frames:
            damaged = f"; the file is damaged: {ix.damage}" if ix.damage else ""
            raise _err(ix.path, n, f"past the end of the video (frames "
                       f"{self.first_frame}-{self.first_frame + ix.n_frames - 1})"
                       f"{damaged}")
        dec = decoder_for(ix)
        with dec.lock:
            planes = dec.codes(k, n)
        pixels = {}
        for name, ch in zip("RGB", codes_to_linear(planes, self.config, self.colorspace)):
            ch.setflags(write=False)
            pixels[name] = ch
        alpha = np.ones(planes[0].shape, np.float32)
        alpha.setflags(write=False)
        pixels["A"] = alpha
        meta = self.metadata
        if "timeCode" in meta:
            meta = dict(meta, timeCode=timecode_offset(meta["timeCode"], k, ix.fps))
        return Image(pixels, meta)


class VideoFrames(Frames):
    """The Frames of a video: a frame outside it is refused naming the file."""

    def frame(self, n: int) -> Image:
        if int(n) not in self:
            reader = self._compute
            return reader(int(n))       # raises naming path and frame
        return super().frame(n)


def resolve_colorspace(index: VideoIndex, colorspace: str | None, config: str) -> str:
    """The colour space the pixels are read as: ``colorspace`` if given (checked
    against ``config``, ``raw`` kept), else the one the stream's tags name."""
    if colorspace in (None, "", "auto"):
        return check_colorspace(config, colorspace_from_tags(index.primaries, index.trc))
    if colorspace == RAW:
        return RAW
    return check_colorspace(config, colorspace, "colorspace")


def video_metadata(index: VideoIndex, colorspace: str) -> dict[str, Any]:
    """The Frames metadata of a video, under the EXR reader's names."""
    meta: dict[str, Any] = {"displayWindow": [0, 0, index.width, index.height],
                            "PixelAspectRatio": float(index.pixel_aspect),
                            "nodegraph:colorspace": colorspace}
    if index.fps:
        meta["framesPerSecond"] = [index.fps.numerator, index.fps.denominator]
    if index.timecode:
        from .exr import parse_timecode
        try:
            parse_timecode(index.timecode)
            meta["timeCode"] = index.timecode
        except ValueError:
            pass     # a timecode the EXR header could not hold; not carried
    return meta


def read_video(path: str, first_frame: int = 1, colorspace: str | None = None,
               config: str = DEFAULT_CONFIG, index: VideoIndex | None = None) -> Frames:
    """A lazy :class:`Frames` of the video ``path`` (module doc).

    Frame ``first_frame`` is the file's first frame.  ``colorspace`` names what the
    file's pixels are (None: from the stream's tags; ``raw``: no conversion).
    ``index`` (from :func:`probe_video`) skips the indexing when already known.
    """
    ext = os.path.splitext(path)[1].lower()
    if ext not in VIDEO_EXTENSIONS:
        raise _err(path, None, f"not a video file name (ReadVideo reads "
                   f"{', '.join(VIDEO_EXTENSIONS)})")
    if index is None:
        index = probe_video(path)
    space = resolve_colorspace(index, colorspace, config)
    meta = video_metadata(index, space)
    reader = VideoReader(index, first_frame, space, config, meta)
    frames = range(int(first_frame), int(first_frame) + index.n_frames)
    channels = [(c, "float") for c in "RGBA"]
    return VideoFrames(frames, channels, (0, 0, index.width, index.height), reader,
                       metadata=meta)
