"""Scale-out and faults with real EXR frames: pools, Dask, kills, resume, read-only folders."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

import nodegraph as ng
from nodegraph.errors import NodegraphError
from nodegraph.io import exr


def scene_graph(folder, length=24, scene="walker", width=320, height=192):
    os.makedirs(folder, exist_ok=True)
    g = ng.Graph()
    s = g.add("SyntheticScene", id="scene", scene=scene, length=length, width=width,
              height=height)
    w = g.add("WriteImages", id="write", path="out/plate.####.exr", compression="zip")
    g.connect(s, "frames", w, "frames")
    return g.save(os.path.join(folder, "graph.json"))


def exr_pixels(folder):
    out = {}
    for f in sorted(os.listdir(folder)):
        if f.endswith(".exr") and not f.startswith("."):
            img = exr.read_exr(os.path.join(folder, f))
            out[f] = {k: np.asarray(v).tobytes() for k, v in img.pixels.items()}
    return out


def test_two_local_jobs_match_one_bit_for_bit(tmp_path):
    one = scene_graph(tmp_path / "one", length=8)
    two = scene_graph(tmp_path / "two", length=8)
    ng.run(one, progress=False)
    stats = ng.run(two, jobs=2, progress=False)
    assert len(stats.written) == 8
    a, b = exr_pixels(tmp_path / "one" / "out"), exr_pixels(tmp_path / "two" / "out")
    assert len(a) == 8 and a == b


@pytest.mark.slow
def test_dask_local_cluster_matches_single_process_bit_for_bit(tmp_path):
    pytest.importorskip("distributed")
    one = scene_graph(tmp_path / "one", length=12)
    dask_graph = scene_graph(tmp_path / "dask", length=12)
    ng.run(one, progress=False)
    stats = ng.run(dask_graph, scheduler="local:2", progress=False)
    assert len(stats.written) == 12
    assert exr_pixels(tmp_path / "one" / "out") == exr_pixels(tmp_path / "dask" / "out")


def test_sigkill_mid_render_leaves_only_valid_frames_and_rerun_renders_the_rest(tmp_path):
    path = scene_graph(tmp_path / "kill", length=60, width=640, height=360)
    out = tmp_path / "kill" / "out"
    proc = subprocess.Popen([sys.executable, "-m", "nodegraph.cli", "run", path,
                             "--jobs", "1", "--quiet"],
                            stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    deadline = time.monotonic() + 120
    while time.monotonic() < deadline:
        done = [f for f in os.listdir(out)] if out.exists() else []
        if len([f for f in done if f.endswith(".exr") and not f.startswith(".")]) >= 5:
            break
        if proc.poll() is not None:
            pytest.fail(f"render ended early: {proc.stderr.read().decode()}")
        time.sleep(0.02)
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()
    frames = sorted(f for f in os.listdir(out) if f.endswith(".exr") and not f.startswith("."))
    assert 5 <= len(frames) < 60
    for f in frames:                     # every visible frame is a whole, valid EXR
        img = exr.read_exr(os.path.join(out, f))
        assert img.pixels["R"].shape == (360, 640)
    stats = ng.run(path, progress=False)
    assert len(stats.skipped) == len(frames)
    assert len(stats.written) == 60 - len(frames)


def test_read_only_output_folder_is_a_clear_error(tmp_path, monkeypatch, capsys):
    """Through the CLI: one line naming the frame's path, no frame left behind.  A
    real read-only folder where the user is not root; else the refusal is simulated
    at the rename, since root may write anywhere."""
    from nodegraph import cli
    path = scene_graph(tmp_path / "ro", length=2)
    out = tmp_path / "ro" / "out"
    out.mkdir()
    out.chmod(0o555)
    if hasattr(os, "geteuid") and os.geteuid() == 0:
        import errno
        real = os.replace

        def refuse(src, dst, *a, **k):
            if str(dst).startswith(str(out)):
                raise OSError(errno.EROFS, "Read-only file system", str(dst))
            return real(src, dst, *a, **k)

        monkeypatch.setattr(os, "replace", refuse)
    try:
        assert cli.main(["run", path, "--quiet", "--jobs", "1"]) == 2
        err = capsys.readouterr().err.strip().splitlines()
        assert len(err) == 1 and "plate.1001.exr" in err[0] and "read-only" in err[0]
        assert os.listdir(out) == []
    finally:
        out.chmod(0o755)


def test_unwritable_output_path_is_a_clear_error(tmp_path):
    path = scene_graph(tmp_path / "blocked", length=2)
    # a file where the output folder should be: no traceback, a message naming it
    (tmp_path / "blocked" / "out").write_text("not a folder")
    with pytest.raises(NodegraphError, match="out"):
        ng.run(path, progress=False)
