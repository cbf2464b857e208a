"""Fault campaign: SIGKILL a real run at random moments, resume it, compare with a clean run.

    .venv/bin/python -m tests.engine.fault_campaign [--trials 20] [--seed 0] [--work DIR] \\
        [-- OVERRIDES...]          # default overrides: +experiment=indoor

First one clean run of the pipeline (``python -m pipeline OVERRIDES``) on a cache of its own:
the reference.  Then, on a second cache, ``--trials`` trials, each:

1. removes a random half of the results the faulty cache holds (so that the run has work to
   do, a different part each time; the first trial starts from an empty cache);
2. starts the same command and SIGKILLs its whole process group either at a random moment
   of the expected remaining work (odd trials) or the instant a result is being written,
   i.e. as soon as ``tmp/`` holds a partial result, plus 0-4 ms (even trials: kills inside
   array writes, the moments a torn write would show);
3. records where the kill landed (partial results left in ``tmp/``, results in the cache);
4. runs the command again to completion, then checks: the same task keys as the clean run,
   every result equal to the clean run's (arrays bit-equal, or within 1e-9 relative for the
   few tasks whose libraries thread their sums, e.g. open3d's ICP), ``gc`` leaves ``tmp/``
   empty, and ``verify`` reads every result back.

It prints one line per trial and a summary; exit status 1 if any trial differs.
``tests/engine/test_faults.py`` runs a short variant in the suite.
"""

from __future__ import annotations

import argparse
import json
import os
import random
import shutil
import signal
import subprocess
import sys
import tempfile
import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

REPO = Path(__file__).resolve().parents[2]


@dataclass
class Trial:
    number: int
    mode: str  # "random" | "write"
    removed: int  # results removed before the trial
    killed_at_s: float | None  # None: the run ended before the kill
    partial_writes: int  # partial results in tmp/ right after the kill
    equal: bool
    detail: str

    def line(self) -> str:
        when = (
            f"killed at {self.killed_at_s:5.2f} s"
            if self.killed_at_s is not None
            else "ended before the kill"
        )
        inside = f", {self.partial_writes} write(s) cut" if self.partial_writes else ""
        verdict = "equal to the clean run" if self.equal else f"DIFFERS: {self.detail}"
        return (
            f"trial {self.number:2d} [{self.mode:6s}] removed {self.removed:3d} results, "
            f"{when}{inside}: {verdict}"
        )


def _cmd(overrides: list[str], cache: Path, run_dir: Path) -> list[str]:
    return [
        sys.executable,
        "-m",
        "pipeline",
        *overrides,
        f"cache.root={cache}",
        f"hydra.run.dir={run_dir}",
    ]


def _run(overrides, cache, run_dir) -> tuple[dict, float]:
    t0 = time.perf_counter()
    proc = subprocess.run(_cmd(overrides, cache, run_dir), cwd=REPO, capture_output=True, text=True)
    if proc.returncode != 0:
        raise RuntimeError(f"run failed ({proc.returncode}):\n{proc.stdout[-3000:]}")
    return json.loads((run_dir / "run.json").read_text()), time.perf_counter() - t0


WRITE_ATTEMPTS = 5  # a "write" trial starts the run again (resuming) until a kill cuts a write


def _kill_run(overrides, cache, run_dir, mode, delay_s, rng) -> tuple[float | None, int]:
    """Start a run, SIGKILL it; returns (seconds at the kill or None, partial writes).

    In ``write`` mode a kill that came just after the write it aimed at (a loaded machine
    can let a short write finish between seeing it and the signal) leaves no partial
    result: the run is started again on the same cache, resuming, and killed at its next
    write, up to :data:`WRITE_ATTEMPTS` times."""
    for _attempt in range(WRITE_ATTEMPTS if mode == "write" else 1):
        at, partial = _kill_once(overrides, cache, run_dir, mode, delay_s, rng)
        if at is None or partial:
            break
    return at, partial


def _kill_once(overrides, cache, run_dir, mode, delay_s, rng) -> tuple[float | None, int]:
    proc = subprocess.Popen(
        _cmd(overrides, cache, run_dir),
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )
    t0 = time.perf_counter()
    tmp = cache / "tmp"
    deadline = t0 + delay_s
    while proc.poll() is None:
        now = time.perf_counter()
        if mode == "random" and now >= deadline:
            break
        if mode == "write" and now >= t0 + 2.0 and tmp.is_dir() and any(tmp.iterdir()):
            # a few ms at most: a 320x240 render is written in ~15 ms since the store's
            # slabs and zstd level 1 (0-40 ms let every write of the suite's trial finish)
            time.sleep(rng.uniform(0.0, 0.004))
            break
        time.sleep(0.002 if mode == "write" else 0.01)
    if proc.poll() is not None:
        return None, 0
    at = time.perf_counter() - t0
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    partial = len(list(tmp.iterdir())) if tmp.is_dir() else 0
    return at, partial


def _equal(a, b) -> str:
    """'' when two stored artifacts are equal (arrays within 1e-9 relative), else why not."""
    import dataclasses

    if type(a) is not type(b):
        return f"types {type(a).__name__} / {type(b).__name__}"
    for f in dataclasses.fields(a):
        x, y = getattr(a, f.name), getattr(b, f.name)
        if isinstance(x, np.ndarray):
            if x.shape != y.shape or x.dtype != y.dtype:
                return f"{f.name}: {x.shape} {x.dtype} / {y.shape} {y.dtype}"
            if x.dtype.kind in "fc":
                if not np.allclose(x, y, rtol=1e-9, atol=1e-12, equal_nan=True):
                    return f"{f.name}: max difference {np.nanmax(np.abs(x - y)):.3g}"
            elif not np.array_equal(x, y):
                return f"{f.name}: arrays differ"
        elif json.dumps(x, sort_keys=True, default=str) != json.dumps(
            y, sort_keys=True, default=str
        ):
            if not _close_plain(x, y):
                return f"{f.name}: {str(x)[:80]} / {str(y)[:80]}"
    return ""


def _close_plain(x, y) -> bool:
    if isinstance(x, float) and isinstance(y, float):
        return bool(np.isclose(x, y, rtol=1e-9, atol=1e-12, equal_nan=True))
    if isinstance(x, dict) and isinstance(y, dict):
        return x.keys() == y.keys() and all(_close_plain(x[k], y[k]) for k in x)
    if isinstance(x, list) and isinstance(y, list):
        return len(x) == len(y) and all(_close_plain(u, v) for u, v in zip(x, y))
    return x == y


def _compare(clean: dict, final: dict, ref_store, store) -> str:
    keys = [t["key"] for t in clean["tasks"]]
    if [t["key"] for t in final["tasks"]] != keys:
        return "the task keys differ from the clean run's"
    for key in keys:
        why = _equal(ref_store.read(key), store.read(key))
        if why:
            return f"{key}: {why}"
    return ""


def campaign(
    overrides: list[str], trials: int, work: Path, seed: int = 0, echo=print
) -> tuple[list[Trial], float]:
    """Run the campaign in ``work`` (two caches and the run folders); returns the trials
    and the clean run's seconds."""
    from pipeline.cache import main as cache_main
    from pipeline.store import Store

    rng = random.Random(seed)
    ref_cache, cache = work / "clean_cache", work / "cache"
    clean, clean_s = _run(overrides, ref_cache, work / "clean")
    echo(f"clean run: {len(clean['tasks'])} tasks in {clean_s:.1f} s")
    ref_store = Store(ref_cache)
    out = []
    for n in range(1, trials + 1):
        store = Store(cache)
        entries = list(store.entries())
        victims = rng.sample(entries, len(entries) // 2) if entries else []
        for e in victims:
            store.remove(e["path"])
        mode = "write" if n % 2 == 0 else "random"
        share = (len(victims) / len(entries)) if entries else 1.0
        delay = rng.uniform(0.5, max(1.0, clean_s * share))
        at, partial = _kill_run(overrides, cache, work / f"killed_{n}", mode, delay, rng)
        final, _ = _run(overrides, cache, work / f"resumed_{n}")
        why = _compare(clean, final, ref_store, store)
        with open(os.devnull, "w") as null:
            stdout, sys.stdout = sys.stdout, null
            try:
                cache_main(["--root", str(cache), "gc"])
                unreadable = cache_main(["--root", str(cache), "verify"])
            finally:
                sys.stdout = stdout
        left = list((cache / "tmp").iterdir())
        if not why and left:
            why = f"tmp/ not empty after gc: {[p.name for p in left]}"
        if not why and unreadable:
            why = "verify found unreadable results"
        trial = Trial(n, mode, len(victims), at, partial, not why, why)
        echo(trial.line())
        out.append(trial)
    return out, clean_s


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--trials", type=int, default=20)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--work", type=Path, help="folder for the caches and runs (default: temp)")
    ap.add_argument("overrides", nargs="*", default=["+experiment=indoor"])
    a = ap.parse_args()
    work = a.work or Path(tempfile.mkdtemp(prefix="fault_campaign_"))
    try:
        trials, clean_s = campaign(a.overrides, a.trials, work, a.seed)
    finally:
        if a.work is None:
            shutil.rmtree(work, ignore_errors=True)
    ok = sum(t.equal for t in trials)
    killed = sum(t.killed_at_s is not None for t in trials)
    cut = sum(t.partial_writes > 0 for t in trials)
    print(
        f"\n{ok} of {len(trials)} trials equal to the clean run; {killed} killed mid-run, "
        f"{cut} of them inside a write; clean run {clean_s:.0f} s"
    )
    sys.exit(0 if ok == len(trials) else 1)


if __name__ == "__main__":
    main()
