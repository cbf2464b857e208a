"""Tiny stages for engine tests: a per-item source and a sum over the items."""

from __future__ import annotations

import time
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from tasks.artifacts import Artifact, InputError, Metrics


@dataclass
class Numbers(Artifact):
    item: int
    values: np.ndarray = field(default_factory=lambda: np.zeros(0))
    note: str = ""


def make_numbers(params: dict) -> Numbers:
    if params.get("fail_item") == params["item"]:
        raise InputError(f"item {params['item']}: refusing on purpose (fail_item)")
    time.sleep(params.get("sleep", 0.0))
    values = np.arange(4, dtype=np.float64) * params["scale"] + params["item"]
    values[0] = np.nan
    return Numbers(item=params["item"], values=values, note=f"item {params['item']}")


def read_file_numbers(params: dict, path: str) -> Numbers:
    text = Path(path).read_text()
    return Numbers(item=-1, values=np.array([float(x) for x in text.split()]))


def total(params: dict, items: list) -> Metrics:
    s = float(sum(np.nansum(a.values) for a in items)) + params["offset"]
    return Metrics(values={"toy.total": s, "toy.items": len(items)})


def export_total(artifact: Metrics, run_dir: Path) -> dict:
    (run_dir / "total.txt").write_text(str(artifact.values["toy.total"]))
    return {"total": "total.txt"}


def plan_source(cfg: dict, g) -> dict:
    nodes = [
        g.task(
            make_numbers,
            name="toy.source",
            version="1",
            params={
                "item": i,
                "scale": cfg["scale"],
                "sleep": cfg.get("sleep", 0.0),
                "fail_item": cfg.get("fail_item"),
            },
            label=f"toy.source[{i}]",
        )
        for i in range(cfg["n"])
    ]
    if cfg.get("file"):
        nodes.append(
            g.task(read_file_numbers, name="toy.file", version="1", files={"path": cfg["file"]})
        )
    return {"items": nodes}


def plan_sum(cfg: dict, g) -> dict:
    items = g.stage("dataset")["items"]
    node = g.task(
        total,
        name="toy.total",
        version=cfg.get("version", "1"),
        params={"offset": cfg["offset"]},
        inputs={"items": items},
        exports=export_total,
    )
    return {"total": node}


def config(cache_root, **overrides) -> dict:
    cfg = {
        "dataset": {"impl": "tests.engine.toy:plan_source", "n": 3, "scale": 1.0},
        "ingest": {"impl": "tests.engine.toy:plan_sum", "offset": 0.0},
        "cache": {"root": str(cache_root)},
        "cluster": {"kind": "threads", "workers": 2},
        "dry_run": False,
    }
    for dotted, value in overrides.items():
        section, key = dotted.split("__")
        cfg[section][key] = value
    return cfg


def plan_dynamic(cfg: dict, g) -> dict:
    """A data-dependent plan: one task per item whose value exceeds a threshold."""
    items = g.stage("dataset")["items"]
    big = []
    for node in items:
        art = g.value(node)  # computed now if needed
        if np.nanmax(art.values) > cfg["threshold"]:
            big.append(
                g.task(
                    total,
                    name="toy.big",
                    version="1",
                    params={"offset": 0.0},
                    inputs={"items": [node]},
                    label=f"toy.big[{art.item}]",
                )
            )
    return {"big": big}
