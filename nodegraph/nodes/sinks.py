"""Sink nodes: EXR sequences (with resume), stills, and the project's data files.

Every file is written atomically (temporary file in the same folder, then rename), so
an interrupted run never leaves a half-written output.  ``WriteImages`` stamps each
frame with ``nodegraph:graph``, ``nodegraph:node`` and ``nodegraph:hash``; a frame whose
file already carries the hash it would be written with is skipped (resume), unless the
run is forced.
"""

from __future__ import annotations

import os

import numpy as np

from ..graph.node import FrameSink, Input, Node, Param
from ..graph.types import Camera, Frames, Image, Pivots, Poses, Skeleton, Tracks, hash_values
from ..io import datafiles
from ..io.exr import (COMPRESSIONS, PREVIEW_EXTENSIONS, frame_path, has_frame_token,
                      read_output_hash, write_exr, write_image, write_preview)


def _frame_pattern(value: str) -> None:
    """Param check: an output sequence pattern has a frame-number token."""
    if not has_frame_token(value):
        raise ValueError(f"{value!r} has no frame number token (write e.g. out.####.exr)")


def _preview_pattern(value: str) -> None:
    """Param check: a preview pattern has a frame token and a .png/.jpg extension."""
    _frame_pattern(value)
    if os.path.splitext(value)[1].lower() not in PREVIEW_EXTENSIONS:
        raise ValueError(f"{value!r}: previews are .png, .jpg or .jpeg")


def _still_path(value: str) -> None:
    """Param check: a still's path ends in .exr, .png, .jpg or .jpeg."""
    if os.path.splitext(value)[1].lower() not in (".exr",) + PREVIEW_EXTENSIONS:
        raise ValueError(f"{value!r}: a still is written as .exr, .png, .jpg or .jpeg")


def _sequence_path(value: str) -> None:
    """Param check: a sequence pattern has a frame token and an .exr, .png or .jpg
    extension."""
    _frame_pattern(value)
    if os.path.splitext(value)[1].lower() not in (".exr",) + PREVIEW_EXTENSIONS:
        raise ValueError(f"{value!r}: write .exr frames, or .png/.jpg previews only")


#: WriteImages' choice of pixel type for colour and mattes
OUTPUT_PIXEL_TYPES = ("half", "float")
#: OpenEXR's standard colour and alpha channel names (a layer's are ``layer.R``...)
COLOUR_CHANNELS = frozenset({"R", "G", "B", "A", "Y", "RY", "BY", "AR", "AG", "AB"})
#: the largest finite half: colour beyond it is clamped there, not made infinite
HALF_MAX = float(np.finfo(np.float16).max)


def is_colour_or_matte(name: str) -> bool:
    """Colour, alpha or a matte: the channel's last dot-separated part is one of
    OpenEXR's colour/alpha names, or names a matte (``subject.matte``)."""
    last = name.rsplit(".", 1)[-1]
    return last in COLOUR_CHANNELS or "matte" in last.lower()


def written_pixel_type(name: str, pixel_type: str, requested: str) -> str:
    """The pixel type WriteImages writes channel ``name`` (of type ``pixel_type``) in.

    Colour and mattes take ``requested`` (half by default: a compositor's colour needs
    no more, and it halves the files); every other channel keeps its own type, since
    depth, positions, motion vectors and ids need float or uint precision (a depth of
    2049 is 2048 in half, an id above 2048 is another id)."""
    if pixel_type == "uint" or not is_colour_or_matte(name):
        return pixel_type
    return requested


def output_pixels(image: Image, channels: dict, requested: str) -> tuple[Image, dict]:
    """``image`` with its colour and mattes in ``requested`` (finite values beyond the
    half range clamped to it), and the channel types to write it with."""
    types = {n: written_pixel_type(n, channels.get(n, "float"), requested)
             for n in image.pixels}
    pixels = {}
    for n, a in image.pixels.items():
        if types[n] == "half" and np.asarray(a).dtype != np.float16:
            a = np.clip(a, -HALF_MAX, HALF_MAX).astype(np.float16)   # NaN stays NaN
        pixels[n] = a
    return Image(pixels, image.metadata, data_window=image.data_window), types


def output_frame_hash(frames: Frames, frame: int, params_hash: str) -> str:
    """The hash stamped into output frame ``frame``: the input frame's hash (what that
    frame uses) and the writing node's own (type, version, params: a change of
    compression or path rewrites every frame; an upstream edit only the frames it
    changes)."""
    return hash_values(frames.frame_hash(frame), params_hash)


def write_sequence_frame(frames: Frames, frame: int, pattern: str, compression: str,
                         params_hash: str, stamp: dict, force: bool = False,
                         preview: str | None = None, pixel_type: str = "half") -> str:
    """Write frame ``frame`` of ``frames`` to ``pattern``; ``"written"`` or ``"skipped"``.

    Skipped when the existing file carries the same hash (and its preview exists) and
    ``force`` is false.  The header carries the sequence's metadata, then the frame's
    own (its timecode), then ``stamp`` (``nodegraph:graph``/``nodegraph:node``).  A
    ``.png``/``.jpg`` pattern writes the 8-bit sRGB preview alone, stamped likewise.
    """
    path = frame_path(pattern, frame)
    ppath = frame_path(preview, frame) if preview else None
    h = output_frame_hash(frames, frame, params_hash)
    if not force and read_output_hash(path) == h and (ppath is None or os.path.exists(ppath)):
        return "skipped"
    img = frames.frame(frame, overscan=True)
    if os.path.splitext(pattern)[1].lower() in PREVIEW_EXTENSIONS:
        write_preview(path, img.in_window(frames.display_window), frame=frame, hash=h)
        return "written"
    meta = {**frames.metadata, **img.metadata, **stamp}
    out, types = output_pixels(img, dict(frames.channels), pixel_type)
    write_exr(path, out, display_window=frames.display_window, compression=compression,
              metadata=meta, hash=h, channel_types=types, frame=frame)
    if ppath:
        write_preview(ppath, img.in_window(frames.display_window), frame=frame)
    return "written"


class WriteImages(FrameSink):
    """Write an image sequence as OpenEXR files, one atomic write per frame, or as
    8-bit sRGB PNG/JPEG previews only (a ``.png``/``.jpg`` path).

    Colour, alpha and mattes are written as ``pixel_type`` (half unless float is asked
    for); other channels keep their pixel type (depth, positions, ids: float or uint).
    The data window is the display window, grown to hold a frame's overscan where it
    has one (a stabilised plate keeps every pixel); the plate's metadata is carried
    (frames per second, pixel aspect, timecode, other attributes) and each frame is
    stamped with the graph, node and frame hash.  Frames whose file already carries
    that hash are skipped (resume) unless ``--force``.  Optionally writes an sRGB
    PNG/JPEG preview per EXR frame.
    """

    version = 2
    inputs = (Input("frames", Frames, "the image sequence to write"),)
    params = (
        Param("path", "path", None, "output pattern: name.####.exr or name.%04d.exr "
              "(name.####.png or .jpg: 8-bit sRGB previews only)", required=True,
              validate=_sequence_path),
        Param("compression", "str", "zip", "EXR compression", choices=COMPRESSIONS),
        Param("preview", "path", None, "optional preview pattern (name.####.png or "
              ".jpg), 8-bit sRGB", validate=_preview_pattern),
        Param("pixel_type", "str", "half", "pixel type of colour, alpha and mattes "
              "(other channels keep theirs)", choices=OUTPUT_PIXEL_TYPES),
    )

    # path and preview already hold a frame token: their params' validate checks it
    # whenever the graph is built, changed or loaded
    def frames_to_write(self, ctx, frames):
        p = ctx.params
        if p.get("preview") and os.path.splitext(p["path"])[1].lower() in PREVIEW_EXTENSIONS:
            raise ctx.error(f"param 'path' {p['path']!r} already writes previews: "
                            "unset param 'preview', or write .exr frames")
        return list(frames.frame_numbers)

    def write_frame(self, ctx, frame, frames):
        return write_sequence_frame(frames, frame, ctx.params["path"],
                                    ctx.params["compression"], ctx.params_hash,
                                    dict(ctx.metadata), force=ctx.force,
                                    preview=ctx.params.get("preview"),
                                    pixel_type=ctx.params["pixel_type"])


class WriteImage(Node):
    """Write one still as OpenEXR, PNG or JPEG, by the path's extension.

    EXR keeps each channel's pixel type and the metadata, stamped with graph, node and
    hash; PNG/JPEG are 8-bit previews through the sRGB view transform.
    """

    version = 1
    inputs = (Input("image", Image, "the still to write"),)
    params = (
        Param("path", "path", None, "output file: .exr, .png, .jpg or .jpeg",
              required=True, validate=_still_path),
        Param("compression", "str", "zip", "EXR compression (ignored for PNG/JPEG)",
              choices=COMPRESSIONS),
    )

    def compute(self, ctx, image):
        # write_image dispatches by extension; a PNG/JPEG preview ignores the EXR args
        write_image(ctx.params["path"], image, compression=ctx.params["compression"],
                    metadata={**image.metadata, **ctx.metadata}, hash=ctx.node_hash)
        return {}


class _WriteDataFile(Node, register=False):
    """A sink writing its one input to one of the project's data files with
    ``write(path, value)``."""

    version = 1
    write = None  # staticmethod(path, value), set by each subclass

    def compute(self, ctx, **inputs):
        type(self).write(ctx.params["path"], inputs[self.inputs[0].name])
        return {}


class WriteTracks(_WriteDataFile):
    """Write tracked polygons to a ``*.tracks.json`` file."""

    inputs = (Input("tracks", Tracks, "tracked polygons to write"),)
    params = (Param("path", "path", None, "output file (*.tracks.json)", required=True),)
    write = staticmethod(datafiles.write_tracks)


class WriteSkeleton(_WriteDataFile):
    """Write an articulated structure to a ``*.skeleton.json`` file."""

    inputs = (Input("skeleton", Skeleton, "the structure to write"),)
    params = (Param("path", "path", None, "output file (*.skeleton.json)", required=True),)
    write = staticmethod(datafiles.write_skeleton)


class WritePivots(_WriteDataFile):
    """Write pivot estimates to a ``*.pivots.json`` file.

    The per-interval estimates, weights and angles are kept, so PlotPivots can be fed
    from the file through ReadPivots.
    """

    inputs = (Input("pivots", Pivots, "pivot estimates to write"),)
    params = (Param("path", "path", None, "output file (*.pivots.json)", required=True),)
    write = staticmethod(datafiles.write_pivots)


class WritePoses(_WriteDataFile):
    """Write pose vectors to a ``*.poses.csv`` file.

    Columns: ``frame``, ``source_time`` when re-timed, then the pose labels.  Reading
    it back needs the skeleton file too (WriteSkeleton).
    """

    inputs = (Input("poses", Poses, "pose vectors to write"),)
    params = (Param("path", "path", None, "output file (*.poses.csv)", required=True),)
    write = staticmethod(datafiles.write_poses)


class WriteCamera(_WriteDataFile):
    """Write the camera's image motion to a ``*.camera.json`` file (null where a frame
    was not registered)."""

    inputs = (Input("camera", Camera, "the camera to write"),)
    params = (Param("path", "path", None, "output file (*.camera.json)", required=True),)
    write = staticmethod(datafiles.write_camera)
