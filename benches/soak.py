"""Soak test of the real-time runner: the shipped policy on a MuJoCo task at 80 Hz for minutes.

Runs :class:`elasticflow.RealtimeRunner` (MCAP logging on) for ``--seconds`` of wall time in the
background, samples the process's resident memory (``VmRSS``, MB = MiB) every ``--rss-every``
seconds (default 1), and reports the run's timing (rate, jitter, tick overhead, inference),
underruns and deadline misses, and the memory trend after a warm-up (``--warmup``, default one
minute from the control loop's first tick, i.e. after the policy's load and warm-up calls,
which take seconds): the least-squares slope of RSS against time, MB per minute, with its
standard error, beside the issue-21 target (<= 0.05 MB/min, printed as PASS / FAIL text, never
asserted; a run shorter than the warm-up has no slope). The plot shows memory, per-tick
lateness and inference time over the run, read back from the MCAP log.

    .venv/bin/python benches/soak.py [--seconds 600] [--flush-every 0.5] [--json OUT.json]
        [--plot OUT.png]
"""

from __future__ import annotations

import argparse
import json
import os
import platform
import tempfile
import time
from pathlib import Path
from typing import Any

import numpy as np

from elasticflow.benchmark.instructions import canonical
from elasticflow.benchmark.metaworld import MetaWorldRobot
from elasticflow.deploy.logger import read_log
from elasticflow.deploy.runner import RealtimeRunner, format_report

#: Issue 21's target for the RSS growth after the warm-up (MB per minute).
TARGET_MB_PER_MIN = 0.05


def rss_mb(field: str = "VmRSS") -> float:
    """Resident set size of this process (MB), from /proc (``field="VmHWM"``: its peak)."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith(field + ":"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


def memory_trend(t: np.ndarray, m: np.ndarray, warmup: float) -> dict[str, Any]:
    """RSS ``m`` (MB) sampled at ``t`` (s since the loop's first tick) -> the trend after
    ``warmup`` seconds: the least-squares slope (MB/min) and its standard error, NaN with fewer
    than 3 samples after the warm-up, and the target's verdict (``None`` without a slope)."""
    after = t >= warmup
    n = int(after.sum())
    slope = stderr = float("nan")
    if n > 2 and np.ptp(t[after]) > 0:
        (a, b), cov = np.polyfit(t[after], m[after], 1, cov="unscaled")
        resid = m[after] - (a * t[after] + b)
        sigma2 = float(resid @ resid) / (n - 2)
        slope, stderr = float(a * 60), float(np.sqrt(cov[0, 0] * sigma2) * 60)
    return {
        "rss_mb_at_warmup": float(m[after][0]) if after.any() else float("nan"),
        "rss_mb_end": float(m[-1]) if m.size else float("nan"),
        "rss_mb_max": float(m.max()) if m.size else float("nan"),
        "slope_mb_per_min_after_warmup": slope,
        "slope_stderr_mb_per_min": stderr,
        "samples": int(m.size),
        "fit_samples": n,
        "warmup_s": warmup,
        "target_mb_per_min": TARGET_MB_PER_MIN,
        "meets_target": None if np.isnan(slope) else bool(slope <= TARGET_MB_PER_MIN),
    }


def sample_rss(runner: RealtimeRunner, t0: float, every: float, seconds: float) -> np.ndarray:
    """``[N, 2]``: (s since ``t0``, RSS MB) every ``every`` seconds while ``runner`` runs, and
    once at its end. The buffer is allocated up front (room for the run and 5 minutes of
    loading), so the sampling adds no memory growth of its own to the trend it measures."""
    buf = np.full((int((seconds + 300.0) / every) + 8, 2), np.nan)
    n = 0
    while True:
        running = runner.running
        if n == len(buf):  # a run much slower to start than expected: grow, rarely
            buf = np.concatenate([buf, np.full_like(buf, np.nan)])
        buf[n] = time.monotonic() - t0, rss_mb()
        n += 1
        if not running:  # the end of the run
            return buf[:n]
        time.sleep(max(0.0, every - (time.monotonic() - t0) % every))


def print_memory(memory: dict[str, Any]) -> None:
    """Prints the memory trend of :func:`memory_trend` beside the target."""
    slope, verdict = memory["slope_mb_per_min_after_warmup"], memory["meets_target"]
    warmup = memory["warmup_s"]
    print(f"  memory            {memory['rss_mb_at_warmup']:.1f} MB at {warmup:g} s into the loop"
          f" -> {memory['rss_mb_end']:.1f} MB at the end (max {memory['rss_mb_max']:.1f} MB),"
          f" slope {slope:+.3f} MB/min")  # fmt: skip
    growth = (
        f"{slope:+.3f} +- {memory['slope_stderr_mb_per_min']:.3f} MB/min over"
        f" {memory['fit_samples']} samples after {warmup:g} s"
        if verdict is not None
        else f"n/a (fewer than 3 samples after the {warmup:g} s warm-up)"
    )
    mark = {True: "PASS", False: "FAIL", None: "n/a"}[verdict]
    print(f"  RSS growth        {growth}; target <= {TARGET_MB_PER_MIN} MB/min: {mark}"
          f" (peak RSS {memory['hwm_mb_end']:.1f} MB)")  # fmt: skip


def cpu_times() -> dict[str, float]:
    """Machine-wide CPU time (s) from /proc/stat: busy, idle, and steal (time the hypervisor gave
    this VM's CPUs to someone else: a source of tick jitter no code here controls)."""
    with open("/proc/stat") as f:
        v = [int(x) for x in f.readline().split()[1:]]
    hz = os.sysconf("SC_CLK_TCK")
    return {"busy": sum(v[:3] + v[5:7]) / hz, "idle": (v[3] + v[4]) / hz, "steal": v[7] / hz}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--seconds", type=float, default=600.0)
    p.add_argument("--task", default="drawer-open-v3")
    p.add_argument(
        "--model", default="default", help="exported model (a pixel policy: camera in a thread)"
    )
    p.add_argument("--camera-hz", type=float, default=20.0, help="a pixel policy's camera rate")
    p.add_argument("--warmup", type=float, default=60.0, help="seconds before the memory fit")
    p.add_argument("--rss-every", type=float, default=1.0, help="RSS sampling period (s)")
    p.add_argument("--log", type=Path, default=None, help="MCAP log (default: a temp file)")
    p.add_argument(
        "--flush-every",
        type=float,
        default=0.5,
        help="the log's flush interval (s; the runner's default 0.5): each flush closes an MCAP"
        " chunk, and the writer keeps one chunk index (~200 B) per chunk until the log closes",
    )
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--overwrite", action="store_true", help="replace an existing --json")
    p.add_argument("--plot", type=Path, default=None)
    args = p.parse_args()
    if args.json is not None and args.json.exists() and not args.overwrite:
        p.error(f"--json: {args.json} exists (pass --overwrite to replace it)")
    if not (args.rss_every > 0 and args.seconds > 0 and args.flush_every > 0):
        p.error("--seconds, --rss-every and --flush-every must be > 0")
    log = args.log or Path(tempfile.mkdtemp(prefix="ef-soak-")) / "soak.mcap"
    from elasticflow.benchmark.run import _model_camera
    from elasticflow.shipped import shipped_export

    camera = _model_camera(shipped_export(args.model) or args.model)
    robot = MetaWorldRobot(
        args.task, seed=0, episode_steps=10**9, camera=camera, camera_hz=args.camera_hz
    )
    runner = RealtimeRunner(args.model, robot, log=log, flush_every_s=args.flush_every)
    t0 = time.monotonic()
    cpu0 = cpu_times()
    runner.start(canonical(args.task), seconds=args.seconds)
    samples = sample_rss(runner, t0, args.rss_every, args.seconds)
    report = runner.wait()
    cpu1 = cpu_times()
    robot.close()
    cpu = {k: cpu1[k] - cpu0[k] for k in cpu0}
    assert report is not None
    print(format_report(report))
    t, m = samples[:, 0], samples[:, 1]
    # the loop ran report.seconds and ended just before the last sample: the warm-up counts
    # from its first tick, not from the policy's load
    loop_start = max(0.0, float(t[-1]) - report.seconds) if t.size else 0.0
    memory = memory_trend(t - loop_start, m, args.warmup)
    memory["loop_start_s"] = loop_start
    memory["hwm_mb_end"] = rss_mb("VmHWM")
    memory["sample_every_s"] = args.rss_every
    memory["rss_samples"] = [[round(float(a), 2), round(float(b), 3)] for a, b in samples]
    print_memory(memory)
    size = log.stat().st_size / 1e6
    print(f"  log size          {size:.1f} MB")
    print(f"  machine CPU time  busy {cpu['busy']:.1f} s, idle {cpu['idle']:.1f} s,"
          f" steal {cpu['steal']:.2f} s over {t[-1] if t.size else 0:.0f} s")  # fmt: skip
    out: dict[str, Any] = {
        "report": report.to_dict(),
        "memory": memory,
        "log_mb": size,
        "cpu_seconds": cpu,
        "command": "benches/soak.py "
        + " ".join(f"--{k.replace('_', '-')} {v}" for k, v in vars(args).items() if v is not None),
        "machine": {
            "cpus": os.cpu_count(),
            "processor": platform.processor() or platform.machine(),
        },
    }
    if args.json is not None:
        args.json.parent.mkdir(parents=True, exist_ok=True)
        args.json.write_text(json.dumps(out, indent=1, default=str))
    if args.plot is not None:
        import matplotlib

        matplotlib.use("Agg")
        import matplotlib.pyplot as plt

        contents = read_log(log, topics=["/timing", "/chunk"])
        timing = contents.topic("/timing")
        late = np.array([x.data["late_ms"] for x in timing])
        steps = np.array([x.data["step"] for x in timing]) / report.control_hz_target
        chunks = contents.topic("/chunk")
        inf_t = np.array([x.data["obs_step"] for x in chunks]) / report.control_hz_target
        inf_ms = np.array([x.data["inference_ms"] for x in chunks])
        fig, ax = plt.subplots(3, 1, figsize=(9, 8), sharex=True)
        ax[0].plot(t - loop_start, m)  # the same clock as the ticks below
        ax[0].set_ylabel("RSS (MB)")
        ax[0].set_title(f"soak: {args.task}, {report.control_hz_target:g} Hz, "
                        f"{report.steps} ticks, {report.underruns} underruns, "
                        f"{report.deadline_misses} deadline misses")  # fmt: skip
        ax[1].plot(steps, late, ",", alpha=0.5)
        ax[1].set_ylabel("tick lateness (ms)")
        ax[1].set_yscale("symlog", linthresh=0.01)
        ax[2].plot(inf_t, inf_ms, ",", alpha=0.6)
        ax[2].set_ylabel("inference (ms)")
        ax[2].set_xlabel("time since the first tick (s)")
        fig.tight_layout()
        args.plot.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.plot, dpi=110)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
