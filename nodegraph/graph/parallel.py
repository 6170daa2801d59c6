"""Frame tasks across processes and machines.

After the sequence-level analysis has run once (and sits in the disk cache), the frames
of each frame sink are independent tasks.  A task carries the graph as its JSON dict,
the graph file's folder, the cache folder and a chunk of frame numbers; the worker
rebuilds the graph, pulls the sink's inputs (sequence-level ones come from the disk
cache, never recomputed) and writes its frames.  Workers keep the rebuilt graph between
tasks, so a chunk after the first costs only its frames.

Backends: a local process pool (``jobs=N``), or Dask distributed
(``scheduler="tcp://host:8786"`` for an existing cluster, whose workers must see the
same paths and cache folder, e.g. on shared storage; ``"local:N"`` starts a
LocalCluster of N single-threaded worker processes).

Tasks and their results travel as Python pickles: the process pool's and Dask's own
transport, between processes and machines the user runs, a trusted channel like the
cluster itself.  Nothing read from the shared cache folder is ever unpickled (see
:mod:`.cachecodec`).
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing as mp
import os
import warnings

from ..errors import NodegraphError
from .evaluate import Progress
from .framelist import format_frame_list

#: environment variables that size the thread pools of the libraries under us
THREAD_VARS = ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS",
               "NUMEXPR_NUM_THREADS", "VECLIB_MAXIMUM_THREADS", "OPENCV_NUM_THREADS",
               "NODEGRAPH_THREADS")


def threads_per_worker(jobs: int) -> int:
    """Library threads per worker so that jobs x threads matches the cores."""
    return max(1, (os.cpu_count() or 1) // max(1, jobs))


def thread_env(n: int) -> dict[str, str]:
    return {k: str(n) for k in THREAD_VARS}


def configure_threads(n: int | None = None) -> None:
    """Size OpenImageIO's, OpenEXR's and OpenCV's pools in this process.

    BLAS reads its environment variables at import, so those are set before a worker
    starts (see :func:`thread_env`); these libraries can be set at any time.
    """
    if n is None:
        n = int(os.environ.get("NODEGRAPH_THREADS", "0") or 0)
        if n <= 0:
            return
    try:
        import OpenImageIO as oiio
        oiio.attribute("threads", int(n))
        oiio.attribute("exr_threads", int(n))
    except Exception:  # pragma: no cover - optional library missing
        pass
    try:
        import OpenEXR
        if hasattr(OpenEXR, "set_global_thread_count"):
            OpenEXR.set_global_thread_count(int(n))
    except Exception:  # pragma: no cover
        pass
    try:
        import cv2
        cv2.setNumThreads(int(n))
    except Exception:  # pragma: no cover
        pass


_WORKER_GRAPHS: dict = {}


def render_frames_task(graph_data: dict, graph_path: str | None, cache_dir: str,
                       force: bool, sink_id: str, frames: list[int],
                       base_dir: str | None = None):
    """Write ``frames`` of ``sink_id``; runs in a worker.  Returns (statuses, stats).

    ``base_dir`` is the parent's folder for relative paths of a graph with no file
    (a worker's own working folder may be anything)."""
    from ..graph.graph import Graph
    from .evaluate import Evaluator
    from .types import hash_values
    configure_threads()
    key = (hash_values(graph_data), graph_path, base_dir, cache_dir, force)
    state = _WORKER_GRAPHS.get(key)
    if state is None:
        _WORKER_GRAPHS.clear()  # one graph at a time per worker keeps memory bounded
        from .graph import registry
        registry()   # node families, by entry point: ours and every installed plugin's
        g = Graph.from_dict(graph_data, path=graph_path, cache_dir=cache_dir,
                            base_dir=base_dir)
        state = _WORKER_GRAPHS[key] = (g, {})
    g, memo = state
    # force has already recomputed the analysis in the parent: re-use its cache here,
    # but still re-write the frames
    ev = Evaluator(g, cache_dir=cache_dir, force=False, memo=memo, progress=False,
                   rewrite=force)
    # a worker's warnings (a held frame...) go back to the parent, which prints them
    # as its own: a worker's stderr is not the user's terminal on a cluster
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        statuses = ev.write_frames(sink_id, frames)
    ev.stats.warnings = [str(w.message) for w in caught]
    return statuses, ev.stats


def _dask_task(*args):
    """:func:`render_frames_task` for Dask: a user error comes back as a value, so
    that Dask's ``retries`` (meant for flaky workers) do not repeat it."""
    try:
        return render_frames_task(*args)
    except NodegraphError as e:
        return e


def _chunks(frames: list[int], workers: int) -> list[list[int]]:
    """Runs of consecutive frames, about two per worker (at most 24 frames each).

    Neighbouring output frames read the same source frames (and a re-texturer keeps
    them), so a worker that renders a run reads each source frame once; a few
    chunks per worker still balance the load and bound the work a kill loses.
    """
    if not frames:
        return []
    size = max(1, min(24, -(-len(frames) // (workers * 2))))
    return [frames[i:i + size] for i in range(0, len(frames), size)]


def write_frames_distributed(graph, ev, frame_work, cache_dir: str, force: bool,
                             jobs: int, scheduler: str | None, progress) -> None:
    total = sum(len(f) for _, f in frame_work)
    if total == 0:
        return
    if total == 1 and not scheduler:
        # one frame: starting workers would cost more than it saves
        for sink_id, frames in frame_work:
            if frames:
                ev.write_frames(sink_id, frames)
        return
    data = graph.to_dict()
    from .evaluate import frames_label
    bar = Progress(total, frames_label(frame_work), enabled=progress)
    try:
        if scheduler:
            _run_dask(data, graph.path, cache_dir, force, frame_work, scheduler, bar, ev,
                      graph.base_dir)
        else:
            _run_pool(data, graph.path, cache_dir, force, frame_work, jobs, bar, ev,
                      graph.base_dir)
    finally:
        bar.close()


def _collect(ev, bar, result) -> None:
    statuses, stats = result
    for message in stats.warnings:
        warnings.warn(message)
    ev.stats.merge(stats)
    bar.update(len(statuses))


def _run_pool(data, path, cache_dir, force, frame_work, jobs, bar, ev, base_dir) -> None:
    import sys
    tasks = [(sink_id, chunk) for sink_id, frames in frame_work
             for chunk in _chunks(frames, jobs)]
    # never more processes than tasks: --jobs 64 for 3 frames starts 3 (each
    # spawned worker costs an interpreter and the node imports)
    jobs = max(1, min(jobs, len(tasks)))
    env = thread_env(threads_per_worker(jobs))
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)   # spawned workers inherit it before importing numpy
    # A spawned worker re-runs the parent's main script by path; a main that is not a
    # file (python - < script, an embedded interpreter) would crash every worker.
    main = sys.modules.get("__main__")
    main_file = getattr(main, "__file__", None)
    hide_main = main_file is not None and not os.path.isfile(main_file)
    if hide_main:
        del main.__file__
    try:
        ctx = mp.get_context("spawn")
        with cf.ProcessPoolExecutor(max_workers=jobs, mp_context=ctx) as pool:
            futures = {}
            for sink_id, chunk in tasks:
                fut = pool.submit(render_frames_task, data, path, cache_dir, force,
                                  sink_id, chunk, base_dir)
                futures[fut] = (sink_id, chunk)
            try:
                for fut in cf.as_completed(futures):
                    sink_id, chunk = futures[fut]
                    try:
                        _collect(ev, bar, fut.result())
                    except cf.process.BrokenProcessPool:
                        raise NodegraphError(
                            f"a worker process died while writing frames "
                            f"{format_frame_list(chunk)} of node '{sink_id}' "
                            "(out of memory?)") from None
                    except NodegraphError:
                        raise
                    except Exception as e:   # a bug: keep its traceback, name the frames
                        e.add_note(f"while writing frames {format_frame_list(chunk)} "
                                   f"of node '{sink_id}' in a worker process")
                        raise
            except BaseException:
                for f in futures:
                    f.cancel()
                raise
    finally:
        if hide_main:
            main.__file__ = main_file
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v


def local_workers(scheduler: str) -> int | None:
    """N of ``local:N`` (the core count for ``local``), None for a scheduler address."""
    if scheduler != "local" and not scheduler.startswith("local:"):
        return None
    _, _, n = scheduler.partition(":")
    try:
        n_workers = int(n) if n else (os.cpu_count() or 1)
    except ValueError:
        n_workers = 0
    if n_workers < 1:
        raise NodegraphError(f"--scheduler {scheduler}: write local:N with N at least 1, "
                             "or tcp://HOST:PORT")
    return n_workers


def check_scheduler(scheduler: str) -> None:
    """Refuse a malformed ``--scheduler`` before any work is done."""
    if local_workers(scheduler) is not None:
        return
    try:
        from distributed.comm.addressing import get_address_host_port
        get_address_host_port(scheduler)
    except ImportError:  # pragma: no cover - it is a dependency
        raise NodegraphError("--scheduler needs dask[distributed] installed") from None
    except ValueError as e:
        raise NodegraphError(f"--scheduler {scheduler}: {e}; write tcp://HOST:PORT "
                             "or local:N") from None


def _run_dask(data, path, cache_dir, force, frame_work, scheduler, bar, ev,
              base_dir) -> None:
    try:
        import dask
        from distributed import Client, LocalCluster, as_completed
        from distributed.scheduler import KilledWorker
    except ImportError:  # pragma: no cover - it is a dependency
        raise NodegraphError("--scheduler needs dask[distributed] installed") from None
    cluster = None
    n_workers = local_workers(scheduler)
    if n_workers is not None:
        env = thread_env(threads_per_worker(n_workers))
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            cluster = LocalCluster(n_workers=n_workers, threads_per_worker=1,
                                   processes=True, dashboard_address=None, env=env)
        address = cluster
    else:
        address = scheduler
    try:
        try:
            # the connect timeout is Dask's distributed.comm.timeouts.connect
            client = Client(address)
        except (OSError, TimeoutError, ValueError) as e:
            raise NodegraphError(f"--scheduler {scheduler}: cannot reach the Dask "
                                 f"scheduler ({e})") from None
        # a task whose worker process dies is rescheduled this many times by Dask
        allowed_failures = dask.config.get("distributed.scheduler.allowed-failures")
        try:
            if n_workers is not None:
                # tasks submitted before every worker has registered all land on the
                # first one, and work stealing moves whole chunks back only slowly
                try:
                    client.wait_for_workers(n_workers, timeout=60)
                except TimeoutError:
                    raise NodegraphError(
                        f"--scheduler {scheduler}: only "
                        f"{len(client.scheduler_info().get('workers', {}))} of "
                        f"{n_workers} local workers started within 60 s") from None
            workers = len(client.scheduler_info().get("workers", {}))
            if not workers:
                warnings.warn(f"--scheduler {scheduler}: the cluster has no workers yet; "
                              "the frames wait until some join")
            workers = max(1, workers)
            futures = {}
            for sink_id, frames in frame_work:
                for chunk in _chunks(frames, workers):
                    fut = client.submit(_dask_task, data, path, cache_dir, force,
                                        sink_id, chunk, base_dir, pure=False, retries=2)
                    futures[fut] = (sink_id, chunk)
            for fut in as_completed(list(futures)):
                sink_id, chunk = futures[fut]
                where = f"frames {format_frame_list(chunk)} of node '{sink_id}'"
                try:
                    result = fut.result()
                except KilledWorker:
                    raise NodegraphError(
                        f"{where}: every worker that ran them died (retried on "
                        f"{allowed_failures + 1} workers); out of memory?") from None
                except Exception as e:
                    e.add_note(f"while writing {where} on the cluster")
                    raise
                if isinstance(result, NodegraphError):
                    raise result
                _collect(ev, bar, result)
        finally:
            client.close()
    finally:
        if cluster is not None:
            cluster.close()
