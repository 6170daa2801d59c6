"""The disk cache: shared permissions, unusable folders, atomic entries."""

from __future__ import annotations

import errno
import os
import stat
import warnings

import pytest

import nodegraph as ng
from nodegraph import cli
from nodegraph.graph import cachecodec, evaluate

from . import enginetestnodes as tn
from .test_cli_errors import chain, one_line_error


@pytest.fixture(autouse=True)
def reset_counts():
    tn.CALLS.clear()


def test_entries_and_graph_files_get_the_umask_permissions(tmp_path):
    old = os.umask(0o022)
    try:
        path = chain(tmp_path)
        ng.run(path, progress=False)
    finally:
        os.umask(old)
    entries = list((tmp_path / ".nodegraph-cache").rglob("*.ngc"))
    assert entries
    for p in entries + [tmp_path / "chain.json"]:   # readable by the farm's other users
        assert stat.S_IMODE(os.stat(p).st_mode) == 0o644, p


def test_cache_folder_that_is_a_file(tmp_path, capsys):
    path = chain(tmp_path)
    (tmp_path / "notafolder").write_text("x")
    one_line_error(capsys, ["run", path, "--quiet", "--cache", str(tmp_path / "notafolder")],
                   "cache folder", "notafolder", "--cache")


def test_unreadable_cache_folder(tmp_path, capsys, monkeypatch):
    path = chain(tmp_path)
    ng.run(path, progress=False)
    real_open = open

    def no_read(p, *a, **k):
        if ".nodegraph-cache" in str(p):
            raise PermissionError(errno.EACCES, "Permission denied", str(p))
        return real_open(p, *a, **k)

    real_access = os.access
    monkeypatch.setattr(evaluate, "open", no_read, raising=False)
    monkeypatch.setattr(evaluate.os, "access", lambda p, mode: (
        ".nodegraph-cache" not in str(p) and real_access(p, mode)))
    one_line_error(capsys, ["run", path, "--quiet"], "cache folder", "cannot read",
                   "permission denied")


def test_one_unreadable_entry_is_recomputed_and_replaced(tmp_path, capsys, monkeypatch):
    path = chain(tmp_path)
    ng.run(path, progress=False)
    entries = sorted((tmp_path / ".nodegraph-cache").rglob("*.ngc"))
    assert len(entries) >= 2
    real_open = open
    blocked = []

    def no_read(p, *a, **k):          # as if written 0600 by another user
        if blocked and str(p) == str(blocked[0]):
            raise PermissionError(errno.EACCES, "Permission denied", str(p))
        return real_open(p, *a, **k)

    monkeypatch.setattr(evaluate, "open", no_read, raising=False)
    # which entry a run reads first depends on the hashes (an upstream entry is never
    # read while its consumer's entry is there), so block each in turn: every run
    # succeeds, and the entry that is read warns and is recomputed
    warned = 0
    for entry in entries:
        blocked[:] = [entry]
        tn.CALLS.clear()
        with warnings.catch_warnings(record=True) as caught:
            warnings.simplefilter("always")
            ng.run(path, progress=False)
        if any("cannot read" in str(w.message) for w in caught):
            warned += 1
            assert tn.CALLS["TestRamp"] + tn.CALLS["TestScale"] >= 1   # that node ran again
    assert warned >= 1


def test_read_only_cache_folder(tmp_path, capsys, monkeypatch):
    path = chain(tmp_path)
    ng.run(path, progress=False)
    assert cli.main(["run", path, "--quiet"]) == 0     # all cached: reading is enough
    capsys.readouterr()
    real = os.replace

    def read_only(src, dst, *a, **k):     # root can write anywhere: refuse the rename
        if ".nodegraph-cache" in str(dst):
            raise OSError(errno.EROFS, "Read-only file system", str(dst))
        return real(src, dst, *a, **k)

    monkeypatch.setattr(evaluate.os, "replace", read_only)
    one_line_error(capsys, ["run", path, "--quiet", "--force"], "cache folder",
                   "cannot write", "read-only")


def test_entries_of_code_with_other_port_type_fields_are_not_loaded(tmp_path, monkeypatch):
    path = chain(tmp_path)
    ng.run(path, progress=False)
    tn.CALLS.clear()
    # as if TimeMap had gained a field since the cache was written
    monkeypatch.setattr(cachecodec, "_LAYOUT", ["another layout"])
    ng.run(path, progress=False)
    assert tn.CALLS["TestRamp"] == 1 and tn.CALLS["TestScale"] == 1


def test_temporary_files_of_killed_writers_are_swept(tmp_path):
    import time
    path = chain(tmp_path)
    ng.run(path, progress=False)
    entry = next((tmp_path / ".nodegraph-cache").rglob("*.ngc"))
    # the hidden temporary names nodegraph.graph.atomic writes entries under
    old = entry.parent / f".{entry.name}.killedlongago.tmp"
    fresh = entry.parent / f".{entry.name}.stillwriting.tmp"
    old.write_bytes(b"partial")
    fresh.write_bytes(b"partial")
    os.utime(old, (time.time() - 7200, time.time() - 7200))
    for e in (tmp_path / ".nodegraph-cache").rglob("*.ngc"):
        e.unlink()                                   # the next run writes this folder
    ng.run(path, progress=False)
    assert not old.exists() and fresh.exists() and entry.exists()
    assert not [p for p in entry.parent.iterdir()
                if p.name.endswith(".tmp") and p not in (fresh,)]   # the write left none
