"""The content-addressed result store: one Zarr group per task result.

Layout under ``cache.root`` (a local path or an fsspec URL)::

    results/<task name>/<key>.zarr     published results (arrays + attributes)
    tmp/<key>.<uuid>.zarr              results being written (local backend)
    index/<task name>/<label hash>.json  what was last computed for a task label (dry-run reasons)

Publishing is atomic, so a half-written result is never read:

* local paths: the group is written under ``tmp/``, its files flushed to disk (fsync), then
  its completion record ``COMPLETE`` written and flushed, and the folder renamed into
  ``results/``.  A result counts as present only with its completion record: a folder
  without one (copied by hand, damaged) is moved aside to ``quarantine/`` with a warning
  naming it, and the task is computed again.  A rename onto an existing result fails, and
  the loser of a race deletes its own copy (both were complete and equal by key).
* other fsspec file systems (no atomic directory rename): the group is written under a unique
  name ``results/<name>/<key>.<uuid>.zarr`` and published by writing the one small marker
  file ``results/<name>/<key>.ref`` naming it, as a single put.  A reader follows the marker;
  a group without a marker is never read.

Every group carries ``attrs["pipeline"]`` with the artifact's registered type name and format
version (:mod:`pipeline.artifacts`; never its module path, so moving a class orphans
nothing), its JSON fields and ``"complete": true`` written last.
Zarr (zarr-python 3) does the array I/O; the publish protocol is ours (zarr has none).
"""

from __future__ import annotations

import dataclasses
import json
import logging
import os
import shutil
import uuid
from pathlib import Path

import numpy as np
import zarr

from pipeline.artifacts import Artifact, artifact_type, stored_name

log = logging.getLogger(__name__)

FORMAT_VERSION = 2  # 2: registered type names and the COMPLETE record
COMPLETE = "COMPLETE"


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


def _chunks(arr: np.ndarray):
    # Images and depth maps: whole planes up to ~8 MB per chunk; zero-size arrays: one chunk.
    if arr.size == 0:
        return tuple(max(1, s) for s in arr.shape) if arr.ndim else ()
    return "auto"


def _write_group(zstore, artifact: Artifact, info: dict) -> None:
    arrays, plain = _split_fields(artifact)
    group = zarr.open_group(zstore, mode="w")
    for name, arr in arrays.items():
        kwargs = {}
        if arr.dtype.kind == "f":
            kwargs["fill_value"] = np.nan
        group.create_array(name, data=arr, chunks=_chunks(arr), **kwargs)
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
            self.fs, self.base = fsspec.core.url_to_fs(root)
            self.base = self.base.rstrip("/")
            # zarr's FsspecStore needs an async file system; wrap sync ones (memory, sftp...).
            if self.fs.async_impl:
                self.afs = self.fs
            else:
                from fsspec.implementations.asyn_wrapper import AsyncFileSystemWrapper

                self.afs = AsyncFileSystemWrapper(self.fs, asynchronous=True)
            self.fs.makedirs(f"{self.base}/results", exist_ok=True)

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
        return self.fs.exists(self._ref_path(key))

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
        try:
            target = self.fs.cat_file(ref).decode().strip()
        except FileNotFoundError as exc:
            raise StoreError(f"{ref}: no such result") from exc
        zstore = zarr.storage.FsspecStore(self.afs, path=target, read_only=True)
        return _read_group(zstore, target)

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
        _write_group(zarr.storage.FsspecStore(self.afs, path=target), artifact, info)
        ref = self._ref_path(key)
        if self.fs.exists(ref):
            return False
        self.fs.pipe_file(ref, target.encode())
        return True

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
