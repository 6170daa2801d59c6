"""Source nodes: EXR image sequences and the project's data files, read from disk.

The reading itself lives in :mod:`nodegraph.io.exr` and :mod:`nodegraph.io.datafiles`;
here are the lazy sequence reader and the thin node classes.
"""

from __future__ import annotations

import bisect
import os
import warnings

import numpy as np

from ..errors import ImageIOError, NodegraphError
from ..graph.node import Node, Output, Param
from ..graph.types import (PIXEL_TYPES, Camera, Frames, Image, Pivots, Poses, Skeleton,
                           Tracks, pixel_type_of)
from ..io import datafiles
from ..io.exr import (find_frames, frame_path, has_frame_token, read_exr,
                      read_exr_header)

MISSING_MODES = ("error", "black", "hold")


class SequenceReader:
    """``compute_frame`` of a :class:`Frames` read from an EXR sequence.

    A plain class (not a closure) so the Frames pickles to worker processes.  Frame
    ``n`` reads ``frame_path(pattern, n)`` only.  Every frame must have the channels
    (names and pixel types) and display window of the sequence, which come from its
    first existing frame.  A missing frame is an error, black (zeros, the sequence's
    metadata) or the nearest earlier existing frame held (the nearest later one before
    the first), by ``missing``.
    """

    def __init__(self, pattern: str, channels, display_window, metadata: dict,
                 missing: str = "error", existing=(), node: str = ""):
        self.node = node          # "node 'plate' (ReadImages)", for messages
        self.pattern = pattern
        self.channels = tuple(channels)
        self.display_window = tuple(display_window)
        self.metadata = dict(metadata)
        self.missing = missing
        self.existing = tuple(sorted(existing))

    def _black(self) -> Image:
        w, h = self.display_window[2], self.display_window[3]
        pixels = {}
        for name, t in self.channels:
            a = np.zeros((h, w), PIXEL_TYPES[t])
            a.setflags(write=False)
            pixels[name] = a
        return Image(pixels, self.metadata)

    def _held_frame(self, n: int) -> int | None:
        if not self.existing:
            return None
        i = bisect.bisect_right(self.existing, n)
        return self.existing[i - 1] if i > 0 else self.existing[0]

    def read(self, n: int) -> Image:
        """Frame ``n`` as stored, checked against the sequence's channels and window."""
        path = frame_path(self.pattern, n)
        names = [c for c, _ in self.channels]
        # the data window as stored: Frames.frame crops to the display window for
        # every node but the overscan-aware ones (Stabilise, WriteImages)
        img = read_exr(path, n, channels=names, data_window=True)
        for name, t in self.channels:
            got = img.pixels[name].dtype
            if pixel_type_of(got) != t:
                raise ImageIOError(f"{path} (frame {n}): channel {name!r} is "
                                   f"{pixel_type_of(got)}, but {t} in the sequence's "
                                   "first frame")
        dw = img.metadata.get("displayWindow")
        if dw is not None and tuple(dw) != self.display_window:
            raise ImageIOError(f"{path} (frame {n}): display window {list(dw)} differs "
                               f"from the sequence's {list(self.display_window)}")
        return img

    def __call__(self, n: int) -> Image:
        n = int(n)
        path = frame_path(self.pattern, n)
        by = f" of {self.node}" if self.node else ""
        if os.path.exists(path):
            return self.read(n)
        if self.missing == "error":
            raise ImageIOError(f"{path} (frame {n}): missing frame{by}; render it, or "
                               "set the node's param 'missing' to 'hold' (the nearest "
                               "earlier frame) or 'black'")
        if self.missing == "black":
            warnings.warn(f"{path} (frame {n}): missing frame{by}, written black "
                          "(param 'missing' = 'black')")
            return self._black()
        held = self._held_frame(n)
        if held is None or not os.path.exists(frame_path(self.pattern, held)):
            raise ImageIOError(f"{path} (frame {n}): missing frame{by}, and no frame of "
                               f"{self.pattern} to hold")
        warnings.warn(f"{path} (frame {n}): missing frame{by}; holding frame {held} "
                      "(param 'missing' = 'hold')")
        return self.read(held)


def read_sequence(pattern: str, first: int | None = None, last: int | None = None,
                  missing: str = "error", node: str = "") -> Frames:
    """A lazy :class:`Frames` of the EXR sequence ``pattern``.

    Frames ``first..last`` (inclusive); each bound defaults to the first/last frame on
    disk.  Only the header of the first existing frame is read now (channels, display
    window, metadata); each frame's pixels are read when asked for.
    """
    if missing not in MISSING_MODES:
        raise ValueError(f"missing must be one of {MISSING_MODES}, got {missing!r}")
    if not has_frame_token(pattern):
        raise ImageIOError(f"{pattern}: the path has no frame number token (write e.g. "
                           "name.####.exr or name.%04d.exr)")
    on_disk = find_frames(pattern)
    if (first is None or last is None) and not on_disk:
        raise ImageIOError(f"{pattern}: no frames found on disk")
    lo = on_disk[0] if first is None else int(first)
    hi = on_disk[-1] if last is None else int(last)
    if hi < lo:
        raise ImageIOError(f"{pattern}: last frame {hi} is before first frame {lo}")
    frames = list(range(lo, hi + 1))
    existing = [f for f in on_disk if lo <= f <= hi]
    if not existing:
        raise ImageIOError(f"{pattern}: no frame of {lo}-{hi} exists on disk "
                           f"(missing frame {lo})")
    # a missing frame is not refused here: a farm task rendering other frames must
    # not fail because of it; it raises (naming path and frame) when it is read
    header = read_exr_header(frame_path(pattern, existing[0]), existing[0])
    reader = SequenceReader(pattern, header.channels, header.display_window,
                            header.metadata, missing, existing, node)
    return Frames(frames, header.channels, header.display_window, reader,
                  metadata=header.metadata)


class ReadImages(Node):
    """Read an OpenEXR image sequence, lazily: each frame is read when asked for.

    Channels keep their names and pixel types (half, float, uint); pixels come in the
    display window (data outside cropped, missing data 0), while the overscan (a data
    window reaching past the display window) is kept for the nodes that use it
    (Stabilise, WriteImages).  The channel list, display
    window and metadata (frames per second, pixel aspect, timecode, other attributes)
    come from the first existing frame.
    """

    version = 1
    outputs = (Output("frames", Frames, "the image sequence, one lazy frame per number"),)
    params = (
        Param("path", "path", None, "sequence pattern: name.####.exr or name.%04d.exr",
              required=True),
        Param("first", "int", None, "first frame (default: the first frame on disk)"),
        Param("last", "int", None, "last frame (default: the last frame on disk)"),
        Param("missing", "str", "error", "a frame missing on disk: error, black (zeros), or "
              "hold the nearest earlier frame on disk (the first one, before it)",
              choices=MISSING_MODES),
    )

    def compute(self, ctx):
        p = ctx.params
        where = f"node '{ctx.node_id}' ({ctx.node_type})"
        try:
            return {"frames": read_sequence(p["path"], p.get("first"), p.get("last"),
                                            p.get("missing", "error"), node=where)}
        except ImageIOError as e:
            raise ImageIOError(f"{where}: {e}") from None


class _ReadDataFile(Node, register=False):
    """A source reading one of the project's data files: ``read(path)`` gives its one
    output."""

    version = 1
    read = None  # staticmethod(path) -> value, set by each subclass

    def compute(self, ctx):
        return {self.outputs[0].name: type(self).read(ctx.params["path"])}


class ReadTracks(_ReadDataFile):
    """Read tracked polygons from a ``*.tracks.json`` file."""

    outputs = (Output("tracks", Tracks, "tracked polygons per feature and frame"),)
    params = (Param("path", "path", None, "tracks file (*.tracks.json)", required=True),)
    read = staticmethod(datafiles.read_tracks)


class ReadSkeleton(_ReadDataFile):
    """Read an articulated structure from a ``*.skeleton.json`` file."""

    outputs = (Output("skeleton", Skeleton, "the forest of joints and feature references"),)
    params = (Param("path", "path", None, "skeleton file (*.skeleton.json)", required=True),)
    read = staticmethod(datafiles.read_skeleton)


class ReadPivots(_ReadDataFile):
    """Read pivot estimates from a ``*.pivots.json`` file."""

    outputs = (Output("pivots", Pivots, "pivot and quality terms per ordered pair"),)
    params = (Param("path", "path", None, "pivots file (*.pivots.json)", required=True),)
    read = staticmethod(datafiles.read_pivots)


class ReadCamera(_ReadDataFile):
    """Read the camera's image motion from a ``*.camera.json`` file."""

    outputs = (Output("camera", Camera, "per frame the plate -> reference homography"),)
    params = (Param("path", "path", None, "camera file (*.camera.json)", required=True),)
    read = staticmethod(datafiles.read_camera)

    def compute(self, ctx):
        # the file's error (naming file and frame) on one line with the node's name
        try:
            return super().compute(ctx)
        except NodegraphError as e:
            raise ctx.error(str(e)) from None


class ReadPoses(Node):
    """Read pose vectors from a ``*.poses.csv`` file and the skeleton they belong to."""

    version = 1
    outputs = (Output("poses", Poses, "pose vector per frame, labelled by the skeleton"),)
    params = (
        Param("path", "path", None, "poses file (*.poses.csv)", required=True),
        Param("skeleton", "path", None, "skeleton file (*.skeleton.json) the poses "
              "belong to", required=True),
    )

    def compute(self, ctx):
        return {"poses": datafiles.read_poses(ctx.params["path"], ctx.params["skeleton"])}
