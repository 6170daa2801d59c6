"""Frame tasks in local worker processes and on a Dask LocalCluster."""

from __future__ import annotations

import os

import pytest

import nodegraph as ng


@pytest.fixture
def plugin_env(monkeypatch):
    # workers must know the test node types too
    monkeypatch.setenv("NODEGRAPH_PLUGINS", "tests.graph.enginetestnodes")
    root = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))
    monkeypatch.setenv("PYTHONPATH", root + os.pathsep + os.environ.get("PYTHONPATH", ""))


def build(tmp_path, name):
    g = ng.Graph()
    r = g.add("TestRamp", id="ramp", length=24, first=1001)
    s = g.add("TestFrameSource", id="src")
    w = g.add("TestWriteFrames", id="out", path="frames/f.####.txt")
    g.connect(r, "timemap", s, "timemap")
    g.connect(s, "frames", w, "frames")
    os.makedirs(tmp_path / name, exist_ok=True)
    return g.save(str(tmp_path / name / "graph.json"))   # each with its own cache


def read_all(folder):
    folder = os.path.join(folder, "frames")
    return {f: open(os.path.join(folder, f)).read() for f in sorted(os.listdir(folder))}


def test_process_pool_matches_single_process_and_reads_analysis_from_cache(tmp_path, plugin_env):
    serial = build(tmp_path, "serial")
    ng.run(serial, progress=False)
    pooled = build(tmp_path, "pooled")
    stats = ng.run(pooled, jobs=2, progress=False)
    a, b = read_all(tmp_path / "serial"), read_all(tmp_path / "pooled")
    assert len(a) == 24 and a == b
    # the analysis ran once, in the parent; workers found it in the disk cache
    assert stats.nodes["ramp"].computed == 1
    assert stats.nodes["ramp"].disk_hits >= 1
    assert len(stats.written) == 24
    again = ng.run(pooled, jobs=2, progress=False)
    assert len(again.skipped) == 24 and not again.written


@pytest.mark.slow
def test_dask_local_cluster_matches_single_process(tmp_path, plugin_env):
    pytest.importorskip("distributed")
    serial = build(tmp_path, "serial")
    ng.run(serial, progress=False)
    dask_run = build(tmp_path, "dask")
    stats = ng.run(dask_run, scheduler="local:2", progress=False)
    assert read_all(tmp_path / "serial") == read_all(tmp_path / "dask")
    assert len(stats.written) == 24 and stats.nodes["ramp"].computed == 1
