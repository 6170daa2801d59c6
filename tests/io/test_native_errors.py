"""Issue 14: one line for a damaged file, whatever the native libraries print.

Every damaged EXR of tests/data/exr/Damaged/ and every broken video made here goes
through ReadImages/ReadVideo -> WriteImages via the CLI, and what reaches the process's
real file descriptors 1 and 2 is captured: exactly one stderr line naming the file and
the frame, nothing on stdout, exit status 2.  To keep the suite fast, one subprocess
runs the CLI's ``main`` once per file with fds 1 and 2 redirected around each run (the
libraries write to the descriptors, so this sees what a terminal would); two cases run
the real ``nodegraph`` command in a subprocess of their own.
"""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from nodegraph.io import native_log

sys.path.insert(0, os.path.dirname(__file__))
import clips  # noqa: E402

ROOT = Path(__file__).resolve().parents[2]
DAMAGED = sorted((ROOT / "tests" / "data" / "exr" / "Damaged").glob("*.exr"))

# runs nodegraph.cli.main for each (name, argv) with fds 1 and 2 captured per run
HARNESS = r"""
import json, os, sys, tempfile
from nodegraph import cli
cases = json.loads(sys.argv[1])
results = {}
for name, argv in cases:
    files = {fd: tempfile.TemporaryFile() for fd in (1, 2)}
    saved = {fd: os.dup(fd) for fd in (1, 2)}
    sys.stdout.flush(); sys.stderr.flush()
    for fd, f in files.items():
        os.dup2(f.fileno(), fd)
    try:
        rc = cli.main(argv)
    except SystemExit as e:
        rc = e.code
    sys.stdout.flush(); sys.stderr.flush()
    for fd in (1, 2):
        os.dup2(saved[fd], fd)
        os.close(saved[fd])
    out = {}
    for fd, f in files.items():
        f.seek(0)
        out[fd] = f.read().decode("utf-8", "replace")
    results[name] = {"rc": rc, "stdout": out[1], "stderr": out[2]}
with open(sys.argv[2], "w") as f:
    json.dump(results, f)
"""


def _env():
    env = dict(os.environ)
    env["PYTHONPATH"] = str(ROOT) + os.pathsep + env.get("PYTHONPATH", "")
    env.pop(native_log.WARNED_DIR_VAR, None)     # the subprocess is its own run
    return env


def _graph(folder: Path, reader: dict) -> str:
    g = {"directed": True, "multigraph": True, "graph": {"nodegraph": 1},
         "nodes": [{"id": "plate", **reader},
                   {"id": "out", "type": "WriteImages",
                    "params": {"path": "out/o.####.exr"}}],
         "edges": [{"source": "plate", "target": "out", "source_port": "frames",
                    "target_port": "frames"}]}
    path = folder / "graph.json"
    path.write_text(json.dumps(g))
    return str(path)


def _exr_case(tmp_path: Path, src: Path) -> tuple[str, str]:
    folder = tmp_path / src.stem
    folder.mkdir()
    frame = folder / "in.0001.exr"
    frame.write_bytes(src.read_bytes())
    return _graph(folder, {"type": "ReadImages", "params": {"path": "in.####.exr"}}), \
        str(frame)


def _video_case(tmp_path: Path, name: str, data: bytes) -> tuple[str, str]:
    folder = tmp_path / name
    folder.mkdir()
    clip = folder / f"{name}.mp4"
    clip.write_bytes(data)
    return _graph(folder, {"type": "ReadVideo", "params": {"path": clip.name}}), str(clip)


def _run_harness(tmp_path: Path, cases: list) -> dict:
    out = tmp_path / "results.json"
    subprocess.run([sys.executable, "-c", HARNESS, json.dumps(cases), str(out)],
                   env=_env(), check=True, timeout=300, cwd=tmp_path)
    return json.loads(out.read_text())


def _broken_videos(tmp_path: Path) -> dict[str, bytes]:
    """A truncated mp4 (index at the end: lost), one with its moov atom zeroed, and a
    'faststart' one (index first) cut after 60% of its frames."""
    frames = clips.moving_pattern(30, 96, 64)
    whole = tmp_path / "whole.mp4"
    clips.write_clip(whole, frames, gop=10)
    data = whole.read_bytes()
    i = data.find(b"moov")
    size = int.from_bytes(data[i - 4:i], "big")
    zeroed = bytearray(data)
    zeroed[i + 4:i - 4 + size] = bytes(size - 8)
    fast = tmp_path / "fast.mp4"
    clips.write_clip(fast, frames, gop=10, container_options={"movflags": "faststart"})
    fdata = fast.read_bytes()
    assert fdata.find(b"moov") < fdata.find(b"mdat")
    return {"truncated": data[:len(data) // 2], "zeroed_moov": bytes(zeroed),
            "faststart_cut": fdata[:int(len(fdata) * 0.6)],
            "not_a_video": b"\x00\x00\x00\x18ftypisom" + bytes(range(256)) * 8}


@pytest.mark.skipif(not DAMAGED, reason="tests/data/exr/Damaged is absent")
def test_every_damaged_file_gives_one_line_naming_file_and_frame(tmp_path):
    cases, files = [], {}
    for src in DAMAGED:
        graph, frame = _exr_case(tmp_path, src)
        cases.append((src.stem, ["run", graph, "--quiet", "--jobs", "1"]))
        files[src.stem] = frame
    # and a whole file cut short
    cut = tmp_path / "truncated_exr.exr"
    whole = (ROOT / "tests" / "data" / "exr" / "ScanLines" / "Cannon.exr").read_bytes()
    cut.write_bytes(whole[:len(whole) // 3])
    graph, frame = _exr_case(tmp_path, cut)
    cases.append(("truncated_exr", ["run", graph, "--quiet", "--jobs", "1"]))
    files["truncated_exr"] = frame
    for name, data in _broken_videos(tmp_path).items():
        graph, clip = _video_case(tmp_path, name, data)
        cases.append((name, ["run", graph, "--quiet", "--jobs", "1"]))
        files[name] = clip
    # and one run with --verbose
    (tmp_path / "v").mkdir()
    loud, _ = _exr_case(tmp_path / "v", DAMAGED[8])       # damaged-09
    cases.append(("verbose", ["run", loud, "--quiet", "--jobs", "1", "--verbose"]))
    results = _run_harness(tmp_path, cases)
    for name, r in results.items():
        if name == "verbose":
            continue
        lines = r["stderr"].splitlines()
        assert r["rc"] == 2, (name, r)
        assert len(lines) == 1, (name, lines[:5], len(lines))
        # a file refused while the run checks its inputs also names the node first
        assert lines[0].startswith("nodegraph: error: "), (name, lines)
        assert files[name] in lines[0], (name, lines)
        assert r["stdout"] == "", (name, r["stdout"][:200])
        if name.startswith("damaged") or name.endswith("exr"):
            assert "(frame 1)" in lines[0], lines
    # the libraries' own words are kept, shortened, in the one line
    assert "(OpenEXR: corrupt chunk)" in results["damaged-09"]["stderr"]
    assert "(OpenEXR: bad chunk leader)" in results["damaged-03"]["stderr"]
    assert "invalid argument: Invalid perceptual linear flag" in \
        results["damaged-01"]["stderr"]
    assert "moov atom not found" in results["truncated"]["stderr"]
    assert "(frame " in results["faststart_cut"]["stderr"]
    assert "the file is damaged" in results["faststart_cut"]["stderr"]
    # --verbose shows what OpenEXR printed, then the same one error line
    verbose = results["verbose"]["stderr"].splitlines()
    assert results["verbose"]["rc"] == 2
    assert sum("EXR_ERR_CORRUPT_CHUNK" in line for line in verbose) >= 2
    assert verbose[-1].startswith("nodegraph: error: ") and \
        "corrupt chunk" in verbose[-1]


def test_the_real_command_keeps_openexr_core_output_off_the_terminal(tmp_path):
    # damaged-03 made OpenEXR print about 300 lines before nodegraph's own
    graph, frame = _exr_case(tmp_path, DAMAGED[2])
    p = subprocess.run([sys.executable, "-m", "nodegraph.cli", "run", graph],
                       env=_env(), capture_output=True, text=True, timeout=120)
    assert p.returncode == 2
    assert p.stdout == ""
    assert p.stderr.splitlines() == [p.stderr.strip()]
    assert p.stderr.startswith(f"nodegraph: error: {frame} (frame 1): ")


def _scrambled_video(tmp_path: Path) -> bytes:
    """A clip whose 6th frame's bytes are scrambled: FFmpeg conceals the damage and
    logs errors ("error while decoding MB ..."), every frame still decodes."""
    path = tmp_path / "clip.mp4"
    clips.write_clip(path, clips.moving_pattern(30, 96, 64), gop=10, bframes=0)
    import av
    with av.open(str(path)) as c:
        pkts = [(p.pos, p.size) for p in c.demux(c.streams.video[0]) if p.size]
    pos, size = pkts[5]
    data = bytearray(path.read_bytes())
    for k in range(pos + 8, pos + size - 4, 3):
        data[k] ^= 0x5A
    return bytes(data)


def test_a_readable_damaged_video_warns_once(tmp_path):
    graph, clip = _video_case(tmp_path, "scrambled", _scrambled_video(tmp_path))
    r = _run_harness(tmp_path, [("scrambled", ["run", graph, "--quiet", "--jobs", "1"])])
    r = r["scrambled"]
    assert r["rc"] == 0, r
    lines = r["stderr"].splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"nodegraph: warning: {clip} (frame 6): h264: ")
    assert len(os.listdir(tmp_path / "scrambled" / "out")) == 30


@pytest.mark.slow
def test_a_readable_damaged_video_warns_once_across_workers(tmp_path):
    graph, clip = _video_case(tmp_path, "scrambled", _scrambled_video(tmp_path))
    # 2 workers, both decoding through the damaged frame (frames 1-10 are one GOP)
    p = subprocess.run([sys.executable, "-m", "nodegraph.cli", "run", graph, "--quiet",
                        "--jobs", "2", "--frames", "4-10"],
                       env=_env(), capture_output=True, text=True, timeout=120)
    assert p.returncode == 0, p.stderr
    lines = p.stderr.splitlines()
    assert len(lines) == 1, lines
    assert lines[0].startswith(f"nodegraph: warning: {clip} (frame ")
    assert "h264" in lines[0]
    assert len(os.listdir(tmp_path / "scrambled" / "out")) == 7


def test_capture_passes_other_output_through_and_keeps_the_librarys():
    r, w = os.pipe()
    saved = os.dup(2)
    os.dup2(w, 2)
    try:
        with native_log.capture_stderr("/x/plate.exr") as said:
            os.write(2, b"/x/plate.exr: (EXR_ERR_CORRUPT_CHUNK) Unable to decompress\n")
            os.write(2, b"frames: 3/10 (30%)\n")          # another thread's progress
    finally:
        os.dup2(saved, 2)
        os.close(saved)
        os.close(w)
    passed = os.read(r, 1000).decode()
    os.close(r)
    assert said.messages == ["/x/plate.exr: (EXR_ERR_CORRUPT_CHUNK) Unable to decompress"]
    assert passed == "frames: 3/10 (30%)\n"
    assert native_log.exr_error_kind(said.messages) == "corrupt chunk"


def test_telling_keeps_the_most_telling_message():
    msgs = ["h264: mmco: unref short failure", "mov: Packet corrupt (stream = 0)",
            "mov: stream 0, offset 0x48c9: partial file"]
    assert native_log.telling(msgs) == "mov: stream 0, offset 0x48c9: partial file"
    assert native_log.telling([], "cannot open") == "cannot open"
    assert native_log.telling(["x " * 200]).endswith("...")
    assert np.all([len(native_log.telling(msgs, "reason")) < 200])
