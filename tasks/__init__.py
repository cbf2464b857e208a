"""Stages, grouped by phase; pure functions over numpy arrays and artifacts.

``core/`` and ``io/`` hold what several stages share; each other package holds the stages of
one phase (``datasets``, ``sparse``, ``dense``, ``fusion``, ``surface``, ``analysis``), and no
stage package imports another.  A stage module declares its config schemas (``CONFIGS``), its
tasks (``@task`` from :mod:`pipeline.taskdef`) and a planner per option that says which tasks
it needs; the engine (``pipeline``) does the rest.  See ``ARCHITECTURE.md``.
"""

from pipeline.env import register_task_environment
from tasks.core.threads import set_library_threads

register_task_environment(set_library_threads)
