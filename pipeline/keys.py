"""Content keys: what makes two task results the same.

A key is ``"<task name>-<24 hex digits>"``: the digits are a SHA-256 over canonical JSON of
the task name, its code version, the config values it reads, the keys of its inputs, and the
content hashes of its input files (never their paths, so a moved data folder stays cached).
Canonical JSON: sorted keys, no whitespace, floats by ``repr`` (round-trip exact), tuples
as lists.  Anything else (objects, arrays) is refused: a key must not depend on ``id()`` or
pickling details.  ``tests/engine/test_engine.py`` pins a golden key.

No path, host or user name enters a key: input files are identified by the SHA-256 of their
bytes.  To avoid re-reading unchanged files on every plan, :func:`file_hash` keeps a stat
cache (as git's index does): the digest is reused while a file's size, mtime and inode are
unchanged, in memory and, with a local store, in ``<cache root>/stat-cache/``.
"""

from __future__ import annotations

import hashlib
import json
import math
import os
import threading
from pathlib import Path

KEY_DIGITS = 24


def canonical(value):
    """Return ``value`` as plain JSON data, or raise TypeError naming the offending value."""
    if value is None or isinstance(value, (bool, str)):
        return value
    if isinstance(value, int):
        return int(value)
    if isinstance(value, float):
        if math.isnan(value):
            return "NaN"
        if math.isinf(value):
            return "Infinity" if value > 0 else "-Infinity"
        return float(value)
    if isinstance(value, (list, tuple)):
        return [canonical(v) for v in value]
    if isinstance(value, dict):
        out = {}
        for k, v in value.items():
            if not isinstance(k, str):
                raise TypeError(f"config keys must be strings, got {k!r} ({type(k).__name__})")
            out[k] = canonical(v)
        return out
    # numpy scalars
    if hasattr(value, "item") and getattr(value, "shape", None) == ():
        return canonical(value.item())
    raise TypeError(
        f"cannot build a content key from {type(value).__name__} value {value!r}: "
        "keys are made from plain data only (str, int, float, bool, None, lists, dicts)"
    )


def canonical_json(value) -> str:
    return json.dumps(canonical(value), sort_keys=True, separators=(",", ":"), allow_nan=False)


def make_key(name: str, version: str, params: dict, inputs: dict, files: dict) -> str:
    """Content key of one task.

    ``inputs`` maps input names to an upstream key or a list of keys; ``files`` maps input
    names to content hashes.
    """
    payload = {
        "task": name,
        "version": str(version),
        "params": params,
        "inputs": inputs,
        "files": files,
    }
    digest = hashlib.sha256(canonical_json(payload).encode()).hexdigest()[:KEY_DIGITS]
    return f"{name}-{digest}"


_memo_lock = threading.Lock()
_memo: dict[tuple, str] = {}


def file_hash(path: str | os.PathLike, stat_cache: str | os.PathLike | None = None) -> str:
    """SHA-256 of a file's bytes, memoised by (path, size, mtime, inode).

    ``stat_cache``: a folder that keeps the memo across processes (one small JSON file per
    path; a damaged entry is ignored).  Raises FileNotFoundError / IsADirectoryError with the
    path when it cannot be read.
    """
    p = Path(path)
    st = p.stat()
    resolved = str(p.resolve())
    stamp = [st.st_size, st.st_mtime_ns, st.st_ino]
    memo_key = (resolved, *stamp)
    with _memo_lock:
        hit = _memo.get(memo_key)
    if hit is not None:
        return hit
    entry = None
    if stat_cache is not None:
        entry = Path(stat_cache) / (hashlib.sha256(resolved.encode()).hexdigest()[:32] + ".json")
        try:
            saved = json.loads(entry.read_text())
            if saved.get("stamp") == stamp and str(saved.get("digest", "")).startswith("sha256:"):
                with _memo_lock:
                    _memo[memo_key] = saved["digest"]
                return saved["digest"]
        except (OSError, ValueError, AttributeError):
            pass
    h = hashlib.sha256()
    with open(p, "rb") as f:
        for block in iter(lambda: f.read(1 << 20), b""):
            h.update(block)
    digest = "sha256:" + h.hexdigest()
    with _memo_lock:
        _memo[memo_key] = digest
    if entry is not None:
        try:
            entry.parent.mkdir(parents=True, exist_ok=True)
            tmp = entry.with_suffix(f".{os.getpid()}.{threading.get_ident()}.tmp")
            tmp.write_text(json.dumps({"stamp": stamp, "digest": digest}))
            os.replace(tmp, entry)
        except OSError:
            pass  # the stat cache only saves time
    return digest
