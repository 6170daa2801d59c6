"""A node's warning reaches a Python API user once, as a UserWarning."""

import subprocess
import sys

SCRIPT = """
import nodegraph as ng
g = ng.Graph()
s = g.add("SyntheticScene", scene="walker", length=16, width=160, height=90)
p = g.add("EstimatePivots", id="piv")
g.connect(s, "tracks", p, "tracks")
g.evaluate(p, "pivots", force=True)
"""


def test_a_node_warning_is_printed_once_through_the_python_api(tmp_path):
    run = subprocess.run([sys.executable, "-c", SCRIPT], capture_output=True, text=True,
                         cwd=tmp_path, timeout=300)
    assert run.returncode == 0, run.stderr
    lines = [l for l in run.stderr.splitlines() if "node 'piv' (EstimatePivots)" in l]
    assert lines                                   # the walker's unreliable pairs warn
    warned = [l for l in lines if "UserWarning" in l]
    # every message once, as a UserWarning, not also as logging's bare last-resort line
    assert len(warned) == len(lines)
    assert len(set(warned)) == len(warned)
