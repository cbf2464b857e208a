"""Shared by the sweep benchmarks: run ``python -m pipeline -m ...`` as a user does."""

from __future__ import annotations

import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]


def run_pipeline_sweep(overrides: list[str]) -> float:
    """Run a Hydra multirun of the pipeline from the repository root; its wall seconds.

    Prints the command; on failure prints the end of its output and exits.
    """
    return run_pipeline(["-m", *overrides])


def run_pipeline(args: list[str]) -> float:
    """Run ``python -m pipeline ARGS`` from the repository root; its wall seconds.

    Prints the command; on failure prints the end of its output and exits.
    """
    cmd = [sys.executable, "-m", "pipeline", *args]
    print("$", " ".join(cmd[1:]), flush=True)
    t0 = time.perf_counter()
    proc = subprocess.run(
        cmd, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    if proc.returncode != 0:
        print(proc.stdout[-4000:])
        raise SystemExit(f"the run failed ({proc.returncode})")
    return time.perf_counter() - t0
