"""Structure recovery accuracy (thesis 7.3, docs/thesis.md items 8-13).

EstimatePivots + RecoverStructure at their defaults on SyntheticScene metronome,
contraption and walker at vertex noise 0, 0.5 and 1 px: whether the recovered joints and
root are exactly the true ones, and the worst pivot error against the truth; then the
random_tree property run (50 seeds, 3 to 9 parts, noise 0.5 px) with each failure and
its missing/extra joints; and the fitted/input RMS vertex error of FitPose on the walker.
Then real human motion (issue 17): the jumping-jacks landmark tracks
(data/jumping_jacks/landmark_tracks.py: the roto carried by a pose detector's landmarks)
at scales 1, 0.5 and 2 about the origin, each joint's error against the landmark, and
what the thesis's rule (decision="quality", the version-1 candidate and fit settings)
finds; the human-like walk of tests/nodes/human_motion.py (bending spine, nearly rigid
neck); last, the time of EstimatePivots + RecoverStructure per scene against the
version-1 settings in the same run (legacy: decision="quality", attach="none",
max_gap=0, loss="linear", motion="rigid"; the closest the new code comes to today's).

Run:  python benchmarks/structure_accuracy.py [--seeds 50] [--scene-seeds 1]
"""

from __future__ import annotations

import argparse
import functools
import os
import sys
import tempfile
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


ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
sys.path.insert(0, os.path.join(ROOT, "tests", "nodes"))
LEGACY_PIVOTS = dict(max_gap=0.0, loss="linear", motion="rigid")
LEGACY_STRUCTURE = dict(decision="quality", attach="none")


@functools.lru_cache(maxsize=None)
def landmark_tracks():
    """The jumping-jacks landmark tracks and their truth joints {frozenset: pivot}
    (tests/nodes/human_motion.py; made once per run)."""
    from human_motion import landmark_tracks as read_landmark_tracks
    return read_landmark_tracks(tempfile.mkdtemp(prefix="structure_accuracy_"))


def scaled(tracks, factor):
    w, h = tracks.image_size
    return tracks.replace(polygons={f: p * factor for f, p in tracks.polygons.items()},
                          image_size=(round(w * factor), round(h * factor)))


def doll(tracks, legacy=False):
    notes = []
    piv = estimate_all_pivots(tracks, **(LEGACY_PIVOTS if legacy else {}))
    sk = recover_structure(tracks, piv, warn=notes.append,
                           **(LEGACY_STRUCTURE if legacy else {}))
    return sk, notes


def real_motion() -> None:
    tracks, truth = landmark_tracks()
    print("\njumping jacks, landmark tracks (10 parts, 9 joints): error vs the landmark, px")
    names = sorted(truth, key=lambda k: sorted(k))
    print(f"{'':18s}" + "".join(f"{'-'.join(sorted(k)):>22s}" for k in names))
    for label, factor, legacy in (("quality (thesis)", 1.0, True), ("x1", 1.0, False),
                                  ("x0.5", 0.5, False), ("x2", 2.0, False)):
        sk, notes = doll(scaled(tracks, factor), legacy)
        got = {frozenset((j.parent, j.child)): j.pivot / factor
               for t in sk.trees for j in t.joints}
        cells = "".join(f"{np.linalg.norm(got[k] - truth[k]):22.3f}" if k in got
                        else f"{'-':>22s}" for k in names)
        print(f"{label:18s}{cells}")
        print(f"{'':18s}{len(set(got) & set(truth))}/9 "
              f"joints, {len(set(got) - set(truth))} wrong, roots "
              f"{[t.root for t in sk.trees]}, {sum(n.startswith('joined') for n in notes)} "
              "joined with a warning")
    from human_motion import walk_tracks
    print("\nhuman-like walk (tests/nodes/human_motion.py, 7 parts, 6 joints), seeds 0-4:")
    for legacy in (True, False):
        rows = []
        for seed in range(5):
            tr, want = walk_tracks(seed=seed)
            sk, _ = doll(tr, legacy)
            got = {(j.parent, j.child): j.pivot for t in sk.trees for j in t.joints}
            swinging = [np.linalg.norm(got[k] - v) for k, v in want.items()
                        if k != ("torso", "head") and k in got]
            rows.append((len(sk.trees), set(got) == set(want),
                         max(swinging) if swinging else float("nan")))
        print(f"  {'quality (thesis)' if legacy else 'model test':16s} subjects "
              f"{[r[0] for r in rows]}, true doll {sum(r[1] for r in rows)}/5, worst swinging "
              f"joint error {max(r[2] for r in rows):.2f} px")


def timing(repeats: int = 3) -> None:
    print("\ntime of EstimatePivots + RecoverStructure, best of "
          f"{repeats} (s): version-1 settings / defaults")
    scenes = [(s, scene_tracks(build_scene(s, length=100, seed=0), noise=1.0, seed=0))
              for s in ("metronome", "contraption", "walker")]
    scenes.append(("random_tree 9", scene_tracks(build_scene("random_tree", length=100,
                                                             seed=8, parts=9), noise=0.5, seed=8)))
    scenes.append(("jumping jacks", landmark_tracks()[0]))
    for name, tracks in scenes:
        best = {}
        for _ in range(repeats):
            for legacy in (True, False):
                t0 = time.perf_counter()
                doll(tracks, legacy)
                best[legacy] = min(best.get(legacy, np.inf), time.perf_counter() - t0)
        print(f"  {name:14s} {best[True]:7.3f} {best[False]:7.3f}  x{best[False] / best[True]:.2f}")


if __name__ == "__main__":
    main()
    real_motion()
    timing()
