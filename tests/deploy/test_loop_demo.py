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


def test_loop_demo_log_on_a_full_disk(
    full_disk: Path, tmp_path: Path, capsys, run_cli, fill_disk
) -> None:
    """The disk fills while the demo logs: one line naming the log and 'no space left on
    device', exit 2, no traceback; the log keeps what was flushed and recover-log completes it."""
    filler = fill_disk(full_disk, leave=131_072)  # room for the first flushes (0.5 s each)
    log = full_disk / "demo.mcap"
    args = ["loop-demo", "--seconds", "20", "--control-hz", "1000", "--log", str(log)]
    code, err = run_cli(args, capsys)
    assert code == 2 and len(err.splitlines()) == 1, err
    assert f"cannot write MCAP file {log}: no space left on device" in err
    assert sorted(p.name for p in full_disk.iterdir()) == ["demo.mcap", "filler"]
    written = read_log(log)  # valid MCAP as it is: no damage, only the summary is missing
    assert not written.complete and written.damage == [] and len(written.messages) > 10
    filler.unlink()
    fixed = tmp_path / "fixed.mcap"
    code, err = run_cli(["recover-log", str(log), str(fixed)], capsys)
    assert code == 0 and err == "", err
    assert read_log(fixed).complete
    assert read_log(fixed).messages == written.messages
