"""Atomic file writing: a temporary file in the destination folder, fsync, then rename.

A reader (a compositor, a resumed farm task, another frame's task) must never see a
half-written output.  Everything that writes a file (the cache, graph files and every
writer in :mod:`nodegraph.io`) goes through
:func:`atomic_write`: the content goes to a hidden temporary file beside the target
(same folder, so ``os.replace`` is a rename on one filesystem, atomic on POSIX), is
flushed to disk, and only then replaces the target.  On any failure the temporary file
is removed and the target is left as it was.
"""

from __future__ import annotations

import errno
import os
import secrets
from typing import Callable

from ..errors import NodegraphError


def temp_path_for(path: str) -> str:
    """A hidden temporary name beside ``path``: ``.<name>.<random>.tmp``.

    It starts with '.' so globs such as ``*.exr`` and the frame finder ignore it, and
    carries a random token so two processes writing the same frame cannot collide.
    """
    folder, name = os.path.split(os.path.abspath(path))
    return os.path.join(folder, f".{name}.{secrets.token_hex(4)}.tmp")


def _fsync_path(path: str, directory: bool = False) -> None:
    flags = os.O_RDONLY | (getattr(os, "O_DIRECTORY", 0) if directory else 0)
    fd = os.open(path, flags)
    try:
        os.fsync(fd)
    except OSError as e:  # some filesystems refuse fsync on directories: not fatal
        if not directory or e.errno not in (errno.EINVAL, errno.ENOTSUP, errno.EBADF):
            raise
    finally:
        os.close(fd)


def describe_os_error(e: OSError) -> str:
    """A short reason for an OSError, with the usual causes spelled out."""
    if e.errno == errno.ENOSPC:
        return "disk full"
    if e.errno in (errno.EACCES, errno.EPERM, errno.EROFS):
        return "permission denied (read-only folder or file system?)"
    if e.errno == errno.ENOENT:
        return "folder does not exist"
    return e.strerror or str(e)


def atomic_write(path: str, write: Callable[[str], None],
                 error: type[NodegraphError] = NodegraphError, what: str = "",
                 fsync: bool = True) -> None:
    """Write ``path`` atomically: ``write(tmp)`` fills a temporary file, then rename.

    ``write`` receives the temporary path and must create that file completely (it
    may raise anything).  ``error`` is the :class:`NodegraphError` subclass raised for
    OS failures (read-only folder, disk full), its message naming ``path`` and
    ``what`` (e.g. " (frame 1001)").  Other exceptions from ``write`` propagate
    unchanged; in every failure case the temporary file is removed.
    """
    path = os.path.abspath(path)
    folder = os.path.dirname(path)
    tmp = None
    try:
        os.makedirs(folder, exist_ok=True)
        tmp = temp_path_for(path)
        write(tmp)
        if not os.path.exists(tmp):
            raise error(f"{path}{what}: cannot write: the writer produced no file")
        if fsync:
            _fsync_path(tmp)
        os.replace(tmp, path)
        tmp = None
        if fsync:
            _fsync_path(folder, directory=True)
    except OSError as e:
        raise error(f"{path}{what}: cannot write: {describe_os_error(e)}") from None
    finally:
        if tmp is not None:
            try:
                os.unlink(tmp)
            except OSError:  # already gone, or not removable: the original error matters
                pass


def atomic_write_text(path: str, text: str, error: type[NodegraphError] = NodegraphError,
                      what: str = "") -> None:
    """Write ``text`` (UTF-8, ``\\n`` line ends) to ``path`` atomically."""
    def _write(tmp: str) -> None:
        with open(tmp, "w", encoding="utf-8", newline="\n") as f:
            f.write(text)
    atomic_write(path, _write, error=error, what=what)
