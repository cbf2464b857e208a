"""The live progress line (pipeline/runner.py, tqdm): in a terminal, ``python -m pipeline``
shows tasks done / total, the running task and the time left; elsewhere the log lines stay as
they were.  The command-line tests run a tiny job (3 rendered views of the built-in scene,
64 x 48 pixels, ingest only: 9 or so tasks, about 10 s) on a fresh cache, once through a
pipe and once through a pseudo-terminal."""

from __future__ import annotations

import io
import logging
import os
import pty
import re
import select
import subprocess
import sys
import time
from pathlib import Path

import pytest

from pipeline import runner
from tests.conftest import REPO, cli, manifest

TINY = ["~sfm", "dataset.n_views=3", "dataset.width=64", "dataset.height=48"]
LIVE = re.compile(r"(\d+)/(\d+) tasks · \d\d:\d\d elapsed, ETA (\?|\d\d:\d\d)")
LOGGED = re.compile(r"\[(\d+)/(\d+) tasks\] \S+ computed")


def in_a_terminal(*args: str, columns: int = 160, timeout: float = 300) -> tuple[int, str]:
    """Run ``python -m pipeline ARGS`` with stdin, stdout and stderr on a pseudo-terminal;
    returns (exit status, everything written to the terminal)."""
    import fcntl
    import struct
    import termios

    master, slave = pty.openpty()
    fcntl.ioctl(slave, termios.TIOCSWINSZ, struct.pack("HHHH", 40, columns, 0, 0))
    proc = subprocess.Popen(
        [sys.executable, "-m", "pipeline", *args],
        cwd=REPO,
        stdin=slave,
        stdout=slave,
        stderr=slave,
        close_fds=True,
        env={**os.environ, "COLUMNS": str(columns)},
    )
    os.close(slave)
    out, deadline = b"", time.monotonic() + timeout
    try:
        while time.monotonic() < deadline:
            ready, _, _ = select.select([master], [], [], 0.2)
            if ready:
                try:
                    chunk = os.read(master, 65536)
                except OSError:  # the terminal closed: the process has ended
                    break
                if not chunk:
                    break
                out += chunk
            elif proc.poll() is not None:
                break
        else:
            proc.kill()
            pytest.fail(f"pipeline {' '.join(args)} did not end within {timeout} s")
        proc.wait(timeout=60)
    finally:
        os.close(master)
    return proc.returncode, out.decode("utf-8", "replace")


def test_not_a_terminal_keeps_the_log_lines(tmp_path):
    run_dir = tmp_path / "run"
    out = cli(*TINY, f"hydra.run.dir={run_dir}", f"cache.root={tmp_path / 'cache'}").stdout
    n = len(manifest(run_dir)["tasks"])
    logged = [(int(k), int(t)) for k, t in LOGGED.findall(out)]
    assert logged and logged[-1] == (n, n) and all(t == n for _, t in logged)
    assert sorted(k for k, _ in logged) == list(range(1, n + 1))  # every task, once
    assert "computing dataset.scene-" in out and "done ingest.summary in" in out
    assert f"{n} tasks ({n} computed, 0 cached)" in out
    assert "\r" not in out and not LIVE.search(out) and "ETA" not in out  # no live line


def test_a_terminal_shows_the_live_line(tmp_path):
    run_dir = tmp_path / "run"
    rc, out = in_a_terminal(*TINY, f"hydra.run.dir={run_dir}", f"cache.root={tmp_path / 'cache'}")
    assert rc == 0, out[-3000:]
    n = len(manifest(run_dir)["tasks"])
    frames = [f for f in re.split(r"[\r\n]", out) if f.strip()]
    live = [LIVE.search(f) for f in frames]
    counts = [(int(m[1]), int(m[2])) for m in live if m]
    assert counts, out[-3000:]
    assert all(t == n for _, t in counts) and counts[-1] == (n, n)
    assert [k for k, _ in counts] == sorted(k for k, _ in counts)  # it only goes forward
    assert any(re.search(r"ETA \d\d:\d\d", f) for f in frames)  # an estimate once it has one
    assert any("running dataset.render[view_" in f for f in frames)  # the task running now
    # the per-task lines are in the live line only; every other line is printed as before
    assert "computing dataset." not in out and not LOGGED.search(out)
    assert "planned " in out and f"{n} tasks ({n} computed, 0 cached)" in out
    # ... and the run's log file still has them all
    log_text = "".join(p.read_text() for p in run_dir.glob("*.log"))
    assert "computing dataset.scene-" in log_text and LOGGED.search(log_text)
    # every live frame fits the terminal (160 columns): it never wraps into a second line
    assert max(len(f.rstrip()) for f in frames if LIVE.search(f)) <= 160


class _Terminal(io.StringIO):
    def isatty(self) -> bool:
        return True


def test_live_line_prints_other_records_above_it_and_gives_the_handlers_back(monkeypatch):
    term = _Terminal()
    console = logging.StreamHandler(term)
    console.setFormatter(logging.Formatter("LOG %(message)s"))
    root = logging.getLogger()
    monkeypatch.setattr(root, "handlers", [console])
    monkeypatch.setattr(sys, "stderr", term)
    monkeypatch.setenv("COLUMNS", "160")
    line = runner._open_live_line(3)
    assert line is not None and runner._live is line
    assert runner._open_live_line(3) is None  # one at a time (a nested run_graph)
    try:
        assert [type(h) for h in root.handlers] == [runner._AboveTheLine]
        line.start("densify.depth[view_001]")
        runner._progress_fn("densify.depth[view_001]")("sweep 3/64")
        log = logging.getLogger("pipeline")
        log.info("computing densify.depth-0123", extra=runner._TASK_EVENT)
        log.warning("mesh: depth 9 from the cloud's spacing")
        line.end("densify.depth[view_001]", "computed")
        line.bar.refresh()  # tqdm redraws at most every 0.2 s by itself
        assert line.counts == {"computed": 1, "cached": 0} and not line.running
    finally:
        runner._close_live_line(line)
    assert root.handlers == [console] and runner._live is None
    text = term.getvalue()
    assert "LOG mesh: depth 9 from the cloud's spacing\n" in text
    assert "computing densify" not in text and "LOG   densify.depth" not in text
    assert "running densify.depth[view_001]: sweep 3/64" in text
    assert "1/3 tasks" in text


def test_no_live_line_without_a_terminal(monkeypatch):
    monkeypatch.setattr(sys, "stderr", io.StringIO())
    monkeypatch.setattr(sys, "stdout", io.StringIO())
    assert runner._terminal() is None and runner._open_live_line(5) is None


def test_tqdm_is_pinned_to_the_installed_version():
    import tomllib
    from importlib.metadata import version

    deps = tomllib.loads((REPO / "pyproject.toml").read_text())["project"]["dependencies"]
    assert f"tqdm=={version('tqdm')}" in deps
    assert Path(runner.__file__).is_file()
