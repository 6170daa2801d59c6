"""The cache's data-only entries: every value a node caches round-trips exactly, and an
entry crafted to run code when unpickled is never executed, only reported and replaced."""

from __future__ import annotations

import json
import pickle
import warnings

import numpy as np
import pytest

import nodegraph as ng
from nodegraph.graph import cachecodec
from nodegraph.graph.evaluate import DiskCache, Evaluator
from nodegraph.graph.types import (PORT_TYPES, Camera, FeatureRef, Frames, Image, Joint,
                                   PivotPair, Pivots, Poses, Skeleton, TimeMap, Tracks,
                                   Tree, hash_values)

from . import enginetestnodes as tn


@pytest.fixture(autouse=True)
def reset_counts():
    tn.CALLS.clear()


def roundtrip(value, key="k"):
    return cachecodec.decode_entry(cachecodec.encode_entry(key, value), key)


def same(a, b) -> bool:
    return type(a) is type(b) and hash_values(a) == hash_values(b)


# ------------------------------------------------------------------ hand-made values


def sample_values() -> dict:
    """One value of every port type but Frames, with the awkward parts filled in."""
    nan = float("nan")
    frames = np.arange(1001, 1004)
    poly = np.arange(3 * 4 * 2, dtype=float).reshape(3, 4, 2)
    poly[1, 2] = nan
    tracks = Tracks(frames, (320, 180), {"a": poly, "b": poly + 1.5},
                    {"a": [0, 1, 0], "b": 2.0}, confidence={"a": [0.5, nan, 1.0]})
    pair = PivotPair("a", "b", [1.0, 2.0], r1=0.1, quality=0.7,
                     estimates=[[1, 2], [3, 4]], weights=[0.5, 0.5], angles=[0.1, 0.2],
                     reliable=False, note="few intervals")
    pivots = Pivots((pair,), method="motion_field", frames=frames)
    skel = Skeleton((Tree("b", (Joint("b", "a", [1.0, 2.0], quality=0.9),)),),
                    {"a": FeatureRef(poly[0], 1.0), "b": FeatureRef(poly[0] + 1, 0.0)},
                    frame1=1001, image_size=(320, 180))
    poses = Poses(np.random.default_rng(0).normal(size=(3, 5)),
                  ("b.phi", "b.r", "b.theta", "b.s", "a.theta"), skel, frames,
                  times=[1001.0, 1001.5, 1003.0], layers={"a": [0.0, 1.0, 0.0]},
                  annotations={"windows": [{"label": "a.theta", "frames": (1001, 1003),
                                            "L": np.array([1.0, nan]), "ok": True,
                                            "q": np.float64(0.25), "n": np.int64(3)}],
                               "notes": None, 7: "int key"})
    timemap = TimeMap(frames, [1001.0, 1002.5, 1003.0], annotations={"mode": "salience"})
    image = Image({"R": np.full((4, 6), 0.5, np.float16),
                   "Z": np.linspace(0, 1, 24, dtype=np.float32).reshape(4, 6),
                   "id": np.arange(24, dtype=np.uint32).reshape(4, 6)},
                  {"displayWindow": (0, 0, 6, 4), "framesPerSecond": [24, 1],
                   "nodegraph:hash": "abc", "inf": float("inf")})
    H = np.repeat(np.eye(3)[None], 3, axis=0)
    H[2] = nan
    camera = Camera(frames, 1001, "homography", (320, 180), H)
    return {"Tracks": tracks, "Pivots": pivots, "Skeleton": skel, "Poses": poses,
            "TimeMap": timemap, "Image": image, "Camera": camera}


def test_every_port_type_but_frames_round_trips_exactly():
    values = sample_values()
    assert set(values) == set(PORT_TYPES) - {"Frames"}, "a port type without a sample"
    for name, v in values.items():
        back = roundtrip({"out": v})["out"]
        assert same(back, v), name
    back = roundtrip(values["Tracks"])
    assert np.isnan(back.confidence["a"][1]) and back.image_size == (320, 180)
    back = roundtrip(values["Poses"])
    ann = back.annotations
    assert ann[7] == "int key" and ann["windows"][0]["frames"] == (1001, 1003)
    assert type(ann["windows"][0]["q"]) is np.float64 and ann["windows"][0]["ok"] is True
    img = roundtrip(values["Image"])
    assert [img.pixels[c].dtype for c in "R Z id".split()] == [np.float16, np.float32, np.uint32]
    assert img.metadata["inf"] == float("inf") and img.metadata["displayWindow"] == (0, 0, 6, 4)


def test_plain_data_round_trips_and_anything_else_is_refused():
    value = (np.zeros((2, 3), np.float32), ["R", "G"], np.array([True, False]),
             {"x": 1, (1, 2): [None, 2.5, float("-inf")]}, np.array(["a", "bc"]))
    back = roundtrip(value)
    assert same(back, value) and isinstance(back, tuple) and back[3][(1, 2)][2] == -np.inf
    for bad in (object(), {1, 2}, np.array([object()]), Frames([1], [("R", "float")],
                                                                (0, 0, 1, 1), None),
                lambda: 1):
        with pytest.raises(cachecodec.CacheCodecError):
            cachecodec.encode_entry("k", {"x": [bad]})


def test_an_entry_for_another_key_or_layout_is_refused(monkeypatch):
    blob = cachecodec.encode_entry("one", TimeMap([1], [1.0]))
    with pytest.raises(cachecodec.CacheFormatError, match="another node hash"):
        cachecodec.decode_entry(blob, "two")
    # code whose port types have other fields (another layout digest)
    monkeypatch.setattr(cachecodec, "_LAYOUT", ["another layout"])
    with pytest.raises(cachecodec.CacheFormatError, match="other port type fields"):
        cachecodec.decode_entry(blob, "one")


# ---------------------------------------------------- every registered node's values


def _auto_graph(tmp_path):
    """A graph holding every registered node type that can be wired automatically from
    a small synthetic walker: inputs by port type, required paths to files written from
    the walker's own values."""
    from nodegraph.io import datafiles
    g = ng.Graph(base_dir=str(tmp_path))
    sc = g.add("SyntheticScene", id="scene", scene="walker", length=12, width=192,
               height=108)
    piv = g.add("EstimatePivots", id="pivots", interval=4)
    g.connect(sc, "tracks", piv, "tracks")
    pool = {"Frames": (sc, "frames"), "Tracks": (sc, "tracks"),
            "Skeleton": (sc, "truth_skeleton"), "Poses": (sc, "truth_poses"),
            "Pivots": (piv, "pivots")}
    truth = {t: g.evaluate(*pool[t]) for t in ("Tracks", "Skeleton", "Poses", "Pivots")}
    files = {"tracks": tmp_path / "w.tracks.json", "skeleton": tmp_path / "w.skeleton.json",
             "pivots": tmp_path / "w.pivots.json", "poses": tmp_path / "w.poses.csv"}
    datafiles.write_tracks(str(files["tracks"]), truth["Tracks"])
    datafiles.write_skeleton(str(files["skeleton"]), truth["Skeleton"])
    datafiles.write_pivots(str(files["pivots"]), truth["Pivots"])
    datafiles.write_poses(str(files["poses"]), truth["Poses"])
    by_type = {"ReadTracks": {"path": files["tracks"]}, "ReadSkeleton": {"path": files["skeleton"]},
               "ReadPivots": {"path": files["pivots"]},
               "ReadPoses": {"path": files["poses"], "skeleton": files["skeleton"]},
               "OverridePose": {"component": "thigh_l", "keys": [[1001, 0.0], [1012, 1.0]]}}
    reg = {k: v for k, v in ng.registry().items() if v.__module__.startswith("nodegraph.")}
    added, pending = {"SyntheticScene": sc, "EstimatePivots": piv}, sorted(reg)
    for _ in range(4):             # a few passes: later nodes feed on earlier ones
        for name in list(pending):
            cls = reg[name]
            if name in added or cls.is_sink() or any(
                    i.type_name not in pool for i in cls.inputs if not i.optional):
                continue
            params = {k: str(v) if hasattr(v, "is_file") else v
                      for k, v in by_type.get(name, {}).items()}
            for p in cls.params:
                if p.required and p.name not in params:
                    params = None         # a param this test cannot guess
                    break
            if params is None:
                continue
            nid = g.add(name, id=name.lower(), **params)
            for i in cls.inputs:
                # optional images (backgrounds) stay unconnected: nodes then build
                # their own through ctx.cached, which this test is about too
                if i.type_name in pool and not (i.optional and i.type_name == "Image"):
                    g.connect(*pool[i.type_name], nid, i.name)
            added[name] = nid
            for o in cls.outputs:
                pool.setdefault(o.type_name, (nid, o.name))
    return g, added, reg


#: the package's nodes whose outputs are cached; every one must be exercised
CORE = {"EstimatePivots", "RecoverStructure", "FitPose", "PoseToTracks", "Anticipate",
        "Exaggerate", "OverridePose", "TimeMap", "Retime", "BackgroundPlate",
        "FuturistComposite", "CartoonFilter", "ReadTracks", "ReadSkeleton", "ReadPivots",
        "ReadPoses"}


def test_every_registered_nodes_cached_values_round_trip(tmp_path, monkeypatch):
    g, added, reg = _auto_graph(tmp_path)
    puts = []
    real_put = DiskCache.put

    def recording_put(self, key, value, label="value"):
        puts.append((label, value))
        real_put(self, key, value, label)     # the codec refuses what it cannot store

    monkeypatch.setattr(DiskCache, "put", recording_put)
    ev = Evaluator(g, cache_dir=str(tmp_path / "cache"), progress=False)
    for name, nid in list(added.items()):
        try:
            out = ev.outputs(nid)
        except ng.NodegraphError:
            if name in CORE:
                raise
            del added[name]            # another family's node this data cannot feed
            continue
        for v in out.values():
            if isinstance(v, Frames):      # lazy frames may cache sequence work too
                v.frame(v.frame_numbers[0])
    labels = " ".join(lab for lab, _ in puts)
    for lab, v in puts:
        assert same(roundtrip(v), v), lab
    # the package's own nodes that produce cacheable values were all exercised
    for name in CORE & set(reg):
        assert f"({name})" in labels, f"{name}'s outputs never reached the cache"
    assert "ctx.cached('background')" in labels      # Retexture's own cached value
    # nodes this test cannot wire (their params need data it does not have) still only
    # declare port types the codec stores (the samples above)
    samples = sample_values()
    for name, cls in reg.items():
        for o in cls.outputs:
            assert o.type_name == "Frames" or o.type_name in samples, (name, o.name)
    # a second evaluator reads every entry back from disk with the same hashes
    ev2 = Evaluator(g, cache_dir=str(tmp_path / "cache"), progress=False)
    for name, nid in added.items():
        if not any(o.type is Frames for o in reg[name].outputs):
            assert same(ev2.outputs(nid), ev.outputs(nid)), name
    assert sum(s.disk_hits for s in ev2.stats.nodes.values()) > 0


# -------------------------------------------------------- an entry that would run code


class _RunsCode:
    """Unpickling this creates ``marker`` (any callable would do: os.system...)."""

    def __init__(self, marker):
        self.marker = str(marker)

    def __reduce__(self):
        return (open, (self.marker, "w"))


def _header_blob(key: str, value_tree, arrays: bytes, count: int) -> bytes:
    import struct
    header = json.dumps({"format": cachecodec.FORMAT, "layout": cachecodec.types_layout(),
                         "key": key, "arrays": count, "value": value_tree}).encode()
    rest = struct.pack("<Q", len(header)) + header + arrays
    import hashlib
    return cachecodec.MAGIC + hashlib.sha256(rest).digest() + rest


def _object_npy(obj) -> bytes:
    import io
    buf = io.BytesIO()
    np.lib.format.write_array(buf, np.array([obj], dtype=object), allow_pickle=True)
    return buf.getvalue()


def _crafted_entries(key: str, marker) -> dict:
    """Entries with a valid magic and checksum whose content is a live pickle."""
    import hashlib
    payload = pickle.dumps({"timemap": _RunsCode(marker)})
    return {
        # the checksummed payload is a pickle (what the old cache would have loaded)
        "pickle payload": cachecodec.MAGIC + hashlib.sha256(payload).digest() + payload,
        # a well-formed header whose array record is an object array: a pickle inside
        # the .npy format
        "pickled npy record": _header_blob(key, {"$d": [["timemap", {"$a": 0}]]},
                                           _object_npy(_RunsCode(marker)), 1),
        # a header naming a class the cache does not know (and one it might import)
        "foreign class": _header_blob(key, {"$o": "os.system", "f": {}}, b"", 0),
    }


def test_the_crafted_pickles_are_live(tmp_path):
    """The payloads below do run code when unpickled: the test would catch a loader
    that unpickled them."""
    marker = tmp_path / "ran"
    entries = _crafted_entries("k", marker)
    pickle.loads(entries["pickle payload"][40:])
    assert marker.exists()
    marker.unlink()
    np.lib.format.read_array(__import__("io").BytesIO(_object_npy(_RunsCode(marker))),
                             allow_pickle=True)
    assert marker.exists()


@pytest.mark.parametrize("kind", ["pickle payload", "pickled npy record", "foreign class"])
def test_a_planted_entry_never_runs_and_is_recomputed(tmp_path, kind):
    g, path = tn.ramp_chain(tmp_path)
    ng.run(path, progress=False)
    clean = (tmp_path / "out" / "times.json").read_text()
    g = ng.load(path)
    ev = Evaluator(g, cache_dir=g.effective_cache_dir())
    key = ev.node_hash("scale")
    entry = DiskCache(g.effective_cache_dir()).path(key)
    marker = tmp_path / "ran"
    blob = _crafted_entries(key, marker)[kind]
    assert cachecodec.check_entry(blob)           # the checksum is right
    with open(entry, "wb") as f:
        f.write(blob)
    (tmp_path / "out" / "times.json").unlink()
    tn.CALLS.clear()
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        ng.run(path, progress=False)
    assert not marker.exists()
    notes = [str(w.message) for w in caught if entry in str(w.message)]
    assert notes and "recomputing" in notes[0] and "node 'scale'" in notes[0], notes
    assert tn.CALLS["TestScale"] == 1 and tn.CALLS["TestRamp"] == 0
    assert (tmp_path / "out" / "times.json").read_text() == clean
    # the entry was replaced by a good one: the next run reads it
    tn.CALLS.clear()
    (tmp_path / "out" / "times.json").unlink()
    ng.run(path, progress=False)
    assert tn.CALLS["TestScale"] == 0 and not marker.exists()


def test_old_pickled_entries_are_never_opened(tmp_path, monkeypatch):
    import hashlib
    g, path = tn.ramp_chain(tmp_path)
    ng.run(path, progress=False)
    cache = DiskCache(g.effective_cache_dir())
    marker = tmp_path / "ran"
    for entry in list((tmp_path / ".nodegraph-cache").rglob("*.ngc")):
        payload = pickle.dumps(_RunsCode(marker))
        old = entry.with_suffix(".pkl")         # where the pickled cache kept it
        old.write_bytes(b"NGCACHE1" + hashlib.sha256(payload).digest() + payload)
        entry.unlink()
    tn.CALLS.clear()
    ng.run(path, progress=False)
    assert not marker.exists() and tn.CALLS["TestScale"] == 1
    assert cache.path("x").endswith(".ngc")
