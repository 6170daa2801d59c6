"""Tiny node types for engine tests: they count their calls."""

from __future__ import annotations

import json
import os
from collections import Counter

import numpy as np

from nodegraph.graph.node import FrameSink, Input, Node, Output, Param
from nodegraph.graph.types import Frames, Image, TimeMap

CALLS: Counter = Counter()
FRAME_CALLS: list[int] = []


class TestRamp(Node):
    """A TimeMap ramp (test node)."""
    inputs = ()
    outputs = (Output("timemap", TimeMap, "the ramp"),)
    params = (Param("length", "int", 10, "number of frames", min=1, max=10000),
              Param("first", "int", 1, "first frame"))

    def compute(self, ctx, **_):
        CALLS["TestRamp"] += 1
        f = np.arange(ctx.params["first"], ctx.params["first"] + ctx.params["length"])
        return {"timemap": TimeMap(f, f.astype(float))}


class TestScale(Node):
    """Scale a TimeMap's times (test node)."""
    inputs = (Input("timemap", TimeMap, "input"),)
    outputs = (Output("timemap", TimeMap, "scaled"),)
    params = (Param("factor", "float", 2.0, "scale factor", min=-100, max=100),
              Param("mode", "str", "mul", "how", choices=("mul", "add")))

    def compute(self, ctx, timemap):
        CALLS["TestScale"] += 1
        k = ctx.params["factor"]
        t = timemap.times * k if ctx.params["mode"] == "mul" else timemap.times + k
        return {"timemap": TimeMap(timemap.frames, t)}


class TestWriteJSON(Node):
    """Write a TimeMap's times as JSON (test sink)."""
    inputs = (Input("timemap", TimeMap, "input"),)
    outputs = ()
    params = (Param("path", "path", "out.json", "output file"),)

    def compute(self, ctx, timemap):
        CALLS["TestWriteJSON"] += 1
        os.makedirs(os.path.dirname(ctx.params["path"]), exist_ok=True)
        with open(ctx.params["path"], "w") as f:
            json.dump(timemap.times.tolist(), f)
        return {}


class TestFrameSource(Node):
    """Frames whose pixels are the frame number (test node)."""
    inputs = (Input("timemap", TimeMap, "which frames", optional=True),)
    outputs = (Output("frames", Frames, "the frames"),)
    params = (Param("length", "int", 100, "frames", min=1),)

    def compute(self, ctx, timemap=None):
        CALLS["TestFrameSource"] += 1
        frames = (timemap.frames if timemap is not None
                  else np.arange(1, ctx.params["length"] + 1))

        def frame(n):
            FRAME_CALLS.append(n)
            return Image({"R": np.full((4, 6), n, np.float32)})

        return {"frames": Frames(frames, [("R", "float")], (0, 0, 6, 4), frame)}


class TestWriteFrames(FrameSink):
    """Write each frame's mean as a text file (test frame sink)."""
    inputs = (Input("frames", Frames, "input"),)
    outputs = ()
    params = (Param("path", "path", "frames/f.####.txt", "output pattern"),)

    def frames_to_write(self, ctx, frames):
        return list(frames.frame_numbers)

    def write_frame(self, ctx, n, frames):
        path = ctx.params["path"].replace("####", f"{n:04d}")
        h = frames.frame_hash(n)
        if os.path.exists(path) and not ctx.force:
            with open(path) as f:
                if f.read().split()[1] == h:
                    return "skipped"
        os.makedirs(os.path.dirname(path), exist_ok=True)
        tmp = f"{path}.{os.getpid()}.tmp"
        with open(tmp, "w") as f:
            f.write(f"{float(frames.frame(n).pixels['R'].mean())} {h}\n")
        os.replace(tmp, path)
        return "written"


class TestDieOnce(Node):
    """Pass frames through; the first time frame ``frame`` is computed (no ``marker``
    file yet) the process dies on the spot, as a worker killed by the OOM killer would
    (test node: use only on a Dask cluster, never in the test process)."""
    inputs = (Input("frames", Frames, "input"),)
    outputs = (Output("frames", Frames, "the same frames"),)
    params = (Param("marker", "path", "died.marker", "file created just before dying",
                    must_exist=False),
              Param("frame", "int", 1, "the frame that kills its process once"))

    def compute(self, ctx, frames):
        marker, fatal = ctx.params["marker"], ctx.params["frame"]

        def frame(n):
            if n == fatal and not os.path.exists(marker):
                with open(marker, "w") as f:
                    f.write(str(os.getpid()))
                os._exit(1)
            return frames.frame(n)

        return {"frames": frames.derive(frame)}


class TestPassFrames(Node):
    """Hand on the input frames object itself (test node)."""
    inputs = (Input("frames", Frames, "input"),)
    outputs = (Output("frames", Frames, "the very same object"),)
    params = (Param("note", "str", "", "changes the hash only"),)

    def compute(self, ctx, frames):
        return {"frames": frames}


class TestFailFrame(Node):
    """Pass frames through; frame ``frame`` is a user error, each attempt logged to
    ``log`` (test node)."""
    inputs = (Input("frames", Frames, "input"),)
    outputs = (Output("frames", Frames, "the same frames"),)
    params = (Param("log", "path", "attempts.log", "one line per attempt at the frame",
                    must_exist=False),
              Param("frame", "int", 1, "the frame that fails"))

    def compute(self, ctx, frames):
        log, bad = ctx.params["log"], ctx.params["frame"]
        err = ctx.error

        def frame(n):
            if n == bad:
                with open(log, "a") as f:
                    f.write(f"{os.getpid()}\n")
                raise err(f"frame {n} cannot be made")
            return frames.frame(n)

        return {"frames": frames.derive(frame)}


# ----------------------------------------------------------------- test graphs


def ramp_chain(tmp_path, factor=2.0):
    """Saved graph ramp -> scale -> write (times.json); returns (graph, path)."""
    from nodegraph.graph.graph import Graph
    g = Graph()
    a = g.add("TestRamp", id="ramp", length=5)
    b = g.add("TestScale", id="scale", factor=factor)
    c = g.add("TestWriteJSON", id="write", path="out/times.json")
    g.connect(a, "timemap", b, "timemap")
    g.connect(b, "timemap", c, "timemap")
    return g, g.save(str(tmp_path / "chain.json"))


def frame_chain(tmp_path, length=100):
    """Saved graph src -> out (frames/f.####.txt); returns (graph, path)."""
    from nodegraph.graph.graph import Graph
    g = Graph()
    s = g.add("TestFrameSource", id="src", length=length)
    w = g.add("TestWriteFrames", id="out", path="frames/f.####.txt")
    g.connect(s, "frames", w, "frames")
    return g, g.save(str(tmp_path / "frames.json"))
