"""CPU time of EstimatePivots on every ordered pair of a 12-feature, 800-frame sequence.

Uses SyntheticScene's walker (length 800) when that node exists, else builds a
12-feature articulated figure here (a torso with head, two three-part arms and two
two-part legs, every joint swinging at its own rate, the torso walking across, vertex
noise 0.5 px).  Times the pivots *and* quality terms of all ordered pairs (min_overlap
0, so every one of the 132 pairs is estimated) with process_time, per method.

    python benchmarks/pivot_pairs_speed.py [--methods joint_least_squares ...]

On this machine (walker, 132 pairs): joint_least_squares 3.7 s CPU (28 ms/pair),
affine_svd 1.7 s, motion_field 2.1 s, circle_hough 5.0 s, bisector_hough 64 s,
maximum_likelihood 181 s; with the default min_overlap 0.5, 0.6-0.9 s for the first
three.
"""

from __future__ import annotations

import argparse
import time

import numpy as np

from nodegraph.graph.types import Tracks
from nodegraph.nodes.pivots import METHODS, estimate_all_pivots

#: (name, parent, length px, width px); the pivot sits 10 px from the child's end
FIGURE = [("torso", None, 0, 0), ("head", "torso", 50, 40),
          ("upper_arm_l", "torso", 70, 22), ("lower_arm_l", "upper_arm_l", 65, 18),
          ("hand_l", "lower_arm_l", 30, 20), ("upper_arm_r", "torso", 70, 22),
          ("lower_arm_r", "upper_arm_r", 65, 18), ("hand_r", "lower_arm_r", 30, 20),
          ("thigh_l", "torso", 90, 30), ("shin_l", "thigh_l", 85, 24),
          ("thigh_r", "torso", 90, 30), ("shin_r", "thigh_r", 85, 24)]
#: where each child hangs on its parent, in the parent's local coordinates
ATTACH = {"head": (0, -80), "upper_arm_l": (-35, -60), "upper_arm_r": (35, -60),
          "thigh_l": (-20, 70), "thigh_r": (20, 70)}
TORSO = np.array([[-40, -80], [40, -80], [45, 0], [35, 80], [-35, 80], [-45, 0]], float)


def _limb(length, width):
    """6-vertex limb along +y from its pivot (10 px of it behind the pivot)."""
    w = width / 2
    return np.array([[-w, -10], [w, -10], [w * 0.9, length / 2], [w * 0.8, length],
                     [-w * 0.8, length], [-w * 0.9, length / 2]], float)


def articulated_sequence(frames: int = 800, noise: float = 0.5, seed: int = 0) -> Tracks:
    """The 12-feature figure over ``frames`` frames, as Tracks (frames from 1001)."""
    rng = np.random.default_rng(seed)
    t = np.arange(frames)
    shapes, world = {}, {}
    pose = {}   # feature -> (angle (F,), origin (F, 2)) of its local frame in world
    for name, parent, length, width in FIGURE:
        if parent is None:
            shapes[name] = TORSO
            angle = 0.15 * np.sin(2 * np.pi * t / 90)
            origin = np.stack([200 + 0.8 * t, 300 + 8 * np.sin(2 * np.pi * t / 45)], -1)
        else:
            shapes[name] = _limb(length, width)
            pa, po = pose[parent]
            if name in ATTACH:
                attach = np.array(ATTACH[name], float)
            else:                                          # the parent limb's far end
                attach = np.array([0.0, FIGURE[[f[0] for f in FIGURE].index(parent)][2] - 10])
            c, s = np.cos(pa), np.sin(pa)
            origin = po + np.stack([c * attach[0] - s * attach[1],
                                    s * attach[0] + c * attach[1]], -1)
            rest = np.pi if name == "head" else 0.0
            swing = rng.uniform(0.4, 0.9) * np.sin(2 * np.pi * t / rng.uniform(40, 120)
                                                   + rng.uniform(0, 2 * np.pi))
            angle = pa + rest + swing
        pose[name] = (angle, origin)
        c, s = np.cos(angle)[:, None], np.sin(angle)[:, None]
        x, y = shapes[name][:, 0], shapes[name][:, 1]
        poly = np.stack([c * x - s * y, s * x + c * y], -1) + origin[:, None, :]
        world[name] = poly + rng.normal(0, noise, poly.shape)
    return Tracks(frames=np.arange(1001, 1001 + frames), image_size=(1280, 720),
                  polygons=world, layers={n: i for i, n in enumerate(world)})


def walker_tracks(frames: int):
    """SyntheticScene's walker if the node exists, else None."""
    try:
        import nodegraph as ng
        if "SyntheticScene" not in ng.registry():
            return None
        g = ng.Graph()
        s = g.add("SyntheticScene", scene="walker", length=frames)
        return g.evaluate(s, "tracks")
    except Exception as e:                                # report, then build our own
        print(f"(SyntheticScene walker unavailable: {e})")
        return None


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--methods", nargs="*", default=["joint_least_squares", "affine_svd",
                                                     "motion_field"])
    ap.add_argument("--frames", type=int, default=800)
    ap.add_argument("--own", action="store_true", help="always use the built-in figure")
    args = ap.parse_args(argv)
    tracks = None if args.own else walker_tracks(args.frames)
    source = "SyntheticScene walker"
    if tracks is None or len(tracks.features) < 2:
        tracks, source = articulated_sequence(args.frames), "built-in 12-feature figure"
    n = len(tracks.features)
    print(f"{source}: {n} features, {tracks.n_frames} frames, {n * (n - 1)} ordered pairs")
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
