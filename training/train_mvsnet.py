"""Train the learned MVS network (``densify=mvsnet``) on generated scenes, on the CPU.

    pip install -e '.[train]'                  # jax, optax, onnx (inference needs none of them)
    .venv/bin/python training/train_mvsnet.py --scenes 40 --minutes 40 --out tasks/dense/weights

1. Renders ``--scenes`` training scenes through the pipeline (``python -m pipeline
   +experiment=mvsnet_data training_data.n_scenes=N training_data.seed=S``): each scene is a
   cached task, so a second call renders nothing and a larger ``--scenes`` renders only the
   new ones.  The built-in indoor scene's layout and textures are not among them.
2. Reads the scenes from the cache (the run's ``run.json`` names their keys) and trains
   (:func:`tasks.learn.mvsnet_train.train`: JAX on the CPU, Adam, cosine decay) for ``--steps``
   steps or ``--minutes`` minutes, whichever ends first.
3. Writes the three ONNX models and ``mvsnet_training.json`` (the command, seed, data-set
   version, steps, seconds and the loss log) into ``--out``, every ``--save-every`` logged
   steps and at the end, and the loss curve ``mvsnet_loss.png`` beside them.
"""

from __future__ import annotations

import argparse
import json
import logging
import platform
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


from pipeline.store import Store  # noqa: E402
from tasks.learn import mvsnet_train as mt  # noqa: E402

log = logging.getLogger("train_mvsnet")


def render_scenes(n: int, seed: int, cache: str | None, run_dir: Path) -> list:
    """Render (or find cached) ``n`` training scenes; returns the MvsTrainingScene list."""
    args = [
        sys.executable,
        "-m",
        "pipeline",
        "+experiment=mvsnet_data",
        f"training_data.n_scenes={n}",
        f"training_data.seed={seed}",
        f"hydra.run.dir={run_dir}",
    ]
    if cache:
        args.append(f"cache.root={cache}")
    log.info("$ %s", " ".join(args[1:]))
    proc = subprocess.run(
        args, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True
    )
    if proc.returncode != 0:
        print(proc.stdout[-4000:])
        raise SystemExit(f"rendering the training scenes failed ({proc.returncode})")
    manifest = json.loads((run_dir / "run.json").read_text())
    store = Store(manifest["config"]["cache"]["root"])
    keys = [t["key"] for t in manifest["tasks"] if t["task"] == "training_data.scene"]
    return [store.read(k) for k in keys]


def prior_logs(init: dict | None) -> list[list]:
    """The logs of the runs these weights started from, oldest first (a chain of
    ``initialised_from`` records)."""
    logs: list[list] = []
    while init:
        logs.insert(0, init.get("log") or [])
        init = init.get("initialised_from")
    return logs


def plot_loss(history: list, path: Path, priors: list | None = None) -> None:
    """The loss curve; ``priors``: the logs of the runs these weights started from, oldest
    first (:func:`prior_logs`), drawn before this run's, a dashed line where each run began."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows, starts, offset = [], [], 0
    for log_ in [*(priors or []), history]:
        if rows:
            starts.append(offset)
        rows += [{**h, "step": h["step"] + offset} for h in log_]
        offset = rows[-1]["step"] if rows else 0
    steps = [h["step"] for h in rows]
    fig, ax = plt.subplots(figsize=(6.4, 3.4), dpi=110)
    ax.plot(steps, [h["loss_coarse"] for h in rows], label="1/4 resolution (soft argmin)")
    ax.plot(steps, [h["loss_refined"] for h in rows], label="refined, full resolution")
    top = ax.get_ylim()[1]
    for i, x in enumerate(starts):
        ax.axvline(x, color="grey", lw=0.8, ls="--")
        ax.text(x, top, f" run {i + 2} from run {i + 1}'s weights", va="top", fontsize=8)
    ax.set_xlabel("step (one view set each)")
    ax.set_ylabel("mean |plane index error|")
    ax.set_yscale("log")
    ax.grid(alpha=0.3)
    ax.legend(loc="lower left")
    ax.set_title("densify=mvsnet training loss (running mean of 25 steps)")
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)


def main(argv=None) -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scenes", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0, help="scenes' and training's seed")
    ap.add_argument("--steps", type=int, default=mt.DEFAULT_TRAIN["steps"])
    ap.add_argument("--minutes", type=float, default=0.0, help="stop after this long (0: no limit)")
    ap.add_argument("--num-depths", type=int, default=mt.DEFAULT_TRAIN["num_depths"])
    ap.add_argument("--lr", type=float, default=mt.DEFAULT_TRAIN["learning_rate"])
    ap.add_argument("--out", type=Path, default=REPO / "tasks" / "dense" / "weights")
    ap.add_argument(
        "--cache", default=None, help="cache.root for the scenes (default: the config's)"
    )
    ap.add_argument("--init", type=Path, default=None, help="start from these exported weights")
    ap.add_argument(
        "--fine-fraction",
        type=float,
        default=mt.DEFAULT_TRAIN["fine_fraction"],
        help="share of second-pass samples (a band around a first estimate)",
    )
    ap.add_argument(
        "--view-range-fraction",
        type=float,
        default=mt.DEFAULT_TRAIN["view_range_fraction"],
        help="share of samples with planes over the whole view's depth range (as at inference)",
    )
    ap.add_argument("--save-every", type=int, default=10, help="export every N logged steps")
    ap.add_argument("--log-every", type=int, default=mt.DEFAULT_TRAIN["log_every"])
    a = ap.parse_args(argv)
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(message)s")

    run_dir = REPO / "outputs" / "runs" / f"train_mvsnet_{time.strftime('%Y-%m-%d_%H-%M-%S')}"
    t0 = time.perf_counter()
    scenes = render_scenes(a.scenes, a.seed, a.cache, run_dir)
    render_s = time.perf_counter() - t0
    log.info("%d training scenes ready in %.0f s", len(scenes), render_s)
    cfg = {
        "seed": a.seed,
        "steps": a.steps,
        "minutes": a.minutes,
        "learning_rate": a.lr,
        "num_depths": a.num_depths,
        "log_every": a.log_every,
        "fine_fraction": a.fine_fraction,
        "view_range_fraction": a.view_range_fraction,
    }
    full_cfg = {**mt.DEFAULT_TRAIN, **cfg}
    import jax

    record = {
        "command": "python training/train_mvsnet.py "
        + " ".join(sys.argv[1:] if argv is None else argv),
        "dataset": {
            "experiment": "mvsnet_data",
            "n_scenes": a.scenes,
            "seed": a.seed,
            "scene_task_version": "training_data.scene v1",
            "views_per_scene": int(scenes[0].images.shape[0]),
            "image_size": [int(scenes[0].images.shape[2]), int(scenes[0].images.shape[1])],
        },
        "train": full_cfg,
        "machine": f"{platform.machine()}, {platform.python_version()}, jax {jax.__version__}",
        "num_depths": a.num_depths,
    }
    t_train = time.perf_counter()
    history: list = []

    def save(row, params) -> None:
        history.append(row)
        if len(history) % a.save_every == 0:
            rec = {
                **record,
                "steps_done": row["step"],
                "train_seconds": row["seconds"],
                "log": history,
            }
            mt.export_onnx(jax.tree_util.tree_map(lambda x: x.__array__(), params), a.out, rec)
            plot_loss(
                history, a.out / "mvsnet_loss.png", prior_logs(record.get("initialised_from"))
            )

    init = mt.params_from_onnx(a.init) if a.init else None
    if a.init:
        prior = json.loads((a.init / "mvsnet_training.json").read_text())
        record["initialised_from"] = {
            k: prior.get(k) for k in ("command", "steps_done", "initialised_from") if k in prior
        }
        record["initialised_from"]["log"] = prior.get("log", [])
    params, history_all = mt.train(scenes, cfg, params=init, on_log=save)
    seconds = time.perf_counter() - t_train
    rec = {
        **record,
        "steps_done": history_all[-1]["step"] if history_all else 0,
        "train_seconds": round(seconds, 1),
        "render_seconds": round(render_s, 1),
        "log": history_all,
    }
    sizes = mt.export_onnx(params, a.out, rec)
    if history_all:
        plot_loss(
            history_all,
            a.out / "mvsnet_loss.png",
            prior_logs(record.get("initialised_from")),
        )
    print(
        f"trained {rec['steps_done']} steps in {seconds / 60:.1f} min; final loss "
        f"{history_all[-1]['loss'] if history_all else float('nan')}; weights "
        f"{sum(sizes.values()) / 1e6:.2f} MB in {a.out}"
    )


if __name__ == "__main__":
    main()
