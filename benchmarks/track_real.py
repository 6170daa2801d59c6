#!/usr/bin/env python3
"""TrackFeatures on the real shot, scored against the independent landmarks, next to a
plain DIS-flow + RANSAC-similarity tracker computed in the same run.

usage: python benchmarks/track_real.py [--out DIR] [--model similarity|affine|perspective]
                                      [--trunk-scale W] [--silhouette W] [--perturb N]

The tracker runs as a graph (ReadVideo -> TrackFeatures <- ReadTracks, WriteTracks) on
data/jumping_jacks/ with its two key frames; the baseline is TRACKING_NOTES' plain
tracker: DIS optical flow (MEDIUM) frame to frame, a RANSAC similarity per part over
the flow vectors inside its polygon, forward and backward from each key, blended
linearly between keys.  Both are scored by data/jumping_jacks/score_tracks.py (per
part and overall median / 90th percentile in px, share of part-frames lost); the
landmarks are read by the scoring script only.  ``--perturb N`` then tracks N more
times with every key vertex moved by Gaussian noise of 1e-6 px (seeds 1..N) and prints
each run's figures and their range: how much one run's figure means (the tracker's
discrete choices can flip on last bits; docs/tracking.md).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import cv2
import numpy as np

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)
from real_shot import CLIP, KEYS, score, track_graph  # noqa: E402


def run_tracker(out_path, model, keys=KEYS, trunk_scale=0.0, silhouette=1.0):
    g, _ = track_graph(out_path, keys, model=model, trunk_scale=trunk_scale,
                       silhouette=silhouette)
    t0 = time.perf_counter()
    g.run(progress=False)
    return time.perf_counter() - t0


def baseline(out_path):
    """Plain DIS flow + RANSAC similarity, forward/backward from each key, linear blend."""
    import av
    with av.open(CLIP) as c:
        grey = [cv2.cvtColor(f.to_ndarray(format="rgb24"), cv2.COLOR_RGB2GRAY)
                for f in c.decode(video=0)]
    keys = json.load(open(KEYS))
    T = len(grey)
    dis = cv2.DISOpticalFlow_create(cv2.DISOPTICAL_FLOW_PRESET_MEDIUM)
    fwd = [dis.calc(grey[i], grey[i + 1], None) for i in range(T - 1)]
    bwd = [dis.calc(grey[i + 1], grey[i], None) for i in range(T - 1)]

    def step(poly, flow):
        m = np.zeros(flow.shape[:2], np.uint8)
        cv2.fillPoly(m, [np.round(poly - 0.5).astype(np.int32)], 1)
        ys, xs = np.nonzero(m)
        if len(xs) < 3:
            return None
        src = np.stack([xs + 0.5, ys + 0.5], -1).astype(np.float32)
        dst = src + flow[ys, xs]
        M, _ = cv2.estimateAffinePartial2D(src, dst, method=cv2.RANSAC,
                                           ransacReprojThreshold=1.0)
        if M is None:
            return None
        return poly @ M[:, :2].T + M[:, 2]

    out = dict(keys, features={})
    for name, feat in keys["features"].items():
        kidx = [i for i, p in enumerate(feat["polygons"]) if p is not None]
        tracks = {}
        for k in kidx:
            for direction, flows in ((1, fwd), (-1, bwd)):
                poly = np.array(feat["polygons"][k], float)
                tracks[(k, k)] = poly
                t = k
                while 0 <= t + direction < T and poly is not None:
                    poly = step(poly, flows[t] if direction == 1 else flows[t - 1])
                    t += direction
                    tracks[(k, t)] = poly
        polys = []
        for t in range(T):
            before = [k for k in kidx if k <= t]
            after = [k for k in kidx if k >= t]
            cand = []
            if before and after and before[-1] != after[0]:
                a, b = before[-1], after[0]
                s = (t - a) / (b - a)
                pa, pb = tracks.get((a, t)), tracks.get((b, t))
                if pa is not None and pb is not None:
                    cand = [(1 - s) * pa + s * pb]
                else:
                    cand = [p for p in (pa, pb) if p is not None]
            else:
                k = before[-1] if before else after[0]
                p = tracks.get((k, t))
                cand = [p] if p is not None else []
            polys.append(cand[0].tolist() if cand else None)
        out["features"][name] = {"polygons": polys, "layer": feat.get("layer", 0)}
    json.dump(out, open(out_path, "w"))



def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--out", default="/tmp/track_real")
    ap.add_argument("--model", default="similarity")
    ap.add_argument("--trunk-scale", type=float, default=0.0,
                    help="TrackFeatures' trunk_scale (docs/tracking.md, step 8)")
    ap.add_argument("--silhouette", type=float, default=1.0,
                    help="TrackFeatures' silhouette (docs/tracking.md, step 5)")
    ap.add_argument("--perturb", type=int, default=0,
                    help="runs with the keys moved by 1e-6 px, to show the spread")
    a = ap.parse_args()
    os.makedirs(a.out, exist_ok=True)
    ours = os.path.join(a.out, "tracked.tracks.json")
    base = os.path.join(a.out, "baseline.tracks.json")
    secs = run_tracker(ours, a.model, trunk_scale=a.trunk_scale, silhouette=a.silhouette)
    t0 = time.perf_counter()
    baseline(base)
    base_secs = time.perf_counter() - t0
    so, lines_o = score(ours)
    sb, lines_b = score(base)
    print(f"TrackFeatures (model {a.model}, trunk_scale {a.trunk_scale:g}, "
          f"silhouette {a.silhouette:g}), "
          f"{secs:.0f} s for the clip:")
    print("\n".join("  " + l for l in lines_o))
    print(f"baseline DIS flow + RANSAC similarity, {base_secs:.0f} s:")
    print("\n".join("  " + l for l in lines_b))
    print(f"ratio TrackFeatures / baseline: median {so['median'] / sb['median']:.2f}, "
          f"90th percentile {so['p90'] / sb['p90']:.2f}; lost {so['lost']:.0%} vs "
          f"{sb['lost']:.0%}  (targets: median <= 6 px, p90 <= 15 px, lost <= 10%)")
    runs = [so]
    for seed in range(1, a.perturb + 1):
        keys = json.load(open(KEYS))
        rng = np.random.default_rng(seed)
        for feat in keys["features"].values():
            feat["polygons"] = [None if p is None else
                                (np.array(p, float) + rng.normal(0, 1e-6, (len(p), 2))).tolist()
                                for p in feat["polygons"]]
        moved = os.path.join(a.out, f"keys_moved_{seed}.tracks.json")
        json.dump(keys, open(moved, "w"))
        path = os.path.join(a.out, f"tracked_moved_{seed}.tracks.json")
        run_tracker(path, a.model, moved, a.trunk_scale, a.silhouette)
        s, _ = score(path)      # against the unmoved keys (1e-6 px apart)
        runs.append(s)
        print(f"keys moved by 1e-6 px, seed {seed}: median {s['median']:.1f} px, "
              f"90th percentile {s['p90']:.1f} px, {s['lost']:.0%} lost")
    if a.perturb:
        print("range over the {} runs: median {:.1f}-{:.1f} px, 90th percentile {:.1f}-{:.1f} "
              "px, lost {:.0%}-{:.0%}".format(
                  len(runs), *(f(r[k] for r in runs) for k in ("median", "p90", "lost")
                               for f in (min, max))))


if __name__ == "__main__":
    main()
