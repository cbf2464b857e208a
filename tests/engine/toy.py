"""Tiny stages for engine tests: a per-item source and a sum over the items."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from pipeline.artifacts import Artifact, InputError, Metrics
from pipeline.graph import Node
from pipeline.taskdef import task


@dataclass
class Numbers(Artifact, stored_as="toy.numbers"):
    item: int
    values: np.ndarray = field(default_factory=lambda: np.zeros(0))
    note: str = ""


@dataclass(frozen=True)
class SourceOutput:
    items: list[Node]


@dataclass(frozen=True)
class SumOutput:
    total: Node


@task("toy.source", version="1", reads=("scale", "sleep", "fail_item"))
def make_numbers(params) -> Numbers:
    bad = params["fail_item"]  # an item, or a list of items
    if params["item"] == bad or (isinstance(bad, list) and params["item"] in bad):
        raise InputError(f"item {params['item']}: refusing on purpose (fail_item)")
    time.sleep(params["sleep"])
    values = np.arange(4, dtype=np.float64) * params["scale"] + params["item"]
    values[0] = np.nan
    return Numbers(item=params["item"], values=values, note=f"item {params['item']}")


@task("toy.file", version="1")
def read_file_numbers(params, path: str) -> Numbers:
    text = Path(path).read_text()
    return Numbers(item=-1, values=np.array([float(x) for x in text.split()]))


@task("toy.total", version="1", reads=("offset",))
def total(params, items: list) -> Metrics:
    s = float(sum(np.nansum(a.values) for a in items)) + params["offset"]
    return Metrics(values={"toy.total": s, "toy.items": len(items)})


@task("toy.total", version="2", reads=("offset",))
def total_v2(params, items: list) -> Metrics:
    """``toy.total`` after a code change (version 2): same result, new key."""
    return total(params, items)


@task("toy.big", version="1")
def big_total(params, items: list) -> Metrics:
    s = float(sum(np.nansum(a.values) for a in items))
    return Metrics(values={f"toy.big.{items[0].item}": s})


def export_total(artifact: Metrics, run_dir: Path) -> dict:
    (run_dir / "total.txt").write_text(str(artifact.values["toy.total"]))
    return {"total": "total.txt"}


def plan_source(cfg: dict, g) -> SourceOutput:
    nodes = list(
        g.map(make_numbers, {str(i): {"params": {"item": i}} for i in range(cfg["n"])}).values()
    )
    if cfg.get("file"):
        nodes.append(g.task(read_file_numbers, files={"path": cfg["file"]}))
    return SourceOutput(items=nodes)


def plan_sum(cfg: dict, g) -> SumOutput:
    items = g.stage("dataset").items
    fn = total_v2 if cfg.get("version") == "2" else total
    return SumOutput(total=g.task(fn, inputs={"items": items}, exports=export_total))


def config(cache_root, **overrides) -> dict:
    cfg = {
        "dataset": {
            "impl": "tests.engine.toy:plan_source",
            "n": 3,
            "scale": 1.0,
            "sleep": 0.0,
            "fail_item": None,
        },
        "ingest": {"impl": "tests.engine.toy:plan_sum", "offset": 0.0},
        "cache": {"root": str(cache_root)},
        "cluster": {"kind": "threads", "workers": 2},
        "dry_run": False,
    }
    for dotted, value in overrides.items():
        section, key = dotted.split("__")
        cfg[section][key] = value
    return cfg


@dataclass(frozen=True)
class DynamicOutput:
    big: dict


def plan_dynamic(cfg: dict, g) -> DynamicOutput:
    """A data-dependent plan: one task per item whose value exceeds a threshold."""
    items = g.stage("dataset").items
    big = {}
    for node in items:
        art = g.value(node)  # computed now if needed
        if np.nanmax(art.values) > cfg["threshold"]:
            big[str(art.item)] = {"inputs": {"items": [node]}}
    return DynamicOutput(big=g.map(big_total, big))
