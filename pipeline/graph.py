"""Building the task graph from the configuration.

Each stage's chosen implementation names a *planner* (``impl: "tasks.sparse.sfm:plan_colmap"``):
a function ``plan(cfg: dict, g: GraphBuilder) -> StageOutput`` that declares its tasks with
:meth:`GraphBuilder.task` (or :meth:`GraphBuilder.map` for one task per view) and returns a
small frozen dataclass of its nodes for later stages, which ask for it with
:meth:`GraphBuilder.stage`.  Planners only declare; the engine computes keys, schedules,
caches and exports.  A task's key holds exactly the config values its declaration reads
(:mod:`pipeline.taskdef`), the planner's data parameters, its inputs' keys and its input
files' content hashes.  Work that is per view is declared as one task per view, so it is
cached and parallelised per view; the view's name travels on the node (``Node.view``).
"""

from __future__ import annotations

import dataclasses
import importlib
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path

from pipeline.keys import canonical, file_hash, make_key
from pipeline.taskdef import taskdef


class PlanError(Exception):
    """The configuration does not describe a valid graph."""


class PlanIncomplete(Exception):
    """Planning needs a result that is not computed yet (raised only in dry runs)."""

    def __init__(self, node: Node):
        super().__init__(node.label)
        self.node = node


@dataclass(frozen=True, eq=False)
class Node:
    """One task: a pure function applied to its params, upstream results and files."""

    name: str  # task name, e.g. "sfm.extract"
    label: str  # unique readable label in this run, e.g. "sfm.extract[view_003]"
    fn: Callable
    version: str
    params: dict
    inputs: dict  # input name -> Node | list[Node]
    files: dict  # input name -> path (content-hashed into the key)
    key: str
    exports: Callable | None = None  # exports(artifact, run_dir: Path) -> {name: relpath}
    stage: str = ""
    describes: str = ""  # what the task reads, for error messages (file paths, views)
    view: str | None = None  # the view this task is about (per-view tasks), else None
    reads: tuple = ()  # qualified config values in the key ("densify.window", ...)

    def upstream(self) -> list[Node]:
        out = []
        for v in self.inputs.values():
            out.extend(v if isinstance(v, list) else [v])
        return out

    def input_keys(self) -> dict:
        return {
            k: ([n.key for n in v] if isinstance(v, list) else v.key)
            for k, v in self.inputs.items()
        }


def load_object(path: str):
    """Import ``"package.module:attribute"``."""
    module, _, attr = path.partition(":")
    if not module or not attr:
        raise PlanError(f"impl {path!r} must look like 'package.module:function'")
    try:
        obj = importlib.import_module(module)
    except ImportError as exc:
        raise PlanError(f"impl {path!r}: cannot import {module!r} ({exc})") from exc
    try:
        return getattr(obj, attr)
    except AttributeError as exc:
        raise PlanError(f"impl {path!r}: {module} has no {attr!r}") from exc


@dataclass
class GraphBuilder:
    """Collects the nodes declared by the planners of one run."""

    config: dict  # the whole resolved config (plain data)
    # Computes a list of nodes (and their ancestors) now and returns their records; None in
    # dry runs, where :meth:`value` can only read results that are already cached.
    executor: Callable | None = None
    store: object | None = None
    nodes: dict = field(default_factory=dict)  # key -> Node, in declaration order
    records: dict = field(default_factory=dict)  # key -> record of tasks run while planning
    labels: dict = field(default_factory=dict)  # label -> key
    _outputs: dict = field(default_factory=dict)
    _planning: list = field(default_factory=list)
    _current_stage: str = ""

    # -- used by planners ----------------------------------------------------------------
    def stage(self, name: str):
        """Outputs of stage ``name``, planning it first if needed."""
        if name in self._outputs:
            return self._outputs[name]
        if name in self._planning:
            cycle = " -> ".join([*self._planning, name])
            raise PlanError(f"stage dependency cycle: {cycle}")
        section = self.config.get(name)
        if not isinstance(section, dict) or not section.get("impl"):
            raise PlanError(
                f"stage {name!r} is needed by {self._planning[-1] if self._planning else 'the run'}"
                f" but is not configured (set {name}=<option>)"
            )
        planner = load_object(section["impl"])
        self._planning.append(name)
        outer, self._current_stage = self._current_stage, name
        try:
            params = {k: v for k, v in section.items() if k != "impl"}
            out = planner(params, self)
            if not dataclasses.is_dataclass(out) or isinstance(out, type):
                raise PlanError(
                    f"the planner of stage {name!r} ({section['impl']}) returned "
                    f"{type(out).__name__}; planners return their stage's output dataclass"
                )
        finally:
            self._planning.pop()
            self._current_stage = outer
        self._outputs[name] = out
        return out

    def configured(self, stage: str) -> bool:
        """Whether the run configures ``stage`` (its config section names a planner)."""
        section = self.config.get(stage)
        return isinstance(section, dict) and bool(section.get("impl"))

    def config_value(self, qualified: str):
        """The resolved config value ``"stage.key"`` (PlanError when absent)."""
        stage, _, key = qualified.partition(".")
        section = self.config.get(stage)
        if not isinstance(section, dict) or key not in section:
            raise PlanError(f"config value {qualified!r} is not set (no such stage or key)")
        return section[key]

    def task(
        self,
        fn: Callable,
        *,
        params: dict | None = None,
        inputs: dict | None = None,
        files: dict | None = None,
        label: str | None = None,
        exports: Callable | None = None,
        describes: str = "",
        view: str | None = None,
    ) -> Node:
        """Declare a task; returns its node (the same node if declared twice).

        ``fn`` carries its declaration (:func:`pipeline.taskdef.task`): its name, version and
        the config values it reads, which the engine takes from the config.  ``params`` are
        the planner's data parameters (a view's name, its source views); ``files`` input
        files, content-hashed into the key and passed as paths; ``view`` the view the task
        is about (the label becomes ``name[view]`` unless given).
        """
        td = taskdef(fn)
        name, version = td.name, td.version
        data = dict(params or {})
        config_params = {}
        qualified = []
        for read in td.reads:
            q = read if "." in read else f"{self._current_stage}.{read}"
            if read in data:
                raise PlanError(
                    f"{name}: {read!r} is both a declared config value and a planner parameter"
                )
            config_params[read] = self.config_value(q)
            qualified.append(q)
        params = canonical({**config_params, **data})
        inputs = dict(inputs or {})
        files = {k: str(Path(v)) for k, v in (files or {}).items()}
        for k, v in inputs.items():
            items = v if isinstance(v, list) else [v]
            if not all(isinstance(n, Node) for n in items):
                raise PlanError(f"{name}: input {k!r} must be a Node or a list of Nodes")
        file_hashes = {}
        stat_cache = getattr(self.store, "stat_cache", None)
        for k, path in files.items():
            try:
                file_hashes[k] = file_hash(path, stat_cache)
            except OSError as exc:
                raise PlanError(f"{name}: cannot read input file {path} ({exc.strerror})") from exc
        input_keys = {
            k: ([n.key for n in v] if isinstance(v, list) else v.key) for k, v in inputs.items()
        }
        key = make_key(name, version, params, input_keys, file_hashes)
        if key in self.nodes:
            return self.nodes[key]
        label = label or (f"{name}[{view}]" if view is not None else name)
        if label in self.labels and self.labels[label] != key:
            raise PlanError(f"two different tasks share the label {label!r}")
        node = Node(
            name=name,
            label=label,
            fn=fn,
            version=str(version),
            params=params,
            inputs=inputs,
            files=files,
            key=key,
            exports=exports,
            stage=self._current_stage,
            describes=describes or ", ".join(files.values()),
            view=view,
            reads=tuple(qualified),
        )
        self.nodes[key] = node
        self.labels[label] = key
        return node

    def map(
        self,
        fn: Callable,
        per_view: dict,
        *,
        params: dict | None = None,
        exports: Callable | None = None,
        export_views: int | None = None,
    ) -> dict:
        """One task of ``fn`` per view: ``{view: {"inputs", "params", "files", "describes"}}``
        (each part optional) -> ``{view: Node}`` in the same order.  ``params`` are shared by
        every view; ``exports`` is attached to the first ``export_views`` views (all: None)."""
        out = {}
        for i, (view, spec) in enumerate(per_view.items()):
            spec = spec or {}
            out[view] = self.task(
                fn,
                params={**(params or {}), **spec.get("params", {})},
                inputs=spec.get("inputs"),
                files=spec.get("files"),
                exports=exports if export_views is None or i < export_views else None,
                describes=spec.get("describes", ""),
                view=view,
            )
        return out

    def value(self, node: Node):
        """The artifact of ``node``, computed now if needed.

        For plans whose shape depends on data: e.g. one depth-map task per reference view with
        that view's chosen source views as params, so that changing the selection for one view
        changes only that view's key.  In a dry run an uncomputed node raises PlanIncomplete.
        """
        if self.store is None:
            raise PlanError(f"{node.label}: value() needs a store")
        if not self.store.exists(node.key, move_aside=self.executor is not None):
            if self.executor is None:
                raise PlanIncomplete(node)
            needed, stack = {}, [node]
            while stack:
                n = stack.pop()
                if n.key not in needed:
                    needed[n.key] = n
                    stack.extend(n.upstream())
            order = [self.nodes[k] for k in self.nodes if k in needed]
            for key, rec in self.executor(order).items():
                if self.records.get(key, {}).get("status") != "computed":
                    self.records[key] = rec
        return self.store.read(node.key)

    # -- used by the engine --------------------------------------------------------------
    def plan_all(self) -> None:
        """Plan every configured stage (sections of the config that have an ``impl``)."""
        for name, section in self.config.items():
            if isinstance(section, dict) and section.get("impl"):
                self.stage(name)

    def file_hashes(self, node: Node) -> dict:
        stat_cache = getattr(self.store, "stat_cache", None)
        return {k: file_hash(p, stat_cache) for k, p in node.files.items()}


def build_graph(config: dict, executor: Callable | None = None, store=None) -> GraphBuilder:
    g = GraphBuilder(config=config, executor=executor, store=store)
    g.plan_all()
    return g
