"""Library thread counts inside one task (registered with :mod:`pipeline.env`).

OpenCV splits its filters into stripes by the threads free at the moment, so two runs of one
task in parallel can round float sums differently; with one OpenCV thread per task
(``cluster.library_threads=1``, the default) a task's result is bit-identical whatever runs
beside it.  ``None`` restores OpenCV's own choice, read once before it is first changed.
"""

from __future__ import annotations

import functools


@functools.cache
def _opencv_default_threads() -> int:
    import cv2

    return cv2.getNumThreads()


def set_library_threads(n: int | None) -> None:
    """``cv2.setNumThreads(n)`` (None: OpenCV's default) unless already set."""
    import cv2

    want = _opencv_default_threads() if n is None else int(n)
    if cv2.getNumThreads() != want:
        cv2.setNumThreads(want)
