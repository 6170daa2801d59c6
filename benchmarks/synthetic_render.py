"""Speed of SyntheticScene rendering against writing the same frame as EXR.

    python benchmarks/synthetic_render.py [--scene walker] [--width 1920 --height 1080]
        [--repeats 15] [--sequence 100]

Renders frames of the scene and writes each as a half-float, zip-compressed RGBA EXR
through OpenImageIO, interleaved (render, write, render, write, ...) so both see the
same machine load; prints the medians and their ratio.  With ``--sequence N`` it also
times rendering all N frames of a fresh scene (no writing), the wall time a plate costs.
"""

from __future__ import annotations

import argparse
import os
import statistics
import tempfile
import time

import numpy as np
import OpenImageIO as oiio

from nodegraph.nodes.synthetic import build_scene, frame_transforms, render_frame, scene_frames


def write_exr_half_zip(path: str, rgba: np.ndarray) -> None:
    h, w, c = rgba.shape
    spec = oiio.ImageSpec(w, h, c, oiio.HALF)
    spec.channelnames = ("R", "G", "B", "A")
    spec.attribute("compression", "zip")
    out = oiio.ImageOutput.create(path)
    if out is None or not out.open(path, spec):
        raise RuntimeError(oiio.geterror())
    if not out.write_image(rgba):
        raise RuntimeError(out.geterror())
    out.close()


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
    first = frames.frame(frames.frame_numbers[0]).rgba()    # background + texture tiles
    setup = time.perf_counter() - t0
    render, convert, write = [], [], []
    with tempfile.TemporaryDirectory() as tmp:
        path = os.path.join(tmp, "frame.exr")
        for n in frames.frame_numbers[1:args.repeats + 1]:
            t0 = time.perf_counter()
            image = frames.frame(n)
            t1 = time.perf_counter()
            rgba = image.rgba()             # the interleaved array a writer needs
            t2 = time.perf_counter()
            write_exr_half_zip(path, rgba)
            t3 = time.perf_counter()
            render.append(t1 - t0)
            convert.append(t2 - t1)
            write.append(t3 - t2)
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
    print(f"Image.rgba() for the writer (median):             "
          f"{statistics.median(convert) * 1e3:7.1f} ms")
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
