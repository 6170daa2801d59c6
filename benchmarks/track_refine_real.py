#!/usr/bin/env python3
"""RefineTracks on the real shot: first-pass TrackFeatures tracks against the tracks
refined by fitting the doll to the image, both scored against the independent landmarks.

usage: python benchmarks/track_refine_real.py [--first FIRST.tracks.json] [--out DIR]

The graph: ReadVideo -> TrackFeatures <- ReadTracks (keys) gives the first pass (or
``--first`` reads one saved earlier: TrackFeatures takes 4-5 minutes here); it goes
through EstimatePivots -> RecoverStructure to a doll, and RefineTracks (plate, first
pass, doll, keys) gives the refined tracks.  Both are scored in the same run by
data/jumping_jacks/score_tracks.py (per part and overall median / 90th percentile in
px, share of part-frames lost); the ratio refined / first pass is printed last.  The
landmarks are read by the scoring script only.
"""
from __future__ import annotations

import argparse
import os
import sys
import time

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)
from real_shot import score, track_graph  # noqa: E402



def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--first", help="a saved first pass (skip TrackFeatures)")
    ap.add_argument("--out", default="/tmp/track_refine_real")
    args = ap.parse_args()
    os.makedirs(args.out, exist_ok=True)
    import warnings

    warnings.simplefilter("ignore")
    first_path = args.first or os.path.join(args.out, "first.tracks.json")
    refined_path = os.path.join(args.out, "refined.tracks.json")
    g, (v, k, t, w) = track_graph(first_path)
    if args.first:
        # the graph evaluates lazily: the TrackFeatures branch is never run
        t = g.add("ReadTracks", id="first", path=os.path.abspath(args.first))
        t_first = 0.0
    else:
        t0 = time.perf_counter()
        g.run(outputs=[w], progress=False)
        t_first = time.perf_counter() - t0
    p = g.add("EstimatePivots", id="pivots")
    s = g.add("RecoverStructure", id="doll")
    r = g.add("RefineTracks", id="refine")
    w2 = g.add("WriteTracks", id="write_refined", path=refined_path)
    g.connect(t, "tracks", p, "tracks")
    g.connect(t, "tracks", s, "tracks")
    g.connect(p, "pivots", s, "pivots")
    g.connect(v, "frames", r, "plate")
    g.connect(t, "tracks", r, "tracks")
    g.connect(s, "skeleton", r, "skeleton")
    g.connect(k, "tracks", r, "keys")
    g.connect(r, "tracks", w2, "tracks")
    t0 = time.perf_counter()
    g.run(outputs=["write_refined"], progress=False)
    t_refine = time.perf_counter() - t0
    doll = g.evaluate("doll")
    for tree in doll.trees:
        print(f"doll: root {tree.root}, joints " +
              ", ".join(f"{j.parent}-{j.child}" for j in tree.joints))
    s0, lines0 = score(first_path)
    s1, lines1 = score(refined_path)
    text0, text1 = "\n".join(lines0), "\n".join(lines1)
    s0 = (s0["median"], s0["p90"], 100 * s0["lost"])
    s1 = (s1["median"], s1["p90"], 100 * s1["lost"])
    print("first pass (TrackFeatures)" + (f", {t_first:.0f} s" if t_first else ", read") +
          ":\n" + text0)
    print(f"refined (RefineTracks, {t_refine:.0f} s with the doll):\n" + text1)
    print(f"median {s0[0]:.1f} -> {s1[0]:.1f} px (x{s1[0] / s0[0]:.2f}), "
          f"p90 {s0[1]:.1f} -> {s1[1]:.1f} px (x{s1[1] / s0[1]:.2f}), "
          f"lost {s0[2]:.0f}% -> {s1[2]:.0f}%")


if __name__ == "__main__":
    main()
