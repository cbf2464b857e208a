"""Shared helpers: running the command line as a user does, locating ../shared/data."""

from __future__ import annotations

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("RECON_DATA", REPO.parent / "shared" / "data"))


def needs_data(name: str):
    return pytest.mark.skipif(not (DATA / name).is_dir(), reason=f"{DATA / name} not present")


def cli(*args: str, timeout: float = 900, env: dict | None = None, check: bool = True):
    """Run ``python -m pipeline ARGS`` from the repository root.

    Returns the finished process; ``.stdout`` holds stdout and stderr interleaved.
    """
    proc = subprocess.run(
        [sys.executable, "-m", "pipeline", *args],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,  # Hydra logs to stdout; keep one stream in order
        text=True,
        timeout=timeout,
        env={**os.environ, **(env or {})},
    )
    if check and proc.returncode != 0:
        raise AssertionError(
            f"pipeline {' '.join(args)} exited {proc.returncode}\n{proc.stdout[-4000:]}"
        )
    return proc


def manifest(run_dir: Path) -> dict:
    return json.loads((Path(run_dir) / "run.json").read_text())


def statuses(man: dict) -> dict[str, str]:
    return {t["name"]: t["status"] for t in man["tasks"]}


def metrics(run_dir: Path) -> dict:
    return json.loads((Path(run_dir) / "metrics.json").read_text())
