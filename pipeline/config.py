"""Structured configs: the schema Hydra checks every composed config against.

Stages are discovered from the config groups: every folder of ``conf/`` other than
``experiment`` and ``cluster`` is a stage, and each of its ``<option>.yaml`` files names the
planner that implements it (``impl: tasks.sparse.sfm:plan_colmap``).  The option's schema is
a dataclass that lives beside its planner, listed in that module's
``CONFIGS = {("<group>", "<option>"): Dataclass}``; it is registered as
``<group>/<option>_schema``, and the YAML starts from it (``defaults: [<option>_schema,
_self_]``), so a misspelt key fails when Hydra composes the config, before any work starts.
The root schema (``base_config``) has one field per stage found, plus the engine's own
sections (``cache``, ``cluster``).  The engine imports the modules the YAML files name; it
knows no stage by name.
"""

from __future__ import annotations

import dataclasses
import importlib
from dataclasses import dataclass
from pathlib import Path
from typing import Any

from hydra.core.config_store import ConfigStore
from omegaconf import OmegaConf

CONF_DIR = Path(__file__).resolve().parents[1] / "conf"
NOT_STAGES = ("experiment", "cluster", "hydra")


@dataclass
class CacheConfig:
    root: str = "outputs/cache"
    """Where results are stored: a local folder or an fsspec URL shared by all workers
    (``s3://bucket/prefix``: endpoint and credentials from AWS_ENDPOINT_URL,
    AWS_ACCESS_KEY_ID, AWS_SECRET_ACCESS_KEY)."""
    lease_ttl_s: float = 60.0
    """Object stores: a lease whose holder has not renewed it for this long (seconds, by the
    waiter's clock) is taken over.  Local caches need none: the kernel frees a dead holder's
    lock at once."""
    lease_wait_s: Any = None
    """Seconds to wait for a task another run is computing before computing it here too;
    None: as long as that run is alive."""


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
    library_threads: Any = 1
    """Threads a numerical library may use inside one task, handed to the task packages'
    environment hooks (:mod:`pipeline.env`; tasks/ sets OpenCV's ``cv2.setNumThreads``).
    1 (default): a task's result is bit-identical whatever runs beside it (OpenCV splits its
    filters into stripes by the threads free at the moment, and float sums then round
    differently); the tasks themselves run in parallel.  None: the library's own choice."""


def stage_options(conf_dir: Path = CONF_DIR) -> dict[str, dict[str, str]]:
    """``{stage: {option: impl}}`` from the config groups' YAML files."""
    out: dict[str, dict[str, str]] = {}
    for group in sorted(p for p in conf_dir.iterdir() if p.is_dir()):
        if group.name in NOT_STAGES or group.name.startswith(("_", ".")):
            continue
        options = {}
        for yaml in sorted(group.glob("*.yaml")):
            impl = OmegaConf.load(yaml).get("impl")
            if not impl:
                raise ValueError(
                    f"{yaml}: a stage option names its planner (impl: module:function)"
                )
            options[yaml.stem] = str(impl)
        out[group.name] = options
    return out


def stage_schemas(conf_dir: Path = CONF_DIR) -> dict[tuple[str, str], type]:
    """The schema of every stage option, from the ``CONFIGS`` of the modules the YAML names."""
    found = {}
    for group, options in stage_options(conf_dir).items():
        for option, impl in options.items():
            module = importlib.import_module(impl.partition(":")[0])
            configs = getattr(module, "CONFIGS", {})
            if (group, option) not in configs:
                raise ValueError(
                    f"conf/{group}/{option}.yaml names {impl}, whose module lists no schema "
                    f"CONFIGS[({group!r}, {option!r})]"
                )
            found[(group, option)] = configs[(group, option)]
    return found


def run_config_schema(stages) -> type:
    """The root schema: one section per stage (None: not configured), then the engine's."""
    fields = [(name, Any, dataclasses.field(default=None)) for name in stages]
    fields += [
        ("cache", CacheConfig, dataclasses.field(default_factory=CacheConfig)),
        ("cluster", ClusterConfig, dataclasses.field(default_factory=ClusterConfig)),
        ("dry_run", bool, dataclasses.field(default=False)),
        ("keep_going", bool, dataclasses.field(default=False)),
        ("experiment", Any, dataclasses.field(default=None)),
    ]
    return dataclasses.make_dataclass("RunConfig", fields)


_registered = False


def register() -> None:
    """Register the root and stage schemas with Hydra's ConfigStore (idempotent)."""
    global _registered
    if _registered:
        return
    cs = ConfigStore.instance()
    schemas = stage_schemas()
    cs.store(name="base_config", node=run_config_schema(dict.fromkeys(g for g, _ in schemas)))
    cs.store(group="cluster", name="cluster_schema", node=ClusterConfig)
    for (group, option), schema in schemas.items():
        cs.store(group=group, name=f"{option}_schema", node=schema)
    import os

    if not OmegaConf.has_resolver("pid"):
        OmegaConf.register_new_resolver("pid", lambda: os.getpid())
    _registered = True


def compose_config(overrides: list[str] | tuple = ()) -> dict:
    """The resolved run config of ``python -m pipeline OVERRIDES`` as plain data, without
    running anything (benchmarks, notebooks): every section complete, with its defaults."""
    from hydra import compose, initialize_config_module
    from hydra.core.global_hydra import GlobalHydra

    register()
    if GlobalHydra.instance().is_initialized():
        cfg = compose(config_name="config", overrides=list(overrides))
    else:
        with initialize_config_module(config_module="conf", version_base="1.3"):
            cfg = compose(config_name="config", overrides=list(overrides))
    return OmegaConf.to_container(cfg, resolve=True)
