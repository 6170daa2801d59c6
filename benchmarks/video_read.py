"""ReadVideo speed: seconds per frame read sequentially and in random order, against
plain PyAV decoding the same file first to last (rgb24, no colour management).

On the real clip (data/jumping_jacks, 960x540 H.264, key frames every 30) and on a
1920x1080 H.264 clip with B-frames and a GOP of 30 made here.  Runs are interleaved
(plain, sequential, random, plain, ...) so machine noise hits all alike.  "random"
reads every frame once in a shuffled order, each from a fresh seek when its GOP is
not the one the decoder stands in; "decoded/frame" is the average number of frames
the decoder had to decode per frame delivered.

    python benchmarks/video_read.py [--repeats 3] [--frames 60]
"""

from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
sys.path.insert(0, os.path.join(HERE, ".."))
sys.path.insert(0, os.path.join(HERE, "..", "tests", "io"))

from nodegraph.io import video  # noqa: E402
from timing_report import print_medians  # noqa: E402

REAL = os.path.join(HERE, "..", "data", "jumping_jacks", "jumping_jacks.mp4")


def plain_pyav(path: str) -> tuple[float, float, int]:
    import av
    t0, c0 = time.perf_counter(), time.process_time()
    n = 0
    with av.open(path) as c:
        s = c.streams.video[0]
        s.thread_type = "AUTO"
        for f in c.decode(s):
            f.to_ndarray(format="rgb24")
            n += 1
    return (time.perf_counter() - t0) / n, (time.process_time() - c0) / n, n


def read_all(path: str, order) -> tuple[float, float, float]:
    video.close_decoders()
    t0, c0 = time.perf_counter(), time.process_time()
    frames = video.read_video(path)
    d0 = video.decoded_frame_count()
    for k in order:
        frames._compute(frames.frame_numbers[k])     # past the Frames LRU
    n = len(order)
    return ((time.perf_counter() - t0) / n, (time.process_time() - c0) / n,
            (video.decoded_frame_count() - d0) / n)


def bench(path: str, label: str, repeats: int) -> None:
    n = video.probe_video(path).n_frames
    t0 = time.perf_counter()
    video.probe_video(path)
    index_s = time.perf_counter() - t0
    rng = np.random.default_rng(0)
    times = {"plain": [], "sequential": [], "random": []}
    decoded = {"sequential": [], "random": []}
    for _ in range(repeats):
        w, c, _ = plain_pyav(path)
        times["plain"].append((w, c))
        w, c, d = read_all(path, range(n))
        times["sequential"].append((w, c))
        decoded["sequential"].append(d)
        w, c, d = read_all(path, rng.permutation(n))
        times["random"].append((w, c))
        decoded["random"].append(d)
    print(f"{label}: {n} frames; indexing (demux, no decode) {index_s * 1e3:.1f} ms")
    med = print_medians(times, "wall", 0, unit="ms", scale=1e3, digits=2, width=10)
    print_medians(times, "cpu", 1, unit="ms", scale=1e3, digits=2, width=10)
    for k, v in decoded.items():
        print(f"  decoded/frame {k:10s} {np.mean(v):.2f}")
    print(f"  ratio sequential / plain PyAV {med['sequential'] / med['plain']:.2f}, "
          f"random / sequential {med['random'] / med['sequential']:.2f}")


def main():
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--frames", type=int, default=60, help="frames of the 1080p clip")
    args = ap.parse_args()
    if os.path.isfile(REAL):
        bench(REAL, "jumping_jacks.mp4 960x540 H.264", args.repeats)
    import clips
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "hd.mp4")
        clips.write_clip(path, clips.moving_pattern(args.frames, 1920, 1080), gop=30,
                         bframes=2)
        bench(path, "1920x1080 H.264, B-frames, GOP 30", args.repeats)


if __name__ == "__main__":
    main()
