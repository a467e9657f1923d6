"""Real-time loop demo of the Rust hot path, without a learned policy.

It drives the Rust pieces the :class:`~elasticflow.deploy.runner.RealtimeRunner` uses, at a
real control rate on the wall clock, without a model or a robot (``elasticflow run`` is the
real thing):

- a background "inference" thread produces a chunk of ``K`` knots every ``replan_s`` seconds from
  a *synthetic* smooth reference trajectory (no network is evaluated: it sleeps for
  ``latency_ms`` to stand in for one policy call), resamples it with :class:`ChunkResampler` and
  submits it to the :class:`ActionScheduler` stamped with its "observation" time;
- the control tick pops the action due now, updates the streaming :class:`JerkAccumulator` and
  logs the action and tick timing through the :class:`McapLogger`.

It reports the achieved rate, tick jitter, the Rust tick cost, scheduler counters and jerk.
"""

from __future__ import annotations

import argparse
import math
import sys
import threading
import time
from dataclasses import asdict, dataclass
from pathlib import Path

import numpy as np

from elasticflow._core import (
    ActionScheduler,
    ChunkResampler,
    JerkAccumulator,
    McapLogger,
    resample_chunk,
)
from elasticflow.checks import (
    MAX_CONTROL_HZ,
    MAX_HORIZON_S,
    MAX_LATENCY_MS,
    InputError,
    add_option,
    check_count,
    check_float,
)
from elasticflow.outputs import (
    OutputError,
    check_output,
    distinct_outputs,
    report_text,
    write_output,
)

#: Longest demo, seconds, and most ticks of one demo (its timing arrays take 24 bytes a tick).
MAX_DEMO_SECONDS = 3600.0
MAX_DEMO_TICKS = 10_000_000


@dataclass
class LoopDemoReport:
    """Timing and counters of one demo run. Times in milliseconds unless named otherwise.

    ``tick_jitter_ms`` is how late each tick started against its deadline; ``tick_work_us`` is
    the wall time of one tick's work (pop, jerk update, log call) as seen from Python, which
    includes any wait for the GIL while the inference thread holds it.
    """

    seconds: float
    control_hz_target: float
    control_hz_achieved: float
    ticks: int
    tick_jitter_ms: dict[str, float]
    tick_work_us: dict[str, float]
    tick_overhead_pct_of_period: float
    deadline_misses: int
    chunks: int
    underruns: int
    dropped: int
    overwritten: int
    jerk: float | None
    log_path: str | None
    log_messages: int


def _reference(t: np.ndarray, dim: int) -> np.ndarray:
    """Smooth synthetic reference trajectory ``[len(t), dim]`` (a few slow sines)."""
    freqs = 0.2 + 0.15 * np.arange(dim)
    wave: np.ndarray = 0.5 * np.sin(2 * math.pi * np.outer(t, freqs) + np.arange(dim))
    return wave.astype(np.float32)


def run_loop_demo(
    seconds: float = 5.0,
    control_hz: float = 80.0,
    horizon_s: float = 0.5,
    knots: int = 16,
    dim: int = 4,
    replan_s: float = 0.1,
    latency_ms: float = 8.0,
    blend_steps: int = 4,
    log: str | Path | None = None,
    overwrite: bool = False,
) -> LoopDemoReport:
    """Runs the loop for ``seconds`` of wall time and returns its report; ``log``: an MCAP log
    to write (an existing file is refused unless ``overwrite``, and even then only an
    ElasticFlow log is replaced).

    Every argument is checked first (:class:`~elasticflow.checks.InputError`, a
    ``ValueError`` naming it): ``0 < seconds <= 3600``, ``0 < control_hz <= 10 kHz``, at most
    10 million ticks, ``0 < horizon_s <= 60``, ``0 < replan_s <= 3600``,
    ``0 <= latency_ms <= 60,000``. A ``KeyboardInterrupt`` stops the loop; the log is closed
    (complete) before it propagates. A log that cannot be written (a full disk) stops the demo
    with an :class:`~elasticflow.outputs.OutputError` naming the file; the log keeps every
    message up to its last flush (``elasticflow recover-log`` completes it).
    """
    seconds = check_float("seconds", seconds, low=0.0, low_open=True, high=MAX_DEMO_SECONDS)
    control_hz = check_float("control_hz", control_hz, low=0, low_open=True, high=MAX_CONTROL_HZ)
    horizon_s = check_float("horizon_s", horizon_s, low=0.0, low_open=True, high=MAX_HORIZON_S)
    replan_s = check_float("replan_s", replan_s, low=0.0, low_open=True, high=MAX_DEMO_SECONDS)
    latency_ms = check_float("latency_ms", latency_ms, low=0.0, high=MAX_LATENCY_MS)
    knots = check_count("knots", knots, low=2)
    dim = check_count("dim", dim, low=1, high=4096)
    blend_steps = check_count("blend_steps", blend_steps, low=0)
    if log is not None:
        check_output("log", log, overwrite=bool(overwrite))
    if seconds * control_hz > MAX_DEMO_TICKS:
        raise InputError(
            f"seconds: {seconds:g} s at {control_hz:g} Hz is {seconds * control_hz:.3g} ticks,"
            f" more than {MAX_DEMO_TICKS:,}"
        )
    period = 1.0 / control_hz
    n_steps = ChunkResampler(knots, horizon_s, control_hz).num_steps
    scheduler = ActionScheduler(dim, 4 * n_steps, control_hz, blend_steps)
    jerk = JerkAccumulator(dim, period)
    scheduler.set_hold_action(_reference(np.zeros(1), dim)[0])  # start where the plan starts
    logger = McapLogger(str(log), overwrite=bool(overwrite)) if log is not None else None
    stop = threading.Event()
    t0 = time.monotonic()
    plan = _SyntheticPlan(dim, knots, horizon_s, control_hz, latency_ms / 1000.0, replan_s)
    worker = threading.Thread(
        target=plan.run, args=(stop, t0, scheduler, logger), name="inference", daemon=True
    )
    worker.start()
    n_ticks = max(1, int(seconds * control_hz))
    failed: ValueError | None = None
    try:
        ticks = _run_ticks(n_ticks, period, t0, scheduler, jerk, logger)
    except _LogFailed as e:
        failed = e.error
    finally:
        stop.set()
        worker.join()
        elapsed = time.monotonic() - t0
        messages = 0
        if logger is not None:
            messages = logger.stats()["logged"]
            try:
                logger.close()
            except ValueError as e:  # the writer failed (it says so once, here or above)
                failed = failed or e
    if failed is not None:
        raise OutputError(f"log: {str(failed).removeprefix('path: ')}") from None
    stats = scheduler.stats()
    jit = np.abs(ticks.lateness) * 1e3
    work = ticks.work
    return LoopDemoReport(
        seconds=elapsed,
        control_hz_target=control_hz,
        control_hz_achieved=(n_ticks - 1) / max(ticks.times[-1] - ticks.times[0], 1e-9),
        ticks=n_ticks,
        tick_jitter_ms={k: float(np.percentile(jit, q)) for k, q in (("p50", 50), ("p99", 99))}
        | {"max": float(jit.max())},
        tick_work_us={
            "p50": float(np.median(work) * 1e6),
            "p99": float(np.percentile(work, 99) * 1e6),
        },
        tick_overhead_pct_of_period=float(np.median(work) / period * 100.0),
        deadline_misses=ticks.misses,
        chunks=stats["chunks"],
        underruns=stats["underruns"],
        dropped=stats["dropped"],
        overwritten=stats["overwritten"],
        jerk=jerk.value,
        log_path=str(log) if log is not None else None,
        log_messages=messages,
    )


@dataclass
class _SyntheticPlan:
    """The inference thread's stand-in for a policy: every ``replan_s`` seconds it waits
    ``latency_s`` (one "forward pass"), then submits the reference trajectory's chunk of
    ``knots`` knots over ``horizon_s`` from the observation time, resampled to the control
    grid."""

    dim: int
    knots: int
    horizon_s: float
    control_hz: float
    latency_s: float
    replan_s: float

    def run(
        self,
        stop: threading.Event,
        t0: float,
        scheduler: ActionScheduler,
        logger: McapLogger | None,
    ) -> None:
        knot_times = np.linspace(0.0, self.horizon_s, self.knots)
        hz = self.control_hz
        while not stop.is_set():
            t_obs = time.monotonic() - t0  # "observation" time of this call
            if stop.wait(self.latency_s):  # stands in for one policy forward pass
                break
            # Sample the chunk on the control grid: the first step at or after t_obs.
            step0 = math.ceil(t_obs * hz - 1e-9)
            offset = step0 / hz - t_obs
            knots_now = _reference(t_obs + knot_times, self.dim)
            chunk = resample_chunk(knots_now, self.horizon_s, hz, start_s=offset)
            scheduler.submit(chunk, step0 / hz)
            if logger is not None:
                try:
                    logger.log(
                        "/chunk", int((t0 + t_obs) * 1e9), {"t_obs_s": t_obs, "steps": len(chunk)}
                    )
                except ValueError:
                    return  # the log failed (a full disk): the control loop reports it, once
            stop.wait(max(0.0, self.replan_s - self.latency_s))


class _LogFailed(Exception):
    """The log's writer failed during the loop (``error``: the logger's one-line error)."""

    def __init__(self, error: ValueError) -> None:
        super().__init__(str(error))
        self.error = error


@dataclass
class _TickTimes:
    """Per-tick timing of a loop: ``lateness`` and ``work`` (seconds), wall ``times``, and the
    number of deadline ``misses``."""

    lateness: np.ndarray
    times: np.ndarray
    work: np.ndarray
    misses: int


def _run_ticks(
    n_ticks: int,
    period: float,
    t0: float,
    scheduler: ActionScheduler,
    jerk: JerkAccumulator,
    logger: McapLogger | None,
) -> _TickTimes:
    """The control loop: ``n_ticks`` ticks every ``period`` seconds, each popping the due
    action, pushing it to the jerk and logging it."""
    out = _TickTimes(np.zeros(n_ticks), np.zeros(n_ticks), np.zeros(n_ticks), 0)
    action = np.zeros(scheduler.dim, dtype=np.float32)
    next_tick = time.monotonic()
    for i in range(n_ticks):
        # Sleep most of the way, then spin the last half millisecond for a precise tick.
        remaining = next_tick - time.monotonic()
        if remaining > 0.0015:
            time.sleep(remaining - 0.001)
        while time.monotonic() < next_tick:
            pass
        now = time.monotonic()
        out.lateness[i] = now - next_tick
        out.times[i] = now
        scheduler.pop_into(now - t0, action)
        jerk.push(action)
        if logger is not None:
            try:
                logger.log(
                    "/action", int(now * 1e9), {"action": action, "late_ms": out.lateness[i] * 1e3}
                )
            except ValueError as e:  # only a failed writer: the payload is always valid
                raise _LogFailed(e) from None
        out.work[i] = time.monotonic() - now
        if out.lateness[i] + out.work[i] > period:
            out.misses += 1
        next_tick += period
        if next_tick < time.monotonic():  # fell behind a whole period: resynchronise
            next_tick = time.monotonic() + period
    return out


def format_report(r: LoopDemoReport) -> str:
    """Human-readable summary of a report."""
    jerk = "n/a" if r.jerk is None else f"{r.jerk:.3g} (action units^2/s^6)"
    jit, work = r.tick_jitter_ms, r.tick_work_us
    lines = [
        "ElasticFlow loop demo (Rust hot path, synthetic policy: no network is evaluated)",
        f"  control rate      {r.control_hz_achieved:8.2f} Hz achieved"
        f" / {r.control_hz_target:g} Hz target  ({r.ticks} ticks in {r.seconds:.2f} s)",
        f"  tick jitter       p50 {jit['p50']:.3f} ms  p99 {jit['p99']:.3f} ms"
        f"  max {jit['max']:.3f} ms",
        f"  tick time         p50 {work['p50']:.1f} us  p99 {work['p99']:.1f} us"
        f"  ({r.tick_overhead_pct_of_period:.2f} % of the period)",
        f"  deadline misses   {r.deadline_misses}",
        f"  scheduler         {r.chunks} chunks, {r.underruns} underruns,"
        f" {r.dropped} dropped (late), {r.overwritten} overwritten",
        f"  jerk              {jerk}",
    ]
    if r.log_path:
        lines.append(f"  log               {r.log_path} ({r.log_messages} messages)")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> int:
    """``elasticflow loop-demo`` entry point; returns the exit code (2: bad arguments, or an
    output that cannot be written, such as a log on a full disk)."""
    p = argparse.ArgumentParser(prog="elasticflow loop-demo", description=__doc__.splitlines()[0])
    add_option(p, "--seconds", 5.0, "wall time to run (s, <= 3600)", high=MAX_DEMO_SECONDS)
    add_option(p, "--control-hz", 80.0, "control rate (Hz)")
    add_option(p, "--horizon", 0.5, "chunk horizon T (s)")
    add_option(p, "--latency-ms", 8.0, "simulated policy latency (ms)")
    p.add_argument("--log", type=Path, default=None, help="write an MCAP log here")
    p.add_argument("--json", type=Path, default=None, help="write the report as JSON here")
    p.add_argument(
        "--overwrite",
        action="store_true",
        help="replace an existing --log / --json written by elasticflow",
    )
    args = p.parse_args(argv)  # fmt: skip
    try:
        distinct_outputs([("--log", args.log), ("--json", args.json)])
        for name, path in (("--log", args.log), ("--json", args.json)):
            if path is not None:
                check_output(name, path, overwrite=args.overwrite)
        report = run_loop_demo(
            seconds=args.seconds,
            control_hz=args.control_hz,
            horizon_s=args.horizon,
            latency_ms=args.latency_ms,
            log=args.log,
            overwrite=args.overwrite,
        )
    except ValueError as e:
        print(f"elasticflow loop-demo: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("elasticflow loop-demo: interrupted", file=sys.stderr)
        return 130
    print(format_report(report))
    if args.json is not None:
        try:
            write_output(args.json, report_text(asdict(report), "loop-demo", indent=2), "--json")
        except (ValueError, OSError) as e:
            print(f"elasticflow loop-demo: {e}", file=sys.stderr)
            return 2
    return 0
