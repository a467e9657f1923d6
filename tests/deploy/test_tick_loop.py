"""``TickLoop``, the control side of a run, on its own: a fake robot, the real Rust ``Ticker``,
``ActionScheduler``, ``ControlTick`` and ``McapLogger``, and a real ``Planner`` whose thread is
not started (the loop only hands it observations and checks it for hanging calls).

Runs are short (a few tenths of a second at 200 Hz); the checks allow for ticks skipped on a
loaded machine rather than assuming every deadline is met.
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from elasticflow._core import ActionScheduler
from elasticflow.deploy.logger import read_log
from elasticflow.deploy.planner import Planner
from elasticflow.deploy.robot import Observation
from elasticflow.deploy.run_log import RunLog, StopFlag
from elasticflow.deploy.tick_loop import TickLoop

pytestmark = [pytest.mark.realtime]

HZ = 200.0
LOW = np.array([-1.0, -0.5], np.float32)
HIGH = np.array([1.0, 0.5], np.float32)


class IdleModel:
    """A :class:`ChunkModel` the tests never call (the planner's thread is not started)."""

    action_dim, state_dim, num_knots = 2, 3, 4
    t_min_s, t_max_s, control_hz = 0.1, 0.3, HZ
    action_min, action_max = LOW, HIGH

    def embed(self, instruction: str) -> Any:
        return None

    def describe(self) -> dict[str, Any]:
        return {"model": "idle"}

    def plan(self, state: npt.ArrayLike, instruction: str) -> Any:
        raise AssertionError("the tick loop never calls the model")


class FakeRobot:
    """2-D actions, 3-D state (``state[0]``: observations so far). ``fail_at``: ``act`` raises
    on that call; ``success_at`` / ``done_at``: the observation of that call reports it;
    ``state_dim_seen``: the size of the state it observes; ``corrupt(n, state)``: what the
    ``n``-th observation reports instead of ``state`` (a sensor gone bad)."""

    action_dim, state_dim, control_hz = 2, 3, None

    def __init__(self, fail_at: int | None = None, success_at: int | None = None,
                 done_at: int | None = None, state_dim_seen: int = 3,
                 corrupt: Callable[[int, Any], Any] | None = None) -> None:  # fmt: skip
        self.fail_at, self.success_at, self.done_at = fail_at, success_at, done_at
        self.corrupt = corrupt
        self.state_dim_seen = state_dim_seen
        self.actions: list[npt.NDArray[np.float32]] = []
        self.n_obs = 0

    def action_bounds(self) -> tuple[npt.NDArray[np.float32], npt.NDArray[np.float32]]:
        return LOW, HIGH

    def reset(self) -> Observation:
        return Observation(np.zeros(self.state_dim_seen, np.float32))

    def act(self, action: npt.NDArray[np.float32]) -> None:
        if self.fail_at is not None and len(self.actions) + 1 >= self.fail_at:
            raise OSError("injected: lost connection to the arm")
        self.actions.append(action.copy())

    def observe(self) -> Observation:
        self.n_obs += 1
        n = self.n_obs
        success = None if self.success_at is None else n >= self.success_at
        done = self.done_at is not None and n >= self.done_at
        state: Any = np.full(self.state_dim_seen, n, np.float32)
        if self.corrupt is not None:
            state = self.corrupt(n, state)
        return Observation(state, success, done)

    def close(self) -> None:
        pass


def make(
    robot: FakeRobot, tmp_path: Path | None = None, max_sensor_faults: int = 5, **planner_kw: Any
) -> tuple[TickLoop, Planner, ActionScheduler, RunLog]:
    sched = ActionScheduler(2, 512, HZ)
    log = RunLog(None if tmp_path is None else tmp_path / "t.mcap")
    stop = StopFlag()
    loop = TickLoop(robot, sched, LOW, HIGH, HZ, state_dim=3, log=log, stop_flag=stop,
                    max_sensor_faults=max_sensor_faults)  # fmt: skip
    kw: dict[str, Any] = {"replan_every": 1, "inference_timeout_s": 0.25, "max_failures": 5}
    kw.update(planner_kw)
    planner = Planner(IdleModel(), "do it", sched, HZ, log=log, stop_flag=stop, **kw)
    return loop, planner, sched, log


def test_runs_to_the_seconds_limit(tmp_path: Path) -> None:
    robot = FakeRobot()
    loop, planner, sched, log = make(robot, tmp_path)
    t0 = time.perf_counter()
    loop.run(planner, 0.3, until_success=False)  # 60 steps at 200 Hz
    wall = time.perf_counter() - t0
    log.close()
    assert loop.stop_flag.reason == "seconds" and loop.error is None
    skipped = loop.ticker.skipped  # ticks skipped on a loaded machine: steps that never ran
    assert 60 <= loop.step <= 60 + skipped and loop.n_ticks + skipped == loop.step
    assert len(robot.actions) == loop.n_ticks
    assert loop.late.n == loop.overhead.n == loop.robot_s.n == loop.n_ticks
    assert wall >= 59 / HZ  # it waited for the deadlines
    assert loop.span_s == pytest.approx(loop.last_tick_s - (loop.first_tick_s or 0.0))
    assert 0.25 < loop.span_s < 0.3 + 0.2
    assert loop.any_success is None and loop.success_step is None
    assert planner.latest is not None and planner.latest[1] == loop.step
    assert sched.underruns == loop.n_ticks  # nothing was planned
    contents = read_log(tmp_path / "t.mcap")
    assert len(contents.topic("/action")) == len(contents.topic("/observation")) == loop.n_ticks
    assert contents.topic("/events")[0].data["event"] == "start"


def test_executes_the_scheduled_actions_clamped_then_holds(tmp_path: Path) -> None:
    robot = FakeRobot(done_at=40)
    loop, planner, sched, log = make(robot, tmp_path)
    rows = np.stack([np.linspace(-1.5, 1.5, 30), np.linspace(0.9, -0.9, 30)], 1)
    sched.submit(rows.astype(np.float32), 0.0)
    loop.run(planner, None, until_success=False)
    log.close()
    assert loop.stop_flag.reason == "episode_end" and loop.n_ticks == 40
    logged = read_log(tmp_path / "t.mcap").topic("/action")
    steps = [m.data["step"] for m in logged]
    sent = np.array([m.data["action"] for m in logged], np.float32)
    np.testing.assert_allclose(sent, np.array(robot.actions), atol=1e-6)
    clamped = np.clip(rows, LOW, HIGH).astype(np.float32)
    for k, a in zip(steps, sent, strict=True):
        if k < 30:
            np.testing.assert_allclose(a, clamped[k], atol=1e-6)
        else:  # the plan ran out: the last action is held
            np.testing.assert_allclose(a, sent[[s < 30 for s in steps]][-1], atol=1e-6)
    assert np.all(sent >= LOW) and np.all(sent <= HIGH)
    assert sched.underruns == sum(k >= 30 for k in steps) > 0
    assert loop.tick.jerk is not None and loop.tick.jerk > 0


def test_a_robot_that_raises_stops_with_robot_error(tmp_path: Path) -> None:
    robot = FakeRobot(fail_at=5)
    loop, planner, _, log = make(robot, tmp_path)
    loop.run(planner, 2.0, until_success=False)
    log.close()
    assert loop.stop_flag.reason == "robot_error"
    assert loop.error == "OSError: injected: lost connection to the arm"
    assert len(robot.actions) == 4 and loop.n_ticks == 5
    assert 4 <= loop.step <= 4 + loop.ticker.skipped  # the failed tick's step is not counted
    events = read_log(tmp_path / "t.mcap").topic("/events")
    last = events[-1].data
    assert last["event"] == "robot_error" and last["detail"] == loop.error
    assert "OSError" in last["trace"]


def _nan_from(first: int, value: Any = np.nan) -> Callable[[int, Any], Any]:
    def corrupt(n: int, state: Any) -> Any:
        if n < first:
            return state
        bad = state.astype(np.asarray(value).dtype)
        bad[1] = value
        return bad

    return corrupt


@pytest.mark.parametrize(
    ("value", "shown"), [(np.nan, "nan"), (np.inf, "inf"), (-1e30, "-1e+30"), (2e6, "2000000.0")]
)
def test_a_refused_state_is_a_sensor_fault_held_then_stopped(
    tmp_path: Path, value: float, shown: str
) -> None:
    """Observations 3.. report a bad entry: each is refused (not planned from, not logged as an
    observation), counted and logged; the tick goes on holding, and the 4th in a row stops."""
    robot = FakeRobot(corrupt=_nan_from(3, value))
    loop, planner, _, log = make(robot, tmp_path, max_sensor_faults=4)
    loop.run(planner, 2.0, until_success=False)
    log.close()
    assert loop.stop_flag.reason == "sensor_faults" and loop.error is None
    assert loop.sensor_faults == loop.sensor_faults_in_row == 4
    assert loop.n_ticks == 6 and len(robot.actions) == 6  # 2 good readings, then 4 refused
    assert planner.latest is not None and planner.latest[1] == 2  # the last good state only
    contents = read_log(tmp_path / "t.mcap")
    faults = [m.data for m in contents.topic("/events") if m.data["event"] == "sensor_fault"]
    assert [f["consecutive"] for f in faults] == [1, 2, 3, 4]
    assert all(f"robot: state[1] is {shown}" in f["detail"] for f in faults), faults[0]
    assert len(contents.topic("/observation")) == 2
    assert [m.data["step"] for m in contents.topic("/action")] == list(range(6))


def test_sensor_faults_that_do_not_repeat_do_not_stop_the_run() -> None:
    every_other = _nan_from(1)
    robot = FakeRobot(corrupt=lambda n, s: every_other(n, s) if n % 2 else s)
    loop, planner, _, _ = make(robot, max_sensor_faults=2)
    loop.run(planner, 0.1, until_success=False)  # 20 steps
    assert loop.stop_flag.reason == "seconds"
    assert loop.sensor_faults >= 9 and loop.sensor_faults_in_row <= 1


@pytest.mark.parametrize(
    ("corrupt", "message"),
    [
        (lambda n, s: np.zeros(4, np.float32), "expected 3 values, got 4"),
        (lambda n, s: s.reshape(1, 3), r"expected shape \[3\], got \[1, 3\]"),
        (lambda n, s: s + 1j, "must be real numbers, got dtype complex"),
        (lambda n, s: np.array([0.0, None, 1.0], dtype=object), "None at robot: state\\[1\\]"),
        (lambda n, s: ["a", "b", "c"], "must be real numbers, got dtype <U1"),
    ],
)
def test_a_state_of_another_kind_is_a_sensor_fault(corrupt: Any, message: str) -> None:
    loop, planner, _, _ = make(FakeRobot(corrupt=corrupt), max_sensor_faults=3)
    loop.run(planner, 2.0, until_success=False)
    assert loop.stop_flag.reason == "sensor_faults" and loop.sensor_faults == 3
    assert loop.step == 3 and planner.latest is None  # nothing reached the planner
    with pytest.raises(ValueError, match=message):
        loop.state(Observation(corrupt(1, np.zeros(3, np.float32))))


@pytest.mark.parametrize("until_success", [True, False])
def test_success_bookkeeping_and_until_success(until_success: bool) -> None:
    robot = FakeRobot(success_at=7)
    loop, planner, _, _ = make(robot)
    loop.run(planner, 0.15, until_success=until_success)  # 30 steps
    assert loop.any_success is True and loop.success_step is not None
    assert 7 <= loop.success_step <= 7 + loop.ticker.skipped  # the 7th observation
    if until_success:
        assert loop.stop_flag.reason == "success" and loop.step == loop.success_step
        assert loop.n_ticks == 7
    else:
        assert loop.stop_flag.reason == "seconds" and loop.step >= 30


def test_episode_end_stops() -> None:
    loop, planner, _, _ = make(FakeRobot(done_at=12))
    loop.run(planner, 5.0, until_success=False)
    assert loop.stop_flag.reason == "episode_end" and loop.n_ticks == 12
    assert 12 <= loop.step <= 12 + loop.ticker.skipped
    assert loop.any_success is None


def test_another_stop_request_ends_the_loop() -> None:
    loop, planner, _, _ = make(FakeRobot())
    loop.stop_flag.request("SIGINT")
    loop.run(planner, 5.0, until_success=False)
    assert loop.n_ticks == 0 and loop.step == 0 and loop.stop_flag.reason == "SIGINT"


def test_the_tick_hands_observations_over_and_counts_a_hanging_call() -> None:
    loop, planner, _, _ = make(FakeRobot(), replan_every=5, inference_timeout_s=1.0,
                               max_failures=100)  # fmt: skip
    planner.in_flight_since = time.perf_counter() - 10.5  # a call hanging for 10 timeouts
    loop.run(planner, 0.1, until_success=False)  # 20 steps
    assert planner.latest is not None and planner.latest[1] == loop.step
    assert float(planner.latest[0][0]) == loop.n_ticks  # the newest observation
    assert planner.wake.is_set()  # a plan was due (next_plan 5)
    assert planner.failures.timeout in (10, 11)  # counted once per interval, not per tick
    assert loop.stop_flag.reason == "seconds"
