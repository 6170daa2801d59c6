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
- OpenImageIO and the OpenEXR core: they report errors through ``geterror()`` (which
  the readers already turn into messages), but the OpenEXR core library also prints
  its own diagnostics straight to the process's stderr (file descriptor 2) from C,
  where no Python hook reaches.  :func:`capture_stderr` redirects fd 2 to a temporary
  file around the native call, under a process-wide lock, and hands back what was
  written there.  Another thread that writes to stderr during that window has its
  words captured too: they are passed on to the real stderr when the window closes
  (as lines that did not come from the call cannot be told apart, all of them are
  logged as the call's and re-emitted by level).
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

LOG = logging.getLogger("nodegraph.native")

# words that make a library message the one worth keeping, most telling first
_TELLING = ("corrupt", "truncat", "invalid", "moov atom not found", "unable to",
            "cannot", "error", "bad", "missing", "unexpected", "fail")
_MAX_CHARS = 160


class Captured:
    """The messages a library gave during a capture window."""

    def __init__(self):
        self.messages: list[str] = []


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


def remember(path: str, messages, frame: int | None = None, warn: bool = False) -> None:
    """Log ``messages`` a library gave about ``path`` (``--verbose`` shows them); with
    ``warn``, also one warning per file and message (the file was still read)."""
    where = path if frame is None else f"{path} (frame {frame})"
    for m in messages:
        m = _clean(m)
        if m:
            LOG.info("%s: %s", where, m)
    if warn:
        msg = telling(messages)
        key = (path, msg)
        with _WARNED_LOCK:
            if key in _WARNED:
                return
            _WARNED.add(key)
        warnings.warn(f"{path}: {msg}", stacklevel=3)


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
        return f"{msg.strip()}" if not name else f"{name}: {msg.strip()}"
    return str(entry).strip()


@contextlib.contextmanager
def capture_ffmpeg():
    """Collect what FFmpeg logs (this thread) while the block runs; the messages are
    in the yielded :class:`Captured` once the block ends, also when it raised."""
    _init_av()
    import av.logging
    out = Captured()
    cap = av.logging.Capture(True)
    logs = cap.__enter__()
    try:
        yield out
    finally:
        cap.__exit__(None, None, None)
        out.messages.extend(t for t in (_av_record_text(e) for e in logs) if t)
        for m in out.messages:
            LOG.debug("ffmpeg: %s", m)


# ============================================================================ fd 2

_FD_LOCK = threading.RLock()


@contextlib.contextmanager
def capture_stderr():
    """Redirect file descriptor 2 to a temporary file while the block runs (module
    doc); the lines written there are in the yielded :class:`Captured` afterwards.

    Process-wide and serialised by a lock: native code writes to fd 2 directly, so
    this is the only way to keep it from the terminal.  Python's own ``sys.stderr``
    is flushed first so nothing of ours is caught.
    """
    out = Captured()
    with _FD_LOCK:
        try:
            sys.stderr.flush()
        except Exception:
            pass
        try:
            saved = os.dup(2)
        except OSError:      # no fd 2 (a daemon): nothing to protect
            yield out
            return
        tmp = tempfile.TemporaryFile(mode="w+b")
        try:
            os.dup2(tmp.fileno(), 2)
            try:
                yield out
            finally:
                _flush_c_stdio()
                os.dup2(saved, 2)
                tmp.seek(0)
                data = tmp.read()
        finally:
            os.close(saved)
            tmp.close()
    text = data.decode("utf-8", "replace")
    out.messages.extend(line for line in text.splitlines() if line.strip())
    for m in out.messages:
        LOG.debug("stderr: %s", m)


def _flush_c_stdio():
    """fflush(stderr) of the C library, so buffered native output lands in the file."""
    try:
        import ctypes
        libc = ctypes.CDLL(None)
        libc.fflush(None)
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
