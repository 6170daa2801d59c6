#!/usr/bin/env python3
"""The README's jumping-jacks figure from a run of graphs/jumping_jacks.json.

    nodegraph run graphs/jumping_jacks.json
    python docs/jumping_jacks_image.py [--frames 21,35,66] [--out docs/images/jumping_jacks.jpg]

Top row: the tracked parts and the recovered doll over the plate (the graph's
OverlayTracks PNGs); bottom row: the motion exaggerated x1.5 and re-textured (its
preview PNGs); each cropped to the subject.  Needs only cv2 and numpy.
"""

from __future__ import annotations

import argparse
import os
import sys

import cv2
import numpy as np

HERE = os.path.dirname(os.path.abspath(__file__))
OUT = os.path.join(HERE, "..", "graphs", "out", "jumping_jacks")


def main(argv=None) -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", default="21,35,66")
    ap.add_argument("--out", default=os.path.join(HERE, "images", "jumping_jacks.jpg"))
    ap.add_argument("--crop", default="240,720", help="x range of the subject, px")
    a = ap.parse_args(argv)
    x0, x1 = (int(v) for v in a.crop.split(","))
    rows = []
    for folder, pattern in (("tracks", "jumping_jacks_tracks.{:04d}.png"),
                            ("preview", "jumping_jacks.{:04d}.png")):
        tiles = []
        for f in (int(v) for v in a.frames.split(",")):
            path = os.path.join(OUT, folder, pattern.format(f))
            img = cv2.imread(path)
            if img is None:
                sys.exit(f"{path}: missing; run graphs/jumping_jacks.json first")
            tiles.append(img[:, x0:x1])
        rows.append(np.hstack(tiles))
    sheet = np.vstack(rows)
    jpeg = a.out.lower().endswith((".jpg", ".jpeg"))
    cv2.imwrite(a.out, sheet, [cv2.IMWRITE_JPEG_QUALITY, 88] if jpeg else [])
    print(a.out)


if __name__ == "__main__":
    main()
