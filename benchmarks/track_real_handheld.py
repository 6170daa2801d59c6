#!/usr/bin/env python3
"""The real shot under a known camera move: tracked in the stabilised space
(``recipes.add_stabilised_tracking``), scored against the independent landmarks moved
the same way, next to the same crop locked off, computed in the same run.

usage: python benchmarks/track_real_handheld.py [--out DIR] [--amplitude PX]
                                                [--roll DEG] [--zoom PCT] [--seeds 8,1,2]

The jumping-jacks clip (data/jumping_jacks/, locked off) is seen through SyntheticScene's
hand-held camera (``camera_shake``: smooth random shift, roll and zoom about the frame
centre, the identity at the first frame; plate -> first frame's view) over a 40 px margin,
so the hand-held plate is 880x460 EXRs; its key shapes and the detector's landmarks are
carried into each frame's plate coordinates by the same homographies.  Hand-held:
EstimateCamera (the keys masking the subject at their frames) -> Stabilise and
TransformTracks of the keys -> TrackFeatures -> TransformTracks invert.  Locked off:
the same crop with the identity camera, TrackFeatures on it directly.  Both scored by
data/jumping_jacks/score_tracks.py; also the camera's mean corner error against the
known move.  The ratio hand-held / locked off is the figure (machines and runs vary;
the tracker's own spread on this shot is 7.3-7.5 / 13.8-15.6 px, docs/tracking.md).
"""
from __future__ import annotations

import argparse
import json
import os
import sys
import time

import cv2
import numpy as np

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
sys.path.insert(0, ROOT)
sys.path.insert(0, os.path.dirname(os.path.abspath(__file__)))
from real_shot import CLIP, KEYS, MARKS, score  # noqa: E402

MARGIN = 40


def smooth_camera(n, size, seed, amplitude, roll, zoom):
    """Plate -> reference homographies (n, 3, 3) of SyntheticScene's hand-held camera
    (:class:`nodegraph.nodes.synthetic.CameraShake`), the identity at the first frame."""
    from nodegraph.nodes.synthetic import CameraShake
    shake = CameraShake.from_param({"amplitude": amplitude, "roll": roll, "zoom": zoom,
                                    "seed": seed}, seed, 0, size)
    return shake.homographies(np.arange(n))


def to_plate(points, M):
    """World (clip) points (..., 2) into a frame's plate coordinates, ``M`` = the
    frame's plate -> world map (continuous coordinates)."""
    from nodegraph.nodes.camera import apply_homography
    return apply_homography(np.linalg.inv(M), np.asarray(points, np.float64))


def make_plate(out, H, frames_rgb, keys, marks, first):
    """Write the shaken plate (EXR), its keys and landmarks; returns their paths."""
    from nodegraph.graph.types import Image
    from nodegraph.io.exr import write_exr
    h, w = frames_rgb[0].shape[:2]
    size = (w - 2 * MARGIN, h - 2 * MARGIN)
    T = np.array([[1, 0, MARGIN], [0, 1, MARGIN], [0, 0, 1.0]])
    os.makedirs(out, exist_ok=True)
    # continuous plate -> world map of each frame; cv2 samples at pixel centres
    half = np.array([[1, 0, 0.5], [0, 1, 0.5], [0, 0, 1.0]])
    maps = [T @ Hi for Hi in H]
    for i, (rgb, M) in enumerate(zip(frames_rgb, maps)):
        Mcv = np.linalg.inv(half) @ M @ half
        img = cv2.warpPerspective(rgb, Mcv, size, flags=cv2.INTER_LANCZOS4
                                  | cv2.WARP_INVERSE_MAP, borderMode=cv2.BORDER_REFLECT)
        write_exr(os.path.join(out, f"plate.{first + i:04d}.exr"),
                  Image({c: np.ascontiguousarray(img[..., k]) for k, c in enumerate("RGB")}),
                  fsync=False)
    k = json.loads(json.dumps(keys))
    k["image_size"] = list(size)
    for feat in k["features"].values():
        for j, (n, p) in enumerate(zip(k["frames"], feat["polygons"])):
            if p is not None:
                feat["polygons"][j] = to_plate(p, maps[n - first]).tolist()
    m = json.loads(json.dumps(marks))
    for n, pts in m["frames"].items():
        a = np.array(pts, np.float64)
        a[:, :2] = to_plate(a[:, :2], maps[int(n) - first])
        m["frames"][n] = a.tolist()
    kp, mp = os.path.join(out, "keys.tracks.json"), os.path.join(out, "landmarks.json")
    json.dump(k, open(kp, "w"))
    json.dump(m, open(mp, "w"))
    return os.path.join(out, "plate.####.exr"), kp, mp, size


def run(plate_path, keys_path, out_path, handheld):
    import nodegraph as ng
    from nodegraph.recipes import add_stabilised_tracking
    g = ng.Graph()
    p = g.add("ReadImages", id="plate", path=plate_path)
    k = g.add("ReadTracks", id="keys", path=keys_path)
    if handheld:
        ids = add_stabilised_tracking(g, p, k)
        src, cam = ids["tracks"], ids["camera"]
    else:
        src, cam = g.add("TrackFeatures", id="track"), None
        g.connect(p, "frames", src, "plate")
        g.connect(k, "tracks", src, "keys")
    w = g.add("WriteTracks", id="write", path=out_path)
    g.connect(src, "tracks", w, "tracks")
    t0 = time.perf_counter()
    g.run(progress=False)
    return time.perf_counter() - t0, (g.evaluate(cam, "camera") if cam else None)


def main(argv=None):
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--out", default="/tmp/track_real_handheld")
    ap.add_argument("--amplitude", type=float, default=20.0)
    ap.add_argument("--roll", type=float, default=2.0)
    ap.add_argument("--zoom", type=float, default=3.0)
    ap.add_argument("--seeds", default="8,1,2",
                    help="camera moves to run (one hand-held run per seed)")
    a = ap.parse_args(argv)
    import warnings
    import nodegraph as ng
    warnings.filterwarnings("ignore")
    g = ng.Graph()
    v = g.add("ReadVideo", id="plate", path=CLIP)
    clip = g.evaluate(v, "frames")
    first = min(clip.frame_numbers)
    rgb = [np.stack([np.asarray(clip.frame(n).pixels[c], np.float32) for c in "RGB"], -1)
           for n in clip.frame_numbers]
    keys, marks = json.load(open(KEYS)), json.load(open(MARKS))
    h, w = rgb[0].shape[:2]
    size = (w - 2 * MARGIN, h - 2 * MARGIN)
    runs = [("locked off", np.repeat(np.eye(3)[None], len(rgb), 0))]
    for seed in (int(v) for v in a.seeds.split(",")):
        runs.append((f"hand-held (seed {seed})",
                     smooth_camera(len(rgb), size, seed, a.amplitude, a.roll, a.zoom)))
    figures = {}
    for name, H in runs:
        d = os.path.join(a.out, name.replace(" ", "_").replace("-", "_").replace("(", "")
                         .replace(")", ""))
        plate, kp, mp, _ = make_plate(d, H, rgb, keys, marks, first)
        tracks = os.path.join(d, "tracked.tracks.json")
        handheld = name != "locked off"
        secs, cam = run(plate, kp, tracks, handheld)
        s, _ = score(tracks, kp, mp)
        figures[name] = s
        line = (f"{name}: median {s['median']:.1f} px, 90th percentile {s['p90']:.1f} px, "
                f"{s['lost']:.0%} lost ({secs:.0f} s)")
        if cam is not None:
            from nodegraph.nodes.camera import corner_error
            errs = np.array([corner_error(Hc, Ht, size) for Hc, Ht in zip(cam.homographies, H)])
            ok = np.isfinite(errs)
            line += (f"; camera: {ok.sum()}/{len(H)} frames registered, mean corner error "
                     f"{errs[ok].mean():.3f} px")
        print(line, flush=True)
    lo = figures["locked off"]
    for name, hh in figures.items():
        if name != "locked off":
            print(f"ratio {name} / locked off: median {hh['median'] / lo['median']:.2f}, "
                  f"90th percentile {hh['p90'] / lo['p90']:.2f}; lost {hh['lost']:.0%} vs "
                  f"{lo['lost']:.0%}")


if __name__ == "__main__":
    main()
