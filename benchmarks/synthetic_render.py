"""Speed of SyntheticScene rendering against writing the same frame as EXR.

    python benchmarks/synthetic_render.py [--scene walker] [--width 1920 --height 1080]
        [--repeats 15] [--sequence 100]

Renders frames of the scene and writes each as a half-float, zip-compressed RGBA EXR
with the sinks' writer (``nodegraph.io.exr.write_exr``, OpenImageIO), interleaved (render, write, render, write, ...) so both see the
same machine load; prints the medians and their ratio.  With ``--sequence N`` it also
times rendering all N frames of a fresh scene (no writing), the wall time a plate costs.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

import OpenImageIO as oiio

from nodegraph.io.exr import write_exr
from nodegraph.nodes.synthetic import build_scene, frame_transforms, render_frame, scene_frames

HALF = {c: "half" for c in "RGBA"}


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default="walker")
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--height", type=int, default=1080)
    ap.add_argument("--repeats", type=int, default=15)
    ap.add_argument("--sequence", type=int, default=100)
    args = ap.parse_args(argv)

    model = build_scene(args.scene, length=max(args.repeats + 1, 2), width=args.width,
                        height=args.height)
    frames = scene_frames(model)
    t0 = time.perf_counter()
    frames.frame(frames.frame_numbers[0])       # background + texture tiles too
    setup = time.perf_counter() - t0
    render, write = [], []
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "frame.exr")
        for n in frames.frame_numbers[1:args.repeats + 1]:
            t0 = time.perf_counter()
            image = frames.frame(n)
            t1 = time.perf_counter()
            # as a sink writes it, less the fsync (a disk's figure, not the writer's)
            write_exr(path, image, compression="zip", channel_types=HALF, fsync=False)
            t2 = time.perf_counter()
            render.append(t1 - t0)
            write.append(t2 - t1)
        size = os.path.getsize(path)
    # the alternative: evaluate the procedural texture at every inverse-mapped pixel
    exact = []
    for n in frames.frame_numbers[1:6]:
        tf = frame_transforms(model, model.values[frames.frame_numbers.index(n)])
        t0 = time.perf_counter()
        render_frame(model, tf, exact=True)
        exact.append(time.perf_counter() - t0)
    r, w = statistics.median(render), statistics.median(write)
    print(f"{args.scene} {args.width}x{args.height}, {len(render)} frames, "
          f"{oiio.get_int_attribute('threads')} OIIO threads")
    print(f"first frame (background and texture tiles too): {setup * 1e3:7.1f} ms")
    print(f"render (median):                                  {r * 1e3:7.1f} ms")
    print(f"EXR write half/zip (median, {size / 1e6:.1f} MB):         {w * 1e3:7.1f} ms")
    print(f"render with exact texture evaluation (median):   {statistics.median(exact) * 1e3:7.1f} ms")
    print(f"render / write:                                   {r / w:7.2f}")
    if args.sequence:
        model = build_scene(args.scene, length=args.sequence, width=args.width,
                            height=args.height, seed=1)
        frames = scene_frames(model)
        t0 = time.perf_counter()
        for n in frames.frame_numbers:
            frames.frame(n)
        wall = time.perf_counter() - t0
        print(f"{args.sequence} frames rendered (build excluded): {wall:.2f} s "
              f"({wall / args.sequence * 1e3:.1f} ms/frame)")


if __name__ == "__main__":
    main()
