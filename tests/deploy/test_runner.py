"""``RealtimeRunner`` and ``elasticflow run`` on the shipped exported policy and real MuJoCo.

Runs are real time on the wall clock, so they are kept to a second or two. Faults are injected by
wrapping the real model and the real robot; nothing else is stubbed.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

import elasticflow
from elasticflow import _core
from elasticflow.benchmark.metaworld import MetaWorldRobot
from elasticflow.benchmark.run import main
from elasticflow.deploy.exported import ExportedPolicy, ModelFileError, Plan
from elasticflow.deploy.logger import read_log
from elasticflow.deploy.robot import Observation
from elasticflow.deploy.runner import RealtimeRunner, RunReport, format_report

TASK = "button-press-topdown-v3"
INSTRUCTION = "press the button down from above"
ELASTICFLOW = [sys.executable, "-m", "elasticflow.cli"]


@pytest.fixture(scope="module")
def model() -> ExportedPolicy:
    m = ExportedPolicy("default", threads=1)
    m.warmup(INSTRUCTION)
    return m


@pytest.fixture
def robot() -> Any:
    r = MetaWorldRobot(TASK, seed=3)
    yield r
    r.close()


class FaultyModel:
    """The real model, failing on chosen calls: ``mode`` raise | nan | slow."""

    def __init__(self, inner: ExportedPolicy, mode: str, fail_from: int = 1, every: int = 1):
        self.inner, self.mode, self.fail_from, self.every = inner, mode, fail_from, every
        self.calls = 0
        for name in ("action_dim", "state_dim", "num_knots", "t_min_s", "t_max_s",
                     "control_hz", "action_min", "action_max"):  # fmt: skip
            setattr(self, name, getattr(inner, name))

    def embed(self, instruction: str) -> Any:
        return self.inner.embed(instruction)

    def describe(self) -> dict[str, Any]:
        return {**self.inner.describe(), "fault": self.mode}

    def plan(self, state: npt.ArrayLike, instruction: str) -> Plan:
        self.calls += 1
        p = self.inner.plan(state, instruction)
        n = self.calls - 1 - self.fail_from
        if n < 0 or n % self.every:
            return p
        if self.mode == "raise":
            raise RuntimeError("injected model failure")
        if self.mode == "nan":
            knots = p.knots.copy()
            knots[3, 1] = np.nan
            return Plan(knots, p.horizon_s)
        time.sleep(0.3)  # slow
        return p


class FaultyRobot:
    """The real MuJoCo robot, raising on step ``fail_at`` (or reporting other sizes/bounds);
    ``nan_from``: the state observed after that many actions and later has ``state[4] = NaN``
    (a sensor gone bad); ``nan_readings``: the first readings (at reset, and the observes
    before any action) that have it; ``signal_at``: SIGINT this process after that action."""

    def __init__(self, inner: MetaWorldRobot, fail_at: int | None = None,
                 nan_from: int | None = None, nan_readings: int = 0,
                 signal_at: int | None = None, **override: Any):  # fmt: skip
        self.inner, self.fail_at, self.override, self.n = inner, fail_at, override, 0
        self.nan_from, self.nan_readings, self.signal_at = nan_from, nan_readings, signal_at
        self.readings = 0

    def _read(self, obs: Observation) -> Observation:
        self.readings += 1
        bad = self.readings <= self.nan_readings
        if bad or (self.nan_from is not None and self.n >= self.nan_from):
            state = np.array(obs.state, dtype=np.float64)
            state[4] = np.nan
            return Observation(state, obs.success, obs.done)
        return obs

    def __getattr__(self, name: str) -> Any:
        if name in self.override:
            return self.override[name]
        return getattr(self.inner, name)

    def action_bounds(self) -> tuple[np.ndarray, np.ndarray]:
        if "bounds" in self.override:
            return self.override["bounds"]  # type: ignore[no-any-return]
        return self.inner.action_bounds()

    def act(self, action: npt.NDArray[np.float32]) -> None:
        self.n += 1
        if self.fail_at is not None and self.n >= self.fail_at:
            raise OSError("injected: lost connection to the arm")
        self.inner.act(action)
        if self.n == self.signal_at:
            os.kill(os.getpid(), signal.SIGINT)

    def reset(self) -> Observation:
        return self._read(self.inner.reset())

    def observe(self) -> Observation:
        return self._read(self.inner.observe())


def _topics(path: Path) -> dict[str, list[Any]]:
    log = read_log(path)
    assert log.complete, "the log must be closed properly (summary and footer written)"
    out: dict[str, list[Any]] = {}
    for m in log.messages:
        out.setdefault(m.topic, []).append(m.data)
    return out


@pytest.mark.mujoco
def test_public_api_and_protocol(robot: MetaWorldRobot) -> None:
    assert elasticflow.RealtimeRunner is RealtimeRunner
    assert isinstance(robot, elasticflow.Robot)
    assert elasticflow.RunReport is RunReport


@pytest.mark.mujoco
@pytest.mark.realtime
def test_run_reports_and_logs_every_step(
    model: ExportedPolicy, robot: MetaWorldRobot, tmp_path: Path
) -> None:
    log = tmp_path / "run.mcap"
    runner = RealtimeRunner(model, robot, log=log)
    r = runner.run(INSTRUCTION, seconds=1.5)
    assert r.stop_reason == "seconds" and r.steps == 120 and r.error is None
    assert r.control_hz_target == 80.0
    assert 70.0 < r.control_hz_achieved < 90.0
    assert r.chunks >= 10 and r.failures == {"error": 0, "nonfinite": 0, "timeout": 0}
    assert r.jerk is not None and r.jerk > 0
    for key in ("p50", "p99", "max"):
        assert r.tick_jitter_ms[key] >= 0 and r.inference_ms[key] > 0
    t = _topics(log)
    # the report's success is the robot's own verdict, as the logged observations carry it
    assert isinstance(r.success, bool)
    assert r.success == any(o["success"] for o in t["/observation"])
    assert len(t["/action"]) == len(t["/observation"]) == len(t["/timing"]) == r.steps
    assert r.log_dropped == 0  # at 80 Hz the writer keeps up: nothing dropped
    assert len(t["/chunk"]) == r.chunks and len(t["/instruction"]) == 1
    events = [e["event"] for e in t["/events"]]
    assert events[:2] == ["reset", "start"] and events[-1] == "stop"
    actions = np.array([m["action"] for m in t["/action"]], dtype=np.float32)
    assert [m["step"] for m in t["/action"]] == list(range(r.steps))
    assert np.all(np.abs(actions) <= 1.0)
    # the report's streaming jerk is the batch jerk of the logged executed actions
    assert _core.jerk(actions, 1 / 80) == pytest.approx(r.jerk, rel=1e-4)
    chunk = t["/chunk"][0]
    assert np.array(chunk["knots"]).shape == (16, 4) and 0.2 <= chunk["horizon_s"] <= 1.0
    meta = read_log(log).metadata
    assert meta["run"]["instruction"] == INSTRUCTION
    # the shipped package: its native library runs where it was compiled for
    from elasticflow.deploy.exported import foreign_build

    here = foreign_build(model.metadata) is None
    assert meta["model"]["format"] == "aoti"
    assert meta["model"]["backend"] == "aoti" if here else meta["model"]["backend"] != "aoti"


@pytest.mark.mujoco
@pytest.mark.realtime
def test_until_success_and_background_start_stop(model: ExportedPolicy, tmp_path: Path) -> None:
    base = MetaWorldRobot(TASK, seed=3)
    success_at = 30

    class Succeeds(FaultyRobot):
        def observe(self) -> Observation:
            o = self.inner.observe()
            return Observation(o.state, self.n >= success_at, False)

    runner = RealtimeRunner(model, Succeeds(base), log=tmp_path / "s.mcap")
    r = runner.run(INSTRUCTION, seconds=5, until_success=True)
    assert r.stop_reason == "success" and r.success is True
    assert r.first_success_step == success_at and r.steps == success_at
    with RealtimeRunner(model, base) as bg:
        bg.start(INSTRUCTION)
        time.sleep(0.6)
        assert bg.running
        report = bg.stop()
    assert report is not None and report.stop_reason == "stopped" and report.steps > 20
    assert not bg.running
    base.close()


@pytest.mark.mujoco
@pytest.mark.realtime
def test_one_loop_per_runner(model: ExportedPolicy, robot: MetaWorldRobot, tmp_path: Path) -> None:
    """A second run() or start() while a loop runs is an error; the first run and its log are
    untouched, and the runner runs again once the loop has ended."""
    log = tmp_path / "one.mcap"
    runner = RealtimeRunner(model, robot, log=log)
    runner.start(INSTRUCTION, seconds=30)
    try:
        time.sleep(0.3)
        with pytest.raises(RuntimeError, match="already running"):
            runner.run(INSTRUCTION, seconds=0.5)
        with pytest.raises(RuntimeError, match="already running"):
            runner.start(INSTRUCTION, seconds=0.5)
        errors: list[BaseException] = []

        def other_thread() -> None:
            try:
                runner.run(INSTRUCTION, seconds=0.5)
            except RuntimeError as e:
                errors.append(e)

        import threading

        t = threading.Thread(target=other_thread)
        t.start()
        t.join(timeout=30)
        assert len(errors) == 1 and "already running" in str(errors[0])
        assert runner.running
    finally:
        report = runner.stop()
    assert report is not None and report.stop_reason == "stopped"
    steps = [m.data["step"] for m in read_log(log).topic("/action")]
    assert steps == list(range(report.steps))  # one loop wrote the log, no interleaving
    before = log.read_bytes()
    with pytest.raises(ValueError, match=r"one.mcap exists; pass overwrite=True"):
        runner.run(INSTRUCTION, seconds=0.3)  # the first run's log is kept
    assert log.read_bytes() == before
    again = RealtimeRunner(model, robot, log=log, overwrite=True).run(INSTRUCTION, seconds=0.3)
    assert again.steps > 0 and read_log(log).topic("/action")


@pytest.fixture(scope="module")
def short_model() -> ExportedPolicy:
    """The shipped policy with a fixed 0.2 s horizon: each plan covers 16 steps."""
    m = ExportedPolicy("default", threads=1, horizon_s=0.2)
    m.warmup(INSTRUCTION)
    return m


@pytest.mark.mujoco
@pytest.mark.realtime
@pytest.mark.parametrize("mode", ["raise", "nan", "slow"])
def test_model_faults_hold_the_plan_and_stop_after_n(
    short_model: ExportedPolicy, robot: MetaWorldRobot, tmp_path: Path, mode: str
) -> None:
    faulty = FaultyModel(short_model, mode, fail_from=1)
    log = tmp_path / "f.mcap"
    runner = RealtimeRunner(
        faulty, robot, log=log, max_failures=8, inference_timeout_s=0.1, replan_every=4
    )
    r = runner.run(INSTRUCTION, seconds=10)
    kind = {"raise": "error", "nan": "nonfinite", "slow": "timeout"}[mode]
    assert r.stop_reason == "model_failures"
    assert r.failures[kind] >= 8 and r.chunks <= 2
    t = _topics(log)
    assert sum(e["event"] == f"model_{kind}" for e in t["/events"]) == r.failures[kind]
    actions = np.array([m["action"] for m in t["/action"]], dtype=np.float32)
    assert np.all(np.isfinite(actions)) and len(actions) == r.steps
    # after the last good plan ran out, the tick held its last action (underruns)
    assert r.underruns > 0
    assert np.all(actions[-5:] == actions[-1])


@pytest.mark.mujoco
@pytest.mark.realtime
def test_intermittent_model_failures_do_not_stop_the_run(
    model: ExportedPolicy, robot: MetaWorldRobot
) -> None:
    faulty = FaultyModel(model, "raise", fail_from=1, every=2)  # every other call fails
    r = RealtimeRunner(faulty, robot, max_failures=3).run(INSTRUCTION, seconds=1.0)
    assert r.stop_reason == "seconds" and r.failures["error"] >= 3 and r.chunks >= 3


@pytest.mark.mujoco
@pytest.mark.realtime
def test_robot_error_stops_flushes_and_reports(
    model: ExportedPolicy, robot: MetaWorldRobot, tmp_path: Path
) -> None:
    log = tmp_path / "r.mcap"
    r = RealtimeRunner(model, FaultyRobot(robot, fail_at=25), log=log).run(INSTRUCTION)
    assert r.stop_reason == "robot_error" and "lost connection" in (r.error or "")
    assert r.steps == 24
    t = _topics(log)
    assert len(t["/action"]) == 24
    assert [e["event"] for e in t["/events"]][-2:] == ["robot_error", "stop"]


@pytest.mark.mujoco
@pytest.mark.realtime
def test_a_log_on_a_full_disk_stops_the_run_and_keeps_what_was_flushed(
    model: ExportedPolicy, robot: MetaWorldRobot, full_disk: Path, fill_disk: Any
) -> None:
    """The log's disk fills mid-run: the run stops (log_error) with the file named, no
    exception reaches the caller, and the log reads up to its last flush."""
    from elasticflow.deploy.logger import read_log

    fill_disk(full_disk, leave=200_000)  # about 200 kB left for the log
    log = full_disk / "r.mcap"
    r = RealtimeRunner(model, robot, log=log).run(INSTRUCTION, seconds=60.0)
    assert r.stop_reason == "log_error"
    assert r.error is not None and "no space left on device" in r.error and str(log) in r.error
    assert 0 < r.steps < 60 * 80
    contents = read_log(log)  # valid MCAP up to the last flush, without a summary
    assert len(contents.topic("/action")) > 0 and not contents.complete
    assert sorted(p.name for p in full_disk.iterdir()) == ["filler", "r.mcap"]


@pytest.mark.mujoco
@pytest.mark.realtime
def test_a_nan_state_is_a_sensor_fault_held_then_stopped(
    model: ExportedPolicy, robot: MetaWorldRobot, tmp_path: Path
) -> None:
    """The state turns NaN after 20 steps: each reading is refused before the model (no chunk is
    planned from it), logged and counted; the tick executes the plan it has, and the 6th refused
    reading in a row stops the run with every sent action finite."""
    log = tmp_path / "s.mcap"
    bad = FaultyRobot(robot, nan_from=20)
    r = RealtimeRunner(model, bad, log=log, max_failures=6).run(INSTRUCTION, seconds=10)
    assert r.stop_reason == "sensor_faults" and r.sensor_faults == 6
    assert bad.n == 25 and r.failures == {"error": 0, "nonfinite": 0, "timeout": 0}
    t = _topics(log)
    faults = [e for e in t["/events"] if e["event"] == "sensor_fault"]
    assert [e["consecutive"] for e in faults] == [1, 2, 3, 4, 5, 6]
    assert all(e["detail"].startswith("robot: state[4] is nan") for e in faults)
    assert max(c["obs_step"] for c in t["/chunk"]) <= 19  # nothing planned from a NaN
    actions = np.array([m["action"] for m in t["/action"]], dtype=np.float32)
    assert len(actions) == 25 and np.all(np.isfinite(actions))
    assert len(t["/observation"]) == 19
    assert "sensor faults     6 states refused" in format_report(r)
    cache = r.model["instruction_cache"]
    assert cache["size"] >= 1 and cache["hits"] > 0


@pytest.mark.mujoco
def test_a_nan_state_at_reset_sends_nothing(model: ExportedPolicy, robot: MetaWorldRobot) -> None:
    bad = FaultyRobot(robot, nan_readings=100)
    r = RealtimeRunner(model, bad, max_failures=3).run(INSTRUCTION, seconds=5)
    assert r.stop_reason == "sensor_faults" and r.sensor_faults == 3
    assert r.steps == 0 and bad.n == 0 and r.chunks == 0  # nothing was sent to the robot
    once = FaultyRobot(robot, nan_readings=1)  # one bad reading, then the sensor recovers
    r = RealtimeRunner(model, once, max_failures=3).run(INSTRUCTION, seconds=0.2)
    assert r.stop_reason == "seconds" and r.sensor_faults == 1 and r.steps >= 16


@pytest.mark.mujoco
@pytest.mark.realtime
def test_sigint_names_the_signal_in_the_report(
    model: ExportedPolicy, robot: MetaWorldRobot
) -> None:
    r = RealtimeRunner(model, FaultyRobot(robot, signal_at=10)).run(INSTRUCTION, seconds=5)
    assert r.stop_reason == "SIGINT" and r.signal == "SIGINT" and 10 <= r.steps <= 12
    r = RealtimeRunner(model, robot).run(INSTRUCTION, seconds=0.1)
    assert r.signal is None


@pytest.mark.mujoco
def test_bad_setups_fail_before_the_loop(model: ExportedPolicy, robot: MetaWorldRobot) -> None:
    with pytest.raises(ModelFileError, match="4-D actions, the robot takes 6-D"):
        RealtimeRunner(model, FaultyRobot(robot, action_dim=6, bounds=(-np.ones(6), np.ones(6))))
    with pytest.raises(ModelFileError, match="39-D state, the robot observes 12-D"):
        RealtimeRunner(model, FaultyRobot(robot, state_dim=12))
    with pytest.raises(ModelFileError, match="outside the robot's bounds"):
        RealtimeRunner(model, FaultyRobot(robot, bounds=(-0.5 * np.ones(4), 0.5 * np.ones(4))))
    with pytest.raises(ModelFileError, match=r"horizon: 2\.0 s is outside"):
        RealtimeRunner("default", robot, horizon=2.0)
    with pytest.raises(ValueError, match="robot runs at 80 Hz"):
        RealtimeRunner(model, robot, control_hz=50.0)
    with pytest.raises(TypeError, match="Robot protocol"):
        RealtimeRunner(model, object())  # type: ignore[arg-type]
    runner = RealtimeRunner(model, robot)
    for blank in ("   ", "\u200b", "\u200b \u2060"):  # zero-width characters are no words
        with pytest.raises(ValueError, match="empty instruction"):
            runner.run(blank)
    with pytest.raises(ValueError, match="seconds"):
        runner.run(INSTRUCTION, seconds=-1)
    with pytest.raises(ValueError, match="control_hz"):
        MetaWorldRobot(TASK, control_hz=77.0)


@pytest.mark.mujoco
@pytest.mark.realtime
def test_cli_run_writes_the_report(tmp_path: Path, capsys: pytest.CaptureFixture[str]) -> None:
    out = tmp_path / "r.json"
    code = main(["--task", TASK, "--seconds", "1", "--json", str(out), "--log",
                 str(tmp_path / "r.mcap")])  # fmt: skip
    assert code == 0
    text = capsys.readouterr().out
    assert "control rate" in text and "tick jitter" in text
    rep = json.loads(out.read_text())
    for key in ("control_hz_achieved", "tick_jitter_ms", "inference_ms", "deadline_misses",
                "underruns", "jerk", "success", "steps"):  # fmt: skip
        assert key in rep
    assert rep["steps"] == 80 and rep["stop_reason"] == "seconds"


@pytest.mark.mujoco
@pytest.mark.realtime
def test_cli_run_of_the_multimodal_policy_reports_its_route(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    out = tmp_path / "r.json"
    code = main(["--model", "elasticflow-multimodal", "--task", "reach-wall-v3",
                 "--until-success", "--seed", "3", "--json", str(out)])  # fmt: skip
    assert code == 0
    text = capsys.readouterr().out
    rep = json.loads(out.read_text())
    assert rep["success"] and rep["settings"]["replan_every"] == "4"  # its operating point
    assert rep["outcome"]["route"] in ("left", "right")  # it got past the wall
    assert f"route             {rep['outcome']['route']} (of left, right;" in text


@pytest.mark.slow
@pytest.mark.mujoco
def test_cli_bad_input_is_a_clear_error(tmp_path: Path) -> None:
    junk = tmp_path / "junk.pt"
    junk.write_bytes(b"garbage" * 50)
    cases = [
        (["--task", "fly-to-the-moon-v3"], "unknown Meta-World task"),
        (["--task", "mt10"], "'mt10' is a list of tasks"),
        (["--task", TASK, "--model", str(junk)], "not a readable model file"),
        (["--task", TASK, "--model", "models/elasticflow-mt50"], "elasticflow export"),
        (["--task", TASK, "--horizon", "9"], "outside the model's range"),
        (["--task", TASK, "--instruction", " "], "empty instruction"),
        (["--task", TASK, "--instruction", "\u200b"], "empty instruction"),
        (["--task", TASK, "--control-hz", "77"], "control_hz"),
        (["--task", TASK, "--seconds", "0"], "seconds"),
    ]
    for args, msg in cases:
        p = subprocess.run([*ELASTICFLOW, "run", *args], capture_output=True, text=True,
                           timeout=300)  # fmt: skip
        assert p.returncode == 2, (args, p.stderr[-1000:])
        assert msg in p.stderr, (args, p.stderr[-1000:])
        assert "Traceback" not in p.stderr, args


def _start_run(tmp_path: Path) -> tuple[subprocess.Popen[str], Path, Path]:
    log, out = tmp_path / "sig.mcap", tmp_path / "sig.json"
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen(
        [*ELASTICFLOW, "run", "--task", TASK, "--seconds", "60", "--episode-steps", "100000",
         "--log", str(log), "--json", str(out)],
        stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True, env=env,
    )  # fmt: skip
    return proc, log, out


def _wait_for_messages(proc: subprocess.Popen[str], log: Path, n: int) -> int:
    deadline = time.monotonic() + 180
    while time.monotonic() < deadline:
        assert proc.poll() is None, proc.communicate()[1][-2000:]
        if log.exists() and log.stat().st_size > 2000:
            got = len(read_log(log, topics=["/action"]).messages)
            if got >= n:
                return got
        time.sleep(0.2)
    raise AssertionError("the run never logged")


@pytest.mark.slow
@pytest.mark.mujoco
@pytest.mark.realtime
@pytest.mark.parametrize("sig", [signal.SIGINT, signal.SIGTERM])
def test_signals_stop_cleanly_with_a_complete_log(tmp_path: Path, sig: signal.Signals) -> None:
    proc, log, out = _start_run(tmp_path)
    _wait_for_messages(proc, log, 40)
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == 128 + sig, err[-2000:]
    assert "Traceback" not in err
    rep = json.loads(out.read_text())
    assert rep["stop_reason"] == sig.name
    t = _topics(log)
    assert len(t["/action"]) == rep["steps"]
    assert t["/events"][-1] == {"event": "stop", "reason": sig.name, "steps": rep["steps"]}


@pytest.mark.slow
@pytest.mark.mujoco
@pytest.mark.realtime
def test_sigkill_keeps_everything_up_to_the_last_flush(tmp_path: Path) -> None:
    proc, log, _ = _start_run(tmp_path)
    seen = _wait_for_messages(proc, log, 80)
    proc.kill()
    proc.communicate(timeout=60)
    assert proc.returncode == -signal.SIGKILL
    contents = read_log(log)
    assert not contents.complete  # no summary: the writer was killed
    actions = contents.topic("/action")
    assert len(actions) >= seen
    assert [m.data["step"] for m in actions] == list(range(len(actions)))
    # a valid MCAP file: the official reader, seeking and in log-time order, reads it all
    from mcap.reader import make_reader

    with open(log, "rb") as f:
        n = sum(1 for _, ch, _ in make_reader(f).iter_messages() if ch.topic == "/action")
    assert n == len(actions)


def test_histogram_percentiles_are_close_and_memory_is_fixed() -> None:
    from elasticflow.deploy.runner import Histogram

    rng = np.random.default_rng(0)
    x = rng.lognormal(np.log(2e-3), 0.8, 20_000)  # inference-like durations (s)
    h = Histogram()
    size = h.counts.nbytes
    for v in x:
        h.add(float(v))
    h.add(0.0)
    for q in (50, 99):
        assert h.percentile(q) == pytest.approx(np.percentile(np.append(x, 0.0), q), rel=0.03)
    assert h.max == x.max() and h.n == x.size + 1 and h.counts.nbytes == size
    assert Histogram().summary()["p50"] != Histogram().summary()["p50"]  # NaN when empty


def test_a_robots_outcome_is_checked_and_never_costs_the_report() -> None:
    from elasticflow.deploy.robot import robot_outcome

    class Good:
        def outcome(self) -> dict[str, object]:
            return {"route": "left"}

    class Raises:
        def outcome(self) -> dict[str, object]:
            raise RuntimeError("encoder unplugged")

    class NotADict:
        def outcome(self) -> object:
            return ["left"]

    assert robot_outcome(object()) == {}
    assert robot_outcome(Good()) == {"route": "left"}
    assert robot_outcome(Raises()) == {"error": "outcome() raised RuntimeError: encoder unplugged"}
    assert "not a dict" in robot_outcome(NotADict())["error"]

    class NotJson:
        def outcome(self) -> dict[str, object]:
            return {"route": object()}

    assert "not JSON" in robot_outcome(NotJson())["error"]
