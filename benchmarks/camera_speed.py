"""Speed and accuracy of EstimateCamera on a hand-held 1920x1080 plate.

    python benchmarks/camera_speed.py [--frames 12] [--width 1920 --height 1080]
        [--scene walker]

Renders a SyntheticScene with camera_shake (20 px, 2 degrees roll, 3% zoom), then times
:func:`nodegraph.nodes.camera.estimate_camera` per frame (the plate's frames already
decoded to grey, so only the registration is timed) with and without the subject's
tracks as a foreground mask.  Baseline in the same run: a plain ``cv2.
findTransformECC`` homography registration of each frame against the first (OpenCV's
own direct method, no masks, no pyramid) at the same analysis resolution, timed on
the same grey frames, printed as a ratio.  Also prints the mean corner error against the true camera.  Goal: <= 0.3 s per
frame.
"""

from __future__ import annotations

import argparse
import time

import cv2
import numpy as np

import nodegraph as ng
from nodegraph.nodes.camera import (analysis_factor, analysis_gray, corner_error,
                                    estimate_camera, from_cv, polygon_mask,
                                    polygons_at)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--scene", default="walker")
    ap.add_argument("--frames", type=int, default=12)
    ap.add_argument("--width", type=int, default=1920)
    ap.add_argument("--height", type=int, default=1080)
    args = ap.parse_args(argv)
    w, h, n = args.width, args.height, args.frames
    g = ng.Graph()
    s = g.add("SyntheticScene", scene=args.scene, length=n, width=w, height=h,
              camera_shake={"amplitude": 20, "roll": 2, "zoom": 3, "seed": 3})
    frames, tracks = g.evaluate(s, "frames"), g.evaluate(s, "tracks")
    truth = g.evaluate(s, "truth_camera").homographies
    grays = [analysis_gray(frames.frame(f)) for f in frames.frame_numbers]
    masks = [polygon_mask(polygons_at(tracks, f), (h, w), 8.0)
             for f in frames.frame_numbers]
    print(f"{args.scene} {w}x{h}, {n} frames (first = reference)")
    per = {}
    for label, fg in (("tracks", lambda i: masks[i]), ("none", None)):
        t0 = time.perf_counter()
        H, _ = estimate_camera(grays, fg)
        per[label] = (time.perf_counter() - t0) / (n - 1)
        err = np.mean([corner_error(H[i], truth[i], (w, h)) for i in range(1, n)])
        print(f"  EstimateCamera foreground={label:6s} {per[label]:.3f} s/frame, "
              f"mean corner error {err:.3f} px")
    # the baseline at EstimateCamera's analysis resolution (half, for 1920 wide)
    f = analysis_factor(w, 1024)
    small = [cv2.resize(a, (w // f, h // f), interpolation=cv2.INTER_AREA) for a in grays]
    S, Si = np.diag([f, f, 1.0]), np.diag([1.0 / f, 1.0 / f, 1.0])
    t0 = time.perf_counter()
    errs = []
    crit = (cv2.TERM_CRITERIA_COUNT | cv2.TERM_CRITERIA_EPS, 50, 1e-6)
    for i in range(1, n):
        W = np.eye(3, dtype=np.float32)
        try:
            _, W = cv2.findTransformECC(small[0], small[i], W, cv2.MOTION_HOMOGRAPHY, crit,
                                        None, 5)
            Hs = S @ from_cv(np.linalg.inv(W.astype(np.float64))) @ Si
            errs.append(corner_error(Hs / Hs[2, 2], truth[i], (w, h)))
        except cv2.error:
            errs.append(float("nan"))
    base = (time.perf_counter() - t0) / (n - 1)
    print(f"  baseline cv2.findTransformECC   {base:.3f} s/frame, mean corner error "
          f"{np.nanmean(errs):.3f} px ({np.isnan(errs).sum()} failed)")
    print(f"  ratio EstimateCamera(tracks) / baseline: {per['tracks'] / base:.2f}")


if __name__ == "__main__":
    main()
