"""Per-task environment hooks: what a process sets before it runs a task.

The engine knows no domain library.  A task package registers a hook here when it is
imported (``tasks/__init__.py`` sets OpenCV's thread count); the runner applies every hook
before each task, in whichever process runs it, with the value of ``cluster.library_threads``.
"""

from __future__ import annotations

import threading
from collections.abc import Callable

_hooks: list[Callable[[int | None], None]] = []
_lock = threading.Lock()


def register_task_environment(hook: Callable[[int | None], None]) -> Callable:
    """Register ``hook(library_threads)``, called before every task (idempotent)."""
    with _lock:
        if hook not in _hooks:
            _hooks.append(hook)
    return hook


def apply_task_environment(library_threads: int | None) -> None:
    """Run the registered hooks (the runner calls this before each task)."""
    with _lock:
        hooks = list(_hooks)
    for hook in hooks:
        hook(library_threads)
