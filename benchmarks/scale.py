"""Speed-up of frame rendering with local jobs and a Dask LocalCluster (issue 8).

Renders the frames of a walker Retexture graph (SyntheticScene walker -> pivots ->
structure -> pose fit -> Exaggerate -> Retexture -> WriteImages, 1920x1080 by default)
with the analysis already in the disk cache, with 1 and 2 local jobs and with a
2-worker LocalCluster, each at default library threading and with every library pinned
to one thread.  Configurations are interleaved over rounds; medians and speed-up ratios
against 1 job are printed.

    python benchmarks/scale.py            # 48 frames, 1920x1080, 2 rounds
    python benchmarks/scale.py --quick    # 12 frames, 960x540, 1 round
"""

from __future__ import annotations

import argparse
import os
import shutil
import statistics
import sys
import tempfile
import time

sys.path.insert(0, os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

import nodegraph as ng  # noqa: E402
from nodegraph.graph import parallel  # noqa: E402
from nodegraph.recipes import add_doll_analysis  # noqa: E402


def build(folder: str, frames: int, width: int, height: int) -> str:
    g = ng.Graph()
    scene = g.add("SyntheticScene", id="scene", scene="walker", length=frames,
                  width=width, height=height, noise=0.5)
    fit = add_doll_analysis(g, scene)["fit"]
    ex = g.add("Exaggerate", id="exaggerate", factor=1.5)
    rt = g.add("Retexture", id="retexture")
    w = g.add("WriteImages", id="write", path="out/run/frame.####.exr", compression="zip")
    g.connect(fit, "poses", ex, "poses")
    g.connect(scene, "frames", rt, "plate")
    g.connect(scene, "tracks", rt, "tracks")
    g.connect(ex, "poses", rt, "poses")
    g.connect(rt, "frames", w, "frames")
    return g.save(os.path.join(folder, "scale.json"))


def timed_run(path: str, out: str, jobs: int, scheduler: str | None, pinned: bool) -> float:
    shutil.rmtree(os.path.join(os.path.dirname(path), "out", out), ignore_errors=True)
    saved = {k: os.environ.get(k) for k in parallel.THREAD_VARS}
    if pinned:
        os.environ.update(parallel.thread_env(1))
        parallel.configure_threads(1)
    try:
        t0 = time.perf_counter()
        stats = ng.run(path, overrides={"write.path": f"out/{out}/frame.####.exr"},
                       jobs=jobs, scheduler=scheduler, progress=False)
        wall = time.perf_counter() - t0
    finally:
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
        if pinned:
            parallel.configure_threads(os.cpu_count() or 1)
    assert stats.nodes["fit"].computed == 0, "the analysis should come from the cache"
    return wall


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true")
    ap.add_argument("--frames", type=int)
    ap.add_argument("--rounds", type=int)
    args = ap.parse_args()
    frames = args.frames or (12 if args.quick else 48)
    width, height = (960, 540) if args.quick else (1920, 1080)
    rounds = args.rounds or (1 if args.quick else 2)
    folder = tempfile.mkdtemp(prefix="nodegraph-scale-")
    path = build(folder, frames, width, height)
    print(f"walker Retexture render, {frames} frames at {width}x{height}, "
          f"{os.cpu_count()} cores, {rounds} round(s); analysis first:")
    t0 = time.perf_counter()
    g = ng.load(path)
    g.run(outputs=["exaggerate"], progress=False)
    g.evaluate("retexture", "frames")
    print(f"  analysis (cached from now on): {time.perf_counter() - t0:.1f} s")
    configs = [("1 job", 1, None), ("2 jobs", 2, None), ("LocalCluster x2", 1, "local:2")]
    times: dict[tuple[str, bool], list[float]] = {}
    for r in range(rounds):
        for pinned in (False, True):
            for name, jobs, sched in configs:
                key = (name, pinned)
                wall = timed_run(path, f"{name.replace(' ', '_')}_{pinned}_{r}", jobs,
                                 sched, pinned)
                times.setdefault(key, []).append(wall)
                print(f"  round {r + 1} {'pinned ' if pinned else 'default'} {name:16s}"
                      f" {wall:7.2f} s  ({wall / frames:.3f} s/frame)", flush=True)
    print()
    print(f"{'threads':8s} {'backend':16s} {'median s':>9s} {'s/frame':>8s} {'speed-up':>9s}")
    for pinned in (False, True):
        base = statistics.median(times[("1 job", pinned)])
        for name, _, _ in configs:
            med = statistics.median(times[(name, pinned)])
            print(f"{'pinned' if pinned else 'default':8s} {name:16s} {med:9.2f} "
                  f"{med / frames:8.3f} {base / med:8.2f}x")
    shutil.rmtree(folder, ignore_errors=True)


if __name__ == "__main__":
    main()
