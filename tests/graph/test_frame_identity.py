"""A frame's identity follows what the frame uses: an edit of k pose rows re-renders k
frames of the re-textured plate and of its overlay; an analysis change re-renders all."""

from __future__ import annotations

import numpy as np

import nodegraph as ng
from nodegraph import cli
from nodegraph.io.exr import read_exr
from nodegraph.recipes import add_doll_analysis

FIRST, LENGTH = 1001, 24


def iteration_graph(tmp_path) -> str:
    g = ng.Graph()
    sc = g.add("SyntheticScene", id="scene", scene="metronome", length=LENGTH,
               width=160, height=90)
    fit = add_doll_analysis(g, sc)["fit"]
    g.set("pivots", interval=8)
    edit = g.add("OverridePose", id="edit", component="beater", mode="add", values=0.3,
                 frames="1005-1007")
    g.connect(fit, "poses", edit, "poses")
    rt = g.add("Retexture", id="retexture", background_samples=5)
    g.connect(sc, "frames", rt, "plate")
    g.connect(sc, "tracks", rt, "tracks")
    g.connect(edit, "poses", rt, "poses")
    w = g.add("WriteImages", id="write", path="out/rt.####.exr")
    g.connect(rt, "frames", w, "frames")
    tt = g.add("PoseToTracks", id="edited_tracks")
    g.connect(edit, "poses", tt, "poses")
    ov = g.add("OverlayTracks", id="overlay", labels=False)
    g.connect(rt, "frames", ov, "frames")
    g.connect(tt, "tracks", ov, "tracks")
    wo = g.add("WriteImages", id="write_overlay", path="out/ov.####.png")
    g.connect(ov, "frames", wo, "frames")
    return g.save(str(tmp_path / "iterate.json"))


def written(stats, sink) -> list[int]:
    return sorted(n for s, n in stats.written if s == sink)


def edited_rows(path, **params) -> set[int]:
    """Frames whose pose row differs between the graph's edit and ``params``."""
    g = ng.load(path)
    before = g.evaluate("edit", "poses")
    g.set("edit", **params)
    after = g.evaluate("edit", "poses")
    return {int(f) for f, a, b in zip(before.frames, before.values, after.values)
            if not np.array_equal(a, b)}


def test_an_edit_of_k_pose_rows_rewrites_k_frames_and_an_analysis_change_all(
        tmp_path, capsys):
    path = iteration_graph(tmp_path)
    every = list(range(FIRST, FIRST + LENGTH))
    stats = ng.run(path, progress=False, jobs=1)
    assert written(stats, "write") == every and written(stats, "write_overlay") == every
    # widen the edited range by two frames: two rows change, the others are identical
    change = {"frames": "1005-1009"}
    k = edited_rows(path, **change)
    assert k == {1008, 1009}
    status = cli.main(["run", path, "--jobs", "1", "--set", "edit.frames=1005-1009"])
    assert status == 0
    last = capsys.readouterr().err.strip().splitlines()[-1]
    assert f"{2 * len(k)} written, {2 * (LENGTH - len(k))} up to date" in last, last
    g = ng.load(path)
    g.set("edit", **change)
    g.save()
    stats = ng.run(path, progress=False, jobs=1)      # and nothing left to do
    assert stats.written == [] and len(stats.skipped) == 2 * LENGTH
    # the frames kept are what a full render of the edited graph gives
    fresh = tmp_path / "fresh"
    fresh.mkdir()
    g.save(str(fresh / "iterate.json"))
    ng.run(str(fresh / "iterate.json"), frames="1002,1008,1020", progress=False, jobs=1)
    for n in (1002, 1008, 1020):
        a = read_exr(str(tmp_path / "out" / f"rt.{n}.exr"))
        b = read_exr(str(fresh / "out" / f"rt.{n}.exr"))
        assert a.pixels and set(a.pixels) == set(b.pixels), n
        for c in a.pixels:
            np.testing.assert_array_equal(a.pixels[c], b.pixels[c], err_msg=f"{n} {c}")
    # an analysis change that moves every pose row (another pivot method: the pivot
    # moves by a fraction of a pixel) renders every frame again
    before = g.evaluate("edit", "poses")
    g.set("pivots", method="motion_field")
    g.save(path)
    after = g.evaluate("edit", "poses")
    assert all(not np.array_equal(a, b) for a, b in zip(before.values, after.values))
    stats = ng.run(path, progress=False, jobs=1)
    assert written(stats, "write") == every and written(stats, "write_overlay") == every


def test_frames_without_a_signature_follow_the_whole_input(tmp_path):
    from tests.graph.enginetestnodes import frame_chain
    g, path = frame_chain(tmp_path, length=6)
    ng.run(path, progress=False, jobs=1)
    g.set("src", length=7)              # the source's params: every frame is new
    g.save()
    stats = ng.run(path, progress=False, jobs=1)
    assert len(stats.written) == 7
