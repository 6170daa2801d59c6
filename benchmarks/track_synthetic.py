#!/usr/bin/env python3
"""TrackFeatures against exact truth on SyntheticScene (issue 19), with its spread.

usage: python benchmarks/track_synthetic.py [--scenes walker,metronome,contraption]
                                           [--perturb N] [--clean-only | --degraded-only]

The issue's setup, which the slow test
(tests/nodes/test_tracking.py::test_synthetic_scene_accuracy_one_key) checks over its
first 60 frames: one key frame, 100 frames at 480x270; clean, and degraded (motion_blur
0.5, grain 0.02, quantise).  Prints per scene and case the mean vertex error over the
frames a part is reported (px; targets 0.3 clean, 1.0 degraded), its median, the
parts' share reported lost and the seconds.  ``--perturb N`` repeats each case N
times with every key vertex moved by Gaussian noise of 1e-6 px (seeds 1..N): the
walker's figures move far more than that (the tracker's discrete choices flip on last
bits; docs/tracking.md), the metronome's and contraption's do not.  The tracker is
called as TrackFeatures calls it (key_shapes, display-referred frames, track_features
at the node's defaults).
"""
from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))
from nodegraph.graph.types import Tracks  # noqa: E402
from nodegraph.nodes.synthetic import synthetic_scene  # noqa: E402
from nodegraph.nodes.tracking import frame_display_rgb, key_shapes, track_features  # noqa: E402

W, H = 480, 270
DEGRADED = dict(motion_blur=0.5, grain=0.02, quantise=True)


def render(scene: str, degraded: bool):
    """The scene's outputs and its frames display-referred (rendered once per case:
    the perturbed runs differ only in their keys)."""
    out = synthetic_scene(scene, 100, 1, W, H, 0.0, 0, 6, None,
                          **(DEGRADED if degraded else {}))
    frames = out["frames"]
    return out, [frame_display_rgb(frames.frame(n)) for n in frames.frame_numbers]


def accuracy(out, rgb, seed: int | None):
    """``(mean px, median px, lost share, seconds)`` of one run on a :func:`render`."""
    frames, key_tracks = out["frames"], out["keys"]
    if seed is not None:
        rng = np.random.default_rng(seed)
        key_tracks = Tracks(key_tracks.frames, key_tracks.image_size,
                            {n: np.where(np.isfinite(P), P + rng.normal(0, 1e-6, P.shape), P)
                             for n, P in key_tracks.polygons.items()}, key_tracks.layers)
    keys, layers = key_shapes(key_tracks, frames.frame_numbers, (W, H))
    t0 = time.perf_counter()
    result = track_features(rgb, keys, layers)
    secs = time.perf_counter() - t0
    errs, lost, total = [], 0, 0
    for name in out["tracks"].features:
        truth, P = out["tracks"].polygons[name], result.polygons[name]
        ok = np.isfinite(P).all(axis=(1, 2))
        errs.append(np.linalg.norm(P[ok] - truth[ok], axis=-1).mean(-1))
        lost += int((~ok).sum())
        total += len(ok)
    e = np.concatenate(errs)
    return float(e.mean()), float(np.median(e)), lost / total, secs


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scenes", default="walker,metronome,contraption")
    ap.add_argument("--perturb", type=int, default=0)
    only = ap.add_mutually_exclusive_group()
    only.add_argument("--clean-only", action="store_true")
    only.add_argument("--degraded-only", action="store_true")
    a = ap.parse_args(argv)
    cases = [False] if a.clean_only else [True] if a.degraded_only else [False, True]
    for scene in a.scenes.split(","):
        for degraded in cases:
            name = f"{scene} {'degraded' if degraded else 'clean'}"
            means = []
            out, rgb = render(scene, degraded)
            for seed in [None] + list(range(1, a.perturb + 1)):
                mean, med, lost, secs = accuracy(out, rgb, seed)
                means.append(mean)
                how = "keys as drawn" if seed is None else f"keys moved 1e-6 px, seed {seed}"
                print(f"{name} ({how}): mean {mean:.3f} px, median {med:.3f} px, "
                      f"{lost:.0%} of part-frames lost, {secs:.0f} s", flush=True)
            target = 1.0 if degraded else 0.3
            print(f"{name}: mean {min(means):.3f}-{max(means):.3f} px over {len(means)} "
                  f"run(s); target {target} px: "
                  f"{'met' if max(means) <= target else 'NOT met'}", flush=True)


if __name__ == "__main__":
    main()
