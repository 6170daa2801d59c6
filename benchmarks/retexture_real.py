"""Retexture on the real jumping-jacks clip, Exaggerate 1.5: side-by-side PNGs to look at.

The plate is decoded with PyAV (rgb24, sRGB -> linear float); the tracks are the
landmark tracks (``data/jumping_jacks/landmark_tracks.py``: each key polygon carried by
its two end landmarks: rough roto on real motion, no hands or feet in any polygon); the
doll is built from that script's truth joints (structure recovery on this motion is
another issue's), the poses fitted (FitPose) and exaggerated x1.5 (Exaggerate).  Each
chosen frame is written as ``plate | mode="polygons" | mode="matte"`` (sRGB PNG), and a
crop of the subject at twice the size.  Printed: the roto widths mode="matte" estimated
per part and seconds per frame of each mode.

Looked at 2026-12-16 (Retexture version 5, frames 11, 21, 25, 40, 55, 61, 70): raised
hands and the feet move with their forearms and shins (version 2 left fragments of the
hands behind at 11, 21, 61), the shoulders and the shirt's sides are continuous (no dark
seam along the torso polygon), no sky dragged in with the grown limb polygons.  Still
wrong: the inpainted clean plate shows where the head leaves the neck (11, 21, 55: no
frame sees behind the neck), a faint seam at the waist and knees, and the poses
themselves at 40 and 70 (the fitted torso turns 51 degrees at 70, 74 exaggerated).
Version 6 with --stretch-joints (2026-12-16): at 55, where the head is moved ~40 px up
and right, a neck of the subject's skin now joins chin and shoulders (stretched
diagonally); the sky still shows beside it where the old neck was, left of the new one,
and at 11 the neck (inside the torso's polygon, so rigid with it) is unchanged.

    python data/jumping_jacks/landmark_tracks.py data/jumping_jacks/jumping_jacks.keys.tracks.json \\
        data/jumping_jacks/jumping_jacks.landmarks.json /tmp/retexture/lm.tracks.json \\
        --truth /tmp/retexture/lm.truth.json
    python benchmarks/retexture_real.py /tmp/retexture/lm.tracks.json /tmp/retexture/lm.truth.json \\
        --out /tmp/retexture/real [--frames 11,25,40,55,70] [--reach 16] [--bg-dilate 4] \\
        [--stretch-joints]
"""

from __future__ import annotations

import argparse
import json
import os
import sys
import time

import av
import cv2
import numpy as np

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)

from nodegraph.graph.types import FeatureRef, Frames, Image, Joint, Skeleton, Tree  # noqa: E402
from nodegraph.io.datafiles import read_tracks  # noqa: E402
from nodegraph.nodes.exaggerate import exaggerate_poses  # noqa: E402
from nodegraph.nodes.pose import fit_poses  # noqa: E402
from nodegraph.nodes.retexture import Retexturer, background_plate  # noqa: E402
from nodegraph.nodes.synthetic import linear_to_srgb, srgb_to_linear  # noqa: E402
from real_shot import CLIP  # noqa: E402


class DecodedClip:
    """The clip's frames (1-based) as 8-bit sRGB, converted to linear float on request."""

    def __init__(self, path: str):
        with av.open(path) as container:
            self.rgb = [f.to_ndarray(format="rgb24") for f in container.decode(video=0)]

    def __call__(self, n: int) -> Image:
        lin = srgb_to_linear(self.rgb[int(n) - 1].astype(np.float32) / 255.0).astype(np.float32)
        return Image({c: np.ascontiguousarray(lin[..., i]) for i, c in enumerate("RGB")})


def doll_from_truth(tracks, truth_path: str) -> Skeleton:
    """The skeleton of the truth joints (pivots at frame 1), references the tracks' frame-1
    polygons, layers the tracks'."""
    truth = json.load(open(truth_path))
    joints = [Joint(j["parent"], j["child"], np.asarray(j["pivot"], float))
              for j in truth["joints"]]
    parents = {j.child for j in joints}
    roots = [p for p in truth["parts"] if p not in parents]
    order, queue = [], list(roots)
    while queue:                                 # parents before children
        p = queue.pop(0)
        for j in joints:
            if j.parent == p:
                order.append(j)
                queue.append(j.child)
    feats = {f: FeatureRef(tracks.polygons[f][0], float(tracks.layers[f][0]))
             for f in truth["parts"]}
    trees = [Tree(r, tuple(j for j in order if j.parent == r or j.parent in
                           _descendants(r, order))) for r in roots]
    return Skeleton(trees, feats, int(tracks.frames[0]), tracks.image_size)


def _descendants(root, joints):
    out, frontier = set(), {root}
    while frontier:
        nxt = {j.child for j in joints if j.parent in frontier}
        out |= nxt
        frontier = nxt
    return out


def to_png(rgb: np.ndarray) -> np.ndarray:
    return (np.clip(linear_to_srgb(np.clip(rgb, 0, None)), 0, 1) * 255 + 0.5).astype(np.uint8)[..., ::-1]


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("tracks")
    ap.add_argument("truth")
    ap.add_argument("--out", default="/tmp/retexture/real")
    ap.add_argument("--frames", default="11,25,40,55,70")
    ap.add_argument("--reach", type=float, default=16.0)
    ap.add_argument("--factor", type=float, default=1.5)
    ap.add_argument("--stretch-joints", action="store_true",
                    help="mode=matte with stretch_joints (the neck stretches under a turned head)")
    ap.add_argument("--bg-dilate", type=int, default=-1, help="BackgroundPlate dilate over "
                    "all frames (default: each Retexture builds its own)")
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    clip = DecodedClip(CLIP)
    h, w = clip.rgb[0].shape[:2]
    plate = Frames(range(1, len(clip.rgb) + 1), [(c, "float") for c in "RGB"], (0, 0, w, h),
                   clip)
    tracks = read_tracks(args.tracks)
    skeleton = doll_from_truth(tracks, args.truth)
    edited = exaggerate_poses(fit_poses(tracks, skeleton), args.factor)
    background = None
    if args.bg_dilate >= 0:
        rgb, names, unseen = background_plate(plate, tracks, len(clip.rgb), args.bg_dilate)
        background = Image({n: rgb[..., i] for i, n in enumerate(names)})
        print(f"clean plate: {int(unseen.sum())} pixels never clear (inpainted)")
    renderers = {"polygons": Retexturer(plate, tracks, edited, background, mode="polygons"),
                 "matte": Retexturer(plate, tracks, edited, background, reach=args.reach,
                                     stretch_joints=args.stretch_joints)}
    widths = renderers["matte"].fit_roto()
    print("estimated roto widths (px, + = the matte reaches beyond the polygon):",
          ", ".join(f"{f} {v:+.1f}" for f, v in widths.items()))
    rows = {int(n): k for k, n in enumerate(edited.frames)}
    seconds = {m: [] for m in renderers}
    for n in (int(v) for v in args.frames.split(",")):
        panels = [plate.frame(n).stack("RGB")]
        for mode, r in renderers.items():
            t0 = time.perf_counter()
            panels.append(r.render(rows[n]).stack("RGB"))
            seconds[mode].append(time.perf_counter() - t0)
        side = np.concatenate([to_png(p) for p in panels], axis=1)
        cv2.imwrite(os.path.join(args.out, f"side_{n:03d}.png"), side)
        # the subject, twice the size: polygons and matte where they differ most
        ys, xs = np.nonzero(np.abs(panels[2] - panels[0]).max(-1) > 0.02)
        if len(ys):
            y0, y1 = max(0, ys.min() - 10), min(h, ys.max() + 10)
            x0, x1 = max(0, xs.min() - 10), min(w, xs.max() + 10)
            crop = np.concatenate([to_png(p[y0:y1, x0:x1]) for p in panels], axis=1)
            cv2.imwrite(os.path.join(args.out, f"crop_{n:03d}.png"),
                        cv2.resize(crop, None, fx=2, fy=2, interpolation=cv2.INTER_NEAREST))
    for mode, s in seconds.items():
        print(f"{mode}: {np.median(s):.2f} s/frame (median of {len(s)}, first includes "
              "the clean plate and roto fit)")
    print(f"wrote {args.out}/side_*.png (plate | polygons | matte) and crop_*.png")


if __name__ == "__main__":
    main()
