"""``Planner``, the inference side of a run, on its own: a fake model and the real Rust
``ActionScheduler`` and ``McapLogger``.

No tight timing: slow calls are a sleep far past a short timeout, hanging calls are an Event
the test releases, and the timeout bookkeeping is checked with a call start set in the past.
"""

from __future__ import annotations

import threading
import time
from pathlib import Path
from typing import Any

import numpy as np
import numpy.typing as npt
import pytest

from elasticflow._core import ActionScheduler, resample_chunk
from elasticflow.deploy.exported import Plan
from elasticflow.deploy.logger import read_log
from elasticflow.deploy.planner import Planner
from elasticflow.deploy.run_log import RunLog, StopFlag

HZ = 100.0
STATE = np.zeros(3, np.float32)


class FakeModel:
    """A 2-D action, 3-D state :class:`ChunkModel`: ``plan`` returns ``knots`` over
    ``horizon_s``, or fails as ``mode`` says (raise | nan | inf | slow | block)."""

    action_dim, state_dim, num_knots = 2, 3, 4
    t_min_s, t_max_s, control_hz = 0.1, 0.3, HZ
    action_min = -np.ones(2, np.float32)
    action_max = np.ones(2, np.float32)

    def __init__(self, horizon_s: float = 0.2, mode: str | None = None) -> None:
        self.horizon_s, self.mode = horizon_s, mode
        self.knots = np.stack([np.linspace(0, 0.6, 4), np.full(4, -0.5)], 1).astype(np.float32)
        self.steps: list[int] = []  # the state[0] of each call (the tests put the step there)
        self.release = threading.Event()

    def embed(self, instruction: str) -> Any:
        return None

    def describe(self) -> dict[str, Any]:
        return {"model": "fake"}

    def plan(self, state: npt.ArrayLike, instruction: str) -> Plan:
        self.steps.append(int(np.asarray(state)[0]))
        mode = self.mode
        if mode == "raise":
            raise RuntimeError("injected model failure")
        if mode == "nan":
            knots = self.knots.copy()
            knots[2, 1] = np.nan
            return Plan(knots, self.horizon_s)
        if mode == "inf":
            return Plan(self.knots, float("inf"))
        if mode == "slow":
            time.sleep(0.15)
        if mode == "block":
            self.release.wait(30)
        return Plan(self.knots, self.horizon_s)


def make(
    model: FakeModel, tmp_path: Path | None = None, **kw: Any
) -> tuple[Planner, ActionScheduler, RunLog]:
    sched = ActionScheduler(2, 256, HZ)
    log = RunLog(None if tmp_path is None else tmp_path / "p.mcap")
    args: dict[str, Any] = {"replan_every": 1, "inference_timeout_s": 0.05, "max_failures": 5}
    args.update(kw)
    planner = Planner(model, "do it", sched, HZ, log=log, stop_flag=StopFlag(), **args)
    return planner, sched, log


def events(path: Path) -> list[dict[str, Any]]:
    return [m.data for m in read_log(path).topic("/events")]


def test_plan_submits_a_chunk_the_scheduler_pops(tmp_path: Path) -> None:
    model = FakeModel(horizon_s=5.0)  # beyond t_max: clamped to 0.3 s = 30 steps
    planner, sched, log = make(model, tmp_path)
    assert planner.plan(STATE, 7)
    assert planner.chunks == 1 and planner.inference_s.n == 1 and planner.in_flight_since is None
    assert sched.pending == 30 and sched.buffered_until_s == pytest.approx(36 / HZ)
    rows = resample_chunk(model.knots, 0.3, HZ)
    popped = np.array([sched.pop(k / HZ) for k in range(7, 37)])  # from the observation's step
    np.testing.assert_allclose(popped, rows, atol=1e-6)
    np.testing.assert_allclose(popped[0], model.knots[0], atol=1e-6)
    assert sched.underruns == 0
    log.close()
    chunk = read_log(tmp_path / "p.mcap").topic("/chunk")
    assert len(chunk) == 1
    assert chunk[0].data["obs_step"] == 7 and chunk[0].data["horizon_s"] == pytest.approx(0.3)
    assert chunk[0].data["steps"] == 30 and chunk[0].data["accepted"] == 30
    assert planner.failures.counts() == {"error": 0, "nonfinite": 0, "timeout": 0}


@pytest.mark.parametrize("mode", ["nan", "inf"])
def test_nonfinite_output_is_counted_and_nothing_submitted(tmp_path: Path, mode: str) -> None:
    planner, sched, log = make(FakeModel(mode=mode), tmp_path)
    assert not planner.plan(STATE, 3)
    assert planner.failures.nonfinite == 1 and planner.failures.consecutive == 1
    assert planner.chunks == 0 and sched.pending == 0 and planner.inference_s.n == 0
    log.close()
    (ev,) = events(tmp_path / "p.mcap")
    assert ev == {"event": "model_nonfinite", "step": 3, "consecutive": 1,
                  "detail": "NaN/inf in the model's output"}  # fmt: skip
    assert read_log(tmp_path / "p.mcap").topic("/chunk") == []


def test_an_exception_counts_as_error(tmp_path: Path) -> None:
    planner, sched, log = make(FakeModel(mode="raise"), tmp_path)
    assert not planner.plan(STATE, 0)
    assert planner.failures.counts() == {"error": 1, "nonfinite": 0, "timeout": 0}
    assert planner.in_flight_since is None and sched.pending == 0
    log.close()
    (ev,) = events(tmp_path / "p.mcap")
    assert ev["event"] == "model_error"
    assert ev["detail"] == "RuntimeError: injected model failure"


def test_a_call_slower_than_the_timeout_is_discarded() -> None:
    planner, sched, _ = make(FakeModel(mode="slow"), inference_timeout_s=0.02)
    assert not planner.plan(STATE, 0)
    assert planner.failures.timeout == 1 and planner.chunks == 0 and sched.pending == 0


def test_max_failures_in_a_row_stop_the_run_and_a_success_resets_the_count() -> None:
    model = FakeModel(mode="raise")
    planner, _, _ = make(model, max_failures=3)
    for _ in range(2):
        assert not planner.plan(STATE, 0)
    assert planner.failures.consecutive == 2 and not planner.stop_flag.is_set()
    model.mode = None
    assert planner.plan(STATE, 0)
    assert planner.failures.consecutive == 0
    model.mode = "raise"
    for _ in range(2):
        planner.plan(STATE, 0)
    assert not planner.stop_flag.is_set()  # 2 in a row again, not 4
    planner.plan(STATE, 0)
    assert planner.stop_flag.is_set() and planner.stop_flag.reason == "model_failures"
    assert planner.failures.error == 5 and planner.failures.consecutive == 3


def test_offer_wakes_the_thread_only_when_a_plan_is_due() -> None:
    planner, _, _ = make(FakeModel(), replan_every=4)
    assert planner.next_plan == 4
    for step in (1, 2, 3):
        planner.offer(STATE, step)
        assert not planner.wake.is_set()
    assert planner.latest is not None and planner.latest[1] == 3
    planner.offer(STATE, 4)
    assert planner.wake.is_set() and planner.latest[1] == 4


def test_check_timeout_counts_a_hanging_call_once_per_interval(tmp_path: Path) -> None:
    planner, _, log = make(FakeModel(), tmp_path, inference_timeout_s=1.0, max_failures=100)
    planner.check_timeout(0)  # nothing in flight
    t_call = time.perf_counter() - 2.5
    planner.in_flight_since = t_call  # a call that started 2.5 timeouts ago
    planner.check_timeout(10)
    assert planner.failures.timeout == 2 and planner.timed_out_call == t_call
    planner.check_timeout(11)
    assert planner.failures.timeout == 2  # the same intervals are not counted twice
    planner.in_flight_since = t_call = time.perf_counter() - 1.5  # the next call, hanging too
    planner.check_timeout(12)
    assert planner.failures.timeout == 3 and planner.timed_out_n == 1  # its count starts at 0
    planner.in_flight_since = time.perf_counter() - 0.5  # a call within its timeout
    planner.check_timeout(13)
    assert planner.failures.timeout == 3 and planner.timed_out_call == t_call
    log.close()
    steps = [e["step"] for e in events(tmp_path / "p.mcap") if e["event"] == "model_timeout"]
    assert steps == [10, 10, 12]


def test_a_call_the_tick_timed_out_is_discarded_when_it_returns() -> None:
    model = FakeModel(mode="block")
    planner, sched, _ = make(model, inference_timeout_s=0.05)
    result: list[bool] = []
    t = threading.Thread(target=lambda: result.append(planner.plan(STATE, 0)))
    t.start()
    try:
        deadline = time.monotonic() + 5
        while planner.in_flight_since is None and time.monotonic() < deadline:
            time.sleep(0.005)
        time.sleep(0.12)
        planner.check_timeout(9)  # as the tick does while the call hangs
        counted = planner.failures.timeout
        assert counted >= 2
    finally:
        model.release.set()
        t.join(10)
    assert result == [False]  # discarded: not counted again, nothing submitted
    assert planner.failures.timeout == counted and sched.pending == 0 and planner.chunks == 0


def test_the_thread_plans_when_due_and_stop_joins_it() -> None:
    model = FakeModel()
    planner, sched, _ = make(model, replan_every=3)
    planner.offer(STATE, 0)
    planner.start()
    try:
        planner.offer(np.full(3, 2, np.float32), 2)
        time.sleep(0.12)  # the thread wakes every 50 ms anyway: nothing is due at step 2
        assert model.steps == []
        planner.offer(np.full(3, 3, np.float32), 3)
        deadline = time.monotonic() + 5
        while planner.chunks < 1 and time.monotonic() < deadline:
            time.sleep(0.005)
        assert model.steps == [3] and planner.chunks == 1 and planner.next_plan == 6
        assert sched.buffered_until_s == pytest.approx((3 + 19) / HZ)  # steps 3..22
    finally:
        assert planner.stop(join_timeout_s=5.0)
    assert planner.stop_flag.is_set() and planner.stop_flag.reason is None
    assert planner._thread is not None and not planner._thread.is_alive()


def test_stop_reports_a_thread_hung_in_a_call(tmp_path: Path) -> None:
    model = FakeModel(mode="block")
    planner, _, log = make(model, tmp_path, inference_timeout_s=10.0)
    assert planner.stop(join_timeout_s=0.1)  # never started: nothing to join
    planner.stop_flag.clear()
    planner.offer(STATE, 1)
    planner.start()
    deadline = time.monotonic() + 5
    while planner.in_flight_since is None and time.monotonic() < deadline:
        time.sleep(0.005)
    assert not planner.stop(join_timeout_s=0.1)
    model.release.set()
    assert planner.stop(join_timeout_s=5.0)
    log.close()
    assert [e["event"] for e in events(tmp_path / "p.mcap")] == ["inference_thread_hung"]
