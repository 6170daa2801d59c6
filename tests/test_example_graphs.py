"""The example graphs in graphs/ load without warnings and the main job runs."""

from __future__ import annotations

import glob
import os
import shutil
import warnings

import pytest

import nodegraph as ng
from nodegraph.io import exr

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))
GRAPHS = sorted(glob.glob(os.path.join(ROOT, "graphs", "*.json")))


def test_there_are_example_graphs():
    names = {os.path.basename(p) for p in GRAPHS}
    assert {"metronome.json", "metronome_anticipate.json", "walker_exaggerate.json",
            "contraption_spin.json", "walker_futurist.json"} <= names


@pytest.mark.parametrize("path", GRAPHS, ids=os.path.basename)
def test_example_graph_is_current(path):
    with warnings.catch_warnings():
        warnings.simplefilter("error")           # e.g. a node saved at an older version
        g = ng.load(path)
    assert g.sinks()
    # saved exactly as the code would save it (every param, current versions)
    assert g.dumps() == open(path, encoding="utf-8").read()


def test_main_job_runs_a_few_frames(tmp_path):
    src = os.path.join(ROOT, "graphs", "metronome_anticipate.json")
    path = tmp_path / "metronome_anticipate.json"
    shutil.copy(src, path)
    stats = ng.run(str(path), frames="1050-1051", progress=False)
    assert sorted(stats.written) == [("write", 1050), ("write", 1051),
                                     ("write_overlay", 1050), ("write_overlay", 1051)]
    out = tmp_path / "out" / "metronome_anticipate"
    img = exr.read_exr(str(out / "metronome_anticipate.1050.exr"))
    assert {"R", "G", "B", "A", "subject.matte"} <= set(img.pixels)
    matte = img.pixels["subject.matte"]
    assert 0 < float(matte.mean()) < 1 and float(matte.max()) == 1.0   # the beater
    hdr = exr.read_exr_header(str(out / "metronome_anticipate.1050.exr"))
    assert hdr.metadata["nodegraph:node"] == "write"
    assert hdr.metadata["nodegraph:graph"] == "metronome_anticipate.json"
    assert (out / "preview" / "metronome_anticipate.1050.png").exists()
    for name in ("metronome.skeleton.json", "anticipated.poses.csv", "beater.png"):
        assert (out / name).exists(), name


def test_the_builder_reproduces_every_example_graph():
    import importlib.util
    spec = importlib.util.spec_from_file_location(
        "build_examples", os.path.join(ROOT, "graphs", "build_examples.py"))
    builder = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(builder)
    assert set(builder.EXAMPLES) == {os.path.basename(p)[:-5] for p in GRAPHS}
    for name in builder.EXAMPLES:
        built = getattr(builder, name)()
        built.path = os.path.join(ROOT, "graphs", f"{name}.json")
        assert built.dumps() == open(built.path, encoding="utf-8").read(), name
