"""Reading a :class:`~tasks.core.artifacts.ViewSelection`: source views by name, held-out views."""

from __future__ import annotations

import numpy as np

from tasks.core.artifacts import ViewSelection


def held_out_of(sel: ViewSelection) -> np.ndarray:
    """(N,) bool held-out views of a selection (all False for one made before views.holdout)."""
    held = np.asarray(getattr(sel, "held_out", np.zeros(0, bool)), bool)
    if held.shape != (len(sel.names),):
        return np.zeros(len(sel.names), bool)
    return held


def source_names(sel: ViewSelection, i: int) -> list[str]:
    """Names of view i's source views, best first."""
    return [sel.names[j] for j in np.asarray(sel.sources[i]) if j >= 0]
