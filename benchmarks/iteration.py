"""An artist's iteration on the quick start: change one Anticipate param, re-run.

graphs/metronome_anticipate.json is run once in a temporary copy; then the param is
changed (``--set anticipate.NAME=VALUE``) and the graph re-run: the number of pose rows
the change edits, the frames written and up to date, and the wall time are printed
against re-rendering every frame (``--force`` on the same edit), the baseline of a frame
identity that follows the whole input.

    python benchmarks/iteration.py [--set min_frames=4] [--jobs 0]
"""

from __future__ import annotations

import argparse
import os
import shutil
import sys
import tempfile
import time
import warnings

import numpy as np

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import nodegraph as ng  # noqa: E402
from nodegraph.graph.graph import apply_overrides  # noqa: E402

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--set", default="emphasis=6", metavar="PARAM=VALUE",
                    help="the Anticipate param to change (default emphasis=6)")
    ap.add_argument("--jobs", type=int, default=0)
    args = ap.parse_args()
    name, _, value = args.set.partition("=")
    override = {f"anticipate.{name}": value}
    warnings.simplefilter("ignore")
    with tempfile.TemporaryDirectory(prefix="nodegraph-it-") as tmp:
        path = os.path.join(tmp, "metronome_anticipate.json")
        shutil.copy(os.path.join(ROOT, "graphs", "metronome_anticipate.json"), path)
        t0 = time.perf_counter()
        ng.run(path, progress=False, jobs=args.jobs)
        print(f"first run: {time.perf_counter() - t0:.1f} s")
        g = ng.load(path)
        before = g.evaluate("anticipate", "poses")
        apply_overrides(g, override, from_text=True)
        after = g.evaluate("anticipate", "poses")
        rows = int(sum(not np.array_equal(a, b) for a, b in zip(before.values, after.values)))
        print(f"--set anticipate.{args.set}: {rows} of {len(before.frames)} pose rows change")
        t0 = time.perf_counter()
        stats = ng.run(path, progress=False, jobs=args.jobs, overrides_text=override)
        edit = time.perf_counter() - t0
        print(f"re-run: {stats.frames_summary()} in {edit:.1f} s")
        for sink in ("write", "write_overlay"):
            n = sum(1 for s, _ in stats.written if s == sink)
            print(f"  {sink}: {n} written")
        t0 = time.perf_counter()
        stats = ng.run(path, progress=False, jobs=args.jobs, overrides_text=override,
                       force=True)
        full = time.perf_counter() - t0
        print(f"every frame again (--force, analysis recomputed too): "
              f"{stats.frames_summary()} in {full:.1f} s")
        print(f"re-run / full re-render = {edit / full:.2f}")


if __name__ == "__main__":
    main()
