"""Retexture against rough roto (issue 15): mode="matte" and mode="polygons" on the walker
with every polygon drawn ``roto_error`` px off its part, Exaggerate 1.5, against
SyntheticScene rendering the exaggerated poses.

For each roto error (default -3, 0, +3 px: inside, exact, outside) and mode, prints the
PSNR over the pixels the edit touches (the subject's true outline before or after the
edit, grown by 2 px), pooled over the frames (one MSE over all their pixels) and the
worst frame; the goals: >= 36 dB at -3, >= 34 dB at +3, >= 40 dB exact (the issue's
40.6 was measured over the subject only; over these pixels mode="polygons" itself got
39.7 with exact roto, 41.9 since holes along occluders are grown, not mean-filled).

Measured 2026-12-15 (defaults, 10 frames): polygons -3/0/+3 px 19.6/39.7/28.4 dB,
matte 37.8/39.6/35.8 dB (worst frames 36.6/38.4/34.5); estimated widths +2.93/0.00/-3.16
px; matte edge error 0.018 (closed form) against 0.212 (guided filter).
Measured 2026-12-16, Retexture version 5 (recovered texture grown across the band a
nearer part's occlusion mask takes off every frame, texel alpha from the matte):
polygons 19.7/41.9/28.8 dB, matte 39.0/41.7/36.9 dB (worst frames 37.2/39.9/35.0).
Version 6 (2026-12-16): the same at defaults; with stretch_joints 38.8/41.5/36.7 dB.
Version 10 (2026-12-16, the difference key on display-referred values, 0.02/0.09):
matte 38.8/41.7/36.8 dB (worst frames 37.1/40.0/34.9), against 39.0/41.7/36.9 with
the linear key in the same session; edge error 0.018 (closed form), 0.206 (guided).
Version 12 (2026-12-17, the rim continued a pixel inside the polygons' edges where
one part's map carries a pixel and where forward skinning is inverted): matte
38.9/41.7/36.8 dB (worst frames 37.1/40.0/34.9); with ``--stretch-joints``
38.6/41.4/36.6 against 38.7/41.5/36.6 for version 11 in the same session.
Version 13 (2026-12-17, ``motion_blur``): a motion-blurred plate, ``--motion-blur
0.5`` (SyntheticScene's shutter half the frame interval, the truth rendered with it
too; the edit's blur then differs from the source's, so no goal applies): with
Retexture's ``motion_blur`` 0.5 matte 31.0/31.2/(+3 below) dB, edge error against the
time-averaged coverage 0.103/0.080; without it (``--retexture-blur 0``) 31.3/31.1/31.2
dB, edge error 0.306/0.307/0.307.  The matte follows the blur; the re-rendered pixels
score the same, as the exaggerated motion's own blur is not the source's.  Sharp plates
(the default) are unchanged: 38.9/41.7/36.8 dB.
A short plate is harder: ``--length 10`` (3 frames scored, the clean plate from 10)
gives matte 30.2/40.9/35.3 dB: the -3 px case misses its goal, as more of the
background behind the subject is never seen.  Also the
per-part roto widths mode="matte" estimates (the truth is -roto_error) and the subject
matte's accuracy on one frame: mean alpha error over the edge pixels for the
closed-form refinement and the guided filter.

    python benchmarks/retexture_roto.py [--width 960 --height 540] [--length 40]
        [--every 4] [--errors -3,0,3] [--stretch-joints] [--matte-radius N]
        [--motion-blur S [--retexture-blur S]]
"""

from __future__ import annotations

import argparse
import os
import sys
import time

import numpy as np

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)

from nodegraph.nodes.matte import subject_matte  # noqa: E402
from nodegraph.nodes.retexture import Retexturer  # noqa: E402
from tests.nodes.render_scenes import RoughRotoWalker  # noqa: E402

GOALS = {-3.0: 36.0, 0.0: 40.0, 3.0: 34.0}


def pooled_psnr(squared_errors: list[np.ndarray]) -> float:
    mse = float(np.concatenate(squared_errors).mean())
    return float("inf") if mse == 0 else 10.0 * np.log10(1.0 / mse)


def matte_accuracy(scene: RoughRotoWalker, r: Retexturer, k: int) -> dict:
    """Mean |alpha - true coverage| over the true edge pixels of frame row ``k``."""
    n = int(scene.tracks.frames[k])
    got = r.row_matte(k, scene.plate.frame(n))
    box = got["box"]
    velocity, widest = r.blur_field(k, got["order"], got["distances"], box)
    out = {}
    for refine in ("projection", "guided"):
        a = subject_matte(got["plate"], r.background[box.slices],
                          got["distances"].min(axis=0), r.matte_low, r.matte_high,
                          r.matte_radius, r.matte_eps, r.reach, r.core, refine=refine,
                          velocity=velocity, shutter=r.motion_blur, widest=widest)
        # (against the true alpha, time-averaged over the shutter if blurred)
        out[refine] = scene.matte_edge_error(k, box, a)
    return out


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--width", type=int, default=960)
    ap.add_argument("--height", type=int, default=540)
    ap.add_argument("--length", type=int, default=40)
    ap.add_argument("--every", type=int, default=4, help="render every n-th frame")
    ap.add_argument("--errors", default="-3,0,3", help="roto errors, px")
    ap.add_argument("--stretch-joints", action="store_true",
                    help="mode=matte with stretch_joints (the real shot's graph sets it)")
    ap.add_argument("--matte-radius", type=int, default=None,
                    help="mode=matte's matte_radius (default: Retexture's)")
    ap.add_argument("--motion-blur", type=float, default=0.0,
                    help="the plate's shutter (SyntheticScene motion_blur; the truth is "
                    "rendered with it too)")
    ap.add_argument("--retexture-blur", type=float, default=None,
                    help="Retexture's motion_blur (default: the plate's)")
    args = ap.parse_args(argv)
    rows = list(range(1, args.length, args.every))
    print(f"walker {args.width}x{args.height}, {args.length} frames, Exaggerate 1.5, "
          f"motion blur {args.motion_blur}; "
          f"rows {rows[0]}..{rows[-1]} every {args.every} ({len(rows)} frames)")
    for err in (float(e) for e in args.errors.split(",")):
        scene = RoughRotoWalker(args.length, args.width, args.height, err,
                                motion_blur=args.motion_blur)
        for mode in ("polygons", "matte"):
            t0 = time.perf_counter()
            extra = {"stretch_joints": True} if mode == "matte" and args.stretch_joints else {}
            if mode == "matte" and args.matte_radius is not None:
                extra["matte_radius"] = args.matte_radius
            blur = args.motion_blur if args.retexture_blur is None else args.retexture_blur
            if mode == "matte" and blur > 0:
                extra["motion_blur"] = blur
            r = Retexturer(scene.plate, scene.tracks, scene.poses, mode=mode, **extra)
            sq, per = [], []
            for k in rows:
                out = r.render(k).stack("RGB").astype(np.float64)
                truth = scene.truth.frame(scene.poses.frames[k]).stack("RGB")
                d = ((out - truth) ** 2)[scene.touched(k)]
                sq.append(d.ravel())
                per.append(10 * np.log10(1.0 / d.mean()))
            value = pooled_psnr(sq)
            if mode == "polygons":
                baseline = value
            goal = GOALS.get(err)
            verdict = "" if mode == "polygons" or goal is None else \
                f"  (goal >= {goal:.0f}: {'met' if value >= goal else 'NOT met'}; " \
                f"mode=polygons here {baseline:.1f})"
            print(f"  roto {err:+.0f} px  {mode:8s}: {value:5.1f} dB pooled, worst frame "
                  f"{min(per):5.1f}, best {max(per):5.1f}; "
                  f"{(time.perf_counter() - t0) / len(rows):.2f} s/frame{verdict}")
            if mode == "matte":
                widths = np.array(list(r.fit_roto().values()))
                print(f"      estimated roto widths (truth {-err:+.1f}): mean "
                      f"{widths.mean():+.2f}, range {widths.min():+.2f}..{widths.max():+.2f}")
                acc = matte_accuracy(scene, r, args.length // 2)
                print("      matte edge error (mean |alpha - coverage| on edge pixels): "
                      + ", ".join(f"{k} {v:.3f}" for k, v in acc.items()))


if __name__ == "__main__":
    main()
