"""Running a planned graph with Dask, through the cache.

The Dask graph has one task per node and its Dask key *is* the node's cache key, so
identical sub-graphs collapse into one task.  Results travel through the store, not through
Dask's memory: a task returns a small record, and its successors read what they need from
the store.  That way the same graph runs on threads, processes or a ``dask.distributed``
cluster whose workers share the cache root.

Progress: when stderr or stdout is a terminal, a live line (tqdm) shows the tasks done of the
total, the task running now (with its latest progress message) and an estimate of the time
left; the engine's per-task log lines (``computing``, ``cache hit``, ``done``, ``[k/n tasks]``,
progress messages) then go only to the log file, every other log line is printed above the
live line.  When neither is a terminal (a pipe, a file, CI) the log lines are as they always
were and there is no live line.
"""

from __future__ import annotations

import importlib
import inspect
import logging
import os
import shutil
import sys
import threading
import time
import traceback
from dataclasses import dataclass

from pipeline.artifacts import InputError
from pipeline.env import apply_task_environment
from pipeline.graph import GraphBuilder, Node
from pipeline.leases import acquire_or_wait
from pipeline.store import Store
from pipeline.taskdef import Params

log = logging.getLogger("pipeline")


class TaskFailed(Exception):
    """A task raised; carries what a person needs to fix it (picklable for distributed)."""

    def __init__(
        self, label: str, key: str, describes: str, problem: str, user_error: bool, tb: str
    ):
        super().__init__(label, key, describes, problem, user_error, tb)
        self.label, self.key, self.describes = label, key, describes
        self.problem, self.user_error, self.tb = problem, user_error, tb

    def __str__(self) -> str:
        return self.paragraph()

    def paragraph(self) -> str:
        where = f" Input: {self.describes}." if self.describes else ""
        advice = (
            "Fix the input and run the same command again"
            if self.user_error
            else "This looks like a bug or an unsupported input; the traceback is in error.log"
        )
        return (
            f"Task {self.label} ({self.key}) failed.{where} Problem: {self.problem} "
            f"Results already in the cache are kept. {advice}."
        )


@dataclass(frozen=True)
class TaskSpec:
    """What a worker needs to run one node (picklable; no Node graph inside)."""

    key: str
    name: str
    label: str
    fn: object
    version: str
    params: dict
    inputs: dict  # name -> key | [keys]
    files: dict  # name -> path
    describes: str
    store_url: str
    index_entry: dict
    library_threads: int | None = 1  # cluster.library_threads
    lease_ttl_s: float = 60.0  # cache.lease_ttl_s
    lease_wait_s: float | None = None  # cache.lease_wait_s
    keep_going: bool = False  # keep_going: a failure becomes a record, not an exception
    cache_id: str = ""  # the cache root's CACHE_ID, as the planning process saw it


_stores: dict[str, Store] = {}
_stores_lock = threading.Lock()


def _store(url: str, cache_id: str = "") -> Store:
    """The process's Store for ``url``; on first use, checks that this process (a worker on
    another machine, perhaps) sees the same cache as the run's planner."""
    with _stores_lock:
        if url not in _stores:
            if cache_id:
                problem = Store.problem_seeing(url, cache_id)
                if problem:
                    raise CacheNotVisible(url, problem)
            _stores[url] = Store(url)
        return _stores[url]


class CacheNotVisible(Exception):
    """A worker does not see the run's cache root (picklable)."""

    def __init__(self, url: str, problem: str):
        super().__init__(url, problem)
        self.url, self.problem = url, problem

    def __str__(self) -> str:
        import socket

        return (
            f"this worker ({socket.gethostname()}, process {os.getpid()}) does not see the "
            f"cache root {self.url}: {self.problem}. Every worker must see the same cache: a "
            "folder on a file system all of them mount at that path, or an object store "
            "(cache.root=s3://bucket/prefix)."
        )


def _ensure_logging() -> None:
    # Worker processes (multiprocessing, distributed) start without handlers.
    if not logging.getLogger().handlers:
        logging.basicConfig(level=logging.INFO, format="[%(asctime)s][%(name)s] %(message)s")


def _import_task_package(fn) -> None:
    """Import the top package of a task's module, so that its environment hooks and artifact
    types are registered in this process (a worker may have unpickled only one module)."""
    module = getattr(fn, "__module__", "") or ""
    if module and module != "__main__":
        importlib.import_module(module.partition(".")[0])


# Marks the engine's per-task log records: in a terminal the live line shows them instead.
_TASK_EVENT = {"task_event": True}


def _progress_fn(label: str):
    last = [0.0]

    def progress(message: str) -> None:
        bar = _live
        if bar is not None:
            bar.note(label, message)
        now = time.monotonic()
        if now - last[0] >= 1.0:
            last[0] = now
            log.info("  %s: %s", label, message, extra=_TASK_EVENT)

    return progress


# ------------------------------------------------------------------------------------------
# The live progress line in a terminal
# ------------------------------------------------------------------------------------------


def _terminal() -> object | None:
    """The stream the live line goes to: stderr, else stdout, when it is a terminal; or None."""
    for stream in (sys.stderr, sys.stdout):
        try:
            if stream is not None and stream.isatty():
                return stream
        except (AttributeError, ValueError):  # replaced or closed streams
            continue
    return None


class _AboveTheLine(logging.Handler):
    """Writes what a console handler would, above the live line (``tqdm.write``), and leaves
    out the engine's per-task records, which the live line shows."""

    def __init__(self, inner: logging.StreamHandler):
        super().__init__(inner.level)
        self.inner = inner
        self.setFormatter(inner.formatter)
        for f in inner.filters:
            self.addFilter(f)

    def emit(self, record: logging.LogRecord) -> None:
        if getattr(record, "task_event", False):
            return
        try:
            from tqdm import tqdm

            tqdm.write(self.format(record), file=self.inner.stream)
        except Exception:
            self.handleError(record)


class LiveLine:
    """``k/n tasks``, the running task and the time left, on one line of a terminal (tqdm).

    ``start(label)`` / ``end(label, status)`` come from the scheduler's callbacks,
    ``note(label, message)`` from a task's progress function (any thread).  While it is open,
    the root logger's console handlers on a terminal are replaced by :class:`_AboveTheLine`.
    """

    FORMAT = (
        "{percentage:3.0f}% {bar:20} {n_fmt}/{total_fmt} tasks · {elapsed} elapsed, "
        "ETA {remaining}{postfix}"
    )

    def __init__(self, total: int, stream):
        from tqdm import tqdm

        self.stream = stream
        self.lock = threading.Lock()
        self.running: dict[str, str] = {}  # label -> latest progress message, oldest first
        self.counts = {"computed": 0, "cached": 0}
        self.swapped: list[tuple[logging.Handler, logging.Handler]] = []
        root = logging.getLogger()
        for h in list(root.handlers):
            if type(h) is logging.StreamHandler and getattr(h, "stream", None) is not None:
                try:
                    tty = h.stream.isatty()
                except (AttributeError, ValueError):
                    tty = False
                if tty:
                    new = _AboveTheLine(h)
                    root.removeHandler(h)
                    root.addHandler(new)
                    self.swapped.append((h, new))
        self.bar = tqdm(
            total=total,
            file=stream,
            bar_format=self.FORMAT,
            dynamic_ncols=True,
            leave=False,
            smoothing=0.05,
            mininterval=0.2,
        )

    def _postfix(self) -> None:
        with self.lock:
            running = list(self.running.items())
        if not running:
            text = ""
        else:
            label, message = running[0]
            text = f"running {label}" + (f": {message}" if message else "")
            if len(running) > 1:
                text += f" (+{len(running) - 1} more)"
        room = shutil.get_terminal_size((100, 24)).columns - 80
        if len(text) > room:
            text = text[: max(0, room - 1)] + "…" if room > 10 else ""
        self.bar.set_postfix_str(text, refresh=False)

    def start(self, label: str) -> None:
        with self.lock:
            self.running.setdefault(label, "")
        self._postfix()
        self.bar.refresh()

    def note(self, label: str, message: str) -> None:
        with self.lock:
            if label not in self.running:
                return
            self.running[label] = str(message)
        self._postfix()
        self.bar.update(0)  # redraws at most every mininterval

    def end(self, label: str, status: str | None) -> None:
        with self.lock:
            self.running.pop(label, None)
            if status in self.counts:
                self.counts[status] += 1
        self._postfix()
        self.bar.update(1)

    def close(self) -> None:
        self.bar.refresh()  # the last count drawn, even within mininterval of the previous
        self.bar.close()
        root = logging.getLogger()
        for old, new in self.swapped:
            root.removeHandler(new)
            root.addHandler(old)
        self.swapped = []


_live: LiveLine | None = None  # the open live line of this process, for progress functions


def _open_live_line(total: int) -> LiveLine | None:
    """A live line for ``total`` tasks when the output is a terminal, else None."""
    global _live
    stream = _terminal()
    if stream is None or _live is not None:  # none, or one already open (nested run_graph)
        return None
    _live = LiveLine(total, stream)
    return _live


def _close_live_line(line: LiveLine | None) -> None:
    global _live
    if line is not None:
        line.close()
        if _live is line:
            _live = None


def execute(spec: TaskSpec, *upstream_records) -> dict:
    """Run one task unless its result is in the store; return its record.

    Records: ``{"key", "status", "seconds"}`` with status ``computed``, ``cached`` or
    ``waited`` (another run computed it while this one waited on its lease); computed and
    cached ones also ``compute_seconds``, what computing the result took (for a cached one,
    in the run that computed it; None when its record has none).  With
    ``keep_going`` a failure is returned as status ``failed`` with the :class:`TaskFailed`
    under ``"failure"``, and a task whose inputs failed returns ``not run`` without running.
    """
    if not spec.keep_going:
        return _execute(spec)
    if any(r.get("status") in ("failed", "not run") for r in upstream_records if r):
        return {"key": spec.key, "status": "not run", "seconds": 0.0}
    try:
        return _execute(spec)
    except TaskFailed as exc:
        log.error("%s (keep_going: the tasks that do not need it go on)", exc.paragraph())
        return {"key": spec.key, "status": "failed", "seconds": 0.0, "failure": exc}


def _execute(spec: TaskSpec) -> dict:
    _ensure_logging()
    try:
        store = _store(spec.store_url, spec.cache_id)
    except CacheNotVisible as exc:
        raise TaskFailed(spec.label, spec.key, spec.describes, str(exc), True, "") from None
    if store.exists(spec.key):
        log.info("cache hit %s", spec.key, extra=_TASK_EVENT)
        return {"key": spec.key, "status": "cached", "seconds": 0.0,
                "compute_seconds": stored_compute_seconds(store, spec.key)}  # fmt: skip
    try:
        lease, waited = acquire_or_wait(
            store, spec.key, spec.label, spec.lease_ttl_s, spec.lease_wait_s
        )
    except OSError as exc:
        raise TaskFailed(
            spec.label,
            spec.key,
            spec.describes,
            f"cannot take the lease on this task in the cache ({type(exc).__name__}: {exc}; "
            f"cache: {store.url})",
            True,
            traceback.format_exc(),
        ) from None
    if lease is None:
        log.info("%s was computed by another run while this one waited %.1f s", spec.label, waited)
        return {"key": spec.key, "status": "waited", "seconds": waited}
    try:
        return _compute(spec, store)
    finally:
        lease.release()


def stored_compute_seconds(store: Store, key: str) -> float | None:
    """The seconds computing ``key``'s stored result took (whichever run computed it)."""
    info = store.info(key) or {}
    return float(info["seconds"]) if "seconds" in info else None


def _compute(spec: TaskSpec, store: Store) -> dict:
    log.info("computing %s", spec.key, extra=_TASK_EVENT)
    _import_task_package(spec.fn)
    apply_task_environment(spec.library_threads)
    t0 = time.perf_counter()
    try:
        kwargs = {}
        for name, ref in spec.inputs.items():
            kwargs[name] = (
                [store.read(k) for k in ref] if isinstance(ref, list) else store.read(ref)
            )
        kwargs.update(spec.files)
        fn = spec.fn
        try:
            accepts_progress = "progress" in inspect.signature(fn).parameters
        except (TypeError, ValueError):
            accepts_progress = False
        if accepts_progress:
            kwargs["progress"] = _progress_fn(spec.label)
        artifact = fn(Params(spec.params, spec.label), **kwargs)
        seconds = time.perf_counter() - t0
        published = store.write(spec.key, artifact, {"label": spec.label, "seconds": seconds})
    except TaskFailed:
        raise
    except OSError as exc:
        where = getattr(exc, "filename", None) or store.url
        raise TaskFailed(
            spec.label,
            spec.key,
            spec.describes,
            f"{type(exc).__name__}: {exc.strerror or exc} ({where}; cache: {store.url})",
            True,
            traceback.format_exc(),
        ) from None
    except Exception as exc:
        problem = str(exc) or type(exc).__name__
        if not isinstance(exc, InputError):
            problem = f"{type(exc).__name__}: {problem}"
        raise TaskFailed(
            spec.label,
            spec.key,
            spec.describes,
            problem,
            isinstance(exc, InputError),
            traceback.format_exc(),
        ) from None
    try:
        store.record_index(spec.name, spec.label, spec.index_entry)
    except OSError as exc:  # the result is published; only dry-run explanations suffer
        log.warning("could not record %s in the cache index (%s)", spec.label, exc)
    if not published:
        log.info("%s was published by another run meanwhile; using that copy", spec.label)
        return {"key": spec.key, "status": "cached", "seconds": 0.0}
    log.info("done %s in %.2f s", spec.label, seconds, extra=_TASK_EVENT)
    return {"key": spec.key, "status": "computed", "seconds": seconds, "compute_seconds": seconds}


def index_entry(node: Node, g: GraphBuilder) -> dict:
    return {
        "key": node.key,
        "version": node.version,
        "params": node.params,
        "inputs": node.input_keys(),
        "input_labels": {u.key: u.label for u in node.upstream()},
        "files": g.file_hashes(node),
        "file_paths": node.files,
    }


def specs(
    g: GraphBuilder,
    store: Store,
    nodes: list[Node],
    library_threads: int | None = 1,
    cache: dict | None = None,
    keep_going: bool = False,
) -> dict[str, TaskSpec]:
    cache = cache or {}
    ttl = cache.get("lease_ttl_s")
    out = {}
    for node in nodes:
        key = node.key
        out[key] = TaskSpec(
            key=key,
            name=node.name,
            label=node.label,
            fn=node.fn,
            version=node.version,
            params=node.params,
            inputs=node.input_keys(),
            files=node.files,
            describes=node.describes,
            store_url=store.url,
            index_entry=index_entry(node, g),
            library_threads=library_threads,
            lease_ttl_s=60.0 if ttl is None else float(ttl),
            lease_wait_s=cache.get("lease_wait_s"),
            keep_going=keep_going,
            cache_id=store.cache_id,
        )
    return out


def dask_graph(
    g: GraphBuilder,
    store: Store,
    nodes: list[Node] | None = None,
    library_threads: int | None = 1,
    cache: dict | None = None,
    keep_going: bool = False,
) -> dict:
    nodes = list(g.nodes.values()) if nodes is None else nodes
    sp = specs(g, store, nodes, library_threads, cache, keep_going)
    return {node.key: (execute, sp[node.key], *[u.key for u in node.upstream()]) for node in nodes}


def run_graph(
    g: GraphBuilder,
    store: Store,
    cluster: dict,
    nodes: list[Node] | None = None,
    cache: dict | None = None,
    keep_going: bool = False,
) -> dict[str, dict]:
    """Execute ``nodes`` (default: all, in a closed sub-graph); return records by key.

    Raises TaskFailed on the first failure; with ``keep_going`` runs every task whose inputs
    succeeded and returns the failures as records (status ``failed``, see :func:`execute`).
    ``cache`` is the config's cache section (lease settings).
    """
    dsk = dask_graph(g, store, nodes, cluster.get("library_threads", 1), cache, keep_going)
    keys = list(dsk)
    total = len(keys)
    if not keys:
        return {}
    kind = cluster.get("kind", "threads")
    if kind not in ("threads", "processes", "sync", "distributed"):
        raise ValueError(f"cluster.kind={kind!r}: expected threads, processes, sync or distributed")
    records: dict[str, dict] = {}
    line = _open_live_line(total)
    try:
        if kind == "distributed":
            return _run_distributed(dsk, keys, cluster, line)
        from dask.callbacks import Callback

        done = [0]

        class _Progress(Callback):
            def _pretask(self, key, dsk_, state):
                if line is not None and key in g.nodes:
                    line.start(g.nodes[key].label)

            def _posttask(self, key, result, dsk_, state, worker_id):
                done[0] += 1
                status = (result or {}).get("status")
                if line is not None:
                    line.end(g.nodes[key].label, status)
                if status in ("computed", "waited", "failed"):
                    log.info(
                        "[%d/%d tasks] %s %s",
                        done[0],
                        total,
                        g.nodes[key].label,
                        status,
                        extra=_TASK_EVENT,
                    )

        workers = cluster.get("workers")
        with _Progress():
            if kind == "threads":
                import dask.threaded

                results = dask.threaded.get(dsk, keys, num_workers=workers)
            elif kind == "processes":
                import dask.multiprocessing

                results = dask.multiprocessing.get(dsk, keys, num_workers=workers)
            else:
                import dask.local

                results = dask.local.get_sync(dsk, keys)
        records = dict(zip(keys, results))
    finally:
        _close_live_line(line)
    return records


def _run_distributed(
    dsk: dict, keys: list, cluster: dict, line: LiveLine | None = None
) -> dict[str, dict]:
    from distributed import Client, LocalCluster, as_completed

    address = cluster.get("address")
    local = None
    if address:
        client = Client(address)
    else:
        local = LocalCluster(
            n_workers=cluster.get("workers") or 2,
            threads_per_worker=cluster.get("threads_per_worker") or 1,
            processes=True,
            dashboard_address=None,
        )
        client = Client(local)
    try:
        futures = client.get(dsk, keys, sync=False)
        by_future = dict(zip(futures, keys))
        records = {}
        for fut in as_completed(futures):
            key = by_future[fut]
            records[key] = fut.result()  # re-raises TaskFailed
            if line is not None:  # the workers run the tasks: only ends are seen here
                line.end(dsk[key][1].label, (records[key] or {}).get("status"))
        return records
    finally:
        client.close()
        if local is not None:
            local.close()
