"""Disk cache read/write speed: data-only entries (nodegraph.graph.cachecodec) against
the pickled entries they replace, on the 800-frame walker's analysis.

SyntheticScene walker (800 frames) -> EstimatePivots -> RecoverStructure -> FitPose; each
node's outputs are written as cache entries and read back, once as data-only entries
through DiskCache (encode, checksum, atomic write; read, checksum, decode) and once as
the old format did it (pickle, sha256, the same atomic write; read, sha256,
pickle.loads).  Runs are interleaved so machine noise hits both alike; the medians and
the ratio data-only / pickle are printed per direction.  Goal: within 1.5x.

    python benchmarks/cache_io.py [--length 800] [--repeats 7]
"""

from __future__ import annotations

import argparse
import hashlib
import os
import pickle
import statistics
import sys
import tempfile
import time

sys.path.insert(0, os.path.join(os.path.dirname(os.path.abspath(__file__)), ".."))

import nodegraph as ng  # noqa: E402
from nodegraph.graph import cachecodec  # noqa: E402
from nodegraph.graph.evaluate import DiskCache  # noqa: E402
from nodegraph.graph.types import hash_values  # noqa: E402
from nodegraph.graph.atomic import atomic_write  # noqa: E402
from nodegraph.recipes import add_doll_analysis  # noqa: E402


def analysis_values(length: int) -> dict:
    """Every node's outputs dict of the walker analysis, by node id."""
    g = ng.Graph()
    sc = g.add("SyntheticScene", id="scene", scene="walker", length=length)
    ids = add_doll_analysis(g, sc)
    out = {"tracks": {"tracks": g.evaluate(sc, "tracks")}}
    for name, port in (("pivots", "pivots"), ("structure", "skeleton"), ("fit", "poses")):
        out[name] = {port: g.evaluate(ids[name], port)}
    return out


class PickleCache(DiskCache):
    """The previous format: MAGIC1 + sha256(pickle) + pickle, same atomic write."""

    def put(self, key, value, label="value"):
        payload = pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL)
        blob = b"NGCACHE1" + hashlib.sha256(payload).digest() + payload

        def write(tmp):
            with open(tmp, "wb") as f:
                f.write(blob)
        atomic_write(self.path(key) + ".pkl", write)

    def get(self, key, label=""):
        with open(self.path(key) + ".pkl", "rb") as f:
            blob = f.read()
        if hashlib.sha256(blob[40:]).digest() != blob[8:40]:
            raise ValueError("checksum")
        return pickle.loads(blob[40:])


def one_pass(cache, values) -> tuple[float, float]:
    keys = {k: hash_values("bench", k) for k in values}
    t0 = time.perf_counter()
    for k, v in values.items():
        cache.put(keys[k], v)
    t1 = time.perf_counter()
    for k, v in values.items():
        got = cache.get(keys[k])
        assert got is not None
    t2 = time.perf_counter()
    return t1 - t0, t2 - t1


def main() -> None:
    ap = argparse.ArgumentParser()
    ap.add_argument("--length", type=int, default=800)
    ap.add_argument("--repeats", type=int, default=7)
    args = ap.parse_args()
    t0 = time.perf_counter()
    values = analysis_values(args.length)
    print(f"walker analysis, {args.length} frames, computed in "
          f"{time.perf_counter() - t0:.1f} s")
    sizes = {}
    for k, v in values.items():
        blob = cachecodec.encode_entry("k", v)
        sizes[k] = (len(blob), len(pickle.dumps(v, protocol=pickle.HIGHEST_PROTOCOL)))
        print(f"  {k:10s} entry {sizes[k][0] / 1e3:9.1f} kB   pickle {sizes[k][1] / 1e3:9.1f} kB")
    # every decoded value equals the original
    for k, v in values.items():
        back = cachecodec.decode_entry(cachecodec.encode_entry("k", v), "k")
        assert hash_values(back) == hash_values(v), k
    times = {"data-only": [], "pickle": []}
    with tempfile.TemporaryDirectory(prefix="nodegraph-bench-") as tmp:
        caches = {"data-only": DiskCache(os.path.join(tmp, "ngc")),
                  "pickle": PickleCache(os.path.join(tmp, "pkl"))}
        for kind, c in caches.items():        # warm-up: folders made, code paths hot
            one_pass(c, values)
        for _ in range(args.repeats):
            for kind, c in caches.items():
                times[kind].append(one_pass(c, values))
    print(f"cache entries of the 4 analysis nodes, medians of {args.repeats} interleaved runs:")
    for i, what in enumerate(("write", "read")):
        med = {k: statistics.median(t[i] for t in v) for k, v in times.items()}
        for k, v in times.items():
            lo, hi = min(t[i] for t in v), max(t[i] for t in v)
            print(f"  {what:5s} {k:9s} {med[k] * 1e3:8.2f} ms (range {lo * 1e3:.2f}-{hi * 1e3:.2f})")
        print(f"  {what:5s} data-only / pickle = {med['data-only'] / med['pickle']:.2f}x "
              "(goal <= 1.5x)")


if __name__ == "__main__":
    main()
