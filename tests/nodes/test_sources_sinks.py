"""Source and sink nodes through the graph API: an exact EXR sequence copy, resume,
missing frames, and every data file read back through its Read node."""

from __future__ import annotations

import json
import os
from pathlib import Path

import numpy as np
import OpenEXR
import pytest

import nodegraph as ng
from nodegraph.errors import ImageIOError, NodegraphError
from nodegraph.graph.types import (FeatureRef, Image, Joint, PivotPair, Pivots, Poses,
                                   Skeleton, Tracks, Tree)
from nodegraph.io import datafiles, exr
from nodegraph.nodes.pose import pose_labels
from nodegraph.nodes.sinks import WriteImage
from nodegraph.nodes.sources import read_sequence

FRAMES = (1001, 1002, 1003)
DISPLAY = (0, 0, 24, 16)          # x, y, width, height
DATA = (3, 2, 15, 10)             # strictly inside the display window


def _box(x, y, w, h):
    return (np.array([x, y], np.int32), np.array([x + w - 1, y + h - 1], np.int32))


def _plate_channels(frame):
    rng = np.random.default_rng(frame)
    h, w = DATA[3], DATA[2]
    px = {c: rng.normal(0.4, 0.3, (h, w)).astype(np.float16) for c in "RGBA"}
    px["Z"] = (rng.random((h, w)) * 1e4).astype(np.float32)
    px["id"] = rng.integers(2**24, 2**32 - 1, (h, w), dtype=np.uint32)
    return px


def _write_plate(folder, frames=FRAMES):
    """A multi-channel plate written straight with the OpenEXR bindings: half RGBA,
    float Z, uint id, a data window inside the display window, fps, pixel aspect,
    per-frame timecode and custom attributes."""
    from fractions import Fraction
    pattern = os.path.join(folder, "plate.####.exr")
    for f in frames:
        tc = OpenEXR.TimeCode()
        tc.hours, tc.minutes, tc.seconds, tc.frame = 1, 0, 41, f - 1000
        header = {"compression": OpenEXR.PIZ_COMPRESSION, "type": OpenEXR.scanlineimage,
                  "dataWindow": _box(*DATA), "displayWindow": _box(*DISPLAY),
                  "pixelAspectRatio": 2.0, "framesPerSecond": Fraction(24000, 1001),
                  "timeCode": tc, "studio:shot": "sq010_sh020", "studio:take": 4,
                  "studio:gain": 0.5, "studio:offset": np.array([1.5, -2.0], np.float32)}
        OpenEXR.File(header, _plate_channels(f)).write(exr.frame_path(pattern, f))
    return pattern


def _copy_graph(src, dst, **write_params):
    g = ng.Graph()
    a = g.add("ReadImages", id="plate", path=src)
    b = g.add("WriteImages", id="out", path=dst, **write_params)
    g.connect(a, "frames", b, "frames")
    return g


def test_read_write_copy_is_exact(tmp_path):
    src = _write_plate(str(tmp_path))
    dst = str(tmp_path / "out" / "copy.%04d.exr")
    g = _copy_graph(src, dst)
    stats = g.run(progress=False)
    assert sorted(n for _, n in stats.written) == list(FRAMES)
    for f in FRAMES:
        s_path, d_path = exr.frame_path(src, f), exr.frame_path(dst, f)
        s_head, d_head = exr.read_exr_header(s_path), exr.read_exr_header(d_path)
        # channels and their pixel types
        assert d_head.channels == s_head.channels
        assert dict(d_head.channels) == {"R": "half", "G": "half", "B": "half",
                                         "A": "half", "Z": "float", "id": "uint"}
        # windows: the output's data window is the display window
        assert d_head.display_window == DISPLAY == d_head.data_window
        # content identical in the display window, bit for bit
        s_img, d_img = exr.read_exr(s_path), exr.read_exr(d_path)
        for name in s_img.channels:
            assert np.array_equal(d_img.pixels[name].view(np.uint8),
                                  s_img.pixels[name].view(np.uint8)), (f, name)
        raw = _plate_channels(f)
        x, y, w, h = DATA
        assert np.array_equal(d_img.pixels["id"][y:y + h, x:x + w], raw["id"])
        assert not d_img.pixels["id"][:y].any()
        # header intact, plus the stamps
        sm, dm = s_img.metadata, d_img.metadata
        for key in ("framesPerSecond", "PixelAspectRatio", "timeCode", "studio:shot",
                    "studio:take", "studio:gain", "studio:offset", "screenWindowCenter",
                    "screenWindowWidth"):
            assert dm[key] == sm[key], key
        assert dm["timeCode"] == f"01:00:41:{f - 1000:02d}"
        assert dm["framesPerSecond"] == [24000, 1001]
        assert dm["PixelAspectRatio"] == 2.0
        assert dm["nodegraph:node"] == "out"
        assert dm["nodegraph:hash"] and dm["compression"] == "zip"
        assert set(dm) - set(sm) <= {"nodegraph:hash", "nodegraph:node", "nodegraph:graph"}


def test_frames_are_lazy_and_keep_plate_metadata(tmp_path, monkeypatch):
    src = _write_plate(str(tmp_path))
    calls = []
    real = exr.read_exr
    monkeypatch.setattr("nodegraph.nodes.sources.read_exr",
                        lambda *a, **k: calls.append(a[1]) or real(*a, **k))
    g = ng.Graph()
    a = g.add("ReadImages", path=src)
    frames = g.evaluate(a, "frames")
    assert frames.frame_numbers == FRAMES and calls == []       # header only, so far
    assert frames.channels == (("R", "half"), ("G", "half"), ("B", "half"),
                               ("A", "half"), ("Z", "float"), ("id", "uint"))
    assert frames.display_window == DISPLAY
    assert frames.pixel_aspect == 2.0
    assert frames.metadata["framesPerSecond"] == [24000, 1001]
    img = frames.frame(1002)
    assert calls == [1002] and img.shape == (16, 24)
    assert img.metadata["timeCode"] == "01:00:41:02"            # the frame's own


def test_sequence_pickles_to_worker_processes(tmp_path):
    import pickle
    src = _write_plate(str(tmp_path))
    frames = read_sequence(src)
    clone = pickle.loads(pickle.dumps(frames))
    assert np.array_equal(clone.frame(1003).pixels["id"], frames.frame(1003).pixels["id"])


def test_first_last_and_missing_frames(tmp_path):
    src = _write_plate(str(tmp_path), frames=(1001, 1003))
    frames = read_sequence(src)
    assert frames.frame_numbers == (1001, 1002, 1003)           # the gap is a frame
    with pytest.raises(ImageIOError, match=r"plate\.1002\.exr \(frame 1002\).*missing"):
        frames.frame(1002)
    black = read_sequence(src, missing="black").frame(1002)
    assert black.pixels["id"].dtype == np.uint32 and not black.pixels["R"].any()
    held = read_sequence(src, missing="hold").frame(1002)
    assert np.array_equal(held.pixels["id"], exr.read_exr(exr.frame_path(src, 1001)).pixels["id"])
    assert read_sequence(src, first=1003).frame_numbers == (1003,)
    assert read_sequence(src, first=999, last=1001, missing="hold").frame(999).shape == (16, 24)
    with pytest.raises(ImageIOError, match="no frame of 2000-2001"):
        read_sequence(src, first=2000, last=2001)
    with pytest.raises(ImageIOError, match="no frames found"):
        read_sequence(str(tmp_path / "none.####.exr"))
    with pytest.raises(ImageIOError, match="no frame number token"):
        read_sequence(str(tmp_path / "plate.exr"))


def test_missing_frame_error_through_the_graph_names_path_and_frame(tmp_path):
    src = _write_plate(str(tmp_path), frames=(1001, 1003))
    g = _copy_graph(src, str(tmp_path / "o.####.exr"))
    with pytest.raises(NodegraphError, match=r"plate\.1002\.exr \(frame 1002\)"):
        g.run(progress=False)
    assert os.path.exists(tmp_path / "o.1001.exr")
    assert not os.path.exists(tmp_path / "o.1002.exr")


def test_changed_channels_in_a_later_frame_are_refused(tmp_path):
    src = _write_plate(str(tmp_path), frames=(1001,))
    exr.write_exr(exr.frame_path(src, 1002),
                  Image({"R": np.zeros((16, 24), np.float32)}), display_window=DISPLAY)
    frames = read_sequence(src)
    with pytest.raises(ImageIOError, match=r"frame 1002\).*no channel 'G'"):
        frames.frame(1002)


def test_resume_skips_frames_with_the_same_hash(tmp_path):
    src = _write_plate(str(tmp_path))
    dst = str(tmp_path / "r.####.exr")
    g = _copy_graph(src, dst)
    assert len(g.run(progress=False).written) == 3
    again = g.run(progress=False)
    assert again.written == [] and len(again.skipped) == 3
    os.unlink(exr.frame_path(dst, 1002))
    part = g.run(progress=False)
    assert [n for _, n in part.written] == [1002] and len(part.skipped) == 2
    forced = g.run(frames="1001", force=True, progress=False)
    assert [n for _, n in forced.written] == [1001]
    g.set("out", compression="piz")              # another param: another hash
    assert len(g.run(progress=False).written) == 3
    assert exr.read_exr_header(exr.frame_path(dst, 1003)).metadata["compression"] == "piz"


def test_preview_sequence(tmp_path):
    src = _write_plate(str(tmp_path))
    g = _copy_graph(src, str(tmp_path / "o.####.exr"),
                    preview=str(tmp_path / "prev" / "o.####.png"))
    g.run(frames="1002", progress=False)
    assert os.path.exists(tmp_path / "prev" / "o.1002.png")
    assert not os.path.exists(tmp_path / "prev" / "o.1001.png")


def test_write_images_refuses_a_path_without_frame_token(tmp_path):
    # refused when the graph is built (or loaded), before any analysis has run
    src = _write_plate(str(tmp_path), frames=(1001,))
    with pytest.raises(NodegraphError, match="frame number token") as e:
        _copy_graph(src, str(tmp_path / "o.exr"))
    assert "'out'" in str(e.value) and "'path'" in str(e.value)
    with pytest.raises(NodegraphError, match="'preview'.*previews are .png"):
        _copy_graph(src, str(tmp_path / "o.####.exr"), preview=str(tmp_path / "p.####.tif"))
    with pytest.raises(NodegraphError, match="'path'.*still is written as"):
        ng.Graph().add("WriteImage", path=str(tmp_path / "still.tif"))
    # a graph file holding such a path fails to load, naming the node
    good = _copy_graph(src, "o.####.exr").save(str(tmp_path / "g.json"))
    doc = json.loads(Path(good).read_text())
    for node in doc["nodes"]:
        if node["id"] == "out":
            node["params"]["path"] = "o.exr"
    Path(good).write_text(json.dumps(doc))
    with pytest.raises(NodegraphError, match="'out'.*frame number token"):
        ng.load(good)


def test_saved_graph_runs_with_relative_paths(tmp_path):
    _write_plate(str(tmp_path))
    g = _copy_graph("plate.####.exr", "renders/copy.####.exr")
    path = g.save(str(tmp_path / "copy.json"))
    ng.run(path, frames="1001-1002")
    out = exr.read_exr(str(tmp_path / "renders" / "copy.1001.exr"))
    assert out.metadata["nodegraph:graph"] == "copy.json"
    assert not os.path.exists(tmp_path / "renders" / "copy.1003.exr")


class _Ctx:
    """The few members of the evaluator's context a non-frame sink uses."""

    def __init__(self, **params):
        self.params = params
        self.metadata = {"nodegraph:graph": "g.json", "nodegraph:node": "still"}
        self.node_hash = "h" * 64
        self.node_id = "still"


def test_write_image_by_extension(tmp_path):
    img = Image({"R": np.full((4, 5), 0.18, np.float16), "G": np.zeros((4, 5), np.float16),
                 "B": np.zeros((4, 5), np.float16), "id": np.arange(20, dtype=np.uint32).reshape(4, 5)},
                {"displayWindow": [10, 20, 5, 4], "framesPerSecond": [25, 1]})
    WriteImage().compute(_Ctx(path=str(tmp_path / "s.exr"), compression="zip"), image=img)
    back = exr.read_exr(str(tmp_path / "s.exr"))
    assert back.pixels["id"].dtype == np.uint32 and back.metadata["framesPerSecond"] == [25, 1]
    assert back.metadata["displayWindow"] == [10, 20, 5, 4]
    assert back.metadata["nodegraph:node"] == "still"
    assert back.metadata["nodegraph:hash"] == "h" * 64
    WriteImage().compute(_Ctx(path=str(tmp_path / "s.png"), compression="zip"), image=img)
    import OpenImageIO as oiio
    inp = oiio.ImageInput.open(str(tmp_path / "s.png"))
    try:    # an 8-bit RGB preview (no alpha in the image), not an EXR named .png
        assert inp.format_name() == "png"
        assert (inp.spec().width, inp.spec().height, inp.spec().nchannels) == (5, 4, 3)
        assert str(inp.spec().format) == "uint8"
    finally:
        inp.close()


# ------------------------------------------------------------------------ data files

def _data():
    sq = np.array([[0.0, 0.0], [10.0, 0.0], [10.0, 10.0], [0.0, 10.0]])
    sk = Skeleton(trees=(Tree("torso", (Joint("torso", "arm", [5.0, 1 / 3], quality=0.9),)),),
                  features={"torso": FeatureRef(sq, 2), "arm": FeatureRef(sq + 0.1, 1)},
                  frame1=1001, image_size=(64, 48))
    frames = np.arange(1001, 1004)
    tr = Tracks(frames=frames, image_size=(64, 48),
                polygons={"torso": np.stack([sq + 0.1 * i for i in range(3)]),
                          "arm": np.stack([sq * 1 / 3 + i for i in range(3)])},
                layers={"torso": 2, "arm": [1, 1, 3]})
    pv = Pivots(pairs=(PivotPair("arm", "torso", [5.0, 0.1], 0.1, 0.2, 0.0, 0.9,
                                 estimates=[[1, 2]], weights=[1.0], angles=[0.3]),),
                method="affine_svd", frames=frames)
    labels = pose_labels(sk)
    po = Poses(values=np.arange(3 * len(labels), dtype=float).reshape(3, -1) / 7,
               labels=labels, skeleton=sk, frames=frames, times=frames + 0.5)
    return tr, sk, pv, po


@pytest.mark.parametrize("kind", ["Tracks", "Skeleton", "Pivots", "Poses"])
def test_read_write_data_file_nodes_round_trip(tmp_path, kind):
    tr, sk, pv, po = _data()
    sk_path = str(tmp_path / "in.skeleton.json")
    datafiles.write_skeleton(sk_path, sk)
    src = str(tmp_path / f"in.{kind.lower()}")
    dst = str(tmp_path / f"out.{kind.lower()}")
    value = {"Tracks": tr, "Skeleton": sk, "Pivots": pv, "Poses": po}[kind]
    getattr(datafiles, f"write_{kind.lower()}")(src, value)
    g = ng.Graph()
    extra = {"skeleton": sk_path} if kind == "Poses" else {}
    r = g.add(f"Read{kind}", path=src, **extra)
    w = g.add(f"Write{kind}", path=dst)
    g.connect(r, kind.lower(), w, kind.lower())
    g.run(progress=False)
    assert Path(dst).read_text() == Path(src).read_text()
    read_back = g.evaluate(r)
    if kind != "Poses":
        assert read_back.content_hash() == value.content_hash()
    else:   # the CSV holds values, labels, frames and times; not layers or annotations
        assert read_back.labels == po.labels
        assert np.array_equal(read_back.frames, po.frames)
        assert np.array_equal(read_back.values, po.values)
        assert np.array_equal(read_back.times, po.times)
        assert read_back.skeleton.content_hash() == sk.content_hash()


def test_read_node_error_names_the_file(tmp_path):
    bad = tmp_path / "bad.tracks.json"
    bad.write_text(json.dumps({"format": "nodegraph.tracks", "version": 1}))
    g = ng.Graph()
    r = g.add("ReadTracks", path=str(bad))
    with pytest.raises(NodegraphError, match="bad.tracks.json"):
        g.evaluate(r)
