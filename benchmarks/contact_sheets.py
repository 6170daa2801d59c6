"""Contact sheets of the synthetic scenes: a few frames per scene, tiled, with the
tracked polygons outlined (and the truth pivots dotted), as sRGB PNGs.

    python benchmarks/contact_sheets.py [--out out/contact_sheets] [--frames 6]
        [--width 960 --height 540] [--seed 0] [--noise 0] [--scenes walker,metronome]

Prints the folder it wrote to.  Look at them: the walker must read as a person walking.
"""

from __future__ import annotations

import argparse
import os

import cv2
import numpy as np

from nodegraph.nodes.synthetic import (SCENES, build_scene, frame_transforms, linear_to_srgb,
                                       scene_frames, scene_tracks)

#: fixed-point bits for cv2's sub-pixel drawing (vertices at 1/256 pixel)
SHIFT = 8


def _to_fixed(points: np.ndarray) -> np.ndarray:
    # our pixel centres are at +0.5, cv2's at integers
    return np.round((np.asarray(points) - 0.5) * (1 << SHIFT)).astype(np.int32)


def annotate(rgb8: np.ndarray, tracks, model, index: int) -> np.ndarray:
    """Outline every tracked polygon of frame ``index`` and dot the truth pivots."""
    img = rgb8.copy()
    scale = max(1, img.shape[0] // 540)
    for f in tracks.features:
        poly = tracks.polygons[f][index]
        if not np.isfinite(poly).all():
            continue
        cv2.polylines(img, [_to_fixed(poly)], True, (255, 255, 255), scale, cv2.LINE_AA, SHIFT)
    tf = frame_transforms(model, model.values[index])
    for tree in model.skeleton.trees:
        for j in tree.joints:
            A, b = tf[j.parent]
            p = A @ j.pivot + b
            cv2.circle(img, tuple(_to_fixed(p)), 3 * scale << SHIFT, (255, 40, 40), -1,
                       cv2.LINE_AA, SHIFT)
    return img


def contact_sheet(scene: str, n: int = 6, width: int = 960, height: int = 540,
                  seed: int = 0, noise: float = 0.0, length: int = 100,
                  columns: int = 3) -> np.ndarray:
    """An ``(rows*h, columns*w, 3)`` uint8 sRGB sheet of ``n`` frames of ``scene``."""
    model = build_scene(scene, length=length, width=width, height=height, seed=seed)
    frames, tracks = scene_frames(model), scene_tracks(model, noise=noise, seed=seed)
    idx = np.linspace(0, len(tracks.frames) - 1, n).round().astype(int)
    tiles = []
    for i in idx:
        fr = int(tracks.frames[i])
        rgb = frames.frame(fr).rgba()[..., :3]
        rgb8 = (linear_to_srgb(rgb) * 255.0 + 0.5).astype(np.uint8)
        tile = annotate(rgb8, tracks, model, i)
        cv2.putText(tile, f"{scene} {fr}", (10, 30), cv2.FONT_HERSHEY_SIMPLEX, 0.8,
                    (255, 255, 255), 2, cv2.LINE_AA)
        tiles.append(tile)
    rows = -(-n // columns)
    while len(tiles) < rows * columns:
        tiles.append(np.zeros_like(tiles[0]))
    grid = [np.concatenate(tiles[r * columns:(r + 1) * columns], axis=1) for r in range(rows)]
    return np.concatenate(grid, axis=0)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="out/contact_sheets")
    ap.add_argument("--frames", type=int, default=6)
    ap.add_argument("--width", type=int, default=960)
    ap.add_argument("--height", type=int, default=540)
    ap.add_argument("--length", type=int, default=100)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--noise", type=float, default=0.0)
    ap.add_argument("--scenes", default=",".join(SCENES))
    args = ap.parse_args(argv)
    os.makedirs(args.out, exist_ok=True)
    for scene in args.scenes.split(","):
        sheet = contact_sheet(scene, args.frames, args.width, args.height, args.seed,
                              args.noise, args.length)
        path = os.path.join(args.out, f"{scene}_seed{args.seed}.png")
        cv2.imwrite(path, cv2.cvtColor(sheet, cv2.COLOR_RGB2BGR))
        print(path)
    print(os.path.abspath(args.out))


if __name__ == "__main__":
    main()
