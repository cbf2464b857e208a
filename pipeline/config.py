"""Structured configs: the schema Hydra checks every composed config against.

The root schema (:class:`RunConfig`) is registered as ``base_config``; each stage option's
schema is a dataclass that lives beside its task in ``tasks/<stage>.py`` and is listed in
that module's ``CONFIGS = {("<group>", "<option>"): Dataclass}``.  It is registered as
``<group>/<option>_schema``, and ``conf/<group>/<option>.yaml`` starts from it
(``defaults: [<option>_schema, _self_]``), so a misspelt key fails when Hydra composes the
config, before any work starts.
"""

from __future__ import annotations

import importlib
import pkgutil
from dataclasses import dataclass, field
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import MISSING, OmegaConf


@dataclass
class CacheConfig:
    root: str = "outputs/cache"
    """Where results are stored: a local folder or an fsspec URL shared by all workers."""


@dataclass
class ClusterConfig:
    kind: str = "threads"
    """threads | processes | sync | distributed"""
    workers: Any = None
    """Worker count (threads or processes); None: one per core.  distributed: LocalCluster size."""
    threads_per_worker: int = 1
    """distributed LocalCluster only."""
    address: Any = None
    """distributed: scheduler address (tcp://host:8786); None starts a LocalCluster."""
    opencv_threads: Any = 1
    """Threads OpenCV may use inside one task (``cv2.setNumThreads``).  1 (default): a task's
    result is bit-identical whatever runs beside it (OpenCV splits its filters into stripes
    by the threads free at the moment, and float sums then round differently); the tasks
    themselves run in parallel.  None: OpenCV's own choice (all cores)."""


@dataclass
class RunConfig:
    """Root of every run.  Stage sections are filled by their config groups."""

    dataset: Any = MISSING
    ingest: Any = MISSING
    sfm: Any = None
    views: Any = None
    densify: Any = None
    stereo: Any = None
    depth_camera: Any = None
    fuse: Any = None
    mesh: Any = None
    texture: Any = None
    measure: Any = None
    evaluate: Any = None
    cache: CacheConfig = field(default_factory=CacheConfig)
    cluster: ClusterConfig = field(default_factory=ClusterConfig)
    seed: int = 0
    """Seed for every random choice (scene synthesis, RANSAC where exposed)."""
    dry_run: bool = False
    """Print every task, its key and whether it would be computed (and why), then stop."""
    experiment: Any = None
    """Name of the experiment preset, informational."""


_registered = False


def stage_schemas() -> dict[tuple[str, str], type]:
    """All ``CONFIGS`` entries of the task modules."""
    import tasks

    found = {}
    for mod in pkgutil.iter_modules(tasks.__path__):
        if mod.name.startswith("_"):
            continue
        module = importlib.import_module(f"tasks.{mod.name}")
        found.update(getattr(module, "CONFIGS", {}))
    return found


def register() -> None:
    """Register the root and stage schemas with Hydra's ConfigStore (idempotent)."""
    global _registered
    if _registered:
        return
    cs = ConfigStore.instance()
    cs.store(name="base_config", node=RunConfig)
    cs.store(group="cluster", name="cluster_schema", node=ClusterConfig)
    for (group, option), schema in stage_schemas().items():
        cs.store(group=group, name=f"{option}_schema", node=schema)
    import os

    if not OmegaConf.has_resolver("pid"):
        OmegaConf.register_new_resolver("pid", lambda: os.getpid())
    _registered = True
