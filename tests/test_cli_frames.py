"""`nodegraph run --frames 5-5` on a 100-frame EXR sequence reads one frame, writes one."""

from __future__ import annotations

import os

import numpy as np

import nodegraph as ng
from nodegraph import cli
from nodegraph.graph.types import Image
from nodegraph.io import exr


def test_one_frame_of_a_hundred_reads_one_and_writes_one(tmp_path, monkeypatch):
    plates = tmp_path / "plates"
    plates.mkdir()
    for n in range(1, 101):
        img = Image({c: np.full((6, 8), n / 100, np.float16) for c in "RGBA"})
        exr.write_exr(str(plates / f"shot.{n:04d}.exr"), img, compression="none")
    g = ng.Graph()
    r = g.add("ReadImages", id="plate", path="plates/shot.####.exr")
    w = g.add("WriteImages", id="copy", path="out/copy.####.exr")
    g.connect(r, "frames", w, "frames")
    path = g.save(str(tmp_path / "copy.json"))

    reads = []
    real = exr.read_exr
    monkeypatch.setattr("nodegraph.nodes.sources.read_exr",
                        lambda p, *a, **k: reads.append(os.path.basename(p)) or real(p, *a, **k))
    assert cli.main(["run", path, "--frames", "5-5", "--quiet"]) == 0
    assert reads == ["shot.0005.exr"]
    assert sorted(os.listdir(tmp_path / "out")) == ["copy.0005.exr"]
    out = exr.read_exr(str(tmp_path / "out" / "copy.0005.exr"))
    assert np.array_equal(out.pixels["R"], np.full((6, 8), 0.05, np.float16))
