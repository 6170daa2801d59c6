"""Node plugins by entry point: a distribution that registers a module under the
``nodegraph.nodes`` group has its node types in the catalogue, in graph files and on
farm workers, with no variable set."""

from __future__ import annotations

import importlib
import os
import subprocess
import sys
import textwrap

import pytest

import nodegraph as ng
from nodegraph.graph import graph as graph_module
from nodegraph.graph.node import REGISTRY

ROOT = os.path.dirname(os.path.dirname(os.path.dirname(os.path.abspath(__file__))))

PLUGIN = textwrap.dedent('''
    """A studio's node family (test plugin)."""
    import os

    import numpy as np

    from nodegraph.graph.node import FrameSink, Input, Node, Output, Param
    from nodegraph.graph.types import Frames, Image


    class StudioFrame:
        """Frame n: a 4x2 image of value n."""

        def __call__(self, n):
            return Image({"R": np.full((2, 4), n, np.float32)})


    class StudioRamp(Node):
        """Frames whose pixels are their frame number (plugin node)."""
        outputs = (Output("frames", Frames, "the frames"),)
        params = (Param("length", "int", 4, "number of frames", min=1),)

        def compute(self, ctx):
            n = ctx.params["length"]
            return {"frames": Frames(range(1, n + 1), [("R", "float")], (0, 0, 4, 2),
                                     StudioFrame())}


    class StudioWritePid(FrameSink):
        """Write each frame's value and the writing process's id (plugin sink)."""
        inputs = (Input("frames", Frames, "input"),)
        params = (Param("path", "path", "out/f.####.txt", "output pattern"),)

        def frames_to_write(self, ctx, frames):
            return list(frames.frame_numbers)

        def write_frame(self, ctx, frame, frames):
            path = ctx.params["path"].replace("####", f"{frame:04d}")
            os.makedirs(os.path.dirname(path), exist_ok=True)
            value = float(frames.frame(frame).pixels["R"][0, 0])
            with open(path, "w") as f:
                f.write(f"{value} {os.getpid()}")
            return "written"
''')


def make_distribution(site) -> str:
    """An installed distribution ``studio-nodes`` in folder ``site``: its module and
    a ``.dist-info`` whose entry_points.txt registers it (what pip install writes)."""
    (site / "studio_nodes").mkdir(parents=True)
    (site / "studio_nodes" / "__init__.py").write_text(PLUGIN)
    info = site / "studio_nodes-0.1.dist-info"
    info.mkdir()
    (info / "METADATA").write_text("Metadata-Version: 2.1\nName: studio-nodes\nVersion: 0.1\n")
    (info / "entry_points.txt").write_text("[nodegraph.nodes]\nstudio = studio_nodes\n")
    (info / "RECORD").write_text("")
    return str(site)


@pytest.fixture
def installed(tmp_path, monkeypatch):
    site = make_distribution(tmp_path / "site")
    monkeypatch.syspath_prepend(site)
    monkeypatch.delenv("NODEGRAPH_PLUGINS", raising=False)
    importlib.invalidate_caches()
    monkeypatch.setattr(graph_module, "_ENTRY_POINTS_LOADED", [])   # a fresh process
    yield site
    for name in ("StudioRamp", "StudioWritePid"):
        REGISTRY.pop(name, None)
    sys.modules.pop("studio_nodes", None)


def subprocess_env(site) -> dict:
    env = dict(os.environ)
    env.pop("NODEGRAPH_PLUGINS", None)
    # the plugin's install folder and this checkout, as site-packages would hold them
    env["PYTHONPATH"] = os.pathsep.join([site, ROOT])
    return env


def plugin_graph(tmp_path) -> str:
    g = ng.Graph()
    src = g.add("StudioRamp", id="ramp", length=4)
    out = g.add("StudioWritePid", id="out", path="out/f.####.txt")
    g.connect(src, "frames", out, "frames")
    return g.save(str(tmp_path / "studio.json"))


def test_an_installed_plugin_registers_on_first_use(installed):
    assert "StudioRamp" not in REGISTRY
    reg = ng.registry()
    assert {"StudioRamp", "StudioWritePid"} <= set(reg)
    assert "EstimatePivots" in reg            # the package's own, by its entry point


def test_a_broken_plugin_is_reported_and_the_rest_still_loads(tmp_path, monkeypatch):
    site = tmp_path / "site"
    make_distribution(site)
    (site / "studio_nodes" / "__init__.py").write_text("raise RuntimeError('oops')\n")
    monkeypatch.syspath_prepend(str(site))
    importlib.invalidate_caches()
    monkeypatch.setattr(graph_module, "_ENTRY_POINTS_LOADED", [])
    try:
        with pytest.warns(UserWarning, match="node plugin 'studio_nodes'.*oops"):
            reg = ng.registry()
        assert "FitPose" in reg and "StudioRamp" not in reg
    finally:
        sys.modules.pop("studio_nodes", None)


def test_the_cli_and_worker_processes_find_the_plugin(installed, tmp_path):
    path = plugin_graph(tmp_path)
    # one fresh interpreter (what `nodegraph` is) runs `nodes`, then the graph file on
    # two worker processes; nothing tells either about the plugin but its install
    script = ("import os, sys\nfrom nodegraph import cli\nprint('pid', os.getpid())\n"
              f"cli.main(['nodes'])\nsys.exit(cli.main(['run', {path!r}, '--jobs', '2', "
              "'--quiet']))\n")
    proc = subprocess.run([sys.executable, "-c", script], env=subprocess_env(installed),
                          capture_output=True, text=True, timeout=300)
    assert proc.returncode == 0, proc.stderr
    assert "StudioRamp" in proc.stdout and "StudioWritePid" in proc.stdout
    cli_pid = int(proc.stdout.split()[1])
    pids = set()
    for n in range(1, 5):
        value, pid = (tmp_path / "out" / f"f.{n:04d}.txt").read_text().split()
        assert float(value) == n
        pids.add(int(pid))
    assert cli_pid not in pids           # written by worker processes, not the CLI


@pytest.mark.slow
def test_dask_workers_find_the_plugin(installed, tmp_path):
    pytest.importorskip("distributed")
    path = plugin_graph(tmp_path)
    script = ("import sys\nfrom nodegraph import cli\n"
              f"sys.exit(cli.main(['run', {path!r}, '--scheduler', 'local:2', '--quiet']))\n")
    proc = subprocess.run([sys.executable, "-c", script], env=subprocess_env(installed),
                          capture_output=True, text=True, timeout=600)
    assert proc.returncode == 0, proc.stderr
    for n in range(1, 5):
        assert float((tmp_path / "out" / f"f.{n:04d}.txt").read_text().split()[0]) == n
