"""Engine overhead of an EXR pass-through: ReadImages -> WriteImages against a bare
OpenImageIO read + write loop over the same 1920x1080 RGBA half zip frames.

Runs are interleaved (engine, bare, bare+atomic, same-libs, engine, ...) so machine noise hits all
alike; the medians of seconds per frame and their ratio are printed.  "bare+atomic" is
the bare loop plus what every nodegraph write does on top (temporary file, fsync,
rename, folder fsync), to show how much of the difference is the safety of the write.
"same-libs" decodes with the OpenEXR bindings as the engine does (they take half
OpenImageIO's CPU to decode, which is why the engine can beat "bare"), so engine /
same-libs is the engine's own overhead.  Goal: engine / bare under 1.10.

    python benchmarks/io_passthrough.py [--frames 8] [--repeats 5]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np
import OpenImageIO as oiio

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import nodegraph as ng  # noqa: E402
from nodegraph.graph.types import Image  # noqa: E402
from nodegraph.io import exr  # noqa: E402
from timing_report import print_medians  # noqa: E402

W, H = 1920, 1080


def make_plate(folder: str, n: int, first: int = 1001) -> str:
    """``n`` RGBA half zip frames of a smooth picture with grain (compresses like a
    plate, not like noise or flat colour)."""
    pattern = os.path.join(folder, "plate.####.exr")
    y, x = np.mgrid[0:H, 0:W].astype(np.float32)
    rng = np.random.default_rng(0)
    for k in range(n):
        base = 0.5 + 0.4 * np.sin((x + 13 * k) / 90.0) * np.cos(y / 70.0)
        grain = rng.normal(0, 0.01, (H, W)).astype(np.float32)
        px = {"R": base + grain, "G": base ** 2 + grain, "B": 1 - base + grain,
              "A": np.ones((H, W), np.float32)}
        exr.write_exr(exr.frame_path(pattern, first + k),
                      Image({c: a.astype(np.float16) for c, a in px.items()},
                            {"framesPerSecond": [24, 1]}), compression="zip", fsync=False)
    return pattern


def _clock() -> tuple[float, float]:
    """Wall time and this process's CPU time (all threads): on a shared, loaded
    machine the CPU time is the steadier measure of the work done."""
    return time.perf_counter(), time.process_time()


def _per_frame(t0, n) -> tuple[float, float]:
    t1 = _clock()
    return (t1[0] - t0[0]) / n, (t1[1] - t0[1]) / n


def bare_loop(src: str, dst: str, frames, atomic: bool = False) -> tuple[float, float]:
    """Read every frame with ImageInput and write it with ImageOutput (zip)."""
    t0 = _clock()
    for f in frames:
        inp = oiio.ImageInput.open(exr.frame_path(src, f))
        spec = inp.spec()
        pixels = inp.read_image(0, 0, 0, spec.nchannels, oiio.HALF)
        inp.close()
        out_spec = oiio.ImageSpec(spec)
        out_spec.attribute("compression", "zip")
        path = exr.frame_path(dst, f)
        target = path + ".tmp" if atomic else path
        out = oiio.ImageOutput.create("openexr")
        out.open(target, out_spec)
        out.write_image(pixels)
        out.close()
        if atomic:
            fd = os.open(target, os.O_RDONLY)
            os.fsync(fd)
            os.close(fd)
            os.replace(target, path)
            fd = os.open(os.path.dirname(path), os.O_RDONLY)
            os.fsync(fd)
            os.close(fd)
    return _per_frame(t0, len(frames))


def same_libraries_loop(src: str, dst: str, frames) -> tuple[float, float]:
    """What the engine does per frame, minus the engine: decode with the OpenEXR
    bindings, write with ImageOutput (zip).  The engine's own overhead is the ratio
    to this loop."""
    import OpenEXR
    t0 = _clock()
    for f in frames:
        inp = oiio.ImageInput.open(exr.frame_path(src, f))   # the header check
        spec = inp.spec()
        inp.close()
        chans = OpenEXR.File(exr.frame_path(src, f), separate_channels=True).parts[0].channels
        pixels = np.stack([chans[c].pixels for c in spec.channelnames], axis=-1)
        out_spec = oiio.ImageSpec(spec)
        out_spec.attribute("compression", "zip")
        out = oiio.ImageOutput.create("openexr")
        out.open(exr.frame_path(dst, f), out_spec)
        out.write_image(pixels)
        out.close()
    return _per_frame(t0, len(frames))


def engine_run(src: str, dst: str, n_frames: int) -> tuple[float, float]:
    """The whole graph run (validation, hashing, header read, per-frame writes)."""
    t0 = _clock()
    g = ng.Graph()
    a = g.add("ReadImages", path=src)
    b = g.add("WriteImages", path=dst, compression="zip")
    g.connect(a, "frames", b, "frames")
    stats = g.run(force=True, progress=False)
    assert len(stats.written) == n_frames, stats.written
    return _per_frame(t0, n_frames)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=8)
    ap.add_argument("--repeats", type=int, default=5)
    args = ap.parse_args(argv)
    with tempfile.TemporaryDirectory(prefix="nodegraph-io-bench-") as tmp:
        src = make_plate(tmp, args.frames)
        frames = exr.find_frames(src)
        os.makedirs(os.path.join(tmp, "engine"))
        os.makedirs(os.path.join(tmp, "bare"))
        os.makedirs(os.path.join(tmp, "atomic"))
        os.makedirs(os.path.join(tmp, "same"))
        same_dst = os.path.join(tmp, "same", "out.####.exr")
        eng_dst = os.path.join(tmp, "engine", "out.####.exr")
        bare_dst = os.path.join(tmp, "bare", "out.####.exr")
        atom_dst = os.path.join(tmp, "atomic", "out.####.exr")
        # one warm-up of each (imports, page cache)
        engine_run(src, eng_dst, len(frames))
        bare_loop(src, bare_dst, frames)
        times = {"engine": [], "bare": [], "bare+atomic": [], "same-libs": []}
        for _ in range(args.repeats):
            times["engine"].append(engine_run(src, eng_dst, len(frames)))
            times["bare"].append(bare_loop(src, bare_dst, frames))
            times["bare+atomic"].append(bare_loop(src, atom_dst, frames, atomic=True))
            times["same-libs"].append(same_libraries_loop(src, same_dst, frames))
        size = os.path.getsize(exr.frame_path(eng_dst, frames[0])) / 1e6
    print(f"{W}x{H} RGBA half zip, {len(frames)} frames x {args.repeats} interleaved "
          f"runs, {size:.1f} MB per frame, {os.cpu_count()} cores, load average "
          f"{os.getloadavg()[0]:.1f}")
    for clock, idx in (("wall", 0), ("cpu", 1)):
        med = print_medians(times, clock, idx, unit="ms", scale=1e3, digits=1, width=12)
        ratio = med["engine"] / med["bare"]
        print(f"  {clock:4s} engine / bare        = {ratio:.3f}  (goal < 1.10: "
              f"{'met' if ratio < 1.10 else 'NOT met'})")
        print(f"  {clock:4s} engine / bare+atomic = {med['engine'] / med['bare+atomic']:.3f}")
        print(f"  {clock:4s} engine / same-libs   = {med['engine'] / med['same-libs']:.3f}  "
              "(the engine's own overhead)")


if __name__ == "__main__":
    main()
