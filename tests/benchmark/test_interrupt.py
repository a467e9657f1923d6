"""Ctrl-C and progress of the long benchmark commands, as a user sees them (real MuJoCo, real
processes): ``elasticflow eval`` with worker processes and ``elasticflow run`` stop with one
line and exit 130, no traceback from any process, no worker left behind, and no partial
``--json``; ``eval``'s progress advances per finished episode."""

from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from elasticflow.benchmark import evaluate

ELASTICFLOW = [sys.executable, "-m", "elasticflow.cli"]


def _terminal_like() -> None:
    """The child as a terminal's foreground job: its own process group (which a Ctrl-C reaches
    as a whole) with SIGINT at its default (a shell starts background jobs with it ignored,
    which Python keeps, so a suite run in the background would not test it)."""
    os.setsid()
    signal.signal(signal.SIGINT, signal.SIG_DFL)


def _group_gone(pgid: int, within_s: float = 10.0) -> bool:
    deadline = time.monotonic() + within_s
    while time.monotonic() < deadline:
        try:
            os.killpg(pgid, 0)
        except ProcessLookupError:
            return True
        time.sleep(0.1)
    return False


def _interrupt_when(
    args: list[str], err_file: Path, ready: re.Pattern[str], timeout_s: float = 180
) -> tuple[int, str]:
    """Starts ``elasticflow ARGS``, waits until its stderr matches ``ready``, sends SIGINT to
    its whole process group (as Ctrl-C does); returns its exit code and stderr."""
    with open(err_file, "w") as err:
        proc = subprocess.Popen(
            [*ELASTICFLOW, *args], stdout=subprocess.DEVNULL, stderr=err, text=True,
            preexec_fn=_terminal_like, env=dict(os.environ, PYTHONUNBUFFERED="1"),
        )  # fmt: skip
        try:
            deadline = time.monotonic() + timeout_s
            while not ready.search(err_file.read_text()):
                assert proc.poll() is None, err_file.read_text()[-3000:]
                assert time.monotonic() < deadline, "never got going"
                time.sleep(0.2)
            os.killpg(proc.pid, signal.SIGINT)
            code = proc.wait(timeout=60)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()
    assert _group_gone(proc.pid), "a worker process outlived the command"
    return code, err_file.read_text()


@pytest.mark.mujoco
def test_eval_ctrl_c_with_workers_is_one_line_and_130(tmp_path: Path) -> None:
    out = tmp_path / "eval.json"
    args = ["eval", "--model", "expert", "--tasks", "reach,push", "--episodes", "400",
            "--workers", "2", "--json", str(out)]  # fmt: skip
    # the progress bar has counted finished episodes: the workers are mid-task
    code, err = _interrupt_when(args, tmp_path / "err.txt", re.compile(r"\b([1-9]\d*)/800\b"))
    assert code == 130, err[-3000:]
    assert "Traceback" not in err and "KeyboardInterrupt" not in err, err[-3000:]
    assert "leaked" not in err  # the pool's queues and locks were cleaned up
    last = err.rstrip().splitlines()[-1]
    assert last == "elasticflow eval: interrupted (Ctrl-C); outputs not completed were not written"
    assert not out.exists() and list(tmp_path.iterdir()) == [tmp_path / "err.txt"]


@pytest.mark.slow
@pytest.mark.mujoco
@pytest.mark.realtime
def test_run_ctrl_c_is_130_with_a_complete_report(tmp_path: Path) -> None:
    out, log, err = tmp_path / "run.json", tmp_path / "run.mcap", tmp_path / "err.txt"
    args = ["run", "--task", "reach-v3", "--seconds", "60", "--episode-steps", "100000",
            "--json", str(out), "--log", str(log)]  # fmt: skip
    code = _run_until_logging(args, log, err)  # SIGINT once its log has grown
    assert code == 130 and "Traceback" not in err.read_text(), err.read_text()[-3000:]
    report = json.loads(out.read_text())
    assert report["stop_reason"] == "SIGINT" and report["signal"] == "SIGINT"
    assert report["steps"] > 0


def _run_until_logging(args: list[str], log: Path, err_file: Path) -> int:
    with open(err_file, "w") as err:
        proc = subprocess.Popen([*ELASTICFLOW, *args], stdout=subprocess.DEVNULL, stderr=err,
                                preexec_fn=_terminal_like)  # fmt: skip
        try:
            deadline = time.monotonic() + 180
            while not (log.exists() and log.stat().st_size > 4000):
                assert proc.poll() is None and time.monotonic() < deadline
                time.sleep(0.2)
            os.killpg(proc.pid, signal.SIGINT)
            return proc.wait(timeout=60)
        finally:
            if proc.poll() is None:
                os.killpg(proc.pid, signal.SIGKILL)
                proc.wait()


@pytest.mark.mujoco
def test_eval_progress_advances_per_episode() -> None:
    """A task reports each finished episode (successes as they happen, the rest at the step
    limit), so progress moves within a task rather than once at its end."""
    seen: list[int] = []
    settings = evaluate.EvalSettings(model="expert", episodes=7, lockstep=3, max_steps=60)
    raw = evaluate.run_task("reach-v3", settings, evaluate.ExpertPolicy(), progress=seen.append)
    assert sum(seen) == 7 == len(raw["success"])
    assert len(seen) >= 3  # at least one report per wave of lockstep episodes
