"""Leases, keep-going runs, cache care (ls/du/gc/verify) and write failures, on a local cache."""

from __future__ import annotations

import errno
import json
import os
import signal
import subprocess
import sys
import textwrap
import time
from pathlib import Path

import numpy as np
import pytest

from pipeline import cache as cache_cli
from pipeline.app import RunError, run
from pipeline.graph import build_graph
from pipeline.leases import acquire_or_wait
from pipeline.store import Store
from tests.engine import toy

REPO = Path(__file__).resolve().parents[2]


def statuses(manifest) -> dict:
    return {t["name"]: t["status"] for t in manifest["tasks"]}


def _toy_runs_script(cache_root, run_dirs: list[Path], sleep: float, offsets: list[float]) -> str:
    """A Python program doing a two-point 'sweep' of the toy pipeline on ``cache_root``: the
    points differ in the total's offset, so the sources are shared work."""
    return textwrap.dedent(
        f"""
        import sys
        from pipeline.app import run
        from tests.engine import toy
        for run_dir, offset in zip({[str(d) for d in run_dirs]!r}, {offsets!r}):
            cfg = toy.config({str(cache_root)!r}, dataset__sleep={sleep}, dataset__n=4,
                             ingest__offset=offset)
            cfg["cluster"] = {{"kind": "threads", "workers": 4}}
            run(cfg, run_dir)
        """
    )


def _start(script: str, **kw) -> subprocess.Popen:
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    return subprocess.Popen(
        [sys.executable, "-c", script],
        cwd=REPO,
        env=env,
        stdout=subprocess.PIPE,
        stderr=subprocess.STDOUT,
        text=True,
        **kw,
    )


def test_two_concurrent_sweeps_compute_each_shared_task_once(tmp_path):
    cache = tmp_path / "cache"
    dirs = [[tmp_path / f"a{i}" for i in range(2)], [tmp_path / f"b{i}" for i in range(2)]]
    procs = [_start(_toy_runs_script(cache, d, 1.5, [0.0, 1.0])) for d in dirs]
    for p in procs:
        out, _ = p.communicate(timeout=120)
        assert p.returncode == 0, out
    mans = [json.loads((d / "run.json").read_text()) for ds in dirs for d in ds]
    by_task: dict[str, list[str]] = {}
    for m in mans:
        for t in m["tasks"]:
            by_task.setdefault(t["name"], []).append(t["status"])
    for i in range(4):
        sts = by_task[f"toy.source[{i}]"]
        assert sts.count("computed") == 1, sts  # once in all four run.json files
        assert "waited" in sts, sts  # the other sweep waited for it
    waited = [t for m in mans for t in m["tasks"] if t["status"] == "waited"]
    assert all(t["seconds_waited"] > 0 for t in waited)
    totals = sorted(json.loads((d / "metrics.json").read_text())["toy.total"] for d in dirs[0])
    assert totals == sorted(
        json.loads((d / "metrics.json").read_text())["toy.total"] for d in dirs[1]
    )


def test_a_killed_lease_holder_is_taken_over_at_once(tmp_path):
    """The holder is SIGKILLed while computing: the kernel frees its lock, the waiter
    computes the task itself (no wait for a timeout) and its run succeeds."""
    cache = tmp_path / "cache"
    cfg = toy.config(cache, dataset__sleep=30.0, dataset__n=1)
    holder = _start(_toy_runs_script(cache, [tmp_path / "killed"], 30.0, [0.0]))
    key = build_graph(cfg).labels["toy.source[0]"]
    store = Store(cache)
    deadline = time.monotonic() + 30
    while store.lease_info(key) is None:
        assert time.monotonic() < deadline, holder.stdout.read()
        time.sleep(0.05)
    holder.send_signal(signal.SIGKILL)
    holder.wait(timeout=30)
    t0 = time.monotonic()
    lease, waited = acquire_or_wait(store, key, "toy.source[0]", ttl_s=600.0)
    assert lease is not None and time.monotonic() - t0 < 5.0
    lease.release()


def test_keep_going_runs_everything_else_and_reports_every_failure(tmp_path):
    cfg = toy.config(tmp_path / "cache", dataset__n=4, dataset__fail_item=2)
    cfg["keep_going"] = True
    with pytest.raises(RunError) as err:
        run(cfg, tmp_path / "r")
    m = json.loads((tmp_path / "r" / "run.json").read_text())
    st = statuses(m)
    assert st["toy.source[2]"] == "failed"
    assert [st[f"toy.source[{i}]"] for i in (0, 1, 3)] == ["computed"] * 3
    assert st["toy.total"] == "not run"
    assert "toy.source[2]" in str(err.value) and "refusing on purpose" in str(err.value)
    assert m["error"] == str(err.value)


def test_keep_going_reports_two_failures_as_two_paragraphs(tmp_path):
    cfg = toy.config(tmp_path / "cache", dataset__n=4, dataset__fail_item=[1, 3])
    cfg["keep_going"] = True
    with pytest.raises(RunError) as err:
        run(cfg, tmp_path / "r")
    m = json.loads((tmp_path / "r" / "run.json").read_text())
    assert sorted(p.split(" ")[1] for p in m["errors"]) == ["toy.source[1]", "toy.source[3]"]
    assert all("refusing on purpose" in p for p in m["errors"])
    assert "2 tasks failed; 1 depending on them did not run" in str(err.value)
    assert (tmp_path / "r" / "error.log").read_text().count("Traceback") == 2


def _leftover_tmp(store: Store, key: str) -> Path:
    """A tmp/ copy as a SIGKILLed writer leaves it."""
    p = store.root / "tmp" / f"{key}.0123456789ab.zarr"
    (p / "values").mkdir(parents=True)
    (p / "values" / "c0").write_bytes(b"x" * 100)
    return p


def test_gc_removes_leftovers_but_not_a_live_writers_copy(tmp_path, capsys):
    root = tmp_path / "cache"
    run(toy.config(root), tmp_path / "r1")
    store = Store(root)
    dead = _leftover_tmp(store, "toy.source-dead")
    live = _leftover_tmp(store, "toy.source-live")
    lease = store.try_lease("toy.source-live", "test")  # its writer is alive
    before = {e["key"] for e in store.entries()}
    assert cache_cli.main(["--root", str(root), "gc"]) == 0
    out = capsys.readouterr().out
    assert not dead.exists() and live.exists()
    assert f"removing {dead}" in out
    assert {e["key"] for e in store.entries()} == before  # no result touched
    store.release_lease("toy.source-live", lease, "test")
    cache_cli.main(["--root", str(root), "gc"])
    assert list((root / "tmp").iterdir()) == []
    m = run(toy.config(root), tmp_path / "r2")
    assert set(statuses(m).values()) == {"cached"}


def test_gc_keep_runs_and_unused_days(tmp_path, capsys):
    root = tmp_path / "cache"
    run(toy.config(root, ingest__offset=1.0), tmp_path / "old")
    time.sleep(0.01)
    run(toy.config(root, ingest__offset=2.0), tmp_path / "new")
    store = Store(root)
    old_total = build_graph(toy.config(root, ingest__offset=1.0)).labels["toy.total"]
    new_total = build_graph(toy.config(root, ingest__offset=2.0)).labels["toy.total"]
    assert cache_cli.main(["--root", str(root), "gc", "--unused-days", "1"]) == 0
    assert store.exists(old_total)  # used minutes ago
    assert cache_cli.main(["--root", str(root), "gc", "--keep-runs", "1", "--dry-run"]) == 0
    assert f"would remove {store.location(old_total)}" in capsys.readouterr().out
    assert store.exists(old_total)
    cache_cli.main(["--root", str(root), "gc", "--keep-runs", "1"])
    assert not store.exists(old_total) and store.exists(new_total)
    m = run(toy.config(root, ingest__offset=2.0), tmp_path / "again")
    assert set(statuses(m).values()) == {"cached"}


def test_ls_and_du_show_each_task_and_size(tmp_path, capsys):
    root = tmp_path / "cache"
    run(toy.config(root, dataset__n=3), tmp_path / "r")
    cache_cli.main(["--root", str(root), "ls"])
    out = capsys.readouterr().out
    assert "4 results, 1 runs recorded" in out
    line = next(x for x in out.splitlines() if x.startswith("toy.source"))
    assert line.split()[1] == "3"
    cache_cli.main(["--root", str(root), "ls", "toy.total"])
    assert build_graph(toy.config(root)).labels["toy.total"] in capsys.readouterr().out
    cache_cli.main(["--root", str(root), "du"])
    out = capsys.readouterr().out
    assert out.splitlines()[1].split()[0] == "toy"
    assert "leftovers" in out and "total" in out


def test_verify_finds_a_damaged_result_and_fix_removes_it(tmp_path, capsys):
    root = tmp_path / "cache"
    run(toy.config(root), tmp_path / "r1")
    store = Store(root)
    key = build_graph(toy.config(root)).labels["toy.source[1]"]
    chunk = next(p for p in Path(store.location(key), "values").rglob("*") if p.is_file())
    chunk.write_bytes(b"garbage")
    assert cache_cli.main(["--root", str(root), "verify"]) == 1
    out = capsys.readouterr().out
    assert f"unreadable: {store.location(key)}" in out and "1 unreadable" in out
    assert cache_cli.main(["--root", str(root), "verify", "--fix"]) == 0
    m = run(toy.config(root), tmp_path / "r2")
    assert statuses(m)["toy.source[1]"] == "computed"
    assert statuses(m)["toy.source[0]"] == "cached"


def test_the_cache_command_defaults_to_the_configured_root(tmp_path):
    out = subprocess.run(
        [sys.executable, "-m", "pipeline.cache", "du"],
        cwd=tmp_path,
        env={**os.environ, "PYTHONPATH": str(REPO)},
        capture_output=True,
        text=True,
        timeout=120,
    )
    assert out.returncode == 0, out.stderr
    assert (tmp_path / "outputs" / "cache" / "results").is_dir()


def test_disk_full_while_writing_names_the_cache_and_keeps_it(tmp_path, monkeypatch):
    root = tmp_path / "cache"
    run(toy.config(root, dataset__n=2), tmp_path / "r1")
    real = Store.write

    def full(self, key, artifact, info=None):
        if key.startswith("toy.source"):
            raise OSError(errno.ENOSPC, "No space left on device", str(self.root / "tmp"))
        return real(self, key, artifact, info)

    monkeypatch.setattr(Store, "write", full)
    with pytest.raises(RunError) as err:
        run(toy.config(root, dataset__n=3), tmp_path / "r2")
    msg = str(err.value)
    assert "No space left on device" in msg and str(root) in msg
    assert "looks like a bug" not in msg and "Fix the input" in msg
    monkeypatch.setattr(Store, "write", real)
    m = run(toy.config(root, dataset__n=2), tmp_path / "r3")
    assert set(statuses(m).values()) == {"cached"}  # nothing cached was lost


def test_disk_full_while_writing_the_run_record_is_a_message(tmp_path, monkeypatch):
    import pipeline.app as app

    root = tmp_path / "cache"
    real = app.write_json

    def full(path, data):
        if path.name == "run.json":
            raise OSError(errno.ENOSPC, "No space left on device", str(path))
        return real(path, data)

    monkeypatch.setattr(app, "write_json", full)
    with pytest.raises(RunError, match=r"run\.json: cannot write the run record \(No space"):
        run(toy.config(root), tmp_path / "r")
    monkeypatch.setattr(app, "write_json", real)
    m = run(toy.config(root), tmp_path / "r")
    assert set(statuses(m).values()) == {"cached"}


def test_leases_are_exclusive_between_open_files(tmp_path):
    store = Store(tmp_path / "cache")
    a = store.try_lease("toy.source-k", "a")
    assert a is not None
    assert store.try_lease("toy.source-k", "b") is None
    assert store.lease_info("toy.source-k")["holder"] == "a"
    store.release_lease("toy.source-k", a, "a")
    assert store.lease_info("toy.source-k") is None
    b = store.try_lease("toy.source-k", "b")
    assert b is not None
    store.release_lease("toy.source-k", b, "b")
    np.testing.assert_equal(len(list((tmp_path / "cache" / "leases").iterdir())), 1)


def test_a_keep_going_sweep_runs_the_points_after_a_failing_one(tmp_path):
    """A Hydra multirun (the built-in scene's four rendered views, ingest only) whose middle
    point fails: with keep_going the last point still runs, and the sweep exits 1."""
    from tests.conftest import cli, manifest

    sweep = tmp_path / "sweep"
    proc = cli(
        "-m",
        "~sfm",
        "dataset.n_views=4",
        "ingest.min_images=3,1000,2",
        "keep_going=true",
        f"hydra.sweep.dir={sweep}",
        f"cache.root={tmp_path / 'cache'}",
        check=False,
    )
    assert proc.returncode == 1
    assert "only 4 usable image(s), at least 1000 are needed" in manifest(sweep / "1")["error"]
    for job in ("0", "2"):
        assert "error" not in manifest(sweep / job)
        assert set(statuses(manifest(sweep / job)).values()) <= {"computed", "cached"}
