#!/usr/bin/env python3
"""TrackFeatures on the real shot as it is, played backwards, and mirrored left to right,
each scored against the independent landmarks: a check that nothing in the tracker is
tuned to the clip's direction in time or to its side.

usage: python benchmarks/track_real_variants.py [--out DIR]

The two variants are made here from data/jumping_jacks/ with PyAV (H.264, CRF 12):
backwards, frame n becomes 82 - n, so the keys at 11 and 51 fall at 71 and 31; its
tracks are put back in time order and scored against the clip's own keys and
landmarks, so the three runs are scored alike.  Mirrored, every x becomes 960 - x in
the frames, the keys (vertex order reversed, keeping the winding) and the landmarks,
and it is scored against those.  Prints each run's median / 90th percentile (px) and
lost share, and the variants' ratios to the clip as it is, from this same run.
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import tempfile
import time

import numpy as np

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)
from real_shot import CLIP, KEYS, MARKS, score, track_graph  # noqa: E402
from tests.io.clips import write_clip  # noqa: E402


def read_clip(path):
    import av
    with av.open(path) as c:
        return [f.to_ndarray(format="rgb24") for f in c.decode(video=0)]


def write_variant(path, frames):
    """``frames`` as H.264 (CRF 12, x264's own GOP and preset: no x264-params) at the
    shot's 30 fps, with the tests' clip writer."""
    write_clip(path, [np.ascontiguousarray(im) for im in frames], rate=30,
               options={"crf": "12", "preset": "medium", "x264-params": ""})


def reversed_in_time(tracks: dict) -> dict:
    """A tracks file with every feature's polygons (and confidences) in reverse order."""
    out = json.loads(json.dumps(tracks))
    for feat in out["features"].values():
        feat["polygons"] = feat["polygons"][::-1]
        if feat.get("confidence") is not None:
            feat["confidence"] = feat["confidence"][::-1]
    return out


def mirrored(tracks: dict, width: int) -> dict:
    """A tracks file mirrored left to right (x -> width - x), winding kept."""
    out = json.loads(json.dumps(tracks))
    for feat in out["features"].values():
        feat["polygons"] = [None if p is None else [[width - x, y] for x, y in p][::-1]
                            for p in feat["polygons"]]
    return out


def run(clip, keys, out_path):
    g, _ = track_graph(out_path, keys, clip=clip)
    t0 = time.perf_counter()
    g.run(progress=False)
    return time.perf_counter() - t0


def main():
    ap = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    ap.add_argument("--out", default=None, help="folder for the clips and tracks "
                    "(default: a temporary one)")
    a = ap.parse_args()
    out = a.out or tempfile.mkdtemp(prefix="track_real_variants_")
    os.makedirs(out, exist_ok=True)
    frames = read_clip(CLIP)
    T, W = len(frames), frames[0].shape[1]
    keys = json.load(open(KEYS))
    marks = json.load(open(MARKS))

    results = {}
    # as it is
    path = os.path.join(out, "forwards.tracks.json")
    dt = run(CLIP, KEYS, path)
    results["as it is"] = (score(path)[0], dt)
    # backwards: tracked on the reversed clip, scored in time order
    clip = os.path.join(out, "backwards.mp4")
    write_variant(clip, frames[::-1])
    k = os.path.join(out, "backwards.keys.tracks.json")
    json.dump(reversed_in_time(keys), open(k, "w"))
    path = os.path.join(out, "backwards.tracks.json")
    dt = run(clip, k, path)
    back = os.path.join(out, "backwards_in_time_order.tracks.json")
    json.dump(reversed_in_time(json.load(open(path))), open(back, "w"))
    results["backwards"] = (score(back)[0], dt)
    # mirrored: keys and landmarks mirrored too
    clip = os.path.join(out, "mirrored.mp4")
    write_variant(clip, [im[:, ::-1] for im in frames])
    k = os.path.join(out, "mirrored.keys.tracks.json")
    json.dump(mirrored(keys, W), open(k, "w"))
    lm = os.path.join(out, "mirrored.landmarks.json")
    m = json.loads(json.dumps(marks))
    m["frames"] = {n: [[W - v[0], v[1]] + list(v[2:]) for v in pts]
                   for n, pts in marks["frames"].items()}
    json.dump(m, open(lm, "w"))
    path = os.path.join(out, "mirrored.tracks.json")
    dt = run(clip, k, path)
    results["mirrored"] = (score(path, keys=k, marks=lm)[0], dt)

    base = results["as it is"][0]
    print(f"TrackFeatures on the real shot ({T} frames), three ways; tracks in {out}")
    for name, (s, dt) in results.items():
        line = (f"  {name:10s} median {s['median']:.1f} px, 90th percentile {s['p90']:.1f} px, "
                f"{s['lost']:.0%} lost ({dt:.0f} s)")
        if name != "as it is":
            line += (f"; ratio to as it is: median {s['median'] / base['median']:.2f}, "
                     f"p90 {s['p90'] / base['p90']:.2f}")
        print(line)


if __name__ == "__main__":
    main()
