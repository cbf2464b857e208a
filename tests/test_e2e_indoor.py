"""End to end on the built-in indoor scene, through the command line as a user runs it."""

from __future__ import annotations

import subprocess
import sys
from pathlib import Path

import pytest

from tests.conftest import REPO, cli, kill_after, manifest, metrics, shared_cache, statuses

pytestmark = pytest.mark.slow

# These tests are about the engine and SfM; the dense stages have their own end-to-end tests.
SFM_ONLY = ["+experiment=indoor_dense", "~views", "~densify", "~fuse"]
# A smaller scene for the engine behaviours (kill, concurrency, clusters, sweeps): 12 views
# at 320x240 (the same field of view), which SfM registers in a fifth of the 24 views' time.
SMALL = [
    *SFM_ONLY,
    "dataset.n_views=12",
    "dataset.width=320",
    "dataset.height=240",
    "dataset.fx=262.5",
    "dataset.fy=262.5",
]
UPSTREAM = ("dataset.", "ingest.", "sfm.extract")


def _run(tmp: Path, name: str, *args: str, cache: Path | None = None, **kw):
    run_dir = tmp / name
    proc = cli(*args, f"hydra.run.dir={run_dir}", f"cache.root={cache or tmp / 'cache'}", **kw)
    return run_dir, proc


@pytest.fixture(scope="module")
def indoor(tmp_path_factory):
    """The SfM part of the README's job, on the cache the e2e modules share (their SfM of the
    built-in scene is this one: whichever module comes first computes it)."""
    tmp = tmp_path_factory.mktemp("indoor")
    cache = shared_cache(tmp_path_factory)
    run_dir, proc = _run(tmp, "first", *SFM_ONLY, cache=cache)
    return tmp, cache, run_dir, proc


def test_indoor_run_folder_and_sfm_accuracy(indoor):
    tmp, _, run_dir, proc = indoor
    man = manifest(run_dir)
    assert {"tasks", "exports", "config"} <= set(man)
    for rel in ("sparse/cameras.txt", "sparse/images.txt", "sparse/points3D.txt", "sparse.ply"):
        assert (run_dir / rel).is_file(), rel
    assert man["exports"]["sparse"] == "sparse" and man["exports"]["metrics"] == "metrics.json"
    assert (run_dir / "ground_truth" / "objects.json").is_file()
    m = metrics(run_dir)
    assert m["sfm.registered_views"] == 24 and m["sfm.total_views"] == 24
    assert m["sfm.mean_reprojection_error_px"] <= 0.7
    assert m["sfm.camera_center_rmse_rel"] <= 0.005
    assert m["sfm.rotation_error_deg"] <= 0.2
    # per-view work is one task per view
    st = statuses(man)
    assert sum(n.startswith("sfm.extract[") for n in st) == 24
    assert sum(n.startswith("ingest.image[") for n in st) == 24
    assert "Traceback" not in proc.stdout


def test_rerun_is_all_cached(indoor):
    tmp, cache, first, _ = indoor
    run_dir, proc = _run(tmp, "again", *SFM_ONLY, cache=cache)
    st = statuses(manifest(run_dir))
    assert set(st.values()) == {"cached"}, {k: v for k, v in st.items() if v != "cached"}
    assert metrics(run_dir) == metrics(first)
    assert "cache hit sfm.map-" in proc.stdout


def test_matching_option_reruns_matching_and_what_follows_only(small_clean):
    tmp = small_clean.parent  # its cache: tmp / "cache"
    run_dir, _ = _run(tmp, "ratio", *SMALL, "sfm.max_ratio=0.75")
    st = statuses(manifest(run_dir))
    assert st["sfm.match"] == "computed" and st["sfm.map"] == "computed"
    assert st["sfm.metrics"] == "computed"
    upstream = {k: v for k, v in st.items() if k.startswith(UPSTREAM)}
    assert upstream and set(upstream.values()) == {"cached"}


def test_dry_run_names_the_changed_value(indoor):
    tmp, cache, _, _ = indoor
    run_dir, proc = _run(tmp, "dry", *SFM_ONLY, "sfm.max_ratio=0.7", "dry_run=true", cache=cache)
    assert "config max_ratio: 0.8 -> 0.7" in proc.stdout, proc.stdout[-3000:]
    assert "cached" in proc.stdout and not (run_dir / "run.json").exists()


def test_misspelt_key_fails_at_compose_time(tmp_path):
    proc = cli("+experiment=indoor", "sfm.max_ratoi=0.7", f"hydra.run.dir={tmp_path}", check=False)
    assert proc.returncode != 0
    assert "max_ratoi" in proc.stdout
    assert not (tmp_path / "run.json").exists()


def test_sweep_computes_shared_work_once(tmp_path):
    cache = tmp_path / "cache"
    proc = cli(
        "-m",
        *SMALL,
        "sfm.max_ratio=0.8,0.7",
        f"hydra.sweep.dir={tmp_path / 'sweep'}",
        f"cache.root={cache}",
    )
    jobs = [manifest(tmp_path / "sweep" / str(i)) for i in range(2)]
    computed: dict[str, int] = {}
    for man in jobs:
        for t in man["tasks"]:
            computed[t["name"]] = computed.get(t["name"], 0) + (t["status"] == "computed")
    shared = {k: v for k, v in computed.items() if k.startswith(UPSTREAM)}
    assert shared and set(shared.values()) == {1}, shared
    assert computed["sfm.match"] == 2, proc.stdout


@pytest.fixture(scope="module")
def small_clean(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("small")
    run_dir, _ = _run(tmp, "clean", *SMALL)
    return run_dir


def _sparse_points(run_dir: Path) -> list[str]:
    lines = (run_dir / "sparse" / "points3D.txt").read_text().splitlines()
    return [ln for ln in lines if not ln.startswith("#")]


def test_kill_then_resume_equals_clean_run(tmp_path, small_clean):
    cache = tmp_path / "cache"
    # Kill in the middle of the per-view feature extraction (some views done, some not).
    seen = kill_after(
        *SMALL,
        f"cache.root={cache}",
        f"hydra.run.dir={tmp_path / 'killed'}",
        marker="done sfm.extract[",
        count=3,
        timeout=300,
    )
    assert seen == 3
    run_dir, _ = _run(tmp_path, "resumed", *SMALL, cache=cache)
    st = statuses(manifest(run_dir))
    extract = [v for k, v in st.items() if k.startswith("sfm.extract[")]
    assert "cached" in extract and "computed" in extract
    assert metrics(run_dir) == metrics(small_clean)
    assert _sparse_points(run_dir) == _sparse_points(small_clean)
    assert [t["key"] for t in manifest(run_dir)["tasks"]] == [
        t["key"] for t in manifest(small_clean)["tasks"]
    ]


def test_two_runs_at_once_on_one_cache(tmp_path, small_clean):
    cache = tmp_path / "cache"
    logs = [open(tmp_path / f"r{i}.log", "w") for i in range(2)]  # noqa: SIM115
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "pipeline",
                *SMALL,
                f"cache.root={cache}",
                f"hydra.run.dir={tmp_path / f'r{i}'}",
            ],
            cwd=REPO,
            stdout=logs[i],
            stderr=subprocess.STDOUT,
        )
        for i in range(2)
    ]
    codes = [p.wait(timeout=900) for p in procs]
    for f in logs:
        f.close()
    assert codes == [0, 0], [(tmp_path / f"r{i}.log").read_text()[-3000:] for i in range(2)]
    m0, m1 = metrics(tmp_path / "r0"), metrics(tmp_path / "r1")
    assert m0 == m1 == metrics(small_clean)
    assert _sparse_points(tmp_path / "r0") == _sparse_points(tmp_path / "r1")
    assert not list((cache / "tmp").iterdir())


def test_distributed_cluster_gives_same_keys_and_results(tmp_path, small_clean):
    run_dir, _ = _run(tmp_path, "dist", *SMALL, "cluster=distributed", "cluster.workers=2")
    assert [t["key"] for t in manifest(run_dir)["tasks"]] == [
        t["key"] for t in manifest(small_clean)["tasks"]
    ]
    assert metrics(run_dir) == metrics(small_clean)
    assert _sparse_points(run_dir) == _sparse_points(small_clean)
