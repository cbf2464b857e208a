"""The content-addressed result store: one Zarr group per task result.

Layout under ``cache.root`` (a local path or an fsspec URL)::

    results/<task name>/<key>.zarr     published results (arrays + attributes)
    tmp/<key>.<uuid>.zarr              results being written (local backend)
    quarantine/                        result folders found without their completion record
    leases/<key>.lease                 who is computing a key now (:mod:`pipeline.leases`)
    runs/<time>-<id>.json              which keys each finished run used (``gc``'s evidence)
    index/<task name>/<label hash>.json  what was last computed for a task label (dry-run reasons)

Publishing is atomic, so a half-written result is never read:

* local paths: the group is written under ``tmp/``, its files flushed to disk (fsync), then
  its completion record ``COMPLETE`` written and flushed, and the folder renamed into
  ``results/``.  A result counts as present only with its completion record: a folder
  without one (copied by hand, damaged) is moved aside to ``quarantine/`` with a warning
  naming it, and the task is computed again.  A rename onto an existing result fails, and
  the loser of a race deletes its own copy (both were complete and equal by key).
* object stores and other fsspec file systems (no atomic directory rename): the group is
  written under a unique name ``results/<name>/<key>.<uuid>.zarr`` and published by writing
  the one small marker object ``results/<name>/<key>.ref`` naming it, as a single
  *conditional* put (S3's ``If-None-Match: *``, through s3fs's ``mode="create"``): of two
  writers exactly one creates the marker.  The writer then reads the marker back; a writer
  whose copy the marker does not name has lost, deletes its own copy and uses the winner's.
  A reader follows the marker, which is one object written whole, so it never sees a
  half-written reference, and a group without a marker is never read.  (File systems whose
  ``pipe_file(mode="create")`` is check-then-put, such as ``memory://``, still end with one
  marker and every loser's copy deleted, by the read-back.)

Every group carries ``attrs["pipeline"]`` with the artifact's registered type name and format
version (:mod:`pipeline.artifacts`; never its module path, so moving a class orphans
nothing), its JSON fields and ``"complete": true`` written last.
Zarr (zarr-python 3) does the array I/O; the publish protocol is ours (zarr has none).
"""

from __future__ import annotations

import dataclasses
import errno
import json
import logging
import os
import shutil
import time
import uuid
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import zarr

from pipeline.artifacts import Artifact, artifact_type, stored_name

log = logging.getLogger(__name__)

FORMAT_VERSION = 2  # 2: registered type names and the COMPLETE record
COMPLETE = "COMPLETE"
CACHE_ID = "CACHE_ID"


class StoreError(Exception):
    """A stored result is unreadable or incomplete."""


def _is_url(root: str) -> bool:
    return "://" in root and not root.startswith("file://")


def _split_fields(artifact: Artifact):
    if not dataclasses.is_dataclass(artifact) or not isinstance(artifact, Artifact):
        raise TypeError(f"a task must return an Artifact dataclass, got {type(artifact).__name__}")
    arrays, plain = {}, {}
    for f in dataclasses.fields(artifact):
        value = getattr(artifact, f.name)
        if isinstance(value, np.ndarray):
            if value.dtype == object:
                raise TypeError(
                    f"{type(artifact).__name__}.{f.name}: object arrays cannot be stored"
                )
            arrays[f.name] = value
        else:
            plain[f.name] = _plain(value, f"{type(artifact).__name__}.{f.name}")
    return arrays, plain


def _plain(value, where: str):
    if value is None or isinstance(value, (bool, int, float, str)):
        return value
    if isinstance(value, (np.integer, np.floating, np.bool_)):
        return value.item()
    if isinstance(value, (list, tuple)):
        return [_plain(v, where) for v in value]
    if isinstance(value, dict):
        return {str(k): _plain(v, where) for k, v in value.items()}
    raise TypeError(f"{where}: {type(value).__name__} is neither a numpy array nor plain JSON data")


def _fsync_tree(path: Path) -> None:
    """Flush every file under ``path`` and the folders themselves to disk."""
    for dirpath, _dirs, files in os.walk(path):
        for name in files:
            fd = os.open(os.path.join(dirpath, name), os.O_RDONLY)
            try:
                os.fsync(fd)
            finally:
                os.close(fd)
        fd = os.open(dirpath, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


CHUNK_BYTES = 8 * 2**20  # the most bytes of one stored chunk (before compression)


def _chunks(arr: np.ndarray) -> tuple:
    """Chunk shape of a stored array: whole up to :data:`CHUNK_BYTES`, above it split along its
    first axis into equal slabs (an image into bands of rows, a cloud into runs of points).

    zarr's ``chunks="auto"`` cut an 18 MB photo into 32 chunks that overhang its edges (a
    third more bytes before compression) and made writing it 0.65 s (measured on a Sceaux
    photo, 2832 x 2128: 0.2 s in three slabs with zstd level 1, read 0.05 s instead of 0.13 s).
    """
    if arr.ndim == 0:
        return ()
    if arr.size == 0:
        return tuple(max(1, s) for s in arr.shape)
    slabs = -(-arr.nbytes // CHUNK_BYTES)
    rows = max(1, -(-arr.shape[0] // slabs))
    return (rows, *arr.shape[1:])


# zstd at level 1: within a few per cent of the default level's size on photos and depth maps
# (0.68 against 0.65 of the raw bytes), at a third of its time
_COMPRESSORS = (zarr.codecs.ZstdCodec(level=1),)


def _write_group(zstore, artifact: Artifact, info: dict) -> None:
    arrays, plain = _split_fields(artifact)
    group = zarr.open_group(zstore, mode="w")
    for name, arr in arrays.items():
        kwargs = {}
        if arr.dtype.kind == "f":
            kwargs["fill_value"] = np.nan
        group.create_array(name, data=arr, chunks=_chunks(arr), compressors=_COMPRESSORS, **kwargs)
    type_name, type_version = stored_name(artifact)
    meta = {
        "format": FORMAT_VERSION,
        "type": type_name,
        "type_version": type_version,
        "module_hint": type(artifact).__module__,
        "fields": json.dumps(plain, allow_nan=True),
        "arrays": sorted(arrays),
        "info": json.dumps(info, allow_nan=True),
        "complete": True,
    }
    # Written last: a group whose attributes lack "complete" was interrupted.
    group.attrs["pipeline"] = meta


def _read_group(zstore, where: str) -> tuple[Artifact, dict]:
    try:
        group = zarr.open_group(zstore, mode="r")
        meta = group.attrs.get("pipeline")
    except Exception as exc:  # corrupt metadata
        raise StoreError(f"{where}: unreadable result ({exc})") from exc
    if not meta or not meta.get("complete"):
        raise StoreError(f"{where}: incomplete result (no completion record)")
    try:
        cls = artifact_type(meta["type"], meta.get("module_hint", ""))
    except KeyError as exc:
        raise StoreError(f"{where}: {exc.args[0]}") from None
    if int(meta.get("type_version", 1)) != cls.__format_version__:
        raise StoreError(
            f"{where}: stored as {meta['type']} format {meta.get('type_version')}, the code "
            f"reads format {cls.__format_version__}"
        )
    kwargs = json.loads(meta["fields"])
    for name in meta["arrays"]:
        arr = np.asarray(group[name][...])
        if arr.dtype.byteorder in "<>":
            # zarr returns explicit-endian dtypes ('<d'); open3d and others want native ones.
            arr = arr.astype(np.dtype(f"{arr.dtype.kind}{arr.dtype.itemsize}"))
        kwargs[name] = np.ascontiguousarray(arr)
    known = {f.name for f in dataclasses.fields(cls)}
    kwargs = {k: v for k, v in kwargs.items() if k in known}
    return cls(**kwargs), json.loads(meta["info"])


def _tree_bytes(path: Path) -> int:
    if path.is_file() or path.is_symlink():
        return path.lstat().st_size
    return sum((Path(d) / f).lstat().st_size for d, _, files in os.walk(path) for f in files)


class Store:
    """Content-addressed results under ``root`` (local path or fsspec URL)."""

    def __init__(self, root: str | os.PathLike):
        root = str(root)
        self.url = root
        self.is_local = not _is_url(root)
        if self.is_local:
            if root.startswith("file://"):
                root = root[len("file://") :]
            self.root = Path(root).expanduser().resolve()
            self.url = str(self.root)
            if self.root.exists() and not self.root.is_dir():
                raise StoreError(f"cache.root={self.root} is a file, not a folder")
            (self.root / "results").mkdir(parents=True, exist_ok=True)
            (self.root / "tmp").mkdir(parents=True, exist_ok=True)
            self.stat_cache = self.root / "stat-cache"
        else:
            import fsspec

            self.stat_cache = None
            self.protocol = root.split("://", 1)[0]
            # Endpoint and credentials come from the environment (AWS_ENDPOINT_URL,
            # AWS_ACCESS_KEY_ID, ...), so that every worker process finds them the same way.
            try:
                self.fs, self.base = fsspec.core.url_to_fs(root)
            except ImportError as exc:
                raise StoreError(
                    f"cache.root={root}: {exc} (install the s3 extra: pip install -e '.[s3]')"
                ) from exc
            self.base = self.base.rstrip("/")
            self.fs.makedirs(f"{self.base}/results", exist_ok=True)

    def _zarr_remote(self, path: str, read_only: bool):
        """A zarr store on the object store: an async file system of zarr's own (an fs made
        for synchronous calls cannot run in zarr's event loop)."""
        return zarr.storage.FsspecStore.from_url(f"{self.protocol}://{path}", read_only=read_only)

    def _fresh(self, path: str) -> None:
        # Another process may have written it since this file system listed its folder.
        self.fs.invalidate_cache(path)

    # -- identity: does a worker see the same cache? -------------------------------------
    @property
    def cache_id(self) -> str:
        """A random id written once at the cache root (``CACHE_ID``); a worker that reads
        another id, or none, is not looking at this cache."""
        if getattr(self, "_cache_id", None):
            return self._cache_id
        new = uuid.uuid4().hex
        if self.is_local:
            path = self.root / CACHE_ID
            try:
                fd = os.open(path, os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o644)
                with os.fdopen(fd, "w") as f:
                    f.write(new)
            except FileExistsError:
                pass
            for _ in range(50):  # another process may be writing it this instant
                self._cache_id = path.read_text().strip()
                if self._cache_id:
                    break
                time.sleep(0.01)
        else:
            path = f"{self.base}/{CACHE_ID}"
            try:
                self.fs.pipe_file(path, new.encode(), mode="create")
            except (FileExistsError, OSError):
                pass
            self._fresh(path)
            self._cache_id = self.fs.cat_file(path).decode().strip()
        return self._cache_id

    @staticmethod
    def problem_seeing(root: str, cache_id: str) -> str | None:
        """Why this process does not see the cache ``root`` whose id is ``cache_id`` (None
        when it does).  Creates nothing: a worker must not start an empty cache of its own."""
        if _is_url(root):
            import fsspec

            try:
                fs, base = fsspec.core.url_to_fs(root)
                fs.invalidate_cache()
                seen = fs.cat_file(f"{base.rstrip('/')}/{CACHE_ID}").decode().strip()
            except Exception as exc:
                return f"cannot read {root}/{CACHE_ID} ({type(exc).__name__}: {exc})"
        else:
            path = Path(root[len("file://") :] if root.startswith("file://") else root)
            try:
                seen = (path / CACHE_ID).read_text().strip()
            except OSError as exc:
                return f"{path / CACHE_ID}: {exc.strerror or exc}"
        if seen != cache_id:
            return f"{root} here is another cache (its {CACHE_ID} is {seen}, not {cache_id})"
        return None

    # -- paths ---------------------------------------------------------------------------
    @staticmethod
    def _task(key: str) -> str:
        return key.rsplit("-", 1)[0]

    def _local_path(self, key: str) -> Path:
        return self.root / "results" / self._task(key) / f"{key}.zarr"

    def _ref_path(self, key: str) -> str:
        return f"{self.base}/results/{self._task(key)}/{key}.ref"

    def location(self, key: str) -> str:
        """Where a key's result lives (for messages and the report)."""
        if self.is_local:
            return str(self._local_path(key))
        return self._ref_path(key)

    # -- queries -------------------------------------------------------------------------
    def exists(self, key: str, move_aside: bool = True) -> bool:
        """Whether ``key``'s complete result is there.  Locally, a result folder without its
        completion record counts as absent, and with ``move_aside`` (a run that will compute
        it; not a dry run, which changes nothing) is moved to ``quarantine/`` with a warning."""
        if self.is_local:
            path = self._local_path(key)
            if (path / COMPLETE).is_file():
                return True
            if move_aside and path.is_dir():
                self._quarantine(path)
            return False
        ref = self._ref_path(key)
        self._fresh(ref)
        return self.fs.exists(ref)

    def _quarantine(self, path: Path) -> None:
        dest = self.root / "quarantine" / f"{path.name}.{uuid.uuid4().hex[:8]}"
        dest.parent.mkdir(parents=True, exist_ok=True)
        try:
            os.rename(path, dest)
        except FileNotFoundError:
            return  # another process moved or replaced it meanwhile
        log.warning(
            "%s has no completion record (interrupted or damaged): moved to %s, recomputing",
            path,
            dest,
        )

    def read(self, key: str) -> Artifact:
        return self.read_with_info(key)[0]

    def read_with_info(self, key: str) -> tuple[Artifact, dict]:
        if self.is_local:
            path = self._local_path(key)
            if not path.is_dir():
                raise StoreError(f"{path}: no such result")
            if not (path / COMPLETE).is_file():
                raise StoreError(f"{path}: incomplete result (no completion record)")
            return _read_group(zarr.storage.LocalStore(path, read_only=True), str(path))
        ref = self._ref_path(key)
        target = self._ref_target(ref)
        if target is None:
            raise StoreError(f"{ref}: no such result")
        return _read_group(self._zarr_remote(target, read_only=True), target)

    def info(self, key: str) -> dict | None:
        """The ``info`` a complete result was written with (``label``, ``seconds``: what
        computing it took), from its metadata alone (no array is read); None when the result
        is absent or its metadata unreadable."""
        try:
            if self.is_local:
                path = self._local_path(key)
                if not (path / COMPLETE).is_file():
                    return None
                zstore = zarr.storage.LocalStore(path, read_only=True)
            else:
                target = self._ref_target(self._ref_path(key))
                if target is None:
                    return None
                zstore = self._zarr_remote(target, read_only=True)
            meta = zarr.open_group(zstore, mode="r").attrs.get("pipeline") or {}
            return json.loads(meta["info"]) if meta.get("complete") else None
        except Exception:  # noqa: BLE001 - a damaged result is read (and reported) elsewhere
            return None

    def _ref_target(self, ref: str) -> str | None:
        self._fresh(ref)
        try:
            return self.fs.cat_file(ref).decode().strip()
        except FileNotFoundError:
            return None

    # -- writing -------------------------------------------------------------------------
    def write(self, key: str, artifact: Artifact, info: dict | None = None) -> bool:
        """Store ``artifact`` under ``key`` and publish it atomically.

        Returns True when this call published the result, False when another writer
        published the same key first (its result is kept; ours is discarded).
        """
        info = dict(info or {})
        token = uuid.uuid4().hex[:12]
        if self.is_local:
            final = self._local_path(key)
            tmp = self.root / "tmp" / f"{key}.{token}.zarr"
            try:
                _write_group(zarr.storage.LocalStore(tmp), artifact, info)
                _fsync_tree(tmp)
                record = tmp / COMPLETE
                with open(record, "w") as f:
                    f.write(json.dumps({"key": key, "type": stored_name(artifact)[0]}))
                    f.flush()
                    os.fsync(f.fileno())
                final.parent.mkdir(parents=True, exist_ok=True)
                if final.is_dir() and not (final / COMPLETE).is_file():
                    self._quarantine(final)
                try:
                    os.rename(tmp, final)
                except OSError:
                    if (final / COMPLETE).is_file():
                        return False  # lost a race; the published copy is complete
                    raise
                return True
            finally:
                if tmp.exists():
                    shutil.rmtree(tmp, ignore_errors=True)
        target = f"{self.base}/results/{self._task(key)}/{key}.{token}.zarr"
        ref = self._ref_path(key)
        try:
            _write_group(self._zarr_remote(target, read_only=False), artifact, info)
            try:
                self.fs.pipe_file(ref, target.encode(), mode="create")
            except FileExistsError:
                pass  # another writer's marker is there: the read-back below says so
            except OSError as exc:
                # s3fs maps a failed precondition it does not recognise to EINVAL
                if exc.errno != errno.EINVAL or self._ref_target(ref) is None:
                    raise
            won = self._ref_target(ref) == target
        except BaseException:
            self._remove_remote(target)
            raise
        if not won:
            self._remove_remote(target)  # the marker names the winner's copy; drop ours
        return won

    def _remove_remote(self, path: str) -> None:
        try:
            self.fs.rm(path, recursive=True)
        except FileNotFoundError:
            pass
        except OSError as exc:  # left for `python -m pipeline.cache gc`
            log.warning("could not delete %s (%s); gc removes it later", path, exc)

    # -- leases (pipeline/leases.py decides; these are the backend's primitives) ----------
    def _lease_path(self, key: str) -> str:
        if self.is_local:
            return str(self.root / "leases" / f"{key}.lease")
        return f"{self.base}/leases/{key}.lease"

    def try_lease(self, key: str, holder: str):
        """Take the lease on ``key`` for ``holder``, or return None if another holds it.

        Locally the lease is an exclusive ``flock`` on ``leases/<key>.lease``, held through an
        open file: the kernel releases it when the holder's process ends, however it ends, so
        a dead holder never blocks anyone.  On an object store it is the object
        ``leases/<key>.lease``, created by a conditional put and kept fresh by the holder's
        heartbeat (:meth:`renew_lease`); returns an opaque handle for :meth:`release_lease`.
        """
        path = self._lease_path(key)
        body = json.dumps({"holder": holder, "beat": 0, "time": time.time()})
        if self.is_local:
            import fcntl

            Path(path).parent.mkdir(parents=True, exist_ok=True)
            fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o644)
            try:
                fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
            except BlockingIOError:
                os.close(fd)
                return None
            os.ftruncate(fd, 0)
            os.pwrite(fd, body.encode(), 0)
            return fd
        try:
            self.fs.pipe_file(path, body.encode(), mode="create")
        except FileExistsError:
            return None
        except OSError as exc:
            if exc.errno != errno.EINVAL:
                raise
            return None
        info = self.lease_info(key)
        return path if info and info.get("holder") == holder else None

    def lease_info(self, key: str) -> dict | None:
        """The lease's record (``holder``, ``beat``, ``time``), or None when nobody holds it
        (locally: when the lock is free)."""
        path = self._lease_path(key)
        if self.is_local:
            import fcntl

            try:
                fd = os.open(path, os.O_RDONLY)
            except FileNotFoundError:
                return None
            try:
                try:
                    fcntl.flock(fd, fcntl.LOCK_SH | fcntl.LOCK_NB)
                except BlockingIOError:  # held: say by whom
                    try:
                        return json.loads(os.pread(fd, 4096, 0) or b"{}")
                    except json.JSONDecodeError:  # being written this instant
                        return {"holder": "?"}
                fcntl.flock(fd, fcntl.LOCK_UN)
                return None
            finally:
                os.close(fd)
        self._fresh(path)
        try:
            return json.loads(self.fs.cat_file(path))
        except FileNotFoundError:
            return None
        except json.JSONDecodeError:
            return {"holder": "?"}

    def renew_lease(self, key: str, holder: str, beat: int) -> bool:
        """The holder's heartbeat (object stores only): rewrite the lease with a new beat
        count.  False when the lease was taken over meanwhile (it names another holder)."""
        if self.is_local:
            return True
        info = self.lease_info(key)
        if info is None or info.get("holder") != holder:
            return False
        body = json.dumps({"holder": holder, "beat": beat, "time": time.time()})
        self.fs.pipe_file(self._lease_path(key), body.encode())
        return True

    def release_lease(self, key: str, handle, holder: str) -> None:
        if self.is_local:
            import fcntl

            # The file stays (unlinking a flocked file lets a third process lock a new inode
            # while a second still waits on the old one); `gc` removes free lease files.
            try:
                fcntl.flock(handle, fcntl.LOCK_UN)
            finally:
                os.close(handle)
            return
        info = self.lease_info(key)
        if info is not None and info.get("holder") == holder:
            self._remove_remote(self._lease_path(key))

    def break_lease(self, key: str, seen: dict) -> bool:
        """Remove a lease whose holder stopped beating (object stores), provided it still
        says what the caller saw; True if removed."""
        if self.is_local:
            return False  # the kernel frees a dead holder's lock
        info = self.lease_info(key)
        if info != seen:
            return False
        self._remove_remote(self._lease_path(key))
        return True

    # -- what runs used (evidence for gc) -------------------------------------------------
    def record_run(self, name: str, keys: list[str]) -> None:
        """Note that a run (its folder's name) used ``keys`` now; ``gc`` keeps what recent runs
        used.  A failure to write it (a full disk) is a warning: the run's results stand."""
        stamp = time.strftime("%Y%m%dT%H%M%S", time.gmtime())
        entry = json.dumps({"run": name, "time": time.time(), "keys": sorted(set(keys))})
        fname = f"{stamp}-{uuid.uuid4().hex[:8]}.json"
        try:
            if self.is_local:
                p = self.root / "runs" / fname
                p.parent.mkdir(parents=True, exist_ok=True)
                tmp = p.with_suffix(".tmp")
                tmp.write_text(entry)
                os.replace(tmp, p)
            else:
                self.fs.pipe_file(f"{self.base}/runs/{fname}", entry.encode())
        except OSError as exc:
            log.warning("could not record this run's keys in %s/runs (%s)", self.url, exc)

    def runs(self) -> list[dict]:
        """Every recorded run, oldest first (``{"run", "time", "keys"}``)."""
        out = []
        if self.is_local:
            folder = self.root / "runs"
            files = sorted(folder.glob("*.json")) if folder.is_dir() else []
            for f in files:
                try:
                    out.append(json.loads(f.read_text()))
                except (OSError, json.JSONDecodeError):
                    continue
        else:
            folder = f"{self.base}/runs"
            self._fresh(folder)
            try:
                names = sorted(self.fs.ls(folder, detail=False))
            except FileNotFoundError:
                names = []
            for n in names:
                try:
                    out.append(json.loads(self.fs.cat_file(n)))
                except (OSError, json.JSONDecodeError):
                    continue
        return sorted(out, key=lambda r: r.get("time", 0))

    # -- listing, for `python -m pipeline.cache` ----------------------------------------
    def entries(self) -> Iterator[dict]:
        """Every published result: ``{"key", "task", "bytes", "mtime", "path"}``."""
        if self.is_local:
            base = self.root / "results"
            for task_dir in sorted(p for p in base.iterdir() if p.is_dir()):
                for path in sorted(task_dir.glob("*.zarr")):
                    if not (path / COMPLETE).is_file():
                        continue
                    yield {
                        "key": path.name[: -len(".zarr")],
                        "task": task_dir.name,
                        "bytes": _tree_bytes(path),
                        "mtime": (path / COMPLETE).stat().st_mtime,
                        "path": str(path),
                    }
            return
        base = f"{self.base}/results"
        self._fresh(base)
        for task_dir in sorted(self.fs.ls(base, detail=False)):
            self._fresh(task_dir)
            for ref in sorted(p for p in self.fs.ls(task_dir, detail=False) if p.endswith(".ref")):
                target = self._ref_target(ref)
                if target is None:
                    continue
                try:
                    size = sum(self.fs.du(target, total=False).values())
                    mtime = self.fs.modified(ref).timestamp()
                except (OSError, NotImplementedError):
                    size, mtime = 0, 0.0
                yield {
                    "key": ref.rsplit("/", 1)[1][: -len(".ref")],
                    "task": task_dir.rsplit("/", 1)[1],
                    "bytes": size,
                    "mtime": mtime,
                    "path": target,
                }

    def leftovers(self, older_than_s: float = 0.0) -> list[dict]:
        """What no reader will ever use: ``tmp/`` copies of interrupted writes, ``quarantine/``,
        free lease files (local); copies no marker names (object stores).  Copies whose key
        is leased now (being written) and those younger than ``older_than_s`` are left."""
        now = time.time()
        out = []
        if self.is_local:
            for sub in ("tmp", "quarantine"):
                folder = self.root / sub
                if not folder.is_dir():
                    continue
                for path in sorted(folder.iterdir()):
                    key = path.name.rsplit(".", 2)[0]  # tmp/<key>.<token>.zarr
                    if sub == "tmp" and self.lease_info(key) is not None:
                        continue  # its writer is alive and holds the lease
                    age = now - path.lstat().st_mtime
                    if age < older_than_s:
                        continue
                    out.append({"path": str(path), "bytes": _tree_bytes(path), "why": sub})
            folder = self.root / "leases"
            if folder.is_dir():
                for path in sorted(folder.glob("*.lease")):
                    if self.lease_info(path.name[: -len(".lease")]) is None:
                        out.append({"path": str(path), "bytes": 0, "why": "free lease"})
            return out
        base = f"{self.base}/results"
        self._fresh(base)
        for task_dir in sorted(self.fs.ls(base, detail=False)):
            self._fresh(task_dir)
            names = self.fs.ls(task_dir, detail=False)
            named = {self._ref_target(r) for r in names if r.endswith(".ref")}
            for path in sorted(p for p in names if p.endswith(".zarr")):
                if path in named:
                    continue
                key = path.rsplit("/", 1)[1].rsplit(".", 2)[0]
                if self.lease_info(key) is not None:
                    continue
                try:
                    age = now - self.fs.modified(f"{path}/zarr.json").timestamp()
                except (OSError, NotImplementedError):
                    age = float("inf")
                if age < older_than_s:
                    continue
                out.append({"path": path, "bytes": 0, "why": "orphaned copy"})
        return out

    def remove(self, path: str) -> None:
        """Delete one result or leftover (a path from :meth:`entries` / :meth:`leftovers`)."""
        if self.is_local:
            p = Path(path)
            if p.suffix == ".zarr" and p.parent.parent == self.root / "results":
                # unpublish first (rename out of results/), so no reader sees it half-deleted
                aside = self.root / "tmp" / f"{p.name}.deleting.{uuid.uuid4().hex[:8]}"
                os.rename(p, aside)
                p = aside
            if p.is_dir():
                shutil.rmtree(p, ignore_errors=True)
            else:
                p.unlink(missing_ok=True)
            return
        if path.endswith(".zarr"):
            ref = path.rsplit(".", 2)[0] + ".ref"
            if self._ref_target(ref) == path:
                self._remove_remote(ref)  # unpublish first
        self._remove_remote(path)

    # -- index for dry-run reasons -------------------------------------------------------
    def _index_path(self, name: str, label: str) -> str:
        import hashlib

        h = hashlib.sha256(label.encode()).hexdigest()[:16]
        if self.is_local:
            return str(self.root / "index" / name / f"{h}.json")
        return f"{self.base}/index/{name}/{h}.json"

    def record_index(self, name: str, label: str, entry: dict) -> None:
        """Remember what was last computed for a task label (atomic replace)."""
        path = self._index_path(name, label)
        data = json.dumps(entry, sort_keys=True, allow_nan=True)
        if self.is_local:
            p = Path(path)
            p.parent.mkdir(parents=True, exist_ok=True)
            tmp = p.with_suffix(f".{uuid.uuid4().hex[:8]}.tmp")
            tmp.write_text(data)
            os.replace(tmp, p)
        else:
            self.fs.pipe_file(path, data.encode())

    def read_index(self, name: str, label: str) -> dict | None:
        path = self._index_path(name, label)
        try:
            if self.is_local:
                return json.loads(Path(path).read_text())
            return json.loads(self.fs.cat_file(path))
        except (FileNotFoundError, json.JSONDecodeError):
            return None
