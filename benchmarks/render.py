"""Speed of re-synthesis: Retexture -> WriteImages against ReadImages -> WriteImages.

The walker of SyntheticScene at 1920x1080 is written once as an RGBA half zip plate;
the analysis (pivots, structure, pose fit, exaggeration x2, background plate) runs once
and stays cached.  Then two graphs' sinks are run over the same frames, interleaved
(plain, polygons, matte, plain, ...) so machine noise hits them alike:

    plain      ReadImages -> WriteImages                      (zip)
    polygons   ReadImages -> Retexture(mode=polygons) -> WriteImages   (zip), same plate
    matte      ReadImages -> Retexture(mode=matte) -> WriteImages      (zip), same plate

Printed: seconds per frame of each (median over the repeats, wall clock and this
process's CPU time), their ratios (goals: mode="polygons" at most 3x plain;
mode="matte" at most 2x mode="polygons", issue 15), and what
Retexture reads: the source rows it takes texture from per output frame, and the plate
frames it actually reads (each row's feature textures are cut once and cached).  Each
pass builds its Retexture afresh, so its caches start cold: longer passes (--frames)
amortise the reads as a farm chunk would.

    python benchmarks/render.py [--length 48] [--frames 16] [--repeats 3]

Measured 2026-12-13 (2 cores shared with other jobs, load 3.6-4.9), defaults: plain
0.17-0.28 s/frame wall (0.17-0.20 CPU), retexture 0.44-0.59 s/frame wall (0.36-0.46
CPU); ratio 2.1-2.5 wall, 2.1-2.3 CPU; 28 source rows textured from per output frame,
3.6 plate frames read per output frame over 16 frames (43 distinct).

Measured 2026-12-15 (load 8.6, --frames 8 --repeats 3), Retexture version 2: polygons
1.01 s/frame wall (0.39 CPU), matte 1.61 wall (0.63 CPU); matte / polygons 1.60 wall,
1.63 CPU (goal <= 2, issue 15).

Measured 2026-12-17 (load 1.1, defaults), Retexture version 12 against version 11 in
the same session: matte 1.014 against 1.016 s/frame wall (1.299 against 1.310 CPU),
unchanged; matte / polygons 2.00 and 2.11 wall (1.69, 1.79 CPU) against 1.91 (1.58):
mode="polygons" itself moved by 10% between the runs, so the wall ratio sits at the
goal within the machine's noise.

Measured 2026-12-16 (load 5.7, --frames 6 --repeats 2), Retexture version 5 (texel
alpha, attached matte, the key for every texture row): polygons 0.47 s/frame wall (0.42
CPU), matte 0.83 wall (0.78 CPU); matte / polygons 1.76 wall, 1.84 CPU.
Measured 2026-12-16 (same options), Retexture version 6: at defaults matte / polygons
1.98 CPU (0.845 / 0.427 s/frame; 2.33 wall under load; version 5 in the same session
1.91 CPU); with stretch_joints on (then always on) 3.51 CPU (1.59 s/frame matte).
Measured 2026-12-16 (load 1.2), Retexture version 9 (a chain end's matte may reach a
share of its length, taken only where its matte reaches the ``attached`` cut): matte /
polygons 1.68 and 2.10 CPU over two runs (matte 0.92-0.95 s/frame) against 1.52 for
version 7 in between (0.85 s/frame; polygons 0.45-0.56 s/frame over the three runs).
Version 8, which made every chain end's matte that long (its box 180 px wider round a
forearm at this size), was 2.67.
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import nodegraph as ng  # noqa: E402
from nodegraph.recipes import add_doll_analysis  # noqa: E402
from nodegraph.graph.types import Image  # noqa: E402
from nodegraph.io import exr  # noqa: E402
from nodegraph.nodes.synthetic import synthetic_scene  # noqa: E402
from timing_report import print_medians  # noqa: E402

W, H = 1920, 1080


def write_plate(folder: str, length: int) -> tuple[str, dict]:
    """The walker's plate as RGBA half zip EXRs; returns (pattern, the synthetic scene)."""
    scene = synthetic_scene("walker", length=length, width=W, height=H)
    pattern = os.path.join(folder, "plate", "walker.####.exr")
    os.makedirs(os.path.dirname(pattern))
    for n in scene["frames"].frame_numbers:
        img = scene["frames"].frame(n)
        exr.write_exr(exr.frame_path(pattern, n),
                      Image({c: np.asarray(a, np.float16) for c, a in img.pixels.items()},
                            {"framesPerSecond": [25, 1]}), compression="zip", fsync=False)
    return pattern, scene


def build(folder: str, plate: str, length: int) -> tuple[ng.Graph, str, str]:
    """One graph holding every pass; returns (graph, plain sink, {mode: retexture sink})."""
    g = ng.Graph(cache_dir=os.path.join(folder, "cache"))
    read = g.add("ReadImages", id="plate", path=plate)
    sc = g.add("SyntheticScene", id="scene", scene="walker", length=length, width=W, height=H)
    fit = add_doll_analysis(g, sc)["fit"]
    ex = g.add("Exaggerate", id="exaggerate", factor=2.0)
    g.connect(fit, "poses", ex, "poses")
    bg = g.add("BackgroundPlate", id="background")
    g.connect(read, "frames", bg, "plate")
    g.connect(sc, "tracks", bg, "tracks")
    sinks = {}
    for mode in ("polygons", "matte"):
        rt = g.add("Retexture", id=f"retexture_{mode}", mode=mode)
        g.connect(read, "frames", rt, "plate")
        g.connect(sc, "tracks", rt, "tracks")
        g.connect(ex, "poses", rt, "poses")
        g.connect(bg, "image", rt, "background")
        out = g.add("WriteImages", id=f"write_{mode}", compression="zip",
                    path=os.path.join(folder, mode, f"{mode}.####.exr"))
        g.connect(rt, "frames", out, "frames")
        sinks[mode] = out
    plain = g.add("WriteImages", id="write_plain", compression="zip",
                  path=os.path.join(folder, "plain", "plain.####.exr"))
    g.connect(read, "frames", plain, "frames")
    return g, plain, sinks


def timed_run(g: ng.Graph, sink: str, frames: str, n: int) -> tuple[float, float]:
    """Seconds per frame (wall, CPU) of running ``sink`` over ``frames`` in-process.

    The previous repeat's files are deleted first (a sink skips frames already written
    with the same hash; ``force`` would recompute the analysis too), so the
    sequence-level results stay cached and only the frames' own work is timed, as in
    a farm task after the analysis."""
    folder = os.path.dirname(g.params(sink)["path"])
    if os.path.isdir(folder):
        for name in os.listdir(folder):
            os.unlink(os.path.join(folder, name))
    w0, c0 = time.perf_counter(), time.process_time()
    stats = g.run(frames=frames, outputs=[sink], jobs=1, progress=False)
    assert len(stats.written) == n, stats.written
    return (time.perf_counter() - w0) / n, (time.process_time() - c0) / n


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--length", type=int, default=48, help="frames in the plate")
    ap.add_argument("--frames", type=int, default=16, help="frames timed per pass")
    ap.add_argument("--repeats", type=int, default=3)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="nodegraph-render-bench-") as tmp:
        t0 = time.perf_counter()
        plate, scene = write_plate(tmp, args.length)
        g, plain, sinks = build(tmp, plate, args.length)
        first = 1001 + (args.length - args.frames) // 2
        frames = f"{first}-{first + args.frames - 1}"
        # the analysis, once: it lands in the memory and disk caches
        g.evaluate("exaggerate", "poses")
        g.evaluate("background", "image")
        setup = time.perf_counter() - t0
        # warm-up of every pass (imports, page cache)
        passes = {"plain": plain, "polygons": sinks["polygons"], "matte": sinks["matte"]}
        for sink in passes.values():
            timed_run(g, sink, frames, args.frames)
        times = {name: [] for name in passes}
        for _ in range(args.repeats):
            for name, sink in passes.items():
                times[name].append(timed_run(g, sink, frames, args.frames))
        # what Retexture reads: source rows used per output frame (its own report) and
        # plate frames actually read (a counting wrapper; textures are cached by row)
        from nodegraph.nodes.retexture import Retexturer
        frames_in = g.evaluate("plate", "frames")
        reads = []

        def counted(n):
            reads.append(n)
            return frames_in.frame(n)
        r = Retexturer(frames_in.derive(counted, cache_frames=0), scene["tracks"],
                       g.evaluate("exaggerate", "poses"), g.evaluate("background", "image"))
        used = []
        for k in range(first - 1001, first - 1001 + args.frames):
            _, info = r.render(k, return_info=True)
            used.append(len({n for f in info["features"].values() for n in f["rows"]}
                            | {info["base"]}))
    print(f"walker {W}x{H}, RGBA half zip plate of {args.length} frames; {args.frames} "
          f"frames ({frames}) x {args.repeats} interleaved repeats; {os.cpu_count()} cores, "
          f"load average {os.getloadavg()[0]:.1f}; setup and analysis {setup:.0f} s")
    for clock, idx in (("wall", 0), ("cpu", 1)):
        med = print_medians(times, clock, idx)
        # (the 3x goal is the polygon-exact renderer's, from before mode="matte"; the
        # matte's own is issue 15's 2x of mode="polygons", the line after)
        ratio = med["polygons"] / med["plain"]
        print(f"  {clock:4s} retexture polygons / plain = {ratio:.2f}  (goal <= 3: "
              f"{'met' if ratio <= 3 else 'NOT met'})")
        print(f"  {clock:4s} retexture matte / plain = {med['matte'] / med['plain']:.2f}")
        ratio = med["matte"] / med["polygons"]
        print(f"  {clock:4s} matte / polygons = {ratio:.2f}  (goal <= 2, issue 15: "
              f"{'met' if ratio <= 2 else 'NOT met'})")
    print(f"  source rows textured from per output frame: mean {np.mean(used):.1f}, "
          f"max {max(used)}; plate frames read: {len(reads) / args.frames:.1f} per output "
          f"frame over the {args.frames} frames ({len(set(reads))} distinct)")


if __name__ == "__main__":
    main()
