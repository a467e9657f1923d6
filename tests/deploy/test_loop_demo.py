"""The main-job demo runs the Rust hot path at a real control rate and logs it."""

import json
import subprocess
import sys
from pathlib import Path

import pytest

from elasticflow.deploy.logger import read_log
from elasticflow.deploy.loop_demo import format_report, run_loop_demo


@pytest.mark.realtime
def test_loop_demo_runs_at_rate_and_logs(tmp_path: Path) -> None:
    log = tmp_path / "demo.mcap"
    r = run_loop_demo(seconds=1.0, control_hz=80.0, horizon_s=0.5, latency_ms=5.0, log=log)
    assert r.ticks == 80
    # Loose bound: the rate is only asserted to be in the right regime (CI machines are noisy).
    assert 60.0 < r.control_hz_achieved < 100.0
    assert r.chunks >= 5
    assert r.jerk is not None and r.jerk > 0.0
    contents = read_log(log)
    assert contents.complete
    assert len(contents.topic("/action")) == 80
    assert len(contents.topic("/chunk")) == r.chunks
    assert "Hz achieved" in format_report(r)


@pytest.mark.realtime
def test_cli_loop_demo_writes_json(tmp_path: Path) -> None:
    out = tmp_path / "r.json"
    cmd = [sys.executable, "-m", "elasticflow.cli", "loop-demo", "--seconds", "0.5"]
    r = subprocess.run([*cmd, "--json", str(out)], capture_output=True, text=True)
    assert r.returncode == 0, r.stderr
    report = json.loads(out.read_text())
    assert report["ticks"] == 40 and "tick_jitter_ms" in report


@pytest.mark.parametrize("argv", [["frobnicate"], []])
def test_cli_rejects_unknown_commands(argv: list[str]) -> None:
    r = subprocess.run(
        [sys.executable, "-m", "elasticflow.cli", *argv], capture_output=True, text=True
    )
    assert r.returncode == 2
    if argv:
        assert "unknown command 'frobnicate'" in r.stderr
