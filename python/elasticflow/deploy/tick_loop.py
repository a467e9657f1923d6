"""The control side of a run: one tick per control period, the robot driven from the scheduler.

It owns :class:`TickLoop`: the Rust :class:`Ticker` (the deadlines), the Rust
:class:`ControlTick` (pop the action due now from the :class:`ActionScheduler`, clamp it to the
robot's bounds, stream the jerk, log action/observation/timing), the action buffer, the tick's
histograms and counters (lateness, overhead, robot time, deadline misses), the success
bookkeeping and the tick-side stops (``seconds``, ``success``, ``episode_end``,
``robot_error``, ``sensor_faults``). It never calls the model and never waits for it: it hands
each observation to the :class:`~elasticflow.deploy.planner.Planner` and checks it for hanging
calls.

Sensor faults: an observed state that is not finite, real and of the model's size
(:func:`~elasticflow.modeling.states.check_states`: NaN, inf, beyond
:data:`~elasticflow.modeling.states.MAX_STATE_ABS`, complex, another size) is refused before
it reaches the planner, logged (``sensor_fault`` on ``/events``, naming the entry and value;
the step's ``/action`` is logged, its ``/observation`` is not) and counted. The tick keeps
executing the plan it has, then holds the last action, as for a failed model call; after
``max_sensor_faults`` refused states in a row it stops the run (``sensor_faults``). It imports
:mod:`elasticflow._core`, :mod:`elasticflow.modeling.states` and other
:mod:`elasticflow.deploy` modules (never :mod:`elasticflow.training` or
:mod:`elasticflow.benchmark`).
"""

from __future__ import annotations

import time
import traceback

import numpy as np
import numpy.typing as npt

from elasticflow._core import ActionScheduler, ControlTick, Ticker
from elasticflow.deploy.planner import Planner
from elasticflow.deploy.robot import Observation, Robot
from elasticflow.deploy.run_log import Histogram, RunLog, StopFlag
from elasticflow.modeling.states import check_states

__all__ = ["TickLoop"]


class TickLoop:
    """The control tick of a run: see the module docstring.

    Tick ``k`` is due ``k / control_hz`` s after :meth:`run` starts the clock; it executes step
    ``k`` and reads the state at step ``k + 1``. After :meth:`run`: ``step`` (control steps
    executed), ``n_ticks``, ``first_tick_s`` / ``last_tick_s`` (when the first and last tick
    started, s after the start), ``misses`` (ticks that overran the next deadline, plus skipped
    ticks), ``any_success`` / ``success_step``, ``error`` (what the robot raised) and the
    histograms ``late`` (lateness), ``overhead`` (the tick's own work, robot excluded) and
    ``robot_s`` (``act`` + ``observe``), all in seconds; ``sensor_faults`` (observed states
    refused, in all) and ``sensor_faults_in_row`` (the current run of them).

    Args:
        robot: the robot driven.
        sched: the scheduler the actions are popped from.
        low, high: the robot's action bounds (actions are clamped to them).
        control_hz: tick rate (Hz).
        state_dim: the model's state size (an observed state must have it).
        max_sensor_faults: refused states in a row after which the run stops
            (``sensor_faults``).
        log: the run's log (``/action``, ``/observation``, ``/timing``, ``/events``).
        stop_flag: the run's stop flag: the loop ends when it is set, and sets it to stop.
        t0_ns: wall time (ns since the epoch) the logged tick times count from (default: now).
    """

    def __init__(
        self,
        robot: Robot,
        sched: ActionScheduler,
        low: npt.NDArray[np.float32],
        high: npt.NDArray[np.float32],
        control_hz: float,
        *,
        state_dim: int,
        log: RunLog,
        stop_flag: StopFlag,
        t0_ns: int | None = None,
        max_sensor_faults: int = 5,
    ) -> None:
        self.robot = robot
        self.control_hz = float(control_hz)
        self.period_s = 1.0 / self.control_hz
        self.state_dim = int(state_dim)
        self.log = log
        self.stop_flag = stop_flag
        self.t0_ns = time.time_ns() if t0_ns is None else int(t0_ns)
        self.ticker = Ticker(self.control_hz)
        self.tick = ControlTick(sched, low, high, log.logger)
        self.action = np.zeros(robot.action_dim, dtype=np.float32)
        self.late = Histogram()
        self.overhead = Histogram()
        self.robot_s = Histogram()
        self.misses = 0
        self.step = 0
        self.first_tick_s: float | None = None
        self.last_tick_s = 0.0
        self.n_ticks = 0
        self.any_success: bool | None = None
        self.success_step: int | None = None
        self.error: str | None = None
        self.max_sensor_faults = int(max_sensor_faults)
        self.sensor_faults = 0
        self.sensor_faults_in_row = 0

    def state(self, obs: Observation) -> npt.NDArray[np.float32]:
        """The observed state as float32 ``[state_dim]``.

        Raises:
            ValueError: not ``state_dim`` finite real numbers within
                :data:`~elasticflow.modeling.states.MAX_STATE_ABS` (the message names the
                entry and its value).
        """
        return check_states(obs.state, self.state_dim, name="robot: state")

    def sensor_fault(
        self,
        step: int,
        detail: str,
        action: npt.NDArray[np.float32] | None = None,
        t_ns: int | None = None,
    ) -> None:
        """Counts a refused observation (read after control step ``step``): logs
        ``sensor_fault`` on ``/events`` (and ``action``, the step's executed action, on
        ``/action`` at ``t_ns``, ns since the epoch), and at ``max_sensor_faults`` in a row
        requests the stop (``sensor_faults``)."""
        self.sensor_faults += 1
        self.sensor_faults_in_row += 1
        n = self.sensor_faults_in_row
        if action is not None:
            t = self.t0_ns + int(step * self.period_s * 1e9) if t_ns is None else t_ns
            self.log.log("/action", t, {"step": step, "action": action.tolist()})
        self.log.event("sensor_fault", step=step, detail=detail, consecutive=n)
        if n >= self.max_sensor_faults:
            self.stop_flag.request("sensor_faults")

    def run(self, planner: Planner, seconds: float | None, until_success: bool) -> None:
        """Starts the clock and ticks until the stop flag is set: by ``seconds`` of control
        steps (``seconds``), the first success (with ``until_success``), the episode's end
        (``episode_end``), a robot that raises (``robot_error``, ``error`` set) or anyone else.
        Each tick hands its observation to ``planner`` and checks it for a hanging call."""
        hz, period, t0_ns = self.control_hz, self.period_s, self.t0_ns
        # everything the tick touches, bound to locals: no attribute lookups per tick
        action, act, observe, state_of = self.action, self.robot.act, self.robot.observe, self.state
        begin, log_step = self.tick.begin, self.tick.log_step
        late_add, overhead_add, robot_add = self.late.add, self.overhead.add, self.robot_s.add
        event, request_stop = self.log.event, self.stop_flag.request
        stop_is_set, wait, perf_counter = self.stop_flag.is_set, self.ticker.wait, time.perf_counter
        offer, check_timeout = planner.offer, planner.check_timeout
        misses, step, n_ticks = self.misses, self.step, self.n_ticks
        first_tick_s, last_tick_s = self.first_tick_s, self.last_tick_s
        any_success, success_step = self.any_success, self.success_step
        limit = None if seconds is None else max(1, round(seconds * hz))
        try:
            self.ticker.start()
            event("start", control_hz=hz)
            prev_overhead = 0.0
            while not stop_is_set():
                k, lateness, skipped = wait()
                t_tick = perf_counter()
                if skipped:
                    misses += skipped
                    event("ticks_skipped", step=k, skipped=skipped)
                late_add(lateness)
                last_tick_s = k * period + lateness  # when this tick started (s)
                if first_tick_s is None:
                    first_tick_s = last_tick_s
                n_ticks += 1
                begin(k, action)  # pop step k, clamp to the bounds, jerk (Rust)
                t_robot = perf_counter()
                try:
                    act(action)
                    obs = observe()
                except Exception as e:
                    self.error = f"{type(e).__name__}: {e}"
                    event("robot_error", step=k, detail=self.error, trace=traceback.format_exc())
                    request_stop("robot_error")
                    break
                t_back = perf_counter()
                robot_add(t_back - t_robot)
                step = k + 1
                t_ns = t0_ns + int((k * period + lateness) * 1e9)
                state: npt.NDArray[np.float32] | None
                try:
                    state = state_of(obs)
                except ValueError as e:  # a sensor fault: not planned from, not logged as one
                    state = None
                    self.sensor_fault(k, str(e), action, t_ns)
                if state is not None:
                    if self.sensor_faults_in_row:
                        self.sensor_faults_in_row = 0
                    success = None if obs.success is None else bool(obs.success)
                    try:
                        log_step(k, t_ns, state, success, lateness, t_back - t_robot,
                                 prev_overhead)  # fmt: skip
                    except ValueError as e:  # the log's disk is full: the run stops on it
                        self.log.write_failed(e)
                    if obs.success is not None:
                        any_success = bool(any_success) or bool(obs.success)
                        if obs.success and success_step is None:
                            success_step = step
                            event("success", step=step)
                            if until_success:
                                request_stop("success")
                if obs.done:
                    request_stop("episode_end")
                if limit is not None and step >= limit:
                    request_stop("seconds")
                if planner.in_flight_since is not None:
                    check_timeout(k)  # a call past its timeout counts once per timeout interval
                if state is not None:
                    offer(state, step, obs.images)  # wakes the inference thread when a plan is due
                work = perf_counter() - t_tick
                prev_overhead = work - (t_back - t_robot)
                overhead_add(prev_overhead)
                if lateness + work > period:
                    misses += 1
        finally:
            self.misses, self.step, self.n_ticks = misses, step, n_ticks
            self.first_tick_s, self.last_tick_s = first_tick_s, last_tick_s
            self.any_success, self.success_step = any_success, success_step

    @property
    def span_s(self) -> float:
        """Seconds from the first tick's start to the last's (0 before two ticks)."""
        return 0.0 if self.first_tick_s is None else self.last_tick_s - self.first_tick_s
