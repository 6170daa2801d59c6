"""Pose fit benchmark (thesis 7.3, docs/thesis.md item 13).

1. FitPose ``least_squares`` against ``nelder_mead`` (the thesis's) on the walker
   (12 features, 300 frames, vertex noise 1 px), same skeleton, same run: per-frame
   time and RMS residual (fitted vs tracked vertices), and RMS error against the clean
   truth, printed with their ratios.  Goal: least_squares at least 20x faster and no
   less accurate.
2. Robustness on the walker (100 frames, noise 0.5 px, true skeleton): 5% of the
   frames of one feature displaced by 20-40 px, RMS vertex error vs the clean truth
   as a ratio to the unglitched fit's, with the robust pass and without
   (``outlier_threshold=0``); the far arm hidden for 20 frames mid-swing, max angle
   error of the low-rank fill against linear interpolation; and the fit's time
   with the robust pass and low-rank fill against the plain fit (the previous
   behaviour) on the unglitched tracks.
3. The whole structure + pose stage (EstimatePivots + RecoverStructure + FitPose) on
   the walker at 800 frames: wall time, goal under 30 s; at the scene's default
   960x540 (a 38 px figure) and at 2560x1440 (about 100 px).

Run:  python benchmarks/pose_fit.py [--frames 300] [--long 800] [--noise 1.0]
"""

from __future__ import annotations

import argparse
import os
import sys
import time
import warnings

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import nodegraph as ng  # noqa: E402
from nodegraph.nodes.pose import fit_poses, poses_to_tracks  # noqa: E402
from nodegraph.recipes import add_doll_analysis  # noqa: E402
from tests.nodes.test_pose import glitch_tracks  # noqa: E402


def rms(a, b, features):
    d = np.concatenate([np.sum((a.polygons[f] - b.polygons[f]) ** 2, -1).ravel()
                        for f in features])
    return float(np.sqrt(np.nanmean(d)))


def walker(length, noise, seed=1, size=(960, 540)):
    g = ng.Graph()
    w, h = size
    scene = g.add("SyntheticScene", id="scene", scene="walker", length=length,
                  noise=noise, seed=seed, width=w, height=h)
    g.add("SyntheticScene", id="clean", scene="walker", length=length,
          noise=0.0, seed=seed, width=w, height=h)
    add_doll_analysis(g, scene)
    return g


def structure_report(g, skeleton) -> str:
    """Figure height and whether the recovered joints and root are the true ones."""
    truth = g.evaluate("scene", "truth_skeleton")
    joints = lambda sk: {frozenset((j.parent, j.child)) for t in sk.trees for j in t.joints}
    pts = np.concatenate([r.reference for r in truth.features.values()])
    exact = joints(skeleton) == joints(truth) and \
        [t.root for t in skeleton.trees] == [t.root for t in truth.trees]
    return (f"figure {np.ptp(pts[:, 1]):.0f} px tall, {len(joints(skeleton))} joints "
            f"recovered, {'exactly the true structure' if exact else 'NOT the true structure'}")


def compare_methods(frames: int, noise: float) -> None:
    g = walker(frames, noise)
    tracks = g.evaluate("scene", "tracks")
    clean = g.evaluate("clean", "tracks")
    skeleton = g.evaluate("structure", "skeleton")
    feats = list(skeleton.features)
    print(f"walker: {len(feats)} features, {frames} frames, noise {noise} px, "
          f"{structure_report(g, skeleton)}")
    out = {}
    for method in ("least_squares", "nelder_mead"):
        t0 = time.perf_counter()
        poses = fit_poses(tracks, skeleton, method=method)
        dt = time.perf_counter() - t0
        fitted = poses_to_tracks(poses)
        out[method] = dict(ms=1e3 * dt / frames, residual=rms(fitted, tracks, feats),
                           truth=rms(fitted, clean, feats))
        print(f"  {method:13s}  {out[method]['ms']:8.2f} ms/frame   RMS residual "
              f"{out[method]['residual']:.4f} px   RMS vs clean truth "
              f"{out[method]['truth']:.4f} px")
    ls, nm = out["least_squares"], out["nelder_mead"]
    print(f"  speed-up nelder_mead/least_squares time: {nm['ms'] / ls['ms']:.1f}x "
          f"(goal >= 20x)")
    print(f"  residual ratio least_squares/nelder_mead: {ls['residual'] / nm['residual']:.6f} "
          f"(goal <= 1; relative difference {ls['residual'] / nm['residual'] - 1:+.1e})")
    print(f"  truth-error ratio least_squares/nelder_mead: {ls['truth'] / nm['truth']:.6f}")
    print(f"  input RMS vs clean truth: {rms(tracks, clean, feats):.4f} px")


def robustness(noise: float = 0.5, seed: int = 1) -> None:
    g = ng.Graph()
    g.add("SyntheticScene", id="scene", scene="walker", noise=noise, seed=seed)
    g.add("SyntheticScene", id="clean", scene="walker", noise=0.0, seed=seed)
    noisy, clean = g.evaluate("scene", "tracks"), g.evaluate("clean", "tracks")
    truth = g.evaluate("clean", "truth_poses")
    sk = g.evaluate("clean", "truth_skeleton")
    feats = list(sk.features)
    times = {}
    for name, kw in (("plain", dict(outlier_threshold=0, fill="linear")), ("robust", {})):
        runs = []
        for _ in range(3):
            t0 = time.perf_counter()
            fit_poses(noisy, sk, **kw)
            runs.append(time.perf_counter() - t0)
        times[name] = min(runs)
    print(f"walker robustness: {noisy.n_frames} frames, noise {noise} px, true skeleton")
    print(f"  fit time on unglitched tracks: robust+low-rank {times['robust']:.3f} s, plain+linear "
          f"{times['plain']:.3f} s, ratio {times['robust'] / times['plain']:.2f}")
    base = rms(poses_to_tracks(fit_poses(noisy, sk)), clean, feats)
    for feature in ("forearm_r", "shin_l", "upper_arm_l", "head", "torso"):
        bad, frames = glitch_tracks(noisy, feature, 0.05, np.random.default_rng(7))
        poses = fit_poses(bad, sk)
        robust = rms(poses_to_tracks(poses), clean, feats)
        plain = rms(poses_to_tracks(fit_poses(bad, sk, outlier_threshold=0)), clean, feats)
        flagged = poses.annotations["fit"]["outliers"]
        exact = flagged == {feature: frames}
        print(f"  {feature:12s} glitched in {len(frames)} frames: RMS error / clean fit's "
              f"{base:.3f} px: robust {robust / base:.3f}, plain {plain / base:.3f}; "
              f"flagged {'exactly the glitched frames' if exact else flagged}")
    polys = {f: np.array(p) for f, p in clean.polygons.items()}
    polys["upper_arm_l"][30:50] = np.nan
    polys["forearm_l"][30:50] = np.nan
    hidden = clean.replace(polygons=polys)
    for label in ("upper_arm_l.theta", "forearm_l.theta"):
        errs = {}
        for fill in ("linear", "low_rank"):
            v = fit_poses(hidden, sk, fill=fill)
            errs[fill] = np.abs(v.column(label)[30:50] - truth.column(label)[30:50]).max()
        print(f"  {label} hidden frames 30-49 (clean tracks): max error linear "
              f"{errs['linear']:.3f} rad, low-rank {errs['low_rank']:.4f} rad, ratio "
              f"{errs['low_rank'] / errs['linear']:.3f} (goal <= 0.5)")


def whole_stage(frames: int, noise: float, size=(960, 540)) -> None:
    g = walker(frames, noise, size=size)
    g.evaluate("scene", "tracks")           # the scene itself is not part of the stage
    t0 = time.perf_counter()
    g.evaluate("pivots", "pivots")
    t1 = time.perf_counter()
    g.evaluate("structure", "skeleton")
    t2 = time.perf_counter()
    g.evaluate("fit", "poses")
    t3 = time.perf_counter()
    print(f"walker at {frames} frames in {size[0]}x{size[1]}: "
          f"{structure_report(g, g.evaluate('structure', 'skeleton'))}")
    print(f"  noise {noise} px: EstimatePivots {t1 - t0:.2f} s, "
          f"RecoverStructure {t2 - t1:.2f} s, FitPose {t3 - t2:.2f} s; "
          f"stage total {t3 - t0:.2f} s (goal < 30 s)")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=300)
    ap.add_argument("--long", type=int, default=800)
    ap.add_argument("--noise", type=float, default=1.0)
    args = ap.parse_args()
    warnings.simplefilter("ignore", UserWarning)     # the walker's cycle warnings
    compare_methods(args.frames, args.noise)
    robustness()
    # the scene fits the whole walk into the image, so 800 frames make a 38 px figure
    # at 960x540 (its shoulders 2 px apart under 1 px of noise: not identifiable);
    # 2560x1440 keeps it about 100 px tall, as in the 300-frame comparison
    whole_stage(args.long, args.noise)
    whole_stage(args.long, args.noise, size=(2560, 1440))


if __name__ == "__main__":
    main()
