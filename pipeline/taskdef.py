"""Declaring a task: its name, code version and the config values it reads.

A task is a plain function ``fn(params, **inputs) -> Artifact``.  Beside it, the stage module
says what it is::

    @task("densify.depth", version="2", reads=("window", "num_depths", "ncc_sigma"))
    def depth_task(params, ref, sources, model, progress=None) -> DepthMap: ...

``reads`` names the values of the planning stage's config section (``densify.window``) the
task uses; a dotted name (``"dataset.roi_min"``) reads another stage's section.  The engine
takes exactly those values from the resolved config, adds the planner's data parameters (the
reference view, its sources), puts all of them in the task's key and passes them as
:class:`Params`: reading anything else raises :class:`UndeclaredRead`, also through
``params.get(name, default)``, so an option that would silently fall back to a default fails
the first test that reaches it.  Defaults come from the config schema alone.

Values of a stage's schema that change no result (export counts, log verbosity) are named in
the schema's ``__inert__`` (see :func:`schema`); every other schema value is read by some task.
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator, Mapping
from dataclasses import dataclass
from typing import Any


class UndeclaredRead(Exception):
    """A task read a parameter it did not declare (a bug in the task's declaration)."""


@dataclass(frozen=True)
class TaskDef:
    """What the engine needs to know about a task function."""

    name: str  # e.g. "densify.depth"; the first part is the stage's name by convention
    version: str  # bump when the code's result changes for the same inputs
    reads: tuple[str, ...]  # config values: "key" of the planning stage or "stage.key"


def task(name: str, *, version: str, reads: tuple[str, ...] | list[str] = ()) -> Callable:
    """Decorator declaring ``fn`` as task ``name`` (see the module docstring)."""
    reads = tuple(reads)
    if len(set(reads)) != len(reads):
        raise TypeError(f"task {name}: reads lists a value twice: {reads}")

    def deco(fn: Callable) -> Callable:
        fn.__taskdef__ = TaskDef(name=name, version=str(version), reads=reads)
        return fn

    return deco


def taskdef(fn: Callable) -> TaskDef:
    td = getattr(fn, "__taskdef__", None)
    if td is None:
        raise TypeError(
            f"{getattr(fn, '__qualname__', fn)} is not declared as a task (@task(name, "
            "version=..., reads=...) from pipeline.taskdef)"
        )
    return td


class Params(Mapping):
    """A task's parameters: exactly its declared config values and its planner's data.

    Read-only.  ``params[k]`` / ``params.get(k)`` of a name that is not there raises
    :class:`UndeclaredRead` naming the task and what it declared.
    """

    __slots__ = ("_data", "_task")

    def __init__(self, data: Mapping, task: str = "task"):
        self._data = dict(data)
        self._task = task

    def __getitem__(self, key: str) -> Any:
        try:
            return self._data[key]
        except KeyError:
            raise UndeclaredRead(
                f"{self._task} reads {key!r}, which it does not declare "
                f"(it has: {', '.join(sorted(self._data)) or 'nothing'}); add it to the "
                "task's reads= (or pass it from the planner)"
            ) from None

    def get(self, key: str, default=None) -> Any:  # noqa: ARG002 - a default would hide a bug
        return self[key]

    def __contains__(self, key) -> bool:
        return key in self._data

    def __iter__(self) -> Iterator[str]:
        return iter(self._data)

    def __len__(self) -> int:
        return len(self._data)

    def __repr__(self) -> str:
        return f"Params({self._task}: {self._data!r})"

    def __reduce__(self):
        return (Params, (self._data, self._task))


# -- stage option schemas -------------------------------------------------------------------


def _type_of(value) -> Any:
    if isinstance(value, bool):
        return bool
    if isinstance(value, int):
        return int
    if isinstance(value, float):
        return float
    if isinstance(value, str):
        return str
    return Any  # None, lists, dicts: checked by the task itself


def schema(name: str, impl: str, defaults: dict, keys=None, inert=(), untyped=()) -> type:
    """The structured config of one stage option: ``impl`` plus one field per key of
    ``defaults`` (all, or ``keys``).  ``inert``: the values that change no result (they enter
    no key); every other value must be read by one of the option's tasks.  ``untyped``: values
    that take more than their default's type (a number or ``auto``), checked by the task."""
    fields = [("impl", str, dataclasses.field(default=impl))]
    keys = list(keys if keys is not None else defaults)
    unknown = sorted(set(inert) - set(keys))
    if unknown:
        raise TypeError(f"{name}: inert values {unknown} are not in the schema")
    for key in keys:
        value = defaults[key]
        if isinstance(value, (list, dict)):
            fld = dataclasses.field(default_factory=lambda v=value: type(v)(v))
        else:
            fld = dataclasses.field(default=value)
        # ints may be given where floats are expected (e.g. fx=600)
        typ = float if _type_of(value) is float else _type_of(value)
        fields.append((key, Any if key in untyped else typ, fld))
    cls = dataclasses.make_dataclass(name, fields)
    cls.__inert__ = tuple(inert)
    return cls


def defaults(schema_cls: type, **overrides) -> dict:
    """A schema's default values (without ``impl``) updated with ``overrides``; for calling a
    task directly (tests, notebooks) with the values a run would pass.  Unknown names fail."""
    out = {}
    for f in dataclasses.fields(schema_cls):
        if f.name == "impl":
            continue
        if f.default is not dataclasses.MISSING:
            out[f.name] = f.default
        elif f.default_factory is not dataclasses.MISSING:
            out[f.name] = f.default_factory()
    unknown = sorted(set(overrides) - set(out))
    if unknown:
        raise KeyError(f"{schema_cls.__name__} has no values {unknown}; it has {sorted(out)}")
    out.update(overrides)
    return out
