"""Bad input to the deployment commands and APIs (``elasticflow loop-demo``, ``export``,
exported models) never crashes, hangs, overwrites data or shows a traceback.

CLI cases assert exit code 2, a message naming the argument or file and no traceback; data-loss
cases assert that what was there is byte-for-byte unchanged; exported models with inconsistent
metadata are refused at load.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pytest

from elasticflow.deploy.exported import ExportedPolicy, ModelFileError

ROOT = Path(__file__).resolve().parents[2]
SHIPPED = ROOT / "models" / "elasticflow-mt50"


# ---------------------------------------------------------------------------------------------
# Commands: exit 2, the argument named, no traceback, nothing run
# ---------------------------------------------------------------------------------------------
LOOP_DEMO = [
    (["--seconds", "0"], "--seconds"),
    (["--seconds", "-1"], "--seconds"),
    (["--seconds", "nan"], "--seconds"),
    (["--seconds", "inf"], "--seconds"),
    (["--seconds", "1e9"], "--seconds"),
    (["--control-hz", "0"], "--control-hz"),
    (["--control-hz", "nan"], "--control-hz"),
    (["--control-hz", "1e9"], "--control-hz"),
    (["--horizon", "0"], "--horizon"),
    (["--horizon", "inf"], "--horizon"),
    (["--latency-ms", "1e12"], "--latency-ms"),
    (["--latency-ms", "-1"], "--latency-ms"),
    (["--seconds", "0.2", "--log", "/proc/no/x.mcap"], "--log"),
    (["--seconds", "0.2", "--json", "/dev/full"], "--json"),
    (["--seconds", "0.2", "--json", "/proc/x.json"], "--json"),
]


@pytest.mark.parametrize(("args", "needle"), LOOP_DEMO)
def test_loop_demo_bad_arguments(
    args: list[str],
    needle: str,
    capsys: pytest.CaptureFixture[str],
    run_cli: Callable[..., tuple[int, str]],
) -> None:
    code, err = run_cli(["loop-demo", *args], capsys)
    assert code == 2 and needle in err, err


def test_loop_demo_outputs_never_overwrite_each_other(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], run_cli: Callable[..., tuple[int, str]]
) -> None:
    same = tmp_path / "x.mcap"
    same.write_bytes(b"earlier run")
    code, err = run_cli(["loop-demo", "--seconds", "0.2", "--log", str(same), "--json",
                         str(same)], capsys)  # fmt: skip
    assert code == 2 and "--json" in err and "--log" in err
    assert same.read_bytes() == b"earlier run"
    code, err = run_cli(["loop-demo", "--seconds", "0.2", "--json", str(tmp_path)], capsys)
    assert code == 2 and "directory" in err


def test_the_python_api_never_replaces_a_file_it_did_not_write(tmp_path: Path) -> None:
    """The commands' output rule holds for the API: ``McapLogger``, ``run_loop_demo`` and
    ``RealtimeRunner`` refuse an existing file unless ``overwrite=True``, and even then replace
    only an MCAP log ElasticFlow wrote (docs/design.md section 12)."""
    from elasticflow._core import McapLogger
    from elasticflow.deploy.loop_demo import run_loop_demo

    notes = tmp_path / "notes.mcap"
    notes.write_text("my notes")
    for overwrite in (False, True):
        with pytest.raises(ValueError, match=r"notes\.mcap") as e:
            McapLogger(notes, overwrite=overwrite)
        assert ("not an MCAP log ElasticFlow wrote" if overwrite else "overwrite=True") in str(
            e.value
        )
        with pytest.raises(ValueError, match=r"^log: .*notes.mcap"):
            run_loop_demo(seconds=0.1, log=notes, overwrite=overwrite)
    assert notes.read_text() == "my notes"
    ours = tmp_path / "ours.mcap"
    McapLogger(ours).close()
    with pytest.raises(ValueError, match="already exists"):
        McapLogger(ours)
    McapLogger(ours, overwrite=True).close()  # an earlier log of ours: replaced when asked
    with pytest.raises(ValueError, match="overwrite"):
        run_loop_demo(seconds=0.1, log=ours)
    assert run_loop_demo(seconds=0.1, log=ours, overwrite=True).log_messages > 0


@pytest.mark.mujoco
def test_the_readmes_runner_snippet_keeps_a_users_run_mcap(
    tmp_path: Path, monkeypatch: pytest.MonkeyPatch
) -> None:
    """The README's Deploy snippet, in a folder that already holds a ``run.mcap`` of the user's:
    refused before the model loads, the file unchanged; with ``overwrite=True`` still refused
    (not our log); a log of ours is replaced only with ``overwrite=True``."""
    from elasticflow import RealtimeRunner
    from elasticflow.benchmark.metaworld import MetaWorldRobot

    monkeypatch.chdir(tmp_path)
    Path("run.mcap").write_text("a user's notes")
    robot = MetaWorldRobot("drawer-open-v3", seed=0)
    try:
        for overwrite in (False, True):
            with pytest.raises(ValueError, match=r"^log: run.mcap"):
                RealtimeRunner("default", robot, log="run.mcap", overwrite=overwrite)
        assert Path("run.mcap").read_text() == "a user's notes"
        with RealtimeRunner("default", robot, log="mine.mcap") as runner:
            runner.run("open the drawer", seconds=0.2)
        with pytest.raises(ValueError, match="overwrite"):
            RealtimeRunner("default", robot, log="mine.mcap")
        with RealtimeRunner("default", robot, log="mine.mcap", overwrite=True) as runner:
            assert runner.run("open the drawer", seconds=0.2).log_messages > 0
    finally:
        robot.close()


@pytest.mark.realtime
def test_loop_demo_json_through_a_link_and_strict(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], run_cli: Callable[..., tuple[int, str]]
) -> None:
    target = tmp_path / "real" / "report.json"
    target.parent.mkdir()
    target.write_text('{"written_by": "elasticflow loop-demo", "ticks": 0}')  # an older report
    link = tmp_path / "link.json"
    link.symlink_to(target)
    code, err = run_cli(["loop-demo", "--seconds", "0.2", "--json", str(link)], capsys)
    assert code == 2 and "--overwrite" in err  # an existing report: replaced only when asked
    code, _ = run_cli(["loop-demo", "--seconds", "0.2", "--json", str(link), "--overwrite"], capsys)
    assert code == 0
    assert link.is_symlink() and os.readlink(link) == str(target)  # the link was followed
    report = json.loads(target.read_text())  # strict JSON (NaN would not parse)
    assert report["ticks"] == 16


@pytest.mark.realtime
def test_loop_demo_latency_far_above_its_run_ends_on_time() -> None:
    """A simulated call longer than the demo ends with the demo (no wait for the sleep)."""
    import time

    from elasticflow.deploy.loop_demo import run_loop_demo

    t0 = time.monotonic()
    r = run_loop_demo(seconds=0.3, latency_ms=50_000)
    assert time.monotonic() - t0 < 10 and r.chunks == 0


def test_export_refuses_bad_values_and_its_own_input(
    tmp_path: Path,
    capsys: pytest.CaptureFixture[str],
    run_cli: Callable[..., tuple[int, str]],
    tree_bytes: Callable[[Path], dict[str, bytes]],
) -> None:
    ck = tmp_path / "ck"
    shutil.copytree(SHIPPED, ck)
    before = tree_bytes(ck)
    cases = [
        (["--nfe", "1000000000", "--out", str(tmp_path / "a.pt")], "--nfe"),
        (["--guidance-scale", "0", "--out", str(tmp_path / "a.pt")], "--guidance-scale"),
        (["--guidance-scale", "nan", "--out", str(tmp_path / "a.pt")], "--guidance-scale"),
        (["--out", str(ck)], "directory"),
        (["--out", str(ck), "--format", "checkpoint"], "input"),
        (["--out", str(ck / "model.safetensors"), "--format", "checkpoint"], "inside"),
        (["--out", str(tmp_path)], "directory"),
        (["--out", "/dev/full"], "not a regular file"),
        (["--out", "/proc/x.pt"], "cannot write"),
    ]
    for args, needle in cases:
        code, err = run_cli(["export", str(ck), *args], capsys)
        assert code == 2 and needle in err, (args, err)
    assert tree_bytes(ck) == before
    assert not (tmp_path / "a.pt").exists()


def test_export_nfe_is_bounded_in_the_api(tmp_path: Path) -> None:
    from elasticflow.deploy.export import export_model

    with pytest.raises(ValueError, match="nfe: must be <= 1000"):
        export_model(SHIPPED, tmp_path / "a.pt", nfe=10**9)


# ---------------------------------------------------------------------------------------------
# Exported models with inconsistent metadata are refused at load
# ---------------------------------------------------------------------------------------------
def _with_metadata(export_with_metadata: Callable[..., Path], change: dict) -> Path:
    def edit(meta: dict) -> None:
        for key, value in change.items():
            if key.startswith("norm_stats."):
                meta["norm_stats"][key.split(".", 1)[1]] = value
            else:
                meta[key] = value

    return export_with_metadata(edit)


@pytest.mark.parametrize(
    ("change", "needle"),
    [
        ({"num_knots": 0}, "num_knots"),
        ({"num_knots": True}, "num_knots"),
        ({"norm_stats": {}}, "norm_stats.action_min"),
        ({"t_max_s": 0.1, "t_min_s": 0.2}, "t_max_s"),
        ({"control_hz": 0}, "control_hz"),
        ({"control_hz": float("nan")}, "control_hz"),
        ({"norm_stats.action_min": [-1.0, -1.0]}, "norm_stats.action_min"),
        ({"norm_stats.state_std": [-1.0] * 39}, "norm_stats.state_std"),
        ({"norm_stats.action_max": [-2.0] * 4}, "norm_stats.action_min"),
        ({"action_dim": 0}, "action_dim"),
        ({"guidance_scale": -1}, "guidance_scale"),
        ({"language_encoder": ""}, "language_encoder"),
    ],
)
def test_inconsistent_export_metadata_is_refused(
    change: dict, needle: str, export_with_metadata: Callable[..., Path]
) -> None:
    with pytest.raises(ModelFileError, match=f"inconsistent metadata: {needle}"):
        ExportedPolicy(_with_metadata(export_with_metadata, change))


def test_cli_run_refuses_inconsistent_metadata(
    export_with_metadata: Callable[..., Path],
    capsys: pytest.CaptureFixture[str],
    run_cli: Callable[..., tuple[int, str]],
) -> None:
    bad = _with_metadata(export_with_metadata, {"num_knots": 0})
    code, err = run_cli(["run", "--task", "reach-v3", "--model", str(bad)], capsys)
    assert code == 2 and "num_knots" in err


def test_api_counts_are_bounded() -> None:
    from elasticflow.deploy.loop_demo import run_loop_demo
    from elasticflow.modeling.inference import ChunkPolicy

    with pytest.raises(ModelFileError, match="threads"):
        ExportedPolicy("default", threads=0)
    with pytest.raises(ValueError, match="nfe: must be <= 1000"):
        ChunkPolicy("default", nfe=10**9)
    with pytest.raises(ValueError, match="guidance_scale"):
        ChunkPolicy("default", guidance_scale=float("inf"))
    with pytest.raises(ValueError, match="latency_calls"):
        ChunkPolicy("default").measure_latency(np.zeros(39), "reach", calls=0)
    with pytest.raises(ValueError, match="dim: must be <= 4096"):
        run_loop_demo(seconds=0.1, dim=10**9)


@pytest.mark.realtime
def test_loop_demo_sigint_is_a_clean_stop(tmp_path: Path) -> None:
    import signal
    import time

    from elasticflow.deploy.logger import read_log

    log = tmp_path / "int.mcap"
    proc = subprocess.Popen(
        [sys.executable, "-m", "elasticflow.cli", "loop-demo", "--seconds", "600", "--log",
         str(log)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
        # Ctrl-C as in a terminal: a shell starts background jobs (`cmd &`) with SIGINT
        # ignored, which Python then keeps, so a suite run in the background would not test it
        preexec_fn=lambda: signal.signal(signal.SIGINT, signal.SIG_DFL),
    )  # fmt: skip
    try:
        # The demo runs far longer than this wait: the signal lands in a running loop.
        deadline = time.monotonic() + 120
        while not (log.exists() and log.stat().st_size > 2000) and time.monotonic() < deadline:
            if proc.poll() is not None:
                break
            time.sleep(0.1)
        running = proc.poll() is None
        size = log.stat().st_size if log.exists() else None
        proc.send_signal(signal.SIGINT)
        assert running and size is not None and size > 2000, (running, size)
        _, err = proc.communicate(timeout=60)
    finally:
        if proc.poll() is None:  # a failed check leaves no demo running on
            proc.kill()
            proc.communicate()
    assert proc.returncode == 130, err[-2000:]
    assert "interrupted" in err and "Traceback" not in err
    contents = read_log(log)
    assert contents.complete and len(contents.topic("/action")) > 10  # closed properly
