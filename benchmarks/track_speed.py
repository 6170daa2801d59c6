#!/usr/bin/env python3
"""Seconds per frame of TrackFeatures' tracker for 10 features at 1920x1080, next to the
time to decode one frame of an H.264 clip of that size (PyAV) in the same run.

usage: python benchmarks/track_speed.py [--frames N]

The plate is made here: ten textured parts moving by known similarities over a
textured static background, written to a temporary H.264 file and decoded back, so
the tracker works on real 8-bit decoded frames.  Two runs: with the clean plate given
(one tracking pass) and without (a first pass estimates the background, then a second
pass: the default when no background is connected).  Goal: <= 0.5 s per frame.
"""
from __future__ import annotations

import argparse
import os
import sys
import tempfile
import time

import cv2
import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(__file__), ".."))
from nodegraph.nodes import tracking as T  # noqa: E402

W, H = 1920, 1080


def textured(seed, shape, scale):
    rng = np.random.default_rng(seed)
    t = cv2.GaussianBlur(rng.random(shape).astype(np.float32), (0, 0), scale)
    return ((t - t.min()) / (np.ptp(t) + 1e-9) * 200 + 30).astype(np.uint8)


def make_clip(path, n):
    import av
    bg = np.stack([textured(s, (H, W), 6) for s in (1, 2, 3)], -1)
    parts, keys = [], {}
    rng = np.random.default_rng(7)
    for i in range(10):
        cx, cy = 200 + 160 * i, 300 + 400 * (i % 2)
        w, h = rng.uniform(40, 120), rng.uniform(150, 300)
        poly = np.array([[cx - w / 2, cy - h / 2], [cx + w / 2, cy - h / 2],
                         [cx + w / 2, cy + h / 2], [cx - w / 2, cy + h / 2]])
        tex = np.stack([textured(10 * i + s, (H, W), 2) for s in (1, 2, 3)], -1)
        v = rng.uniform(-6, 6, 2)
        rot = rng.uniform(-0.02, 0.02)
        parts.append((poly, tex, v, rot))
    out = av.open(path, "w")
    st = out.add_stream("libx264", rate=30)
    st.width, st.height, st.pix_fmt = W, H, "yuv420p"
    st.options = {"crf": "18"}
    for t in range(n):
        img = bg.copy()
        for i, (poly, tex, v, rot) in enumerate(parts):
            c = poly.mean(0)
            M = cv2.getRotationMatrix2D((float(c[0]), float(c[1])), np.degrees(rot * t), 1.0)
            M[:, 2] += v * t
            Hm = np.vstack([M, [0, 0, 1]])
            q = T.apply_warp(Hm, poly)
            if t == 0:
                keys[f"part{i}"] = {0: q}
            warped = cv2.warpAffine(tex, M, (W, H))
            m = T.fill_polygons([q], (H, W)).astype(bool)
            img[m] = warped[m]
        for p in st.encode(av.VideoFrame.from_ndarray(img, format="rgb24")):
            out.mux(p)
    for p in st.encode():
        out.mux(p)
    out.close()
    return keys, bg


def decode(path):
    import av
    frames, times = [], []
    with av.open(path) as c:
        t0 = time.perf_counter()
        for f in c.decode(video=0):
            frames.append(f.to_ndarray(format="rgb24"))
            t1 = time.perf_counter()
            times.append(t1 - t0)
            t0 = t1
    return frames, times


def main():
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", type=int, default=8)
    a = ap.parse_args()
    with tempfile.TemporaryDirectory() as d:
        path = os.path.join(d, "speed.mp4")
        keys, bg = make_clip(path, a.frames)
        frames, dec = decode(path)
    display = [f.astype(np.float32) / 255 for f in frames]
    layers = {k: float(i) for i, k in enumerate(keys)}
    print(f"{len(frames)} frames {W}x{H}, {len(keys)} features, 2 cores")
    decode_s = float(np.median(dec))
    print(f"  decode (PyAV, H.264):           {decode_s:.3f} s/frame (median)")
    for label, background in (("clean plate given (1 pass)", bg.astype(np.float32) / 255),
                              ("background estimated (2 passes)", None)):
        t0 = time.perf_counter()
        T.track_features(display, keys, layers, background=background)
        s = (time.perf_counter() - t0) / len(frames)
        print(f"  track, {label:31s} {s:.3f} s/frame = {s / decode_s:.0f}x decode; "
              f"goal 0.5 s/frame: {'met' if s <= 0.5 else 'NOT met'}")


if __name__ == "__main__":
    main()
