"""Looking after the cache: ``python -m pipeline.cache {ls,du,gc,verify} [--root DIR]``.

* ``ls``: results per task (count, size, when last used by a run); ``ls TASK`` lists that
  task's keys.
* ``du``: bytes per stage, and what leftovers take.
* ``gc``: removes leftovers (``tmp/`` copies of interrupted writes whose writer holds no
  lease, ``quarantine/``, free lease files; on object stores, copies no marker names), and
  with ``--unused-days N`` results no run has used in N days, with ``--keep-runs K`` results
  not used by the last K runs.  ``--dry-run`` lists what it would remove.
* ``verify``: reads every result back in full and reports those that cannot be read;
  ``--fix`` removes them (the next run recomputes them).

The root defaults to the configured ``cache.root`` (``conf/config.yaml``).  Runs record the
keys they used under ``<root>/runs/`` (:meth:`pipeline.store.Store.record_run`); a result's
last use is the latest run that used it, or the time it was written.
"""

from __future__ import annotations

import argparse
import sys
import time
from collections import defaultdict

from pipeline.store import Store, StoreError


def _size(n: float) -> str:
    for unit in ("B", "kB", "MB", "GB"):
        if n < 1000:
            return f"{n:.0f} {unit}" if unit == "B" else f"{n:.1f} {unit}"
        n /= 1000
    return f"{n:.1f} TB"


def _ago(t: float) -> str:
    if not t:
        return "never"
    d = time.time() - t
    if d < 3600:
        return f"{d / 60:.0f} min ago"
    if d < 86400 * 2:
        return f"{d / 3600:.1f} h ago"
    return f"{d / 86400:.0f} days ago"


def _last_used(store: Store) -> dict[str, float]:
    last: dict[str, float] = {}
    for run in store.runs():
        for key in run.get("keys", []):
            last[key] = max(last.get(key, 0.0), run.get("time", 0.0))
    return last


def _table(rows: list[list[str]], header: list[str]) -> str:
    widths = [max(len(str(r[i])) for r in [header, *rows]) for i in range(len(header))]
    lines = ["  ".join(str(c).ljust(w) for c, w in zip(header, widths))]
    lines += ["  ".join(str(c).ljust(w) for c, w in zip(r, widths)) for r in rows]
    return "\n".join(lines)


def cmd_ls(store: Store, args) -> int:
    entries = list(store.entries())
    last = _last_used(store)
    if args.task:
        rows = [
            [e["key"], _size(e["bytes"]), _ago(max(last.get(e["key"], 0.0), e["mtime"]))]
            for e in entries
            if e["task"] == args.task
        ]
        print(_table(rows, ["key", "size", "last used"]) if rows else f"no {args.task} results")
        return 0
    by_task: dict[str, list[dict]] = defaultdict(list)
    for e in entries:
        by_task[e["task"]].append(e)
    rows = []
    for task, es in sorted(by_task.items()):
        used = max(max(last.get(e["key"], 0.0), e["mtime"]) for e in es)
        rows.append([task, str(len(es)), _size(sum(e["bytes"] for e in es)), _ago(used)])
    print(f"{store.url}: {len(entries)} results, {len(store.runs())} runs recorded")
    if rows:
        print(_table(rows, ["task", "results", "size", "last used"]))
    return 0


def cmd_du(store: Store, args) -> int:
    by_stage: dict[str, int] = defaultdict(int)
    for e in store.entries():
        by_stage[e["task"].split(".", 1)[0]] += e["bytes"]
    left = store.leftovers()
    rows = [[s, _size(b)] for s, b in sorted(by_stage.items(), key=lambda x: -x[1])]
    rows.append(["(leftovers: gc removes them)", _size(sum(x["bytes"] for x in left))])
    rows.append(["total", _size(sum(by_stage.values()) + sum(x["bytes"] for x in left))])
    print(_table(rows, ["stage", "size"]))
    return 0


def plan_gc(store: Store, unused_days=None, keep_runs=None, grace_s=None) -> list[dict]:
    """What ``gc`` removes: ``[{"path", "bytes", "why"}]``."""
    if grace_s is None:
        grace_s = 0.0 if store.is_local else 3600.0  # local writers are known by their lease
    out = list(store.leftovers(older_than_s=grace_s))
    if unused_days is None and keep_runs is None:
        return out
    entries = list(store.entries())
    last = _last_used(store)
    keep: set[str] | None = None
    if keep_runs is not None:
        keep = set()
        for run in store.runs()[-keep_runs:] if keep_runs > 0 else []:
            keep.update(run.get("keys", []))
    now = time.time()
    for e in entries:
        used = max(last.get(e["key"], 0.0), e["mtime"])
        old = unused_days is not None and now - used > unused_days * 86400
        unkept = keep is not None and e["key"] not in keep
        if old or unkept:
            why = f"unused for {(now - used) / 86400:.1f} days" if old else "not in the last runs"
            out.append({"path": e["path"], "bytes": e["bytes"], "why": why, "key": e["key"]})
    return out


def cmd_gc(store: Store, args) -> int:
    plan = plan_gc(store, args.unused_days, args.keep_runs, args.grace)
    for item in plan:
        print(f"{'would remove' if args.dry_run else 'removing'} {item['path']} ({item['why']})")
        if not args.dry_run:
            store.remove(item["path"])
    total = _size(sum(x["bytes"] for x in plan))
    print(f"{len(plan)} {'to remove' if args.dry_run else 'removed'}, {total}")
    return 0


def cmd_verify(store: Store, args) -> int:
    bad = []
    entries = list(store.entries())
    for i, e in enumerate(entries, 1):
        try:
            store.read(e["key"])
        except (StoreError, OSError, ValueError, KeyError) as exc:
            bad.append((e, exc))
            print(f"unreadable: {e['path']}: {exc}")
        if i % 200 == 0:
            print(f"  {i}/{len(entries)} checked", file=sys.stderr)
    for e, _ in bad:
        if args.fix:
            store.remove(e["path"])
            print(f"removed {e['path']} (the next run computes it again)")
    print(f"{len(entries)} results checked, {len(bad)} unreadable")
    return 1 if bad and not args.fix else 0


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m pipeline.cache", description=__doc__.split("\n")[0]
    )
    ap.add_argument("--root", help="cache root (default: the configured cache.root)")
    sub = ap.add_subparsers(dest="command", required=True)
    p = sub.add_parser("ls", help="results per task")
    p.add_argument("task", nargs="?", help="list this task's keys")
    sub.add_parser("du", help="bytes per stage")
    p = sub.add_parser("gc", help="remove leftovers, and results unused by recent runs")
    p.add_argument("--unused-days", type=float, help="remove results unused for N days")
    p.add_argument("--keep-runs", type=int, help="remove results the last K runs did not use")
    p.add_argument("--grace", type=float, help="keep leftovers younger than S seconds")
    p.add_argument("--dry-run", action="store_true", help="list, remove nothing")
    p = sub.add_parser("verify", help="read every result back")
    p.add_argument("--fix", action="store_true", help="remove the unreadable ones")
    args = ap.parse_args(argv)
    root = args.root
    if root is None:
        from pipeline.config import compose_config

        root = compose_config([])["cache"]["root"]
    try:
        store = Store(root)
    except (StoreError, OSError) as exc:
        print(f"cache root {root}: {exc}", file=sys.stderr)
        return 2
    commands = {"ls": cmd_ls, "du": cmd_du, "gc": cmd_gc, "verify": cmd_verify}
    return commands[args.command](store, args)


if __name__ == "__main__":
    sys.exit(main())
