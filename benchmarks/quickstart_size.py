"""How much the README's quick start writes: graphs/metronome_anticipate.json run in a
temporary copy (100 frames, 960x540), its output folder and cache measured per kind of
file, against the same run with every EXR channel written as full float (the previous
default) when ``--baseline`` is given.  Goal: the output <= 400 MB.

    python benchmarks/quickstart_size.py [--frames 1001-1100] [--baseline]
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import sys
import tempfile
import time
from collections import defaultdict

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import nodegraph as ng  # noqa: E402

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")


def sizes(folder: str) -> dict[str, int]:
    out = defaultdict(int)
    for dirpath, _, files in os.walk(folder):
        for name in files:
            rel = os.path.relpath(os.path.join(dirpath, name), folder)
            kind = (os.path.dirname(rel).split(os.sep)[-1] or ".") + "/*" + \
                os.path.splitext(name)[1]
            out[kind] += os.path.getsize(os.path.join(dirpath, name))
    return dict(out)


def run(tmp: str, frames: str | None, overrides: dict | None = None) -> tuple[dict, float]:
    path = os.path.join(tmp, "metronome_anticipate.json")
    shutil.copy(os.path.join(ROOT, "graphs", "metronome_anticipate.json"), path)
    t0 = time.perf_counter()
    ng.run(path, frames=frames, progress=False, jobs=0, overrides=overrides)
    got = sizes(os.path.join(tmp, "out"))
    cache = sizes(os.path.join(tmp, ".nodegraph-cache"))
    got["(cache) .nodegraph-cache"] = sum(cache.values())
    return got, time.perf_counter() - t0


def report(label: str, got: dict, seconds: float) -> int:
    total = sum(v for k, v in got.items() if not k.startswith("(cache)"))
    print(f"{label}: {total / 1e6:.1f} MB written in out/ in {seconds:.0f} s "
          f"(and {got['(cache) .nodegraph-cache'] / 1e6:.1f} MB of cache)")
    for kind, n in sorted(got.items(), key=lambda kv: -kv[1]):
        print(f"  {kind:32s} {n / 1e6:8.1f} MB")
    return total


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--frames", default=None, help="default: the whole shot")
    ap.add_argument("--baseline", action="store_true",
                    help="also run with full float pixels and EXR overlays")
    args = ap.parse_args()
    with tempfile.TemporaryDirectory(prefix="nodegraph-qs-") as tmp:
        got, s = run(tmp, args.frames)
        total = report("quick start (half colour and mattes, PNG overlay)", got, s)
    print(f"  goal <= 400 MB: {'met' if total <= 400e6 else 'NOT met'}")
    if args.baseline:
        with tempfile.TemporaryDirectory(prefix="nodegraph-qs-") as tmp:
            got, s = run(tmp, args.frames, {"write.pixel_type": "float"})
            base = report("same run, pixel_type float", got, s)
        print(f"  half / float = {total / base:.2f}")
    print(json.dumps({"bytes": total}))


if __name__ == "__main__":
    main()
