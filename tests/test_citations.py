"""Every file the project's code and docs cite is a file the project contains.

A reader who follows a citation ("docs/thesis.md item 14", "benchmarks/render.py",
"data/jumping_jacks/score_tracks.py") must find it in a clone; the team's own working
notes outside the repository (PAPER_NOTES, ../shared) are not there.
"""

from __future__ import annotations

import re
import subprocess
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
TEXT = (".py", ".md", ".json", ".toml", ".txt", ".cfg")
#: repository paths as code and docs cite them
CITED = re.compile(r"(?<![\w./-])((?:docs|benchmarks|graphs|data|tests|nodegraph)/"
                   r"[\w./-]*\w\.(?:md|py|json|mp4|txt|png))")
OUTSIDE = re.compile(r"PAPER_NOTES|\.\./shared/|/work/shared")


def _tracked_files() -> list[Path]:
    try:
        out = subprocess.run(["git", "ls-files"], cwd=ROOT, capture_output=True,
                             text=True, check=True).stdout.split()
        files = [ROOT / f for f in out]
    except (OSError, subprocess.CalledProcessError):   # not a git checkout
        files = [p for p in ROOT.rglob("*") if p.is_file()]
    return [p for p in files if p.suffix in TEXT and p.exists() and
            ".venv" not in p.parts and "out" not in p.parts]


def test_no_citation_points_outside_the_repository():
    bad = []
    for p in _tracked_files():
        if p.name == Path(__file__).name:
            continue
        for n, line in enumerate(p.read_text(encoding="utf-8", errors="replace")
                                 .splitlines(), 1):
            if OUTSIDE.search(line):
                bad.append(f"{p.relative_to(ROOT)}:{n}: {line.strip()[:100]}")
    assert not bad, "citations of files the project does not contain:\n" + "\n".join(bad)


def test_every_cited_repository_path_exists():
    missing, checked = [], 0
    for p in _tracked_files():
        if p.relative_to(ROOT).parts[0] == "tests":   # tests build paths in temp folders
            continue
        text = p.read_text(encoding="utf-8", errors="replace")
        for m in CITED.finditer(text):
            cited = m.group(1).rstrip(".")
            if "*" in cited or "#" in cited or "<" in cited:
                continue
            checked += 1
            if not (ROOT / cited).exists():
                missing.append(f"{p.relative_to(ROOT)}: {cited}")
    assert checked, "no citation found: the file list or the pattern is broken"
    assert not missing, "cited paths that do not exist:\n" + "\n".join(sorted(set(missing)))
