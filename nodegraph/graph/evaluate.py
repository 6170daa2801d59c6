"""Lazy pull evaluation, hashing, caching and frame tasks.

- Every node has a hash: its type, version, params (file params of source nodes by
  their path relative to the graph folder, size and modification time) and the hashes
  of the outputs feeding it.  An output's hash is its node's hash and the port name.
  Equal hash, equal result.
- Nodes whose outputs are all sequence-level values (Tracks, Pivots, Skeleton, Poses,
  TimeMap, Image) are cached in memory and in an on-disk cache folder keyed by hash,
  so a second run, a re-run after a downstream param change and every farm task
  share them.  A node with a ``Frames`` output is cheap by contract (its frames are
  lazy), so it is simply called again; its frames are computed per frame on request.
- Sinks are run after their inputs; a :class:`~.node.FrameSink` writes one task per
  frame, in this process, in a local process pool (``jobs``) or on a Dask cluster
  (``scheduler``), all sharing the disk cache.
"""

from __future__ import annotations

import logging
import os
import re
import sys
import tempfile
import threading
import time
import warnings
from collections import defaultdict
from dataclasses import dataclass, field
from glob import glob
from typing import Any, Iterable

from ..errors import NodegraphError
from .atomic import atomic_write, describe_os_error
from . import cachecodec
from .framelist import FRAME_TOKEN, format_frame_list, parse_frame_list
from .node import FrameSink, Node
from .types import Frames, hash_values

log = logging.getLogger("nodegraph")


# ------------------------------------------------------------------------ disk cache


class _CacheWriteError(NodegraphError):
    """atomic_write's failure, re-worded for the cache folder by DiskCache.put."""


class DiskCache:
    """Node results in ``root/ab/abcdef....ngc``, data only (:mod:`.cachecodec`).

    Reading an entry parses JSON and plain ``.npy`` arrays and builds port type values
    from them, so an entry (whoever wrote it) can hold wrong data but never run code;
    a checksum catches corruption.  Entries of the old pickled format (``*.pkl``) are
    never opened: their nodes are recomputed.  A write goes to a temporary file in the
    same folder and is renamed into place, so two processes computing the same node at
    once both succeed and one wins cleanly, and a killed process never leaves a partial
    entry.  An entry whose checksum fails is reported, removed and recomputed, never
    trusted.
    """

    MAGIC = cachecodec.MAGIC

    def __init__(self, root: str):
        self.root = os.path.abspath(root)

    def path(self, key: str) -> str:
        # the file name also carries the port types' layout: code whose Tracks, Poses...
        # gained or lost a field never reads entries written by other code
        name = hash_values(cachecodec.types_layout(), key)
        return os.path.join(self.root, name[:2], name + ".ngc")

    def get(self, key: str, label: str = "") -> Any | None:
        path = self.path(key)
        try:
            with open(path, "rb") as f:
                # a bytearray: decoded arrays are writable views of it, not copies
                blob = bytearray(os.fstat(f.fileno()).st_size)
                if f.readinto(blob) != len(blob):
                    blob = bytearray(0)       # shrank while read: fails its checksum
        except FileNotFoundError:
            return None
        except (PermissionError, NotADirectoryError) as e:
            if isinstance(e, PermissionError) and os.access(os.path.dirname(path),
                                                            os.R_OK | os.W_OK | os.X_OK):
                # one entry (another user's, say): recompute it and replace it
                warnings.warn(f"cache entry {path}: cannot read "
                              f"({describe_os_error(e)}); recomputing it")
                return None
            # not one entry but the whole folder: say so once, do not warn per node
            raise NodegraphError(
                f"cache folder {self.root}: cannot read {path} ({describe_os_error(e)}); "
                "fix its permissions or choose another folder with --cache DIR") from None
        except OSError as e:
            warnings.warn(f"cache entry {path}: cannot read ({e.strerror}); recomputing")
            return None
        where = f"cache entry {path}{' for ' + label if label else ''}"
        if not cachecodec.check_entry(blob):
            warnings.warn(f"{where} is corrupt (checksum mismatch); recomputing it")
            self._remove(path)
            return None
        try:
            return cachecodec.decode_entry(blob, key)
        except cachecodec.CacheFormatError as e:
            # not data this code wrote: foreign, from another version, or crafted; it
            # is replaced by the recomputed value
            warnings.warn(f"{where} is not a valid data-only entry ({e}); recomputing it")
            self._remove(path)
            return None

    @staticmethod
    def _remove(path: str) -> None:
        try:
            os.unlink(path)
        except OSError:
            pass

    def put(self, key: str, value: Any, label: str = "value") -> None:
        path = self.path(key)
        blob = cachecodec.encode_entry(key, value, label)

        def write(tmp: str) -> None:
            # plain open: the umask decides the mode, so the other users of a shared
            # farm cache can read the entry
            with open(tmp, "wb") as f:
                f.write(blob)

        try:
            atomic_write(path, write, error=_CacheWriteError)
        except _CacheWriteError as e:
            reason = str(e).rpartition("cannot write: ")[2]
            raise NodegraphError(
                f"cache folder {self.root}: cannot write ({reason}); free some space or "
                "choose another folder with --cache DIR") from None
        self._sweep(os.path.dirname(path))

    #: a temporary file this old was left by a killed process, not one still writing
    STALE_TMP_SECONDS = 3600

    def _sweep(self, folder: str) -> None:
        """Remove temporary files that processes killed mid-write left in ``folder``."""
        now = time.time()
        try:
            names = [n for n in os.listdir(folder) if n.startswith(".") and n.endswith(".tmp")]
        except OSError:
            return
        for name in names:
            p = os.path.join(folder, name)
            try:
                if now - os.stat(p).st_mtime > self.STALE_TMP_SECONDS:
                    os.unlink(p)
            except OSError:
                pass


# ------------------------------------------------------------------------- progress


class Progress:
    """A progress bar on a terminal (tqdm), plain progress lines otherwise."""

    def __init__(self, total: int | None, desc: str, enabled: bool | None = None,
                 stream=None):
        self.stream = stream or sys.stderr
        self.total, self.desc, self.n = total, desc, 0
        if enabled is None:
            enabled = True
        self.enabled = enabled
        self._bar = None
        self._last = 0.0
        if enabled and hasattr(self.stream, "isatty") and self.stream.isatty():
            from tqdm import tqdm
            self._bar = tqdm(total=total, desc=desc, unit="frame", file=self.stream,
                             leave=True, dynamic_ncols=True)

    def update(self, k: int = 1, note: str = "") -> None:
        self.n += k
        if self._bar is not None:
            self._bar.update(k)
            return
        if not self.enabled:
            return
        now = time.monotonic()
        if now - self._last >= 2.0 or (self.total and self.n >= self.total):
            self._last = now
            of = f"/{self.total}" if self.total else ""
            pct = f" ({100 * self.n // self.total}%)" if self.total else ""
            print(f"{self.desc}: {self.n}{of}{pct}{' ' + note if note else ''}",
                  file=self.stream, flush=True)

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()


# -------------------------------------------------------------------------- stats


@dataclass
class NodeStats:
    computed: int = 0
    memory_hits: int = 0
    disk_hits: int = 0
    seconds: float = 0.0
    frames: int = 0


@dataclass
class RunStats:
    """What a run did: per node counts and times, frames written and skipped."""

    nodes: dict[str, NodeStats] = field(default_factory=lambda: defaultdict(NodeStats))
    written: list[tuple[str, int]] = field(default_factory=list)
    skipped: list[tuple[str, int]] = field(default_factory=list)
    seconds: float = 0.0
    #: a worker's warnings, for the parent to print (see parallel.render_frames_task)
    warnings: list[str] = field(default_factory=list)

    def computed(self, node_id: str) -> int:
        return self.nodes[node_id].computed if node_id in self.nodes else 0

    def merge(self, other: "RunStats") -> None:
        for k, s in other.nodes.items():
            t = self.nodes[k]
            t.computed += s.computed
            t.memory_hits += s.memory_hits
            t.disk_hits += s.disk_hits
            t.seconds += s.seconds
            t.frames += s.frames
        self.written += other.written
        self.skipped += other.skipped

    def table(self) -> str:
        rows = [("node", "computed", "cached", "frames", "seconds")]
        for k in sorted(self.nodes, key=lambda k: -self.nodes[k].seconds):
            s = self.nodes[k]
            rows.append((k, str(s.computed), str(s.memory_hits + s.disk_hits),
                         str(s.frames), f"{s.seconds:.3f}"))
        widths = [max(len(r[i]) for r in rows) for i in range(5)]
        lines = ["  ".join(c.ljust(w) if i == 0 else c.rjust(w)
                           for i, (c, w) in enumerate(zip(r, widths))) for r in rows]
        lines.append(f"frames: {self.frames_summary()}, wall {self.seconds:.2f} s")
        return "\n".join(lines)

    def frames_summary(self) -> str:
        """``"10 written, 90 up to date"``: frames of every frame sink."""
        return f"{len(self.written)} written, {len(self.skipped)} up to date"


class _Timer:
    """Exclusive time per node, across nested lazy frame computations.

    ``stats`` is per thread: a Dask worker with several threads runs tasks of one
    memo at once, each evaluator counting into its own stats."""

    def __init__(self, stats: RunStats):
        self.local = threading.local()
        self._first = stats

    @property
    def stats(self) -> RunStats:
        return getattr(self.local, "stats", self._first)

    @stats.setter
    def stats(self, stats: RunStats) -> None:
        self.local.stats = stats

    def wrap(self, node_id: str, fn):
        def timed(n):
            stack = getattr(self.local, "stack", None)
            if stack is None:
                stack = self.local.stack = []
            t0 = time.perf_counter()
            stack.append(0.0)
            try:
                return fn(n)
            finally:
                child = stack.pop()
                spent = time.perf_counter() - t0
                st = self.stats.nodes[node_id]
                st.seconds += spent - child
                st.frames += 1
                if stack:
                    stack[-1] += spent
        return timed


# ------------------------------------------------------------------------ context


class Context:
    """What a node's ``compute`` may use besides its inputs (see docs/DEVELOPING.md)."""

    def __init__(self, evaluator: "Evaluator", node_id: str, cls: type[Node],
                 params: dict, node_hash: str):
        self._ev = evaluator
        self.node_id = node_id
        self.node_type = cls.type_name
        self.params = params
        self.node_hash = node_hash
        #: the node's type, version and params without its inputs (see frame_signature)
        self.params_hash = evaluator.params_hash(node_id)
        self.force = evaluator.rewrite
        self._is_sink = cls.is_sink()
        self.graph_path = evaluator.graph.path
        graph_name = os.path.basename(evaluator.graph.path) if evaluator.graph.path else ""
        self.metadata = {"nodegraph:graph": graph_name, "nodegraph:node": node_id}

    def input_hash(self, port: str) -> str | None:
        """The hash of what is connected to input ``port`` (None if nothing is)."""
        edge = self._ev.graph.input_edges(self.node_id).get(port)
        return None if edge is None else self._ev.output_hash(*edge)

    def error(self, msg: str) -> NodegraphError:
        return NodegraphError(f"node '{self.node_id}' ({self.node_type}): {msg}")

    def warn(self, msg: str) -> None:
        text = f"node '{self.node_id}' ({self.node_type}): {msg}"
        log.warning(text)
        warnings.warn(text, UserWarning, stacklevel=2)

    def progress(self, iterable: Iterable, total: int | None = None,
                 desc: str | None = None):
        if total is None and hasattr(iterable, "__len__"):
            total = len(iterable)
        bar = Progress(total, desc or self.node_id, enabled=self._ev.progress_enabled
                       and (total or 0) > 1)
        try:
            for item in iterable:
                yield item
                bar.update()
        finally:
            bar.close()

    def cached(self, name: str, compute):
        """``compute()``'s value, computed once per node hash and ``name`` and kept in
        the memo and the disk cache like a node result.

        For sequence-level work inside a node whose output is lazy ``Frames`` (a default
        clean plate, per-frame transforms): farm workers then share it instead of each
        computing it again.
        """
        ev = self._ev
        key = hash_values(self.node_hash, "cached", name)
        if key in ev.memo and (not ev.force or key in ev._fresh):
            ev._persist(key)
            return ev.memo[key]
        value = None
        if ev.cache is not None and not ev.force:
            value = ev.cache.get(key, label=f"node '{self.node_id}' {name}")
        if value is None:
            value = compute()
            ev._fresh.add(key)
            if ev.cache is not None:
                ev.cache.put(key, value, f"node '{self.node_id}' ({self.node_type}) "
                                         f"ctx.cached({name!r})")
        if ev.cache is not None:
            ev._on_disk.add((ev.cache.root, key))
        ev.memo[key] = value
        return value

    def select_frames(self, frames: Iterable[int]) -> list[int]:
        """The frames of ``frames`` that the run's ``--frames`` asks for (sinks only:
        ``--frames`` is not part of any hash, so a node whose result depended on it
        would be cached under the same hash for every chunk)."""
        if not self._is_sink:
            raise TypeError(f"{self.node_type}: only sinks may use ctx.select_frames")
        frames = [int(f) for f in frames]
        sel = self._ev.frame_selection
        if sel is None:
            return frames
        have = set(frames)
        return [f for f in sel if f in have]


# ---------------------------------------------------------------------- evaluator



class _FrameKey:
    """``Frames.frame_key`` of a node with a frame signature: frame -> the hash of the
    node's params, the output port and what the frame uses (None: the default)."""

    def __init__(self, node: Node, ctx: Context, inputs: dict, port: str):
        self.node, self.ctx, self.inputs, self.port = node, ctx, inputs, port

    def __call__(self, n: int) -> str | None:
        sig = self.node.frame_signature(self.ctx, n, self.inputs)
        if sig is None:
            return None
        return hash_values("frame", self.ctx.params_hash, self.port, sig)


def _file_signature(base_dir: str, value: str) -> list:
    """Path (relative to the graph folder), size and mtime of the file(s) a path names.

    A sequence pattern (``####``, ``%04d``) covers every file it matches.
    """
    full = os.path.normpath(os.path.join(base_dir, os.path.expanduser(value)))
    if os.path.isfile(full):
        files = [full]
    else:
        files = (sorted(glob(FRAME_TOKEN.sub("*", glob_escape(full))))
                 if FRAME_TOKEN.search(full) else [])
    sig = []
    for f in files:
        try:
            st = os.stat(f)
        except OSError:
            continue
        # nanoseconds: a file rewritten within the same second must not look unchanged
        sig.append((os.path.relpath(f, base_dir), st.st_size, st.st_mtime_ns))
    return [os.path.relpath(full, base_dir), sig]


def glob_escape(path: str) -> str:
    return re.sub(r"([\[\]*?])", r"[\1]", path)


def _cacheable(cls: type[Node]) -> bool:
    return bool(cls.outputs) and not any(o.type is Frames for o in cls.outputs)


class Evaluator:
    """Pulls values through a graph, with an in-memory memo and a disk cache."""

    def __init__(self, graph, cache_dir: str | None = None, force: bool = False,
                 frames: str | None = None, memo: dict | None = None,
                 progress: bool | None = True, rewrite: bool | None = None):
        self.graph = graph
        self.cache = DiskCache(cache_dir) if cache_dir else None
        self.force = force                       # recompute, ignoring caches
        self.rewrite = force if rewrite is None else rewrite   # sinks re-write outputs
        self.frame_selection = None
        if frames is not None:
            try:
                self.frame_selection = parse_frame_list(frames)
            except ValueError as e:
                raise NodegraphError(f"--frames {frames!r}: {e}") from None
        self.memo = memo if memo is not None else {}
        self.progress_enabled = progress
        self.stats = RunStats()
        # memoised Frames keep the timer they were wrapped with: share one per memo and
        # point it at whichever evaluator is pulling frames now
        self.timer = self.memo.setdefault("__timer__", _Timer(self.stats))
        self.timer.stats = self.stats
        self._hashes: dict[str, str] = {}
        self._params_hashes: dict[str, str] = {}
        # (cache folder, key) of memoised values known to be on disk, across evaluators
        self._on_disk: set = self.memo.setdefault("__on_disk__", set())
        self._fresh: set[str] = set()   # hashes computed by this evaluator (for force)

    # -- hashing ------------------------------------------------------------------
    def resolved_params(self, node_id: str) -> dict:
        cls = self.graph.node_type(node_id)
        params = self.graph.resolved_params(node_id)
        for p in cls.params:
            v = params.get(p.name)
            if p.kind == "path" and isinstance(v, str) and v:
                params[p.name] = os.path.normpath(
                    os.path.join(self.graph.base_dir, os.path.expanduser(v)))
        return params

    def node_hash(self, node_id: str) -> str:
        h = self._hashes.get(node_id)
        if h is not None:
            return h
        cls = self.graph.node_type(node_id)
        params = self.graph.resolved_params(node_id)
        signature = {}
        for p in cls.params:
            v = params.get(p.name)
            if p.kind == "path" and isinstance(v, str) and v and not cls.is_sink():
                # inputs are identified by their content's stand-ins; outputs by name
                signature[p.name] = _file_signature(self.graph.base_dir, v)
            elif p.kind == "path" and isinstance(v, str) and v:
                signature[p.name] = os.path.relpath(
                    os.path.join(self.graph.base_dir, v), self.graph.base_dir)
            else:
                signature[p.name] = v
        inputs = {port: self.output_hash(src, sport)
                  for port, (src, sport) in self.graph.input_edges(node_id).items()}
        h = hash_values("node", cls.type_name, cls.version, signature, inputs)
        self._hashes[node_id] = h
        self._params_hashes[node_id] = hash_values("params", cls.type_name, cls.version,
                                                   signature)
        return h

    def params_hash(self, node_id: str) -> str:
        """Node type, version and params (input files by their signature), no inputs."""
        self.node_hash(node_id)
        return self._params_hashes[node_id]

    def output_hash(self, node_id: str, port: str) -> str:
        return hash_values(self.node_hash(node_id), port)

    # -- values -------------------------------------------------------------------
    def value(self, node_id: str, port: str):
        return self.outputs(node_id)[port]

    def inputs_of(self, node_id: str) -> dict:
        cls = self.graph.node_type(node_id)
        edges = self.graph.input_edges(node_id)
        out = {}
        for inp in cls.inputs:
            if inp.name in edges:
                src, sport = edges[inp.name]
                out[inp.name] = self.value(src, sport)
            else:
                out[inp.name] = None
        return out

    def context(self, node_id: str) -> Context:
        cls = self.graph.node_type(node_id)
        return Context(self, node_id, cls, self.resolved_params(node_id),
                       self.node_hash(node_id))

    def outputs(self, node_id: str) -> dict:
        h = self.node_hash(node_id)
        st = self.stats.nodes[node_id]
        cls = self.graph.node_type(node_id)
        if h in self.memo and (not self.force or h in self._fresh):
            st.memory_hits += 1
            if _cacheable(cls):
                self._persist(h)
            return self.memo[h]
        if self.cache is not None and _cacheable(cls) and not self.force:
            cached = self.cache.get(h, label=f"node '{node_id}'")
            if cached is not None:
                st.disk_hits += 1
                self.memo[h] = cached
                self._on_disk.add((self.cache.root, h))
                return cached
        inputs = self.inputs_of(node_id)
        ctx = self.context(node_id)
        t0 = time.perf_counter()
        try:
            result = cls().compute(ctx, **inputs)
        except NodegraphError:
            raise
        except MemoryError:
            raise NodegraphError(f"node '{node_id}' ({cls.type_name}): out of memory") from None
        st.seconds += time.perf_counter() - t0
        st.computed += 1
        result = self._check_result(node_id, cls, result, inputs, ctx)
        self.memo[h] = result
        self._fresh.add(h)
        if self.cache is not None and _cacheable(cls):
            self.cache.put(h, result, f"node '{node_id}' ({cls.type_name}) outputs")
            self._on_disk.add((self.cache.root, h))
        return result

    def _persist(self, key: str) -> None:
        """Make sure a memoised value is in this evaluator's disk cache too.

        It may have been computed by an evaluator with another cache or none (an
        unsaved graph evaluated in Python, then run with ``jobs``), and worker
        processes only see the disk cache: without this they would recompute it.
        """
        if self.cache is None or (self.cache.root, key) in self._on_disk:
            return
        if not os.path.exists(self.cache.path(key)):
            self.cache.put(key, self.memo[key])
        self._on_disk.add((self.cache.root, key))

    def _check_result(self, node_id: str, cls: type[Node], result, inputs: dict,
                      ctx: Context) -> dict:
        if not isinstance(result, dict):
            raise TypeError(f"{cls.type_name}.compute must return a dict of outputs")
        for out in cls.outputs:
            if out.name not in result:
                raise TypeError(f"{cls.type_name}.compute did not return output {out.name!r}")
            value = result[out.name]
            if not isinstance(value, out.type):
                raise TypeError(f"{cls.type_name}.compute returned {type(value).__name__} "
                                f"for output {out.name!r}, declared {out.type_name}")
            if isinstance(value, Frames):
                identity = self.output_hash(node_id, out.name)
                if getattr(value, "_owner", identity) != identity:
                    # a node handing on the Frames it was given: give this output its
                    # own object, or re-labelling it would change the upstream's hashes
                    value = result[out.name] = value.derive(value.frame)
                value.identity = identity
                value._owner = identity
                value._compute = self.timer.wrap(node_id, value._compute)
                value._frame_hashes.clear()
                value.frame_key = None
                if cls.has_frame_signature():
                    value.frame_key = _FrameKey(cls(), ctx, inputs, out.name)
        return result

    # -- sinks --------------------------------------------------------------------
    def run_sink(self, node_id: str) -> None:
        cls = self.graph.node_type(node_id)
        inputs = self.inputs_of(node_id)
        ctx = self.context(node_id)
        node = cls()
        if isinstance(node, FrameSink):
            frames = ctx.select_frames(node.frames_to_write(ctx, **inputs))
            bar = Progress(len(frames), node_id, enabled=self.progress_enabled)
            try:
                for n in frames:
                    self._write_frame(node, ctx, node_id, n, inputs)
                    bar.update()
            finally:
                bar.close()
        else:
            t0 = time.perf_counter()
            node.compute(ctx, **inputs)
            self.stats.nodes[node_id].computed += 1
            self.stats.nodes[node_id].seconds += time.perf_counter() - t0

    def frame_tasks_of(self, node_id: str) -> tuple[list[int], list[int]]:
        """Every frame of frame sink ``node_id``, and those ``--frames`` selects
        (:func:`_check_selection` judges an empty selection)."""
        cls = self.graph.node_type(node_id)
        ctx = self.context(node_id)
        every = cls().frames_to_write(ctx, **self.inputs_of(node_id))
        return list(every), ctx.select_frames(every)

    def _write_frame(self, node, ctx, node_id, n, inputs) -> str:
        # timed like a lazy frame, so the sink's own time excludes its inputs' frames
        status = self.timer.wrap(node_id, lambda k: node.write_frame(ctx, k, **inputs))(n)
        (self.stats.skipped if status == "skipped" else self.stats.written).append((node_id, n))
        return status

    def write_frames(self, node_id: str, frames: list[int],
                     done=None) -> list[tuple[int, str]]:
        """Write ``frames`` of frame sink ``node_id`` here; ``done()`` after each.

        An error names the frame it happened in."""
        cls = self.graph.node_type(node_id)
        inputs = self.inputs_of(node_id)
        ctx = self.context(node_id)
        node = cls()
        out = []
        for n in frames:
            try:
                out.append((n, self._write_frame(node, ctx, node_id, n, inputs)))
            except NodegraphError as e:
                msg = str(e)
                if not re.search(rf"\bframe {n}\b", msg):   # "frame 10" is not frame 1
                    msg = f"{msg} (while writing frame {n} of node '{node_id}')"
                raise NodegraphError(msg) from None
            if done is not None:
                done()
        return out


# ------------------------------------------------------------------------ running


def run_graph(graph, frames: str | None = None, outputs: Iterable[str] | None = None,
              force: bool = False, jobs: int | None = 1, scheduler: str | None = None,
              progress: bool | None = True) -> RunStats:
    """Run every sink of ``graph`` (or the named nodes) and return the run's stats.

    The sequence-level analysis runs once, here; the frames of frame sinks are then
    written in this process (``jobs=1``), by ``jobs`` local worker processes, or by a
    Dask cluster (``scheduler="tcp://host:8786"`` or ``"local:N"``), sharing the disk
    cache.  ``jobs=None`` or ``0`` means the machine's core count.
    """
    from . import parallel
    t_start = time.perf_counter()
    for note in graph.validate():
        if note not in getattr(graph, "_warned_notes", ()):
            warnings.warn(note)
    if frames is None:
        frames = graph.attrs.get("frames")
    targets = list(outputs) if outputs else graph.sinks()
    if not targets:
        raise NodegraphError("the graph has no sinks to run; name a node with --output")
    for t in targets:
        graph._known(t)
    cache_dir = graph.effective_cache_dir()
    tmp_cache = None
    if jobs is None or jobs == 0:
        jobs = os.cpu_count() or 1
    if jobs < 0:
        raise NodegraphError(f"--jobs {jobs}: give a number of processes, or 0 for one per core")
    if scheduler is not None:
        parallel.check_scheduler(scheduler)
    distributed_run = scheduler is not None or jobs > 1
    if distributed_run and cache_dir is None:
        tmp_cache = tempfile.TemporaryDirectory(prefix="nodegraph-cache-")
        cache_dir = tmp_cache.name
    ev = Evaluator(graph, cache_dir=cache_dir, force=force, frames=frames,
                   memo=graph._memo, progress=progress)
    # every input file the run reads is on disk, before any work is done
    graph.check_input_files(set().union(*(graph.upstream(t) for t in targets)))
    frame_work: list[tuple[str, list[int]]] = []
    try:
        order = [n for n in graph_topological(graph) if n in set(targets)]
        frame_sinks = [n for n in order if graph.node_type(n).is_sink()
                       and issubclass(graph.node_type(n), FrameSink)]
        # frame sinks' frames first: --frames outside the shot fails before any sink
        # writes anything
        shot = {}
        for node_id in frame_sinks:
            shot[node_id], selected = ev.frame_tasks_of(node_id)
            frame_work.append((node_id, selected))
        _check_selection(ev, shot, frame_work)
        for node_id in order:
            cls = graph.node_type(node_id)
            if not cls.is_sink():
                ev.outputs(node_id)
            elif node_id not in shot:
                ev.run_sink(node_id)
        if frame_work and distributed_run:
            parallel.write_frames_distributed(graph, ev, frame_work, cache_dir=cache_dir,
                                              force=force, jobs=jobs, scheduler=scheduler,
                                              progress=progress)
        elif frame_work:
            # one progress bar over every frame sink's frames, as with workers
            bar = Progress(sum(len(f) for _, f in frame_work), frames_label(frame_work),
                           enabled=progress)
            try:
                for node_id, frame_list in frame_work:
                    ev.write_frames(node_id, frame_list, done=bar.update)
            finally:
                bar.close()
    finally:
        if tmp_cache is not None:
            tmp_cache.cleanup()
    ev.stats.seconds = time.perf_counter() - t_start
    graph.last_stats = ev.stats
    return ev.stats


def _check_selection(ev: Evaluator, shot: dict, frame_work: list) -> None:
    """``--frames`` that selects no frame of any frame sink is a mistake (a farm would
    count the empty task a success): refuse it naming the shot's frames.  A sink whose
    frames are all outside while another's are inside is only warned about."""
    if ev.frame_selection is None or not shot:
        return
    asked = format_frame_list(ev.frame_selection)
    if not any(f for _, f in frame_work) and any(shot.values()):
        ranges = ", ".join(f"node '{k}' writes frames {format_frame_list(v)}"
                           for k, v in shot.items() if v)
        raise NodegraphError(f"--frames {asked} is outside the shot: {ranges}; give "
                             "frames inside it")
    for node_id, frames in frame_work:
        if shot[node_id] and not frames:
            warnings.warn(f"node '{node_id}': none of its frames "
                          f"({format_frame_list(shot[node_id])}) is among --frames "
                          f"{asked}; nothing to write")


def frames_label(frame_work: list) -> str:
    """The progress bar's label: ``100 frames x 2 outputs`` (its count is frames times
    outputs), or each sink's frame count when they differ."""
    counts = [len(f) for _, f in frame_work if f]
    if len(counts) <= 1:
        return f"{sum(counts)} frames"
    if len(set(counts)) == 1:
        return f"{counts[0]} frames x {len(counts)} outputs"
    return "frames (" + ", ".join(f"{k} {len(f)}" for k, f in frame_work if f) + ")"


def graph_topological(graph) -> list[str]:
    import networkx as nx
    return list(nx.lexicographical_topological_sort(graph.nx))
