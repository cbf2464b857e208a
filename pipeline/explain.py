"""Why a task would be computed: the dry-run plan.

Each computed result leaves an index entry for its label (see ``Store.record_index``); a
task whose key is not in the cache is compared with the last entry for the same label, and
the differences are reported: code version, config values, upstream keys, file contents.
"""

from __future__ import annotations

from pipeline.graph import GraphBuilder, Node
from pipeline.store import Store


def _flatten(d, prefix=""):
    out = {}
    if isinstance(d, dict):
        for k, v in d.items():
            out.update(_flatten(v, f"{prefix}{k}."))
    else:
        out[prefix[:-1]] = d
    return out


def reason(node: Node, g: GraphBuilder, store: Store, to_compute: set[str]) -> str:
    entry = store.read_index(node.name, node.label)
    if entry is None:
        return "new task (nothing computed before for this label)"
    if entry.get("key") == node.key:
        return "result missing from the cache"
    why = []
    if entry.get("version") != node.version:
        why.append(f"code version {entry.get('version')} -> {node.version}")
    old, new = _flatten(entry.get("params", {})), _flatten(node.params)
    for k in sorted(set(old) | set(new)):
        if old.get(k, "<unset>") != new.get(k, "<unset>"):
            why.append(f"config {k}: {old.get(k, '<unset>')!r} -> {new.get(k, '<unset>')!r}")
    old_inputs = entry.get("inputs", {})
    for name, ref in node.input_keys().items():
        if old_inputs.get(name) == ref:
            continue
        refs = ref if isinstance(ref, list) else [ref]
        olds = old_inputs.get(name)
        olds = set(olds if isinstance(olds, list) else [olds])
        changed = [k for k in refs if k not in olds]
        if not changed and len(refs) != len(olds):
            why.append(f"input {name}: {len(olds)} -> {len(refs)} items")
        for k in changed[:3]:
            up = g.nodes[k]
            state = "recomputed" if k in to_compute else "a different cached result"
            why.append(f"upstream {up.label} is {state} ({k})")
        if len(changed) > 3:
            why.append(f"... and {len(changed) - 3} more upstream changes in {name}")
    old_files = entry.get("files", {})
    for name, h in g.file_hashes(node).items():
        if old_files.get(name) != h:
            why.append(f"file {node.files[name]} is new or changed")
    return "; ".join(why) or "differs from the last computed result"


def plan_table(g: GraphBuilder, store: Store) -> list[dict]:
    """One row per node in dependency order: label, key, status and reason."""
    rows = []
    to_compute: set[str] = set()
    for key, node in g.nodes.items():  # declaration order is a topological order
        if store.exists(key, move_aside=False):
            rows.append({"name": node.label, "key": key, "status": "cached", "reason": ""})
        else:
            to_compute.add(key)
            rows.append(
                {
                    "name": node.label,
                    "key": key,
                    "status": "compute",
                    "reason": reason(node, g, store, to_compute),
                }
            )
    return rows


def format_table(rows: list[dict]) -> str:
    width = max([len(r["name"]) for r in rows] + [4])
    lines = [f"{'task':<{width}}  {'status':<8}  key / reason"]
    for r in rows:
        lines.append(f"{r['name']:<{width}}  {r['status']:<8}  {r['key']}")
        if r["reason"]:
            lines.append(f"{'':<{width}}  {'':<8}    because: {r['reason']}")
    n_compute = sum(r["status"] == "compute" for r in rows)
    lines.append(f"{len(rows)} tasks: {n_compute} to compute, {len(rows) - n_compute} cached")
    return "\n".join(lines)
