"""The real test shot's files and its scoring, shared by the benchmarks that use it."""

from __future__ import annotations

import json
import os
import subprocess
import sys

ROOT = os.path.join(os.path.dirname(os.path.abspath(__file__)), "..")
DATA = os.path.join(ROOT, "data", "jumping_jacks")
CLIP = os.path.join(DATA, "jumping_jacks.mp4")
KEYS = os.path.join(DATA, "jumping_jacks.keys.tracks.json")
MARKS = os.path.join(DATA, "jumping_jacks.landmarks.json")
SCORE = os.path.join(DATA, "score_tracks.py")


def score(path: str, keys: str = KEYS, marks: str = MARKS) -> tuple[dict, list[str]]:
    """``score_tracks.py``'s figures for a tracks file against the landmarks (the
    shot's, or ``keys`` and ``marks`` carried into another plate's coordinates): the
    summary (``median``, ``p90`` px, ``lost`` share, ``parts``) and its printed lines."""
    r = subprocess.run([sys.executable, SCORE, path, keys, marks, "--json"],
                       capture_output=True, text=True, check=True)
    lines = r.stdout.strip().splitlines()
    return json.loads(lines[-2]), [line for i, line in enumerate(lines) if i != len(lines) - 2]


def track_graph(out_path: str, keys: str = KEYS, clip: str = CLIP, **params):
    """The real shot's tracking graph: ReadVideo of ``clip`` (the shot, or a clip made
    from it) and the key shapes (ReadTracks of ``keys``) into TrackFeatures (``params``
    its params), written by WriteTracks to ``out_path``.  Returns the graph and the
    node ids ``(plate, keys, track, write)``."""
    import nodegraph as ng
    g = ng.Graph()
    v = g.add("ReadVideo", id="plate", path=clip)
    k = g.add("ReadTracks", id="keys", path=keys)
    t = g.add("TrackFeatures", id="track", **params)
    w = g.add("WriteTracks", id="write_tracks", path=out_path)
    g.connect(v, "frames", t, "plate")
    g.connect(k, "tracks", t, "keys")
    g.connect(t, "tracks", w, "tracks")
    return g, (v, k, t, w)
