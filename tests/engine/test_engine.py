"""Engine: keys, caching, invalidation, atomic publishing, errors, schedulers."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
import zarr

from pipeline.app import RunError, run
from pipeline.graph import build_graph
from pipeline.keys import file_hash, make_key
from pipeline.store import Store
from tests.engine import toy


def statuses(manifest) -> dict:
    return {t["name"]: t["status"] for t in manifest["tasks"]}


def test_golden_key_is_stable():
    # If this changes, every cache in the wild is invalidated: bump deliberately only.
    assert (
        make_key("x", "1", {"b": 2.5, "a": 1}, {"u": ["k1", "k2"]}, {})
        == "x-c3c358f58405e160faa97b51"
    )


def test_key_depends_on_each_ingredient():
    base = make_key("t", "1", {"a": 1}, {"u": "k1"}, {"f": "sha256:00"})
    assert make_key("t", "2", {"a": 1}, {"u": "k1"}, {"f": "sha256:00"}) != base
    assert make_key("t", "1", {"a": 2}, {"u": "k1"}, {"f": "sha256:00"}) != base
    assert make_key("t", "1", {"a": 1}, {"u": "k2"}, {"f": "sha256:00"}) != base
    assert make_key("t", "1", {"a": 1}, {"u": "k1"}, {"f": "sha256:01"}) != base
    assert make_key("t", "1", {"a": 1.0}, {"u": "k1"}, {"f": "sha256:00"}) != base  # 1 vs 1.0
    with pytest.raises(TypeError, match="plain data"):
        make_key("t", "1", {"a": object()}, {}, {})


def test_file_key_is_content_not_path(tmp_path):
    a, b = tmp_path / "a.txt", tmp_path / "b.txt"
    a.write_text("1 2 3")
    b.write_text("1 2 3")
    assert file_hash(a) == file_hash(b)
    g1 = build_graph(toy.config(tmp_path / "c", dataset__file=str(a)))
    g2 = build_graph(toy.config(tmp_path / "c", dataset__file=str(b)))
    assert set(g1.nodes) == set(g2.nodes)
    b.write_text("1 2 4")
    g3 = build_graph(toy.config(tmp_path / "c", dataset__file=str(b)))
    assert set(g3.nodes) != set(g1.nodes)


def test_store_round_trip_local_and_fsspec(tmp_path):
    art = toy.Numbers(item=3, values=np.array([np.nan, 1.5, 2.0]), note="x")
    for root in (tmp_path / "cache", "memory://pipeline-test-cache"):
        store = Store(root)
        assert not store.exists("toy.source-abc")
        assert store.write("toy.source-abc", art, {"label": "l"})
        assert store.exists("toy.source-abc")
        back = store.read("toy.source-abc")
        assert isinstance(back, toy.Numbers) and back.item == 3 and back.note == "x"
        np.testing.assert_array_equal(back.values, art.values)
        assert not store.write("toy.source-abc", art)  # second writer loses, keeps first


def test_second_run_is_all_cached_and_writes_manifest(tmp_path):
    cfg = toy.config(tmp_path / "cache")
    m1 = run(cfg, tmp_path / "run1")
    assert set(statuses(m1).values()) == {"computed"}
    m2 = run(cfg, tmp_path / "run2")
    assert set(statuses(m2).values()) == {"cached"}
    on_disk = json.loads((tmp_path / "run2" / "run.json").read_text())
    assert {"tasks", "exports", "config"} <= set(on_disk)
    for t in on_disk["tasks"]:
        assert {"name", "key", "status", "seconds"} <= set(t)
    assert on_disk["exports"]["total"] == "total.txt"
    metrics = json.loads((tmp_path / "run2" / "metrics.json").read_text())
    assert metrics["toy.total"] == pytest.approx(3 * 6 + 3 * 3)


def test_param_change_reruns_only_dependents(tmp_path):
    root = tmp_path / "cache"
    run(toy.config(root), tmp_path / "r1")
    m = run(toy.config(root, ingest__offset=5.0), tmp_path / "r2")
    st = statuses(m)
    assert st["toy.total"] == "computed"
    assert all(st[f"toy.source[{i}]"] == "cached" for i in range(3))
    m = run(toy.config(root, dataset__n=4), tmp_path / "r3")
    st = statuses(m)
    assert st["toy.source[3]"] == "computed" and st["toy.source[0]"] == "cached"


def test_dry_run_explains_why(tmp_path, capsys):
    root = tmp_path / "cache"
    run(toy.config(root), tmp_path / "r1")
    m = run(toy.config(root, ingest__offset=2.0) | {"dry_run": True}, tmp_path / "r2")
    rows = {r["name"]: r for r in m["tasks"]}
    assert rows["toy.source[0]"]["status"] == "cached"
    assert rows["toy.total"]["status"] == "compute"
    assert "config offset: 0.0 -> 2.0" in rows["toy.total"]["reason"]
    m = run(toy.config(root, dataset__scale=2.0) | {"dry_run": True}, tmp_path / "r3")
    rows = {r["name"]: r for r in m["tasks"]}
    assert "config scale: 1.0 -> 2.0" in rows["toy.source[1]"]["reason"]
    assert "upstream toy.source[0] is recomputed" in rows["toy.total"]["reason"]
    out = capsys.readouterr().out
    assert "to compute" in out and "because:" in out
    assert not Store(root).exists(rows["toy.total"]["key"])  # nothing computed


def test_failing_task_gives_one_paragraph_and_keeps_cache(tmp_path):
    root = tmp_path / "cache"
    run(toy.config(root), tmp_path / "r1")
    with pytest.raises(RunError) as err:
        run(toy.config(root, dataset__n=4, dataset__fail_item=3), tmp_path / "r2")
    msg = str(err.value)
    assert "toy.source[3]" in msg and "refusing on purpose" in msg and "Traceback" not in msg
    manifest = json.loads((tmp_path / "r2" / "run.json").read_text())
    assert statuses(manifest)["toy.source[3]"] == "failed"
    assert (tmp_path / "r2" / "error.log").read_text().startswith("Traceback")
    m = run(toy.config(root), tmp_path / "r3")
    assert set(statuses(m).values()) == {"cached"}


def test_failure_half_way_through_writing_is_never_reused(tmp_path, monkeypatch):
    """A write that dies after some arrays are on disk publishes nothing."""
    from tasks.artifacts import SparseModel

    root = tmp_path / "cache"
    store = Store(root)
    real = zarr.Group.create_array
    calls = {"n": 0}

    def dies_on_second_array(self, *args, **kwargs):
        calls["n"] += 1
        if calls["n"] == 2:
            raise OSError("disk full (injected)")
        return real(self, *args, **kwargs)

    monkeypatch.setattr(zarr.Group, "create_array", dies_on_second_array)
    with pytest.raises(OSError, match="injected"):
        store.write("sfm.map-deadbeef", SparseModel(names=["a"], width=[1], height=[1]))
    assert not store.exists("sfm.map-deadbeef")
    assert not any((root / "tmp").iterdir()), "temporary copy left behind"

    # The same inside a run: the task fails, nothing is published, the re-run computes it.
    calls["n"] = 0
    cfg = toy.config(root, dataset__n=1)
    original = toy.make_numbers

    def two_arrays(params):
        art = original(params)
        return SparseModel(names=[art.note], width=[1], height=[1])

    monkeypatch.setattr(toy, "make_numbers", two_arrays)
    with pytest.raises(RunError, match="injected"):
        run(cfg, tmp_path / "r1")
    monkeypatch.setattr(zarr.Group, "create_array", real)
    key = build_graph(cfg).labels["toy.source[0]"]
    assert not store.exists(key)
    monkeypatch.setattr(toy, "make_numbers", original)
    m = run(cfg, tmp_path / "r2")
    assert statuses(m)["toy.source[0]"] == "computed"


def test_concurrent_writers_of_one_key_both_succeed(tmp_path):
    cfg = toy.config(tmp_path / "cache", dataset__sleep=0.2)
    results, errors = {}, []

    def go(i):
        try:
            results[i] = run(cfg, tmp_path / f"r{i}")
        except Exception as exc:  # pragma: no cover - reported below
            errors.append(exc)

    threads = [threading.Thread(target=go, args=(i,)) for i in range(2)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert not errors
    totals = [json.loads((tmp_path / f"r{i}" / "metrics.json").read_text()) for i in range(2)]
    assert totals[0] == totals[1]


@pytest.mark.parametrize("kind", ["processes", "sync"])
def test_schedulers_give_same_keys_and_results(tmp_path, kind):
    ref = run(toy.config(tmp_path / "a"), tmp_path / "ra")
    cfg = toy.config(tmp_path / "b")
    cfg["cluster"] = {"kind": kind, "workers": 2}
    other = run(cfg, tmp_path / "rb")
    assert [t["key"] for t in ref["tasks"]] == [t["key"] for t in other["tasks"]]
    ma = json.loads((tmp_path / "ra" / "metrics.json").read_text())
    mb = json.loads((tmp_path / "rb" / "metrics.json").read_text())
    assert ma == mb


def test_data_dependent_plan_computes_what_it_needs_while_planning(tmp_path, capsys):
    root = tmp_path / "cache"
    cfg = toy.config(root) | {"sfm": {"impl": "tests.engine.toy:plan_dynamic", "threshold": 4.5}}
    dry = run(cfg | {"dry_run": True}, tmp_path / "dry")
    assert "The plan stops here" in capsys.readouterr().out
    assert not any(Store(root).exists(r["key"]) for r in dry["tasks"])
    m = run(cfg, tmp_path / "r1")
    st = statuses(m)
    # values 3*k + item: item 2 reaches 5 > 4.5, items 0 and 1 do not
    assert set(k for k in st if k.startswith("toy.big")) == {"toy.big[2]"}
    assert st["toy.source[0]"] == "computed" and st["toy.big[2]"] == "computed"
    dry = run(cfg | {"dry_run": True}, tmp_path / "dry2")
    assert {r["status"] for r in dry["tasks"]} == {"cached"}
    m = run(cfg | {"sfm": cfg["sfm"] | {"threshold": 3.5}}, tmp_path / "r2")
    st = statuses(m)
    assert st["toy.big[1]"] == "computed" and st["toy.big[2]"] == "cached"


def _opencv_threads(params: dict):
    import cv2

    from tasks.artifacts import Metrics

    return Metrics(values={"threads": float(cv2.getNumThreads())})


@pytest.mark.parametrize("setting", [1, 2, None])
def test_tasks_run_with_the_configured_opencv_threads(tmp_path, setting):
    """cluster.opencv_threads reaches cv2 inside the task (1: results independent of load)."""
    import cv2

    from pipeline.runner import TaskSpec, _opencv_default_threads, execute

    store = Store(tmp_path / "cache")
    before = cv2.getNumThreads()
    try:
        spec = TaskSpec(
            key=f"probe-{setting}",
            name="probe",
            label="probe",
            fn=_opencv_threads,
            version="1",
            params={},
            inputs={},
            files={},
            describes="probe",
            store_url=store.url,
            index_entry={},
            opencv_threads=setting,
        )
        assert execute(spec)["status"] == "computed"
        got = store.read(spec.key).values["threads"]
        assert got == (_opencv_default_threads() if setting is None else setting)
    finally:
        cv2.setNumThreads(before)
