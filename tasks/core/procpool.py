"""Running a library call that holds Python's GIL in a worker process, so calls run in parallel.

Some compiled calls never release the GIL: pycolmap's SIFT extraction
(``FeatureExtractor.extract``) is one.  Measured here on a 1600 x 1202 photo of Sceaux: one
extraction 2.9 s; two Python threads extracting at once 6.0 s of wall time (one after the
other), two processes 5.5 s on a loaded machine.  Under the engine's threads scheduler the
per-view extraction tasks therefore ran about 1.3 at a time on 2 cores.
:func:`call` sends such a call to a small pool of spawned worker processes (one per core,
started on first use and kept for the life of the process), passing numpy arrays and plain
values both ways; the result is bit-identical to the call made in place.

Where a pool cannot or need not be made (a daemonic process, which may not have children;
``RECON_NO_PROCESS_POOL=1``), or its workers cannot start, the call runs in place.
``concurrent.futures`` does the pooling; the "spawn" start method avoids forking a process
that runs threads.  As with any use of multiprocessing, a script of your own that calls the
tasks directly needs the ``if __name__ == "__main__":`` guard (``python -m pipeline`` has it):
a spawned worker imports the main module.
"""

from __future__ import annotations

import atexit
import logging
import multiprocessing
import os
import threading
from concurrent.futures import ProcessPoolExecutor
from concurrent.futures.process import BrokenProcessPool

_pool: ProcessPoolExecutor | None = None
_pool_pid: int | None = None
_lock = threading.Lock()
_broken = False
log = logging.getLogger(__name__)


def _usable() -> bool:
    if os.environ.get("RECON_NO_PROCESS_POOL") == "1":
        return False
    return not multiprocessing.current_process().daemon


def _get_pool() -> ProcessPoolExecutor:
    global _pool, _pool_pid
    with _lock:
        if _pool is None or _pool_pid != os.getpid():
            _pool = ProcessPoolExecutor(
                max_workers=os.cpu_count() or 1, mp_context=multiprocessing.get_context("spawn")
            )
            _pool_pid = os.getpid()
        return _pool


def call(fn, *args):
    """``fn(*args)`` in a worker process (``fn`` a module-level function, arguments and result
    picklable); in place where no pool can be used."""
    global _broken
    if _broken or not _usable():
        return fn(*args)
    for _attempt in range(2):
        try:
            return _get_pool().submit(fn, *args).result()
        except BrokenProcessPool:  # a worker died (killed, out of memory) or could not start
            _shutdown()
    log.warning(
        "the worker processes for %s stopped twice; running it in this process from now on",
        getattr(fn, "__qualname__", fn),
    )
    _broken = True
    return fn(*args)


def _shutdown() -> None:
    global _pool
    with _lock:
        if _pool is not None and _pool_pid == os.getpid():
            _pool.shutdown(wait=False, cancel_futures=True)
        _pool = None


atexit.register(_shutdown)
