"""The cache on an S3-compatible object store: moto's server mode, started on loopback.

The fixture starts ``python -m moto.server -H 127.0.0.1 -p PORT`` (moto 5, an in-memory S3
implementation that honours conditional puts, ``If-None-Match: *``) as a separate process,
and points s3fs at it through ``AWS_ENDPOINT_URL`` and dummy credentials, the way a user
points the cache at MinIO or S3.  Each test gets its own bucket.
"""

from __future__ import annotations

import json
import os
import socket
import subprocess
import sys
import threading
import time
import uuid
from pathlib import Path

import numpy as np
import pytest

pytest.importorskip("s3fs")
pytest.importorskip("moto")

from pipeline import cache as cache_cli  # noqa: E402
from pipeline.app import RunError, run  # noqa: E402
from pipeline.graph import build_graph  # noqa: E402
from pipeline.leases import acquire_or_wait  # noqa: E402
from pipeline.store import Store  # noqa: E402
from tests.conftest import in_threads  # noqa: E402
from tests.engine import toy  # noqa: E402

REPO = Path(__file__).resolve().parents[2]


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


@pytest.fixture(scope="session")
def s3_server():
    port = _free_port()
    proc = subprocess.Popen(
        [sys.executable, "-m", "moto.server", "-H", "127.0.0.1", "-p", str(port)],
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
    )
    env = {
        "AWS_ENDPOINT_URL": f"http://127.0.0.1:{port}",
        "AWS_ACCESS_KEY_ID": "test",
        "AWS_SECRET_ACCESS_KEY": "test",
        "AWS_DEFAULT_REGION": "us-east-1",
    }
    saved = {k: os.environ.get(k) for k in env}
    os.environ.update(env)
    deadline = time.monotonic() + 30
    while True:
        try:
            socket.create_connection(("127.0.0.1", port), timeout=0.5).close()
            break
        except OSError:
            assert proc.poll() is None and time.monotonic() < deadline, "moto did not start"
            time.sleep(0.1)
    yield env
    proc.terminate()
    proc.wait(timeout=10)
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.fixture
def bucket(s3_server) -> str:
    import s3fs

    name = f"cache-{uuid.uuid4().hex[:10]}"
    s3fs.S3FileSystem().mkdir(name)
    return f"s3://{name}/cache"


def statuses(manifest) -> dict:
    return {t["name"]: t["status"] for t in manifest["tasks"]}


def _copies(store: Store, key: str) -> list[str]:
    task_dir = f"{store.base}/results/{key.rsplit('-', 1)[0]}"
    store.fs.invalidate_cache()
    names = store.fs.ls(task_dir, detail=False)
    return sorted(p for p in names if p.endswith(".zarr") and f"/{key}." in p)


def test_two_concurrent_writers_of_one_key_one_copy_remains(bucket):
    key = "toy.source-race"
    barrier = threading.Barrier(2)

    def write(i):
        art = toy.Numbers(item=i, values=np.full(100_000, float(i)))
        store = Store(bucket)
        barrier.wait()
        return i, store.write(key, art)

    results = in_threads(write, 2)
    assert sorted(won for _, won in results) == [False, True]  # both succeed, one publishes
    store = Store(bucket)
    winner = next(i for i, won in results if won)
    assert store.read(key).item == winner
    copies = _copies(store, key)
    assert len(copies) == 1  # the loser deleted its copy
    assert store.fs.cat_file(store.location(key)).decode() == copies[0]


def test_two_writer_processes_one_copy_remains(bucket):
    """The same race between two processes (two machines' view of the store)."""
    script = (
        "import sys, numpy as np\n"
        "from pipeline.store import Store\n"
        "from tests.engine import toy\n"
        "i = int(sys.argv[1])\n"
        "ok = Store(sys.argv[2]).write('toy.source-procs', "
        "toy.Numbers(item=i, values=np.full(200_000, float(i))))\n"
        "print('WON' if ok else 'LOST')\n"
    )
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    procs = [
        subprocess.Popen(
            [sys.executable, "-c", script, str(i), bucket],
            env=env,
            cwd=REPO,
            stdout=subprocess.PIPE,
            text=True,
        )
        for i in range(2)
    ]
    outs = [p.communicate(timeout=120)[0].strip().splitlines()[-1] for p in procs]
    assert all(p.returncode == 0 for p in procs)
    assert sorted(outs) == ["LOST", "WON"]
    store = Store(bucket)
    assert len(_copies(store, "toy.source-procs")) == 1
    assert store.read("toy.source-procs").item == outs.index("WON")


def test_a_reader_racing_a_writer_never_fails(bucket):
    key = "toy.source-readrace"
    seen, errors = [], []
    stop = threading.Event()

    def reader():
        store = Store(bucket)
        while not stop.is_set():
            try:
                if store.exists(key):
                    art = store.read(key)
                    seen.append(len(art.values))
            except Exception as exc:  # any failure is the bug this test looks for
                errors.append(exc)

    t = threading.Thread(target=reader)
    t.start()
    try:
        time.sleep(0.2)
        Store(bucket).write(key, toy.Numbers(item=1, values=np.arange(300_000.0)))
        time.sleep(0.5)
    finally:
        stop.set()
        t.join()
    assert not errors
    assert seen and set(seen) == {300_000}


def test_a_run_on_the_object_store_has_the_local_keys_and_results(bucket, tmp_path):
    local = run(toy.config(tmp_path / "local"), tmp_path / "rl")
    first = run(toy.config(bucket), tmp_path / "r1")
    assert [t["key"] for t in first["tasks"]] == [t["key"] for t in local["tasks"]]
    assert set(statuses(first).values()) == {"computed"}
    again = run(toy.config(bucket), tmp_path / "r2")
    assert set(statuses(again).values()) == {"cached"}
    ml = json.loads((tmp_path / "rl" / "metrics.json").read_text())
    assert ml == json.loads((tmp_path / "r2" / "metrics.json").read_text())


def test_two_concurrent_runs_on_the_object_store_compute_once(bucket, tmp_path):
    cfg = toy.config(bucket, dataset__sleep=1.0, dataset__n=3)
    mans = in_threads(lambda i: run(cfg, tmp_path / f"r{i}"), 2)
    for i in range(3):
        sts = sorted(statuses(mans[j])[f"toy.source[{i}]"] for j in range(2))
        assert sts in (["computed", "waited"], ["cached", "computed"]), sts
    assert sum(statuses(mans[j])[f"toy.source[{i}]"] == "waited" for i in range(3) for j in (0, 1))


def test_a_lease_nobody_renews_is_taken_over(bucket):
    """A holder that died without releasing (no heartbeat): after lease_ttl_s of an
    unchanged lease the waiter takes over."""
    store = Store(bucket)
    key = "toy.source-stale"
    assert store.try_lease(key, "dead-host:1:abc") is not None  # and never renewed
    t0 = time.monotonic()
    lease, _ = acquire_or_wait(store, key, "toy.source[stale]", ttl_s=1.0)
    took = time.monotonic() - t0
    assert lease is not None and lease.handle is not None and 1.0 <= took < 10.0
    assert store.lease_info(key)["holder"] == lease.holder
    lease.release()
    assert store.lease_info(key) is None


def test_a_live_holders_heartbeat_keeps_its_lease(bucket):
    store = Store(bucket)
    key = "toy.source-alive"
    lease, _ = acquire_or_wait(store, key, "alive", ttl_s=2.0)
    try:
        t0 = time.monotonic()
        other = Store(bucket)
        got, _ = acquire_or_wait(other, key, "alive", ttl_s=2.0, wait_s=5.0)
        assert time.monotonic() - t0 >= 5.0  # waited the whole wait_s: never taken over
        assert got.handle is None  # computed without a lease after lease_wait_s
        assert store.lease_info(key)["holder"] == lease.holder
        assert store.lease_info(key)["beat"] >= 2
    finally:
        lease.release()


def test_gc_removes_orphaned_copies_on_the_object_store(bucket, tmp_path, capsys):
    run(toy.config(bucket), tmp_path / "r")
    store = Store(bucket)
    key = build_graph(toy.config(bucket)).labels["toy.source[0]"]
    orphan = f"{store.base}/results/toy.source/{key}.deadbeef0000.zarr"
    store.fs.pipe_file(f"{orphan}/zarr.json", b"{}")
    assert orphan in _copies(store, key)
    assert cache_cli.main(["--root", bucket, "gc", "--grace", "0"]) == 0
    assert f"removing {orphan} (orphaned copy)" in capsys.readouterr().out
    assert _copies(store, key) == [store.fs.cat_file(store.location(key)).decode()]
    m = run(toy.config(bucket), tmp_path / "r2")
    assert set(statuses(m).values()) == {"cached"}
    cache_cli.main(["--root", bucket, "ls"])
    assert "4 results" in capsys.readouterr().out


# ------------------------------------------------------------------------------------------
# A dask.distributed cluster of separate processes, the cache on the object store
# ------------------------------------------------------------------------------------------


def _dask(*args: str, env: dict, prefix: tuple = ()) -> subprocess.Popen:
    exe = str(Path(sys.executable).with_name("dask"))
    return subprocess.Popen(
        [*prefix, exe, *args],
        env=env,
        cwd=REPO,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        start_new_session=True,
    )


def _wait_for_workers(address: str, n: int, timeout: float = 60) -> dict:
    from distributed import Client

    with Client(address, timeout=timeout) as client:
        client.wait_for_workers(n, timeout=timeout)
        return client.run(os.getpid)  # {worker address: pid}


@pytest.fixture
def dask_cluster(s3_server):
    """``dask scheduler`` and two ``dask worker`` processes (no nanny: a killed worker stays
    dead), on loopback; yields (address, {worker address: pid}, start_worker)."""
    port = _free_port()
    address = f"tcp://127.0.0.1:{port}"
    env = {**os.environ, "PYTHONPATH": str(REPO)}
    procs = [
        _dask("scheduler", "--host", "127.0.0.1", "--port", str(port), "--no-dashboard", env=env)
    ]

    def start_worker(prefix: tuple = ()) -> subprocess.Popen:
        w = _dask(
            "worker", address, "--nthreads", "1", "--no-nanny", "--no-dashboard",
            env=env, prefix=prefix,
        )  # fmt: skip
        procs.append(w)
        return w

    try:
        start_worker()
        start_worker()
        pids = _wait_for_workers(address, 2)
        yield address, pids, start_worker
    finally:
        for p in procs:
            if p.poll() is None:
                os.killpg(p.pid, 9)
            p.wait(timeout=30)


def test_a_cluster_of_processes_with_a_killed_worker_gives_the_threads_results(
    bucket, tmp_path, dask_cluster
):
    address, pids, _ = dask_cluster
    ref = run(toy.config(tmp_path / "local", dataset__n=4, dataset__sleep=3.0), tmp_path / "ref")
    cfg = toy.config(bucket, dataset__n=4, dataset__sleep=3.0)
    cfg["cluster"] = {"kind": "distributed", "address": address}
    cfg["cache"]["lease_ttl_s"] = 3.0
    out, errors = {}, []

    def go():
        try:
            out["m"] = run(cfg, tmp_path / "dist")
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    t = threading.Thread(target=go)
    t.start()
    store = Store(bucket)
    keys = [build_graph(cfg).labels[f"toy.source[{i}]"] for i in range(4)]
    victim, deadline = None, time.monotonic() + 60
    while victim is None:  # the worker computing a source task, by its lease
        assert time.monotonic() < deadline and not errors, errors
        for key in keys:
            info = store.lease_info(key)
            pid = int(info["holder"].split(":")[1]) if info else None
            if pid in pids.values():
                victim = pid
                break
        time.sleep(0.1)
    os.kill(victim, 9)
    t.join(timeout=180)
    assert not errors, errors
    m = out["m"]
    assert [t["key"] for t in m["tasks"]] == [t["key"] for t in ref["tasks"]]
    assert json.loads((tmp_path / "dist" / "metrics.json").read_text()) == json.loads(
        (tmp_path / "ref" / "metrics.json").read_text()
    )
    assert set(statuses(m).values()) == {"computed"}  # the victim's task too, elsewhere
    assert len(_wait_for_workers(address, 1)) == 1  # the kill really took a worker away
    assert sorted(store.read(key).item for key in keys) == [0, 1, 2, 3]


def test_a_worker_that_does_not_see_a_local_cache_root_fails_clearly(tmp_path, dask_cluster):
    """A local cache.root the worker's machine lacks: simulated by a worker in its own mount
    namespace with an empty file system over the cache's folder."""
    import shutil

    if shutil.which("unshare") is None or os.geteuid() != 0:
        pytest.skip("needs unshare and root to give one worker its own view of the disk")
    address, pids, start_worker = dask_cluster
    shared = tmp_path / "shared"
    shared.mkdir()
    probe = subprocess.run(
        ["unshare", "-m", "--propagation", "private", "true"], capture_output=True
    )
    if probe.returncode != 0:
        pytest.skip(f"unshare -m refused here: {probe.stderr.decode().strip()}")
    # stop the two normal workers; start one that sees an empty tmpfs at `shared`
    from distributed import Client

    with Client(address) as client:
        client.retire_workers(list(pids), close_workers=True)
    start_worker(("unshare", "-m", "--propagation", "private", "sh", "-c",
                  f'mount -t tmpfs none {shared} && exec "$0" "$@"'))  # fmt: skip
    _wait_for_workers(address, 1)
    cfg = toy.config(shared / "cache")
    cfg["cluster"] = {"kind": "distributed", "address": address}
    with pytest.raises(RunError) as err:
        run(cfg, tmp_path / "r")
    msg = str(err.value)
    assert f"does not see the cache root {shared / 'cache'}" in msg
    assert "CACHE_ID: No such file or directory" in msg
    assert not (shared / "cache" / "results" / "toy.source").exists()
