"""Policy latency on the CPU, every Meta-World method side by side in one run.

One call = one batch-1 observation in, chunk resampled to 80 Hz control steps out (docs/design.md
section 7), through :class:`elasticflow.modeling.inference.ChunkPolicy`. The methods are measured in
interleaved rounds (round-robin, ``--rounds`` x ``--calls`` calls each after warm-up), so machine
noise hits them alike, and the ratios to ElasticFlow 1-NFE are printed.

    .venv/bin/python benches/bench_policy_latency.py [--threads 1] [--json OUT]
"""

from __future__ import annotations

import argparse
import json
import platform
import time
from pathlib import Path
from typing import Any

import numpy as np
import torch

from elasticflow._core import resample_chunk
from elasticflow.benchmark.instructions import canonical
from elasticflow.benchmark.metaworld import MetaWorldTask
from elasticflow.modeling.inference import ChunkPolicy

ROOT = Path(__file__).resolve().parents[1]
#: label -> (checkpoint, nfe, guidance scale)
METHODS: dict[str, tuple[str, int | None, float]] = {
    "ElasticFlow 1-NFE, w=2": ("runs/mt50-meanflow/last", 1, 2.0),
    "ElasticFlow 1-NFE, no guidance": ("runs/mt50-meanflow/last", 1, 1.0),
    "Regression": ("runs/mt50-regression/last", None, 1.0),
    "Flow matching 1-NFE, w=2": ("runs/mt50-cfm/last", 1, 2.0),
    "Flow matching 10-NFE, w=2": ("runs/mt50-cfm/last", 10, 2.0),
    "DDIM 16, w=2": ("runs/mt50-diffusion/last", 16, 2.0),
}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__)
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--rounds", type=int, default=5)
    p.add_argument("--calls", type=int, default=60, help="calls per method per round")
    p.add_argument("--json", default=None)
    args = p.parse_args()
    torch.set_num_threads(args.threads)
    env = MetaWorldTask("pick-place-v3")
    state = env.reset(0).state[None]
    text = canonical("pick-place-v3")
    policies = {
        label: ChunkPolicy(ROOT / ck, nfe=nfe, guidance_scale=w)
        for label, (ck, nfe, w) in METHODS.items()
    }
    times: dict[str, list[float]] = {label: [] for label in policies}

    def call(policy: ChunkPolicy) -> float:
        t0 = time.perf_counter()
        c = policy(state, [text])
        resample_chunk(c.knots[0], float(c.horizon_s[0]), 80.0)
        return (time.perf_counter() - t0) * 1e3

    for policy in policies.values():  # warm-up
        for _ in range(20):
            call(policy)
    for _ in range(args.rounds):
        for label, policy in policies.items():
            times[label] += [call(policy) for _ in range(args.calls)]
    base = float(np.median(times["ElasticFlow 1-NFE, w=2"]))
    rows: list[dict[str, Any]] = []
    print(f"{'method':32s} {'p50 ms':>8s} {'p99 ms':>8s} {'p50 / ElasticFlow w=2':>22s}")
    for label, ms in times.items():
        a = np.asarray(ms)
        p50, p99 = float(np.percentile(a, 50)), float(np.percentile(a, 99))
        n = policies[label].num_parameters
        rows.append({"method": label, "p50_ms": p50, "p99_ms": p99, "ratio": p50 / base,
                     "calls": int(a.size), "parameters": n})  # fmt: skip
        print(f"{label:32s} {p50:8.2f} {p99:8.2f} {p50 / base:22.2f}")
    info = {"threads": args.threads, "batch": 1, "device": "cpu", "torch": torch.__version__,
            "machine": platform.processor() or platform.machine()}  # fmt: skip
    print(info)
    if args.json:
        Path(args.json).write_text(json.dumps({"rows": rows, "info": info}, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
