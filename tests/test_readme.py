"""The README's node catalogue and quick start stay true to the code."""

from __future__ import annotations

import os
import re

from nodegraph.cli import catalogue

ROOT = os.path.dirname(os.path.dirname(os.path.abspath(__file__)))


def readme() -> str:
    with open(os.path.join(ROOT, "README.md"), encoding="utf-8") as f:
        return f.read()


def test_catalogue_section_is_generated_from_the_declarations():
    text = readme()
    m = re.search(r"<!-- catalogue:start -->\n(.*?)<!-- catalogue:end -->", text, re.S)
    assert m, "README has no catalogue markers"
    assert m.group(1) == catalogue(markdown=True, package_only=True), (
        "README catalogue is stale: run `python docs/update_readme.py`")


def test_quick_start_commands_match_ci_and_name_a_shipped_graph():
    text = readme()
    ci = open(os.path.join(ROOT, ".ci", "run"), encoding="utf-8").read()
    test_cmd = ci.strip().splitlines()[-1]
    assert test_cmd in text, "the README's test command differs from .ci/run"
    m = re.search(r"nodegraph run (graphs/\S+\.json)", text)
    assert m and os.path.exists(os.path.join(ROOT, m.group(1)))
