"""Soak test of the real-time runner: the shipped policy on a MuJoCo task at 80 Hz for minutes.

Runs :class:`elasticflow.RealtimeRunner` (MCAP logging on) for ``--seconds`` of wall time in the
background, samples the process's resident memory every second, and reports the run's timing
(rate, jitter, tick overhead, inference), underruns and deadline misses, and the memory trend
after a warm-up (least-squares slope, MB per minute). The plot shows memory, per-tick lateness
and inference time over the run, read back from the MCAP log.

    .venv/bin/python benches/soak.py [--seconds 600] [--json OUT.json] [--plot OUT.png]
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


def rss_mb() -> float:
    """Resident set size of this process (MB), from /proc."""
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                return int(line.split()[1]) / 1024.0
    return float("nan")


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
    p.add_argument("--warmup", type=float, default=30.0, help="seconds before the memory fit")
    p.add_argument("--log", type=Path, default=None, help="MCAP log (default: a temp file)")
    p.add_argument("--json", type=Path, default=None)
    p.add_argument("--plot", type=Path, default=None)
    args = p.parse_args()
    log = args.log or Path(tempfile.mkdtemp(prefix="ef-soak-")) / "soak.mcap"
    robot = MetaWorldRobot(args.task, seed=0, episode_steps=10**9)
    runner = RealtimeRunner("default", robot, log=log)
    samples: list[tuple[float, float]] = []
    t0 = time.monotonic()
    cpu0 = cpu_times()
    runner.start(canonical(args.task), seconds=args.seconds)
    while runner.running:
        samples.append((time.monotonic() - t0, rss_mb()))
        time.sleep(1.0)
    report = runner.wait()
    cpu1 = cpu_times()
    robot.close()
    cpu = {k: cpu1[k] - cpu0[k] for k in cpu0}
    assert report is not None
    print(format_report(report))
    t = np.array([s[0] for s in samples])
    m = np.array([s[1] for s in samples])
    after = t >= args.warmup
    slope = float(np.polyfit(t[after], m[after], 1)[0] * 60) if after.sum() > 2 else float("nan")
    memory = {
        "rss_mb_at_warmup": float(m[after][0]) if after.any() else float("nan"),
        "rss_mb_end": float(m[-1]),
        "rss_mb_max": float(m.max()),
        "slope_mb_per_min_after_warmup": slope,
        "samples": len(samples),
    }
    print(f"  memory            {memory['rss_mb_at_warmup']:.1f} MB at {args.warmup:g} s ->"
          f" {memory['rss_mb_end']:.1f} MB at the end (max {memory['rss_mb_max']:.1f} MB),"
          f" slope {slope:+.3f} MB/min")  # fmt: skip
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
        ax[0].plot(t, m)
        ax[0].set_ylabel("RSS (MB)")
        ax[0].set_title(f"soak: {args.task}, {report.control_hz_target:g} Hz, "
                        f"{report.steps} ticks, {report.underruns} underruns, "
                        f"{report.deadline_misses} deadline misses")  # fmt: skip
        ax[1].plot(steps, late, ",", alpha=0.5)
        ax[1].set_ylabel("tick lateness (ms)")
        ax[1].set_yscale("symlog", linthresh=0.01)
        ax[2].plot(inf_t, inf_ms, ",", alpha=0.6)
        ax[2].set_ylabel("inference (ms)")
        ax[2].set_xlabel("time (s)")
        fig.tight_layout()
        args.plot.parent.mkdir(parents=True, exist_ok=True)
        fig.savefig(args.plot, dpi=110)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
