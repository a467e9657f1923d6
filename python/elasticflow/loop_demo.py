"""Real-time loop demo of the Rust hot path, without a learned policy.

It drives the Rust pieces the :class:`~elasticflow.runner.RealtimeRunner` uses, at a real control
rate on the wall clock, without a model or a robot (``elasticflow run`` is the real thing):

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
import json
import math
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
    return (0.5 * np.sin(2 * math.pi * np.outer(t, freqs) + np.arange(dim))).astype(np.float32)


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
) -> LoopDemoReport:
    """Runs the loop for ``seconds`` of wall time and returns its report."""
    if seconds <= 0 or control_hz <= 0 or horizon_s <= 0 or replan_s <= 0 or latency_ms < 0:
        raise ValueError("seconds, control_hz, horizon_s, replan_s must be > 0, latency_ms >= 0")
    period = 1.0 / control_hz
    n_steps = ChunkResampler(knots, horizon_s, control_hz).num_steps
    scheduler = ActionScheduler(dim, 4 * n_steps, control_hz, blend_steps)
    jerk = JerkAccumulator(dim, period)
    scheduler.set_hold_action(_reference(np.zeros(1), dim)[0])  # start where the plan starts
    logger = McapLogger(str(log)) if log is not None else None
    knot_times = np.linspace(0.0, horizon_s, knots)
    stop = threading.Event()
    t0 = time.monotonic()

    def infer() -> None:
        while not stop.is_set():
            t_obs = time.monotonic() - t0  # "observation" time of this call
            time.sleep(latency_ms / 1000.0)  # stands in for one policy forward pass
            # Sample the chunk on the control grid: the first step at or after t_obs.
            step0 = math.ceil(t_obs * control_hz - 1e-9)
            offset = step0 / control_hz - t_obs
            knots_now = _reference(t_obs + knot_times, dim)
            chunk = resample_chunk(knots_now, horizon_s, control_hz, start_s=offset)
            scheduler.submit(chunk, step0 / control_hz)
            if logger is not None:
                logger.log(
                    "/chunk", int((t0 + t_obs) * 1e9), {"t_obs_s": t_obs, "steps": len(chunk)}
                )
            stop.wait(max(0.0, replan_s - latency_ms / 1000.0))

    worker = threading.Thread(target=infer, name="inference", daemon=True)
    worker.start()
    n_ticks = max(1, int(seconds * control_hz))
    lateness = np.zeros(n_ticks)
    tick_times = np.zeros(n_ticks)
    work = np.zeros(n_ticks)
    action = np.zeros(dim, dtype=np.float32)
    misses = 0
    next_tick = time.monotonic()
    try:
        for i in range(n_ticks):
            # Sleep most of the way, then spin the last half millisecond for a precise tick.
            remaining = next_tick - time.monotonic()
            if remaining > 0.0015:
                time.sleep(remaining - 0.001)
            while time.monotonic() < next_tick:
                pass
            now = time.monotonic()
            lateness[i] = now - next_tick
            tick_times[i] = now
            scheduler.pop_into(now - t0, action)
            jerk.push(action)
            if logger is not None:
                logger.log(
                    "/action", int(now * 1e9), {"action": action, "late_ms": lateness[i] * 1e3}
                )
            work[i] = time.monotonic() - now
            if lateness[i] + work[i] > period:
                misses += 1
            next_tick += period
            if next_tick < time.monotonic():  # fell behind a whole period: resynchronise
                next_tick = time.monotonic() + period
    finally:
        stop.set()
        worker.join()
        elapsed = time.monotonic() - t0
        messages = 0
        if logger is not None:
            messages = logger.stats()["logged"]
            logger.close()
    stats = scheduler.stats()
    jit = np.abs(lateness) * 1e3
    return LoopDemoReport(
        seconds=elapsed,
        control_hz_target=control_hz,
        control_hz_achieved=(n_ticks - 1) / max(tick_times[-1] - tick_times[0], 1e-9),
        ticks=n_ticks,
        tick_jitter_ms={k: float(np.percentile(jit, q)) for k, q in (("p50", 50), ("p99", 99))}
        | {"max": float(jit.max())},
        tick_work_us={
            "p50": float(np.median(work) * 1e6),
            "p99": float(np.percentile(work, 99) * 1e6),
        },
        tick_overhead_pct_of_period=float(np.median(work) / period * 100.0),
        deadline_misses=misses,
        chunks=stats["chunks"],
        underruns=stats["underruns"],
        dropped=stats["dropped"],
        overwritten=stats["overwritten"],
        jerk=jerk.value,
        log_path=str(log) if log is not None else None,
        log_messages=messages,
    )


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
    """``elasticflow loop-demo`` entry point."""
    p = argparse.ArgumentParser(prog="elasticflow loop-demo", description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=5.0, help="wall time to run (s)")
    p.add_argument("--control-hz", type=float, default=80.0, help="control rate (Hz)")
    p.add_argument("--horizon", type=float, default=0.5, help="chunk horizon T (s)")
    p.add_argument("--latency-ms", type=float, default=8.0, help="simulated policy latency (ms)")
    p.add_argument("--log", type=Path, default=None, help="write an MCAP log here")
    p.add_argument("--json", type=Path, default=None, help="write the report as JSON here")
    args = p.parse_args(argv)
    report = run_loop_demo(
        seconds=args.seconds,
        control_hz=args.control_hz,
        horizon_s=args.horizon,
        latency_ms=args.latency_ms,
        log=args.log,
    )
    print(format_report(report))
    if args.json is not None:
        args.json.write_text(json.dumps(asdict(report), indent=2))
    return 0
