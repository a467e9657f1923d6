"""The deploy process's footprint: time and memory from process start to the first action.

Each run is a fresh Python process (``--runs`` of them, default 5; ``--quick``: 2) that walks
the deploy path of a robot computer and records, after each step, the wall time since the
process was launched (s) and its resident memory (``VmRSS``, MB) and peak (``VmHWM``, MB), both
read from ``/proc/self/status``:

1. ``interpreter``: the child's first line (Python is up);
2. ``import torch``;
3. ``import elasticflow`` and ``from elasticflow import RealtimeRunner, ExportedPolicy``;
4. ``ExportedPolicy(MODEL)``: the shipped exported policy (``default``; its format, TorchScript
   or AOTInductor, is recorded) loaded;
5. the first ``plan()`` with a new instruction: **time to first action**, the headline;
6. ``--calls`` (default 10,000) more ``plan()`` calls with the now cached instruction: the
   steady-state RSS, its growth from call 1,000 to the last, and the calls' p50 / p99 (ms).

Time zero is the parent's ``time.monotonic()`` just before it starts the child (the same
system-wide clock as the child's ``time.monotonic()`` on Linux), so the first action's time
includes the interpreter's own start, as a deploy script pays it; ``/proc/self/stat``'s start
time (10 ms resolution) gives a cross-check. At the first action the child also counts
``sys.modules`` and lists the heavy packages loaded (transformers, sentence-transformers and a
few others). MB here is MiB (``kB / 1024``), as in ``benches/soak.py``.

The table gives min and median over the runs; the issue's targets are printed beside the
numbers as PASS / FAIL text (judged on the median), never asserted.

    .venv/bin/python benches/bench_footprint.py [--quick] [--runs 5] [--calls 10000]
        [--model default] [--threads N] [--json OUT]
"""

from __future__ import annotations

import json
import os
import sys
import time
from array import array
from typing import Any

#: Packages whose presence at the first action the issue asks about (no ``transformers``).
FORBIDDEN = ("transformers", "sentence_transformers")
#: Heavy packages worth listing when loaded at the first action (top-level names).
WATCHED = (
    *FORBIDDEN,
    "tokenizers",
    "huggingface_hub",
    "safetensors",
    "scipy",
    "sklearn",
    "sympy",
    "mujoco",
    "metaworld",
    "gymnasium",
    "h5py",
    "matplotlib",
    "pandas",
)
#: The issue's targets: first action (s), RSS at the first action (MB).
TARGET_FIRST_ACTION_S = 2.0
TARGET_RSS_MB = 800.0
#: The default new instruction (Meta-World drawer-open's canonical phrasing).
INSTRUCTION = "open the drawer"
#: The call counts at which the steady-state loop samples RSS (besides its last call).
RSS_AT_CALLS = (100, 1000)
MARKER = "FOOTPRINT-JSON "


# ---------------------------------------------------------------------------------------------
# the child: one fresh process walking the deploy path (stdlib only before `import torch`)
def memory_mb() -> tuple[float, float]:
    """``(VmRSS, VmHWM)`` of this process in MB (MiB), from ``/proc/self/status``."""
    rss = hwm = float("nan")
    with open("/proc/self/status") as f:
        for line in f:
            if line.startswith("VmRSS:"):
                rss = int(line.split()[1]) / 1024.0
            elif line.startswith("VmHWM:"):
                hwm = int(line.split()[1]) / 1024.0
    return rss, hwm


def seconds_since_process_start() -> float:
    """Seconds since the kernel started this process (``/proc/self/stat`` field 22 against
    ``/proc/uptime``; resolution one clock tick, usually 10 ms)."""
    with open("/proc/self/stat") as f:
        fields = f.read().rsplit(")", 1)[1].split()  # after "pid (comm)": field 3 onwards
    start_ticks = int(fields[22 - 3])
    with open("/proc/uptime") as f:
        uptime = float(f.read().split()[0])
    return uptime - start_ticks / os.sysconf("SC_CLK_TCK")


def percentile(values: list[float], q: float) -> float:
    """The ``q``-th percentile (0-100) of ``values``, nearest rank (no NumPy: the parent stays
    light)."""
    if not values:
        return float("nan")
    s = sorted(values)
    k = min(len(s) - 1, max(0, round(q / 100.0 * (len(s) - 1))))
    return s[k]


def child(launch: float, model: str, instruction: str, calls: int, threads: int | None) -> None:
    """Walks the deploy path, one step at a time, and prints one JSON line (``MARKER`` first):
    per step the time since ``launch`` (parent's ``time.monotonic()``, s), RSS and peak (MB)."""
    steps: list[dict[str, Any]] = []

    def mark(name: str) -> None:
        t = time.monotonic() - launch
        rss, hwm = memory_mb()
        steps.append({"step": name, "t_s": t, "rss_mb": rss, "hwm_mb": hwm})

    mark("interpreter")
    import torch

    mark("import torch")
    import elasticflow
    from elasticflow import ExportedPolicy, RealtimeRunner

    mark("import elasticflow")
    policy = ExportedPolicy(model, threads=threads)
    mark("load policy")
    import numpy as np  # already loaded by the policy's module

    state = np.zeros(policy.state_dim, np.float32)
    policy.plan(state, instruction)
    mark("first plan")
    proc_start_s = seconds_since_process_start()
    first_action_s = steps[-1]["t_s"]
    names = list(sys.modules)
    loaded = sorted({n.split(".")[0] for n in names} & set(WATCHED))
    forbidden = sorted(n for n in names if n.split(".")[0] in FORBIDDEN)
    # raw doubles, allocated before the loop: a list would keep one new float object (32 bytes)
    # per call, a growth of the bench's own
    durations = array("d", bytes(8 * calls))
    rss_at: dict[str, float] = {}
    for i in range(calls):
        t0 = time.perf_counter()
        policy.plan(state, instruction)
        durations[i] = time.perf_counter() - t0
        if i + 1 in RSS_AT_CALLS:
            rss_at[str(i + 1)] = memory_mb()[0]
    mark(f"{calls} plans")
    rss_at[str(calls)] = steps[-1]["rss_mb"]
    ms = [d * 1e3 for d in durations[min(10, calls // 10) :]]  # the first few calls optimise
    out = {
        "steps": steps,
        "first_action_s": first_action_s,
        "first_action_proc_s": proc_start_s,  # the kernel's view, taken just after
        "rss_at_first_action_mb": steps[-1]["rss_mb"],
        "modules": len(names),
        "watched_loaded": loaded,
        "forbidden_loaded": forbidden,
        "rss_at_calls_mb": rss_at,
        "call_ms": {
            "p50": percentile(ms, 50),
            "p99": percentile(ms, 99),
            "second_plan": durations[0] * 1e3 if calls else float("nan"),
        },
        "torch": torch.__version__,
        "torch_threads": torch.get_num_threads(),
        "elasticflow": elasticflow.__version__,
        "elasticflow_file": elasticflow.__file__,  # which tree ran (PYTHONPATH, venv)
        "policy": str(policy.path),
        "format": policy.kind,
        "runner_class": RealtimeRunner.__name__,
        "instruction_cache": policy.cache_info(),
    }
    print(MARKER + json.dumps(out), flush=True)


# ---------------------------------------------------------------------------------------------
# the parent: launch, collect, summarise
def run_one(args: Any) -> dict[str, Any]:
    """One fresh child process; its JSON record. Raises RuntimeError with the child's stderr
    when it fails."""
    import subprocess

    cmd = [
        sys.executable,
        os.path.abspath(__file__),
        "--child",
        "--model",
        str(args.model),
        "--instruction",
        args.instruction,
        "--calls",
        str(args.calls),
    ]
    if args.threads is not None:
        cmd += ["--threads", str(args.threads)]
    launch = time.monotonic()
    try:
        proc = subprocess.run(
            [*cmd, "--launch", repr(launch)], capture_output=True, text=True, timeout=args.timeout
        )
    except subprocess.TimeoutExpired:
        raise RuntimeError(f"the child process ran past --timeout {args.timeout:g} s") from None
    lines = [x for x in proc.stdout.splitlines() if x.startswith(MARKER)]
    if proc.returncode != 0 or not lines:
        raise RuntimeError(
            f"the child process failed (exit {proc.returncode}):\n{proc.stderr[-3000:]}"
        )
    record: dict[str, Any] = json.loads(lines[-1][len(MARKER) :])
    return record


def summarise(runs: list[dict[str, Any]]) -> dict[str, Any]:
    """Per step, min and median over the runs of the time since launch, the step's own time
    (delta from the previous step), RSS and peak; and the first action's figures."""
    import statistics

    def mm(values: list[float]) -> dict[str, float]:
        return {"min": min(values), "median": statistics.median(values)}

    steps = []
    for i, first in enumerate(runs[0]["steps"]):
        at = [r["steps"][i] for r in runs]
        delta = [
            a["t_s"] - (r["steps"][i - 1]["t_s"] if i else 0.0)
            for a, r in zip(at, runs, strict=True)
        ]
        steps.append(
            {
                "step": first["step"],
                "t_s": mm([a["t_s"] for a in at]),
                "delta_s": mm(delta),
                "rss_mb": mm([a["rss_mb"] for a in at]),
                "hwm_mb": mm([a["hwm_mb"] for a in at]),
            }
        )
    first = next(s for s in steps if s["step"] == "first plan")
    sampled = [n for n in RSS_AT_CALLS if str(n) in runs[0]["rss_at_calls_mb"]]
    growth_from = str(max(sampled)) if sampled else None  # the latest sample before the end
    return {
        "steps": steps,
        "first_action_s": mm([r["first_action_s"] for r in runs]),
        "first_action_proc_s": mm([r["first_action_proc_s"] for r in runs]),
        "rss_at_first_action_mb": first["rss_mb"],
        "modules_at_first_action": mm([float(r["modules"]) for r in runs]),
        "watched_loaded": sorted({m for r in runs for m in r["watched_loaded"]}),
        "forbidden_loaded": sorted({m for r in runs for m in r["forbidden_loaded"]}),
        "steady_rss_mb": steps[-1]["rss_mb"],
        "steady_growth_kb": None
        if growth_from is None
        else mm(
            [(r["steps"][-1]["rss_mb"] - r["rss_at_calls_mb"][growth_from]) * 1024 for r in runs]
        ),
        "steady_growth_from_call": growth_from,
        "call_ms": {k: mm([r["call_ms"][k] for r in runs]) for k in runs[0]["call_ms"]},
    }


def targets(s: dict[str, Any]) -> list[dict[str, Any]]:
    """The issue's targets against the summary (the median): name, value, target, pass."""
    t = s["first_action_s"]["median"]
    rss = s["rss_at_first_action_mb"]["median"]
    forbidden = s["forbidden_loaded"]
    return [
        {
            "target": "process start to first action <= 2.0 s",
            "value": f"{t:.2f} s",
            "pass": t <= TARGET_FIRST_ACTION_S,
        },
        {
            "target": "RSS at the first action <= 800 MB",
            "value": f"{rss:.0f} MB",
            "pass": rss <= TARGET_RSS_MB,
        },
        {
            "target": "no transformers / sentence_transformers module at the first action",
            "value": f"{len(forbidden)} loaded"
            + (f" ({', '.join(forbidden[:3])}, ...)" if forbidden else ""),
            "pass": not forbidden,
        },
    ]


def report(s: dict[str, Any], runs: int, calls: int, model: str) -> str:
    """The table (min / median over ``runs`` fresh processes) and the targets, as text."""
    rows = [
        f"footprint of the deploy path, {runs} fresh processes (min / median); {model}",
        f"  {'step':<22} {'time since start (s)':>21} {'step time (s)':>15}"
        f" {'RSS after (MB)':>16} {'peak (MB)':>10}",
    ]
    for st in s["steps"]:
        t, d, r, h = st["t_s"], st["delta_s"], st["rss_mb"], st["hwm_mb"]
        rows.append(
            f"  {st['step']:<22} {t['min']:>10.3f} / {t['median']:<8.3f}"
            f" {d['min']:>6.3f} / {d['median']:<6.3f} {r['min']:>7.1f} / {r['median']:<6.1f}"
            f" {h['median']:>9.1f}"
        )
    fa, fp = s["first_action_s"], s["first_action_proc_s"]
    rows.append(
        f"  time to first action  {fa['min']:.3f} / {fa['median']:.3f} s "
        f"(kernel's process start: {fp['min']:.2f} / {fp['median']:.2f} s)"
    )
    rows.append(
        f"  at the first action   {s['modules_at_first_action']['median']:.0f} modules;"
        f" heavy packages loaded: {', '.join(s['watched_loaded']) or 'none'}"
    )
    c = s["call_ms"]
    rows.append(
        f"  steady state          RSS {s['steady_rss_mb']['median']:.1f} MB after"
        f" {calls} cached-instruction calls; call p50 {c['p50']['median']:.3f} ms,"
        f" p99 {c['p99']['median']:.3f} ms, second call {c['second_plan']['median']:.1f} ms"
    )
    if s["steady_growth_kb"] is not None:
        g = s["steady_growth_kb"]
        rows.append(
            f"  RSS growth            {g['median']:+.0f} kB from call"
            f" {s['steady_growth_from_call']} to {calls} (min {g['min']:+.0f} kB)"
        )
    rows.append("targets (issue 21; judged on the median; an idle machine decides):")
    for tg in targets(s):
        rows.append(f"  {'PASS' if tg['pass'] else 'FAIL'}  {tg['target']}: {tg['value']}")
    return "\n".join(rows)


def parse(argv: list[str]) -> Any:
    """The command line (``--child``: run as one measured process; internal)."""
    import argparse

    p = argparse.ArgumentParser(description=(__doc__ or "").splitlines()[0])
    p.add_argument("--runs", type=int, default=None, help="fresh processes (default 5)")
    p.add_argument("--quick", action="store_true", help="2 fresh processes")
    p.add_argument("--calls", type=int, default=10_000, help="steady-state plan() calls")
    p.add_argument("--model", default="default", help="exported policy file or 'default'")
    p.add_argument("--instruction", default=INSTRUCTION)
    p.add_argument("--threads", type=int, default=None, help="ExportedPolicy(threads=...)")
    p.add_argument("--timeout", type=float, default=600.0, help="seconds per child process")
    p.add_argument("--json", default=None)
    p.add_argument("--child", action="store_true", help=argparse.SUPPRESS)
    p.add_argument("--launch", type=float, default=None, help=argparse.SUPPRESS)
    args = p.parse_args(argv)
    if args.calls < 1 or (args.runs is not None and args.runs < 1):
        p.error("--calls and --runs must be >= 1")
    return args


def main(argv: list[str]) -> int:
    """Runs the child (``--child``) or the benchmark."""
    args = parse(argv)
    if args.child:
        launch = args.launch if args.launch is not None else time.monotonic()
        child(launch, args.model, args.instruction, args.calls, args.threads)
        return 0
    n = args.runs if args.runs is not None else (2 if args.quick else 5)
    load0 = os.getloadavg()
    runs = []
    for i in range(n):
        try:
            runs.append(run_one(args))
        except (RuntimeError, OSError, ValueError) as e:
            print(f"bench_footprint: run {i + 1} failed: {e}", file=sys.stderr)
            return 1
        print(
            f"run {i + 1}/{n}: first action {runs[-1]['first_action_s']:.3f} s, "
            f"{runs[-1]['rss_at_first_action_mb']:.0f} MB",
            flush=True,
        )
    s = summarise(runs)
    model = f"model {runs[0]['policy']} ({runs[0]['format']}, torch {runs[0]['torch']})"
    print(report(s, n, args.calls, model))
    if args.json is not None:
        import platform
        from pathlib import Path

        out = {
            "summary": s,
            "targets": targets(s),
            "runs": runs,
            "command": "benches/bench_footprint.py " + " ".join(argv),
            "machine": {
                "cpus": os.cpu_count(),
                "processor": platform.processor() or platform.machine(),
                "python": platform.python_version(),
                "loadavg_1min_before_after": [load0[0], os.getloadavg()[0]],
            },
        }
        path = Path(args.json)
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(out, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main(sys.argv[1:]))
