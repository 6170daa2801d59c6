"""CPU time of EstimatePivots on every ordered pair of a 12-feature, 800-frame sequence.

Uses SyntheticScene's walker (length 800).  Times the pivots *and* quality terms of
all ordered pairs (min_overlap 0, so every one of the 132 pairs is estimated) with
process_time, per method.

    python benchmarks/pivot_pairs_speed.py [--methods joint_least_squares ...]

On this machine (walker, 132 pairs): joint_least_squares 3.7 s CPU (28 ms/pair),
affine_svd 1.7 s, motion_field 2.1 s, circle_hough 5.0 s, bisector_hough 64 s,
maximum_likelihood 181 s; with the default min_overlap 0.5, 0.6-0.9 s for the first
three.
"""

from __future__ import annotations

import argparse
import time

import nodegraph as ng
from nodegraph.nodes.pivots import estimate_all_pivots


def walker_tracks(frames: int):
    """SyntheticScene's walker over ``frames`` frames, as Tracks."""
    g = ng.Graph()
    s = g.add("SyntheticScene", scene="walker", length=frames)
    return g.evaluate(s, "tracks")


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--methods", nargs="*", default=["joint_least_squares", "affine_svd",
                                                     "motion_field"])
    ap.add_argument("--frames", type=int, default=800)
    args = ap.parse_args(argv)
    tracks = walker_tracks(args.frames)
    n = len(tracks.features)
    print(f"SyntheticScene walker: {n} features, {tracks.n_frames} frames, "
          f"{n * (n - 1)} ordered pairs")
    for method in args.methods:
        t0 = time.process_time()
        piv = estimate_all_pivots(tracks, method=method, min_overlap=0.0)
        cpu = time.process_time() - t0
        t1 = time.process_time()
        estimate_all_pivots(tracks, method=method)       # default min_overlap 0.5
        cpu_default = time.process_time() - t1
        good = sum(p.quality > 0.5 for p in piv.pairs)
        print(f"{method:20s} all {len(piv.pairs):3d} pairs: {cpu:6.2f} s CPU "
              f"({1000 * cpu / max(len(piv.pairs), 1):6.1f} ms/pair, pivot + quality); "
              f"min_overlap 0.5: {cpu_default:6.2f} s; pairs with Q > 0.5: {good}")


if __name__ == "__main__":
    main()
