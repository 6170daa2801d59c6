"""Structure recovery accuracy (thesis 7.3, PAPER_NOTES 8-13).

EstimatePivots + RecoverStructure at their defaults on SyntheticScene metronome,
contraption and walker at vertex noise 0, 0.5 and 1 px: whether the recovered joints and
root are exactly the true ones, and the worst pivot error against the truth; then the
random_tree property run (50 seeds, 3 to 9 parts, noise 0.5 px) with each failure and
its missing/extra joints; and the fitted/input RMS vertex error of FitPose on the walker.

Run:  python benchmarks/structure_accuracy.py [--seeds 50] [--scene-seeds 1]
"""

from __future__ import annotations

import argparse
import time
import warnings

import numpy as np

from nodegraph.nodes.pivots import estimate_all_pivots
from nodegraph.nodes.pose import fit_poses, poses_to_tracks
from nodegraph.nodes.structure import recover_structure
from nodegraph.nodes.synthetic import build_scene, scene_tracks


def joints(skeleton):
    return {frozenset((j.parent, j.child)): j for t in skeleton.trees for j in t.joints}


def check(scene, noise, seed=0, parts=6, length=100):
    model = build_scene(scene, length=length, seed=seed, parts=parts)
    tracks = scene_tracks(model, noise=noise, seed=seed)
    notes = []
    skeleton = recover_structure(tracks, estimate_all_pivots(tracks), warn=notes.append)
    got, want = joints(skeleton), joints(model.skeleton)
    worst = max((float(np.linalg.norm(got[k].pivot - want[k].pivot))
                 for k in got.keys() & want.keys()), default=0.0)
    roots_ok = [t.root for t in skeleton.trees] == [t.root for t in model.skeleton.trees]
    missing = sorted("-".join(sorted(k)) for k in want.keys() - got.keys())
    extra = sorted("-".join(sorted(k)) for k in got.keys() - want.keys())
    return dict(ok=not missing and not extra and roots_ok, worst=worst, missing=missing,
                extra=extra, roots=[t.root for t in skeleton.trees], notes=notes,
                skeleton=skeleton, tracks=tracks, model=model)


def rms(a, b):
    d = np.concatenate([np.sum((a.polygons[f] - b.polygons[f]) ** 2, -1).ravel()
                        for f in b.polygons])
    return float(np.sqrt(np.nanmean(d)))


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--seeds", type=int, default=50)
    ap.add_argument("--scene-seeds", type=int, default=1)
    args = ap.parse_args()
    warnings.simplefilter("ignore", UserWarning)
    print("scene        noise  exact  worst pivot error (px)")
    for scene in ("metronome", "contraption", "walker"):
        for noise in (0.0, 0.5, 1.0):
            res = [check(scene, noise, seed) for seed in range(args.scene_seeds)]
            ok = sum(r["ok"] for r in res)
            worst = max(r["worst"] for r in res)
            print(f"{scene:12s} {noise:5.1f}  {ok}/{len(res)}    {worst:.3f}")
    t0 = time.perf_counter()
    failures = []
    for seed in range(args.seeds):
        parts = 3 + seed % 7
        r = check("random_tree", 0.5, seed, parts)
        if not r["ok"]:
            failures.append((seed, parts, r["missing"], r["extra"], r["roots"]))
    n = args.seeds
    print(f"random_tree, noise 0.5 px, {n} seeds (3-9 parts): "
          f"{n - len(failures)}/{n} exact ({100 * (n - len(failures)) / n:.0f}%), "
          f"{time.perf_counter() - t0:.1f} s")
    for f in failures:
        print(f"  seed {f[0]} ({f[1]} parts): missing {f[2]}, extra {f[3]}, roots {f[4]}")
    for noise in (0.5, 1.0):
        r = check("walker", noise)
        clean = scene_tracks(r["model"])
        fitted = poses_to_tracks(fit_poses(r["tracks"], r["skeleton"]))
        print(f"walker noise {noise}: fitted/input RMS vertex error vs clean truth "
              f"{rms(fitted, clean) / rms(r['tracks'], clean):.3f}")


if __name__ == "__main__":
    main()
