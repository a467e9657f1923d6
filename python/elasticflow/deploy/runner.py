"""``RealtimeRunner``: drive a robot with an exported one-step policy at a fixed control rate.

Two threads (docs/design.md section 6):

- the **control tick** (:class:`~elasticflow.deploy.tick_loop.TickLoop`, on the thread that
  calls :meth:`RealtimeRunner.run`, or a background thread after :meth:`~RealtimeRunner.start`)
  waits for its deadline on the Rust :class:`Ticker` (the GIL is released while it waits), pops
  the action due now from the Rust :class:`ActionScheduler`, clamps it to the robot's bounds,
  sends it (``robot.act``), reads the observation, feeds the streaming Rust
  :class:`JerkAccumulator` and logs through the Rust :class:`McapLogger` (a background writer
  thread: no file I/O on the tick). It never calls the model and never waits for it.
- the **inference thread** (:class:`~elasticflow.deploy.planner.Planner`) takes the newest
  observation every ``replan_every`` control steps, runs the exported model once (1-NFE,
  guided), discretises the knots over ``T`` to control steps (Rust :func:`resample_chunk`) and
  submits them stamped with that observation's step. The scheduler drops the steps that passed
  while the model ran and cross-fades the overlap with the plan it replaces.

They share the run's log and stop flag (:mod:`~elasticflow.deploy.run_log`: ``RunLog``,
``StopFlag``). :class:`RealtimeRunner` composes them: it checks the setup, plans once before the
clock starts, runs the tick, tears both down and builds the :class:`RunReport`.

Clocks: tick ``k`` is due at ``k / control_hz`` seconds after the start; the observation read on
tick ``k`` (after its action) is the state at step ``k + 1``, so a chunk planned from it starts
at step ``k + 1``.

Faults: a model call that raises, returns NaN/inf, or takes longer than
``inference_timeout_s`` is discarded, logged (``/events``) and counted; the tick keeps executing
the plan it has, then holds the last action (an underrun). After ``max_failures`` consecutive
failures the runner stops (``stop_reason="model_failures"``). An observed state that is not
finite, real and of the model's size (NaN, inf, beyond
:data:`~elasticflow.modeling.states.MAX_STATE_ABS`, complex, another size) is a sensor fault
under the same policy: it is refused before it reaches the model, logged (``sensor_fault``)
and counted, the tick holds the plan it has, and ``max_failures`` refused states in a row stop
the run (``stop_reason="sensor_faults"``), also before the clock starts, on the state read at
reset. A robot that raises stops the run; the log is flushed and closed either way, and
SIGINT/SIGTERM (when :meth:`run` is on the main thread) stop the run cleanly with a complete log
(``signal`` in the report names it, even when it arrived after another stop reason).
"""

from __future__ import annotations

import gc
import signal
import sys
import threading
import time
import traceback
import warnings
from collections.abc import Iterator
from contextlib import contextmanager
from dataclasses import asdict, dataclass, field
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any

import numpy as np
import numpy.typing as npt

from elasticflow._core import ActionScheduler
from elasticflow.checks import MAX_CONTROL_HZ, MAX_SECONDS, check_float, check_instruction
from elasticflow.config import OperatingPoint
from elasticflow.deploy.exported import ExportedPolicy, ModelFileError
from elasticflow.deploy.planner import ChunkModel, Planner
from elasticflow.deploy.robot import Robot, check_robot, robot_outcome
from elasticflow.deploy.run_log import Histogram as Histogram
from elasticflow.deploy.run_log import RunLog, StopFlag
from elasticflow.deploy.tick_loop import TickLoop
from elasticflow.outputs import check_output

__all__ = ["ChunkModel", "RealtimeRunner", "RunReport", "format_report"]


@dataclass
class RunReport:
    """The outcome and timing of one run. Milliseconds unless a name says otherwise.

    - ``control_hz_achieved``: ticks per second of wall time between the first and last tick.
    - ``tick_jitter_ms``: how late each tick started against its deadline (p50/p99/max).
    - ``tick_overhead_us``: the runner's own work per tick (scheduler pop, clamp, jerk, logging),
      the robot's ``act``/``observe`` excluded (``robot_ms``), p50/p99/p99.99/max: the log call
      never waits for the log's writer, so its tail is the machine's, not the disk's;
      ``tick_overhead_pct_of_period`` is its p50 as a share of the control period.
    - ``inference_ms``: wall time of the model calls (observation in, chunk out), p50/p99/max.
    - Every duration summary holds ``p50``, ``p99``, ``p99.99`` and ``max``.
    - ``deadline_misses``: ticks that finished after the next tick's deadline, plus ticks skipped
      after falling a whole period behind; ``underruns``: ticks with no planned action (the last
      action was held); ``dropped``: planned steps that arrived too late to execute.
    - ``failures``: discarded model calls by kind (``error``, ``nonfinite``, ``timeout``);
      ``sensor_faults``: observed states refused (NaN, inf, out of bounds, wrong size).
    - ``jerk``: mean squared jerk of the executed (clamped) actions, (action units)^2/s^6.
    - ``success``: whether the robot reported success during the run (``None``: it cannot tell).
    - ``stop_reason``: ``seconds``, ``success``, ``episode_end``, ``stopped``, ``SIGINT``,
      ``SIGTERM``, ``model_failures``, ``sensor_faults``, ``robot_error`` or ``log_error`` (a
      write of the log failed, e.g. a full disk; the file keeps every message up to its last
      flush); ``error`` says what happened. ``signal``: the signal that arrived during the run
      (``SIGINT``, ``SIGTERM``), also when another reason had already stopped it, else
      ``None``.
    - ``model["instruction_cache"]`` (an exported model): its instruction cache's ``size``,
      ``maxsize``, ``hits`` and ``misses``.
    - ``log_messages``: messages logged; ``log_dropped``: messages the log's writer dropped
      because it fell behind (the tick never waits for the log; the MCAP file shows the gaps).
    - ``outcome``: what the robot reports about the run beyond success, from its optional
      ``outcome()`` (:mod:`elasticflow.deploy.robot`); for
      :class:`~elasticflow.benchmark.metaworld.MetaWorldRobot` on a multimodal task, the route
      the episode took (``route``, ``routes``); empty when the robot has none.
    """

    instruction: str
    robot: str
    model: dict[str, Any]
    steps: int
    seconds: float
    control_hz_target: float
    control_hz_achieved: float
    tick_jitter_ms: dict[str, float]
    tick_overhead_us: dict[str, float]
    tick_overhead_pct_of_period: float
    robot_ms: dict[str, float]
    inference_ms: dict[str, float]
    chunks: int
    deadline_misses: int
    underruns: int
    dropped: int
    overwritten: int
    failures: dict[str, int]
    jerk: float | None
    success: bool | None
    first_success_step: int | None
    stop_reason: str
    error: str | None = None
    log_path: str | None = None
    log_messages: int = 0
    log_dropped: int = 0
    settings: dict[str, Any] = field(default_factory=dict)
    sensor_faults: int = 0
    signal: str | None = None
    outcome: dict[str, Any] = field(default_factory=dict)

    def to_dict(self) -> dict[str, Any]:
        """The report as JSON-able values."""
        return asdict(self)


class RealtimeRunner:
    """Runs an exported policy on a robot in real time; see the module docstring.

    Args:
        model: an exported model file (``elasticflow export``), ``"default"`` (the shipped
            policy) or another shipped model's name (``"elasticflow-multimodal"``), or a
            loaded :class:`~elasticflow.deploy.exported.ExportedPolicy` (or any
            :class:`ChunkModel`).
        robot: a :class:`~elasticflow.deploy.robot.Robot`.
        control_hz: tick rate (Hz); default: the robot's rate, else the model's training rate.
        horizon: fixed control horizon ``T`` (s) within the model's range; ``None``: the model's
            own choice per call (elastic horizon).
        guidance_scale: guidance scale ``w`` (default: the export's).
        log: write an MCAP log of the run here (observations, actions, chunks, timing,
            instruction, events); ``None``: no log. An existing file there is refused (before
            anything runs) unless ``overwrite``.
        replan_every: control steps between model calls (default: the model's operating
            point, ``model.operating_point``; the shipped policy's is 1, a new plan at every
            control step, which a 1-NFE call of a few ms affords at 80 Hz: it measured 91.1 % on
            MT50 so, against 84.8 % every 4 steps and 82.0 % every 8, with less jerk:
            docs/results.md; 1 for a model that records none).
        blend_steps: steps over which a new chunk cross-fades into the current plan (default:
            the model's operating point; 4 for a model that records none).
        max_failures: consecutive failed model calls, or consecutive refused sensor states,
            after which the run stops.
        inference_timeout_s: a model call slower than this is discarded as a failure.
        threads: torch threads of the model (default 1: the other core stays with the tick).
        seed: seed of the sampler noise (a loaded model keeps its own).
        flush_every_s: the log's flush interval (s): what a killed process can lose at most
            (default 0.5; every flush closes an MCAP chunk, whose index the writer keeps until
            the end, ~200 bytes each: 0.1 s costs ~0.13 MB of memory per minute of run, 0.5 s
            ~0.03).
        overwrite: let ``log`` replace an existing file, which must be an MCAP log ElasticFlow
            wrote (anything else is never replaced); also what a second :meth:`run` of this
            runner needs to replace the first one's log.

    Raises:
        ModelFileError: the model file is missing/corrupt/foreign, or does not fit the robot
            (state or action size, action range outside the robot's bounds), or the horizon is
            outside the model's range.
        ValueError: bad settings (rates, counts), or a ``log`` path that cannot receive the
            log (:class:`~elasticflow.checks.InputError`, naming it).
    """

    def __init__(
        self,
        model: str | Path | ChunkModel,
        robot: Robot,
        control_hz: float | None = None,
        horizon: float | None = None,
        guidance_scale: float | None = None,
        log: str | Path | None = None,
        *,
        replan_every: int | None = None,
        blend_steps: int | None = None,
        max_failures: int = 5,
        inference_timeout_s: float = 0.25,
        threads: int | None = 1,
        seed: int = 0,
        flush_every_s: float = 0.5,
        overwrite: bool = False,
    ) -> None:
        if log is not None:  # before the model loads: the same rule as the commands' outputs
            check_output("log", log, overwrite=bool(overwrite))
        self.overwrite = bool(overwrite)
        self.low, self.high = check_robot(robot)
        self.robot = robot
        if isinstance(model, (str, Path)):
            self.model: ChunkModel = ExportedPolicy(
                model, guidance_scale=guidance_scale, horizon_s=horizon, threads=threads, seed=seed
            )
        else:
            if guidance_scale is not None or horizon is not None:
                raise ValueError(
                    "guidance_scale/horizon: set them on the loaded model (ExportedPolicy(...)),"
                    " not on the runner"
                )
            self.model = model
        m = self.model
        if m.action_dim != robot.action_dim:
            raise ModelFileError(
                f"model: it outputs {m.action_dim}-D actions, the robot takes {robot.action_dim}-D"
            )
        if m.state_dim != robot.state_dim:
            raise ModelFileError(
                f"model: it takes a {m.state_dim}-D state, the robot observes {robot.state_dim}-D"
            )
        tol = 1e-5
        if np.any(m.action_min < self.low - tol) or np.any(m.action_max > self.high + tol):
            raise ModelFileError(
                f"model: its actions span [{_fmt(m.action_min)}, {_fmt(m.action_max)}], outside"
                f" the robot's bounds [{_fmt(self.low)}, {_fmt(self.high)}]"
            )
        # an ExportedPolicy records one; any other ChunkModel gets the defaults
        op = getattr(m, "operating_point", None) or OperatingPoint()
        if replan_every is None:
            replan_every = op.replan_every
        if blend_steps is None:
            blend_steps = op.blend_steps
        hz = control_hz if control_hz is not None else (robot.control_hz or m.control_hz)
        hz = check_float("control_hz", hz, low=0.0, low_open=True, high=MAX_CONTROL_HZ)
        if robot.control_hz is not None and abs(robot.control_hz - hz) > 1e-9:
            raise ValueError(
                f"control_hz: the robot runs at {robot.control_hz:g} Hz, not {hz:g} Hz"
                " (configure the robot's rate)"
            )
        if replan_every < 1 or blend_steps < 0 or max_failures < 1:
            raise ValueError(
                "replan_every and max_failures must be >= 1, blend_steps >= 0; got"
                f" {replan_every}, {max_failures}, {blend_steps}"
            )
        if not (inference_timeout_s > 0 and flush_every_s > 0):
            raise ValueError("inference_timeout_s and flush_every_s must be > 0")
        if abs(hz - m.control_hz) > 1e-9:
            warnings.warn(
                f"control_hz: running at {hz:g} Hz, the model was trained at {m.control_hz:g} Hz"
                " (its horizon is in seconds, so chunks are resampled to the new rate; actions"
                " that are per-step deltas change speed)",
                stacklevel=2,
            )
        self.control_hz = float(hz)
        self.replan_every = int(replan_every)
        self.blend_steps = int(blend_steps)
        self.max_failures = int(max_failures)
        self.inference_timeout_s = float(inference_timeout_s)
        self.log_path = None if log is None else Path(log)
        self.flush_every_s = float(flush_every_s)
        self._stop = StopFlag()  # the run's stop request and its reason
        self._busy = threading.Lock()  # held while a loop runs: one loop per runner
        self._thread: threading.Thread | None = None
        self._report: RunReport | None = None
        self._run_error: BaseException | None = None
        self._signal: str | None = None  # the signal that arrived during the current run

    # ---------------------------------------------------------------------------------------
    # Public API
    # ---------------------------------------------------------------------------------------
    def run(
        self, instruction: str, seconds: float | None = None, until_success: bool = False
    ) -> RunReport:
        """Runs until ``seconds`` of wall time have passed, the robot reports success (with
        ``until_success``), its episode ends, :meth:`stop` is called, a signal arrives, or a
        fault stops it; returns the :class:`RunReport`.

        On the main thread, SIGINT and SIGTERM stop the run cleanly (the previous handlers are
        restored afterwards).

        Raises:
            ValueError: empty instruction, or ``seconds`` not in ``(0, 1 week]`` (before
                anything runs).
            RuntimeError: this runner is already running (from another thread, or
                :meth:`start`): one runner drives one robot with one loop at a time.
            InputError: ``log`` now holds an earlier run's log and the runner was built
                without ``overwrite=True`` (a ``ValueError``; nothing runs).
        """
        self._check_run_args(instruction, seconds)
        self._claim("run")
        try:
            self._stop.clear()
            self._signal = None
            with self._signals():
                return self._run(instruction, seconds, until_success)
        finally:
            self._busy.release()

    def start(
        self, instruction: str, seconds: float | None = None, until_success: bool = False
    ) -> None:
        """Starts :meth:`run` in a background thread; :meth:`stop` or :meth:`wait` ends it.
        ``RuntimeError`` if this runner is already running."""
        self._check_run_args(instruction, seconds)
        self._claim("start")
        self._stop.clear()
        self._report = None
        self._run_error = None

        def target() -> None:
            try:
                self._report = self._run(instruction, seconds, until_success)
            except BaseException as e:  # surfaced by wait()
                self._run_error = e
            finally:
                self._busy.release()

        self._thread = threading.Thread(target=target, name="elasticflow-tick", daemon=True)
        self._thread.start()

    def stop(self) -> RunReport | None:
        """Asks the run to stop and waits for its report (``None`` if nothing was started)."""
        self._stop.request("stopped")
        return self.wait() if self._thread is not None else self._report

    def wait(self, timeout: float | None = None) -> RunReport | None:
        """Waits for a background run to end; returns its report (``None`` on timeout)."""
        if self._thread is None:
            return self._report
        self._thread.join(timeout)
        if self._thread.is_alive():
            return None
        if self._run_error is not None:
            raise self._run_error
        return self._report

    @property
    def running(self) -> bool:
        """Whether a background run is in progress."""
        return self._thread is not None and self._thread.is_alive()

    def __enter__(self) -> RealtimeRunner:
        return self

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        if self.running:
            self.stop()

    # ---------------------------------------------------------------------------------------
    # Internals
    # ---------------------------------------------------------------------------------------
    def _check_run_args(self, instruction: str, seconds: float | None) -> None:
        check_instruction("instruction", instruction)
        if seconds is not None:
            check_float("seconds", seconds, low=0.0, low_open=True, high=MAX_SECONDS)

    def _claim(self, what: str) -> None:
        """Takes the one-loop-at-a-time lock, or raises ``RuntimeError``; then refuses (lock
        released) a log path that now holds an earlier run's log, unless ``overwrite``."""
        if not self._busy.acquire(blocking=False):
            raise RuntimeError(
                f"{what}: this runner is already running a loop; one runner drives one robot"
                " (and writes one log) at a time: wait for it, stop() it, or build a second"
                " runner for a second robot"
            )
        if self.log_path is not None:  # an earlier run's log is kept unless overwrite
            try:
                check_output("log", self.log_path, overwrite=self.overwrite)
            except BaseException:
                self._busy.release()
                raise

    @contextmanager
    def _signals(self) -> Iterator[None]:
        if threading.current_thread() is not threading.main_thread():
            yield
            return

        def handler(signum: int, frame: FrameType | None) -> None:
            name = signal.Signals(signum).name
            self._signal = self._signal or name
            self._stop.request(name)

        old = {s: signal.signal(s, handler) for s in (signal.SIGINT, signal.SIGTERM)}
        try:
            yield
        finally:
            for s, h in old.items():
                signal.signal(s, h)

    def _run(self, instruction: str, seconds: float | None, until_success: bool) -> RunReport:
        model, robot, hz, stop = self.model, self.robot, self.control_hz, self._stop
        model.embed(instruction)  # instruction embedding: computed once, before the loop
        warm = getattr(model, "warmup", None)
        if callable(warm):
            warm(instruction)
        cap = 4 * (round(model.t_max_s * hz) + 1) + 4 * self.replan_every  # steps
        sched = ActionScheduler(robot.action_dim, cap, hz, self.blend_steps)
        log = RunLog(self.log_path, self.flush_every_s, overwrite=self.overwrite,
                     on_failure=lambda _: stop.request("log_error"))  # fmt: skip
        loop = TickLoop(robot, sched, self.low, self.high, hz, state_dim=model.state_dim,
                        log=log, stop_flag=stop, max_sensor_faults=self.max_failures)  # fmt: skip
        planner = Planner(model, instruction, sched, hz, replan_every=self.replan_every,
                          inference_timeout_s=self.inference_timeout_s,
                          max_failures=self.max_failures, log=log, stop_flag=stop)  # fmt: skip
        old_switch = sys.getswitchinterval()
        try:
            if log.logger is not None:
                described = {k: str(v) for k, v in model.describe().items()}
                try:
                    log.logger.add_metadata("model", described)
                    log.logger.add_metadata(
                        "run", self._settings(instruction, seconds, until_success)
                    )
                except ValueError as e:
                    log.write_failed(e)
            state, images = self._first_state(loop)
            log.event("reset")
            log.log("/instruction", time.time_ns(), {"instruction": instruction, "step": 0})
            # The first plan before the clock starts: the run opens on a planned action, and
            # nothing is sent to the robot unless the model works (up to max_failures tries).
            while not planner.plan(state, 0, images):
                if stop.is_set():
                    raise _Abort
            planner.offer(state, 0, images)
            sys.setswitchinterval(min(old_switch, 0.0005))
            gc.freeze()  # everything allocated so far: out of the collector's way on the tick
            planner.start()
            loop.run(planner, seconds, until_success)
        except _Abort:
            pass
        except BaseException as e:
            error = f"{type(e).__name__}: {e}"
            log.event("runner_error", detail=error, trace=traceback.format_exc())
            stop.request("runner_error")
            raise
        finally:
            planner.stop(join_timeout_s=max(1.0, 2 * self.inference_timeout_s))
            sys.setswitchinterval(old_switch)
            reason = stop.reason or "stopped"
            log.event("stop", reason=reason, steps=loop.step)
            messages = log.close()
            if log.failed is not None and loop.error is None:
                loop.error = log.failed  # the report says why the log stopped the run
        report = self._build_report(
            instruction, seconds, until_success, sched, planner, loop, reason, messages
        )
        report.log_dropped = log.dropped  # the writer fell behind: dropped, never waited for
        return report

    def _first_state(self, loop: TickLoop) -> tuple[npt.NDArray[np.float32], Any]:
        """The state (and camera frames) read at reset; a refused state is a sensor fault and
        the robot is read again (``observe``), until ``max_failures`` in a row stop the run
        (:class:`_Abort`)."""
        obs = self.robot.reset()
        while True:
            try:
                return loop.state(obs), obs.images
            except ValueError as e:
                loop.sensor_fault(0, str(e))
                if self._stop.is_set():
                    raise _Abort from None
            obs = self.robot.observe()

    def _build_report(
        self,
        instruction: str,
        seconds: float | None,
        until_success: bool,
        sched: ActionScheduler,
        planner: Planner,
        loop: TickLoop,
        reason: str,
        messages: int,
    ) -> RunReport:
        """The :class:`RunReport` of a finished run (``messages``: those logged)."""
        hz, period, stats = self.control_hz, 1.0 / self.control_hz, sched.stats()
        span, n_ticks = loop.span_s, loop.n_ticks
        achieved = (n_ticks - 1) / span if n_ticks > 1 and span > 0 else float("nan")
        oh_p50 = loop.overhead.percentile(50) if loop.overhead.n else 0.0
        return RunReport(
            instruction=instruction,
            robot=repr(self.robot),
            model=self.model.describe(),
            steps=loop.step,
            seconds=span + period if n_ticks else 0.0,
            control_hz_target=hz,
            control_hz_achieved=float(achieved),
            tick_jitter_ms=loop.late.summary(1e3),
            tick_overhead_us=loop.overhead.summary(1e6),
            tick_overhead_pct_of_period=oh_p50 / period * 100,
            robot_ms=loop.robot_s.summary(1e3),
            inference_ms=planner.inference_s.summary(1e3),
            chunks=planner.chunks,
            deadline_misses=loop.misses,
            underruns=stats["underruns"],
            dropped=stats["dropped"],
            overwritten=stats["overwritten"],
            failures=planner.failures.counts(),
            jerk=loop.tick.jerk,
            success=loop.any_success,
            first_success_step=loop.success_step,
            stop_reason=reason,
            error=loop.error,
            log_path=None if self.log_path is None else str(self.log_path),
            log_messages=messages,
            settings=self._settings(instruction, seconds, until_success),
            sensor_faults=loop.sensor_faults,
            signal=self._signal,
            outcome=robot_outcome(self.robot),
        )

    def _settings(self, instruction: str, seconds: float | None, until: bool) -> dict[str, str]:
        return {
            "instruction": instruction,
            "seconds": str(seconds),
            "until_success": str(until),
            "control_hz": str(self.control_hz),
            "replan_every": str(self.replan_every),
            "blend_steps": str(self.blend_steps),
            "max_failures": str(self.max_failures),
            "inference_timeout_s": str(self.inference_timeout_s),
            "robot": repr(self.robot),
        }


class _Abort(Exception):
    """The run stopped before its loop started (e.g. the first model calls all failed)."""


def _fmt(a: npt.NDArray[np.floating]) -> str:
    return ", ".join(f"{float(v):.3g}" for v in np.asarray(a).reshape(-1))


def format_report(r: RunReport) -> str:
    """Human-readable summary of a :class:`RunReport`."""
    jit, oh, inf, rb = r.tick_jitter_ms, r.tick_overhead_us, r.inference_ms, r.robot_ms
    jerk = "n/a" if r.jerk is None else f"{r.jerk:.3g} (action units^2/s^6, executed actions)"
    succ = {None: "n/a", True: f"yes (step {r.first_success_step})", False: "no"}[r.success]
    f = r.failures
    lines = [
        f"ElasticFlow run: {r.robot}, {r.model.get('model')} ({r.model.get('format')},"
        f" w={r.model.get('guidance_scale')}, horizon {r.model.get('horizon_s')},"
        f" replan every {r.settings.get('replan_every', '?')},"
        f" blend {r.settings.get('blend_steps', '?')})",
        f"  instruction       {r.instruction!r}",
        f"  control rate      {r.control_hz_achieved:8.2f} Hz achieved / {r.control_hz_target:g}"
        f" Hz target  ({r.steps} steps in {r.seconds:.2f} s)",
        f"  tick jitter       p50 {jit['p50']:.3f} ms  p99 {jit['p99']:.3f} ms"
        f"  p99.99 {jit.get('p99.99', float('nan')):.3f} ms  max {jit['max']:.3f} ms",
        f"  tick overhead     p50 {oh['p50']:.1f} us  p99 {oh['p99']:.1f} us"
        f"  p99.99 {oh.get('p99.99', float('nan')):.1f} us  max {oh['max']:.1f} us"
        f"  ({r.tick_overhead_pct_of_period:.2f} % of the period; robot step"
        f" p50 {rb['p50']:.2f} ms)",
        f"  inference         p50 {inf['p50']:.2f} ms  p99 {inf['p99']:.2f} ms"
        f"  ({r.chunks} chunks)",
        f"  deadline misses   {r.deadline_misses}",
        f"  scheduler         {r.underruns} underruns, {r.dropped} dropped (late),"
        f" {r.overwritten} overwritten",
        f"  model failures    {f['error']} errors, {f['nonfinite']} NaN/inf,"
        f" {f['timeout']} timeouts",
        f"  sensor faults     {r.sensor_faults} states refused",
        f"  jerk              {jerk}",
        f"  success           {succ}",
        f"  stopped           {r.stop_reason}" + (f": {r.error}" if r.error else ""),
    ]
    cache = r.model.get("instruction_cache")
    if isinstance(cache, dict):
        size, most, hits, misses = (cache.get(k) for k in ("size", "maxsize", "hits", "misses"))
        lines.insert(2, f"  instruction cache {size} of {most} kept, {hits} hits, {misses} encoded")
    route = r.outcome.get("route")
    if route is not None:
        routes = ", ".join(r.outcome.get("routes", []))
        lines.insert(-1, f"  route             {route} (of {routes}; 'blocked': never got past"
                     " the obstacle)")  # fmt: skip
    cam = r.outcome.get("camera")
    if isinstance(cam, dict) and "frames" in cam:
        lines.insert(
            -1,
            f"  camera            {cam.get('camera_hz')} Hz, {cam.get('frames')} frames,"
            f" render p50 {cam.get('render_ms_p50', float('nan')):.1f} ms p99"
            f" {cam.get('render_ms_p99', float('nan')):.1f} ms (its own thread)",
        )
    if r.log_path:
        dropped = f", {r.log_dropped} dropped (the writer fell behind)" if r.log_dropped else ""
        lines.append(f"  log               {r.log_path} ({r.log_messages} messages{dropped})")
    return "\n".join(lines)
