"""The engine: building graphs, graph files, validation errors, lazy cached evaluation."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest

import nodegraph as ng
from nodegraph import cli
from nodegraph.errors import (CycleError, GraphFileError, NodegraphError, ParamError,
                              PortError, ValidationError)
from nodegraph.graph.framelist import format_frame_list, parse_frame_list

from . import enginetestnodes as tn
from .enginetestnodes import frame_chain, ramp_chain


@pytest.fixture(autouse=True)
def reset_counts():
    tn.CALLS.clear()
    tn.FRAME_CALLS.clear()


# ------------------------------------------------------------------ frame lists

def test_frame_lists_as_compositors_write_them():
    assert parse_frame_list("1001-1005") == [1001, 1002, 1003, 1004, 1005]
    assert parse_frame_list("1001,1010-1012") == [1001, 1010, 1011, 1012]
    assert parse_frame_list("1-20x5") == [1, 6, 11, 16]
    assert parse_frame_list("5-5") == [5]
    assert format_frame_list([1, 2, 3, 7, 9, 10]) == "1-3,7,9-10"
    for bad in ("", "a-b", "10-1", "1-10x0", "1--3"):
        with pytest.raises(ValueError):
            parse_frame_list(bad)


# ------------------------------------------------------------------ building

def test_add_connect_evaluate():
    g = ng.Graph()
    a = g.add("TestRamp", length=3, first=1001)
    b = g.add("TestScale", factor=10.0)
    g.connect(a, "timemap", b, "timemap")
    tm = g.evaluate(b, "timemap")
    assert tm.times.tolist() == [10010.0, 10020.0, 10030.0]
    assert a == "test_ramp1" and b == "test_scale1"


def test_port_type_mismatch_names_both_nodes_and_ports():
    g = ng.Graph()
    a = g.add("TestFrameSource", id="src")
    b = g.add("TestScale", id="sc")
    with pytest.raises(PortError) as e:
        g.connect(a, "frames", b, "timemap")
    msg = str(e.value)
    assert "src.frames" in msg and "sc.timemap" in msg and "Frames" in msg and "TimeMap" in msg


def test_param_errors_name_node_and_param():
    g = ng.Graph()
    with pytest.raises(ParamError, match=r"node 'r'.*'length'.*below"):
        g.add("TestRamp", id="r", length=0)
    with pytest.raises(ParamError, match=r"'length' must be int"):
        g.add("TestRamp", id="r", length="ten")
    with pytest.raises(ParamError, match=r"unknown param 'lenght'"):
        g.add("TestRamp", id="r", lenght=3)
    with pytest.raises(ParamError, match=r"'mode' = 'pow' is not one of"):
        g.add("TestScale", id="s", mode="pow")
    with pytest.raises(ValidationError, match=r"unknown node type 'TestRmap'.*TestRamp"):
        g.add("TestRmap")


def test_cycle_is_refused():
    g = ng.Graph()
    a = g.add("TestScale", id="a")
    b = g.add("TestScale", id="b")
    g.connect(a, "timemap", b, "timemap")
    with pytest.raises(CycleError, match="cycle"):
        g.connect(b, "timemap", a, "timemap")


def test_save_load_round_trip_is_exact(tmp_path):
    g, path = ramp_chain(tmp_path)
    text = open(path).read()
    data = json.loads(text)
    assert data["directed"] and data["multigraph"] and data["graph"]["nodegraph"] == 1
    node = {n["id"]: n for n in data["nodes"]}["scale"]
    # every param is written, defaults included, with the node's version
    assert node["params"] == {"factor": 2.0, "mode": "mul"} and node["version"] == 1
    g2 = ng.load(path)
    assert g2.dumps() == text
    g2.save(str(tmp_path / "again.json"))
    assert open(tmp_path / "again.json").read() == text
    # networkx itself reads the file
    import networkx as nx
    G = nx.node_link_graph(data, edges="edges")
    assert set(G.nodes) == {"ramp", "scale", "write"}


# ------------------------------------------------------------------ graph file errors

def write(tmp_path, data, name="g.json"):
    p = tmp_path / name
    p.write_text(data if isinstance(data, str) else json.dumps(data))
    return str(p)


def base_data():
    return {"directed": True, "multigraph": True, "graph": {"nodegraph": 1},
            "nodes": [{"id": "ramp", "type": "TestRamp", "params": {"length": 3}},
                      {"id": "scale", "type": "TestScale", "params": {}},
                      {"id": "write", "type": "TestWriteJSON", "params": {"path": "o.json"}}],
            "edges": [{"source": "ramp", "target": "scale", "source_port": "timemap",
                       "target_port": "timemap"},
                      {"source": "scale", "target": "write", "source_port": "timemap",
                       "target_port": "timemap"}]}


def mutate(fn):
    d = base_data()
    fn(d)
    return d


BAD_FILES = {
    "not_json": ("{nodes: [", GraphFileError, "not valid JSON"),
    "schema": (mutate(lambda d: d["nodes"][0].update(id=3)), GraphFileError, "node"),
    "unknown_type": (mutate(lambda d: d["nodes"][0].update(type="Nope")),
                     ValidationError, "node 'ramp'.*unknown node type 'Nope'"),
    "unknown_param": (mutate(lambda d: d["nodes"][1]["params"].update(fator=2)),
                      ParamError, "node 'scale'.*unknown param 'fator'"),
    "ill_typed_param": (mutate(lambda d: d["nodes"][0]["params"].update(length="3")),
                        ParamError, "node 'ramp'.*'length' must be int"),
    "out_of_range": (mutate(lambda d: d["nodes"][1]["params"].update(factor=1e6)),
                     ParamError, "node 'scale'.*'factor'.*above its maximum"),
    "unknown_port": (mutate(lambda d: d["edges"][0].update(target_port="tm")),
                     PortError, "node 'scale'.*no input 'tm'"),
    "type_mismatch": (mutate(lambda d: (d["nodes"].append(
        {"id": "fs", "type": "TestFrameSource", "params": {}}),
        d["edges"][0].update(source="fs", source_port="frames"))),
        PortError, "fs.frames.*Frames.*scale.timemap.*TimeMap"),
    "missing_input": (mutate(lambda d: d["edges"].pop(0)),
                      PortError, "node 'scale'.*required input 'timemap'"),
    "connected_twice": (mutate(lambda d: d["edges"].append(dict(d["edges"][0]))),
                        PortError, "scale.timemap is already connected"),
    "cycle": (mutate(lambda d: (d["nodes"].append(
        {"id": "s2", "type": "TestScale", "params": {}}),
        d["edges"].__setitem__(0, {"source": "s2", "target": "scale",
                                   "source_port": "timemap", "target_port": "timemap"}),
        d["edges"].append({"source": "scale", "target": "s2", "source_port": "timemap",
                           "target_port": "timemap"}))),
        CycleError, "cycle"),
    "newer_format": (mutate(lambda d: d["graph"].update(nodegraph=99)),
                     GraphFileError, "format 99 is newer"),
}


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_bad_graph_files_raise_named_errors(tmp_path, case):
    data, err, pattern = BAD_FILES[case]
    path = write(tmp_path, data)
    with pytest.raises(err, match=pattern):
        ng.load(path)


@pytest.mark.parametrize("case", sorted(BAD_FILES))
def test_cli_user_errors_exit_2_with_one_line(tmp_path, capsys, case):
    data, _, pattern = BAD_FILES[case]
    path = write(tmp_path, data)
    assert cli.main(["validate", path]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("nodegraph: error: ")
    assert "Traceback" not in err


def test_cli_missing_graph_file_and_bad_set(tmp_path, capsys):
    assert cli.main(["run", str(tmp_path / "nope.json")]) == 2
    assert "no such graph file" in capsys.readouterr().err
    g, path = ramp_chain(tmp_path)
    assert cli.main(["run", path, "--set", "scale.factor=oops", "--quiet"]) == 2
    err = capsys.readouterr().err
    assert "node 'scale'" in err and "factor" in err
    assert cli.main(["run", path, "--set", "nosuch.factor=1", "--quiet"]) == 2
    assert "no node 'nosuch'" in capsys.readouterr().err


def test_console_script_exit_status(tmp_path):
    path = write(tmp_path, "not json at all")
    p = subprocess.run([sys.executable, "-m", "nodegraph.cli", "validate", path],
                       capture_output=True, text=True)
    assert p.returncode == 2
    assert p.stderr.count("\n") == 1 and "not valid JSON" in p.stderr


# ------------------------------------------------------------------ caching

def test_second_run_recomputes_nothing_and_param_change_only_downstream(tmp_path):
    g, path = ramp_chain(tmp_path)
    ng.run(path, progress=False)
    assert tn.CALLS == {"TestRamp": 1, "TestScale": 1, "TestWriteJSON": 1}
    assert json.load(open(tmp_path / "out/times.json")) == [2.0, 4.0, 6.0, 8.0, 10.0]
    assert os.path.isdir(tmp_path / ".nodegraph-cache")

    tn.CALLS.clear()
    stats = ng.run(path, progress=False)          # a new process would do the same
    assert tn.CALLS["TestRamp"] == 0 and tn.CALLS["TestScale"] == 0
    assert stats.nodes["scale"].disk_hits == 1 and stats.computed("ramp") == 0

    tn.CALLS.clear()
    ng.run(path, overrides={"scale.factor": 3.0}, progress=False)
    assert tn.CALLS["TestRamp"] == 0 and tn.CALLS["TestScale"] == 1
    assert json.load(open(tmp_path / "out/times.json"))[-1] == 15.0

    tn.CALLS.clear()
    ng.run(path, force=True, progress=False)
    assert tn.CALLS["TestRamp"] == 1 and tn.CALLS["TestScale"] == 1


def test_cache_folder_option_and_corrupt_entry(tmp_path):
    g, path = ramp_chain(tmp_path)
    cache = tmp_path / "elsewhere"
    ng.run(path, cache_dir=str(cache), progress=False)
    entries = list(cache.rglob("*.ngc"))
    assert len(entries) == 2 and not (tmp_path / ".nodegraph-cache").exists()
    for e in entries:                               # flip a byte in every entry
        blob = bytearray(e.read_bytes())
        blob[-1] ^= 0xFF
        e.write_bytes(bytes(blob))
    tn.CALLS.clear()
    with pytest.warns(UserWarning, match="corrupt"):
        ng.run(path, cache_dir=str(cache), progress=False)
    assert tn.CALLS["TestRamp"] == 1 and tn.CALLS["TestScale"] == 1


def test_hash_changes_with_each_param_and_input_only_downstream():
    from nodegraph.graph.evaluate import Evaluator
    g = ng.Graph()
    a = g.add("TestRamp", id="a")
    b = g.add("TestScale", id="b")
    g.connect(a, "timemap", b, "timemap")
    h0 = {n: Evaluator(g).node_hash(n) for n in "ab"}
    g.set("b", mode="add")
    h1 = {n: Evaluator(g).node_hash(n) for n in "ab"}
    assert h1["a"] == h0["a"] and h1["b"] != h0["b"]
    g.set("a", first=7)
    h2 = {n: Evaluator(g).node_hash(n) for n in "ab"}
    assert h2["a"] != h1["a"] and h2["b"] != h1["b"]


def test_in_memory_evaluate_is_memoised():
    g = ng.Graph()
    a = g.add("TestRamp")
    b = g.add("TestScale")
    g.connect(a, "timemap", b, "timemap")
    g.evaluate(b)
    g.evaluate(b)
    assert tn.CALLS["TestRamp"] == 1 and tn.CALLS["TestScale"] == 1


# ------------------------------------------------------------------ frames

def test_frames_are_lazy_and_frame_selection_writes_one(tmp_path):
    g, path = frame_chain(tmp_path)
    stats = ng.run(path, frames="5-5", progress=False)
    assert tn.FRAME_CALLS == [5]
    assert [n for _, n in stats.written] == [5]
    assert sorted(os.listdir(tmp_path / "frames")) == ["f.0005.txt"]


def test_frame_sink_resumes_and_force_rewrites(tmp_path):
    g, path = frame_chain(tmp_path)
    ng.run(path, frames="1-10", progress=False)
    tn.FRAME_CALLS.clear()
    stats = ng.run(path, frames="1-12", progress=False)
    assert [n for _, n in stats.written] == [11, 12]
    assert len(stats.skipped) == 10 and tn.FRAME_CALLS == [11, 12]
    stats = ng.run(path, frames="1-3", force=True, progress=False)
    assert [n for _, n in stats.written] == [1, 2, 3]


def test_graph_level_frames_attribute_is_the_default_range(tmp_path):
    g, _ = frame_chain(tmp_path)
    g.attrs["frames"] = "2-3"
    path = g.save(str(tmp_path / "f2.json"))
    stats = ng.run(path, progress=False)
    assert [n for _, n in stats.written] == [2, 3]


def test_show_and_nodes_commands(tmp_path, capsys):
    g, path = ramp_chain(tmp_path)
    assert cli.main(["show", path]) == 0
    out = capsys.readouterr().out
    assert "scale (TestScale)" in out and "timemap <- ramp.timemap" in out
    assert cli.main(["show", path, "--dot"]) == 0
    assert '"ramp" -> "scale"' in capsys.readouterr().out
    assert cli.main(["nodes", "TestScale"]) == 0
    out = capsys.readouterr().out
    assert "factor (float" in out and "scale factor" in out


def test_ctx_cached_is_shared_through_the_disk_cache(tmp_path):
    from nodegraph.graph.evaluate import Evaluator
    g, path = ramp_chain(tmp_path)
    calls = []
    for _ in range(2):                      # two evaluators, as two processes would be
        ev = Evaluator(ng.load(path), cache_dir=str(tmp_path / "c"))
        ctx = ev.context("scale")
        assert ctx.cached("table", lambda: calls.append(1) or [1, 2, 3]) == [1, 2, 3]
    assert calls == [1]
    ev = Evaluator(ng.load(path), cache_dir=str(tmp_path / "c"), force=True)
    ev.context("scale").cached("table", lambda: calls.append(1) or [1, 2, 3])
    assert calls == [1, 1]


def test_a_node_handing_on_its_input_frames_does_not_relabel_them():
    g = ng.Graph()
    s = g.add("TestFrameSource", id="src", length=3)
    p = g.add("TestPassFrames", id="pass")
    g.connect(s, "frames", p, "frames")
    src = g.evaluate(s)
    before = (src.identity, src.frame_hash(2))
    passed = g.evaluate(p)
    assert (src.identity, src.frame_hash(2)) == before   # upstream keeps its hashes
    assert passed.identity and passed.identity != src.identity
    assert passed.frame(2).pixels["R"][0, 0] == 2
    g.set(p, note="other")                               # a param of the passer counts
    assert g.evaluate(p).frame_hash(2) != passed.frame_hash(2)


def test_one_progress_report_over_every_frame_sink(tmp_path, capsys):
    g = ng.Graph()
    s = g.add("TestFrameSource", id="src", length=3)
    for name in ("a", "b"):
        w = g.add("TestWriteFrames", id=name, path=f"{name}/f.####.txt")
        g.connect(s, "frames", w, "frames")
    path = g.save(str(tmp_path / "two.json"))
    ng.run(path, progress=True)
    err = capsys.readouterr().err.strip().splitlines()
    label = "3 frames x 2 outputs: "
    assert err[-1] == label + "6/6 (100%)" and all(l.startswith(label) for l in err)


def test_only_sinks_may_read_the_frame_selection():
    from nodegraph.graph.evaluate import Evaluator
    g = ng.Graph()
    a = g.add("TestRamp", id="ramp")
    w = g.add("TestWriteJSON", id="write")
    g.connect(a, "timemap", w, "timemap")
    ev = Evaluator(g, frames="1-3")
    assert ev.context("write").select_frames([2, 3, 4]) == [2, 3]
    with pytest.raises(TypeError, match="only sinks"):
        ev.context("ramp").select_frames([1, 2])


def test_stats_table_names_every_node_with_its_counts(tmp_path, capsys):
    g = ng.Graph()
    r = g.add("TestRamp", id="ramp", length=4)
    s = g.add("TestFrameSource", id="src")
    w = g.add("TestWriteFrames", id="out", path="frames/f.####.txt")
    g.connect(r, "timemap", s, "timemap")
    g.connect(s, "frames", w, "frames")
    path = g.save(str(tmp_path / "g.json"))
    assert cli.main(["run", path, "--quiet", "--stats", "--jobs", "1"]) == 0
    rows = {line.split()[0]: line.split()[1:] for line in
            capsys.readouterr().err.strip().splitlines()[1:-1]}
    assert rows["ramp"][:2] == ["1", "0"]             # computed once, nothing cached
    assert rows["src"][2] == "4" and rows["out"][2] == "4"   # frames each produced
    assert cli.main(["run", path, "--quiet", "--stats", "--jobs", "1"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert err[-1].startswith("frames: 0 written, 4 up to date")
    assert {l.split()[0]: l.split()[1:3] for l in err[1:-1]}["ramp"] == ["0", "1"]


def test_a_frame_error_names_its_own_frame(tmp_path, monkeypatch):
    from nodegraph.graph.evaluate import Evaluator
    g = ng.Graph()
    s = g.add("TestFrameSource", id="src", length=12)
    w = g.add("TestWriteFrames", id="out", path="frames/f.####.txt")
    g.connect(s, "frames", w, "frames")
    ev = Evaluator(ng.load(g.save(str(tmp_path / "g.json"))))

    def write(self, node, ctx, node_id, n, inputs):
        raise NodegraphError(f"node '{node_id}': the plate's frame 10 is missing")

    monkeypatch.setattr(Evaluator, "_write_frame", write)
    with pytest.raises(NodegraphError, match=r"frame 10 is missing \(while writing "
                                             r"frame 1 of node 'out'\)"):
        ev.write_frames("out", [1])


def test_frame_stats_of_concurrent_evaluators_on_one_memo_stay_apart():
    import threading
    from nodegraph.graph.evaluate import Evaluator
    g = ng.Graph()
    s = g.add("TestFrameSource", id="src", length=40)
    frames = g.evaluate(s)                     # memoised, timer attached
    barrier = threading.Barrier(2)
    counted = {}

    def task(name, numbers):
        ev = Evaluator(g, memo=g._memo, progress=False)
        barrier.wait()                         # both evaluators exist before pulling
        for n in numbers:
            frames.frame(n)
        counted[name] = ev.stats.nodes["src"].frames

    threads = [threading.Thread(target=task, args=("a", range(1, 21))),
               threading.Thread(target=task, args=("b", range(21, 31)))]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert counted == {"a": 20, "b": 10}


def test_disconnect_frees_the_input_for_another_source():
    g = ng.Graph()
    a = g.add("TestRamp", id="a", first=1)
    b = g.add("TestRamp", id="b", first=100)
    s = g.add("TestScale", id="s", factor=1.0)
    g.connect(a, "timemap", s, "timemap")
    with pytest.raises(PortError, match="already connected"):
        g.connect(b, "timemap", s, "timemap")
    g.disconnect(s, "timemap")
    assert g.input_edges(s) == {}
    g.connect(b, "timemap", s, "timemap")
    assert g.evaluate(s).times[0] == 100.0
