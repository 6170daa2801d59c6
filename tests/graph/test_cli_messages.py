"""Early, actionable messages: input files checked before any work, a missing frame
naming its node and the `missing` param, a held frame reported, "did you mean" for
node ids in --set."""

from __future__ import annotations

import numpy as np
import pytest

import nodegraph as ng
from nodegraph import cli
from nodegraph.graph.types import Image
from nodegraph.io.exr import write_exr

from .test_cli_errors import chain, one_line_error


def plate(folder, frames=(1, 2, 4)):
    folder.mkdir(exist_ok=True)
    for n in frames:
        write_exr(str(folder / f"plate.{n:04d}.exr"),
                  Image({c: np.full((4, 8), n / 10, np.float32) for c in "RGB"}))


def plate_graph(tmp_path, pattern="in/plate.####.exr", missing="error") -> str:
    g = ng.Graph()
    rd = g.add("ReadImages", id="plate", path=pattern, first=1, last=4, missing=missing)
    wr = g.add("WriteImages", id="write", path="out/o.####.exr")
    g.connect(rd, "frames", wr, "frames")
    # a sink that would write before the plate is read, were the files not checked first
    sc = g.add("SyntheticScene", id="scene", length=4, width=64, height=64)
    wt = g.add("WriteTracks", id="write_tracks", path="out/scene.tracks.json")
    g.connect(sc, "tracks", wt, "tracks")
    return g.save(str(tmp_path / "plate.json"))


def test_validate_and_run_refuse_a_sequence_with_no_frames_on_disk(tmp_path, capsys):
    path = plate_graph(tmp_path, pattern="in/typo.####.exr")
    plate(tmp_path / "in")
    for argv in (["validate", path], ["run", path, "--quiet"]):
        one_line_error(capsys, argv, "node 'plate' (ReadImages)", "param 'path'",
                       "typo.*.exr", "--set plate.path=")
    assert not (tmp_path / "out").exists()          # nothing was computed or written


def test_a_missing_file_of_a_data_reader_is_named_at_validation(tmp_path, capsys):
    g = ng.Graph()
    rd = g.add("ReadTracks", id="tracks", path="walk.tracks.json")
    wt = g.add("WriteTracks", id="copy", path="copy.tracks.json")
    g.connect(rd, "tracks", wt, "tracks")
    path = g.save(str(tmp_path / "g.json"))
    one_line_error(capsys, ["validate", path], "node 'tracks' (ReadTracks)",
                   "walk.tracks.json does not exist", "--set tracks.path=")


def test_a_missing_frame_names_file_node_and_the_missing_param(tmp_path, capsys):
    plate(tmp_path / "in")
    path = plate_graph(tmp_path)
    assert cli.main(["validate", path]) == 0          # some frames are there
    capsys.readouterr()
    line = one_line_error(capsys, ["run", path, "--quiet", "--jobs", "1"],
                          "plate.0003.exr", "frame 3", "node 'plate' (ReadImages)",
                          "param 'missing'", "'hold'", "'black'")
    assert "missing frame" in line


@pytest.mark.parametrize("jobs", ["1", "2"])
def test_a_held_frame_is_reported(tmp_path, capsys, jobs):
    plate(tmp_path / "in")
    path = plate_graph(tmp_path, missing="hold")
    assert cli.main(["run", path, "--quiet", "--jobs", jobs]) == 0
    err = capsys.readouterr().err.strip().splitlines()
    held = [l for l in err if "holding frame" in l]
    assert len(held) == 1, err           # from a worker process too, printed here
    assert held[0].startswith("nodegraph: warning: ") and "plate.0003.exr" in held[0]
    assert "holding frame 2" in held[0] and "node 'plate'" in held[0]
    assert "'missing' = 'hold'" in held[0]


def test_set_suggests_the_node_id_meant(tmp_path, capsys):
    path = chain(tmp_path)                   # nodes ramp, scale, write
    one_line_error(capsys, ["run", path, "--quiet", "--set", "scael.factor=3"],
                   "no node 'scael'", "did you mean 'scale'?")
    one_line_error(capsys, ["run", path, "--quiet", "--set", "zzz.factor=3"],
                   "no node 'zzz'", "nodegraph show")
