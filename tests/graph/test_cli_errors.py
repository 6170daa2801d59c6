"""User mistakes on the command line: one line on stderr, exit status 2, no traceback."""

from __future__ import annotations

import json

import pytest

import nodegraph as ng
from nodegraph import cli

from .enginetestnodes import frame_chain, ramp_chain    # also registers the test node types


def chain(tmp_path):
    return ramp_chain(tmp_path)[1]


def frames_graph(tmp_path):
    return frame_chain(tmp_path, length=10)[1]


def one_line_error(capsys, argv, *expected):
    """Run the CLI in this process; check exit 2 and one line naming ``expected``."""
    status = cli.main(argv)
    err = capsys.readouterr().err
    lines = err.strip().splitlines()
    assert status == 2, err
    assert len(lines) == 1 and lines[0].startswith("nodegraph: error: "), err
    assert "Traceback" not in err
    for text in expected:
        assert text in lines[0], err
    return lines[0]


@pytest.mark.parametrize("frames, expected", [
    ("garbage", "'garbage'"), ("5-1", "backwards"), ("", "empty frame list"),
    ("1-10x0", "step"), ("1,,3", "frame list item")])
def test_bad_frames_option(tmp_path, capsys, frames, expected):
    path = frames_graph(tmp_path)
    one_line_error(capsys, ["run", path, "--frames", frames, "--quiet"], "--frames", expected)
    assert not (tmp_path / "frames").exists()


def test_bad_frames_attribute_in_the_graph_file(tmp_path, capsys):
    path = frames_graph(tmp_path)
    data = json.load(open(path))
    data["graph"]["frames"] = "1001-"
    with open(path, "w") as f:
        json.dump(data, f)
    one_line_error(capsys, ["validate", path], "frames.json", "'frames'", "1001-")


@pytest.mark.parametrize("argv, expected", [
    (["run", "G", "--jobs", "abc"], "--jobs"),
    (["run", "G", "--bogus"], "--bogus"),
    (["run"], "graph"),
    (["frobnicate"], "frobnicate"),
    ([], "command"),
])
def test_usage_mistakes_are_one_line(tmp_path, capsys, argv, expected):
    path = chain(tmp_path)
    argv = [path if a == "G" else a for a in argv]
    with pytest.raises(SystemExit) as e:
        cli.main(argv)
    assert e.value.code == 2
    err = capsys.readouterr().err.strip()
    assert len(err.splitlines()) == 1 and err.startswith("nodegraph"), err
    assert expected in err


@pytest.mark.parametrize("scheduler, expected", [
    ("garbage", "port"), ("local:0", "at least 1"), ("local:x", "local:N"),
    ("foo://x:1", "scheme"), ("tcp://127.0.0.1:1", "cannot reach")])
def test_bad_or_unreachable_scheduler(tmp_path, capsys, scheduler, expected):
    pytest.importorskip("distributed")
    import dask
    path = frames_graph(tmp_path)
    with dask.config.set({"distributed.comm.timeouts.connect": "1s"}):
        one_line_error(capsys, ["run", path, "--scheduler", scheduler, "--quiet"],
                       f"--scheduler {scheduler}", expected)
    assert not (tmp_path / "frames").exists()


@pytest.mark.parametrize("item, expected", [
    ("garbage", "NODE.PARAM=VALUE"), ("=1", "NODE.PARAM=VALUE"),
    ("scale.=1", "NODE.PARAM=VALUE"), (".factor=1", "NODE.PARAM=VALUE"),
    ("scale.factor=", "'factor'"), ("scale.factor=[1", "'factor'"),
    ("scale.factor=1e999", "'factor'"), ("scale.factor=null", "'factor'"),
    ("scale.mode=7", "'mode'"), ("scale.fator=2", "unknown param 'fator'"),
    ("nosuch.factor=1", "no node 'nosuch'"), ("ramp.length=2.5", "'length'")])
def test_bad_set_option(tmp_path, capsys, item, expected):
    path = chain(tmp_path)
    one_line_error(capsys, ["run", path, "--set", item, "--quiet"], expected)
    assert not (tmp_path / "out").exists()


def test_set_reads_text_params_as_written_and_node_ids_may_hold_dots(tmp_path, capsys):
    g = ng.Graph()
    a = g.add("TestRamp", id="shot.ramp", length=3)
    c = g.add("TestWriteJSON", id="write", path="out/times.json")
    g.connect(a, "timemap", c, "timemap")
    path = g.save(str(tmp_path / "dots.json"))
    # a path param given a number keeps it as text; JSON numbers elsewhere
    assert cli.main(["run", path, "--quiet", "--set", "write.path=1001",
                     "--set", "shot.ramp.length=2"]) == 0, capsys.readouterr().err
    assert json.load(open(tmp_path / "1001")) == [1.0, 2.0]


def test_graph_with_no_sinks(tmp_path, capsys):
    g = ng.Graph()
    g.add("TestRamp", id="ramp")
    path = g.save(str(tmp_path / "nosink.json"))
    one_line_error(capsys, ["run", path, "--quiet"], "no sinks", "--output")


def test_unknown_output_node(tmp_path, capsys):
    one_line_error(capsys, ["run", chain(tmp_path), "--quiet", "--output", "nosuchnode"],
                   "no node 'nosuchnode'")


def test_negative_jobs(tmp_path, capsys):
    one_line_error(capsys, ["run", chain(tmp_path), "--quiet", "--jobs", "-1"], "--jobs -1")
    assert not (tmp_path / "out").exists()


def test_local_cluster_whose_workers_do_not_start(tmp_path, capsys, monkeypatch):
    pytest.importorskip("distributed")
    import distributed

    def never(self, n_workers, timeout=None):
        raise TimeoutError(f"only 0/{n_workers} workers arrived after {timeout}")

    monkeypatch.setattr(distributed.Client, "wait_for_workers", never)
    path = frames_graph(tmp_path)
    one_line_error(capsys, ["run", path, "--quiet", "--scheduler", "local:1"],
                   "--scheduler local:1", "of 1 local workers started")


def test_frames_outside_the_shot_exit_2_naming_its_range(tmp_path, capsys):
    path = frames_graph(tmp_path)                       # frames 1-10
    line = one_line_error(capsys, ["run", path, "--quiet", "--frames", "1001-1010"],
                          "--frames 1001-1010", "outside the shot", "node 'out'",
                          "frames 1-10")
    assert "inside" in line
    assert not (tmp_path / "frames").exists()
