"""Leases: a task being computed by one run is not computed again by another run.

Before computing a key, a worker takes its lease in the store (:meth:`Store.try_lease`).  A
worker of another run (another sweep point, another user, another machine) that finds the
lease taken waits for the result instead, and its run records the task as ``waited``.

* Local cache: the lease is an exclusive ``flock`` on ``leases/<key>.lease``; the kernel
  drops it the moment the holder's process ends (finished, crashed or SIGKILLed), so a waiter
  takes over at once from a dead holder.
* Object store: the lease is an object created by a conditional put, which the holder
  rewrites every ``lease_ttl_s / 3`` seconds from a heartbeat thread.  A waiter that sees
  the same beat for ``lease_ttl_s`` seconds *of its own clock* (no clock comparison between
  machines) deems the holder dead, removes the lease and competes to take it.

Leases only save work; they never decide correctness.  Publishing stays atomic with or
without them (:mod:`pipeline.store`): if two workers ever compute one key (a waiter that gave
up after ``lease_wait_s``, a takeover race on an object store), one copy is published, the
other deleted, and both runs read the same result.
"""

from __future__ import annotations

import logging
import os
import socket
import threading
import time
import uuid
from dataclasses import dataclass

log = logging.getLogger("pipeline")

#: Who holds a lease: host, process, and a token unique to this process's life.
HOLDER = f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"


def _holder() -> str:
    # A forked worker process must not claim its parent's identity.
    global HOLDER
    host, pid, _ = HOLDER.rsplit(":", 2)
    if int(pid) != os.getpid():
        HOLDER = f"{socket.gethostname()}:{os.getpid()}:{uuid.uuid4().hex[:8]}"
    return HOLDER


@dataclass
class Lease:
    store: object
    key: str
    handle: object
    holder: str
    beat: int = 0

    def release(self) -> None:
        _keeper.forget(self)
        if self.handle is None:  # computed without a lease (cache.lease_wait_s ran out)
            return
        try:
            self.store.release_lease(self.key, self.handle, self.holder)
        except OSError as exc:  # an object store hiccup: the lease expires by itself
            log.warning("could not release the lease on %s (%s)", self.key, exc)


class _Keeper:
    """One thread per process that renews the object-store leases this process holds."""

    def __init__(self) -> None:
        self._lock = threading.Lock()
        self._held: dict[int, tuple[Lease, float]] = {}
        self._thread: threading.Thread | None = None
        self._wake = threading.Event()  # a new lease may need an earlier beat than planned

    def keep(self, lease: Lease, ttl_s: float) -> None:
        if lease.store.is_local:
            return  # the kernel's lock needs no heartbeat
        with self._lock:
            self._held[id(lease)] = (lease, ttl_s)
            if self._thread is None or not self._thread.is_alive():
                self._thread = threading.Thread(
                    target=self._run, name="pipeline-lease-heartbeat", daemon=True
                )
                self._thread.start()
        self._wake.set()

    def forget(self, lease: Lease) -> None:
        with self._lock:
            self._held.pop(id(lease), None)

    def _run(self) -> None:
        last: dict[int, float] = {}
        while True:
            with self._lock:
                held = list(self._held.items())
            now = time.monotonic()
            # beats of released leases go (an id may be reused by the next lease)
            last = {ident: t for ident, t in last.items() if ident in dict(held)}
            for ident, (lease, ttl_s) in held:
                if now - last.get(ident, now - ttl_s) < ttl_s / 3:
                    continue
                last[ident] = now
                lease.beat += 1
                try:
                    if not lease.store.renew_lease(lease.key, lease.holder, lease.beat):
                        log.warning(
                            "the lease on %s was taken over by another run; computing it "
                            "anyway (one copy will be published)",
                            lease.key,
                        )
                        self.forget(lease)
                except Exception as exc:  # the heartbeat thread must outlive any hiccup
                    log.warning("could not renew the lease on %s (%s)", lease.key, exc)
            self._wake.wait(min(ttl for _, (_, ttl) in held) / 12 if held else 5.0)
            self._wake.clear()


_keeper = _Keeper()


def acquire_or_wait(
    store,
    key: str,
    label: str,
    ttl_s: float = 60.0,
    wait_s: float | None = None,
    poll_s: float = 0.2,
) -> tuple[Lease | None, float]:
    """Take ``key``'s lease, or wait until another run publishes the result.

    Returns ``(lease, seconds waited)``: a held lease (the caller computes, then
    ``lease.release()``), or ``None`` when the result was published meanwhile (the caller
    reads it: status ``waited``).  A lease whose holder died is taken over; after ``wait_s``
    seconds (None: as long as the holder is alive) the caller computes without a lease.
    """
    holder = _holder()
    t0 = time.monotonic()
    told = False
    seen: dict | None = None
    seen_since = t0
    delay = poll_s
    while True:
        handle = store.try_lease(key, holder)
        if handle is not None:
            lease = Lease(store, key, handle, holder)
            if store.exists(key, move_aside=False):  # finished between our checks
                lease.release()
                return None, time.monotonic() - t0
            _keeper.keep(lease, ttl_s)
            if told:
                log.info("took over %s after %.1f s", label, time.monotonic() - t0)
            return lease, time.monotonic() - t0
        if store.exists(key, move_aside=False):
            return None, time.monotonic() - t0
        now = time.monotonic()
        info = store.lease_info(key)
        if info != seen:
            seen, seen_since = info, now
        elif info is not None and now - seen_since > ttl_s and store.break_lease(key, info):
            log.warning(
                "%s: its holder %s has not renewed its lease for %.0f s; taking over",
                label,
                info.get("holder"),
                now - seen_since,
            )
            continue
        if wait_s is not None and now - t0 > wait_s:
            log.warning(
                "%s: still computed by %s after %.0f s (cache.lease_wait_s); computing it here too",
                label,
                (info or {}).get("holder"),
                now - t0,
            )
            return Lease(store, key, None, holder), now - t0
        if not told:
            log.info("waiting for %s: %s computes it", label, (info or {}).get("holder", "?"))
            told = True
        time.sleep(delay)
        delay = min(delay * 1.5, 2.0)
