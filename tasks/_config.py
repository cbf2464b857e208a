"""Config schemas from a stage's documented ``DEFAULT_PARAMS``.

A stage documents its parameters once, as a commented ``DEFAULT_PARAMS`` dict beside the code
that reads them; :func:`schema` turns it into the dataclass that Hydra validates configs
against (``pipeline/config.py`` registers it), so a misspelt key fails at compose time and the
defaults cannot drift apart.  Plain Python: no Hydra import here.
"""

from __future__ import annotations

import dataclasses
from typing import Any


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


def schema(name: str, impl: str, defaults: dict, keys=None) -> type:
    """A dataclass with ``impl`` plus one field per key of ``defaults`` (all, or ``keys``)."""
    fields = [("impl", str, dataclasses.field(default=impl))]
    for key in keys if keys is not None else defaults:
        value = defaults[key]
        if isinstance(value, (list, dict)):
            field = dataclasses.field(default_factory=lambda v=value: type(v)(v))
        else:
            field = dataclasses.field(default=value)
        # ints may be given where floats are expected (e.g. fx=600)
        typ = float if _type_of(value) is float else _type_of(value)
        fields.append((key, typ, field))
    return dataclasses.make_dataclass(name, fields)


def with_defaults(defaults: dict, params: dict | None, stage: str) -> dict:
    """``defaults`` updated with ``params``; a key ``defaults`` lacks is a ValueError."""
    params = dict(params or {})
    unknown = sorted(set(params) - set(defaults))
    if unknown:
        raise ValueError(f"unknown {stage} params {unknown}; known: {sorted(defaults)}")
    return {**defaults, **params}


def configured(g, stage: str) -> bool:
    """Whether the run configures stage ``stage`` (its config section names a planner)."""
    section = (getattr(g, "config", None) or {}).get(stage)
    return isinstance(section, dict) and bool(section.get("impl"))
