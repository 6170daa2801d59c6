"""Graph files: format numbers and migrations, refusals, relative paths."""

from __future__ import annotations

import json

import pytest

import nodegraph as ng
from nodegraph import cli
from nodegraph.errors import GraphFileError

from . import enginetestnodes as tn  # noqa: F401  (registers the test node types)


def current():
    g = ng.Graph()
    a = g.add("TestRamp", id="ramp", length=3)
    b = g.add("TestScale", id="scale", factor=3.0)
    g.connect(a, "timemap", b, "timemap")
    return g


def write(tmp_path, data, name="g.json"):
    p = tmp_path / name
    p.write_text(json.dumps(data))
    return str(p)


def test_format_0_file_is_migrated(tmp_path):
    # format 0 (pre-release) kept params at the node's top level and had no "graph"
    old = {"directed": True, "multigraph": True,
           "nodes": [{"id": "ramp", "type": "TestRamp", "length": 3},
                     {"id": "scale", "type": "TestScale", "factor": 3.0}],
           "edges": [{"source": "ramp", "target": "scale", "source_port": "timemap",
                      "target_port": "timemap"}]}
    g = ng.load(write(tmp_path, old))
    assert g.params("scale") == {"factor": 3.0} and g.params("ramp") == {"length": 3}
    assert g.dumps() == current().dumps()       # saved as the current format
    assert json.loads(g.dumps())["graph"]["nodegraph"] == 1


def test_newer_file_is_refused_as_newer_even_if_its_shape_changed(tmp_path):
    data = json.loads(current().dumps())
    data["graph"]["nodegraph"] = 7
    data["nodes"][0]["inputs"] = {"x": 1}          # not in this format's schema
    data["links"] = data.pop("edges")
    with pytest.raises(GraphFileError, match="format 7 is newer"):
        ng.load(write(tmp_path, data))


@pytest.mark.parametrize("graph, expected", [
    ([1], "'graph' must be an object"), ({"nodegraph": -1}, "format number"),
    ({"nodegraph": "1"}, "format number"), ({"nodegraph": True}, "format number")])
def test_bad_format_numbers(tmp_path, capsys, graph, expected):
    data = json.loads(current().dumps())
    data["graph"] = graph
    path = write(tmp_path, data)
    with pytest.raises(GraphFileError, match=expected):
        ng.load(path)
    assert cli.main(["validate", path]) == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and expected in err


def test_format_0_file_that_cannot_be_migrated(tmp_path):
    path = write(tmp_path, {"nodes": ["ramp"], "edges": []})
    with pytest.raises(GraphFileError, match="g.json.*(migrate|nodes)"):
        ng.load(path)


def _tracks_graph(folder):
    g = ng.Graph()
    r = g.add("ReadTracks", id="read", path="data/walk.tracks.json")
    w = g.add("WriteTracks", id="write", path="out/copy.tracks.json")
    g.connect(r, "tracks", w, "tracks")
    return ng.load(g.save(str(folder / "graph.json")))


def test_input_files_hash_by_relative_path_size_and_mtime(tmp_path):
    import os
    import shutil
    from nodegraph.graph.evaluate import Evaluator
    a = tmp_path / "a"
    (a / "data").mkdir(parents=True)
    (a / "data" / "walk.tracks.json").write_text("x" * 100)
    g = _tracks_graph(a)
    h0 = Evaluator(g).node_hash("read")
    w0 = Evaluator(g).node_hash("write")
    # the project mounted elsewhere (mtimes kept): the same hashes, so a shared cache
    b = tmp_path / "mounted" / "elsewhere"
    shutil.copytree(a, b)
    assert Evaluator(ng.load(str(b / "graph.json"))).node_hash("read") == h0
    # the output existing, or changing, does not change anything: outputs by name
    (a / "out").mkdir()
    (a / "out" / "copy.tracks.json").write_text("old output")
    assert Evaluator(g).node_hash("write") == w0
    # rewritten with the same size within the same second: a new hash all the same
    st = os.stat(a / "data" / "walk.tracks.json")
    os.utime(a / "data" / "walk.tracks.json", ns=(st.st_atime_ns, st.st_mtime_ns + 1000))
    h1 = Evaluator(g).node_hash("read")
    assert h1 != h0 and Evaluator(g).node_hash("write") != w0
    (a / "data" / "walk.tracks.json").write_text("y" * 101)
    assert Evaluator(g).node_hash("read") not in (h0, h1)


def test_an_old_node_version_is_warned_about_once(tmp_path, capsys):
    g = ng.Graph()
    a = g.add("TestRamp", id="ramp", length=3)
    c = g.add("TestWriteJSON", id="write", path="o.json")
    g.connect(a, "timemap", c, "timemap")
    data = json.loads(g.dumps())
    data["nodes"][0]["version"] = 0
    path = write(tmp_path, data)
    assert cli.main(["run", path, "--quiet"]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "node 'ramp'" in err[0] and "version 0" in err[0], err


@pytest.mark.parametrize("bad", ["a b", "é", "x/y", "a\nb"])
def test_a_node_id_the_file_could_not_hold_is_refused_when_added(tmp_path, bad):
    from nodegraph.errors import ValidationError
    g = ng.Graph()
    with pytest.raises(ValidationError, match="node id"):
        g.add("TestRamp", id=bad)
    g.add("TestRamp", id="shot_01:ramp.v2-a")      # what the schema allows is allowed
    assert ng.load(g.save(str(tmp_path / "ok.json"))).nodes == ["shot_01:ramp.v2-a"]


def test_a_node_id_with_a_trailing_newline_in_a_file_is_refused(tmp_path):
    from nodegraph.errors import ValidationError
    data = json.loads(current().dumps())
    data["nodes"][0]["id"] = "ramp\n"
    data["edges"][0]["source"] = "ramp\n"
    with pytest.raises(ValidationError, match=r"node 'ramp\\n'"):
        ng.load(write(tmp_path, data))
