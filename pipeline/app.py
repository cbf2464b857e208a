"""The entry point: ``python -m pipeline [overrides]``.

Composes the Hydra config, builds the graph, runs it (or prints the plan with
``dry_run=true``), then writes the run folder: ``run.json``, the exports of the stages that
ran, ``metrics.json`` and ``report.html`` (:mod:`pipeline.report`).  Errors become one
paragraph naming the task and its input; the traceback goes to ``error.log`` in the run folder
(and the paragraph into the report).
"""

from __future__ import annotations

import json
import logging
import os
import sys
import time
import traceback
from pathlib import Path

from pipeline.artifacts import InputError, Metrics
from pipeline.explain import format_table, plan_table
from pipeline.graph import GraphBuilder, PlanError, PlanIncomplete
from pipeline.runner import TaskFailed, run_graph, stored_compute_seconds
from pipeline.store import Store, StoreError

log = logging.getLogger("pipeline")


class RunError(Exception):
    """A run could not complete; the message is meant for the user."""


class SweepPointFailed(Exception):
    """One point of a ``keep_going`` sweep failed (its paragraph is in its run folder)."""


def write_json(path: Path, data) -> None:
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=2, sort_keys=False, allow_nan=True, default=str))
    tmp.replace(path)


def collect_exports(
    g: GraphBuilder, store: Store, run_dir: Path, skip: set[str] = frozenset()
) -> tuple[dict, dict, dict]:
    """Write every export and merge every Metrics artifact (but those of the keys in
    ``skip``: tasks that failed or did not run in a ``keep_going`` run).

    Returns (exports {name: relative path}, metrics, export_stages {name: stage that exported
    it}); the report groups the exports by stage.
    """

    exports: dict[str, str] = {}
    metrics: dict[str, float] = {}
    stages: dict[str, str] = {}
    for key, node in g.nodes.items():
        if node.exports is None or key in skip:
            continue
        artifact = store.read(key)
        if isinstance(artifact, Metrics):
            metrics.update(artifact.values)
        written = node.exports(artifact, run_dir) or {}
        for name, rel in written.items():
            if name in exports and exports[name] != rel:
                raise RunError(f"two tasks export {name!r}: {exports[name]} and {rel}")
            exports[name] = str(rel)
            stages[name] = node.stage
    return exports, metrics, stages


def write_run_report(run_dir: Path, manifest: dict) -> bool:
    """Write ``report.html`` (and a sweep's report); a failure is a warning, never an error."""
    try:
        from pipeline.report import write_report

        write_report(run_dir, manifest)
        return True
    except Exception as exc:  # the run's results stand without their report
        log.warning(
            "could not write %s (%s: %s); the run's results are not affected",
            run_dir / "report.html",
            type(exc).__name__,
            exc,
        )
        return False


def _link_latest(run_dir: Path) -> None:
    """Point ``outputs/latest`` at a run folder under ``outputs/runs`` (atomic replace)."""
    if run_dir.parent.name != "runs":
        return
    link = run_dir.parent.parent / "latest"
    tmp = link.with_name(f".latest.{os.getpid()}")
    try:
        tmp.unlink(missing_ok=True)
        tmp.symlink_to(run_dir.resolve(), target_is_directory=True)
        os.replace(tmp, link)
    except OSError:  # e.g. a file system without symlinks: the log names the folder anyway
        tmp.unlink(missing_ok=True)


def _record_tasks(
    manifest: dict, g: GraphBuilder, store: Store, records: dict, failure=None
) -> None:
    """``manifest["tasks"]``: every planned task with its status (computed, cached, failed,
    not run), seconds (this run's) and ``compute_seconds`` (what computing its result took,
    in this run or the one that computed it: a job's cost on an empty cache is their sum);
    ``records`` from the run, plus what ran while planning."""
    records = dict(records)
    for key, rec in g.records.items():  # computed while planning: keep that status
        if rec.get("status") == "computed":
            records[key] = rec
    for key, node in g.nodes.items():
        rec = records.get(key)
        entry = {"name": node.label, "task": node.name, "stage": node.stage, "key": key}
        if rec is not None:
            entry.update(status=rec["status"], seconds=round(rec["seconds"], 4))
            if rec["status"] == "waited":  # computed by another run meanwhile
                entry["seconds_waited"] = entry.pop("seconds")
                entry["seconds"] = 0.0
            cost = rec.get("compute_seconds")
            if cost is None and rec["status"] in ("cached", "waited"):
                cost = stored_compute_seconds(store, key)
            if cost is not None:
                entry["compute_seconds"] = round(float(cost), 4)
        elif store.exists(key):
            entry.update(status="cached", seconds=0.0)
            cost = stored_compute_seconds(store, key)
            if cost is not None:
                entry["compute_seconds"] = round(cost, 4)
        else:
            entry.update(
                status="failed" if failure and failure.key == key else "not run", seconds=0.0
            )
        manifest["tasks"].append(entry)


def _write_failure(run_dir: Path, manifest: dict, failures, t0: float) -> str:
    """error.log (the tracebacks), report.html and run.json (with the paragraphs) of a run
    that failed; returns the message for the user (one paragraph per failed task)."""
    failures = [failures] if isinstance(failures, TaskFailed) else list(failures)
    paragraphs = [f.paragraph() for f in failures]
    message = "\n\n".join(paragraphs)
    if len(failures) > 1:
        not_run = sum(t["status"] == "not run" for t in manifest["tasks"])
        message += f"\n\n{len(failures)} tasks failed; {not_run} depending on them did not run."
    manifest["error"] = message
    if len(failures) > 1:
        manifest["errors"] = paragraphs
    manifest["seconds"] = round(time.perf_counter() - t0, 3)
    try:
        (run_dir / "error.log").write_text(
            "\n".join(f"{f.label} ({f.key}):\n{f.tb}" for f in failures)
            if len(failures) > 1
            else failures[0].tb
        )
        if write_run_report(run_dir, manifest):
            manifest["exports"]["report"] = "report.html"
        write_json(run_dir / "run.json", manifest)
    except OSError as exc:
        message += f"\n\n(The run folder {run_dir} could not be written: {exc}.)"
    return message


def _finish_run_folder(run_dir: Path, manifest: dict) -> None:
    try:
        write_json(run_dir / "run.json", manifest)
    except OSError as exc:  # e.g. the disk is full: the results themselves are in the cache
        raise RunError(
            f"{run_dir / 'run.json'}: cannot write the run record ({exc.strerror or exc}). "
            "Every result computed is in the cache; free space and run the same command "
            "again (it computes nothing twice)."
        ) from exc


def run(config: dict, run_dir: Path) -> dict:
    """Run the configured pipeline; returns the manifest written to ``run.json``."""
    run_dir = Path(run_dir)
    run_dir.mkdir(parents=True, exist_ok=True)
    (run_dir / "error.log").unlink(missing_ok=True)  # from an earlier run in the same folder
    t0 = time.perf_counter()
    try:
        store = Store(config["cache"]["root"])
    except (StoreError, OSError) as exc:
        raise RunError(
            f"cache.root={config['cache']['root']}: cannot use it as the cache ({exc})"
        ) from exc
    cluster = config.get("cluster", {})
    dry = bool(config.get("dry_run"))
    holder: dict = {}

    def executor(nodes):  # runs data-dependent parts of the plan while planning
        return run_graph(holder["g"], store, cluster, nodes, cache=config["cache"])

    try:
        g = GraphBuilder(config=config, executor=None if dry else executor, store=store)
        holder["g"] = g
        incomplete = None
        try:
            g.plan_all()
        except PlanIncomplete as exc:
            incomplete = exc.node
    except (PlanError, InputError) as exc:
        raise RunError(f"Cannot build the task graph: {exc}") from exc
    except TaskFailed as exc:  # a task the plan depends on (g.value) failed while planning
        manifest = {"tasks": [], "exports": {}, "config": config}
        _record_tasks(manifest, holder["g"], store, {}, exc)
        raise RunError(_write_failure(run_dir, manifest, exc, t0)) from exc
    plan_seconds = time.perf_counter() - t0
    log.info("planned %d tasks in %.2f s (cache: %s)", len(g.nodes), plan_seconds, store.url)

    if dry:
        rows = plan_table(g, store)
        print(format_table(rows))
        if incomplete is not None:
            print(
                f"The plan stops here: later tasks depend on the result of {incomplete.label}, "
                "which is not computed yet (run without dry_run=true to compute it)."
            )
        manifest = {"dry_run": True, "tasks": rows, "config": config}
        write_json(run_dir / "plan.json", manifest)
        return manifest

    manifest = {"tasks": [], "exports": {}, "config": config}
    keep_going = bool(config.get("keep_going"))
    failures: list[TaskFailed] = []
    try:
        records = run_graph(g, store, cluster, cache=config["cache"], keep_going=keep_going)
    except TaskFailed as exc:
        failures = [exc]
        records = {}
    failures += [r["failure"] for r in records.values() if r.get("status") == "failed"]
    _record_tasks(manifest, g, store, records, failures[0] if failures else None)
    store.record_run(run_dir.name, [t["key"] for t in manifest["tasks"]])
    if failures and not keep_going:
        raise RunError(_write_failure(run_dir, manifest, failures, t0))

    skip = {t["key"] for t in manifest["tasks"] if t["status"] in ("failed", "not run")}
    try:
        exports, metrics, export_stages = collect_exports(g, store, run_dir, skip)
        if metrics:
            write_json(run_dir / "metrics.json", dict(sorted(metrics.items())))
            exports["metrics"] = "metrics.json"
            export_stages["metrics"] = ""
    except OSError as exc:  # e.g. the disk is full
        raise RunError(
            f"{exc.filename or run_dir}: cannot write the run's exports ({exc.strerror or exc}). "
            "Every result computed is in the cache; free space and run the same command "
            "again (it computes nothing twice)."
        ) from exc
    manifest["exports"] = exports
    manifest["export_stages"] = export_stages
    manifest["seconds"] = round(time.perf_counter() - t0, 3)
    if failures:  # keep_going: what succeeded is exported, then every failure is reported
        raise RunError(_write_failure(run_dir, manifest, failures, t0))
    if write_run_report(run_dir, manifest):
        exports["report"] = "report.html"
        export_stages["report"] = ""
    _finish_run_folder(run_dir, manifest)
    _link_latest(run_dir)
    n_computed = sum(t["status"] == "computed" for t in manifest["tasks"])
    n_waited = sum(t["status"] == "waited" for t in manifest["tasks"])
    log.info(
        "%d tasks (%d computed, %d cached%s) in %.1f s; run folder: %s",
        len(manifest["tasks"]),
        n_computed,
        len(manifest["tasks"]) - n_computed - n_waited,
        f", {n_waited} computed by another run meanwhile" if n_waited else "",
        manifest["seconds"],
        run_dir,
    )
    return manifest


def _hydra_main() -> None:
    import hydra
    from hydra.core.hydra_config import HydraConfig
    from hydra.types import RunMode
    from omegaconf import DictConfig, OmegaConf

    from pipeline.config import register

    register()

    @hydra.main(version_base="1.3", config_path="pkg://conf", config_name="config")
    def main(cfg: DictConfig) -> None:
        config = OmegaConf.to_container(cfg, resolve=True)
        run_dir = Path(HydraConfig.get().runtime.output_dir)
        try:
            run(config, run_dir)
        except RunError as exc:
            log.error("%s", exc)
            if config.get("keep_going") and HydraConfig.get().mode == RunMode.MULTIRUN:
                # An exception, not an exit: Hydra marks this point failed, runs the other
                # points, then ends the sweep with exit status 1.
                raise SweepPointFailed(f"{run_dir}: {exc}") from None
            sys.exit(1)
        except KeyboardInterrupt:
            log.error("interrupted; completed results stay in the cache, re-run to resume")
            sys.exit(130)
        except Exception:  # a bug in the engine: keep the traceback but say where it is
            (run_dir / "error.log").write_text(traceback.format_exc())
            log.error("internal error; traceback in %s", run_dir / "error.log")
            raise

    main()
