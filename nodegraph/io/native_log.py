"""What the native libraries (FFmpeg through PyAV, OpenImageIO, OpenEXR, OpenCV) say
about user data, routed into nodegraph's own errors and logging.

The libraries' words never reach the terminal by themselves: a damaged file is one
``nodegraph: error:`` line that keeps the most telling of them (:func:`telling`), and
every message they gave is logged on the ``nodegraph.native`` logger (shown by
``nodegraph run --verbose``).  A readable file whose library warned is one
``nodegraph: warning:`` line, once per file and message.

- FFmpeg: PyAV's log callback is switched on (``av.logging.set_level``) and
  :func:`capture_ffmpeg` collects its messages around each call into the library;
  PyAV's Python loggers (``libav.*``) are kept from printing on their own.
- OpenCV: only its error-level log (:func:`quiet_opencv`); it never reads user files
  here.
- OpenImageIO and the OpenEXR core: OpenImageIO reports through ``geterror()``
  (the readers turn it into the message, :func:`~nodegraph.io.exr._tidy_library_message`
  keeping its first, most specific part), but the OpenEXR bindings' core library
  prints its diagnostics straight to file descriptor 2 from C, and the bindings'
  warnings go to C++'s ``std::cout``; the bindings expose no error handler (the
  core's ``setErrorHandler`` is C++ only).  :func:`capture_stderr` redirects fds 2
  and 1 to temporary files around that native call, under a process-wide lock, and
  hands back the library's lines.  Another thread that writes to those descriptors
  during the window is caught too: its lines (those that neither name the file nor
  look like the library's, :func:`_is_library_line`) are passed on to where they were
  going when the window closes, late but not lost.
"""

from __future__ import annotations

import contextlib
import logging
import os
import re
import sys
import tempfile
import threading
import warnings
from typing import Any

LOG = logging.getLogger("nodegraph.native")

# words that make a library message the one worth keeping, most telling first
_TELLING = ("partial file", "moov atom not found", "corrupt", "truncat", "invalid",
            "unable to",
            "cannot", "error", "bad", "missing", "unexpected", "fail")
_MAX_CHARS = 160


class Captured:
    """The messages a library gave during a capture window."""

    def __init__(self):
        self.messages: list[str] = []
        #: the messages at error level or worse (FFmpeg's levels; for fd captures,
        #: every message)
        self.errors: list[str] = []


def _clean(msg: str) -> str:
    msg = " ".join(str(msg).split())
    return msg[:_MAX_CHARS - 3] + "..." if len(msg) > _MAX_CHARS else msg


def telling(messages, fallback: str = "") -> str:
    """The most telling of ``messages`` (one short line): the first holding the most
    telling word of :data:`_TELLING`, else the last; ``fallback`` if there are none.
    A message already contained in ``fallback`` is not repeated."""
    msgs = [_clean(m) for m in messages if m and str(m).strip()]
    best = None
    for word in _TELLING:
        for m in msgs:
            if word in m.lower():
                best = m
                break
        if best:
            break
    if best is None and msgs:
        best = msgs[-1]
    fallback = _clean(fallback) if fallback else ""
    if not best:
        return fallback or "unknown error"
    if not fallback or best.lower() in fallback.lower():
        return fallback or best
    if fallback.lower() in best.lower():
        return best
    return f"{fallback} ({best})"


def warn_once(path: str, messages, frame: int | None = None) -> None:
    """One warning naming ``path`` (and ``frame``) with the most telling of
    ``messages`` a library gave about a file it still read; once per file and
    message for the whole run, however many frames (and worker processes) repeat it.
    The messages themselves are logged by the captures, for ``--verbose``.

    It is a Python warning, in a worker too: the engine hands a worker's warnings back
    to the main process (nodegraph.graph.parallel), which prints each as one
    ``nodegraph: warning:`` line, so a Dask worker's warning reaches the user's
    terminal rather than the worker's log.  Workers see which warnings were given
    through marker files in a folder named by the main process (:data:`WARNED_DIR_VAR`).
    """
    if not messages:
        return
    where = path if frame is None else f"{path} (frame {frame})"
    msg = telling([m.replace(path, "the file") for m in messages])
    key = (path, msg)
    with _WARNED_LOCK:
        if key in _WARNED:
            return
        _WARNED.add(key)
    if not _first_in_run(key):
        return
    warnings.warn(f"{where}: {msg}", stacklevel=3)


#: environment variable naming the folder of a run's given-warning markers
WARNED_DIR_VAR = "NODEGRAPH_WARNED_DIR"


def _first_in_run(key) -> bool:
    """True for the first process of the run to give warning ``key`` (a marker file
    created with O_EXCL); True as well when there is no marker folder."""
    import hashlib
    folder = os.environ.get(WARNED_DIR_VAR)
    if not folder:
        return True
    try:
        os.makedirs(folder, exist_ok=True)
        name = hashlib.sha1(repr(key).encode("utf-8", "replace")).hexdigest()[:20]
        fd = os.open(os.path.join(folder, name), os.O_CREAT | os.O_EXCL | os.O_WRONLY)
        os.close(fd)
        return True
    except FileExistsError:
        return False
    except OSError:
        return True


def _name_warned_dir() -> None:
    """In the main process: name (not create) the run's marker folder, for the worker
    processes it spawns to inherit; removed at exit."""
    import atexit
    import multiprocessing
    import shutil
    if os.environ.get(WARNED_DIR_VAR) or multiprocessing.parent_process() is not None:
        return
    folder = os.path.join(tempfile.gettempdir(),
                          f"nodegraph-warned-{os.getpid()}-{os.urandom(4).hex()}")
    os.environ[WARNED_DIR_VAR] = folder
    atexit.register(shutil.rmtree, folder, True)


_WARNED: set = set()
_WARNED_LOCK = threading.Lock()


# ============================================================================ FFmpeg

_AV_READY = False
_AV_LOCK = threading.Lock()


class _DropUncaptured(logging.Filter):
    """PyAV's ``libav.*`` records that no capture took: to our logger, not stderr."""

    def filter(self, record):
        LOG.debug("ffmpeg: %s", record.getMessage().strip())
        return False


def _init_av():
    global _AV_READY
    if _AV_READY:
        return
    with _AV_LOCK:
        if _AV_READY:
            return
        import av.logging
        # PyAV ignores FFmpeg's messages by default (level None), which also leaves
        # many exceptions without a reason; WARNING gives the reasons, which the
        # captures below keep out of the terminal
        av.logging.set_level(av.logging.WARNING)
        libav = logging.getLogger("libav")
        libav.propagate = False
        libav.addFilter(_DropUncaptured())
        libav.addHandler(logging.NullHandler())
        _AV_READY = True


def _av_record_text(entry) -> str:
    # Capture yields (level, name, message) tuples
    if isinstance(entry, tuple) and len(entry) >= 3:
        name, msg = entry[1], entry[2]
        # a demuxer's name is the list of its formats ("mov,mp4,m4a,..."): the first
        name = (name or "").split(",")[0]
        return f"{msg.strip()}" if not name else f"{name}: {msg.strip()}"
    return str(entry).strip()


@contextlib.contextmanager
def capture_ffmpeg(path: str | None = None):
    """Collect what FFmpeg logs (any thread) while the block runs; the messages are
    in the yielded :class:`Captured` once the block ends, also when it raised, and
    logged (``--verbose``) under ``path``."""
    _init_av()
    import av.logging
    out = Captured()
    # every thread's: FFmpeg's frame threads log from threads of their own
    cap = av.logging.Capture(False)
    logs = cap.__enter__()
    try:
        yield out
    finally:
        cap.__exit__(None, None, None)
        for entry in logs:
            text = _av_record_text(entry)
            if not text:
                continue
            out.messages.append(text)
            level = entry[0] if isinstance(entry, tuple) else av.logging.ERROR
            if level <= av.logging.ERROR:
                out.errors.append(text)
        for m in out.messages:
            LOG.debug("%s: ffmpeg: %s", path or "?", m)


# ============================================================================ OpenCV


def quiet_opencv() -> None:
    """OpenCV's own log lines (``[ WARN:0@...]``) at error level only: its failures
    reach us as ``cv2.error`` exceptions, its warnings are not the user's business.
    nodegraph hands OpenCV arrays, never files, so nothing about user data is lost."""
    try:
        import cv2
        cv2.utils.logging.setLogLevel(cv2.utils.logging.LOG_LEVEL_ERROR)
    except Exception:   # pragma: no cover - an OpenCV without the logging module
        pass


# ============================================================================ fd 2

_FD_LOCK = threading.RLock()


def _is_library_line(line: str, path: str | None) -> bool:
    """Whether a line caught on fd 2 is the native library's (it names the file, or
    has the form of OpenEXR's/OpenImageIO's messages) rather than another thread's."""
    if path and path in line:
        return True
    return line.lstrip().startswith(("Warning:", "Error", "EXR", "(EXR_ERR", "OpenEXR",
                                     "libpng", "iCCP", "[", "exr"))


@contextlib.contextmanager
def capture_stderr(path: str | None = None):
    """Redirect file descriptors 2 and 1 to temporary files while the block runs
    (module doc: the OpenEXR core writes to stderr, the OpenEXR bindings' warnings go
    to C++'s ``std::cout``); the library's lines written there are in the yielded
    :class:`Captured` afterwards, and any other line (another thread's, by
    :func:`_is_library_line`) is written to where it was going when the window
    closes.

    Process-wide and serialised by a lock: native code writes to the descriptors
    directly, so this is the only way to keep it from the terminal.  Python's own
    ``sys.stdout``/``sys.stderr`` and C's stdio are flushed first so nothing written
    before is caught.
    """
    out = Captured()
    with _FD_LOCK:
        _flush_all()
        saved: dict[int, int] = {}
        tmps: dict[int, Any] = {}
        data: dict[int, bytes] = {}
        try:
            for fd in (2, 1):
                try:
                    saved[fd] = os.dup(fd)
                except OSError:      # no such descriptor (a daemon): nothing to guard
                    continue
                tmps[fd] = tempfile.TemporaryFile(mode="w+b")
                os.dup2(tmps[fd].fileno(), fd)
            try:
                yield out
            finally:
                _flush_all()
                for fd, keep in saved.items():
                    os.dup2(keep, fd)
                for fd, tmp in tmps.items():
                    tmp.seek(0)
                    data[fd] = tmp.read()
        finally:
            for keep in saved.values():
                os.close(keep)
            for tmp in tmps.values():
                tmp.close()
    for fd, raw in data.items():
        others = []
        for line in raw.decode("utf-8", "replace").splitlines():
            if not line.strip():
                continue
            if _is_library_line(line, path):
                out.messages.append(line.strip())
                out.errors.append(line.strip())
            else:
                others.append(line)
        if others:
            try:
                os.write(fd, ("\n".join(others) + "\n").encode("utf-8", "replace"))
            except OSError:
                pass
    for m in out.messages:
        LOG.debug("%s", m if path and path in m else f"{path or '?'}: {m}")


def _flush_all():
    for stream in (sys.stdout, sys.stderr):
        try:
            stream.flush()
        except Exception:
            pass
    _flush_c_stdio()


_LIBC: list = []


def _flush_c_stdio():
    """fflush(NULL) of the C library, so buffered native output lands where it was
    going before the descriptors are switched."""
    try:
        if not _LIBC:
            import ctypes
            _LIBC.append(ctypes.CDLL(None))
        _LIBC[0].fflush(None)
    except Exception:
        pass


_EXR_CODE = re.compile(r"\((EXR_ERR_[A-Z_]+)\)")


def exr_error_kind(messages) -> str | None:
    """A short name of the OpenEXR core's error code in ``messages``
    (``EXR_ERR_CORRUPT_CHUNK`` -> ``corrupt chunk``), or None."""
    for m in messages:
        hit = _EXR_CODE.search(m)
        if hit:
            return hit.group(1)[len("EXR_ERR_"):].replace("_", " ").lower()
    return None


_name_warned_dir()
