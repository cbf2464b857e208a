"""The engine's contract with the stages: what a task returns, and how it says what went wrong.

* :class:`Artifact`: base of every task result, a dataclass whose fields are numpy arrays or
  plain JSON data.  Each subclass is stored under a **registered, stable name** and a format
  version given where it is defined (``class DepthMap(Artifact, stored_as="depth_map")``),
  never under its module path, so moving the class to another module leaves every stored
  result readable.
* :class:`InputError`: bad input a user can fix; the message names the file or value.
* :class:`Metrics`: flat dotted metric names to numbers, merged into ``metrics.json``.
* :data:`Progress`: the optional ``progress(message)`` callable the runner hands a task that
  takes a ``progress`` argument (rate-limited log lines for long work).
"""

from __future__ import annotations

import importlib
from collections.abc import Callable
from dataclasses import dataclass, field

import numpy as np

Progress = Callable[[str], None] | None

_REGISTRY: dict[str, type] = {}


def empty(*shape, dtype=np.float64):
    """A dataclass field defaulting to a zero-size array: ``K: np.ndarray = empty(0, 3, 3)``."""
    return field(default_factory=lambda: np.zeros(shape, dtype=dtype))


@dataclass
class Artifact:
    """Base class of every task result.

    Subclasses name their stored type: ``class PointCloud(Artifact, stored_as="point_cloud")``
    (optionally ``format_version=2`` when the fields change meaning).  The name is what the
    store records; two classes may not claim one name.
    """

    __stored_as__ = ""
    __format_version__ = 1

    def __init_subclass__(cls, *, stored_as: str | None = None, format_version: int = 1, **kw):
        super().__init_subclass__(**kw)
        if not stored_as:
            raise TypeError(
                f"{cls.__module__}.{cls.__qualname__}: an Artifact needs a stable stored name "
                "(class X(Artifact, stored_as='x'))"
            )
        other = _REGISTRY.get(stored_as)
        if other is not None and other.__qualname__ != cls.__qualname__:
            raise TypeError(
                f"artifact name {stored_as!r} is claimed by {other.__module__}.{other.__qualname__}"
                f" and {cls.__module__}.{cls.__qualname__}"
            )
        cls.__stored_as__ = stored_as
        cls.__format_version__ = int(format_version)
        _REGISTRY[stored_as] = cls


def stored_name(cls_or_obj) -> tuple[str, int]:
    """(stored name, format version) of an artifact class or instance."""
    cls = cls_or_obj if isinstance(cls_or_obj, type) else type(cls_or_obj)
    if not issubclass(cls, Artifact) or not cls.__stored_as__:
        raise TypeError(f"{cls.__qualname__} is not a registered Artifact")
    return cls.__stored_as__, cls.__format_version__


def artifact_type(name: str, module_hint: str = "") -> type:
    """The class registered as ``name``; ``module_hint`` (where it was defined when stored) is
    imported first if the name is not registered yet in this process.  Raises KeyError."""
    if name not in _REGISTRY and module_hint:
        try:
            importlib.import_module(module_hint)
        except ImportError:
            pass  # the class moved; it registers itself when its new module is imported
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(
            f"no artifact type is registered as {name!r} (import the module that defines it)"
        ) from None


class InputError(Exception):
    """Bad input a user can fix; the message names the file (or value) and the problem."""


@dataclass
class Metrics(Artifact, stored_as="metrics"):
    """Flat dotted metric names to numbers (merged into ``metrics.json``)."""

    values: dict = field(default_factory=dict)


def export_metrics(metrics: Metrics, run_dir) -> dict:
    """The ``exports=`` of a task returning :class:`Metrics`: it writes no file; the engine
    merges every exported Metrics artifact into ``metrics.json``."""
    return {}
