"""Footage in: video files read as scene-linear frames, and OpenColorIO conversions.

The decoding and the colour management live in :mod:`nodegraph.io.video`; here are
the per-frame colour conversion and the thin node classes.
"""

from __future__ import annotations

import numpy as np

from ..errors import NodegraphError
from ..graph.node import Input, Node, Output, Param
from ..graph.types import Frames, Image
from ..io import native_log, video
from ..io.video import DEFAULT_CONFIG, RAW, SCENE_LINEAR

native_log.quiet_opencv()


class ColorSpaceFrame:
    """``compute_frame`` converting the R, G, B channels of ``frames`` from ``src`` to
    ``dst`` with OpenColorIO; other channels pass unchanged.  A plain class, so the
    Frames pickles to worker processes (the OCIO processor is built per process)."""

    def __init__(self, frames: Frames, config: str, src: str, dst: str):
        self.frames = frames
        self.config = config
        self.src = src
        self.dst = dst

    def __call__(self, n: int) -> Image:
        img = self.frames.frame(n)
        rgb = img.stack([c for c in "RGB"], dtype=np.float32)
        out = video.convert_colorspace(rgb, self.config, self.src, self.dst)
        pixels = dict(img.pixels)
        for k, c in enumerate("RGB"):
            ch = np.ascontiguousarray(out[:, :, k])
            ch.setflags(write=False)
            pixels[c] = ch
        meta = dict(img.metadata)
        meta["nodegraph:colorspace"] = self.dst
        return Image(pixels, meta)


class ReadVideo(Node):
    """Read a video file (.mp4, .mov, .mkv, .avi) through PyAV, lazily and frame-exact.

    Frame n decodes from the nearest earlier key frame, never the whole file, and is
    the same picture sequential decoding gives, bit for bit.  Output is scene-linear
    Rec.709 float RGB with A = 1, converted by OpenColorIO from the file's colour
    space; frames per second, timecode and pixel aspect go into the metadata.
    """

    version = 2     # 2: damaged (truncated) files indexed up to the damage
    outputs = (Output("frames", Frames, "the video's frames, scene-linear float RGBA"),)
    params = (
        Param("path", "path", None, "video file (.mp4, .mov, .mkv, .avi)", required=True),
        Param("first_frame", "int", 1, "frame number of the video's first frame"),
        Param("colorspace", "str", None, "colour space of the file's pixels (an OCIO "
              "name of the studio config, e.g. 'sRGB Encoded Rec.709 (sRGB)'); unset: "
              "from the stream's colour tags, else sRGB; 'raw' keeps the code values"),
    )

    def compute(self, ctx):
        p = ctx.params
        path = p["path"]
        try:
            index = ctx.cached("index", lambda: video.probe_video(path))
            frames = video.read_video(path, p.get("first_frame", 1), p.get("colorspace"),
                                      DEFAULT_CONFIG, index=index)
        except video.ColorSpaceError as e:
            raise ctx.error(str(e)) from None
        return {"frames": frames}


class OCIOColorSpace(Node):
    """Convert the R, G, B channels of frames between two OpenColorIO colour spaces
    (other channels, such as alpha, pass unchanged)."""

    version = 1
    inputs = (Input("frames", Frames, "frames to convert"),)
    outputs = (Output("frames", Frames, "the converted frames (float RGB)"),)
    params = (
        Param("in", "str", "sRGB Encoded Rec.709 (sRGB)", "colour space of the input "
              "(a name or alias of the config)"),
        Param("out", "str", SCENE_LINEAR, "colour space of the output"),
        Param("config", "str", DEFAULT_CONFIG, "OpenColorIO config: a built-in "
              "(ocio://studio-config-latest, ocio://cg-config-latest, ocio://default) "
              "or a config file"),
    )

    def compute(self, ctx, frames):
        p = ctx.params
        try:
            src = video.check_colorspace(p["config"], p["in"], "param 'in': colour space")
            dst = video.check_colorspace(p["config"], p["out"],
                                         "param 'out': colour space")
        except NodegraphError as e:
            raise ctx.error(str(e)) from None
        if not set("RGB") <= set(frames.channel_names):
            raise ctx.error("its input lacks R, G or B (channels: "
                            f"{', '.join(frames.channel_names)})")
        channels = [(n, "float" if n in ("R", "G", "B") else t) for n, t in frames.channels]
        return {"frames": frames.derive(ColorSpaceFrame(frames, p["config"], src, dst),
                                        channels=channels,
                                        metadata={**frames.metadata,
                                                  "nodegraph:colorspace": dst})}


__all__ = ["ReadVideo", "OCIOColorSpace", "ColorSpaceFrame", "RAW"]
