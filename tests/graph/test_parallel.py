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


def frames_through(tmp_path, length, node_type, **params):
    """A saved graph: test frames -> one ``node_type`` filter -> a frame writer."""
    g = ng.Graph()
    s = g.add("TestFrameSource", id="src", length=length)
    f = g.add(node_type, **params)
    w = g.add("TestWriteFrames", id="out", path="frames/f.####.txt")
    g.connect(s, "frames", f, "frames")
    g.connect(f, "frames", w, "frames")
    return g.save(str(tmp_path / "graph.json"))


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


def test_two_processes_on_one_cache_both_finish_with_identical_outputs(tmp_path, plugin_env):
    import subprocess
    import sys
    path = build(tmp_path, "race")
    cmd = [sys.executable, "-m", "nodegraph.cli", "run", path, "--quiet"]
    procs = [subprocess.Popen(cmd, stdout=subprocess.PIPE, stderr=subprocess.PIPE,
                              text=True) for _ in range(2)]
    outs = [p.communicate(timeout=120) for p in procs]
    assert [p.returncode for p in procs] == [0, 0], outs
    frames = read_all(tmp_path / "race")
    assert len(frames) == 24
    assert all(len(v.split()) == 2 for v in frames.values())   # complete files only
    cache = tmp_path / "race" / ".nodegraph-cache"
    assert not [p for p in cache.rglob("*") if p.name.endswith(".tmp")]
    # a third run finds everything done and valid
    stats = ng.run(path, progress=False)
    assert len(stats.skipped) == 24 and stats.nodes["ramp"].computed == 0


@pytest.mark.slow
def test_dask_worker_that_dies_is_replaced_and_the_run_completes(tmp_path, plugin_env):
    pytest.importorskip("distributed")
    path = frames_through(tmp_path, 12, "TestDieOnce", id="die", marker="died.marker",
                          frame=5)
    stats = ng.run(path, scheduler="local:2", progress=False)
    assert (tmp_path / "died.marker").exists()          # a worker did die
    # the dead worker's half-written temporary file is left; the frame itself is whole
    frames = {k: v for k, v in read_all(tmp_path).items() if not k.endswith(".tmp")}
    assert len(frames) == 12 and len(stats.written) == 12
    assert [float(v.split()[0]) for v in frames.values()] == list(range(1, 13))


def test_workers_do_not_recompute_what_the_parent_had_only_in_memory(tmp_path, plugin_env,
                                                                      monkeypatch):
    monkeypatch.chdir(tmp_path)
    g = ng.Graph()                  # unsaved: no cache folder of its own
    r = g.add("TestRamp", id="ramp", length=6, first=1001)
    s = g.add("TestFrameSource", id="src")
    w = g.add("TestWriteFrames", id="out", path="frames/f.####.txt")
    g.connect(r, "timemap", s, "timemap")
    g.connect(s, "frames", w, "frames")
    g.evaluate("ramp")              # in memory only
    stats = g.run(jobs=2, progress=False)
    assert len(stats.written) == 6
    # the parent had it memoised, the workers found it in the run's disk cache
    assert stats.nodes["ramp"].computed == 0 and stats.nodes["ramp"].disk_hits >= 1


def test_a_worker_resolves_an_unsaved_graphs_paths_against_the_parents_folder(
        tmp_path, monkeypatch, plugin_env):
    from nodegraph.graph.parallel import render_frames_task
    project, elsewhere = tmp_path / "project", tmp_path / "worker"
    project.mkdir()
    elsewhere.mkdir()
    monkeypatch.chdir(project)
    g = ng.Graph()
    s = g.add("TestFrameSource", id="src", length=3)
    w = g.add("TestWriteFrames", id="out", path="frames/f.####.txt")
    g.connect(s, "frames", w, "frames")
    monkeypatch.chdir(elsewhere)    # a Dask worker's working folder is its own
    statuses, _ = render_frames_task(g.to_dict(), None, str(tmp_path / "cache"), False,
                                     "out", [2], str(project))
    assert statuses == [(2, "written")]
    assert os.listdir(project / "frames") == ["f.0002.txt"] and not os.listdir(elsewhere)


def test_no_more_worker_processes_than_tasks(tmp_path, plugin_env, monkeypatch):
    import concurrent.futures as cf
    from nodegraph.graph import parallel
    seen = {}
    real = cf.ProcessPoolExecutor

    def pool(max_workers=None, **kw):
        seen["workers"] = max_workers
        seen["threads"] = os.environ.get("NODEGRAPH_THREADS")
        return real(max_workers=max_workers, **kw)

    monkeypatch.setattr(parallel.cf, "ProcessPoolExecutor", pool)
    monkeypatch.setattr(parallel.os, "cpu_count", lambda: 8)
    g = ng.Graph()
    s = g.add("TestFrameSource", id="src", length=2)
    w = g.add("TestWriteFrames", id="out", path="frames/f.####.txt")
    g.connect(s, "frames", w, "frames")
    stats = ng.run(g.save(str(tmp_path / "g.json")), jobs=64, progress=False)
    assert len(stats.written) == 2
    # two one-frame tasks: two workers, sharing the 8 cores
    assert seen == {"workers": 2, "threads": "4"}


@pytest.mark.slow
def test_dask_user_error_names_the_frame_and_is_not_retried(tmp_path, plugin_env):
    pytest.importorskip("distributed")
    from nodegraph.errors import NodegraphError
    path = frames_through(tmp_path, 8, "TestFailFrame", id="fail", log="attempts.log",
                          frame=6)
    with pytest.raises(NodegraphError, match=r"node 'fail'.*frame 6 cannot be made"):
        ng.run(path, scheduler="local:2", progress=False)
    assert len((tmp_path / "attempts.log").read_text().splitlines()) == 1


@pytest.mark.slow
def test_a_cluster_without_workers_is_warned_about_and_waited_for(tmp_path, plugin_env):
    pytest.importorskip("distributed")
    import threading
    import warnings
    from distributed import LocalCluster
    path = build(tmp_path, "empty")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        cluster = LocalCluster(n_workers=0, processes=True, dashboard_address=None)
    try:
        timer = threading.Timer(2.0, lambda: cluster.scale(1))
        timer.start()
        with pytest.warns(UserWarning, match="no workers yet"):
            stats = ng.run(path, scheduler=cluster.scheduler_address, progress=False)
        timer.join()
        assert len(stats.written) == 24
    finally:
        cluster.close()
