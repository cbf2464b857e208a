"""Engine: keys, caching, invalidation, atomic publishing, errors, schedulers."""

from __future__ import annotations

import json
from dataclasses import dataclass

import numpy as np
import pytest
import zarr

from pipeline.app import RunError, run
from pipeline.graph import build_graph
from pipeline.keys import file_hash, make_key
from pipeline.store import Store
from pipeline.taskdef import task
from tests.conftest import in_threads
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


def test_a_cache_hit_records_what_computing_it_took(tmp_path):
    """run.json: a cached task's compute_seconds are those of the run that computed it, so
    that a sweep job's cost on an empty cache is the sum over its tasks."""
    cfg = toy.config(tmp_path / "cache")
    m1 = run(cfg, tmp_path / "run1")
    m2 = run(cfg, tmp_path / "run2")
    first = {t["key"]: t for t in m1["tasks"]}
    for t in m2["tasks"]:
        assert t["status"] == "cached" and t["seconds"] == 0.0
        assert t["compute_seconds"] == pytest.approx(first[t["key"]]["seconds"], abs=1e-3)
        assert first[t["key"]]["compute_seconds"] == first[t["key"]]["seconds"]
    store = Store(tmp_path / "cache")
    assert store.info("toy.nothing-000") is None
    key = m2["tasks"][0]["key"]
    assert store.info(key)["seconds"] == pytest.approx(first[key]["seconds"], abs=1e-3)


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
    from tasks.core.artifacts import SparseModel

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

    @task("toy.source", version="1", reads=("scale", "sleep", "fail_item"))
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
    in_threads(lambda i: run(cfg, tmp_path / f"r{i}"), 2)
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


@task("probe", version="1")
def _opencv_threads(params):
    import cv2

    from pipeline.artifacts import Metrics

    return Metrics(values={"threads": float(cv2.getNumThreads())})


@pytest.mark.parametrize("setting", [1, 2, None])
def test_tasks_run_with_the_configured_library_threads(tmp_path, setting):
    """cluster.library_threads reaches cv2 inside the task through the environment hook that
    tasks/ registers (1: results independent of load)."""
    import cv2

    from pipeline.runner import TaskSpec, execute
    from tasks.core.threads import _opencv_default_threads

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
            library_threads=setting,
        )
        assert execute(spec)["status"] == "computed"
        got = store.read(spec.key).values["threads"]
        assert got == (_opencv_default_threads() if setting is None else setting)
    finally:
        cv2.setNumThreads(before)


# -- the contract: declared reads, keys from contents, stable types, complete results --------


def test_a_task_gets_exactly_its_declared_values(tmp_path):
    """Only declared values enter a key; a value no task declares changes no key."""
    g1 = build_graph(toy.config(tmp_path / "c"))
    node = g1.nodes[g1.labels["toy.source[0]"]]
    assert dict(node.params) == {"scale": 1.0, "sleep": 0.0, "fail_item": None, "item": 0}
    assert node.reads == ("dataset.scale", "dataset.sleep", "dataset.fail_item")
    g2 = build_graph(toy.config(tmp_path / "c", dataset__unrelated=7))
    assert set(g1.nodes) == set(g2.nodes)
    g3 = build_graph(toy.config(tmp_path / "c", dataset__scale=2.0))
    changed = {n.label for k, n in g3.nodes.items() if k not in g1.nodes}
    # the sources declare dataset.scale; the total changes only through its inputs' keys
    assert changed == {"toy.source[0]", "toy.source[1]", "toy.source[2]", "toy.total"}


@task("toy.sneaky", version="1", reads=("offset",))
def _sneaky(params):
    params.get("scale", 1.0)  # not declared: must fail, even with a default
    return toy.Numbers(item=0)


def test_reading_an_undeclared_value_fails_loudly(tmp_path):
    from pipeline.taskdef import Params, UndeclaredRead

    with pytest.raises(UndeclaredRead, match="does not declare"):
        _sneaky(Params({"offset": 0.0}, "toy.sneaky"))

    @dataclass(frozen=True)
    class Out:
        node: object

    import tests.engine.toy as t

    t.plan_sneaky = lambda cfg, g: Out(g.task(_sneaky))
    cfg = toy.config(tmp_path / "c") | {
        "sfm": {"impl": "tests.engine.toy:plan_sneaky", "offset": 0}
    }
    with pytest.raises(RunError, match="reads 'scale', which it does not declare"):
        run(cfg, tmp_path / "r")


def test_a_declared_value_missing_from_the_config_is_a_plan_error(tmp_path):
    from pipeline.graph import PlanError

    cfg = toy.config(tmp_path / "c")
    del cfg["dataset"]["sleep"]
    with pytest.raises(PlanError, match="dataset.sleep"):
        build_graph(cfg)


def test_planners_return_typed_outputs(tmp_path):
    import tests.engine.toy as t

    t.plan_dict = lambda cfg, g: {"items": []}
    cfg = toy.config(tmp_path / "c") | {"sfm": {"impl": "tests.engine.toy:plan_dict"}}
    with pytest.raises(RunError, match="returned dict"):
        run(cfg, tmp_path / "r")


def test_moving_a_data_folder_keeps_every_key(tmp_path):
    a = tmp_path / "one" / "data"
    a.mkdir(parents=True)
    (a / "n.txt").write_text("1 2 3")
    g1 = build_graph(toy.config(tmp_path / "c", dataset__file=str(a / "n.txt")))
    b = tmp_path / "elsewhere" / "moved"
    b.parent.mkdir()
    a.rename(b)
    g2 = build_graph(toy.config(tmp_path / "c", dataset__file=str(b / "n.txt")))
    assert set(g1.nodes) == set(g2.nodes)
    for node in g2.nodes.values():
        assert str(tmp_path) not in json.dumps(node.params)


def test_stat_cache_avoids_rereading_and_notices_changes(tmp_path, monkeypatch):
    import pipeline.keys as keys

    f = tmp_path / "f.bin"
    f.write_bytes(b"abc")
    cache = tmp_path / "stat"
    h = file_hash(f, cache)
    assert len(list(cache.iterdir())) == 1
    keys._memo.clear()  # a new process: only the stat cache remembers
    opened = []
    real_open = open
    monkeypatch.setattr(
        "builtins.open", lambda p, *a, **k: opened.append(p) or real_open(p, *a, **k)
    )
    assert file_hash(f, cache) == h and not opened
    monkeypatch.undo()
    f.write_bytes(b"abd")  # same size, new mtime
    assert file_hash(f, cache) != h


def test_a_result_without_its_completion_record_is_recomputed(tmp_path, caplog):
    root = tmp_path / "cache"
    cfg = toy.config(root)
    run(cfg, tmp_path / "r1")
    store = Store(root)
    key = build_graph(cfg).labels["toy.source[1]"]
    path = store._local_path(key)
    (path / "COMPLETE").unlink()
    with caplog.at_level("WARNING"):
        m = run(cfg, tmp_path / "r2")
    assert str(path) in caplog.text and "no completion record" in caplog.text
    st = statuses(m)
    assert st["toy.source[1]"] == "computed" and st["toy.source[0]"] == "cached"
    assert (path / "COMPLETE").is_file()
    assert len(list((root / "quarantine").iterdir())) == 1


def test_a_dry_run_reports_an_incomplete_result_and_moves_nothing(tmp_path):
    root = tmp_path / "cache"
    cfg = toy.config(root)
    run(cfg, tmp_path / "r1")
    path = Store(root)._local_path(build_graph(cfg).labels["toy.source[1]"])
    (path / "COMPLETE").unlink()
    m = run(cfg | {"dry_run": True}, tmp_path / "dry")
    rows = {r["name"]: r["status"] for r in m["tasks"]}
    assert rows["toy.source[1]"] == "compute" and rows["toy.source[0]"] == "cached"
    assert path.is_dir() and not (root / "quarantine").exists()


def test_moving_an_artifact_class_keeps_stored_results_readable(tmp_path):
    """Results are stored under the registered name, not the module path."""
    import sys
    import types

    import pipeline.artifacts as A

    store = Store(tmp_path / "cache")

    @dataclass
    class Probe(A.Artifact, stored_as="test.moving_probe"):
        value: float = 0.0
        arr: np.ndarray = A.empty(0)

    Probe.__module__ = "tests.engine.old_place_that_no_longer_exists"
    store.write("probe-1", Probe(value=2.5, arr=np.arange(3.0)))
    # "move" the class: a new module defines it, the old one is gone
    del A._REGISTRY["test.moving_probe"]
    moved = types.ModuleType("tests.engine.new_place")
    sys.modules["tests.engine.new_place"] = moved
    exec(
        "from dataclasses import dataclass\n"
        "import numpy as np\n"
        "import pipeline.artifacts as A\n"
        "@dataclass\n"
        "class Probe(A.Artifact, stored_as='test.moving_probe'):\n"
        "    value: float = 0.0\n"
        "    arr: np.ndarray = A.empty(0)\n",
        moved.__dict__,
    )
    try:
        back = store.read("probe-1")
        assert type(back) is moved.Probe and back.value == 2.5
        np.testing.assert_array_equal(back.arr, np.arange(3.0))
    finally:
        del sys.modules["tests.engine.new_place"]
        del A._REGISTRY["test.moving_probe"]


def test_two_classes_cannot_claim_one_stored_name():
    import pipeline.artifacts as A

    with pytest.raises(TypeError, match="claimed by"):

        @dataclass
        class Other(A.Artifact, stored_as="toy.numbers"):
            x: int = 0

    with pytest.raises(TypeError, match="stable stored name"):

        @dataclass
        class Nameless(A.Artifact):
            x: int = 0


def test_a_cache_root_that_is_a_file_is_a_clear_error(tmp_path):
    root = tmp_path / "not-a-folder"
    root.write_text("x")
    with pytest.raises(RunError, match="cache.root=.*is a file"):
        run(toy.config(root), tmp_path / "r")
