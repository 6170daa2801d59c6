"""Threads for a node's own numpy and OpenCV work (both let go of the GIL), sized
by the farm worker's share of the cores."""

from __future__ import annotations

import os


def library_threads() -> int:
    """How many threads a node may use for its own numpy work: NODEGRAPH_THREADS
    (a farm worker's share of the cores, :func:`.parallel.thread_env`), else every core."""
    n = int(os.environ.get("NODEGRAPH_THREADS", "0") or 0)
    return n if n > 0 else (os.cpu_count() or 1)


def thread_map(fn, items) -> list:
    """``[fn(x) for x in items]`` on :func:`library_threads` threads (for numpy and
    OpenCV calls, which let go of the GIL), in order."""
    items = list(items)
    n = min(library_threads(), len(items))
    if n <= 1:
        return [fn(x) for x in items]
    from concurrent.futures import ThreadPoolExecutor
    with ThreadPoolExecutor(n) as ex:
        return list(ex.map(fn, items))
