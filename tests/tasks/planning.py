"""Helpers for planning tests: stand-in upstream tasks, and running one planned node as the
engine does."""

from __future__ import annotations

from pipeline.taskdef import Params, task


def stand_in(name: str):
    """A declared task named ``name`` that planning tests use as an upstream node: it takes
    any inputs and must never run."""

    @task(name, version="1")
    def never_run(params, **inputs):
        raise AssertionError(f"{name} is a planning stand-in and must not run")

    return never_run


def run_node(node, **inputs):
    """Run one planned task as the engine does: exactly its params (declared config values
    and planner data), its input files as paths, and the given upstream artifacts."""
    return node.fn(Params(node.params, node.label), **node.files, **inputs)


def other_value(name: str, value, alternatives: dict | None = None):
    """Another valid value for config value ``name`` (now ``value``): ``alternatives[name]``
    if given, else not / +1 / x1.25 (0.01 for 0) / each number of a list x1.1 + 0.01."""
    if alternatives and name in alternatives:
        return alternatives[name]
    if isinstance(value, bool):
        return not value
    if isinstance(value, int):
        return value + 1
    if isinstance(value, float):
        return value * 1.25 if value else 0.01
    if isinstance(value, list) and value and all(isinstance(v, (int, float)) for v in value):
        return [v * 1.1 + 0.01 for v in value]
    raise AssertionError(f"{name}={value!r}: give another valid value in the alternatives")
