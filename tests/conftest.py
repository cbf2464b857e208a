"""Shared helpers: running the command line as a user does, locating ../shared/data."""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
DATA = Path(os.environ.get("RECON_DATA", REPO.parent / "shared" / "data"))
CHROMIUM = shutil.which("chromium") or shutil.which("chromium-browser")
CHROMEDRIVER = "/usr/bin/chromedriver"


def shared_cache(tmp_path_factory) -> Path:
    """The cache the end-to-end modules share (one SfM of the built-in scene for them all).
    Under pytest-xdist both test processes share it: it lies in the session's folder above
    theirs, and the cache's leases turn a task one process is computing into a wait for the
    other, never a second computation."""
    base = tmp_path_factory.getbasetemp()
    if os.environ.get("PYTEST_XDIST_WORKER"):
        base = base.parent
    return base / "dense_cache"


# The modules that take minutes, in the order they start (seconds on 2 cores: the temple
# chain 400, the marker scene 440, the report's real runs 490, ...).  Collected first, so that
# pytest-xdist (--dist loadfile) starts them first and the short modules fill the gaps;
# collected in file order (xdist's own order: most tests first) the longest came last and one
# process ran them alone.  The modules that wait for the shared cache's SfM of the built-in
# scene (which the report's runs compute first) come after the ones that do not need it.
LONG_MODULES = (
    "tests/test_e2e_temple.py",  # full
    "tests/test_e2e_marker.py",  # full
    "tests/engine/test_report.py",
    "tests/test_e2e_data.py",
    "tests/test_e2e_array.py",
    "tests/tasks/test_densify_planesweep.py",
    "tests/tasks/test_depth_camera.py",
    "tests/test_e2e_indoor.py",
    "tests/test_e2e_full.py",
    "tests/test_config_keys.py",
    "tests/engine/test_faults.py",
    "tests/tasks/test_densify_pmvs.py",
    "tests/test_e2e_outdoor.py",
    "tests/test_e2e_dynamic.py",
)


def pytest_collection_modifyitems(config, items):
    rank = {m: i for i, m in enumerate(LONG_MODULES)}
    items.sort(key=lambda item: rank.get(item.nodeid.split("::", 1)[0], len(rank)))


def in_threads(fn, n: int) -> list:
    """``[fn(0), ..., fn(n - 1)]``, run at the same time in ``n`` threads; re-raises the first
    exception any of them raised."""
    import threading

    results, errors = [None] * n, []

    def one(i):
        try:
            results[i] = fn(i)
        except BaseException as exc:  # handed to the caller below
            errors.append(exc)

    threads = [threading.Thread(target=one, args=(i,)) for i in range(n)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    if errors:
        raise errors[0]
    return results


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


def kill_after(*args: str, marker: str, count: int, timeout: float = 600) -> int:
    """Run ``python -m pipeline ARGS`` and SIGKILL its whole process group as soon as
    ``count`` log lines contain ``marker`` (e.g. ``"done sfm.extract["``): a kill at a moment
    the test chooses.  Returns how many such lines were seen (``count`` unless the run ended
    first); fails if the marker does not come within ``timeout`` seconds."""
    import signal
    import time

    proc = subprocess.Popen(
        [sys.executable, "-m", "pipeline", *args],
        cwd=REPO,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        start_new_session=True,
    )
    seen, deadline = 0, time.monotonic() + timeout
    assert proc.stdout is not None
    for line in proc.stdout:
        if marker in line:
            seen += 1
            if seen == count:
                break
        assert time.monotonic() < deadline, f"the run never reached {marker!r} {count} times"
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait(timeout=60)
    return seen


def manifest(run_dir: Path) -> dict:
    return json.loads((Path(run_dir) / "run.json").read_text())


def statuses(man: dict) -> dict[str, str]:
    return {t["name"]: t["status"] for t in man["tasks"]}


def metrics(run_dir: Path) -> dict:
    return json.loads((Path(run_dir) / "metrics.json").read_text())


def object_errors(m: dict, objects) -> list[tuple[str, dict]]:
    """Per object of the built-in scene: the relative errors of its measured dimensions, area
    and volume (NaN when it has no volume) from ``metrics.json`` values ``m``; printed."""
    rows = []
    for obj in objects:
        errs = {q: m[f"measure.{obj}.{q}.rel_error"] for q in ("dim_x", "dim_y", "dim_z")}
        errs["area"] = m[f"measure.{obj}.area.rel_error"]
        errs["volume"] = m.get(f"measure.{obj}.volume.rel_error", float("nan"))
        rows.append((obj, errs))
    print(
        "\n"
        + "\n".join(
            f"{o}: " + ", ".join(f"{q} {100 * e:.2f} %" for q, e in r.items()) for o, r in rows
        )
    )
    return rows


@pytest.fixture(scope="session")
def browser():
    if CHROMIUM is None or not Path(CHROMEDRIVER).exists():
        pytest.skip(
            "chromium / chromedriver not installed "
            "(apt-get install -y chromium chromium-driver; .ci/run does it)"
        )
    from selenium import webdriver
    from selenium.webdriver.chrome.service import Service

    opts = webdriver.ChromeOptions()
    opts.binary_location = CHROMIUM
    for arg in ("--headless=new", "--no-sandbox", "--disable-gpu", "--disable-dev-shm-usage"):
        opts.add_argument(arg)
    opts.add_argument("--window-size=1400,1000")
    # WebGL of the report's 3D viewer on the CPU (SwiftShader): asked for by name, as the
    # automatic software fallback is deprecated in Chromium
    opts.add_argument("--enable-unsafe-swiftshader")
    opts.set_capability("goog:loggingPrefs", {"browser": "ALL"})
    # The system chromedriver: selenium-manager never downloads anything.
    driver = webdriver.Chrome(service=Service(CHROMEDRIVER), options=opts)
    yield driver
    driver.quit()
